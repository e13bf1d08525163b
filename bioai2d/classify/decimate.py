"""A streaming decimator for the classifier's band (50-600 Hz): a linear-phase FIR, then every M-th sample.

The pad's signal of interest is the seed's 50-600 Hz band (Supp. Note 5). At
the ADC's 10 kHz that is oversampled about 8 times, and every transform after
this costs in proportion to the samples it sees, so the classifier keeps one
sample in ``factor`` (default: 5, i.e. 2 kHz) of the summed channels.

What is kept is exactly the band: the lowpass passes 0-600 Hz flat (ripple
below 0.01 dB) and stops by at least 60 dB everything that would fold into
0-600 Hz at the new rate (above ``rate/factor - 600`` Hz, 1400 Hz at 2 kHz).
The transition band between them aliases only into 600-1000 Hz, outside the
band. ``tests/test_classify_kernels.py`` checks both.

Linear phase (a symmetric FIR, not an IIR) so that a pulse keeps its shape and
its time: output sample ``j`` is the filtered input at index ``j * factor``
exactly (the FIR's delay of ``half`` samples is compensated by index), so
decimated samples line up with the Spike and Touch indices.

Streaming: :class:`DecimatorState` carries the last ``taps - 1`` inputs; the
outputs are a function of the absolute sample index, whatever the block split
(each output is one dot product over the same 2 * half + 1 inputs). Output
``j`` needs inputs up to ``j * factor + half``: it is delayed by ``half``
samples (2.4 ms at 10 kHz).
"""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import scipy.signal as sig

from ..errors import ConfigError, InputError

#: Edge of the band that must pass untouched (Hz).
BAND_HIGH = 600.0


def decimation_factor(rate: float, band_high: float = BAND_HIGH, min_out_rate: float = 2000.0) -> int:
    """The largest M with rate / M >= min_out_rate (2 kHz keeps 600 Hz with a 400 Hz guard)."""
    if not rate > 0:
        raise ConfigError(f"decimator: sample rate must be positive, got {rate!r}")
    if min_out_rate < 2 * band_high:
        raise ConfigError(f"decimator: output rate {min_out_rate:g} Hz cannot hold a {band_high:g} Hz band")
    return max(1, int(rate // min_out_rate))


@lru_cache(maxsize=16)
def design(rate: float, factor: int, band_high: float = BAND_HIGH) -> np.ndarray:
    """Symmetric lowpass taps (odd length): pass 0..band_high, stop from rate/factor - band_high."""
    if factor == 1:
        return np.ones(1)
    out_rate = rate / factor
    stop = out_rate - band_high
    if stop <= band_high:
        raise ConfigError(f"decimator: {rate:g} Hz / {factor} leaves no room for a {band_high:g} Hz band")
    width = (stop - band_high) / (rate / 2)
    # Kaiser window design for 70 dB: some margin over the 60 dB promised.
    numtaps, beta = sig.kaiserord(70.0, width)
    numtaps |= 1  # odd: a whole-sample delay
    cutoff = (band_high + stop) / 2
    return sig.firwin(numtaps, cutoff, window=("kaiser", beta), fs=rate)


@dataclass
class DecimatorState:
    """``tail``: the inputs [next_index - len(tail), next_index); ``next_out``: next output index / factor."""

    next_index: int | None = None
    tail: np.ndarray = field(default_factory=lambda: np.zeros(0))
    next_out: int = 0

    def copy(self) -> "DecimatorState":
        return copy.deepcopy(self)


class Decimator:
    """``step(index, x)`` -> (first output number j0, outputs y[j0:]) with y[j] = (h * x)(j * factor)."""

    def __init__(self, rate: float, factor: int, state: DecimatorState | None = None):
        self.rate = float(rate)
        self.factor = int(factor)
        self.taps = design(self.rate, self.factor)
        self.half = (self.taps.size - 1) // 2
        self._rev = self.taps[::-1].copy()  # (symmetric, but the dot product is written as a convolution)
        self.state = state if state is not None else DecimatorState()

    def step(self, index: int, x: np.ndarray) -> tuple[int, np.ndarray]:
        st, M, h = self.state, self.factor, self.half
        x = np.asarray(x, dtype=np.float64).ravel()
        if st.next_index is None:
            # the stream starts here: what came before counts as zeros
            st.next_index = int(index)
            st.tail = np.zeros(2 * h)
            st.next_out = -(-int(index) // M)  # the first output at or after the stream's start
        if index < st.next_index:
            raise InputError(f"decimator: block at {index} before the end of the previous one ({st.next_index})")
        if index > st.next_index:
            # a serial gap: the missing samples count as zeros (at most the FIR's span matters)
            missing = int(index - st.next_index)
            x = np.concatenate([np.zeros(min(missing, 2 * h + M)), x])
            if missing > 2 * h + M:
                skip_to = int(index) - (2 * h + M)
                st.tail = np.zeros(2 * h)
                st.next_index = skip_to
                st.next_out = max(st.next_out, -(-(skip_to - h) // M))
        base = st.next_index - 2 * h  # index of xx[0]
        xx = np.concatenate([st.tail, x])
        end = base + xx.size  # one past the last input
        # output m*M needs inputs [m*M - h, m*M + h]
        last = (end - 1 - h) // M
        j0 = st.next_out
        if last >= j0:
            pos = np.arange(j0, last + 1) * M - h - base
            win = np.lib.stride_tricks.sliding_window_view(xx, 2 * h + 1)[pos]
            y = win @ self._rev
            st.next_out = last + 1
        else:
            y = np.zeros(0)
        st.tail = xx[xx.size - 2 * h:] if h else np.zeros(0)
        st.next_index = end
        return j0, y
