"""The subset of MCAP (https://mcap.dev/spec) that bioai2d writes, and a damage-tolerant scanner.

Only what a recording needs, implemented on :mod:`struct` so the daemon takes no
dependency for it (the official ``mcap`` package requires the compiled ``lz4``
and ``zstandard`` modules, and its readers stop with an exception, without an
offset, at the first damaged byte; see docs/recording.md). The files are plain
MCAP: the official readers and tools (``mcap info``, ``mcap recover``,
Foxglove) open them, and the tests check that with the official package.

Every record is ``opcode u8, length u64, body``; all integers little-endian;
a string is ``u32 length + UTF-8``, a byte array ``u32`` (``u64`` in chunks and
attachments) ``length + bytes``, a map ``u32 byte length + entries``.

This module knows byte layouts only: what the records mean for a recording is
:mod:`bioai2d.recording.writer`'s and :mod:`~bioai2d.recording.reader`'s business.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from typing import Iterator

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_ATTACHMENT = 0x09
OP_ATTACHMENT_INDEX = 0x0A
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F

_REC = struct.Struct("<BQ")
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<HIQQ")  # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")  # start, end, uncompressed_size, uncompressed_crc
REC_HEAD = _REC.size  # 9


class Malformed(ValueError):
    """A record whose body does not parse (the scanner turns it into a damage report)."""


# --------------------------------------------------------------------- encoding


def record(op: int, body: bytes) -> bytes:
    return _REC.pack(op, len(body)) + body


def string(s: str) -> bytes:
    b = s.encode("utf-8")
    return _U32.pack(len(b)) + b


def str_map(m: dict[str, str]) -> bytes:
    body = b"".join(string(k) + string(v) for k, v in m.items())
    return _U32.pack(len(body)) + body


def header(profile: str, library: str) -> bytes:
    return record(OP_HEADER, string(profile) + string(library))


def schema(schema_id: int, name: str, encoding: str, data: bytes) -> bytes:
    return record(OP_SCHEMA, _U16.pack(schema_id) + string(name) + string(encoding) + _U32.pack(len(data)) + data)


def channel(channel_id: int, schema_id: int, topic: str, encoding: str, metadata: dict[str, str]) -> bytes:
    return record(OP_CHANNEL, _U16.pack(channel_id) + _U16.pack(schema_id) + string(topic) + string(encoding)
                  + str_map(metadata))


def message(channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> bytes:
    return record(OP_MESSAGE, _MSG_HEAD.pack(channel_id, sequence & 0xFFFFFFFF, log_time, publish_time) + data)


def message_head(channel_id: int, sequence: int, log_time: int, publish_time: int, data_len: int) -> bytes:
    """The bytes before a message's data (so large payloads need not be copied into one bytes)."""
    return _REC.pack(OP_MESSAGE, _MSG_HEAD.size + data_len) + _MSG_HEAD.pack(
        channel_id, sequence & 0xFFFFFFFF, log_time, publish_time)


def chunk(start: int, end: int, records: bytes, crc: int) -> bytes:
    return record(OP_CHUNK, _CHUNK_HEAD.pack(start, end, len(records), crc) + string("")
                  + _U64.pack(len(records)) + records)


def metadata(name: str, entries: dict[str, str]) -> bytes:
    return record(OP_METADATA, string(name) + str_map(entries))


def data_end(crc: int) -> bytes:
    return record(OP_DATA_END, _U32.pack(crc))


def chunk_index(start: int, end: int, offset: int, length: int, size: int) -> bytes:
    # No message index records are written (optional in the spec): the map is empty.
    return record(OP_CHUNK_INDEX, struct.pack("<QQQQ", start, end, offset, length) + _U32.pack(0)
                  + _U64.pack(0) + string("") + struct.pack("<QQ", size, size))


def metadata_index(offset: int, length: int, name: str) -> bytes:
    return record(OP_METADATA_INDEX, struct.pack("<QQ", offset, length) + string(name))


def statistics(messages: int, schemas: int, channels: int, metadata_count: int, chunks: int,
               start: int, end: int, per_channel: dict[int, int]) -> bytes:
    counts = b"".join(struct.pack("<HQ", c, n) for c, n in sorted(per_channel.items()))
    return record(OP_STATISTICS, struct.pack("<QHIIIIQQ", messages, schemas, channels, 0, metadata_count,
                                             chunks, start, end) + _U32.pack(len(counts)) + counts)


def summary_offset(group_opcode: int, start: int, length: int) -> bytes:
    return record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", group_opcode, start, length))


def footer_prefix(summary_start: int, summary_offset_start: int) -> bytes:
    """The footer without its CRC field (the summary CRC covers these bytes too)."""
    return _REC.pack(OP_FOOTER, 20) + struct.pack("<QQ", summary_start, summary_offset_start)


# --------------------------------------------------------------------- decoding


class Cursor:
    """Reads fields from ``buf[pos:end]``; running past ``end`` raises :class:`Malformed`."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf: memoryview | bytes, pos: int, end: int):
        self.buf, self.pos, self.end = buf, pos, end

    def _take(self, n: int) -> int:
        p = self.pos
        if n < 0 or p + n > self.end:
            raise Malformed(f"field of {n} bytes runs past the end of its record")
        self.pos = p + n
        return p

    def u8(self) -> int:
        return self.buf[self._take(1)]

    def u16(self) -> int:
        return _U16.unpack_from(self.buf, self._take(2))[0]

    def u32(self) -> int:
        return _U32.unpack_from(self.buf, self._take(4))[0]

    def u64(self) -> int:
        return _U64.unpack_from(self.buf, self._take(8))[0]

    def raw(self, n: int) -> memoryview:
        p = self._take(n)
        return memoryview(self.buf)[p : p + n]

    def string(self) -> str:
        n = self.u32()
        try:
            return bytes(self.raw(n)).decode("utf-8")
        except UnicodeDecodeError:
            raise Malformed("a string is not UTF-8") from None

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        stop = self.pos + n
        if stop > self.end:
            raise Malformed("a map runs past the end of its record")
        out: dict[str, str] = {}
        while self.pos < stop:
            k = self.string()
            out[k] = self.string()
        if self.pos != stop:
            raise Malformed("a map's entries overrun its length")
        return out


@dataclass(frozen=True, slots=True)
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass(frozen=True, slots=True)
class Channel:
    id: int
    schema_id: int
    topic: str
    encoding: str
    metadata: dict[str, str]


@dataclass(frozen=True, slots=True)
class MessageRef:
    """A message; ``data_offset``/``data_len`` locate its payload in the scanned buffer."""

    channel_id: int
    sequence: int
    log_time: int
    publish_time: int
    data_offset: int
    data_len: int


def parse_schema(c: Cursor) -> Schema:
    sid = c.u16()
    name, enc = c.string(), c.string()
    return Schema(sid, name, enc, bytes(c.raw(c.u32())))


def parse_channel(c: Cursor) -> Channel:
    cid, sid = c.u16(), c.u16()
    return Channel(cid, sid, c.string(), c.string(), c.str_map())


def parse_message(c: Cursor) -> MessageRef:
    if c.pos + _MSG_HEAD.size > c.end:
        raise Malformed("message record shorter than its fixed fields")
    cid, seq, log_t, pub_t = _MSG_HEAD.unpack_from(c.buf, c.pos)
    start = c.pos + _MSG_HEAD.size
    c.pos = c.end
    return MessageRef(cid, seq, log_t, pub_t, start, c.end - start)


def iter_records(buf: memoryview | bytes, pos: int, end: int) -> Iterator[tuple[int, int, int, int]]:
    """``(offset, opcode, body_start, body_end)`` for each whole record in ``buf[pos:end]``.

    Raises :class:`Malformed` (with ``.offset`` set) at the first record that does not
    fit: that is where a truncated or corrupted stream stops being readable.
    """
    while pos < end:
        if pos + REC_HEAD > end:
            err = Malformed(f"{end - pos} stray byte(s), not a whole record header")
            err.offset = pos  # type: ignore[attr-defined]
            raise err
        op, length = _REC.unpack_from(buf, pos)
        body = pos + REC_HEAD
        if length > end - body:
            err = Malformed(f"record (opcode 0x{op:02x}) of {length} bytes runs {length - (end - body)} "
                            f"byte(s) past the end")
            err.offset = pos  # type: ignore[attr-defined]
            raise err
        yield pos, op, body, body + length
        pos = body + length
