"""``recorder``: write the samples and any events it is wired to into a native recording (.mcap).

Wiring: one input port ``record`` taking any message. Sample blocks on the
``samples_topic`` topic (``samples``, a source's output) are the recording's
samples; every other message is recorded as an event (its
:func:`~bioai2d.messages.encode_event` JSON). Give the edges the default
``lossless`` policy: a recorder must see everything.

Crash bound. The writer seals a chunk every 0.1 s of samples and ``consume``
then waits until it is written; a timer also seals and writes whatever arrived
within ``flush_interval`` (0.1 s) of wall time. A SIGKILL therefore loses at
most the last ~0.1 s of what was handed over, and the file reads (see
:mod:`bioai2d.recording.reader`). ``fsync_interval`` additionally bounds the
loss on a power cut.

Files. The file is created when the first message arrives (its rate is the
recording's). A recorder never replaces a file it or another recorder of this
process wrote (after a restart or a hot-swap it continues in a new segment
``<stem>-1.mcap``, ``-2``, ...); an existing file from before is kept and
numbered past (``if_exists: number``), replaced (``replace``) or refused at
startup (``error``). A rate or channel change also starts a new segment.

Write errors (disk full, I/O error): the file is cut back to its last whole
chunk, so everything written before stays readable, the failure is reported
on ``status`` (kind ``write_error``), and the recorder continues in a new
segment (``on_error: rotate``) or stops recording, dropping and counting what
follows (``stop``, also what happens if the new segment cannot be created).
It never raises from ``consume``: a restarted recorder would lose its place.
"""

from __future__ import annotations

import asyncio
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, field_validator

from bioai2d.errors import ConfigError, Problem, UserError
from bioai2d.messages import Message, SampleBlock
from bioai2d.recording import EXTENSION, RecordingWriter
from bioai2d.stage import StageContext, StageParams

from .filesink import FileSink, FileSinkParams, in_writer

#: Paths that a recorder of this process created: never replaced, whatever ``if_exists`` says.
_CLAIMED: set[Path] = set()


def segment_path(base: Path, k: int) -> Path:
    return base if k == 0 else base.with_name(f"{base.stem}-{k}{base.suffix}")


class RecorderSink(FileSink):
    description: ClassVar[str] = "Record samples and events, losslessly, into a native recording (.mcap)"
    inputs: ClassVar[dict[str, type[Message]]] = {"record": Message}
    outputs: ClassVar[dict[str, type[Message]]] = {}

    class Params(FileSinkParams):
        path: str = Field(min_length=1, description="output .mcap file, relative to the config folder")
        samples_topic: str = Field("samples", min_length=1,
                                   description="the topic whose sample blocks are the recording's samples")
        flush_interval: float = Field(0.1, gt=0, le=0.1, allow_inf_nan=False,
                                      description="seconds before what arrived is written (the crash-loss bound)")
        fsync_interval: float | None = Field(1.0, gt=0, allow_inf_nan=False,
                                             description="seconds between fsyncs (power-loss bound); null = only at the end")
        if_exists: Literal["number", "replace", "error"] = Field(
            "number", description="an existing file: write the next free <stem>-N.mcap, replace it, or refuse")
        on_error: Literal["rotate", "stop"] = Field(
            "rotate", description="after a write error: continue in a new segment, or stop recording")
        duration: float | None = Field(None, gt=0, allow_inf_nan=False,
                                       description="stop after this many seconds of samples; null = until stopped")
        max_buffer: int = Field(8 << 20, ge=1 << 16, description="bytes pending before consume() waits for the disk")

        @field_validator("path")
        @classmethod
        def _ext(cls, v: str) -> str:
            if Path(v).suffix.lower() != EXTENSION:
                raise ValueError(f"the recorder writes the native format: the path must end in {EXTENSION}")
            return v

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        self.base = ctx.resolve(p.path)
        self.writer: RecordingWriter | None = None
        self.paths: list[Path] = []
        self._segment = 0
        self._pool: ThreadPoolExecutor | None = None
        self._lock = asyncio.Lock()
        self._dirty = asyncio.Event()
        self._flusher: asyncio.Task[None] | None = None
        self._last_fsync = 0.0
        self._end: int | None = None  # stream index where ``duration`` ends
        self.done = asyncio.Event()  # set once ``duration`` is reached
        self.dead = False  # stopped recording after an error
        #: Counters: what consume() accepted (handed to the writer), and what it had to drop.
        self.samples = 0
        self.events = 0
        self.dropped = 0
        self._warned_topics: set[str] = set()
        self._reopen: tuple[float, int, int | None] | None = None  # after a write error: rotate
        # Bytes of the open segment's header, and how many segments in a row
        # failed before holding a single chunk of data (a disk that stays full).
        self._header_bytes = 0
        self._barren = 0

    # ----------------------------------------------------------------- setup

    def prepare(self) -> None:
        base = self.base
        self.check_output(base)
        if base.exists() and base not in _CLAIMED and self.params.if_exists == "error":
            raise ConfigError(Problem(str(base), 0, f"{self.ctx.node}: already exists (if_exists: error); "
                                                    "remove it or choose another path"))

    def _profile(self, rate: float, channels: int) -> dict[str, Any]:
        prof = getattr(self.ctx, "profile", None)  # the sensor profile, where the runtime provides one
        if prof is not None and hasattr(prof, "model_dump"):
            return prof.model_dump(mode="json")
        if isinstance(prof, dict):
            return dict(prof)
        return {"rate": rate, "channels": channels}

    async def start(self) -> None:
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"bioai2d-{self.ctx.node}")
        self._flusher = asyncio.create_task(self._flush_loop(), name=f"bioai2d:{self.ctx.node}:flush")

    async def stop(self) -> None:
        await self.stop_flusher()
        await self._close_writer()
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    # --------------------------------------------------------------- writing

    def _next_path(self) -> Path:
        while True:
            path = segment_path(self.base, self._segment)
            first = self._segment == 0
            self._segment += 1
            if not path.exists():
                return path
            # Replace only a file from before this process: never one a recorder here wrote.
            if first and self.params.if_exists == "replace" and path not in _CLAIMED:
                return path

    def _open(self, rate: float, channels: int) -> bool:
        path = self._next_path()
        try:
            self.writer = RecordingWriter(path, rate, self._profile(rate, channels), channels, autoflush=False)
        except (UserError, ValueError) as exc:
            self._die(f"cannot start the recording: {exc}")
            return False
        _CLAIMED.add(path)
        self._header_bytes = self.writer.bytes_written
        self.paths.append(path)
        self.ctx.report("recording", path=str(path), segment=len(self.paths) - 1, rate=rate, channels=channels)
        return True

    def _die(self, why: str) -> None:
        self.dead = True
        self.writer = None
        self.ctx.log.error("%s: recording stopped: %s", self.ctx.node, why)
        self.ctx.report("recording_stopped", error=why, paths=[str(p) for p in self.paths])

    async def _close_writer(self) -> None:
        async with self._lock:
            w, self.writer = self.writer, None
            if w is None:
                return
            try:
                await self._run(w.close)
            except UserError as exc:
                self.ctx.report("write_error", path=str(w.path), error=str(exc))
            self.ctx.report("recorded", path=str(w.path), samples=w.samples, events=w.events,
                            bytes=w.bytes_written, complete=w.failed is None)

    async def _run(self, fn: Any, *args: Any) -> Any:
        if self._pool is None:  # not started (direct use): write on the caller's thread
            return fn(*args)
        return await in_writer(self._pool, fn, *args)

    async def _flush(self, seal: bool) -> None:
        async with self._lock:
            w = self.writer
            if w is None:
                return
            if seal:
                w.seal()
            data = w.take_sealed()
            try:
                await self._run(w.write_sealed, data)
                if self.params.fsync_interval is not None and \
                        time.monotonic() - self._last_fsync >= self.params.fsync_interval:
                    self._last_fsync = time.monotonic()
                    await self._run(w.fsync)
            except UserError as exc:
                await self._write_failed(w, exc, len(data))

    async def _write_failed(self, w: RecordingWriter, exc: UserError, lost: int) -> None:
        self.writer = None
        await self._run(w.close)  # only closes the file: it stays readable up to its last whole chunk
        self.ctx.report("write_error", path=str(w.path), error=str(exc), bytes_lost=lost,
                        action=self.params.on_error)
        if self.params.on_error == "stop":
            self._die(str(exc))
            return
        if w.bytes_written <= self._header_bytes:
            # This segment never held data: it is only clutter, and a second one
            # in a row means the disk stays full, so rotating again is pointless.
            self._barren += 1
            try:
                w.path.unlink()
                self.paths.remove(w.path)
            except (OSError, ValueError):
                pass
            if self._barren >= 2:
                self._die(f"the disk stays full: {exc}")
                return
        else:
            self._barren = 0
        # Rotate: the next messages open a new segment (with the same rate and channels).
        self._reopen = (w.rate, w.channels, w.next_index)

    async def _flush_loop(self) -> None:
        while True:
            await self._dirty.wait()
            await asyncio.sleep(self.params.flush_interval)
            self._dirty.clear()
            await self._flush(seal=True)

    async def consume(self, port: str, topic: str, msg: Message) -> None:
        if not self.wants(topic):
            return
        if self.dead or self.done.is_set():
            self.dropped += 1
            return
        is_samples = isinstance(msg, SampleBlock)
        if is_samples and topic != self.params.samples_topic:
            if topic not in self._warned_topics:
                self._warned_topics.add(topic)
                self.ctx.log.warning("%s: sample blocks on topic %r are not recorded (only %r's are)",
                                     self.ctx.node, topic, self.params.samples_topic)
            self.dropped += 1
            return
        w = self.writer
        if w is not None and is_samples and (msg.rate != w.rate or msg.data.shape[1] != w.channels):
            self.ctx.log.info("%s: the stream changed to %s Hz x %d: new segment", self.ctx.node,
                              msg.rate, msg.data.shape[1])
            await self._close_writer()
            w = None
        if w is None:
            channels = msg.data.shape[1] if is_samples else (self._reopen[1] if self._reopen else 4)
            if not self._open(msg.rate, channels):
                self.dropped += 1
                return
            self._reopen = None
            w = self.writer
            assert w is not None
        try:
            if is_samples:
                self._append(w, msg)
            elif msg.index / msg.rate * w.rate < (self._end if self._end is not None else float("inf")):
                w.event(msg, topic)
                self.events += 1
            else:
                self.dropped += 1
        except ValueError as exc:  # e.g. a block overlapping what is recorded: report, keep going
            self.dropped += 1
            self.ctx.report("record_refused", topic=topic, index=msg.index, error=str(exc))
        self._dirty.set()
        if w.sealed_bytes or w.pending_bytes >= self.params.max_buffer:
            # A chunk is sealed (0.1 s of samples): write it before taking more, so
            # that what a crash can lose stays bounded whatever the stream's speed.
            await self._flush(seal=w.pending_bytes >= self.params.max_buffer)
        if self._end is not None and w.next_index is not None and w.next_index >= self._end:
            await self._flush(seal=True)
            self.done.set()
            self.ctx.report("recording_done", path=str(w.path), samples=w.samples)

    def _append(self, w: RecordingWriter, block: SampleBlock) -> None:
        if self._end is None and self.params.duration is not None:
            self._end = block.index + int(round(self.params.duration * block.rate))
        data = block.data
        if self._end is not None and block.end > self._end:
            data = data[: max(0, self._end - block.index)]
        if data.shape[0]:
            w.append(np.asarray(data), index=block.index)
            self.samples += data.shape[0]

    def publish_status(self, msg: Message) -> None:
        w = self.writer
        if self.wants_status and w is not None and not self.dead:
            try:
                w.event(msg, "status")
                self._dirty.set()
            except (ValueError, UserError):
                pass
