"""Write a native recording: append-only MCAP, one small CRC-protected chunk at a time.

Crash safety comes from the layout, not from a final fix-up: the file is the
MCAP magic, a header and the ``bioai2d.recording`` metadata (written and
handed to the OS at once), then chunks appended in order. A chunk is sealed
when it holds ``chunk_seconds`` of samples (0.1 s by default) or when
:meth:`RecordingWriter.flush` is called, so a process killed at any moment
leaves a file whose whole chunks all read back; only the open chunk (at most
``chunk_seconds`` of data, or whatever arrived since the last ``flush``) is
lost. :meth:`close` adds the MCAP summary and footer (the index that seeking
readers use); a file without them is still read, sequentially, by every reader.

The writer is synchronous and does no locking. It can write as it goes
(``autoflush=True``, the default: sealed chunks are written at once) or hand
sealed bytes to the caller (``autoflush=False``: :meth:`take_sealed` then
:meth:`write_sealed`, e.g. in a worker thread, one at a time and in order).
"""

from __future__ import annotations

import json
import math
import os
import time
import zlib
from datetime import datetime, timezone
from pathlib import Path
from typing import IO, Any, Iterable, Mapping, Sequence

import numpy as np

from ..atomic import replaced_atomically
from .. import __version__
from ..errors import UserError
from ..messages import Message, SampleBlock, encode_event
from . import format as fmt
from . import mcap


class RecordingWriter:
    """Append samples, events and annotations to a new native recording at ``path``.

    ``profile`` is the sensor profile (any JSON-able dict; ``{rate, channels}``
    if omitted). ``t0`` is the time of stream index 0 on the source's own clock
    (a CSV's first ``t``); it only matters when converting back to CSV.
    ``exclusive`` refuses to replace an existing file. A file that cannot be
    created or written raises :class:`~bioai2d.errors.UserError` naming it; after
    a failed write the file is cut back to its last whole chunk, so what was
    written before stays readable, and the writer accepts nothing more.
    """

    def __init__(self, path: str | Path, rate: float, profile: Mapping[str, Any] | None = None,
                 channels: int = 4, *, t0: float = 0.0, exclusive: bool = False,
                 chunk_seconds: float = 0.1, chunk_bytes: int = 1 << 20, autoflush: bool = True,
                 wall_clock: bool = True):
        rate = float(rate)
        if not (math.isfinite(rate) and rate > 0):
            raise ValueError(f"rate must be a positive finite number, got {rate!r}")
        if int(channels) != channels or channels < 1:
            raise ValueError(f"channels must be a positive int, got {channels!r}")
        if not (chunk_seconds > 0 and chunk_bytes > 0):
            raise ValueError("chunk_seconds and chunk_bytes must be positive")
        self.path = Path(path)
        self.rate = rate
        self.channels = int(channels)
        self.t0 = float(t0)
        prof = dict(profile) if profile is not None else {"rate": rate, "channels": self.channels}
        self.profile = json.loads(json.dumps(prof, allow_nan=False))  # JSON-able, or ValueError now
        self.autoflush = autoflush
        self.wall_clock = wall_clock
        self._chunk_rows = max(1, int(math.ceil(chunk_seconds * rate)))
        self._chunk_bytes = int(chunk_bytes)

        # Bookkeeping of the file (logical: counts sealed bytes, written or not yet).
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, int]] = {}  # topic -> (channel id, schema id)
        self._schema_recs: list[bytes] = []
        self._channel_recs: list[bytes] = []
        self._seq: dict[int, int] = {}
        self._chunk_index: list[bytes] = []
        self._msg_start: int | None = None
        self._msg_end = 0
        self._crc = 0
        self._offset = 0
        self._sealed: list[bytes] = []
        self._sealed_size = 0
        self._good = 0  # bytes known to be in the file
        self._reset_chunk()

        self.first_index: int | None = None
        self.next_index: int | None = None
        self.samples = 0  # rows appended
        self.events = 0
        self.annotations = 0
        self.failed: BaseException | None = None
        self.closed = False

        created = datetime.now(timezone.utc).isoformat(timespec="milliseconds")
        entries = fmt.header_entries(rate, self.channels, self.profile, created, self.t0)
        head = mcap.MAGIC + mcap.header(fmt.MCAP_PROFILE, f"bioai2d {__version__}")
        meta = mcap.metadata(fmt.HEADER_METADATA, entries)
        self._meta_index = mcap.metadata_index(len(head), len(meta), fmt.HEADER_METADATA)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            # Unbuffered: write_sealed already hands over whole chunks, and after a
            # failed write nothing may linger in a buffer that close() would
            # flush behind the cut-back (a torn record at the end of the file).
            self._file: IO[bytes] | None = open(self.path, "xb" if exclusive else "wb", buffering=0)
        except FileExistsError:
            raise UserError.at(self.path, 0, "already exists (not replaced)") from None
        except OSError as exc:
            raise UserError.at(self.path, 0, f"cannot create: {exc.strerror or exc}") from None
        self._push(head + meta)
        self.write_sealed(self.take_sealed())  # the header reaches the OS before any data

    # ------------------------------------------------------------- appending

    def append(self, block: SampleBlock | np.ndarray, index: int | None = None) -> None:
        """Append a block of samples ((n, channels) float64 volts) at stream ``index``.

        A :class:`SampleBlock` brings its own index (and must have this rate).
        Without an index the block follows the previous one. An index past the
        end of the previous block records a gap of that many missing samples;
        one before it is refused (``ValueError``): samples are append-only.
        """
        if isinstance(block, SampleBlock):
            if block.rate != self.rate:
                raise ValueError(f"block rate {block.rate} differs from the recording's {self.rate}")
            data, index = block.data, block.index if index is None else index
        else:
            data = block
        arr = np.asarray(data)
        if arr.ndim != 2 or arr.shape[1] != self.channels:
            raise ValueError(f"samples must have shape (n, {self.channels}), got {arr.shape}")
        if arr.dtype != np.float64:
            # Exact for every float32 and every int up to 2**53; anything else is refused.
            if not (np.issubdtype(arr.dtype, np.floating) or np.issubdtype(arr.dtype, np.integer)):
                raise ValueError(f"samples must be numbers, got dtype {arr.dtype}")
            arr = arr.astype(np.float64)
        if index is None:
            index = self.next_index if self.next_index is not None else 0
        index = int(index)
        if self.next_index is not None and index < self.next_index:
            raise ValueError(f"block at index {index} overlaps the recording, which already reaches "
                             f"index {self.next_index}")
        if arr.shape[0] == 0:
            return
        self._check_open()
        gap = 0 if self.next_index is None else index - self.next_index
        if self.first_index is None:
            self.first_index = index
        arr = np.ascontiguousarray(arr).astype("<f8", copy=False)
        step = self._chunk_rows
        for s in range(0, arr.shape[0], step):
            part = arr[s : s + step]
            i = index + s
            head = fmt.encode_samples_head(i, gap if s == 0 else 0, self.rate, part.shape[0], self.channels)
            self._add(fmt.SAMPLES_TOPIC, "cdr", fmt.SAMPLES_SCHEMA_NAME, "ros2msg", fmt.SAMPLES_SCHEMA,
                      fmt.ns(i / self.rate), head, part.tobytes(), rows=part.shape[0])
        self.next_index = index + arr.shape[0]
        self.samples += arr.shape[0]

    def event(self, msg: Message | Mapping[str, Any], topic: str | None = None) -> None:
        """Record a daemon event: a :class:`Message` (as :func:`encode_event` writes it) or an event dict."""
        if isinstance(msg, Message):
            topic = topic or msg.topic
            text, t = encode_event(msg, topic), msg.t
        else:
            ev = dict(msg)
            topic = topic or ev.get("topic")
            if not isinstance(topic, str) or not topic:
                raise ValueError("an event dict needs a 'topic' (or pass topic=)")
            ev["topic"] = topic
            t = ev.get("t", 0.0)
            if not isinstance(t, (int, float)) or isinstance(t, bool) or not math.isfinite(t):
                raise ValueError(f"event 't' must be a finite number, got {t!r}")
            text = json.dumps(ev, separators=(",", ":"), allow_nan=False)
        if "/" in topic:
            raise ValueError(f"event topic {topic!r} must contain no '/'")
        self._check_open()
        self._add(fmt.EVENT_PREFIX + topic, "json", f"bioai2d.event.{topic}", "jsonschema", fmt.JSON_SCHEMA,
                  fmt.ns(float(t)), text.encode("utf-8"))
        self.events += 1

    def annotate(self, kind: str, **fields: Any) -> None:
        """Record an annotation; known kinds (``pulse``, ``gesture``, ``label``, ``comment``,
        see :data:`~bioai2d.recording.format.ANNOTATION_FIELDS`) must have their fields."""
        clean = fmt.check_annotation(kind, fields)
        text = json.dumps(clean, separators=(",", ":"), allow_nan=False)
        self._check_open()
        self._add(fmt.ANNOTATION_PREFIX + kind, "json", f"bioai2d.annotation.{kind}", "jsonschema",
                  fmt.JSON_SCHEMA, fmt.ns(fmt.annotation_time(clean)), text.encode("utf-8"))
        self.annotations += 1

    def pulses(self, rows: Any) -> None:
        """Ground-truth pulses: an (n, 4) array of ``t, x, y, force`` or mappings with those keys."""
        for row in _rows(rows, fmt.ANNOTATION_FIELDS["pulse"]):
            self.annotate("pulse", **row)

    def gestures(self, rows: Any) -> None:
        """Ground-truth gestures: mappings (or tuples in this order) of
        ``t_start, t_end, gesture, emotion, participant``."""
        for row in _rows(rows, fmt.ANNOTATION_FIELDS["gesture"]):
            self.annotate("gesture", **row)

    # -------------------------------------------------------------- chunks

    def _reset_chunk(self) -> None:
        self._recs: list[bytes] = []
        self._rec_size = 0
        self._rows = 0
        self._c_start: int | None = None
        self._c_end = 0

    def _check_open(self) -> None:
        if self.closed:
            raise ValueError(f"{self.path}: the recording is closed")
        if self.failed is not None:
            raise UserError.at(self.path, 0, f"not writable any more after an earlier error: {self.failed}")

    def _add(self, topic: str, encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes,
             log_time: int, *parts: bytes, rows: int = 0) -> None:
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._schemas[schema_name] = len(self._schemas) + 1
                rec = mcap.schema(sid, schema_name, schema_encoding, schema_data)
                self._schema_recs.append(rec)
                self._put(rec)
            cid = len(self._channels) + 1
            ch = self._channels[topic] = (cid, sid)
            rec = mcap.channel(cid, sid, topic, encoding, {})
            self._channel_recs.append(rec)
            self._put(rec)
        cid = ch[0]
        seq = self._seq.get(cid, 0)
        self._seq[cid] = seq + 1
        pub = time.time_ns() if self.wall_clock else log_time
        size = sum(len(p) for p in parts)
        self._put(mcap.message_head(cid, seq, log_time, pub, size), *parts)
        self._c_start = log_time if self._c_start is None else min(self._c_start, log_time)
        self._c_end = max(self._c_end, log_time)
        self._rows += rows
        if self._rows >= self._chunk_rows or self._rec_size >= self._chunk_bytes:
            self.seal()
            if self.autoflush:
                self.write_sealed(self.take_sealed())

    def _put(self, *parts: bytes) -> None:
        self._recs.extend(parts)
        self._rec_size += sum(len(p) for p in parts)

    def seal(self) -> None:
        """Close the open chunk (if it holds anything); its bytes wait in the sealed queue."""
        if not self._recs:
            return
        records = b"".join(self._recs)
        start = self._c_start or 0
        data = mcap.chunk(start, self._c_end, records, zlib.crc32(records))
        self._chunk_index.append(mcap.chunk_index(start, self._c_end, self._offset, len(data), len(records)))
        self._msg_start = start if self._msg_start is None else min(self._msg_start, start)
        self._msg_end = max(self._msg_end, self._c_end)
        self._push(data)
        self._reset_chunk()

    def _push(self, data: bytes) -> None:
        self._crc = zlib.crc32(data, self._crc)
        self._offset += len(data)
        self._sealed.append(data)
        self._sealed_size += len(data)

    @property
    def pending_bytes(self) -> int:
        """Bytes accepted but not yet handed to the OS (open chunk + sealed queue)."""
        return self._rec_size + self._sealed_size

    @property
    def sealed_bytes(self) -> int:
        """Bytes of sealed chunks waiting for :meth:`take_sealed`."""
        return self._sealed_size

    @property
    def open_rows(self) -> int:
        """Sample rows in the open chunk (what a crash right now would lose)."""
        return self._rows

    def take_sealed(self) -> bytes:
        data = b"".join(self._sealed)
        self._sealed, self._sealed_size = [], 0
        return data

    def write_sealed(self, data: bytes) -> None:
        """Write sealed bytes (from :meth:`take_sealed`, in order) and hand them to the OS.

        On failure the file is truncated back to its last whole chunk, the writer
        refuses further data, and :class:`UserError` says why.
        """
        if not data:
            return
        f = self._file
        if f is None or self.failed is not None:
            raise UserError.at(self.path, 0, f"not writable any more: {self.failed or 'closed'}")
        try:
            view = memoryview(data)
            while view:  # a raw write may take only part of the bytes
                n = f.write(view)
                view = view[n:]
        except OSError as exc:
            self.failed = exc
            try:  # a torn chunk at the end would read as damage: cut it off
                os.ftruncate(f.fileno(), self._good)
                f.seek(self._good)
            except (OSError, ValueError):
                pass
            raise UserError.at(self.path, 0, f"write failed at byte {self._good}: {exc.strerror or exc}") from None
        self._good += len(data)

    def flush(self) -> None:
        """Seal the open chunk and hand everything to the OS (survives a kill of this process)."""
        self.seal()
        self.write_sealed(self.take_sealed())

    def fsync(self) -> None:
        """Also ask the OS to put it on the disk (survives a power loss)."""
        if self._file is not None and self.failed is None:
            try:
                os.fsync(self._file.fileno())
            except OSError as exc:
                raise UserError.at(self.path, 0, f"fsync failed: {exc.strerror or exc}") from None

    @property
    def bytes_written(self) -> int:
        return self._good

    # ---------------------------------------------------------------- close

    def finish_bytes(self) -> bytes:
        """Seal, then the MCAP data end, summary and footer (queued, not written)."""
        self.seal()
        self._push(mcap.data_end(self._crc))
        summary_start = self._offset
        groups: list[tuple[int, bytes]] = [
            (mcap.OP_SCHEMA, b"".join(self._schema_recs)),
            (mcap.OP_CHANNEL, b"".join(self._channel_recs)),
            (mcap.OP_STATISTICS, mcap.statistics(
                sum(self._seq.values()), len(self._schemas), len(self._channels), 1, len(self._chunk_index),
                self._msg_start or 0, self._msg_end, self._seq)),
            (mcap.OP_CHUNK_INDEX, b"".join(self._chunk_index)),
            (mcap.OP_METADATA_INDEX, self._meta_index),
        ]
        body, offsets, pos = [], [], summary_start
        for op, data in groups:
            if data:
                body.append(data)
                offsets.append(mcap.summary_offset(op, pos, len(data)))
                pos += len(data)
        summary = b"".join(body)
        offs = b"".join(offsets)
        foot = mcap.footer_prefix(summary_start, summary_start + len(summary))
        crc = zlib.crc32(summary + offs + foot)
        tail = summary + offs + foot + crc.to_bytes(4, "little") + mcap.MAGIC
        self._sealed.append(tail)
        self._sealed_size += len(tail)
        self._offset += len(tail)
        return self.take_sealed()

    def close(self, fsync: bool = True) -> None:
        """Write what is pending, the summary and the footer; then the file is a complete MCAP.

        Idempotent. After a failed write it only closes the file (which stays
        readable up to its last whole chunk).
        """
        if self.closed:
            return
        self.closed = True
        f, err = self._file, None
        try:
            if f is not None and self.failed is None:
                self.write_sealed(self.finish_bytes())
                if fsync:
                    self.fsync()
        except UserError as exc:
            err = exc
        finally:
            self._file = None
            if f is not None:
                try:
                    f.close()
                except OSError:
                    pass
        if err is not None:
            raise err

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def _rows(rows: Any, names: Sequence[str]) -> Iterable[dict[str, Any]]:
    """Mappings, tuples in ``names`` order, or a 2-D numeric array → one dict per row."""
    if rows is None:
        return
    if isinstance(rows, np.ndarray):
        arr = np.asarray(rows, dtype=np.float64)
        if arr.ndim != 2 or arr.shape[1] < len(names):
            raise ValueError(f"expected an (n, {len(names)}) array of {', '.join(names)}, got {arr.shape}")
        for r in arr.tolist():
            yield dict(zip(names, r))
        return
    for r in rows:
        if isinstance(r, Mapping):
            yield dict(r)
        else:
            r = list(r)
            if len(r) < len(names):
                raise ValueError(f"expected {', '.join(names)}, got {r!r}")
            yield dict(zip(names, r))


def write_recording(path: str | Path, samples: np.ndarray, rate: float, profile: Mapping[str, Any] | None = None,
                    *, pulses: Any = None, gestures: Any = None, labels: Iterable[Mapping[str, Any]] = (),
                    comments: Iterable[str] = (), events: Iterable[Message | Mapping[str, Any]] = (),
                    t0: float = 0.0, first_index: int = 0) -> Path:
    """Write a whole recording at once (the simulator's entry point); returns ``path``.

    ``samples``: (n, channels) float64 volts, row 0 at stream index
    ``first_index``. ``pulses``: ground-truth pulses, an (n, 4) array of
    ``t, x, y, force`` (s, mm, mm, N) or mappings with those keys (extra keys
    are kept). ``gestures``: mappings with ``t_start, t_end, gesture, emotion,
    participant`` (extra keys kept). ``labels``: mappings with ``t_start, t_end,
    text``. ``comments``: free text. ``events``: messages or event dicts.

    The file is written beside ``path`` under a temporary name and renamed into
    place, so nobody ever sees half of it.
    """
    path = Path(path)
    arr = np.asarray(samples)
    if arr.ndim != 2:
        raise ValueError(f"samples must be 2-D (n, channels), got {arr.shape}")
    with replaced_atomically(path) as tmp:
        w = RecordingWriter(tmp, rate, profile, channels=arr.shape[1], t0=t0, wall_clock=False,
                            chunk_bytes=4 << 20, chunk_seconds=max(0.1, 32768 / float(rate)))
        try:
            for c in comments:
                for line in str(c).splitlines() or [""]:
                    w.annotate("comment", text=line)
            w.pulses(pulses)
            w.gestures(gestures)
            for lab in labels:
                w.annotate("label", **dict(lab))
            for ev in events:
                w.event(ev)
            w.append(arr, index=first_index)
        except BaseException:
            w.close(fsync=False)
            raise
        w.close()
    return path
