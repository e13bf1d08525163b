"""A recording in memory, whatever its file format, and the CSV interchange's sidecar files.

``bioai2d convert`` loads a :class:`Bundle` from one format and saves it in
another. For the CSV interchange format (DESIGN.md) the parts other than the
samples live in sidecar files beside ``REC.csv``, all optional:

=========================  ================================================
``REC.truth.csv``          pulses: ``t,x,y,force`` (s, mm, mm, N)
``REC.gestures.csv``       gestures: ``t_start,t_end,gesture,emotion,participant``
``REC.labels.csv``         labels: ``t_start,t_end,text``; or, when its header has
                           ``gesture`` and ``emotion`` (a classifier labels file,
                           docs/classifier.md), gestures as above
``REC.annotations.jsonl``  any other annotation: ``{"kind": ..., fields...}`` per line
``REC.events.jsonl``       daemon events, one JSON object per line (as ``jsonl`` writes them)
=========================  ================================================

The sensor profile rides in a comment line ``# bioai2d-profile: {json}``; the
other comment lines of the CSV are ``comment`` annotations. Sidecar CSVs take
extra columns (kept as fields: a number if it parses as one, else text),
comment and blank lines; numbers are written with ``repr`` so they come back
bit for bit.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..atomic import replaced_atomically
from ..csvio import read_csv, write_csv
from ..errors import InputError, UserError
from . import format as fmt
from .reader import open_recording
from .writer import RecordingWriter

PROFILE_COMMENT = "bioai2d-profile:"

#: sidecar suffix -> annotation kind, for the CSV sidecars.
CSV_SIDECARS: dict[str, str] = {".truth.csv": "pulse", ".gestures.csv": "gesture", ".labels.csv": "label"}
#: Columns a sidecar may leave out, with the value they take (a classifier labels file's
#: participant is optional: the training then names the person after the recording).
OPTIONAL_COLUMNS: dict[str, dict[str, Any]] = {"gesture": {"participant": ""}}
ANNOTATIONS_SIDECAR = ".annotations.jsonl"
EVENTS_SIDECAR = ".events.jsonl"


@dataclass
class Bundle:
    """Everything a recording holds, format-neutral. ``t0``: time of row 0 (s), on the source clock."""

    samples: np.ndarray
    rate: float
    t0: float = 0.0
    profile: dict[str, Any] | None = None
    annotations: list[fmt.Annotation] = field(default_factory=list)
    events: list[fmt.Event] = field(default_factory=list)
    source: Path | None = None
    #: ``(row, missing)``: samples missing before ``row`` (a native recording's gaps).
    gaps: list[tuple[int, int]] = field(default_factory=list)


def sidecar(path: str | Path, suffix: str) -> Path:
    p = Path(path)
    return p.with_name(p.stem + suffix)


# -------------------------------------------------------------------- CSV side


def _comments(path: Path) -> list[tuple[int, str]]:
    """(line, text) of each ``#`` comment line, the ``#`` and one following space removed."""
    out = []
    with open(path, encoding="utf-8-sig", errors="replace", newline=None) as f:
        for no, line in enumerate(f, 1):
            s = line.strip()
            if s.startswith("#"):
                text = s[1:]
                out.append((no, text[1:] if text.startswith(" ") else text))
    return out


def _value(text: str) -> Any:
    try:
        v = float(text)
    except ValueError:
        return text
    return v if math.isfinite(v) else text


def read_sidecar_csv(path: Path, kind: str) -> list[fmt.Annotation]:
    """Rows of a sidecar CSV as annotations of ``kind``; InputError naming the file and line."""
    need = fmt.ANNOTATION_FIELDS[kind]
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError.at(path, 0, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    header: list[str] | None = None
    out: list[fmt.Annotation] = []
    for no, raw in enumerate(lines, 1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip() for c in s.split(",")]
        if header is None:
            header = [c.strip('"') for c in cells]
            optional = OPTIONAL_COLUMNS.get(kind, {})
            missing = [c for c in need if c not in header and c not in optional]
            if missing:
                raise InputError.at(path, no, f"header lacks the column(s) {', '.join(missing)} "
                                              f"(expected {','.join(need)})")
            continue
        if len(cells) != len(header):
            raise InputError.at(path, no, f"row has {len(cells)} field(s), the header {len(header)}")
        row: dict[str, Any] = {c: v for c, v in OPTIONAL_COLUMNS.get(kind, {}).items() if c not in header}
        for name, cell in zip(header, cells):
            row[name] = _value(cell) if name not in ("gesture", "emotion", "participant", "text") else cell
        try:
            clean = fmt.check_annotation(kind, row)
        except ValueError as exc:
            raise InputError.at(path, no, str(exc)) from None
        out.append(fmt.Annotation(kind, fmt.annotation_time(clean), clean))
    if header is None:
        raise InputError.at(path, 0, f"empty: expected a header {','.join(need)}")
    return out


def sidecar_kind(path: Path, kind: str) -> str:
    """``REC.labels.csv`` is this format's text labels, but also the name people give a classifier
    labels file (``t_start,t_end,gesture,emotion[,participant]``): one whose header has ``gesture``
    and ``emotion`` holds gestures."""
    if kind != "label":
        return kind
    try:
        with open(path, encoding="utf-8-sig") as f:
            first = next((ln for ln in f if ln.strip() and not ln.lstrip().startswith("#")), "")
    except (OSError, UnicodeDecodeError):
        return kind  # read_sidecar_csv says what is wrong with the file
    cols = {c.strip().strip('"') for c in first.split(",")}
    return "gesture" if {"gesture", "emotion"} <= cols else kind


def write_sidecar_csv(path: Path, kind: str, items: list[fmt.Annotation]) -> None:
    need = list(fmt.ANNOTATION_FIELDS[kind])
    extra: list[str] = []
    for a in items:
        extra.extend(k for k in a.fields if k not in need and k not in extra)
    cols = need + extra

    def cell(v: Any) -> str:
        if isinstance(v, float):
            return repr(v)
        s = "" if v is None else str(v)
        if "," in s or "\n" in s:
            raise UserError.at(path, 0, f"{kind} field value {s!r} holds a comma or newline; "
                                        "CSV sidecars cannot carry it")
        return s

    lines = [",".join(cols)] + [",".join(cell(a.fields.get(c)) for c in cols) for a in items]
    _write_text(path, "\n".join(lines) + "\n")


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    out = []
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError.at(path, 0, f"cannot read: {getattr(exc, 'strerror', None) or exc}") from None
    for no, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            obj = json.loads(line)
        except ValueError as exc:
            raise InputError.at(path, no, f"not JSON: {exc}") from None
        if not isinstance(obj, dict):
            raise InputError.at(path, no, "not a JSON object")
        out.append(obj)
    return out


def _write_text(path: Path, text: str) -> None:
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError.at(path, 0, f"cannot write: {exc.strerror or exc}") from None


def load_csv(path: str | Path) -> Bundle:
    """A CSV recording with its comment lines and whatever sidecars lie beside it."""
    path = Path(path)
    rec = read_csv(path)
    profile: dict[str, Any] | None = None
    anns: list[fmt.Annotation] = []
    for no, text in _comments(path):
        if text.startswith(PROFILE_COMMENT):
            try:
                profile = json.loads(text[len(PROFILE_COMMENT):])
            except ValueError as exc:
                raise InputError.at(path, no, f"the profile comment is not JSON: {exc}") from None
            if not isinstance(profile, dict):
                raise InputError.at(path, no, "the profile comment is not a JSON object")
            continue
        anns.append(fmt.Annotation("comment", 0.0, {"text": text}))
    read: dict[str, Path] = {}
    for suffix, kind in CSV_SIDECARS.items():
        p = sidecar(path, suffix)
        if not p.exists():
            continue
        kind = sidecar_kind(p, kind)
        if kind in read:
            raise InputError.at(p, 0, f"holds {kind} labels, and so does {read[kind].name}: a recording has "
                                      f"one set of them; remove or rename one of the two")
        read[kind] = p
        anns.extend(read_sidecar_csv(p, kind))
    p = sidecar(path, ANNOTATIONS_SIDECAR)
    if p.exists():
        for no, obj in enumerate(_read_jsonl(p), 1):
            kind = obj.pop("kind", None)
            try:
                clean = fmt.check_annotation(str(kind or ""), obj)
            except ValueError as exc:
                raise InputError.at(p, no, str(exc)) from None
            anns.append(fmt.Annotation(str(kind), fmt.annotation_time(clean), clean))
    events: list[fmt.Event] = []
    p = sidecar(path, EVENTS_SIDECAR)
    if p.exists():
        for no, obj in enumerate(_read_jsonl(p), 1):
            topic, t = obj.get("topic"), obj.get("t", 0.0)
            if not isinstance(topic, str) or not topic or "/" in topic or isinstance(t, bool) \
                    or not isinstance(t, (int, float)):
                raise InputError.at(p, no, "an event needs a 'topic' (no '/') and a numeric 't'")
            events.append(fmt.Event(topic, float(t), obj))
    return Bundle(rec.data, rec.rate, rec.t0, profile, anns, events, path)


def save_csv(path: str | Path, b: Bundle) -> list[Path]:
    """Write ``b`` as CSV interchange plus the sidecars it needs; returns every file written."""
    path = Path(path)
    if b.gaps:
        # DESIGN.md's interchange CSV has a uniform t: it cannot say that samples are missing.
        raise UserError.at(b.source or path, 0,
                           f"has {len(b.gaps)} gap(s) ({sum(m for _, m in b.gaps)} samples missing), which "
                           "CSV interchange (uniform t) cannot hold; keep the native recording "
                           "(any MCAP reader opens it)")
    comments = []
    if b.profile is not None:
        comments.append(PROFILE_COMMENT + " " + json.dumps(b.profile, sort_keys=True, separators=(",", ":")))
    comments.extend(str(a.fields.get("text", "")) for a in b.annotations if a.kind == "comment")
    data = np.asarray(b.samples, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != 4:
        raise UserError.at(path, 0, f"the CSV interchange format holds 4 channels; this recording has "
                                    f"{data.shape[1] if data.ndim == 2 else data.shape}")
    if data.shape[0] < 2:
        raise UserError.at(path, 0, "the CSV interchange format needs at least two samples")
    written = [write_csv(path, data, b.rate, b.t0, comments)]
    by_kind: dict[str, list[fmt.Annotation]] = {}
    for a in b.annotations:
        by_kind.setdefault(a.kind, []).append(a)
    for suffix, kind in CSV_SIDECARS.items():
        p = sidecar(path, suffix)
        if kind in by_kind:
            write_sidecar_csv(p, kind, by_kind.pop(kind))
            written.append(p)
    by_kind.pop("comment", None)
    if by_kind:
        p = sidecar(path, ANNOTATIONS_SIDECAR)
        lines = [json.dumps({"kind": a.kind, **a.fields}, separators=(",", ":"), allow_nan=False)
                 for items in by_kind.values() for a in items]
        _write_text(p, "\n".join(lines) + "\n")
        written.append(p)
    if b.events:
        p = sidecar(path, EVENTS_SIDECAR)
        _write_text(p, "\n".join(json.dumps(e.data, separators=(",", ":"), allow_nan=False)
                                 for e in b.events) + "\n")
        written.append(p)
    return written


# ----------------------------------------------------------------- native side


def load_native(path: str | Path) -> Bundle:
    rec = open_recording(path)
    return Bundle(rec.samples, rec.rate, rec.t0, rec.profile, list(rec.annotations), list(rec.events), rec.path,
                  list(rec.gaps))


def save_native(path: str | Path, b: Bundle) -> list[Path]:
    """Write ``b`` as a native recording (temporary name, then renamed into place)."""
    path = Path(path)
    data = np.asarray(b.samples)
    with replaced_atomically(path) as tmp:
        w = RecordingWriter(tmp, b.rate, b.profile, channels=data.shape[1], t0=b.t0, wall_clock=False,
                            chunk_seconds=max(0.1, 32768 / b.rate), chunk_bytes=4 << 20)
        try:
            for a in b.annotations:
                w.annotate(a.kind, **a.fields)
            for e in b.events:
                w.event(e.data, topic=e.topic)
            row, index = 0, 0
            for at, missing in [*b.gaps, (data.shape[0], 0)]:  # each gap-free span at its own index
                if at > row:
                    w.append(data[row:at], index=index)
                index += at - row + missing
                row = at
        finally:
            w.close()
    return [path]


LOADERS: dict[str, Callable[[Path], Bundle]] = {".csv": load_csv, fmt.EXTENSION: load_native}
SAVERS: dict[str, Callable[[Path, Bundle], list[Path]]] = {".csv": save_csv, fmt.EXTENSION: save_native}


def _pick(table: dict[str, Any], path: Path, what: str) -> Any:
    fn = table.get(path.suffix.lower())
    if fn is None:
        got = f"'{path.suffix}'" if path.suffix else "no extension"
        raise InputError.at(path, 0, f"unsupported recording format ({got}) to {what}; "
                                     f"supported: {', '.join(sorted(table))}")
    return fn


def load(path: str | Path) -> Bundle:
    path = Path(path)
    return _pick(LOADERS, path, "read")(path)


def save(path: str | Path, b: Bundle) -> list[Path]:
    path = Path(path)
    return _pick(SAVERS, path, "write")(path, b)


def convert(src: str | Path, dst: str | Path) -> list[Path]:
    """Convert between the native format and CSV interchange (by extension); returns the files written."""
    src, dst = Path(src), Path(dst)
    if src.resolve() == dst.resolve():
        raise UserError.at(dst, 0, "the output is the input file")
    _pick(SAVERS, dst, "write")  # refuse a bad output name before reading anything
    return save(dst, load(src))
