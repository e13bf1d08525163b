"""Where the raw samples sat at the ADC's rail, by absolute sample index.

The bandpass stage marks raw samples at the rail (:func:`bioai2d.dsp.bandpass.railed`);
the spike detector emits its pulses a hop or a refractory time later, so it
keeps the recent railed stretches here and asks, per pulse, which channels
were railed around it. A pure state object: runs in, channels out.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

#: At most this many railed stretches are kept (a channel stuck at its rail
#: is one stretch; a noisy one bouncing on it, many): the oldest go first.
MAX_RUNS = 256


@dataclass
class RailRuns:
    """Railed stretches ``(start, end, channel bits)``, oldest first, ``end`` exclusive."""

    runs: deque = field(default_factory=lambda: deque(maxlen=MAX_RUNS))

    def add(self, index: int, mask: np.ndarray) -> None:
        """A block's (n, C) railed mask, its first row at sample ``index``."""
        rows = mask.any(axis=1)
        if not rows.any():
            return
        edges = np.flatnonzero(np.diff(np.r_[False, rows, False].astype(np.int8)))
        weights = 1 << np.arange(mask.shape[1])
        for a, b in zip(edges[0::2], edges[1::2]):
            bits = int(np.bitwise_or.reduce(mask[a:b] @ weights))
            s, e = index + int(a), index + int(b)
            if self.runs and self.runs[-1][1] == s:  # continues across the block boundary
                ps, _, pb = self.runs.pop()
                s, bits = ps, pb | bits
            self.runs.append((s, e, bits))

    def channels(self, lo: int, hi: int) -> tuple[int, ...]:
        """The channels railed anywhere in samples ``[lo, hi)``."""
        bits = 0
        for s, e, b in reversed(self.runs):
            if e <= lo:
                break  # (the runs are in order: the rest are older)
            if s < hi:
                bits |= b
        return tuple(k for k in range(bits.bit_length()) if bits >> k & 1)

    def copy(self) -> "RailRuns":
        return RailRuns(deque(self.runs, maxlen=self.runs.maxlen))

    def forget(self, before: int) -> None:
        """Drop the stretches that end before sample ``before``."""
        while self.runs and self.runs[0][1] <= before:
            self.runs.popleft()
