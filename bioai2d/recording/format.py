"""What a bioai2d recording puts into MCAP: topics, schemas, payload encodings, annotation kinds.

docs/recording.md is the specification; the constants here are the ones it names.

* ``/samples``: one message per block of samples, ROS 2 CDR encoded as the
  ``bioai2d_msgs/msg/SampleBlock`` definition below (so Foxglove decodes and
  plots it from the schema in the file). ``data`` is the block's (n, channels)
  float64 volts, row-major, bit for bit.
* ``/event/<topic>``: the daemon's events, the exact JSON text of
  :func:`bioai2d.messages.encode_event`.
* ``/annotation/<kind>``: labels, ground truth and comments, JSON objects.
* A metadata record ``bioai2d.recording`` right after the MCAP header: format
  version, sample rate, channel count, the sensor profile (JSON) and a CRC of
  those entries (MCAP itself protects only chunk contents).

Every message's ``log_time`` is its time in the recording in nanoseconds
(``index / rate``); ``publish_time`` is the wall clock (Unix ns) when it was
recorded, or equal to ``log_time`` for offline writes.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any

import numpy as np

FORMAT = "bioai2d-recording"
VERSION = 1
#: Lower-case extension of the native format (dispatch is by extension).
EXTENSION = ".mcap"
#: The MCAP header's ``profile`` field (an application name, not the sensor profile).
MCAP_PROFILE = "bioai2d"
HEADER_METADATA = "bioai2d.recording"

SAMPLES_TOPIC = "/samples"
EVENT_PREFIX = "/event/"
ANNOTATION_PREFIX = "/annotation/"

SAMPLES_SCHEMA_NAME = "bioai2d_msgs/msg/SampleBlock"
SAMPLES_SCHEMA = b"""\
# A block of ADC samples: data is (n, channels) volts, row-major, data[0] sampled at index / rate s.
# gap_before counts samples known to be missing just before this block (index already jumps over them).
uint64 index
uint64 gap_before
float64 rate
uint32 channels
float64[] data
"""
#: CDR encapsulation (little-endian plain CDR) then the fixed fields, all at
#: their natural alignment, so ``data`` starts 8-aligned at byte 36.
_CDR = struct.Struct("<4sQQdII")
CDR_LE = b"\x00\x01\x00\x00"
SAMPLES_DATA_OFFSET = _CDR.size  # 36
JSON_SCHEMA = b'{"type":"object"}'

#: Annotation kinds with a fixed meaning: their required fields (others may follow).
ANNOTATION_FIELDS: dict[str, tuple[str, ...]] = {
    "pulse": ("t", "x", "y", "force"),  # one true pulse: s, mm, mm, N
    "gesture": ("t_start", "t_end", "gesture", "emotion", "participant"),
    "label": ("t_start", "t_end", "text"),  # a labelled span (t_end == t_start: an instant)
    "comment": ("text",),  # free text, e.g. a CSV's comment lines
}
_NUMERIC = {"t", "t_start", "t_end", "x", "y", "force"}


def ns(t: float) -> int:
    """Seconds → MCAP nanoseconds (clamped at 0: MCAP times are unsigned)."""
    return max(0, int(round(t * 1e9)))


def encode_samples_head(index: int, gap_before: int, rate: float, n: int, channels: int) -> bytes:
    return _CDR.pack(CDR_LE, index, gap_before, rate, channels, n * channels)


def decode_samples_head(buf: Any, offset: int, length: int) -> tuple[int, int, float, int, int]:
    """``(index, gap_before, rate, channels, n)``; ValueError if the payload is inconsistent."""
    if length < _CDR.size:
        raise ValueError(f"samples message of {length} bytes is shorter than its {_CDR.size}-byte head")
    enc, index, gap, rate, channels, count = _CDR.unpack_from(buf, offset)
    if enc != CDR_LE:
        raise ValueError(f"samples message has encapsulation {enc.hex()}, expected {CDR_LE.hex()} (CDR LE)")
    if channels == 0 or count % channels:
        raise ValueError(f"samples message has {count} values for {channels} channel(s)")
    if length != _CDR.size + 8 * count:
        raise ValueError(f"samples message is {length} bytes, its head announces {_CDR.size + 8 * count}")
    return index, gap, rate, channels, count // channels


def header_entries(rate: float, channels: int, profile: dict[str, Any], created: str,
                   t0: float = 0.0) -> dict[str, str]:
    entries = {
        "format": FORMAT,
        "version": str(VERSION),
        "rate": repr(float(rate)),
        "channels": str(int(channels)),
        "profile": json.dumps(profile, sort_keys=True, separators=(",", ":"), allow_nan=False),
        "created": created,
        "t0": repr(float(t0)),
    }
    entries["crc32"] = f"{_entries_crc(entries):08x}"
    return entries


def _entries_crc(entries: dict[str, str]) -> int:
    body = {k: v for k, v in entries.items() if k != "crc32"}
    return zlib.crc32(json.dumps(body, sort_keys=True, separators=(",", ":")).encode("utf-8"))


def parse_header_entries(entries: dict[str, str]) -> tuple[float, int, dict[str, Any], str, float]:
    """``(rate, channels, profile, created, t0)``; ValueError naming what is wrong."""
    if entries.get("format") != FORMAT:
        raise ValueError(f"metadata format is {entries.get('format')!r}, expected {FORMAT!r}")
    if "crc32" not in entries or entries["crc32"] != f"{_entries_crc(entries):08x}":
        raise ValueError("the recording header's checksum does not match (damaged header)")
    try:
        version = int(entries["version"])
    except (KeyError, ValueError):
        raise ValueError("the recording header has no valid version") from None
    if version > VERSION:
        raise ValueError(f"format version {version} is newer than this bioai2d reads ({VERSION})")
    try:
        rate = float(entries["rate"])
        channels = int(entries["channels"])
        profile = json.loads(entries["profile"])
        t0 = float(entries.get("t0", "0.0"))
    except (KeyError, ValueError) as exc:
        raise ValueError(f"the recording header is incomplete: {exc}") from None
    if not (math.isfinite(rate) and rate > 0) or channels < 1 or not isinstance(profile, dict) \
            or not math.isfinite(t0):
        raise ValueError("the recording header holds an impossible rate, channel count, t0 or profile")
    return rate, channels, profile, entries.get("created", ""), t0


def check_annotation(kind: str, fields: dict[str, Any]) -> dict[str, Any]:
    """Validate one annotation (ValueError naming the field); returns the JSON-ready fields."""
    if not kind or "/" in kind:
        raise ValueError(f"annotation kind {kind!r} must be non-empty and contain no '/'")
    need = ANNOTATION_FIELDS.get(kind, ())
    missing = [f for f in need if f not in fields]
    if missing:
        raise ValueError(f"{kind} annotation misses {', '.join(missing)}")
    if kind not in ANNOTATION_FIELDS and "t" not in fields and "t_start" not in fields:
        raise ValueError(f"{kind} annotation needs a time: 't' or 't_start'")
    out: dict[str, Any] = {}
    for k, v in fields.items():
        if k in _NUMERIC:
            if isinstance(v, (bool, str)) or v is None:
                raise ValueError(f"{kind} annotation: {k} must be a number, got {v!r}")
            v = float(v)
            if not math.isfinite(v):
                raise ValueError(f"{kind} annotation: {k} must be finite, got {v!r}")
        elif isinstance(v, np.generic):
            v = v.item()
        out[k] = v
    if "t_end" in out and "t_start" in out and out["t_end"] < out["t_start"]:
        raise ValueError(f"{kind} annotation ends before it starts ({out['t_end']} < {out['t_start']})")
    return out


def annotation_time(fields: dict[str, Any]) -> float:
    t = fields.get("t", fields.get("t_start", 0.0))
    return float(t) if isinstance(t, (int, float)) and not isinstance(t, bool) else 0.0


@dataclass(frozen=True)
class Annotation:
    """One annotation: ``kind`` (pulse, gesture, label, comment or any other), its time, its fields."""

    kind: str
    t: float
    fields: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class Event:
    """One recorded daemon event: its topic, ``t`` in s, and the event object (``{"topic", "t", ...}``)."""

    topic: str
    t: float
    data: dict[str, Any]
