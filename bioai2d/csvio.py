"""The CSV interchange format: oscilloscope and DAQ exports, test fixtures, replays.

Format (``docs``/DESIGN.md, "Conventions")::

    # any number of comment lines (first non-blank character '#'), anywhere
    t,v1,v2,v3,v4[,extra,...]
    0.000000,0.0012,-0.0003,0.0001,0.0020[,...]
    0.000100,...

* The header is the first line that is neither blank nor a comment. Its first
  five columns must be ``t,v1,v2,v3,v4`` in that order (case and surrounding
  spaces/double quotes are ignored). Further columns are allowed; their names
  must be non-empty and unique, every row must have a value for each, and their
  values are not parsed (they are ignored here; ``extra_columns`` names them).
* Fields are separated by commas; no quoting inside data rows.
* ``t`` is in seconds at a uniform rate, ``v1..v4`` in volts; every value must
  be a finite number.
* Blank lines and comment lines are skipped anywhere; line numbers in errors
  always refer to the real lines of the file (1-based).
* Text is UTF-8 (ASCII is fine; a UTF-8 byte-order mark is accepted).

Uniformity. The reference ``step`` is the mean of the steps ``t[i+1] - t[i]``
that lie within half the median step of the median (so a gap does not skew it).
Every step must satisfy ``|dt - step| <= min(1e-3 * step + (u[i] + u[i+1]) / 2,
step / 2)``, where ``u[i]`` is the unit of the last printed digit of ``t`` on row
``i`` (``1e-6`` for ``0.000100``, ``1e-10`` for ``1.000000E-04``): each printed
value may be off by half a unit, but a deviation of half a step or more is a
missing or extra sample whatever the precision. A tiny floating-point allowance
is added. The first step outside that band is reported with the expected and
the found step. ``t`` must strictly increase.

Rate. ``rate = (n - 1) / (t[-1] - t[0])``, then rounded to the shortest decimal
number (fewest significant digits) that lies within the uncertainty the
printed precision of ``t`` leaves on it, so that 10 kHz written with six decimals
reads back as exactly ``10000.0`` and a rate written with full ``repr``
precision reads back as that rate.

Speed: the fast path hands the data rows to :func:`numpy.loadtxt` in one call
(about half a second for 600,000 rows); only when that fails does a
line-by-line scan run, to name the first bad line.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from itertools import repeat
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from .atomic import replaced_atomically
from .errors import InputError, UserError

__all__ = ["CsvRecording", "read_csv", "write_csv", "HEADER", "STEP_RTOL"]

#: The mandatory leading columns, in order.
HEADER: tuple[str, ...] = ("t", "v1", "v2", "v3", "v4")
#: Relative tolerance of each t step against the median step (see module doc).
STEP_RTOL = 1e-3

_EPS = np.finfo(np.float64).eps
# First characters for which a line needs a closer look (blank, comment or indented).
_LOOK_CLOSER = frozenset({"", "#", " ", "\t", "\f", "\v"})
_NUM_RE = re.compile(r"^[+-]?(\d*)(?:\.(\d*))?(?:[eE]([+-]?\d+))?$")


@dataclass(frozen=True, eq=False)
class CsvRecording:
    """A CSV recording read by :func:`read_csv`.

    ``data`` is an (n, 4) C-contiguous float64 array of v1..v4 in volts, row i
    sampled at ``t0 + i / rate`` seconds. ``extra_columns`` names the header's
    columns after v4 (their values are not parsed). ``first_line`` is the
    1-based line number of the first data row in the file.
    """

    path: Path
    rate: float
    t0: float
    data: np.ndarray
    extra_columns: tuple[str, ...] = ()
    first_line: int = 0
    header_line: int = field(default=0)

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.data.shape[0])

    @property
    def duration(self) -> float:
        """``n / rate`` seconds: the span covered by the samples (one step past the last t)."""
        return self.n / self.rate

    def times(self) -> np.ndarray:
        """The uniform time axis ``t0 + i / rate`` (seconds)."""
        return self.t0 + np.arange(self.n) / self.rate


# --------------------------------------------------------------------- reading


def _err(path: Path | str, line: int, message: str) -> InputError:
    return InputError.at(path, line, message)


def _show(text: str, limit: int = 60) -> str:
    """A line or field quoted for an error message, shortened if long."""
    text = text.rstrip("\r\n")
    if len(text) > limit:
        text = text[: limit - 3] + "..."
    return repr(text)


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise _err(path, 0, "no such file") from None
    except IsADirectoryError:
        raise _err(path, 0, "is a directory, not a CSV file") from None
    except PermissionError:
        raise _err(path, 0, "cannot read: permission denied") from None
    except OSError as exc:
        raise _err(path, 0, f"cannot read: {exc.strerror or exc}") from None
    if not raw:
        raise _err(path, 0, "empty file (expected a header line 't,v1,v2,v3,v4' and data rows)")
    if raw[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise _err(path, 1, "UTF-16 text; save the CSV as UTF-8 or ASCII")
    nul = raw.find(b"\x00")
    if nul >= 0:
        line = raw.count(b"\n", 0, nul) + 1
        raise _err(path, line, "binary data (NUL byte), not a text CSV file")
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        # Offsets are in the raw bytes (a BOM, if any, is 3 bytes and no newline).
        line = raw.count(b"\n", 0, exc.start) + 1
        bad = raw[exc.start : exc.start + 1].hex()
        raise _err(path, line, f"not UTF-8 text (byte 0x{bad}); is this a binary file?") from None
    if "\r" in text:
        text = text.replace("\r\n", "\n").replace("\r", "\n")
    return text


def _is_data(line: str) -> bool:
    """Not blank and not a comment (first non-blank character '#')."""
    return line.strip()[:1] not in ("", "#")


def _parse_header(path: Path, lines: list[str]) -> tuple[int, list[str]]:
    """Index (0-based) of the header line and its column names."""
    h = next((i for i, line in enumerate(lines) if _is_data(line)), None)
    if h is None:
        raise _err(path, 0, "no header line: the file has only comments and blank lines "
                            "(expected 't,v1,v2,v3,v4')")
    raw = lines[h]
    names = [f.strip().strip('"').strip() for f in raw.split(",")]
    want = ",".join(HEADER)
    if [n.lower() for n in names[: len(HEADER)]] != list(HEADER):
        try:
            float(names[0])
            looks_numeric = True
        except ValueError:
            looks_numeric = False
        if looks_numeric:
            msg = f"missing header: expected '{want}' before the data, found the row {_show(raw)}"
        else:
            msg = f"wrong header: expected the columns '{want}' in that order, found {_show(raw)}"
            if len(names) == 1 and (";" in raw or "\t" in raw):
                msg += " (fields must be separated by commas)"
        raise _err(path, h + 1, msg)
    extra = names[len(HEADER):]
    seen = set(HEADER)
    for k, name in enumerate(extra, start=len(HEADER) + 1):
        if not name:
            raise _err(path, h + 1, f"header column {k} has an empty name")
        if name.lower() in seen:
            raise _err(path, h + 1, f"header column {k} {name!r} is a duplicate")
        seen.add(name.lower())
    return h, [*HEADER, *extra]


def _scan_rows(path: Path, rows: Sequence[str], linenos: Sequence[int], names: list[str]) -> np.ndarray:
    """Line-by-line parse naming the first bad line; returns the (n, 5) array if all is well."""
    ncols = len(names)
    out = np.empty((len(rows), len(HEADER)), dtype=np.float64)
    for r, (row, line) in enumerate(zip(rows, linenos)):
        fields = row.split(",")
        if len(fields) != ncols:
            raise _err(path, line, f"row has {len(fields)} field(s), expected {ncols} "
                                   f"({','.join(names)}): {_show(row)}")
        for c in range(len(HEADER)):
            text = fields[c].strip()
            if not text:
                raise _err(path, line, f"{names[c]} is empty: {_show(row)}")
            try:
                value = float(text)
            except ValueError:
                raise _err(path, line, f"{names[c]} is not a number: {_show(text)}") from None
            if not math.isfinite(value):
                raise _err(path, line, f"{names[c]} is not finite: {_show(text)}")
            out[r, c] = value
    return out


def _resolution(text: str) -> float:
    """Unit of the last printed digit of a number: '0.000100' -> 1e-6, '1.5E-04' -> 1e-5."""
    m = _NUM_RE.match(text.strip())
    if m is None:  # 'inf', '1_000' ...: no usable precision, be lenient
        return 0.0
    decimals = len(m.group(2) or "")
    exponent = int(m.group(3) or 0)
    return 10.0 ** (exponent - decimals)


def _units(texts: list[str]) -> np.ndarray:
    """:func:`_resolution` of many numbers, vectorised for the plain ``123.4560`` form."""
    a = np.char.strip(np.array(texts, dtype=str))
    length = np.char.str_len(a)
    dot = np.char.find(a, ".")
    units = 10.0 ** -np.where(dot >= 0, length - dot - 1, 0).astype(np.float64)
    odd = np.flatnonzero((np.char.find(a, "e") >= 0) | (np.char.find(a, "E") >= 0))
    if odd.size:
        units[odd] = [_resolution(str(a[k])) for k in odd]
    return units


def _nicest(value: float, delta: float) -> float:
    """The number with the fewest significant digits within ``delta`` of ``value``."""
    for digits in range(1, 18):
        r = float(f"{value:.{digits}g}")
        if abs(r - value) <= delta:
            return r
    return value


def read_csv(path: str | Path) -> CsvRecording:
    """Read a CSV recording; every problem is an :class:`InputError` naming the file and line."""
    path = Path(path)
    text = _read_text(path)
    lines = text.split("\n")
    h, names = _parse_header(path, lines)
    ncols = len(names)
    body = lines[h + 1 :]
    first = h + 2  # 1-based line number of body[0]

    rows = [s for s in body if s[:1] not in _LOOK_CLOSER or _is_data(s)]
    if not rows:
        raise _err(path, h + 1, "no data rows after the header")
    if len(rows) == len(body):
        first_data = first

        def linenos() -> Sequence[int]:
            return range(first, first + len(rows))
    else:
        first_data = next(first + i for i, s in enumerate(body) if _is_data(s))

        def linenos() -> Sequence[int]:  # only computed on the error paths
            return [first + i for i, s in enumerate(body) if _is_data(s)]

    # Fast path: one numpy call. Any failure -> the scan names the first bad line
    # (or, if numpy was merely stricter than Python's float(), returns the data).
    arr: np.ndarray | None = None
    if ncols == len(HEADER) or set(map(str.count, rows, repeat(","))) == {ncols - 1}:
        try:
            arr = np.loadtxt(rows, delimiter=",", comments=None, dtype=np.float64, ndmin=2,
                             usecols=range(len(HEADER)) if ncols > len(HEADER) else None)
        except ValueError:
            arr = None
        if arr is not None and (arr.shape != (len(rows), len(HEADER)) or not np.isfinite(arr).all()):
            arr = None
    if arr is None:
        arr = _scan_rows(path, rows, linenos(), names)

    n = arr.shape[0]
    if n < 2:
        raise _err(path, first_data, "only one data row: at least two are needed to define the sample rate")
    t = arr[:, 0]
    dt = np.diff(t)

    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        i = int(bad[0])
        ln = linenos()
        t_prev, t_here = rows[i].split(",", 1)[0].strip(), rows[i + 1].split(",", 1)[0].strip()
        msg = f"t does not increase: t={t_here} after t={t_prev} on line {ln[i]}"
        if dt[i] == 0:
            msg += " (is t printed with enough decimals for the sample rate?)"
        raise _err(path, ln[i + 1], msg)

    # Reference step: the mean of the steps near the median (robust to a gap,
    # and free of the last-digit rounding a single printed step carries).
    med = float(np.median(dt))
    near = dt[np.abs(dt - med) <= 0.5 * med]
    step = float(near.mean())
    fp = 8 * _EPS * max(abs(float(t[0])), abs(float(t[-1])))  # float rounding of t values
    tol = STEP_RTOL * step + fp
    off = np.flatnonzero(np.abs(dt - step) > tol)
    if off.size:
        # Allow each step the printed precision of its two t values (each may be
        # off by half a unit of its last digit), but never half a step or more:
        # that is a missing or an extra sample whatever the precision.
        cand = np.unique(np.concatenate([off, off + 1]))
        res = np.zeros(n)
        res[cand] = _units([rows[r].partition(",")[0] for r in cand.tolist()])
        allowed = np.minimum(tol + 0.5 * (res[off] + res[off + 1]), 0.5 * step)
        worse = np.flatnonzero(np.abs(dt[off] - step) > allowed)
        if worse.size:
            j = int(worse[0])
            i = int(off[j])
            ln = linenos()
            raise _err(path, ln[i + 1],
                       f"t is not uniform: step {dt[i]:.9g} s from line {ln[i]} to this line, "
                       f"expected {step:.9g} s (\u00b1{float(allowed[j]):.3g} s)")

    span = float(t[-1] - t[0])
    rate = (n - 1) / span
    # Printed precision of the t column: the finest last-digit unit among a few rows
    # (a trailing zero may be omitted, e.g. repr's '0.1'), never finer than the floats.
    sample = sorted({*range(min(n, 64)), *range(max(0, n - 64), n), *range(0, n, max(1, n // 64))})
    units = [u for u in (_resolution(rows[r].partition(",")[0]) for r in sample) if u > 0]
    unit = max(min(units, default=0.0), _EPS * max(abs(float(t[0])), abs(float(t[-1]))))
    rate = _nicest(rate, rate * (2 * unit / span + 4 * _EPS))

    data = np.ascontiguousarray(arr[:, 1:])
    return CsvRecording(path=path, rate=rate, t0=float(t[0]), data=data,
                        extra_columns=tuple(names[len(HEADER):]),
                        first_line=first_data, header_line=h + 1)


# --------------------------------------------------------------------- writing


def write_csv(path: str | Path, data: np.ndarray, rate: float, t0: float = 0.0,
              comments: Iterable[str] = (), *, decimals: int | None = None) -> Path:
    """Write ``data`` ((n, 4) volts) as a CSV recording with ``t = t0 + i / rate``.

    ``comments`` become ``# `` lines before the header (one per line of each
    string). ``decimals=None`` writes every value with Python's shortest
    round-trip ``repr`` so :func:`read_csv` gives back bit-identical floats;
    an int writes fixed decimals (``%.{decimals}f``) for t and the voltages.
    The file is written to a temporary file beside ``path`` and renamed into
    place, so a reader never sees half a file. Returns ``path``.

    Programming mistakes (bad shape, non-finite values, bad rate) raise
    ``ValueError``; a file that cannot be written raises :class:`UserError`.
    """
    path = Path(path)
    arr = np.asarray(data, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 4:
        raise ValueError(f"data must have shape (n, 4), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError("data contains NaN or Inf, which the CSV format does not allow")
    rate = float(rate)
    if not (math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive finite number, got {rate!r}")
    t0 = float(t0)
    if not math.isfinite(t0):
        raise ValueError(f"t0 must be finite, got {t0!r}")
    if decimals is not None and (int(decimals) != decimals or decimals < 0):
        raise ValueError(f"decimals must be a non-negative int or None, got {decimals!r}")

    t = t0 + np.arange(arr.shape[0]) / rate
    fmt = repr if decimals is None else f"%.{int(decimals)}f".__mod__
    cols = [list(map(fmt, c)) for c in (t.tolist(), *arr.T.tolist())]
    head = [f"# {line}".rstrip() for c in comments for line in str(c).splitlines() or [""]]
    head.append(",".join(HEADER))

    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with replaced_atomically(path) as tmp, open(tmp, "x", encoding="utf-8", newline="\n") as f:
            f.write("\n".join(head))
            f.write("\n")
            if arr.shape[0]:
                f.write("\n".join(map(",".join, zip(*cols))))
                f.write("\n")
    except OSError as exc:
        raise UserError.at(path, 0, f"cannot write: {exc.strerror or exc}") from None
    return path
