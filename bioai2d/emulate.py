"""``bioai2d emulate-device``: a stand-in serial ADC on a pseudo-terminal.

It creates a pty pair, prints the slave's path (the "device" to give the
``serial`` stage as ``port``; ``--link`` also points a symlink at it, as
``/dev/serial/by-id/...`` would), and streams the pad simulator's output
(:class:`bioai2d.sensor.simulator.Simulation` playing a scenario in a loop;
or a recording, ``--input``) into it as frames of ``docs/serial-protocol.md``
(binary, or text lines), in real time. By default the counts are quantised as
the sensor profile's ADC would (its bits and range: int24 frames for the
packaged 24-bit one), which is also what the ``serial`` stage assumes by
default. Faults can be injected to watch the parser cope: dropped frames,
corrupted bytes, truncated frames, a wrong channel count, a wrong baud rate
(the bytes a UART reading at another rate would see), and unplugging.

The emulator behaves like a device: it never blocks on a slow reader. Its
output is written non-blocking; when the pty's buffer and its own
(:data:`MAX_PENDING`) are full, new frames are dropped (counted as
``overflow``), and the sequence numbers still advance, so the host sees a
gap, as it would with real hardware. That includes the time before anyone
opens the port: the host's first read is then a backlog followed by a gap.

:class:`DeviceStream` (signal -> wire bytes with faults) is pure and is what
the tests and the benchmark drive directly.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import signal
import sys
import time
import tty
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .errors import UserError
from .serialproto import MAX_SAMPLES, encode_lines, frame_body, cobs_encode, quantize

HELP = "stream simulated pad signals as serial frames into a pseudo-terminal (a stand-in device)"

#: The emulator's own output buffer beyond the pty's (16 KB on Linux): a
#: device's TX FIFO. Small, like a real one: a host that stalls for more than
#: ~0.3 s at 10 kHz loses frames, and sees them as a gap.
MAX_PENDING = 16 * 1024


#: The scenario streamed when neither --scenario nor --input is given (a source checkout's).
DEFAULT_SCENARIO = Path(__file__).resolve().parent.parent / "scenarios" / "demo.yaml"

#: What a DeviceStream reads: samples [i0, i1) of the signal, (i1 - i0, 4) volts.
Render = Callable[[int, int], np.ndarray]


def looped(signal: np.ndarray) -> Render:
    """A recording as an endless signal (played again from the start at its end)."""
    sig = np.asarray(signal, dtype=np.float64)
    return lambda i0, i1: sig[np.arange(i0, i1) % sig.shape[0]]


def simulated(profile: Any, scenario_path: Path, seed: int | None = None) -> Render:
    """The pad simulator (bioai2d.sensor.simulator) streaming ``scenario_path`` endlessly."""
    from .sensor.scenario import load_scenario
    from .sensor.simulator import Simulation

    sim = Simulation(profile, load_scenario(scenario_path), seed=seed, loop=True)
    return lambda i0, i1: sim.render(i0, i1)[0]


def adc_defaults(profile: Any) -> tuple[float, float, int]:
    """(volts per count, volts at count 0, bytes per value) of the profile's ADC.

    The ``serial`` stage takes the same defaults from the same profile, so an
    emulator and a stage left at their defaults agree on the scale.
    """
    lo, hi = (float(v) for v in profile.adc.range)
    bits = int(profile.adc.bits)
    return (hi - lo) / 2.0**bits, (hi + lo) / 2.0, 2 if bits <= 16 else 3 if bits <= 24 else 4


# ------------------------------------------------------------------- faults


def uart_misread(data: bytes, ratio: float) -> bytes:
    """The bytes a UART sampling at ``ratio`` x the sender's baud rate reads from ``data``.

    8N1 frames (start bit 0, 8 data bits LSB first, stop bit 1), sent back to
    back. The receiver waits for a falling edge, checks the start bit at its
    middle, samples 8 data bits and the stop bit at its own bit period; a low
    stop bit is a framing error, which Linux delivers as a 0x00 byte.
    """
    if ratio == 1.0 or not data:
        return data
    bits = np.unpackbits(np.frombuffer(data, np.uint8)[:, None], axis=1, bitorder="little")
    frames = np.ones((len(data), 10), np.uint8)
    frames[:, 0] = 0
    frames[:, 1:9] = bits
    line = frames.reshape(-1)
    total = line.size
    tr = 1.0 / ratio  # the receiver's bit period, in sender bit periods
    zeros = np.flatnonzero(line == 0)
    offsets = (np.arange(1, 10) + 0.5) * tr
    out = bytearray()
    pos = 0.0
    while True:
        k = int(np.searchsorted(zeros, math.ceil(pos)))
        if k == zeros.size:
            break
        start = int(zeros[k])
        if start + 9.5 * tr >= total:
            break
        if line[int(start + 0.5 * tr)] != 0:  # a glitch, not a start bit
            pos = start + 1
            continue
        s = line[(start + offsets).astype(np.int64)]
        byte = int(np.packbits(s[:8], bitorder="little")[0])
        out.append(byte if s[8] else 0)
        pos = start + 9.5 * tr
    return bytes(out)


@dataclass
class Faults:
    """What to break. Probabilities are per byte (corrupt) or per frame (truncate)."""

    drop_every: int = 0  # skip every Nth frame (the sequence still advances)
    corrupt: float = 0.0  # replace each byte by another with this probability
    truncate: float = 0.0  # cut a frame short (its tail and delimiter lost) with this probability
    channels: int | None = None  # claim (and send) this many channels instead of 4
    baud_ratio: float = 1.0  # the host reads at this multiple of the device's baud rate
    seed: int = 0


@dataclass
class StreamStats:
    frames: int = 0  # frames (lines) generated, including dropped ones
    samples: int = 0
    dropped: int = 0  # by drop_every
    truncated: int = 0
    corrupted_bytes: int = 0
    overflow: int = 0  # frames lost because nobody read (see MAX_PENDING)
    bytes: int = 0  # bytes written
    max_late: float = 0.0  # s: the most this process fell behind its schedule (CPU starvation, not the host)


class DeviceStream:
    """Signal (volts) -> wire bytes, ``frame`` samples per frame, with injected faults.

    ``signal`` is an (n, 4) array (looped) or a :data:`Render` function.
    Pure: no I/O and no clock; :meth:`next_frames` returns the bytes of the
    next ``k`` frames. Binary frames carry ``seq`` = the first sample's
    sequence number; line mode optionally a leading counter.
    """

    def __init__(
        self,
        signal: np.ndarray | Render,
        *,
        mode: str = "binary",
        frame: int = 10,
        fmt: int = 2,
        scale: float = 1e-4,
        offset: float = 0.0,
        line_counter: bool = False,
        line_counts: bool = False,
        decimals: int = 6,
        start_seq: int = 0,
        faults: Faults | None = None,
    ):
        if not callable(signal):
            sig = np.asarray(signal, dtype=np.float64)
            if sig.ndim != 2 or sig.shape[1] != 4 or sig.shape[0] == 0:
                raise UserError(f"emulate-device: the signal must be (n, 4) volts, got {sig.shape}")
            signal = looped(sig)
        if mode not in ("binary", "line"):
            raise UserError(f"emulate-device: mode must be binary or line, got {mode!r}")
        if not 1 <= frame <= MAX_SAMPLES:
            raise UserError(f"emulate-device: samples per frame must be 1..{MAX_SAMPLES}, got {frame}")
        self.render = signal
        self.mode, self.frame, self.fmt = mode, frame, fmt
        self.scale, self.offset = scale, offset
        self.line_counter, self.line_counts, self.decimals = line_counter, line_counts, decimals
        self.seq = start_seq
        self.pos = 0
        self.faults = faults or Faults()
        self.stats = StreamStats()
        self._rng = np.random.default_rng(self.faults.seed)

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` samples of the signal, volts."""
        out = self.render(self.pos, self.pos + n)
        self.pos += n
        return out

    def _channels(self, v: np.ndarray) -> np.ndarray:
        k = self.faults.channels
        if k is None or k == v.shape[1]:
            return v
        if k < v.shape[1]:
            return v[:, :k]
        return np.concatenate([v, np.zeros((v.shape[0], k - v.shape[1]))], axis=1)

    def next_frames(self, k: int) -> bytes:
        f, st = self.faults, self.stats
        parts: list[bytes] = []
        for _ in range(k):
            volts = self._channels(self.take(self.frame))
            seq = self.seq
            self.seq += self.frame
            st.frames += 1
            st.samples += self.frame
            if f.drop_every and st.frames % f.drop_every == 0:
                st.dropped += 1
                continue
            if self.mode == "binary":
                counts = quantize(volts, self.scale, self.offset, self.fmt)
                wire = cobs_encode(frame_body(seq, counts, self.fmt)) + b"\x00"
            else:
                vals = quantize(volts, self.scale, self.offset, 4) if self.line_counts else volts
                wire = encode_lines(vals, seq if self.line_counter else None,
                                    0 if self.line_counts else self.decimals)
            if f.truncate and self._rng.random() < f.truncate:
                st.truncated += 1
                wire = wire[: int(self._rng.integers(1, len(wire)))]
            parts.append(wire)
        data = b"".join(parts)
        if f.corrupt and data:
            buf = np.frombuffer(data, np.uint8).copy()
            hit = self._rng.random(buf.size) < f.corrupt
            buf[hit] ^= self._rng.integers(1, 256, int(hit.sum()), dtype=np.uint8)
            st.corrupted_bytes += int(hit.sum())
            data = buf.tobytes()
        if f.baud_ratio != 1.0:
            data = uart_misread(data, f.baud_ratio)
        return data


# ---------------------------------------------------------------------- pty


class PtyDevice:
    """A pty pair standing for a plugged-in device; ``--link`` points a symlink at its slave."""

    def __init__(self, link: Path | None = None):
        self.link = link
        # The slave end stays open here too, as a device's tty exists whether or
        # not a host has it open: writes never fail for want of a reader.
        self.master, self.slave = os.openpty()
        # Raw from the start, so the bytes pass unchanged even before the host
        # configures the port (no echo, no newline translation).
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        if link is not None:
            tmp = link.with_name(link.name + ".tmp")
            tmp.unlink(missing_ok=True)
            tmp.symlink_to(self.path)
            os.replace(tmp, link)  # atomic: a host resolving the link sees old or new, never none

    def write(self, data: bytes | bytearray) -> int:
        """Non-blocking write; bytes taken (0 when the pty's buffer is full)."""
        try:
            return os.write(self.master, data)
        except (BlockingIOError, InterruptedError):
            return 0
        except OSError:  # EIO: no reader end open right now
            return 0

    def unplug(self) -> None:
        """Close both ends: the host's next read sees end-of-file, as when a cable is pulled."""
        if self.link is not None:
            self.link.unlink(missing_ok=True)
        for fd in (self.master, self.slave):
            try:
                os.close(fd)
            except OSError:
                pass


# ---------------------------------------------------------------------- CLI


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--mode", choices=("binary", "line"), default="binary")
    p.add_argument("--rate", type=float, default=None,
                   help="sample rate, Hz (default: the profile's ADC rate, or the --input file's)")
    p.add_argument("--frame", type=int, default=10, help="samples per frame (binary) / per write (line)")
    p.add_argument("--format", type=int, choices=(2, 3, 4), default=None, dest="fmt",
                   help="bytes per value in binary frames: 2 int16, 3 int24, 4 int32 (default: fits the ADC's bits)")
    p.add_argument("--scale", type=float, default=None,
                   help="volts per count (default: the profile's ADC, (range high - low) / 2^bits)")
    p.add_argument("--offset", type=float, default=None, help="volts at count 0 (default: the ADC range's middle)")
    p.add_argument("--profile", metavar="P", help="sensor profile YAML (default: the packaged one)")
    p.add_argument("--line-counter", action="store_true", help="line mode: a leading sample counter per line")
    p.add_argument("--line-counts", action="store_true", help="line mode: integer counts instead of volts")
    p.add_argument("--scenario", metavar="S",
                   help="simulator scenario YAML, streamed in a loop (default: scenarios/demo.yaml)")
    p.add_argument("--input", metavar="CSV", help="stream this recording (looped) instead of the simulator")
    p.add_argument("--seed", type=int, default=None, help="override the scenario's seed")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: until SIGINT/SIGTERM)")
    p.add_argument("--start-seq", type=int, default=0, help="sequence number of the first sample")
    p.add_argument("--link", metavar="PATH", help="create a symlink PATH -> the pty (like /dev/serial/by-id/...)")
    p.add_argument("--path-file", metavar="FILE", help="write the pty's path to FILE")
    p.add_argument("--stats", metavar="FILE", help="write the stream's counters as JSON to FILE at exit")
    g = p.add_argument_group("faults")
    g.add_argument("--drop-every", type=int, default=0, metavar="N", help="drop every Nth frame")
    g.add_argument("--corrupt", type=float, default=0.0, metavar="P", help="corrupt each byte with probability P")
    g.add_argument("--truncate", type=float, default=0.0, metavar="P", help="cut each frame short with probability P")
    g.add_argument("--channels", type=int, default=None, metavar="K", help="send K channels instead of 4")
    g.add_argument("--baud-ratio", type=float, default=1.0, metavar="R",
                   help="deliver what a UART at R x the device's baud rate would read (e.g. 0.5)")
    g.add_argument("--unplug-every", type=float, default=0.0, metavar="S", help="unplug every S seconds")
    g.add_argument("--unplug-for", type=float, default=1.0, metavar="S", help="stay unplugged this long")
    g.add_argument("--replug-restarts", action="store_true",
                   help="on replug the device restarts its sequence at 0 (default: it kept counting)")
    g.add_argument("--fault-seed", type=int, default=0)


def _signal(args: argparse.Namespace, profile: Any) -> tuple[Render, float]:
    if args.input:
        from .csvio import read_csv

        rec = read_csv(Path(args.input))
        if args.rate is not None and not math.isclose(args.rate, rec.rate, rel_tol=1e-9):
            raise UserError(f"--rate {args.rate:g} differs from {args.input}'s rate {rec.rate:g} Hz")
        return looped(rec.data), float(rec.rate)
    scenario = Path(args.scenario) if args.scenario else DEFAULT_SCENARIO
    if not scenario.is_file():
        raise UserError(f"no scenario {scenario}: give --scenario S or --input CSV")
    if args.rate is not None and not math.isclose(args.rate, profile.adc.rate, rel_tol=1e-9):
        profile = profile.model_copy(update={"adc": profile.adc.model_copy(update={"rate": float(args.rate)})})
    return simulated(profile, scenario, args.seed), float(profile.adc.rate)


def _announce(dev: PtyDevice, args: argparse.Namespace) -> None:
    print(dev.path, flush=True)
    if args.path_file:
        Path(args.path_file).write_text(dev.path + "\n")


def run(args: argparse.Namespace) -> int:
    if not 0 <= args.corrupt <= 1 or not 0 <= args.truncate <= 1:
        raise UserError("--corrupt and --truncate are probabilities in [0, 1]")
    if args.baud_ratio <= 0:
        raise UserError("--baud-ratio must be positive")
    from .sensor.profile import default_profile, load_profile

    profile = load_profile(args.profile) if args.profile else default_profile()
    render, rate = _signal(args, profile)
    scale, offset, fmt = adc_defaults(profile)
    scale = scale if args.scale is None else args.scale
    offset = offset if args.offset is None else args.offset
    fmt = fmt if args.fmt is None else args.fmt
    if not (math.isfinite(rate) and rate > 0) or not scale > 0:
        raise UserError("--rate and --scale must be positive")
    faults = Faults(args.drop_every, args.corrupt, args.truncate, args.channels, args.baud_ratio, args.fault_seed)
    stream = DeviceStream(render, mode=args.mode, frame=args.frame, fmt=fmt, scale=scale,
                          offset=offset, line_counter=args.line_counter, line_counts=args.line_counts,
                          start_seq=args.start_seq, faults=faults)
    link = Path(args.link) if args.link else None
    if link is not None and not link.parent.is_dir():
        raise UserError(f"--link {link}: no such directory {link.parent}")
    stop = {"flag": False}

    def on_signal(signum: int, _frame: object) -> None:
        stop["flag"] = True

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    dev: PtyDevice | None = PtyDevice(link)
    _announce(dev, args)
    frame_s = stream.frame / rate
    t0 = time.monotonic()
    sent = 0  # frames generated so far
    out = bytearray()
    unplugs = 0
    plugged_at = unplugged_at = t0
    try:
        while not stop["flag"]:
            now = time.monotonic()
            if args.seconds and now - t0 >= args.seconds:
                break
            if args.unplug_every and dev is not None and now - plugged_at >= args.unplug_every:
                dev.unplug()
                dev, out, unplugged_at = None, bytearray(), now
                unplugs += 1
            if dev is None and now - unplugged_at >= args.unplug_for:
                if args.replug_restarts:
                    stream.seq = 0
                dev, plugged_at = PtyDevice(link), now
                _announce(dev, args)
            due = int((now - t0) / frame_s)
            if due > sent:
                stream.stats.max_late = max(stream.stats.max_late, (due - sent - 1) * frame_s)
                data = stream.next_frames(due - sent)  # the device samples whether or not anyone listens
                if dev is None or len(out) + len(data) > MAX_PENDING:
                    stream.stats.overflow += due - sent
                else:
                    out += data
                sent = due
            if out and dev is not None:
                n = dev.write(out)
                stream.stats.bytes += n
                del out[:n]
            wait = t0 + (sent + 1) * frame_s - time.monotonic()
            time.sleep(min(max(wait, 0.0002), 0.01))
    finally:
        if dev is not None:
            dev.unplug()
    stats = {**asdict(stream.stats), "rate": rate, "frame": stream.frame, "format": fmt, "scale": scale,
             "seconds": time.monotonic() - t0, "unplugs": unplugs}
    text = json.dumps(stats)
    print(text, file=sys.stderr, flush=True)
    if args.stats:
        Path(args.stats).write_text(text + "\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bioai2d.emulate`` (the same as ``bioai2d emulate-device``)."""
    ap = argparse.ArgumentParser(prog="bioai2d emulate-device", description=HELP)
    add_arguments(ap)
    try:
        return run(ap.parse_args(argv))
    except UserError as exc:
        for p in exc.problems:
            print(str(p), file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
