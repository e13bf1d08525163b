"""Recordings: the native format (MCAP, see docs/recording.md), and the one choice of reader by extension.

Pure file I/O, no asyncio: the ``recorder`` sink and the ``replay`` source are
the thin async adapters around it.

* :class:`RecordingWriter` / :func:`write_recording`: write the native format.
* :func:`open_recording`: read it (up to any damage, with a warning).
* :func:`read_recording`: read any supported recording by its extension
  (:data:`READERS`: ``.csv`` interchange, ``.mcap`` native); this is what
  ``replay``, ``process``, ``record`` and ``convert`` share.
* :func:`stretches`: a recording's rows as the gap-free blocks of its stream, each at its
  stream index (what ``replay`` plays, for offline code that runs a recording through kernels).
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from ..csvio import read_csv
from ..errors import InputError
from .format import EXTENSION, Annotation, Event
from .reader import Damage, NativeRecording, open_recording
from .writer import RecordingWriter, write_recording

__all__ = [
    "Annotation", "Damage", "Event", "EXTENSION", "NativeRecording", "READERS", "Recording",
    "RecordingWriter", "open_recording", "read_recording", "stretches", "write_recording",
]


class Recording(Protocol):
    """What a reader returns: (n, 4) float64 volts at ``rate`` Hz, row 0 at ``t0`` s."""

    path: Path
    rate: float
    t0: float
    data: np.ndarray


#: The one place a recording reader is chosen: lower-case file extension -> reader.
READERS: dict[str, Callable[[Path], Recording]] = {
    ".csv": read_csv,
    EXTENSION: open_recording,
}


def read_recording(path: str | Path) -> Recording:
    """Read a recording with the reader for its extension (:class:`InputError` if none)."""
    path = Path(path)
    ext = path.suffix.lower()
    reader = READERS.get(ext)
    if reader is None:
        supported = ", ".join(sorted(READERS))
        what = f"'{path.suffix}'" if path.suffix else "no extension"
        raise InputError.at(path, 0, f"unsupported recording format ({what}); supported: {supported}")
    return reader(path)


def stretches(rows: int, gaps=()) -> list[tuple[int, int, int, int]]:
    """The gap-free stretches of ``rows`` rows with ``gaps`` (``(row, missing)``: samples missing
    before that row, as :attr:`NativeRecording.gaps`; a CSV recording has none), as
    ``(index, start, stop, missing)``: rows ``start:stop`` are stream indices ``index:index + stop -
    start`` counted from row 0 (a recording's time axis is ``t0 + index / rate``), ``missing`` the
    samples lost just before them (a block's ``gap_before``). The last one's end is where the stream
    ends; with no gaps it is the one stretch ``(0, 0, rows, 0)``."""
    out: list[tuple[int, int, int, int]] = []
    row = index = lost = 0
    for at, missing in sorted((int(r), int(m)) for r, m in gaps):
        at = min(max(at, row), rows)
        if at > row:
            out.append((index, row, at, lost))
            index, row, lost = index + at - row, at, 0
        if missing > 0 and at < rows:  # (a gap after the last row holds no time of the recording)
            index, lost = index + missing, lost + missing
    if rows > row:
        out.append((index, row, rows, lost))
    return out
