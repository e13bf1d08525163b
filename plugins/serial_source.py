"""``serial``: the pad's ADC over a serial port (USB CDC or a UART), as :class:`SampleBlock`.

The wire protocol (COBS binary frames with sequence numbers and a CRC, or
text lines) is specified in ``docs/serial-protocol.md`` and implemented,
sans-I/O, in :mod:`bioai2d.serialproto`; this stage is the thin async adapter
around it: it opens and re-opens the port, reads, and emits.

Reading never blocks the event loop: the port is opened non-blocking (in a
worker thread, since resolving a USB VID:PID scans sysfs), and its file
descriptor is watched with ``loop.add_reader``. Each read takes at most
:data:`READ_SIZE` bytes (parsing them costs well under a millisecond), and
after a short read the reader pauses ``poll`` seconds so that bytes
accumulate into fewer, larger reads (a 10 kHz stream would otherwise wake the
loop a thousand times a second), cut short so that no more than
:data:`PAUSE_BYTES` wait in the kernel meanwhile (a tty read takes at most 4 kB,
so longer pauses would fall behind the device for good). Reading goes on while ``emit`` waits on a
slow graph: the samples queue up to ``max_buffer`` seconds, beyond which the
oldest are dropped as an explicit ``overrun`` gap, so the port's small kernel
buffer never overflows unseen.

Time is the sample index (see :class:`bioai2d.serialproto.IndexClock`): the
index advances by the samples received plus every gap; a gap is published on
the ``gap`` port (a :class:`~bioai2d.messages.Gap`) and the next block carries
``gap_before``. Never a silent stitch:

* lost or corrupt frames -> the sequence numbers give the exact count;
* unplug -> ``disconnected`` on ``status``, then reconnect attempts with a
  doubling backoff (re-resolving the by-id path or the VID:PID each time),
  ``reconnected`` once open; the index jumps by the wall-clock time the
  device was away (exact, from its sequence numbers, if it kept counting);
* the rest of the graph keeps running meanwhile: this task only waits.

Clear errors: a channel count other than 4 is a config error; a device that
sends another channel count raises :class:`~bioai2d.errors.StageError` (shown
on ``status``; the runtime restarts the stage with backoff); a port that
yields only garbage (a wrong baud rate or mode) is reported once as
``garbage`` with a hint, while reading goes on.

Hot-swap: ``state()`` holds the stream position, the expected sequence number
and the samples read but not yet delivered; the successor re-opens the port
and continues, and what arrived while it was closed is a gap (exact, from the
sequence numbers).
"""

from __future__ import annotations

import asyncio
import errno
import os
import re
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator, model_validator

from bioai2d.errors import ConfigError, Problem, StageError
from bioai2d.messages import Gap, Message, SampleBlock
from bioai2d.serialproto import FrameParser, IndexClock, LineParser
from bioai2d.stage import EmitFn, Source, StageContext, StageParams

#: Largest single read. ~90 binary frames: parsing them takes a few hundred
#: microseconds, so one read callback never holds the loop near 1 ms.
READ_SIZE = 8192
#: A read of a tty returns at most its line discipline's buffer (4095 bytes on
#: Linux), however much more is waiting. A read that long may have left bytes
#: behind, so the next one follows at once.
TTY_READ_MAX = 4095
#: Bytes the reader lets pile up in the kernel during one pause, at most: the
#: pause after a read is cut to what this many bytes take to arrive, at the rate
#: the last read's bytes came in. Half of what a pty holds for a reader that is
#: not reading (18 kB; a USB serial port's tty buffers up to 64 kB), so that a
#: long ``poll`` and a fast stream (line mode at 10 kHz is ~0.4 MB/s) never
#: leave the device more than it can keep.
PAUSE_BYTES = 8192
#: The pause after the first read of a burst, whose rate is not known yet (s).
FIRST_PAUSE = 0.005
#: Bytes with no valid frame that count as garbage whatever the frame count
#: (binary garbage without delimiters is one "oversize" frame per ~4 KB).
GARBAGE_BYTES = 16384
#: Housekeeping period while nothing arrives (stall check, counters).
TICK = 0.5

_USB = re.compile(r"^\s*([0-9a-fA-F]{1,4}):([0-9a-fA-F]{1,4})\s*$")


class _Unavailable(Exception):
    """The port cannot be opened now (absent, busy, no permission): retried with backoff."""


@dataclass
class _Chunk:
    """Samples read, with their stream index, waiting to be emitted."""

    index: int
    raw: np.ndarray  # as decoded (counts, or line values): converted once per block
    gap: int
    reason: str
    exact: bool
    arrival: float
    gap_sent: bool = False

    @property
    def n(self) -> int:
        return int(self.raw.shape[0])


def _present_ports() -> str:
    """A short list of the serial ports present (for 'not found' messages)."""
    try:
        from serial.tools import list_ports

        ports = [
            f"{p.device} [{p.vid:04x}:{p.pid:04x}{' sn ' + p.serial_number if p.serial_number else ''}]"
            if p.vid is not None else p.device
            for p in list_ports.comports()
        ]
    except Exception:  # listing is only a courtesy in an error message
        ports = []
    by_id = "/dev/serial/by-id"
    if os.path.isdir(by_id):
        ports += [os.path.join(by_id, n) for n in sorted(os.listdir(by_id))]
    return ", ".join(ports) if ports else "none"


class SerialSource(Source):
    description: ClassVar[str] = (
        "4-channel ADC over a serial port (COBS binary frames or text lines): gaps, reconnect, clear errors"
    )
    outputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock, "gap": Gap}
    #: Seconds over which the device's sample rate is compared with ``rate``.
    RATE_WINDOW: ClassVar[float] = 10.0

    class Params(StageParams):
        port: str | None = Field(
            None, description="device path, e.g. /dev/ttyACM0 or /dev/serial/by-id/usb-... (re-resolved on reconnect)"
        )
        usb: str | None = Field(None, description='USB "VID:PID" in hex, e.g. "2341:0043" (instead of port)')
        serial_number: str | None = Field(None, description="with usb: the device's USB serial number")
        baudrate: int = Field(115200, ge=50, le=20_000_000, description="UART baud rate (USB CDC ignores it)")
        mode: Literal["binary", "line"] = Field("binary", description="binary COBS frames, or text lines v1,v2,v3,v4")
        channels: int = Field(4, description="values per sample: must be 4 (one per electrode E1..E4)")
        rate: float | None = Field(
            None, gt=0, allow_inf_nan=False, description="the device's sample rate (Hz); default: the profile's ADC"
        )
        scale: float | None = Field(
            None, gt=0, allow_inf_nan=False,
            description="volts per count as sent (binary; line counts); default: the profile's ADC, range / 2^bits",
        )
        offset: float | None = Field(
            None, allow_inf_nan=False, description="volts at count 0; default: the middle of the profile's ADC range"
        )
        line_values: Literal["volts", "counts"] = Field(
            "volts", description="line mode: the numbers are volts, or counts (times scale, plus offset)"
        )
        block: float = Field(
            0.01, gt=0, le=10, allow_inf_nan=False,
            description="emit a block per this many seconds of samples (or this long after the oldest arrived)",
        )
        exclusive: bool = Field(True, description="lock the port so no other process reads it")
        reconnect_initial: float = Field(0.1, gt=0, allow_inf_nan=False, description="first reconnect delay (s)")
        reconnect_max: float = Field(2.0, gt=0, allow_inf_nan=False, description="reconnect delay cap (s)")
        wait_for_device: bool = Field(
            True, description="a missing device is waited for; false: a missing port is an error at load"
        )
        garbage_frames: int = Field(
            32, ge=1, description="corrupt frames in a row (no valid one) reported as garbage: baud/mode hint"
        )
        max_buffer: float = Field(
            10.0, gt=0, allow_inf_nan=False,
            description="seconds of samples held while the graph is slow; older ones become an overrun gap",
        )
        report_interval: float = Field(5.0, ge=0, allow_inf_nan=False, description="counters on status every N s (0: never)")
        stall_timeout: float = Field(2.0, gt=0, allow_inf_nan=False, description="connected but silent this long: 'stalled'")
        poll: float = Field(
            0.005, ge=0, le=0.05, allow_inf_nan=False,
            description="pause after a short read so bytes batch up (s), cut to what 8 kB take to arrive "
                        "(a tty read takes at most 4 kB); 0 = read as soon as bytes arrive",
        )

        @field_validator("channels")
        @classmethod
        def _four(cls, v: int) -> int:
            if v != 4:
                raise ValueError(f"only 4 channels are supported (one per electrode E1..E4), got {v}")
            return v

        @field_validator("usb")
        @classmethod
        def _usb(cls, v: str | None) -> str | None:
            if v is not None and not _USB.match(v):
                raise ValueError(f'expected "VID:PID" in hex, e.g. "2341:0043", got {v!r}')
            return v

        @model_validator(mode="after")
        def _one_port(self) -> "SerialSource.Params":
            if (self.port is None) == (self.usb is None):
                raise ValueError("give exactly one of port (a device path) or usb (VID:PID)")
            if self.serial_number is not None and self.usb is None:
                raise ValueError("serial_number goes with usb (VID:PID)")
            if self.reconnect_max < self.reconnect_initial:
                raise ValueError("reconnect_max must be >= reconnect_initial")
            return self

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        # Counts -> volts: the params, else the sensor profile's ADC (what an
        # emulator left at its defaults sends too).
        adc = ctx.profile.adc
        lo, hi = (float(v) for v in adc.range)
        self.rate = float(adc.rate if p.rate is None else p.rate)
        self.scale = (hi - lo) / 2.0 ** int(adc.bits) if p.scale is None else p.scale
        self.offset = (hi + lo) / 2.0 if p.offset is None else p.offset
        self._adc_bits = int(adc.bits) if p.scale is None else None
        self._parser = FrameParser(p.channels) if p.mode == "binary" else LineParser(p.channels)
        self._clock = IndexClock(self.rate)
        self._block_n = max(1, int(round(p.block * self.rate)))
        self._max_n = max(self._block_n, int(round(p.max_buffer * self.rate)))
        self._counts = p.mode == "binary" or p.line_values == "counts"
        self._pending: deque[_Chunk] = deque()
        self._pending_n = 0
        self._inflight: list[_Chunk] = []
        self._restored = False
        # connection
        self._ser: Any = None
        self._fd: int | None = None
        self.device: str | None = None  # the path actually opened
        self._reading = False
        self._poll_handle: asyncio.TimerHandle | None = None
        self._last_read: float | None = None  # when the last paced read returned bytes
        self._lost: str | None = None
        self._sync_pending = False
        self._fatal: StageError | None = None
        self._waiter: asyncio.Future[None] | None = None
        self._last_byte = 0.0
        self._stalled = False
        self._recent = b""
        self._garbage_told = False
        self._rate_told = False
        self._rate_mark: tuple[float, int, int] | None = None
        # counters (besides the parser's)
        self.connects = 0
        self.reconnects = 0
        self.blocks = 0
        self.overruns = 0
        self.overrun_samples = 0
        self.reads = 0
        self.parse_s = 0.0  # CPU seconds spent parsing and converting in the read callback
        self._reported: dict[str, Any] | None = None
        self._report_at = 0.0

    @property
    def stats(self):
        """The parser's counters (:class:`bioai2d.serialproto.ParserStats`)."""
        return self._parser.stats

    @property
    def port_label(self) -> str:
        p = self.params
        if p.port is not None:
            return p.port
        return f"usb {p.usb}" + (f" sn {p.serial_number}" if p.serial_number else "")

    # ----------------------------------------------------------------- setup

    def prepare(self) -> None:
        try:
            import serial  # noqa: F401
        except ImportError as exc:  # pragma: no cover - pyserial is a dependency
            raise ConfigError(f"{self.ctx.node}: pyserial is not installed ({exc})") from None
        if not self.params.wait_for_device:
            try:
                path = self._resolve()
            except _Unavailable as exc:
                raise ConfigError(Problem("", 0, f"{self.ctx.node}: {exc}")) from None
            if not os.path.exists(path):
                raise ConfigError(Problem("", 0, f"{self.ctx.node}: no such port {path} (present: {_present_ports()})"))

    def _resolve(self) -> str:
        """The device path to open now (a by-id link is opened as is: the kernel resolves it)."""
        p = self.params
        if p.port is not None:
            return p.port
        from serial.tools import list_ports

        m = _USB.match(p.usb or "")
        assert m is not None
        vid, pid = int(m.group(1), 16), int(m.group(2), 16)
        want = f"{vid:04x}:{pid:04x}" + (f" with serial number {p.serial_number}" if p.serial_number else "")
        found = [
            i for i in list_ports.comports()
            if i.vid == vid and i.pid == pid and (p.serial_number is None or i.serial_number == p.serial_number)
        ]
        if not found:
            raise _Unavailable(f"no USB serial device {want} (present: {_present_ports()})")
        if len(found) > 1:
            sns = ", ".join(f"{i.device} sn {i.serial_number}" for i in found)
            raise _Unavailable(f"{len(found)} devices match {want}: set serial_number to one of: {sns}")
        return found[0].device

    def _open_blocking(self) -> tuple[Any, str]:
        """Resolve and open the port (in a worker thread). _Unavailable with a clear reason."""
        import serial

        path = self._resolve()
        try:
            ser = serial.Serial(path, self.params.baudrate, timeout=0, exclusive=self.params.exclusive)
        except (serial.SerialException, OSError) as exc:
            code = getattr(exc, "errno", None)
            if code in (errno.ENOENT, errno.ENODEV, errno.ENXIO):
                raise _Unavailable(f"no such port {path} (present: {_present_ports()})") from None
            if code in (errno.EACCES, errno.EPERM):
                raise _Unavailable(
                    f"permission denied opening {path}: add the user to the group owning it "
                    "(often dialout), or give access with a udev rule"
                ) from None
            if code in (errno.EAGAIN, errno.EBUSY):
                raise _Unavailable(
                    f"{path} is busy: another process has it open (a serial monitor, ModemManager, "
                    "another bioai2d?)"
                ) from None
            raise _Unavailable(f"cannot open {path}: {exc}") from None
        return ser, path

    # -------------------------------------------------------------- hot-swap

    def state(self) -> dict[str, Any]:
        return {
            "clock": self._clock.state(),
            "expected_seq": self._parser.expected_seq,
            # delivered = emit returned: the in-flight chunks go again
            "pending": [replace(c) for c in (*self._inflight, *self._pending)],
        }

    def restore(self, state: Any) -> None:
        if not isinstance(state, dict) or "clock" not in state:
            return
        self._clock.restore(state["clock"])
        self._parser.expected_seq = state.get("expected_seq")
        self._pending = deque(replace(c) for c in state.get("pending", ()))
        self._pending_n = sum(c.n for c in self._pending)
        self._restored = True

    # ------------------------------------------------------------------- run

    async def run(self, emit: EmitFn) -> None:
        p = self.params
        delay = p.reconnect_initial
        told: str | None = None
        down_at: float | None = time.monotonic() if self._restored else None
        try:
            await self._drain(emit, force=True)  # samples handed over by a predecessor
            while True:
                try:
                    await self._connect()
                except _Unavailable as exc:
                    if str(exc) != told:  # once per distinct reason, not every retry
                        told = str(exc)
                        self.ctx.log.warning("%s: %s; retrying", self.ctx.node, exc)
                        self.ctx.report("waiting", port=self.port_label, error=str(exc), retry_in=delay)
                    await asyncio.sleep(delay)
                    delay = min(delay * 2, p.reconnect_max)
                    continue
                delay, told = p.reconnect_initial, None
                self.connects += 1
                if down_at is None:
                    self.ctx.report("connected", port=self.port_label, device=self.device)
                else:
                    self.reconnects += 1
                    self.ctx.report("reconnected", port=self.port_label, device=self.device,
                                    down_s=round(time.monotonic() - down_at, 3), reconnects=self.reconnects)
                try:
                    await self._pump(emit)
                finally:
                    self._disconnect()
                down_at = time.monotonic()
                await self._drain(emit, force=True)  # what was read before the loss
                self.ctx.log.warning("%s: %s disconnected: %s", self.ctx.node, self.device, self._lost)
                self.ctx.report("disconnected", port=self.port_label, device=self.device, error=self._lost,
                                **self._counters())
                self._clock.resume()
                self._parser.reset()
        finally:
            self._disconnect()

    async def _connect(self) -> None:
        loop = asyncio.get_running_loop()
        fut = loop.run_in_executor(None, self._open_blocking)
        try:
            ser, path = await asyncio.shield(fut)
        except asyncio.CancelledError:
            # The thread finishes the open anyway: close what it opens, or the
            # exclusive lock would outlive this stage and block its successor.
            fut.add_done_callback(lambda f: f.exception() is None and f.result()[0].close())
            raise
        self._ser, self._fd, self.device = ser, ser.fileno(), path
        self._lost = None
        self._sync_pending = True
        self._stalled = False
        self._garbage_told = False
        self._last_byte = time.monotonic()
        self._rate_mark = None

    def _disconnect(self) -> None:
        self._stop_reading()
        ser, self._ser, self._fd = self._ser, None, None
        if ser is not None:
            try:
                ser.close()
            except Exception:  # a vanished device may fail to close; it is gone either way
                pass

    async def _pump(self, emit: EmitFn) -> None:
        """Read and emit until the connection is lost (returns) or the device is unusable (raises)."""
        self._start_reading()
        while True:
            await self._wait(self.params.block if self._pending else TICK)
            if self._fatal is not None:
                raise self._fatal
            await self._drain(emit, force=self._lost is not None)
            self._housekeeping()
            if self._lost is not None:
                return

    # --------------------------------------------------------------- waiting

    async def _wait(self, timeout: float) -> None:
        loop = asyncio.get_running_loop()
        fut = self._waiter = loop.create_future()
        handle = loop.call_later(timeout, self._notify)
        try:
            await fut
        finally:
            handle.cancel()
            self._waiter = None

    def _notify(self) -> None:
        w = self._waiter
        if w is not None and not w.done():
            w.set_result(None)

    # --------------------------------------------------------------- reading

    def _start_reading(self) -> None:
        """Watch the port for bytes (while the device is quiet, and always with ``poll == 0``)."""
        self._last_read = None  # (a new burst: its rate is measured afresh)
        if self._fd is not None and not self._reading:
            asyncio.get_running_loop().add_reader(self._fd, self._on_readable)
            self._reading = True

    def _stop_reading(self) -> None:
        if self._poll_handle is not None:
            self._poll_handle.cancel()
            self._poll_handle = None
        self._unwatch()

    def _unwatch(self) -> None:
        if self._reading and self._fd is not None:
            try:
                asyncio.get_running_loop().remove_reader(self._fd)
            except Exception:
                pass
        self._reading = False

    def _lose(self, why: str) -> None:
        self._lost = why
        self._stop_reading()
        self._notify()

    def _on_readable(self) -> None:
        if self.params.poll > 0:
            self._unwatch()  # bytes are flowing: a timer paces the reads from now on
        self._read(ready=True)

    def _read(self, ready: bool = False) -> None:
        self._poll_handle = None
        fd = self._fd
        if fd is None:
            return
        try:
            data: bytes | None = os.read(fd, READ_SIZE)
        except (BlockingIOError, InterruptedError):
            data = None
        except OSError as exc:
            self._lose(f"read failed: {exc.strerror or exc}")
            return
        if data == b"":
            # With VMIN = VTIME = 0 (pyserial's timeout=0) a tty read returns
            # empty both when no byte is there and at a hangup; only after the
            # fd was reported readable does empty mean the device went away
            # (or the pty's other end closed).
            if ready:
                self._lose("the device went away (end of file)")
                return
            data = None
        if data:
            self._process(data)
            if self._lost is not None:
                return
        if data and self.params.poll > 0:
            # Streaming: read again after `poll` while the kernel buffers the
            # bytes: one timer per read, instead of a wakeup per USB packet.
            self._poll_handle = asyncio.get_running_loop().call_later(self._pause(len(data)), self._read)
        else:
            self._start_reading()  # quiet (or poll == 0): sleep until bytes arrive

    def _pause(self, got: int) -> float:
        """Seconds until the next paced read: ``poll``, but never so long that
        more than :data:`PAUSE_BYTES` pile up in the kernel at the rate the
        last read's bytes came in (0 after a full read: more are waiting)."""
        now = time.monotonic()
        last, self._last_read = self._last_read, now
        if got >= min(READ_SIZE, TTY_READ_MAX):
            return 0.0
        if last is None:  # (the first read of a burst: its rate is not known yet)
            return min(self.params.poll, FIRST_PAUSE)
        dt = now - last
        return min(self.params.poll, PAUSE_BYTES * dt / got) if dt > 0 else 0.0

    def _process(self, data: bytes) -> None:
        now = time.monotonic()
        t0 = time.thread_time()
        self.reads += 1
        self._last_byte = now
        placed, mismatch = self._clock.place(self._parser.feed(data), now)
        if placed and self._sync_pending:
            # Where the device's counter meets the stream index (and, after a
            # reconnect, how far the index jumped): what aligns logs and recordings.
            self._sync_pending = False
            pl = placed[0]
            self.ctx.report("synced", port=self.port_label, device=self.device, seq=pl.seq, index=pl.index,
                            gap=pl.gap, gap_s=round(pl.gap / self.rate, 4), exact=pl.exact)
        if placed and self._adc_bits is not None and self._adc_bits > 16 and placed[0].raw.dtype == np.int16:
            # int16 values at a 24-bit ADC's volts per count span a few mV:
            # almost surely firmware that shifted its counts; say so once.
            self._adc_bits = None
            fs = 32768 * self.scale
            self.ctx.report("scale_warning", port=self.port_label, error=(
                f"{self.ctx.node}: the device sends int16 values, but scale={self.scale:.4g} V/count (the "
                f"profile's {int(self.ctx.profile.adc.bits)}-bit ADC) makes their full scale only +-{fs:.3g} V: "
                "set scale to the firmware's volts per count, or send int24/int32 frames"))
        wake = False
        for pl in placed:
            self._enqueue(_Chunk(pl.index, pl.raw, pl.gap, pl.reason, pl.exact, now))
            wake = wake or bool(pl.reason)
        self.parse_s += time.thread_time() - t0
        if mismatch is not None:
            what = "values per line" if self.params.mode == "line" else "channels per sample in its frames"
            self._fatal = StageError(
                f"{self.ctx.node}: the device on {self.device} sends {mismatch.channels} {what}, "
                f"but this stage needs channels={self.params.channels} (one per electrode): "
                "check the firmware's channel count"
            )
            self._lose("channel count mismatch")
            return
        self._recent = data[-512:]  # a sample for the garbage hint
        self._check_garbage()
        if wake or self._pending_n >= self._block_n:
            self._notify()

    def _volts(self, raw: np.ndarray) -> np.ndarray:
        """Raw values -> float64 volts (counts times scale plus offset, or volts as sent)."""
        if not self._counts:
            return np.asarray(raw, dtype=np.float64)
        volts = raw * self.scale
        if self.offset:
            volts += self.offset
        return volts

    def _enqueue(self, chunk: _Chunk) -> None:
        self._pending.append(chunk)
        self._pending_n += chunk.n
        if self._pending_n <= self._max_n:
            return
        # The graph is max_buffer behind: drop the oldest samples, as an explicit gap.
        dropped = 0
        while self._pending_n > self._max_n and len(self._pending) > 1:
            old = self._pending.popleft()
            self._pending_n -= old.n
            dropped += old.gap + old.n
        head = self._pending[0]
        head.gap += dropped
        head.reason, head.exact, head.gap_sent = "overrun", True, False
        self.overruns += 1
        self.overrun_samples += dropped

    # -------------------------------------------------------------- emitting

    async def _drain(self, emit: EmitFn, force: bool) -> None:
        """Emit blocks of about ``block`` seconds; a gap always starts a new block."""
        rate = self.rate
        while self._pending:
            head = self._pending[0]
            k, n = 0, 0
            for c in self._pending:
                if k and (c.gap or c.reason or n >= self._block_n):
                    break
                k += 1
                n += c.n
            gap_follows = k < len(self._pending)
            due = time.monotonic() - head.arrival >= self.params.block
            if not (force or gap_follows or due or n >= self._block_n):
                return
            chunks = [self._pending.popleft() for _ in range(k)]
            self._pending_n -= n
            self._inflight = chunks
            if (head.gap or head.reason) and not head.gap_sent:
                await emit("gap", Gap(head.index, rate, missing=head.gap, at=head.index - head.gap,
                                      reason=head.reason, exact=head.exact))
                head.gap_sent = True
            raw = chunks[0].raw if k == 1 else np.concatenate([c.raw for c in chunks])
            data = self._volts(raw)
            await emit("samples", SampleBlock(head.index, rate, data=data, gap_before=head.gap))
            self._inflight = []
            self.blocks += 1

    # --------------------------------------------------------- health checks

    def _check_garbage(self) -> None:
        st = self._parser.stats
        if st.since_good == 0 and st.frames:
            self._garbage_told = False  # good data again: a later bout of garbage is news
            return
        if self._garbage_told or (st.since_good < self.params.garbage_frames and st.bytes_since_good < GARBAGE_BYTES):
            return
        self._garbage_told = True
        msg = self._garbage_message()
        self.ctx.log.warning("%s", msg)
        self.ctx.report("garbage", port=self.port_label, error=msg, corrupt=st.corrupt,
                        reasons=dict(st.reasons), bytes=st.bytes_since_good)

    def _garbage_message(self) -> str:
        p, st, sample = self.params, self._parser.stats, self._recent
        texty = bool(sample) and sum(32 <= b < 127 or b in (9, 10, 13) for b in sample) >= 0.9 * len(sample)
        what = "frames" if p.mode == "binary" else "lines"
        if p.mode == "binary" and texty and b"\n" in sample:
            hint = "the bytes look like text lines: set mode: line"
        elif p.mode == "line" and not texty:
            hint = (f"the bytes are not text: check that baudrate={p.baudrate} is the device's, "
                    "or set mode: binary")
        else:
            hint = (f"check that baudrate={p.baudrate} is the device's and that it sends mode={p.mode} "
                    "(USB CDC devices ignore the baud rate: then check the firmware)")
        return (f"{self.ctx.node}: {st.since_good} corrupt {what} and no valid one in "
                f"{st.bytes_since_good} bytes from {self.device}: {hint}")

    def _counters(self) -> dict[str, Any]:
        st = self._parser.stats
        return {
            "frames": st.frames, "samples": st.samples, "corrupt": st.corrupt, "reasons": dict(st.reasons),
            "gaps": st.gaps, "missing": st.missing, "resets": st.resets, "presync": st.presync,
            "unknown": st.unknown, "bytes": st.bytes, "overruns": self.overruns,
            "overrun_samples": self.overrun_samples, "reconnects": self.reconnects, "blocks": self.blocks,
            "index": self._clock.next_index, "parse_s": round(self.parse_s, 6),
        }

    def metrics(self) -> dict[str, float]:
        st = self._parser.stats
        return {
            "frames": st.frames, "samples": st.samples, "corrupt": st.corrupt, "gaps": st.gaps,
            "missing": st.missing, "resets": st.resets, "bytes": st.bytes, "reconnects": self.reconnects,
            "overrun_samples": self.overrun_samples, "connected": float(self._ser is not None),
            "parse_cpu_s": self.parse_s,
        }

    def _housekeeping(self) -> None:
        p, now = self.params, time.monotonic()
        if not self._stalled and self._lost is None and now - self._last_byte > p.stall_timeout:
            self._stalled = True
            self.ctx.report("stalled", port=self.port_label, device=self.device, silent_s=round(now - self._last_byte, 3))
        elif self._stalled and now - self._last_byte <= p.stall_timeout:
            self._stalled = False
        self._check_rate(now)
        if p.report_interval > 0 and now >= self._report_at:
            self._report_at = now + p.report_interval
            c = self._counters()
            if c != self._reported:
                self._reported = c
                self.ctx.report("counters", port=self.port_label, **c)

    def _check_rate(self, now: float) -> None:
        """Warn once if the device's sample rate is clearly not ``rate`` (the index would drift).

        Over RATE_WINDOW seconds of samples received, skipping any window with a gap,
        a reset or a stall in it (a backlog or a loss is not a rate).
        """
        st = self._parser.stats
        mark = (now, st.samples, st.gaps + st.resets + self.reconnects)
        if self._rate_mark is None or self._stalled:
            self._rate_mark = None if self._stalled else mark
            return
        t0, n0, events = self._rate_mark
        if now - t0 < self.RATE_WINDOW:
            return
        self._rate_mark = mark
        if events != mark[2] or self._rate_told:
            return
        measured = (st.samples - n0) / (now - t0)
        if abs(measured / self.rate - 1) > 0.2:
            self._rate_told = True
            self.ctx.report("rate_mismatch", port=self.port_label, measured=round(measured, 1),
                            rate=self.rate,
                            error=f"{self.ctx.node}: the device sends ~{measured:.0f} samples/s but rate="
                                  f"{self.rate:g}: set rate to the device's sample rate")
