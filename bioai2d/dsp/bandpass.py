"""Butterworth bandpass over blocks of multichannel samples (the seed's 50-600 Hz).

The seed (Supp. Note 5, Supp. Figs. 18-19) bandpasses the raw electrode
voltages at 50-600 Hz before looking for pulse peaks: that removes the DC
offset, the baseline drift and most of the triboelectric "slow" component,
and keeps the spike-like pulses.

Design choices, and why:

* Second-order sections (``scipy.signal.butter(..., output="sos")``): an
  8-pole bandpass with a 50 Hz edge at a 10 kHz rate is numerically fragile
  as a single (b, a) polynomial; cascaded biquads are not.
* ``order`` has scipy's meaning: ``butter(order, [low, high], "bandpass")``
  is the bandpass built from an ``order``-pole lowpass prototype, so it has
  ``2 * order`` poles, i.e. ``order`` second-order sections. The default
  ``order=4`` is an 8-pole filter (24 dB/octave on each skirt).
* State is float64 and carried across blocks in an explicit
  :class:`BandpassState` (``zi`` of shape ``(n_sections, 2, channels)``).
  ``sosfilt`` with carried ``zi`` computes exactly the same recursion whatever
  the block boundaries, so the output is bit-identical for any split.
* The state starts in steady state for the first sample of each channel
  (``sosfilt_zi * x0``): the ADC's DC offset is volts, and starting from zero
  state would make the filter ring for tens of ms at start-up (the ringing of
  a volt-sized step dwarfs mV-sized pulses).
* Non-finite samples (and absurd magnitudes, see :data:`SANE_LIMIT`) would
  poison the recursion forever, so they are replaced by the channel's last good
  value (holding the input is the gentlest repair for an IIR filter: no step)
  and counted. Before a channel's first good sample its output is 0 and its
  state is created at that first good sample, again so that the result does not
  depend on how the stream is cut into blocks.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, InputError

# scipy.signal is imported on first use, not with this module: importing it
# takes ~1 s (scipy 1.17 pulls in scipy.stats through it), which commands that
# never filter (validate, plugins, ...) should not pay.

#: Samples with |v| above this (volts) are treated like NaN. No ADC front end
#: produces them; letting 1e300 into the filter would overflow to inf/NaN.
SANE_LIMIT = 1.0e6


def design_bandpass(rate: float, low: float = 50.0, high: float = 600.0, order: int = 4,
                    notch: tuple[float, ...] = (), notch_q: float = 30.0) -> np.ndarray:
    """Second-order sections of a Butterworth bandpass; raises ConfigError naming the bad field.

    ``order`` is the prototype order (scipy's meaning): the result has
    ``order`` sections and ``2 * order`` poles. ``notch``: frequencies (Hz)
    each removed by one more section, a notch of quality ``notch_q`` (mains hum
    at 50/60 Hz and its odd harmonics, which the 50 Hz edge lets through).
    """
    rate = float(rate)
    if not math.isfinite(rate) or rate <= 0:
        raise ConfigError(f"bandpass: sample rate must be positive, got {rate!r}")
    if isinstance(order, bool) or int(order) != order or not 1 <= int(order) <= 16:
        raise ConfigError(f"bandpass: order must be an integer in 1..16, got {order!r}")
    low = float(low)
    high = float(high)
    if not math.isfinite(low) or low <= 0:
        raise ConfigError(f"bandpass: low must be a positive frequency in Hz, got {low!r}")
    if not math.isfinite(high) or high <= 0:
        raise ConfigError(f"bandpass: high must be a positive frequency in Hz, got {high!r}")
    if not low < high:
        raise ConfigError(f"bandpass: low ({low:g} Hz) must be below high ({high:g} Hz)")
    if not high < rate / 2:
        raise ConfigError(
            f"bandpass: high ({high:g} Hz) must be below the Nyquist frequency "
            f"(rate/2 = {rate / 2:g} Hz)"
        )
    from scipy.signal import butter, iirnotch

    sos = butter(int(order), [low, high], btype="bandpass", fs=rate, output="sos")
    notch = tuple(float(f) for f in notch)
    if notch:
        if not (math.isfinite(notch_q) and notch_q > 0):
            raise ConfigError(f"bandpass: notch_q must be a positive quality factor, got {notch_q!r}")
        rows = []
        for f in notch:
            if not (math.isfinite(f) and 0 < f < rate / 2):
                raise ConfigError(f"bandpass: a notch must lie between 0 and rate/2 = {rate / 2:g} Hz, got {f!r}")
            b, a = iirnotch(f, float(notch_q), fs=rate)
            rows.append(np.r_[b, a])
        sos = np.vstack([sos, np.array(rows)])
    return sos


_KERNEL = None


def _kernel():
    """scipy's compiled sosfilt loop, or None if this scipy does not have it."""
    global _KERNEL
    if _KERNEL is None:
        try:
            from scipy.signal._sosfilt import _sosfilt

            _KERNEL = _sosfilt
        except ImportError:  # a scipy that moved it: the public function then
            _KERNEL = False
    return _KERNEL or None


def sosfilt_blocks(sos: np.ndarray, x: np.ndarray, zi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``scipy.signal.sosfilt(sos, x, axis=0, zi=zi)`` for float64 ``x`` of shape
    ``(n, channels)`` and ``zi`` of ``(sections, 2, channels)``: the same numbers.

    The public function spends most of a small block's time on argument
    checks and axis juggling (~4x the filtering itself at 1000 x 4 samples);
    this calls the compiled loop it ends in directly, with the one layout that
    loop takes (channels x samples, C-contiguous, filtered in place). Falls
    back to the public function if the private loop is not there.
    """
    k = _kernel()
    if k is None:
        from scipy.signal import sosfilt

        return sosfilt(sos, x, axis=0, zi=zi)
    y = np.array(x.T, dtype=np.float64, order="C")  # (channels, n), a copy filtered in place
    # (channels, sections, 2), always a copy: the loop writes it in place, and a
    # view that happens to be contiguous (one channel) would be the caller's state
    # (transpose, not moveaxis: the same view without moveaxis's Python overhead)
    z = np.array(zi.transpose(2, 0, 1), dtype=np.float64, order="C")
    k(sos, y, z)
    return y.T, z.transpose(1, 2, 0)


@dataclass
class BandpassState:
    """Everything the filter carries between blocks (deep-copyable).

    ``zi``: ``(n_sections, 2, channels)`` float64 section states.
    ``started``: per channel, whether its first good sample has been seen.
    ``last``: per channel, the last good input value (used to repair bad
    samples and to re-initialise a successor with a different design).
    ``repaired``: count of input values replaced because they were non-finite
    or beyond :data:`SANE_LIMIT`.
    """

    zi: np.ndarray
    started: np.ndarray
    last: np.ndarray
    repaired: int = 0

    def copy(self) -> "BandpassState":
        return copy.deepcopy(self)


@dataclass
class BandpassFilter:
    """A bandpass over ``(n, channels)`` blocks with its state carried across calls.

    ``process(block)`` returns the filtered block (float64, same shape). The
    number of channels is fixed by the first block.
    """

    rate: float
    low: float = 50.0
    high: float = 600.0
    order: int = 4
    notch: tuple[float, ...] = ()
    notch_q: float = 30.0
    sos: np.ndarray = field(init=False, repr=False)
    state: BandpassState | None = field(init=False, default=None, repr=False)

    def __post_init__(self) -> None:
        self.sos = design_bandpass(self.rate, self.low, self.high, self.order, self.notch, self.notch_q)
        from scipy.signal import sosfilt_zi

        self._zi_unit = sosfilt_zi(self.sos)  # (n_sections, 2): steady state for x = 1

    @property
    def channels(self) -> int | None:
        return None if self.state is None else int(self.state.zi.shape[2])

    def same_design(self, other: "BandpassFilter") -> bool:
        return self.sos.shape == other.sos.shape and bool(np.array_equal(self.sos, other.sos))

    def adopt(self, state: BandpassState, same_design: bool) -> None:
        """Continue from a predecessor's state.

        With the same design the state is taken as is (bit-identical
        continuation). With a different design the old section states mean
        nothing, so the new filter starts in steady state at the last good
        input value of each channel: no ringing, and no sample is lost.
        """
        st = state.copy()
        if not same_design:
            zi = self._zi_unit[:, :, None] * st.last[None, None, :]
            zi[:, :, ~st.started] = 0.0
            st.zi = zi
        self.state = st

    def _new_state(self, channels: int) -> BandpassState:
        return BandpassState(
            zi=np.zeros((self.sos.shape[0], 2, channels)),
            started=np.zeros(channels, dtype=bool),
            last=np.zeros(channels),
        )

    def process(self, block: np.ndarray) -> np.ndarray:
        x = np.asarray(block, dtype=np.float64)
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2:
            raise InputError(f"bandpass: a block must be (samples, channels), got shape {x.shape}")
        if self.state is None:
            self.state = self._new_state(x.shape[1])
        st = self.state
        if x.shape[1] != st.zi.shape[2]:
            raise InputError(
                f"bandpass: block has {x.shape[1]} channels, the stream started with {st.zi.shape[2]}"
            )
        n = x.shape[0]
        if n == 0:
            return np.zeros((0, x.shape[1]))
        started = st.started.all()
        # one reduction for the common case (NaN makes the max NaN: not <= the limit)
        if not (started and np.abs(x).max() <= SANE_LIMIT):
            good = np.abs(x) <= SANE_LIMIT  # False for NaN too (and for +-inf)
            x, good = self._repair(x, good, st)
            if not started:
                y = self._filter_starting(x, good, st)
                started = st.started.all()
                st.last = x[-1].copy() if started else np.where(st.started, x[-1], st.last)
                return y
        y, st.zi = sosfilt_blocks(self.sos, x, st.zi)
        st.last = x[-1].copy()
        return y

    def _repair(self, x: np.ndarray, good: np.ndarray, st: BandpassState) -> tuple[np.ndarray, np.ndarray]:
        """Hold the last good value over bad samples (forward fill, vectorised)."""
        bad = ~good
        st.repaired += int(bad.sum())
        if not bad.any():
            return x, good
        n = x.shape[0]
        # row index of the latest good sample at or before each row, -1 if none
        pos = np.where(good, np.arange(n)[:, None], -1)
        np.maximum.accumulate(pos, axis=0, out=pos)
        cols = np.arange(x.shape[1])[None, :]
        held = x[np.maximum(pos, 0), cols]
        fill = np.where(pos >= 0, held, st.last[None, :])
        return np.where(good, x, fill), good

    def _filter_starting(self, x: np.ndarray, good: np.ndarray, st: BandpassState) -> np.ndarray:
        """Block in which some channel has not seen its first good sample yet.

        Rare (start of stream only), so it goes column by column: a channel
        starts at its first good sample with the steady state for that value
        and outputs 0 before it.
        """
        n, c = x.shape
        y = np.zeros((n, c))
        for k in range(c):
            if st.started[k]:
                y[:, k : k + 1], st.zi[:, :, k : k + 1] = sosfilt_blocks(self.sos, x[:, k : k + 1], st.zi[:, :, k : k + 1])
                continue
            first = np.flatnonzero(good[:, k])
            if first.size == 0:
                continue  # still nothing good: output 0, keep waiting
            f = int(first[0])
            zi = self._zi_unit * x[f, k]
            y[f:, k : k + 1], st.zi[:, :, k : k + 1] = sosfilt_blocks(self.sos, x[f:, k : k + 1], zi[:, :, None])
            st.started[k] = True
        return y


def railed(x: np.ndarray, low: float, high: float, tol: float) -> np.ndarray | None:
    """The raw samples at an ADC's rail: within ``tol`` of its ``low`` or ``high`` end
    (or beyond); None when there are none (the usual case costs two reductions).

    Clipping is seen here, on the raw samples, because the band-pass turns a
    railed flat top into a plausible-looking pulse: after it no stage could
    tell a clipped pulse from a smaller one."""
    lo, hi = low + tol, high - tol
    if not (x.size and (x.min() <= lo or x.max() >= hi)):
        return None
    return (x <= lo) | (x >= hi)

