"""The serial ADC protocol, sans-I/O: COBS-framed binary frames, and a text line mode.

Nothing here touches a port, a clock or the event loop: the parsers are fed
whatever bytes arrived (any split, one byte or a megabyte at a time) and return
what they decoded, so the same code runs under the ``serial`` stage, the
device emulator, the tests and the benchmark. ``docs/serial-protocol.md`` is
the specification for firmware authors; this module is its reference
implementation, and the constants below are the ones that page names.

Binary frame (before COBS; all fields little-endian)::

    offset  size  field
    0       1     type      0x01 = samples (other values: reserved, skipped)
    1       1     format    bytes per value: 2 = int16, 3 = int24, 4 = int32 (two's complement)
    2       1     channels  values per sample (4 for the pad)
    3       1     n         samples in this frame (1..255)
    4       4     seq       u32: sequence number of the frame's first sample, mod 2**32
    8       n*channels*format   values, sample-major: s0c0 s0c1 .. s0c3 s1c0 ..
    end-4   4     crc       CRC-32 (IEEE 802.3, as zlib/binascii.crc32) of bytes 0..end-5

``seq`` counts *samples*, not frames, so a gap is measured in samples exactly
whatever the frame size, and frames may vary in length. The frame is COBS
encoded and followed by one 0x00 delimiter; empty frames (0x00 0x00) are
idle filler and ignored. A frame is at most :data:`MAX_FRAME` bytes decoded.

Line mode: one sample per line, ``v1,v2,v3,v4`` (commas, tabs, spaces or
semicolons between values), ``\\r\\n`` or ``\\n``; an optional leading unsigned
integer counter (``seq,v1,v2,v3,v4``, +1 per line, mod 2**32) enables gap
detection; lines starting with ``#`` are comments.

Never a silent stitch: a corrupted frame is counted (``ParserStats.reasons``)
and dropped, the parser resynchronises at the next delimiter, and the samples
it carried show up as a :class:`SeqGap` before the next good frame (their
count comes from the sequence numbers, not from guessing).
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass, field
from typing import Union

import numpy as np

# ------------------------------------------------------------------ constants

FRAME_SAMPLES = 0x01
#: format byte -> numpy dtype of the decoded values (int24 is widened to int32).
FORMATS: dict[int, np.dtype] = {2: np.dtype("<i2"), 3: np.dtype("<i4"), 4: np.dtype("<i4")}
HEADER = struct.Struct("<BBBBI")  # type, format, channels, n, seq
HEADER_SIZE = HEADER.size  # 8
CRC_SIZE = 4
MAX_SAMPLES = 255
#: Longest frame before COBS encoding (header + values + CRC). Bounds every buffer.
MAX_FRAME = 4096
#: Longest COBS-encoded frame (one overhead byte per 254, plus the first code byte).
MAX_ENCODED = MAX_FRAME + MAX_FRAME // 254 + 1
SEQ_MOD = 1 << 32
#: A sequence step at or beyond this (mod 2**32) is a step *backwards*: the
#: device restarted (or re-sent), never a gap of more than 2.5 days at 10 kHz.
SEQ_BACKWARDS = 1 << 31
#: CRC-32 of b"123456789": the check value firmware authors test against.
CRC_CHECK = 0xCBF43926
#: Longest accepted text line (bytes, without the newline).
MAX_LINE = 256

#: Corrupt-frame reasons (keys of ``ParserStats.reasons``), documented in docs/serial-protocol.md.
BINARY_REASONS = ("cobs", "short", "crc", "length", "oversize")
LINE_REASONS = ("fields", "value", "oversize")


def crc32(data: bytes | bytearray | memoryview) -> int:
    """The frame CRC: CRC-32/ISO-HDLC (poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF)."""
    return binascii.crc32(data) & 0xFFFFFFFF


# ------------------------------------------------------------------------ COBS
#
# Implemented here rather than taken from the `cobs` package: measured on
# typical 10-sample frames (93 bytes, small signed values, so many zero bytes),
# this decoder takes ~4 us per frame, i.e. 0.4 % of a core at 1000 frames/s;
# the C extension is ~0.3 us, a saving that does not pay for a compiled
# dependency. Both give identical bytes (checked against it while writing this).


class CobsError(ValueError):
    """Invalid COBS data (a zero byte inside, or a code byte running past the end)."""


def cobs_encode(data: bytes | bytearray | memoryview) -> bytes:
    """COBS-encode ``data`` (no delimiter added). Canonical form, as the reference C code.

    Each run of non-zero bytes becomes a code byte (run length + 1) and the run;
    a zero is implied after every block except one of code 0xFF (254 bytes
    with no zero after them) and the last one.
    """
    out = bytearray()
    parts = bytes(data).split(b"\x00")
    last = len(parts) - 1
    for k, chunk in enumerate(parts):
        while len(chunk) >= 254:
            out.append(0xFF)
            out += chunk[:254]
            chunk = chunk[254:]
            if not chunk and k == last:
                return bytes(out)  # ends on a full block: no trailing 0x01
        out.append(len(chunk) + 1)
        out += chunk
    return bytes(out)


def cobs_decode(src: bytes | bytearray | memoryview) -> bytes:
    """Decode one COBS frame (without its delimiter); :class:`CobsError` if invalid."""
    out = bytearray()
    i, n = 0, len(src)
    while i < n:
        code = src[i]
        j = i + code
        if code == 0 or j > n:
            raise CobsError("zero byte inside a frame" if code == 0 else "code byte runs past the frame")
        out += src[i + 1 : j]
        if code != 0xFF and j < n:
            out.append(0)
        i = j
    return bytes(out)


# -------------------------------------------------------------------- encoding


def value_range(fmt: int) -> tuple[int, int]:
    """The (min, max) raw count a value of ``fmt`` bytes can carry."""
    bits = 8 * fmt
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def frame_body(seq: int, samples: np.ndarray, fmt: int = 2, channels: int | None = None) -> bytes:
    """One frame before COBS: header, values, CRC. ``samples`` is (n, channels) integer counts.

    Values outside the format's range raise (quantise with :func:`quantize` first).
    ``channels`` overrides the header's channel count (the emulator's fault injection).
    """
    if fmt not in FORMATS:
        raise ValueError(f"format must be one of {sorted(FORMATS)}, got {fmt}")
    s = np.asarray(samples)
    if s.ndim != 2 or not 1 <= s.shape[0] <= MAX_SAMPLES:
        raise ValueError(f"samples must be (n, channels) with 1 <= n <= {MAX_SAMPLES}, got {s.shape}")
    lo, hi = value_range(fmt)
    if s.size and (s.min() < lo or s.max() > hi):
        raise ValueError(f"a value is outside the {8 * fmt}-bit range")
    if fmt == 3:
        payload = np.ascontiguousarray(s, dtype="<i4").view(np.uint8).reshape(-1, 4)[:, :3].tobytes()
    else:
        payload = np.ascontiguousarray(s, dtype=FORMATS[fmt]).tobytes()
    ch = s.shape[1] if channels is None else channels
    body = HEADER.pack(FRAME_SAMPLES, fmt, ch, s.shape[0], seq % SEQ_MOD) + payload
    if len(body) + CRC_SIZE > MAX_FRAME:
        raise ValueError(f"frame of {len(body) + CRC_SIZE} bytes exceeds MAX_FRAME={MAX_FRAME}")
    return body + struct.pack("<I", crc32(body))


def encode_frame(seq: int, samples: np.ndarray, fmt: int = 2) -> bytes:
    """One frame as it goes on the wire: COBS(body) followed by the 0x00 delimiter."""
    return cobs_encode(frame_body(seq, samples, fmt)) + b"\x00"


def quantize(volts: np.ndarray, scale: float, offset: float = 0.0, fmt: int = 2) -> np.ndarray:
    """Volts -> counts as an ADC does: ``round((v - offset) / scale)``, clipped to the format's range."""
    lo, hi = value_range(fmt)
    counts = np.rint((np.asarray(volts, dtype=np.float64) - offset) / scale)
    return np.clip(counts, lo, hi).astype(np.int64)


def encode_lines(values: np.ndarray, seq: int | None = None, decimals: int = 6) -> bytes:
    """Samples as text lines ``[seq,]v1,v2,v3,v4\\n`` (values as given: volts or counts)."""
    v = np.asarray(values, dtype=np.float64)
    fmt = ",".join([f"%.{decimals}f"] * v.shape[1])
    if seq is not None:
        counters = (seq + np.arange(v.shape[0])) % SEQ_MOD
        rows = [f"{c}," + fmt % tuple(r) for c, r in zip(counters.tolist(), v.tolist())]
    else:
        rows = [fmt % tuple(r) for r in v.tolist()]
    return ("\n".join(rows) + "\n").encode("ascii") if rows else b""


# --------------------------------------------------------------------- parsing


@dataclass(slots=True)
class Samples:
    """Decoded samples: ``raw`` is (n, channels), int counts (binary) or float64 (line mode).

    ``seq`` is the first sample's sequence number (None for lines without a counter).
    """

    seq: int | None
    raw: np.ndarray

    @property
    def n(self) -> int:
        return int(self.raw.shape[0])


@dataclass(slots=True)
class SeqGap:
    """``missing`` samples were lost just before sequence number ``seq`` (the next Samples)."""

    missing: int
    seq: int


@dataclass(slots=True)
class SeqReset:
    """The sequence stepped backwards (``seq`` where ``expected`` was due): the device restarted.

    How many samples were lost is not known from the stream; the next Samples follow.
    """

    seq: int
    expected: int


@dataclass(slots=True)
class ChannelMismatch:
    """The device sends ``channels`` values per sample, not the configured number."""

    channels: int


Item = Union[Samples, SeqGap, SeqReset, ChannelMismatch]


@dataclass
class ParserStats:
    """Counters of everything a parser saw. Every byte ends up in exactly one place.

    ``frames`` good frames (lines), ``samples`` the samples they carried;
    ``corrupt`` rejected frames (lines), broken down in ``reasons`` (see
    :data:`BINARY_REASONS`, :data:`LINE_REASONS`); ``unknown`` valid frames of
    a type/format this version does not know (skipped); ``comments`` ``#``
    lines; ``mismatched`` valid frames with another channel count;
    ``presync`` an invalid first piece after a (re)start, i.e. the tail of a
    frame that was under way when the port was opened (not corrupt); ``gaps``
    and ``missing`` the sequence gaps and the samples they lost; ``resets``
    backward steps of the sequence; ``since_good`` corrupt frames since the
    last good one (what the wrong-baud detector watches) and
    ``bytes_since_good``, the bytes fed since the last ``feed()`` that
    decoded a good one.
    """

    bytes: int = 0
    frames: int = 0
    samples: int = 0
    corrupt: int = 0
    reasons: dict[str, int] = field(default_factory=dict)
    unknown: int = 0
    comments: int = 0
    mismatched: int = 0
    presync: int = 0
    gaps: int = 0
    missing: int = 0
    resets: int = 0
    since_good: int = 0
    bytes_since_good: int = 0

    def reject(self, reason: str) -> None:
        self.corrupt += 1
        self.since_good += 1
        self.reasons[reason] = self.reasons.get(reason, 0) + 1

    def good(self, n: int) -> None:
        self.frames += 1
        self.samples += n
        self.since_good = 0
        self.bytes_since_good = 0

    def as_dict(self) -> dict[str, object]:
        d = dict(vars(self))
        d["reasons"] = dict(self.reasons)
        return d


class _SeqTracker:
    """The expected next sequence number, and what a received one means."""

    __slots__ = ("expected",)

    def __init__(self) -> None:
        self.expected: int | None = None

    def check(self, seq: int, n: int, stats: ParserStats, out: list[Item]) -> bool:
        """Append a SeqGap/SeqReset if ``seq`` is not the expected one; True if contiguous."""
        exp = self.expected
        self.expected = (seq + n) % SEQ_MOD
        if exp is None or seq == exp:
            return exp is not None
        step = (seq - exp) % SEQ_MOD
        if step < SEQ_BACKWARDS:
            stats.gaps += 1
            stats.missing += step
            out.append(SeqGap(step, seq))
        else:
            stats.resets += 1
            out.append(SeqReset(seq, exp))
        return False


class _Run:
    """Consecutive contiguous frames of one format, joined into one Samples at the end."""

    __slots__ = ("seq", "fmt", "parts", "n")

    def __init__(self) -> None:
        self.seq: int | None = None
        self.fmt = 0
        self.parts: list[bytes] = []
        self.n = 0

    def flush(self, out: list[Item], channels: int) -> None:
        if not self.parts:
            return
        raw = b"".join(self.parts)
        if self.fmt == 3:  # int24: widen to int32 with sign extension
            b = np.frombuffer(raw, np.uint8).reshape(-1, 3)
            wide = np.empty((b.shape[0], 4), np.uint8)
            wide[:, :3] = b
            wide[:, 3] = np.where(b[:, 2] & 0x80, 0xFF, 0x00)
            vals = wide.view("<i4").reshape(-1)
        else:
            vals = np.frombuffer(raw, FORMATS[self.fmt])
        out.append(Samples(self.seq, vals.reshape(-1, channels)))
        self.parts = []
        self.n = 0
        self.seq = None


class _Parser:
    """What both parsers share: counters, the byte buffer, sequence tracking, resync."""

    def __init__(self, channels: int):
        self.channels = channels
        self.stats = ParserStats()
        self._buf = b""
        self._skipping = False  # inside an oversize frame/line: drop up to the next delimiter
        self._synced = False  # False until the first delimiter after a (re)start
        self._seq = _SeqTracker()

    @property
    def expected_seq(self) -> int | None:
        return self._seq.expected

    @expected_seq.setter
    def expected_seq(self, value: int | None) -> None:
        self._seq.expected = None if value is None else value % SEQ_MOD

    def reset(self) -> None:
        """Start over on a new connection: drop buffered bytes, resynchronise.

        The sequence tracking and the counters carry on, so the first frame
        after a reconnect is checked against the last one before it.
        """
        self._buf = b""
        self._skipping = False
        self._synced = False

    def _reject(self, reason: str) -> None:
        # The first piece after a (re)start is usually the tail of a frame that
        # was under way when the port was opened: expected, so not "corrupt".
        if self._synced:
            self.stats.reject(reason)
        else:
            self.stats.presync += 1


class FrameParser(_Parser):
    """Incremental decoder of the binary protocol: ``feed(bytes) -> [Item]``.

    Frames are checked in this order: COBS ("cobs"), at least a header and a
    CRC ("short"), the CRC ("crc"), then the header: a valid frame of an
    unknown type or format is skipped (``unknown``, room for later frame
    types), one whose length disagrees with its header is corrupt
    ("length"), one with another channel count yields :class:`ChannelMismatch`.
    Bytes without a delimiter for longer than a frame can be are dropped as
    one "oversize" frame, up to the next delimiter; so memory stays bounded
    and garbage never blocks the next frame.
    """

    def __init__(self, channels: int = 4):
        super().__init__(channels)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Item]:
        st = self.stats
        st.bytes += len(data)
        st.bytes_since_good += len(data)
        out: list[Item] = []
        if b"\x00" not in data:
            self._buf += data
            self._check_oversize()
            return out
        pieces = (self._buf + data).split(b"\x00")
        self._buf = pieces.pop()
        run = _Run()
        for piece in pieces:
            if self._skipping:  # the tail of an oversize frame, already counted
                self._skipping = False
                continue
            if piece:
                self._frame(piece, run, out)
            self._synced = True
        run.flush(out, self.channels)
        self._check_oversize()
        return out

    def _check_oversize(self) -> None:
        if len(self._buf) > MAX_ENCODED:
            self._buf = b""
            self._synced = True  # longer than any frame: garbage, not the tail of one
            if not self._skipping:
                self._skipping = True
                self._reject("oversize")

    def _frame(self, piece: bytes, run: _Run, out: list[Item]) -> None:
        st = self.stats
        if len(piece) > MAX_ENCODED:
            self._reject("oversize")
            return
        try:
            frame = cobs_decode(piece)
        except CobsError:
            self._reject("cobs")
            return
        size = len(frame)
        if size < HEADER_SIZE + CRC_SIZE:
            self._reject("short")
            return
        (crc,) = struct.unpack_from("<I", frame, size - CRC_SIZE)
        if binascii.crc32(memoryview(frame)[: size - CRC_SIZE]) != crc:
            self._reject("crc")
            return
        ftype, fmt, ch, n, seq = HEADER.unpack_from(frame)
        if ftype != FRAME_SAMPLES or fmt not in FORMATS:
            st.unknown += 1
            st.since_good = 0  # a valid frame: the link itself is fine
            return
        if n == 0 or size != HEADER_SIZE + n * ch * fmt + CRC_SIZE:
            self._reject("length")
            return
        if ch != self.channels:
            run.flush(out, self.channels)
            st.mismatched += 1
            st.since_good = 0
            self._seq.expected = (seq + n) % SEQ_MOD
            out.append(ChannelMismatch(ch))
            return
        if run.parts and (seq != self._seq.expected or fmt != run.fmt):
            run.flush(out, self.channels)  # before any gap item: items stay in stream order
        self._seq.check(seq, n, st, out)
        if not run.parts:
            run.seq, run.fmt = seq, fmt
        run.parts.append(frame[HEADER_SIZE : size - CRC_SIZE])
        run.n += n
        st.good(n)


_SEP = (b"\t", b";", b" ")


class LineParser(_Parser):
    """Incremental decoder of line mode: ``feed(bytes) -> [Item]`` (raw values as float64).

    A line has ``channels`` numbers, or a counter and ``channels`` numbers;
    which of the two is fixed by the first good line. Anything else is corrupt
    ("fields": wrong count, "value": not a finite number or a bad counter,
    "oversize": longer than :data:`MAX_LINE`). ``mismatch_lines`` consecutive
    numeric lines with one other count yield :class:`ChannelMismatch`.
    """

    def __init__(self, channels: int = 4, mismatch_lines: int = 8):
        super().__init__(channels)
        self.mismatch_lines = mismatch_lines
        self._with_seq: bool | None = None
        self._other = (0, 0)  # (field count, consecutive lines) of numeric lines of a wrong count

    def feed(self, data: bytes | bytearray | memoryview) -> list[Item]:
        st = self.stats
        st.bytes += len(data)
        st.bytes_since_good += len(data)
        out: list[Item] = []
        if b"\n" not in data:
            self._buf += data
            self._check_oversize()
            return out
        lines = (self._buf + data).split(b"\n")
        self._buf = lines.pop()
        if self._skipping:
            self._skipping = False
            lines = lines[1:]
        if lines and self._synced and self._with_seq is not None:
            fast = self._fast(lines)
            if fast is not None:
                out.append(fast)
                self._check_oversize()
                return out
        rows: list[list[float]] = []
        seq0: int | None = None
        for line in lines:
            got = self._line(line)
            self._synced = True
            if got is None:
                continue
            if isinstance(got, ChannelMismatch):
                self._flush(rows, seq0, out)
                rows = []
                out.append(got)
                continue
            vals, seq = got
            if seq is not None:
                if rows and seq != self._seq.expected:
                    self._flush(rows, seq0, out)  # before the gap item: stream order
                    rows = []
                self._seq.check(seq, 1, st, out)
            if not rows:
                seq0 = seq
            rows.append(vals)
            st.good(1)
        self._flush(rows, seq0, out)
        self._check_oversize()
        return out

    def _fast(self, lines: list[bytes]) -> Samples | None:
        """Every line plain and in sequence: all of them parsed in one numpy call.

        The common case at 10 kHz, ~5x cheaper than line by line. Anything
        unusual (a comment, another separator, a bad value, a gap) returns
        None, and the line-by-line path, the reference, handles the chunk.
        """
        k = self.channels + (1 if self._with_seq else 0)
        if max(map(len, lines)) > MAX_LINE or any(line.count(b",") != k - 1 for line in lines):
            return None
        fields = b",".join(lines).split(b",")
        try:
            vals = np.array(fields, dtype=np.float64).reshape(len(lines), k)
        except ValueError:
            return None
        if not np.isfinite(vals).all():
            return None
        seq = None
        if self._with_seq:
            counters = vals[:, 0]
            if counters.max() >= 2.0**53 or not all(f.isdigit() for f in fields[0::k]):
                return None
            c = counters.astype(np.int64) % SEQ_MOD
            if int(c[0]) != self._seq.expected or (c.size > 1 and not np.all(np.diff(c) % SEQ_MOD == 1)):
                return None
            self._seq.expected = (int(c[-1]) + 1) % SEQ_MOD
            seq = int(c[0])
            vals = vals[:, 1:]
        st, n = self.stats, len(lines)
        st.frames += n
        st.samples += n
        st.since_good = st.bytes_since_good = 0
        self._other = (0, 0)
        return Samples(seq, np.ascontiguousarray(vals))

    def _flush(self, rows: list[list[float]], seq0: int | None, out: list[Item]) -> None:
        if rows:
            out.append(Samples(seq0, np.array(rows, dtype=np.float64)))

    def _check_oversize(self) -> None:
        if len(self._buf) > MAX_LINE:
            self._buf = b""
            self._synced = True
            if not self._skipping:
                self._skipping = True
                self._reject("oversize")

    def _line(self, line: bytes) -> tuple[list[float], int | None] | ChannelMismatch | None:
        """One line -> (values, counter), a ChannelMismatch, or None (skipped or corrupt)."""
        st, ch = self.stats, self.channels
        line = line.strip()
        if not line:
            return None
        if line[:1] == b"#":
            st.comments += 1
            return None
        if len(line) > MAX_LINE:
            self._reject("oversize")
            return None
        for sep in _SEP:
            if sep in line:
                line = line.replace(sep, b",")
        fields = [f for f in line.split(b",") if f]
        try:
            nums = [float(f) for f in fields]
        except ValueError:
            self._reject("value")
            return None
        if not all(math.isfinite(v) for v in nums):
            self._reject("value")
            return None
        k = len(fields)
        allowed = {None: (ch, ch + 1), True: (ch + 1,), False: (ch,)}[self._with_seq]
        if k not in allowed:
            self._reject("fields")
            # A device steadily sending another number of values is a config mismatch, not noise.
            count, run = self._other
            run = run + 1 if count == k else 1
            self._other = (k, run)
            if k not in (ch, ch + 1) and run >= self.mismatch_lines:
                self._other = (k, 0)
                st.mismatched += 1
                return ChannelMismatch(k)
            return None
        self._other = (0, 0)
        seq = None
        if k == ch + 1:
            if not fields[0].isdigit():  # a counter is an unsigned decimal integer
                self._reject("value")
                return None
            seq = int(fields[0]) % SEQ_MOD
            nums = nums[1:]
        if self._with_seq is None:
            self._with_seq = seq is not None
        return nums, seq


# ---------------------------------------------------------------- stream index


@dataclass(slots=True)
class Placed:
    """Samples given their stream index: ``raw[0]`` is sample ``index``.

    ``gap`` samples are missing just before (the index already skips them);
    ``reason`` says why ("seq": sequence numbers skipped, i.e. corrupt or lost
    frames; "reset": the device's counter jumped; "reconnect": the device was
    away), ``exact`` whether the count comes from sequence numbers (True) or
    from the wall clock (False); ``seq`` is the device's sequence number of
    ``raw[0]`` (None in line mode without a counter).
    """

    index: int
    raw: np.ndarray
    gap: int = 0
    reason: str = ""
    exact: bool = True
    seq: int | None = None


class IndexClock:
    """Turns parser items into stream sample indices, so that time stays the sample index.

    Pure: the caller passes ``now`` (monotonic seconds, when the bytes were read).

    * The first sample ever is index 0; then the index advances by the samples
      received plus every gap.
    * A sequence gap counts exactly: the device's counter is the best clock
      there is. A step backwards (see :data:`SEQ_BACKWARDS`) is a device
      restart: how much was lost is then estimated from the wall clock. A
      forward jump is never second-guessed against the wall clock, because
      the first frames after opening a port may be a backlog of any age
      (what the device or the kernel buffered while nobody read), so that a
      long gap right after them is real; and a wrong guess would glue samples
      together, while trusting a bogus jump only leaves a hole. (The one
      forward jump that is not a gap, a device restarting with a random
      counter without ever disconnecting, is taken as one.)
    * After :meth:`resume` (a reconnect, a restart of the stage) the gap is the
      wall-clock time since the last sample arrived, minus the samples now
      arriving; if the sequence numbers tell a count within ``tolerance`` of
      that (within ``tolerance`` of the wall gap plus ``slack`` seconds: the
      device kept counting while unplugged from us), the exact count wins.
    * Every discontinuity is reported (``reason``), even one of 0 samples (a
      device that restarted within the same read), so none passes silently.
    """

    def __init__(self, rate: float, slack: float = 0.25, tolerance: float = 0.25):
        self.rate = float(rate)
        self.slack = slack
        self.tolerance = tolerance
        self.next_index = 0
        self.last_arrival: float | None = None
        self.resuming = False

    def resume(self) -> None:
        """The next samples come after a disconnect: their gap is measured by the wall clock."""
        self.resuming = True

    def wall_gap(self, now: float, n: int) -> int:
        """Samples that would have been taken since the last arrival, besides the ``n`` arriving."""
        if self.last_arrival is None:
            return 0
        return max(0, int(round((now - self.last_arrival) * self.rate)) - n)

    def place(self, items: list[Item], now: float) -> tuple[list[Placed], ChannelMismatch | None]:
        placed: list[Placed] = []
        mismatch: ChannelMismatch | None = None
        note: SeqGap | SeqReset | None = None
        for it in items:
            if isinstance(it, (SeqGap, SeqReset)):
                note = it
            elif isinstance(it, ChannelMismatch):
                mismatch = it
            else:
                placed.append(self._place(it, note, now))
                note = None
        return placed, mismatch

    def _place(self, s: Samples, note: SeqGap | SeqReset | None, now: float) -> Placed:
        n = s.n
        gap, reason, exact = 0, "", True
        if self.resuming and self.last_arrival is not None:
            wall = self.wall_gap(now, n)
            if s.seq is not None and not isinstance(note, SeqReset):
                counted = note.missing if isinstance(note, SeqGap) else 0
                if abs(counted - wall) <= self.tolerance * wall + self.slack * self.rate:
                    wall, exact = counted, True
                else:
                    exact = False
            else:
                exact = False
            gap, reason = wall, "reconnect"
        elif isinstance(note, SeqGap):
            gap, reason = note.missing, "seq"
        elif isinstance(note, SeqReset):
            gap, reason, exact = self.wall_gap(now, n), "reset", False
        self.resuming = False
        index = self.next_index + gap
        self.next_index = index + n
        self.last_arrival = now
        return Placed(index, s.raw, gap, reason, exact, s.seq)

    def state(self) -> dict[str, object]:
        return {"next_index": self.next_index, "last_arrival": self.last_arrival}

    def restore(self, state: dict[str, object]) -> None:
        self.next_index = int(state["next_index"])  # type: ignore[arg-type]
        self.last_arrival = state.get("last_arrival")  # type: ignore[assignment]
        self.resume()
