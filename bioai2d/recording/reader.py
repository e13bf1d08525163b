"""Read a native recording, up to the first damage, saying where it stopped.

The file is scanned once from the start (MCAP's summary is not needed and not
trusted: a killed recorder never wrote one). Each chunk is taken whole or not
at all: its CRC, its declared sizes and time range, and every record in it must
check out. At the first record that does not, the reader looks for the next
chunk that does (a chunk is self-checking: its CRC covers its records) and
resumes there, so one bad sector costs the chunks it hits (0.1 s each by
default), not the rest of the file. The samples lost in between become a gap
(:attr:`NativeRecording.gaps`, replayed as ``gap_before``), so every later
sample keeps its true time. :attr:`NativeRecording.damage` says at which byte
the first damage is and why (:attr:`NativeRecording.damages` lists every
damaged span), and a warning naming the file, the byte offset and the readable
time is logged. A file that ends without MCAP's data-end record and footer (the
writer was killed or is still writing) is reported the same way. Only damage
before the header (bad magic, a damaged ``bioai2d.recording`` metadata record)
leaves nothing readable: that raises :class:`~bioai2d.errors.InputError`.

Samples stay in the file until asked for: :attr:`NativeRecording.samples`
copies them out of a memory map once, :meth:`NativeRecording.read` copies a
range only.
"""

from __future__ import annotations

import json
import logging
import mmap
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from . import format as fmt
from . import mcap

log = logging.getLogger("bioai2d.recording")

_FOOTER_LEN = mcap.REC_HEAD + 20  # footer record: summary_start, summary_offset_start, crc


@dataclass(frozen=True)
class Damage:
    """Where reading stopped: the byte offset of the first bad record, why, and the readable span."""

    offset: int
    reason: str
    #: Seconds of samples read before it (their duration).
    t: float
    #: True if all samples, events and annotations were read (the damage is in the summary/footer).
    data_complete: bool = False
    #: Where reading resumed (the next intact chunk), or None if nothing after the damage was readable.
    resumed_at: int | None = None
    #: Samples known to be lost in the damaged span (0 where unknown: nothing was read after it).
    lost_samples: int = 0

    def __str__(self) -> str:
        tail = f" (resumed at byte {self.resumed_at}, {self.lost_samples} samples lost)" if self.resumed_at else ""
        return f"byte {self.offset}: {self.reason}{tail}"


class _Stop(Exception):
    def __init__(self, offset: int, reason: str, data_complete: bool = False):
        super().__init__(reason)
        self.offset, self.reason, self.data_complete = offset, reason, data_complete


def _decompress(compression: str, data: memoryview, size: int) -> bytes:
    if compression == "zstd":
        try:
            import zstandard  # optional: only files re-packed by other MCAP tools use it
        except ImportError:
            raise ValueError("chunk is zstd-compressed; install the 'zstandard' package to read it") from None
        return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
    if compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise ValueError("chunk is lz4-compressed; install the 'lz4' package to read it") from None
        return lz4.frame.decompress(bytes(data))
    raise ValueError(f"unknown chunk compression {compression!r}")


class NativeRecording:
    """A native recording opened by :func:`open_recording`.

    ``rate`` (Hz), ``channels``, ``profile`` (the sensor profile dict) and
    ``created`` come from the header. Samples: ``n`` rows, row 0 at stream index
    ``first_index``; ``t0`` is row 0's time in seconds on the source clock (as a
    CSV's first ``t``); ``gaps`` lists ``(row, missing)`` where the stream had
    samples missing before that row. ``annotations`` and ``events`` are sorted
    by time (stable). ``damage`` is None for an intact, finished file.
    """

    def __init__(self, path: str | Path):
        self.path = Path(path)
        self.rate = 0.0
        self.channels = 0
        self.profile: dict[str, Any] = {}
        self.created = ""
        self.library = ""
        self._t0 = 0.0
        self.first_index = 0
        self.n = 0
        self.gaps: list[tuple[int, int]] = []
        self.annotations: list[fmt.Annotation] = []
        self.events: list[fmt.Event] = []
        self.metadata: dict[str, dict[str, str]] = {}
        self.damage: Damage | None = None
        self.damages: list[Damage] = []
        self.complete = False
        self.skipped_messages = 0
        self._segments: list[tuple[Any, int, int]] = []  # (buffer, data offset, rows)
        self._samples: np.ndarray | None = None
        self._mm: mmap.mmap | None = None
        self._closed = False
        self._read()

    # ---------------------------------------------------------------- access

    @property
    def t0(self) -> float:
        return self._t0 + self.first_index / self.rate

    @property
    def duration(self) -> float:
        return self.n / self.rate

    @property
    def samples(self) -> np.ndarray:
        """All samples, (n, channels) float64, copied out of the file once (then cached)."""
        if self._samples is None:
            self._samples = self.read(0, self.n)
            self._release()
        return self._samples

    #: The name the replay and CSV readers use.
    data = samples

    def read(self, start: int, stop: int) -> np.ndarray:
        """Rows ``start:stop`` (clipped), copied into a new (m, channels) float64 array."""
        start, stop = max(0, start), min(self.n, stop)
        out = np.empty((max(0, stop - start), self.channels), dtype=np.float64)
        if self._samples is not None:
            out[:] = self._samples[start:stop]
            return out
        if self._closed:
            raise ValueError(f"{self.path}: the recording was closed before its samples were read")
        row = 0
        for buf, off, rows in self._segments:
            lo, hi = max(start, row), min(stop, row + rows)
            if lo < hi:
                vals = np.frombuffer(buf, dtype="<f8", count=(hi - lo) * self.channels,
                                     offset=off + (lo - row) * self.channels * 8)
                out[lo - start : hi - start] = vals.reshape(-1, self.channels)
            row += rows
            if row >= stop:
                break
        return out

    def annotations_of(self, kind: str) -> list[fmt.Annotation]:
        return [a for a in self.annotations if a.kind == kind]

    @property
    def pulses(self) -> np.ndarray:
        """Ground-truth pulses as an (n, 4) array of ``t, x, y, force``."""
        rows = [[a.fields[k] for k in fmt.ANNOTATION_FIELDS["pulse"]] for a in self.annotations_of("pulse")]
        return np.array(rows, dtype=np.float64).reshape(-1, 4)

    @property
    def gestures(self) -> list[dict[str, Any]]:
        return [dict(a.fields) for a in self.annotations_of("gesture")]

    def close(self) -> None:
        """Release the file. Samples not copied out by then are no longer readable."""
        self._closed = True
        self._release(force=True)

    def _release(self, force: bool = False) -> None:
        if self._samples is None and not force:
            return
        self._segments = []
        mm, self._mm = self._mm, None
        if mm is not None:
            try:
                mm.close()
            except BufferError:  # a caller still holds a view into it: the GC closes it later
                pass

    def __repr__(self) -> str:
        state = "intact" if self.damage is None else f"damaged at byte {self.damage.offset}"
        return (f"NativeRecording({str(self.path)!r}, rate={self.rate}, n={self.n}, "
                f"events={len(self.events)}, annotations={len(self.annotations)}, {state})")

    # ------------------------------------------------------------------ scan

    def _fail(self, offset: int, message: str) -> InputError:
        return InputError.at(self.path, 0, f"byte {offset}: {message}")

    def _read(self) -> None:
        path = self.path
        try:
            f = open(path, "rb")
        except FileNotFoundError:
            raise InputError.at(path, 0, "no such file") from None
        except IsADirectoryError:
            raise InputError.at(path, 0, "is a directory, not a recording") from None
        except OSError as exc:
            raise InputError.at(path, 0, f"cannot read: {exc.strerror or exc}") from None
        with f:
            size = path.stat().st_size
            if size == 0:
                raise InputError.at(path, 0, "empty file, not a recording")
            self._mm = mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ)
        buf = self._mm
        if len(buf) < len(mcap.MAGIC) or buf[: len(mcap.MAGIC)] != mcap.MAGIC:
            raise self._fail(0, "not an MCAP recording (bad magic)")
        self._schemas: dict[int, mcap.Schema] = {}
        self._chans: dict[int, mcap.Channel] = {}
        self._have_header = False
        self._next: int | None = None
        events: list[tuple[int, int, fmt.Event]] = []
        annotations: list[tuple[int, int, fmt.Annotation]] = []
        self._ev, self._an = events, annotations
        self._resync_from: tuple[_Stop, float, int] | None = None  # the damage being skipped over
        pos = len(mcap.MAGIC)
        while pos is not None:
            try:
                self._scan(buf, pos)
                pos = None
            except _Stop as stop:
                if not self._have_header:
                    raise self._fail(stop.offset, stop.reason) from None
                pos = self._damaged(buf, stop)
        if not self._have_header:
            raise self._fail(0, "not a bioai2d recording: no 'bioai2d.recording' metadata record")
        events.sort(key=lambda e: (e[0], e[1]))
        annotations.sort(key=lambda a: (a[0], a[1]))
        self.events = [e for _, _, e in events]
        self.annotations = [a for _, _, a in annotations]
        self.damage = self.damages[0] if self.damages else None
        self.complete = self.complete and self.damage is None  # a damaged span was skipped: not whole
        for d in self.damages:
            if d.data_complete:
                what = "all data was read"
            elif d.resumed_at is not None:
                what = (f"reading resumed at byte {d.resumed_at} after {d.t:.3f} s, "
                        f"{d.lost_samples} samples ({d.lost_samples / self.rate:.3f} s) lost")
            else:
                what = (f"read {self.n} samples ({d.t:.3f} s), {len(self.events)} events and "
                        f"{len(self.annotations)} annotations before it")
            log.warning("%s: recording damaged at byte %d: %s; %s", path, d.offset, d.reason, what)
        if self.gaps:
            log.info("%s: %d gap(s) in the samples, %d samples missing in all", path, len(self.gaps),
                     sum(g for _, g in self.gaps))

    def _damaged(self, buf: mmap.mmap, stop: _Stop) -> int | None:
        """Note the damage; return where an intact chunk resumes the scan, or None."""
        if self._resync_from is None:
            self._resync_from = (stop, self.n / self.rate, self.n)
        start, t, _n = self._resync_from
        nxt = None if stop.data_complete else self._next_chunk(buf, stop.offset + 1)
        if nxt is None:
            self.damages.append(Damage(start.offset, start.reason, t, start.data_complete))
            self._resync_from = None
        return nxt

    def _next_chunk(self, buf: mmap.mmap, pos: int) -> int | None:
        """The offset of the next chunk record after ``pos`` whose CRC checks out."""
        end = len(buf)
        while (pos := buf.find(bytes([mcap.OP_CHUNK]), pos, end)) != -1:
            try:
                for _off, op, b0, b1 in mcap.iter_records(buf, pos, end):
                    c = mcap.Cursor(buf, b0, b1)
                    c.u64(), c.u64()
                    usize, crc = c.u64(), c.u32()
                    compression = c.string()
                    records = c.raw(c.u64())
                    if crc and c.pos == c.end and compression in ("", "zstd", "lz4"):
                        data = _decompress(compression, records, usize) if compression else records
                        if len(data) == usize and zlib.crc32(data) == crc:
                            return pos
                    break
            except Exception:  # any candidate that does not parse is just not a chunk
                pass
            pos += 1
        return None

    def _resumed(self, off: int) -> None:
        """A chunk after a damaged span was taken: close the damage record with what was lost."""
        if self._resync_from is not None:
            start, t, n = self._resync_from
            lost = self.gaps[-1][1] if self.gaps and self.gaps[-1][0] == n else 0
            self.damages.append(Damage(start.offset, start.reason, t, False, off, lost))
            self._resync_from = None

    def _scan(self, buf: mmap.mmap, off: int) -> None:
        end = len(buf)
        saw_header = self._have_header or off > len(mcap.MAGIC)
        try:
            for off, op, b0, b1 in mcap.iter_records(buf, off, end):
                c = mcap.Cursor(buf, b0, b1)
                if not saw_header:
                    if op != mcap.OP_HEADER:
                        raise _Stop(off, f"expected the MCAP header record, found opcode 0x{op:02x}")
                    c.string()  # MCAP's "profile" field (ours says "bioai2d"; any is accepted)
                    self.library = c.string()
                    saw_header = True
                    continue
                if op == mcap.OP_METADATA:
                    name = c.string()
                    entries = c.str_map()
                    self.metadata[name] = entries
                    if name == fmt.HEADER_METADATA and not self._have_header:
                        self._header(off, entries)
                elif op == mcap.OP_CHUNK:
                    self._chunk(buf, off, c)
                    self._resumed(off)
                elif op in (mcap.OP_SCHEMA, mcap.OP_CHANNEL, mcap.OP_MESSAGE):
                    self._commit(buf, off, [self._parse(op, c, buf)])
                elif op == mcap.OP_DATA_END:
                    crc = c.u32()
                    # (after a damaged span, already reported, the whole-section CRC cannot match)
                    if crc and not self.damages and zlib.crc32(memoryview(buf)[:off]) != crc:
                        raise _Stop(off, "data section checksum does not match: a byte outside the "
                                         "chunks changed (every chunk itself checked out)", data_complete=True)
                    self._tail(buf, b1)
                    return
                elif op == mcap.OP_FOOTER:
                    raise _Stop(off, "footer without a data-end record", data_complete=True)
                # Any other record (indexes, attachments, unknown opcodes) is skipped, as the spec says.
        except mcap.Malformed as exc:
            raise _Stop(getattr(exc, "offset", off), str(exc)) from None
        if not self._have_header:
            raise _Stop(end, "the file ends before the recording's header "
                             "(no 'bioai2d.recording' metadata record)")
        raise _Stop(end, "the file ends without MCAP's data-end record and footer "
                         "(the recorder was stopped before closing it, or is still writing)")

    def _header(self, off: int, entries: dict[str, str]) -> None:
        try:
            self.rate, self.channels, self.profile, self.created, self._t0 = fmt.parse_header_entries(entries)
        except ValueError as exc:
            raise _Stop(off, str(exc)) from None
        self._have_header = True

    def _parse(self, op: int, c: mcap.Cursor, buf: Any) -> Any:
        if op == mcap.OP_SCHEMA:
            return mcap.parse_schema(c)
        if op == mcap.OP_CHANNEL:
            return mcap.parse_channel(c)
        return (mcap.parse_message(c), buf)

    def _chunk(self, buf: mmap.mmap, off: int, c: mcap.Cursor) -> None:
        start, stop, usize, crc = c.u64(), c.u64(), c.u64(), c.u32()
        compression = c.string()
        rlen = c.u64()
        records = c.raw(rlen)
        if c.pos != c.end:
            raise _Stop(off, "chunk record is longer than its contents")
        if compression:
            try:
                data: Any = _decompress(compression, records, usize)
            except Exception as exc:  # any decoder failure is damage, not a crash
                raise _Stop(off, f"chunk does not decompress: {exc}") from None
        else:
            data = records
        if len(data) != usize:
            raise _Stop(off, f"chunk holds {len(data)} bytes, it declares {usize}")
        if crc and zlib.crc32(data) != crc:
            raise _Stop(off, "chunk checksum does not match (corrupted)")
        base = records.obj if not compression else data  # type: ignore[union-attr]
        shift = c.pos - rlen if not compression else 0  # offset of the records in ``base``
        items = []
        times = []
        try:
            for _o, op, b0, b1 in mcap.iter_records(data, 0, len(data)):
                if op in (mcap.OP_SCHEMA, mcap.OP_CHANNEL, mcap.OP_MESSAGE):
                    item = self._parse(op, mcap.Cursor(data, b0, b1), base)
                    if op == mcap.OP_MESSAGE:
                        ref = item[0]
                        item = (mcap.MessageRef(ref.channel_id, ref.sequence, ref.log_time, ref.publish_time,
                                                ref.data_offset + shift, ref.data_len), base)
                        times.append(ref.log_time)
                    items.append(item)
        except mcap.Malformed as exc:
            raise _Stop(off, f"inside a chunk: {exc}") from None
        if times and (min(times) != start or max(times) != stop):
            raise _Stop(off, "chunk's time range does not match its messages")
        self._commit(buf, off, items)

    def _commit(self, buf: Any, off: int, items: list[Any]) -> None:
        """Apply one chunk's (or one loose record's) content; all of it or, on a problem, none."""
        schemas, chans = dict(self._schemas), dict(self._chans)
        segs: list[tuple[Any, int, int]] = []
        gaps: list[tuple[int, int]] = []
        evs: list[tuple[int, int, fmt.Event]] = []
        ans: list[tuple[int, int, fmt.Annotation]] = []
        nxt, n, first = self._next, self.n, self.first_index
        for item in items:
            if isinstance(item, mcap.Schema):
                if schemas.get(item.id, item) != item:
                    raise _Stop(off, f"schema {item.id} is defined twice, differently")
                schemas[item.id] = item
                continue
            if isinstance(item, mcap.Channel):
                if chans.get(item.id, item) != item:
                    raise _Stop(off, f"channel {item.id} is defined twice, differently")
                chans[item.id] = item
                continue
            ref, base = item
            ch = chans.get(ref.channel_id)
            if ch is None:
                raise _Stop(off, f"message on channel {ref.channel_id}, which was never defined")
            if not self._have_header:
                raise _Stop(off, "data before the 'bioai2d.recording' header")
            topic = ch.topic
            try:
                if topic == fmt.SAMPLES_TOPIC:
                    sch = schemas.get(ch.schema_id)
                    if ch.encoding != "cdr" or sch is None or sch.name != fmt.SAMPLES_SCHEMA_NAME:
                        raise ValueError("the samples channel has an unknown encoding or schema")
                    index, gap, rate, channels, rows = fmt.decode_samples_head(base, ref.data_offset, ref.data_len)
                    if rate != self.rate or channels != self.channels:
                        raise ValueError(f"samples at {rate} Hz x {channels} differ from the header's "
                                         f"{self.rate} Hz x {self.channels}")
                    if nxt is None:
                        first, nxt = index, index
                    if self._resync_from is not None and index > nxt + gap:
                        gap = index - nxt  # the samples of the chunks lost to damage
                    if index != nxt + gap:
                        raise ValueError(f"samples at index {index} do not follow the previous block "
                                         f"(expected {nxt} + gap {gap})")
                    if gap:
                        gaps.append((n, gap))
                    if rows:
                        segs.append((base, ref.data_offset + fmt.SAMPLES_DATA_OFFSET, rows))
                    n += rows
                    nxt = index + rows
                elif topic.startswith(fmt.EVENT_PREFIX) or topic.startswith(fmt.ANNOTATION_PREFIX):
                    obj = json.loads(bytes(memoryview(base)[ref.data_offset : ref.data_offset + ref.data_len]))
                    if not isinstance(obj, dict):
                        raise ValueError("an event or annotation is not a JSON object")
                    name = topic.split("/", 2)[2]
                    if topic.startswith(fmt.EVENT_PREFIX):
                        t = obj.get("t")
                        t = float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else ref.log_time / 1e9
                        evs.append((ref.log_time, len(self._ev) + len(evs), fmt.Event(name, t, obj)))
                    else:
                        ans.append((ref.log_time, len(self._an) + len(ans),
                                    fmt.Annotation(name, fmt.annotation_time(obj), obj)))
                else:
                    self.skipped_messages += 1  # another application's channel: not ours to read
            except (ValueError, UnicodeDecodeError) as exc:  # JSONDecodeError is a ValueError
                raise _Stop(off, str(exc)) from None
        self._schemas, self._chans = schemas, chans
        self._segments.extend(segs)
        self.gaps.extend(gaps)
        self._ev.extend(evs)
        self._an.extend(ans)
        self._next, self.n, self.first_index = nxt, n, first

    def _tail(self, buf: mmap.mmap, pos: int) -> None:
        """After the data end: the summary, the footer and the closing magic must be intact."""
        end = len(buf)
        foot = end - len(mcap.MAGIC) - _FOOTER_LEN
        if foot < pos or buf[end - len(mcap.MAGIC) :] != mcap.MAGIC:
            raise _Stop(pos, "summary or footer missing or cut short", data_complete=True)
        c = mcap.Cursor(buf, foot, end - len(mcap.MAGIC))
        op = c.u8()
        length = c.u64()
        summary_start = c.u64()
        c.u64()  # summary_offset_start: not needed, the scan does not seek
        crc = c.u32()
        if op != mcap.OP_FOOTER or length != 20:
            raise _Stop(foot, "footer damaged", data_complete=True)
        if summary_start not in (0, pos) or (summary_start == 0 and foot != pos):
            raise _Stop(foot, "footer does not point at the summary", data_complete=True)
        if crc and zlib.crc32(memoryview(buf)[pos : foot + mcap.REC_HEAD + 16]) != crc:
            raise _Stop(pos, "summary checksum does not match", data_complete=True)
        self.complete = True


def open_recording(path: str | Path) -> NativeRecording:
    """Open a native recording (``.mcap``); see :class:`NativeRecording`."""
    return NativeRecording(path)
