"""Which labelled windows train a model and which are held out to measure it (``--holdout``).

* **people or recordings**: the windows of the named participants (the labels' ``participant``
  column, else a recording's file stem) or of the named recordings (file stems); a person with
  several recordings can hold one of them out;
* **time** (``--holdout time``): the last ``fraction`` of every labelled span's windows (at least
  one), so that one person with one recording still gets a figure on windows the model never saw.
  A window that overlaps the first held-out one trains neither (windows overlap by half: a sample
  in both would leak), so a span of one or two windows gives nothing to training;
* **none**: everything trains, nothing is measured;
* the **default**: the people of the last recording; if they are everyone, the last recording; if
  it is the only one, time.

:func:`split` is a pure function of a WindowSet's labels and times; it returns the two masks and
a :class:`Holdout` that says what was done (for the log and the model's metadata).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from ..errors import UserError
from .dataset import WindowSet

#: The fraction of each span that ``--holdout time`` keeps out by default.
TIME_FRACTION = 0.25
KEYWORDS = ("none", "time")


@dataclass(frozen=True)
class Holdout:
    """What is held out: ``by`` one of ``people`` (participants or recordings: ``names``), ``time``
    (the last ``fraction`` of each span) or ``none``."""

    by: str
    names: tuple[str, ...] = ()
    fraction: float = TIME_FRACTION

    def describe(self) -> str:
        if self.by == "none":
            return "nothing held out (--holdout none): no held-out figure"
        if self.by == "time":
            return f"held out: the last {100 * self.fraction:g} % of every labelled span"
        return f"held out: {', '.join(self.names)}"

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["names"] = list(self.names)
        return d


def parse(values: list[str], fraction: float = TIME_FRACTION) -> Holdout | None:
    """``--holdout`` values -> a Holdout, or None for the default (decided once the data are known)."""
    if not 0 < fraction < 1:
        raise UserError(f"--holdout-fraction {fraction:g}: need a fraction between 0 and 1")
    words = [v for v in values if v in KEYWORDS]
    if words and len(values) > 1:
        raise UserError(f"--holdout {words[0]} cannot be combined with other --holdout values")
    if not values:
        return None
    if words:
        return Holdout(words[0], (), fraction)
    return Holdout("people", tuple(dict.fromkeys(values)), fraction)


def default_holdout(ws: WindowSet, fraction: float = TIME_FRACTION) -> Holdout:
    """The last recording's people, else the last recording, else time (one recording)."""
    last = len(ws.recordings) - 1
    people = tuple(ws.participants[g] for g in np.unique(ws.group[ws.recording == last]))
    if set(people) != set(ws.participants):
        return Holdout("people", people, fraction)
    if len(ws.recordings) > 1:
        return Holdout("people", (ws.recordings[last],), fraction)
    return Holdout("time", (), fraction)


def time_masks(ws: WindowSet, fraction: float) -> tuple[np.ndarray, np.ndarray]:
    """(train, test): in every span, its last ``ceil(fraction * n)`` windows by start are held out
    (at least one), and those that end before the first of them starts train."""
    train, test = np.zeros(len(ws), bool), np.zeros(len(ws), bool)
    for sp in np.unique(ws.span):
        idx = np.flatnonzero(ws.span == sp)
        idx = idx[np.argsort(ws.start[idx], kind="stable")]
        held = idx[len(idx) - int(np.ceil(fraction * len(idx))):]
        test[held] = True
        rest = idx[:len(idx) - len(held)]
        train[rest[ws.end[rest] <= ws.start[held[0]]]] = True
    return train, test


def masks(ws: WindowSet, h: Holdout) -> tuple[np.ndarray, np.ndarray]:
    """(train, test) masks of ``ws`` for ``h``; a name that is neither a participant nor a
    recording is a UserError that lists both."""
    if h.by == "none":
        return np.ones(len(ws), bool), np.zeros(len(ws), bool)
    if h.by == "time":
        return time_masks(ws, h.fraction)
    unknown = [n for n in h.names if n not in ws.participants and n not in ws.recordings]
    if unknown:
        raise UserError(f"--holdout {', '.join(unknown)}: no such participant or recording (participants: "
                        f"{', '.join(ws.participants)}; recordings: {', '.join(ws.recordings)})")
    people = np.isin(np.array(ws.participants)[ws.group], h.names)
    recordings = np.isin(np.array(ws.recordings)[ws.recording], h.names)
    test = people | recordings
    return ~test, test


def split(ws: WindowSet, h: Holdout | None) -> tuple[WindowSet, WindowSet, Holdout]:
    """(training windows, held-out windows, the holdout used)."""
    h = h or default_holdout(ws)
    train, test = masks(ws, h)
    if not train.any():
        raise UserError(f"{h.describe()}: that is every window, nothing is left to train on "
                        f"(hold out one recording with --holdout STEM, or --holdout time)")
    if h.by != "none" and not test.any():
        raise UserError(f"{h.describe()}: that leaves no window to measure on")
    return ws.subset(train), ws.subset(test), h
