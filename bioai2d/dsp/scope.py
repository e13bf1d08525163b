"""A min/max envelope of a multichannel stream, for display (the dashboard's scope).

A 10 kHz, 4-channel stream is 40 000 numbers a second: far more than a
browser needs to draw a trace a few hundred pixels wide, and too much to push
over a websocket to every page. An oscilloscope's "peak detect" mode keeps,
for every bin of ``bin_len`` samples, the channel's minimum and maximum: a
spike narrower than a bin still shows at its full height (plain decimation
would miss it), and the noise band keeps its true width.

Design, and why:

* **Bins are aligned to the absolute sample index** (bin ``k`` holds samples
  ``k * bin_len ... (k + 1) * bin_len - 1``) and **frames** of ``frame_bins``
  bins likewise, so the output is a function of the sample stream alone,
  whatever the block size (hypothesis-tested in ``tests/test_dashboard.py``).
* A frame is emitted once the stream has passed its end, so a page gets one
  message per frame (~10/s) rather than one per bin or per block.
* A **gap** in the index (a serial link's lost samples) ends the bin and the
  frame it falls in: a frame is a run of consecutive bins, never bridging a gap,
  and a bin holds only the samples that arrived.
* **Never NaN**: non-finite samples are ignored (``fmin``/``fmax`` skip NaN);
  a bin with none finite reads 0.

Pure numpy, an explicit :class:`ScopeState`, no asyncio (``plugins/scope.py`` is
the stage).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, InputError


@dataclass(frozen=True, slots=True)
class ScopeFrame:
    """A run of consecutive bins: bin ``first`` starts at sample ``first * bin_len``.

    ``lo`` and ``hi`` are (bins, channels) float64, finite.
    """

    first: int
    bin_len: int
    lo: np.ndarray
    hi: np.ndarray

    @property
    def index(self) -> int:
        return self.first * self.bin_len

    @property
    def bins(self) -> int:
        return int(self.lo.shape[0])


@dataclass
class ScopeState:
    """What the envelope carries across blocks (handed over on hot-swap)."""

    bin_len: int
    frame_bins: int
    channels: int | None = None
    next_index: int | None = None  # one past the last sample seen
    part_bin: int | None = None  # the bin still open (its last samples may be in the next block)
    part_lo: np.ndarray | None = None
    part_hi: np.ndarray | None = None
    # Completed bins of the frame still open (consecutive, within one frame).
    run_first: int | None = None
    run_lo: list[np.ndarray] = field(default_factory=list)
    run_hi: list[np.ndarray] = field(default_factory=list)

    def copy(self) -> "ScopeState":
        c = ScopeState(self.bin_len, self.frame_bins, self.channels, self.next_index, self.part_bin,
                       None if self.part_lo is None else self.part_lo.copy(),
                       None if self.part_hi is None else self.part_hi.copy(),
                       self.run_first, [a.copy() for a in self.run_lo], [a.copy() for a in self.run_hi])
        return c


def scope_layout(rate: float, points: float, frame: float) -> tuple[int, int]:
    """``(bin_len, frame_bins)`` for ``points`` bins per second per channel and frames of ~``frame`` s."""
    if not (math.isfinite(rate) and rate > 0):
        raise ConfigError(f"scope: sample rate must be positive, got {rate!r}")
    if not (math.isfinite(points) and points > 0):
        raise ConfigError(f"scope: points must be positive, got {points!r}")
    if not (math.isfinite(frame) and frame > 0):
        raise ConfigError(f"scope: frame must be positive, got {frame!r}")
    bin_len = max(1, int(round(rate / points)))
    frame_bins = max(1, int(round(frame * rate / bin_len)))
    return bin_len, frame_bins


def scope_step(st: ScopeState, index: int, data: np.ndarray) -> list[ScopeFrame]:
    """Feed the samples ``data`` (n, channels), the first at stream ``index``; return finished frames."""
    data = np.asarray(data, dtype=np.float64)
    if data.ndim != 2:
        raise InputError(f"scope: expected samples of shape (n, channels), got {data.shape}")
    if st.channels is None:
        st.channels = int(data.shape[1])
    elif data.shape[1] != st.channels:
        raise InputError(f"scope: channel count changed from {st.channels} to {data.shape[1]}")
    n = int(data.shape[0])
    out: list[ScopeFrame] = []
    if n == 0:
        return out
    if st.next_index is not None and index < st.next_index:
        raise InputError(f"scope: samples went back in time (index {index} after {st.next_index})")
    L = st.bin_len
    if st.next_index is not None and index > st.next_index:
        # A gap: the open bin and the open frame end where the samples stopped.
        _close_part(st, out)
        _end_run(st, out)
    clean = np.where(np.isfinite(data), data, np.nan)
    bins = (index + np.arange(n, dtype=np.int64)) // L
    starts = np.flatnonzero(np.diff(bins)) + 1
    starts = np.concatenate(([0], starts))
    with np.errstate(invalid="ignore"):  # an all-NaN bin gives NaN without a warning
        lo = np.fmin.reduceat(clean, starts, axis=0)
        hi = np.fmax.reduceat(clean, starts, axis=0)
    nos = bins[starts]
    if st.part_bin is not None:
        if st.part_bin == nos[0]:
            lo[0] = np.fmin(lo[0], st.part_lo)
            hi[0] = np.fmax(hi[0], st.part_hi)
        else:  # pragma: no cover - contiguous samples always continue the open bin
            _close_part(st, out)
        st.part_bin = st.part_lo = st.part_hi = None
    end = index + n
    st.next_index = end
    complete = len(nos) if end % L == 0 else len(nos) - 1
    for k in range(complete):
        _add_bin(st, int(nos[k]), lo[k], hi[k], out)
    if complete < len(nos):
        st.part_bin, st.part_lo, st.part_hi = int(nos[-1]), lo[-1].copy(), hi[-1].copy()
    return out


def scope_flush(st: ScopeState) -> list[ScopeFrame]:
    """End of stream: the open bin and frame as they are."""
    out: list[ScopeFrame] = []
    _close_part(st, out)
    _end_run(st, out)
    return out


def _close_part(st: ScopeState, out: list[ScopeFrame]) -> None:
    if st.part_bin is not None:
        _add_bin(st, st.part_bin, st.part_lo, st.part_hi, out)  # type: ignore[arg-type]
        st.part_bin = st.part_lo = st.part_hi = None


def _add_bin(st: ScopeState, no: int, lo: np.ndarray, hi: np.ndarray, out: list[ScopeFrame]) -> None:
    B = st.frame_bins
    if st.run_first is not None and (no != st.run_first + len(st.run_lo) or no // B != st.run_first // B):
        _end_run(st, out)
    if st.run_first is None:
        st.run_first = no
    st.run_lo.append(np.nan_to_num(lo, nan=0.0))
    st.run_hi.append(np.nan_to_num(hi, nan=0.0))
    if (no + 1) % B == 0:  # the frame's last bin: the frame is complete
        _end_run(st, out)


def _end_run(st: ScopeState, out: list[ScopeFrame]) -> None:
    if st.run_first is None:
        return
    out.append(ScopeFrame(st.run_first, st.bin_len, np.vstack(st.run_lo), np.vstack(st.run_hi)))
    st.run_first = None
    st.run_lo = []
    st.run_hi = []
