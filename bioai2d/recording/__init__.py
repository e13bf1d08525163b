"""Recordings: the native format (MCAP, see docs/recording.md), and the one choice of reader by extension.

Pure file I/O, no asyncio: the ``recorder`` sink and the ``replay`` source are
the thin async adapters around it.

* :class:`RecordingWriter` / :func:`write_recording`: write the native format.
* :func:`open_recording`: read it (up to any damage, with a warning).
* :func:`read_recording`: read any supported recording by its extension
  (:data:`READERS`: ``.csv`` interchange, ``.mcap`` native); this is what
  ``replay``, ``process``, ``record`` and ``convert`` share.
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
    "RecordingWriter", "open_recording", "read_recording", "write_recording",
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
