"""The seed's "valid peaks" detector (Supp. Note 5, step 3), block-split invariant.

One hair firing is one current pulse that the film splits over the four
electrodes: every channel sees a same-sign share of the same pulse at the same
time. So:

* Detection runs on the **sum** of the (bandpassed) channels: the sum is the
  whole pulse (the shares add up to it), while independent channel noise only
  grows as sqrt(4). That is the best single statistic for "a pulse happened".
* The threshold is ``k`` times a robust running noise estimate of the sum,
  ``sigma = 1.4826 * MAD`` (median absolute deviation; unbiased for Gaussian
  noise, and barely moved by the pulses themselves as long as they occupy well
  under half the time), never below an absolute ``floor`` in volts.
* Noise is estimated on windows aligned to **absolute** sample-index multiples
  of ``window`` samples, and the threshold for a sample in window ``w`` is the
  median of the estimates of the last ``history`` *completed* windows before
  ``w``. It is therefore a function of the sample index alone, not of how the
  stream was cut into blocks. Until the first window is complete the noise is
  unknown and nothing is detected (a warm-up of one window).
* During a dense train of pulses (a stroke fires up to ~40 pulses/s of a few
  ms each) a third of a window can be pulse, which inflates even a MAD by
  ~1.5x. So the samples at or within ``refractory`` samples *after* an
  above-threshold sample (the pulse and its ringing tail) are left out of the
  window's estimate. The mask looks only backwards, so it too is a function of
  the sample index alone. If the mask would leave less than half the window
  (e.g. the noise itself jumped up and crosses the old threshold everywhere),
  the whole window is used instead, so the estimate can always rise.
* Above-threshold samples whose gaps are at most ``refractory`` samples belong
  to one pulse (a biphasic pulse and its filter ringing cross the threshold
  several times); the pulse's spike is its peak, the sample of largest |sum|
  (first such sample on ties). ``amplitudes`` are the channel values at that
  index (the seed's "peak" amplitudes, kept for the coincidence test).
* Matched-filter amplitudes (``fit``): the film only *splits* one current
  pulse, so the four channels carry one common shape p(t) in proportions
  f_k. The best estimate of each share uses the whole pulse, not one sample:
  over the window [peak - fit_pre, peak + fit_post] the sum s(t) (which is
  the common shape, at twice a channel's SNR) is the template, and each
  channel is fitted to it by generalised least squares,

      fit_k = s_peak * (s' M y_k - b C_k) / (s' M s - b C_sum),

  with ``M`` the inverse of the noise's temporal correlation (Toeplitz of its
  autocorrelation, estimated on the same noise windows as sigma), so noise
  that shares the pulse's band is not mistaken for pulse; ``b C`` removes the
  bias of a template that carries the channels' own noise (E[n_j' M n_k] =
  C_jk tr(M T)). ``sum(fit) == s_peak`` (up to that correction), so the fit
  keeps the peak's units (volts) and only the *split* gains accuracy. Each
  fitted amplitude's noise ``fit_noise_k = sigma_k sqrt(q' T q) / |p' q|``
  (p the template scaled to 1 at the peak, q = M p, T the correlation) is
  exact for the estimator used, and ``pulse_snr = |sum(fit)| / rms(fit_noise)``
  is the SNR that sets the position accuracy (bioai2d.locate). The window is
  captured while the pulse is open (a ring of the last ``fit_pre`` samples
  before each block, and the post-peak samples filled in as blocks arrive;
  ``fit_post <= refractory``, so it is complete when the pulse closes), so the
  fit, too, is the same for any block split. Missing samples (gaps) count as
  0, as for detection; at the end of the stream the window is cut short.
* Coincidence ("valid" peak): every channel at the peak has the sign of the
  sum and exceeds ``min_channel_snr`` times that channel's noise sigma
  (estimated the same way). A pulse failing this is counted and dropped.
* A pulse is only complete once ``refractory`` samples have passed after its
  last above-threshold sample, so a pulse still open at the end of a block is
  carried in the state and emitted by a later block (or :meth:`flush`). Hence
  the events are identical - same indices, same float values - for any split.

The hot path is vectorised per block; Python loops run only over noise windows
touched by the block and over detected pulses. Activity gating (``gate``, on
by default): a window's noise correlations, which only the matched filter
uses, are estimated when a pulse first needs them, or at the end of a window
that had pulses in it (one of the next pulses will need it, and its samples
are still in the cache then), not at every window's end, so a quiet stream
costs one MAD per window (the estimate is the same function of the same
samples either way, so the events are identical). With ``fit=False`` they
are never estimated.

How it is made cheap (issue 9: a touched pad's pulses and windows, not its
samples, are what the detector pays for), each step the same function of the
same samples as the plain description above:

* The pulse mask is kept as the list of masked *intervals* ``[u, last + R]``
  of the above-threshold runs (it changes only where a pulse is), not as a
  per-sample column; a window's quiet rows are their complement.
* A window's correlation needs the masked lags' pair counts: they follow
  exactly from the quiet runs (overlaps of interval pairs). Only ``L`` lags
  are needed, so they are direct lag sums (``np.correlate``), cheaper than
  FFTs of ``n + L - 1`` points; and the channels' autocorrelations are only
  ever used normalised and averaged, so they are weighted and summed at once.
* A noise model's fit matrices (M, b = tr(M T), the channel covariance) are
  made once per noise model, i.e. once per noise window, and each pulse pays
  only for its own few products (M times its window, with the sum carried
  along as a last column; ``q' T q`` from ``T M = I - ridge M``, no product
  with T). The results equal the plain formulas to float round-off (~1e-14
  relative for the amplitudes, their noise and the pulse SNR; ~1e-13 for the
  misfit, a small residual of large numbers), and are the same floats for any
  block split.

Non-finite samples (and |v| > :data:`SANE_LIMIT`) are treated as 0 and counted,
so nothing non-finite ever reaches an event.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ..errors import ConfigError, InputError

#: Values beyond this many volts are treated like NaN (no real front end makes
#: them, and they would overflow the sums and medians).
SANE_LIMIT = 1.0e6
#: MAD -> sigma for Gaussian noise.
MAD_TO_SIGMA = 1.4826
#: A window needs at least this fraction of its samples (serial gaps) to count.
MIN_WINDOW_FILL = 0.5
#: A window's MAD uses at most about this many samples (evenly strided). The
#: bandpassed noise is band-limited (600 Hz at a 10 kHz rate), so neighbouring
#: samples are strongly correlated and striding loses little information,
#: while the medians are the detector's main cost.
MAD_SAMPLES = 512
#: Noise sigma used in ratios when the estimate is exactly 0 (digital silence),
#: so that an SNR is always finite.
_TINY_SIGMA = 1e-15
#: Ridge added to the noise's correlation matrix before inverting it (relative
#: to its diagonal, 1): band-limited noise makes the Toeplitz matrix nearly
#: singular, and the ridge keeps the fit's weights bounded (a 1e-2 ridge loses
#: nothing measurable against an exact inverse on the simulator's noise).
FIT_RIDGE = 1e-2


@dataclass(frozen=True)
class SpikeEvent:
    """One valid pulse. ``amplitudes`` are the channel values at the peak (V);
    ``fit`` the matched-filter amplitudes (V) and ``fit_noise`` their noise sigma."""

    index: int
    amplitudes: tuple[float, ...]
    snr: float  # |sum| / sigma(sum)
    noise: float  # sigma of the sum (V) in effect at the peak
    channel_noise: tuple[float, ...] = ()  # sigma of each channel's samples (V)
    fit: tuple[float, ...] = ()  # matched-filter (GLS) amplitudes over the pulse window (V)
    fit_noise: tuple[float, ...] = ()  # sigma of each fitted amplitude (V)
    pulse_snr: float = 0.0  # |sum(fit)| / rms(fit_noise)
    misfit: float = 0.0  # the fit's reduced chi^2 over the window: ~1 for one pulse, >> 1 for overlapping ones


@dataclass(frozen=True)
class DetectorConfig:
    """Detector settings in samples (see the module docstring)."""

    threshold: float = 5.0
    refractory: int = 50
    window: int = 2000
    history: int = 5
    min_channel_snr: float = 3.0
    floor: float = 1e-3
    fit_pre: int | None = None  # matched-filter window: samples before the peak (None: 15, within window / 2) ...
    fit_post: int | None = None  # ... and after it (None: 30, within `refractory`)

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ConfigError(f"spike detector: {name} {why}, got {getattr(self, name)!r}")

        if not (math.isfinite(self.threshold) and self.threshold > 0):
            bad("threshold", "must be a positive number of sigmas")
        if not (isinstance(self.refractory, int) and self.refractory >= 1):
            bad("refractory", "must be at least one sample")
        if not (isinstance(self.window, int) and self.window >= 8):
            bad("window", "must be at least 8 samples")
        if not (isinstance(self.history, int) and self.history >= 1):
            bad("history", "must be at least 1 window")
        if not (math.isfinite(self.min_channel_snr) and self.min_channel_snr >= 0):
            bad("min_channel_snr", "must be a non-negative number")
        if not (math.isfinite(self.floor) and self.floor >= 0):
            bad("floor", "must be a non-negative voltage")
        # defaults: 1.5 ms / 3 ms at 10 kHz, within what the window and refractory time allow
        if self.fit_pre is None:
            object.__setattr__(self, "fit_pre", min(15, self.window // 2))
        if self.fit_post is None:
            object.__setattr__(self, "fit_post", min(30, self.refractory))
        if not (isinstance(self.fit_pre, int) and 0 <= self.fit_pre <= self.window // 2):
            bad("fit_pre", "must be 0 .. half a noise window of samples")
        if not (isinstance(self.fit_post, int) and 0 <= self.fit_post <= self.refractory):
            bad("fit_post", "must be 0 .. the refractory time in samples (the pulse closes then)")

    @property
    def fit_length(self) -> int:
        return self.fit_pre + self.fit_post + 1

    @classmethod
    def from_ms(
        cls,
        rate: float,
        threshold: float = 5.0,
        refractory_ms: float = 5.0,
        noise_window_ms: float = 200.0,
        noise_windows: int = 5,
        min_channel_snr: float = 3.0,
        floor: float = 1e-3,
        fit_pre_ms: float = 1.5,
        fit_post_ms: float = 3.0,
    ) -> "DetectorConfig":
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"spike detector: sample rate must be positive, got {rate!r}")
        refractory = max(1, int(round(refractory_ms * 1e-3 * rate)))
        window = max(8, int(round(noise_window_ms * 1e-3 * rate)))
        return cls(
            threshold=float(threshold),
            refractory=refractory,
            window=window,
            history=int(noise_windows),
            min_channel_snr=float(min_channel_snr),
            floor=float(floor),
            # the post-peak part must be in hand when the pulse closes (refractory)
            fit_pre=min(max(0, int(round(fit_pre_ms * 1e-3 * rate))), window // 2),
            fit_post=min(max(0, int(round(fit_post_ms * 1e-3 * rate))), refractory),
        )


class _WindowCorr:
    """A finished window's noise correlations, estimated only when a pulse needs them.

    The autocorrelation and channel correlation feed the matched filter
    alone, so while the pad is quiet (no pulse closes) they are never
    computed: a quiet window costs its MAD and one copy of its samples. The
    estimate, when it is made, is the same function of the same samples as
    when it was made eagerly at the window's end, so the events do not change.
    """

    __slots__ = ("_x", "_masked", "_length", "_value")

    def __init__(self, x: np.ndarray, masked: list | None, length: int):
        # x: the window's (n, channels) samples (never mutated); masked: the
        # pulse rows [r0, r1) left out, or None to use every row
        self._x, self._masked, self._length = x, masked, length
        self._value: tuple[np.ndarray | None, np.ndarray | None] | None = None

    def get(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self._value is None:
            self._value = _correlations(self._x, self._masked, self._length)
            self._x = self._masked = None  # the samples are no longer needed
        return self._value

    def __deepcopy__(self, memo: dict) -> "_WindowCorr":
        other = _WindowCorr.__new__(_WindowCorr)
        other._x, other._masked, other._length = self._x, self._masked, self._length  # never mutated
        other._value = self._value
        return other


def _pair_counts(masked: list, n: int, L: int) -> np.ndarray:
    """sum_t m_t m_t+l for lags 0..L-1 of the 0/1 quiet mask of ``n`` rows whose
    zeros are the sorted, disjoint row intervals ``masked``, exactly: the
    overlaps |U_i n (U_j - l)| of the quiet runs U, summed over run pairs."""
    starts, ends, prev = [], [], 0
    for r0, r1 in masked:
        if r0 > prev:
            starts.append(prev)
            ends.append(r0)
        prev = r1
    if prev < n:
        starts.append(prev)
        ends.append(n)
    if not starts:
        return np.zeros(L)
    lags = _LAGS.get(L)
    if lags is None:
        lags = _LAGS[L] = np.arange(L, dtype=np.float64)
    if all(a - b >= L - 1 for a, b in zip(starts[1:], ends[:-1])):
        # the usual case (a pulse's hole is refractory + 1 > L - 1 samples
        # long): no lag < L spans a hole, so each run only pairs with itself
        lens = np.array([b - a for a, b in zip(starts, ends)], dtype=np.float64)
        ov = lens[:, None] - lags
        np.maximum(ov, 0.0, out=ov)
        return ov.sum(axis=0)
    a = np.array(starts, dtype=np.float64)
    b = np.array(ends, dtype=np.float64)
    ov = np.minimum(b[:, None, None], (b[:, None] - lags)[None]) - np.maximum(a[:, None, None], (a[:, None] - lags)[None])
    np.maximum(ov, 0.0, out=ov)
    return ov.sum(axis=(0, 1))


_LAGS: dict[int, np.ndarray] = {}


def _correlations(x: np.ndarray, masked: list | None, L: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The window's noise autocorrelation (lags 0..L-1, normalised, averaged
    over the channels) and channel correlation, on its quiet samples only: the
    masked estimator sum(m_t m_t+l x_t x_t+l) / sum(m_t m_t+l) keeps lags exact
    across the holes the pulses leave. ``x`` is (n, channels)."""
    n, C = x.shape
    if n < 2 * L:
        return None, None
    # the channels in rows, each followed by L - 1 zeros: lag l's products are
    # then one dot of the row with itself shifted (np.correlate's "valid" lags)
    xm = np.empty((C, n + L - 1))
    xm[:, n:] = 0.0
    xm[:, :n] = x.T
    if masked:
        for r0, r1 in masked:
            xm[:, r0:r1] = 0.0
        cmm = np.maximum(_pair_counts(masked, n, L), 1.0)
    else:
        cmm = n - np.arange(L, dtype=np.float64)  # pair counts of a full window
    G = (xm @ xm.T).tolist()  # (C, C): lag-0 products, for the normalisation and the channel covariance
    e = [G[k][k] for k in range(C)]
    nok = sum(v > 0 for v in e)
    if not nok:
        return None, None
    # rho = mean over the channels of acov_k / var_k = (cmm_0 / cmm) * sum_k cxx_k / (K e_k).
    # Only L lags are needed: direct dot products (4 x L dots of n) cost less than
    # FFTs of n + L - 1 points (and direct sums carry less round-off than a transform)
    wts = np.array([1.0 / (v * nok) if v > 0 else 0.0 for v in e])
    c = wts @ np.array([np.correlate(row, row[:n], "valid") for row in xm])
    c0 = float(cmm[0])
    # rho and corr are views of one vector, so that the medians over the
    # window history are one sort (_history_correlations)
    vec = np.empty(L + C * C)
    np.multiply(c, c0 / cmm, out=vec[:L])
    # the channel correlation from the covariance cov = G / c0 (16 numbers: plain Python)
    d = [math.sqrt(max(v / c0, 1e-300)) for v in e]
    vec[L:] = [min(1.0, max(-1.0, (g / c0) / (di * dj))) for row, di in zip(G, d) for g, dj in zip(row, d)]
    return vec[:L], vec[L:].reshape(C, C)


class NoiseModel:
    """The noise in effect for a stretch of samples: sigmas, and for the matched
    filter its temporal correlation ``rho`` (lags 0..L-1, common to the channels:
    they share the bandpass) and the channels' correlation ``corr`` (mains hum is
    nearly common-mode). ``rho`` and ``corr`` may be given as a callable that
    makes them (the medians over the window history), called on first use, so
    that a quiet stream never pays for them. The fit's matrices are derived
    once, on first use, too."""

    def __init__(self, sigma_sum: float, sigma_ch: tuple[float, ...], rho: np.ndarray | None = None,
                 corr: np.ndarray | None = None, lazy=None):
        self.sigma_sum = sigma_sum
        self.sigma_ch = sigma_ch
        self._rho, self._corr, self._lazy = rho, corr, lazy
        self._mats: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self._cov: tuple[np.ndarray, np.ndarray, float] | None = None
        self._fitc: tuple | None = None

    def _resolve(self) -> None:
        if self._lazy is not None:
            self._rho, self._corr = self._lazy()
            self._lazy = None

    @property
    def rho(self) -> np.ndarray | None:
        self._resolve()
        return self._rho

    @property
    def corr(self) -> np.ndarray | None:
        self._resolve()
        return self._corr

    def matrices(self, length: int) -> tuple[np.ndarray, np.ndarray, float]:
        """(M, T, b) for a window of ``length``: T the correlation (Toeplitz of rho,
        made positive definite), M = (T + ridge)^-1, b = tr(M T)."""
        got = self._mats.get(length)
        if got is None:
            from scipy.linalg import lapack

            if self.rho is None or self.rho.size < length:
                rho = np.zeros(length)
                rho[0] = 1.0  # unknown: white
            else:
                rho = self.rho[:length]
            T = rho[_toeplitz_index(length)]  # (scipy.linalg.toeplitz(rho), without its checks)
            diag = slice(None, None, length + 1)  # T.flat[diag]: the diagonal
            # a median of estimated autocorrelations need not be positive
            # semi-definite (Cholesky is the cheap test); if not, clip its
            # negative eigenvalues, so that variances stay >= 0
            # (the matrices are symmetric: their transposes are the Fortran-ordered
            # arrays LAPACK wants, handed over without a copy)
            A = T.copy()
            A.flat[diag] += 1e-9  # T + 1e-9 I, without the identity
            _, info = lapack.dpotrf(A.T, lower=True, clean=False, overwrite_a=True)
            if info != 0:
                lam, V = np.linalg.eigh(T)
                T = (V * np.maximum(lam, 1e-9)) @ V.T
                T = (T + T.T) / 2.0  # (exactly symmetric, as the transposes above assume)
            # the inverse from a Cholesky factor: T + ridge is positive definite,
            # and LAPACK's potrf/potri take a fifth of a general (LU) inverse's time
            A = T.copy()
            A.flat[diag] += FIT_RIDGE
            c, info = lapack.dpotrf(A.T, lower=False, clean=True, overwrite_a=True)
            if info == 0:
                M, info = lapack.dpotri(c, lower=False, overwrite_c=True)
            if info == 0:
                # potri fills the upper triangle (the lower one is clean=True's
                # zeros): add the transpose, and halve the doubled diagonal (exact)
                M += M.T
                M.flat[diag] *= 0.5
            else:  # (cannot happen for a PSD T; kept as a guard)
                M = np.linalg.inv(T + FIT_RIDGE * np.eye(length))
            # tr(M T) = sum_ij M_ij T_ij for the symmetric pair, without the product
            got = (M, T, float(np.vdot(M, T)))
            self._mats[length] = got
        return got

    def channel_cov(self) -> np.ndarray:
        return self._channel_cov()[0]

    def _channel_cov(self) -> tuple[np.ndarray, np.ndarray, float]:
        """(C, its row sums, its total): the same for every pulse under this noise."""
        if self._cov is None:
            s = np.asarray(self.sigma_ch, dtype=np.float64)
            corr = self.corr if self.corr is not None and self.corr.shape == (s.size, s.size) else np.eye(s.size)
            C = corr * np.outer(s, s)
            self._cov = (C, C.sum(axis=1), float(C.sum()))
        return self._cov

    def _fit_consts(self, length: int) -> tuple:
        """What every pulse's fit under this noise shares, as plain floats where
        they are few: (length, M, b, b C row sums, b C total, channel sigmas,
        their squares times b * channels)."""
        got = self._fitc
        if got is None or got[0] != length:
            M, _, b = self.matrices(length)
            _, rows, total = self._channel_cov()
            sg = [max(v, _TINY_SIGMA) for v in self.sigma_ch]
            got = self._fitc = (length, M, b, [b * v for v in rows.tolist()], b * total, sg,
                                [v * v * b * len(sg) for v in sg])
        return got


@dataclass
class _OpenPulse:
    last_above: int  # index of the pulse's latest above-threshold sample
    peak: int  # index of its peak so far
    peak_abs: float  # |sum| at the peak
    peak_sum: float
    peak_values: tuple[float, ...]  # channel values at the peak
    sigma_sum: float  # noise in effect at the peak
    sigma_ch: tuple[float, ...]
    noise: NoiseModel | None = None  # ... all of it (for the fit)
    win: np.ndarray | None = None  # (2 fit_length, channels + 1): the samples around the peak and their sum, then scratch
    win_start: int = 0  # absolute index of win[0]
    filled: int = 0  # absolute index one past the last sample copied into win


@dataclass
class DetectorState:
    """Everything the detector carries between blocks (deep-copy it to hand over)."""

    channels: int
    next_index: int | None = None  # index one past the last sample seen
    win_id: int | None = None  # window whose samples are being collected
    win_x: np.ndarray | None = None  # (window, channels): the window's samples ...
    win_s: np.ndarray | None = None  # (window,): ... and their sums
    win_fill: int = 0
    win_segs: list = field(default_factory=list)  # [row, absolute index, count] of each contiguous stretch
    # pulse mask: sorted, disjoint absolute intervals [start, end) of the samples
    # at or within `refractory` after an above-threshold one (only those that can
    # still touch the current window or later ones are kept)
    masked: list = field(default_factory=list)
    history: deque = field(default_factory=deque)  # of (sigma_sum, sigma_ch, _WindowCorr) tuples
    open: _OpenPulse | None = None
    ring: np.ndarray | None = None  # (fit_pre, channels): the samples before next_index (0 where unknown) ...
    ring_s: np.ndarray | None = None  # (fit_pre,): ... and their sums
    non_finite: int = 0  # input values treated as 0
    rejected: int = 0  # pulses that failed the coincidence test
    emitted: int = 0

    def copy(self) -> "DetectorState":
        return copy.deepcopy(self)


def _snr(amps: list[float], sigma: list[float]) -> float:
    """The issue's pulse SNR: |sum of the amplitudes| / per-channel noise (RMS over channels)."""
    rms = max(math.sqrt(math.fsum([v * v for v in sigma]) / len(sigma)), _TINY_SIGMA)
    return min(abs(math.fsum(amps)) / rms, 1e300)


def _mad_sigma(rows: np.ndarray) -> list[float]:
    """Row-wise MAD-based sigma of ``(m, n)`` (upper median for even n: plenty
    robust). ``rows`` is scratch: it is partitioned in place (rows are what
    numpy partitions fastest)."""
    k = rows.shape[1] // 2
    rows.partition(k, axis=1)
    dev = rows - rows[:, k : k + 1]
    np.abs(dev, out=dev)
    dev.partition(k, axis=1)
    return (MAD_TO_SIGMA * dev[:, k]).tolist()


def _median(v: list[float]) -> float:
    """np.median of a short list, bit for bit (the middle value, or the mean of the two middle ones)."""
    v = sorted(v)
    n = len(v)
    if n % 2:
        return float(v[n // 2])
    return float((v[n // 2 - 1] + v[n // 2]) / 2.0)


def _history_correlations(entries: list, L: int, channels: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Medians over the windows of their noise correlations (see :class:`_WindowCorr`)."""
    rhos, corrs, vecs = [], [], []
    for e in entries:
        if len(e) == 3 and isinstance(e[2], _WindowCorr):
            rho, corr = e[2].get()
        elif len(e) > 3:  # an eagerly estimated entry
            rho, corr = e[2], e[3]
        else:
            continue
        # windows from a predecessor with another fit window carry no usable rho
        if rho is not None and rho.size == L:
            rhos.append(rho)
        if corr is not None and corr.shape == (channels, channels):
            corrs.append(corr)
        vecs.append(rho.base if rho is not None and corr is not None and rho.base is not None
                    and rho.base is corr.base and rho.base.size == L + channels * channels else None)
    if vecs and len(vecs) == len(rhos) == len(corrs) and all(v is not None for v in vecs):
        # (the usual case: every window's rho and corr in one vector: one median)
        m = _median_rows(vecs)
        return m[:L], m[L:].reshape(channels, channels)
    return (_median_rows(rhos) if rhos else None, _median_rows(corrs) if corrs else None)


def _median_rows(arrays: list[np.ndarray]) -> np.ndarray:
    """``np.median(np.array(arrays), axis=0)``, the same floats, without its overhead
    (a sort of a handful of rows; NaN, which no estimate holds, would sort last)."""
    if len(arrays) == 1:
        return arrays[0]
    a = np.sort(np.array(arrays), axis=0)
    n = a.shape[0]
    if n % 2:
        return a[n // 2]
    return (a[n // 2 - 1] + a[n // 2]) / 2.0


def _toeplitz_index(length: int) -> np.ndarray:
    """|i - j| for a ``length`` x ``length`` Toeplitz matrix (T = rho[index])."""
    got = _TOEPLITZ_INDEX.get(length)
    if got is None:
        r = np.arange(length)
        got = _TOEPLITZ_INDEX[length] = np.abs(r[:, None] - r[None, :])
    return got


_TOEPLITZ_INDEX: dict[int, np.ndarray] = {}


def _fallback(op: _OpenPulse) -> tuple[tuple[float, ...], tuple[float, ...], float, float]:
    """A pulse's amplitudes when no fit can be made: the peak's, with the channels' noise."""
    sg = [max(v, _TINY_SIGMA) for v in op.sigma_ch]
    return op.peak_values, tuple(sg), _snr(op.peak_values, sg), 0.0


def _eye_below(channels: int) -> np.ndarray:
    """A fresh (channels + 1, channels) array: the identity over a last row (to be filled)."""
    got = _EYE_BELOW.get(channels)
    if got is None:
        got = _EYE_BELOW[channels] = np.vstack((np.eye(channels), np.zeros((1, channels))))
    return got.copy()


_EYE_BELOW: dict[int, np.ndarray] = {}


class SpikeDetector:
    """Stateful detector: ``step(index, block)`` then, at end of stream, ``flush()``."""

    def __init__(self, config: DetectorConfig, channels: int = 4, state: DetectorState | None = None,
                 gate: bool = True, fit: bool = True):
        if channels < 1:
            raise ConfigError(f"spike detector: need at least one channel, got {channels}")
        self.config = config
        #: Activity gating: a window's noise correlations (the matched filter's
        #: only input beyond the sigmas) are estimated only if a pulse needs
        #: them (or the window itself had pulses). False estimates them at every
        #: window's end, as a reference for what gating saves; the events are
        #: the same either way.
        self.gate = gate
        #: The matched-filter fit (``fit``, ``fit_noise``, ``pulse_snr``, ``misfit``).
        #: False leaves those empty / 0 and never estimates the noise correlations
        #: the fit needs: the same pulses, indices, peaks, snr and noise, far
        #: cheaper on a touched pad (the classifier's front end needs no more).
        self.fit = fit
        self.state = state if state is not None else DetectorState(channels=channels)
        self._noise_cache: NoiseModel | None = None  # derived from history
        self._fix_history()

    def _fix_history(self) -> None:
        st = self.state
        if st.history.maxlen != self.config.history:
            st.history = deque(st.history, maxlen=self.config.history)
        if st.win_x is not None and st.win_x.shape != (self.config.window, st.channels):
            # the windows no longer line up: start estimating afresh
            st.win_id, st.win_x, st.win_s, st.win_fill, st.win_segs = None, None, None, 0, []
            st.history.clear()

    def adopt(self, state: DetectorState) -> None:
        """Continue from a predecessor's state (a deep copy is taken).

        Same config: identical continuation. Different config: the open pulse
        and the noise history carry over; a different window length restarts
        the noise estimate (one window of warm-up).
        """
        self.state = state.copy()
        self._noise_cache = None
        self._fix_history()

    # -------------------------------------------------------------- noise
    def _noise(self) -> tuple[float, tuple[float, ...]] | None:
        """(sigma of the sum, sigma per channel): medians over the window history."""
        m = self._noise_model()
        return None if m is None else (m.sigma_sum, m.sigma_ch)

    def _noise_model(self) -> NoiseModel | None:
        """The noise over the window history: medians of each window's estimates."""
        if self._noise_cache is None:
            h = self.state.history
            if not h:
                return None
            # medians of a handful of values in plain Python: np.median's
            # overhead was a noticeable part of a quiet stream's cost. The
            # middle value (or the mean of the two middle ones) is the same float.
            sums = _median([e[0] for e in h])
            chans = tuple(_median([float(e[1][k]) for e in h]) for k in range(len(h[0][1])))
            entries = list(h)
            L, C = self.config.fit_length, self.state.channels
            self._noise_cache = NoiseModel(sums, chans, lazy=lambda: _history_correlations(entries, L, C))
        return self._noise_cache

    def _finish_window(self) -> None:
        st = self.state
        if st.win_id is None:
            return
        W = self.config.window
        n = st.win_fill
        w_end = (st.win_id + 1) * W
        if st.win_x is not None and n >= MIN_WINDOW_FILL * W:
            # the window's pulse rows [r0, r1), from the masked intervals and
            # the rows' absolute indices (a gap leaves no rows)
            masked: list[list[int]] | None = []
            n_masked = 0
            ivs = st.masked
            for r, i0, cnt in st.win_segs:
                i1 = i0 + cnt
                for u0, u1 in ivs:
                    if u1 <= i0:
                        continue
                    if u0 >= i1:
                        break
                    r0, r1 = r + max(u0, i0) - i0, r + min(u1, i1) - i0
                    n_masked += r1 - r0
                    if masked and masked[-1][1] == r0:  # (contiguous across a gap)
                        masked[-1][1] = r1
                    else:
                        masked.append([r0, r1])
            C = st.channels
            x, sm = st.win_x[:n], st.win_s[:n]
            if masked and n - n_masked >= MIN_WINDOW_FILL * n:
                keep = np.ones(n, dtype=bool)
                for r0, r1 in masked:
                    keep[r0:r1] = False
                idx = keep.nonzero()[0]
                idx = idx[:: max(1, idx.size // MAD_SAMPLES)]
                sub = np.empty((C + 1, idx.size))
                sub[:C] = x.take(idx, axis=0).T
                sub[C] = sm.take(idx)
            else:
                masked = None  # none, or too many: the whole window
                stride = max(1, n // MAD_SAMPLES)
                sub = np.empty((C + 1, (n + stride - 1) // stride))
                sub[:C] = x[::stride].T
                sub[C] = sm[::stride]
            s = _mad_sigma(sub)
            # the correlations wait until a pulse needs them (_WindowCorr); the
            # window's buffer goes with them, and the next window gets a new one.
            # A window that had pulses in it is touched: one of the next pulses
            # will need its estimate, and it is cheapest now, while its samples
            # are still in the cache (a quiet window never pays for it).
            corr = _WindowCorr(x, masked, self.config.fit_length)
            st.win_x = None
            if not self.gate or (n_masked and self.fit):
                corr.get()
            st.history.append((s[-1], tuple(s[:-1]), corr))
            self._noise_cache = None
        # intervals that end in this window can no longer touch a later one
        if st.masked and st.masked[0][1] <= w_end:
            st.masked = [iv for iv in st.masked if iv[1] > w_end]
        st.win_id, st.win_fill, st.win_segs = None, 0, []

    # -------------------------------------------------------------- main
    def step(self, index: int, block: np.ndarray) -> list[SpikeEvent]:
        """Process ``block`` (``(n, channels)``, first sample at ``index``); return finished spikes."""
        cfg, st = self.config, self.state
        x = np.asarray(block, dtype=np.float64)
        C = st.channels
        if x.ndim != 2 or x.shape[1] != C:
            raise InputError(
                f"spike detector: block must be (samples, {C}), got shape {x.shape}"
            )
        index = int(index)
        if st.next_index is not None and index < st.next_index:
            raise InputError(
                f"spike detector: block starts at sample {index}, before the end of the "
                f"previous block ({st.next_index}); indices must increase"
            )
        n = x.shape[0]
        if n == 0:
            return []
        # one reduction for the common case (NaN makes the max NaN: not <= the limit)
        if not np.abs(x).max() <= SANE_LIMIT:
            good = np.abs(x) <= SANE_LIMIT  # False for NaN too (and for +-inf)
            st.non_finite += int((~good).sum())
            x = np.where(good, x, 0.0)
        # explicit left-to-right sum: the same float result for a row whatever
        # the block's shape or memory layout
        if C == 1:
            s = x[:, 0].copy()
        else:
            s = x[:, 0] + x[:, 1]
            for k in range(2, C):
                s += x[:, k]
        self._shift_ring(index)
        if st.open is not None:
            self._fill(st.open, index, x, s)

        # Thresholds and noise per sample, window segment by segment. The
        # estimate used for window w only involves windows < w, all of which
        # are finished before any sample of w is looked at.
        a = np.abs(s)
        runs: list = []  # (first, last, noise): above-threshold runs (block rows)
        W, R = cfg.window, cfg.refractory
        pos = 0
        while pos < n:
            i = index + pos
            w = i // W
            end = min(n, (w + 1) * W - index)
            if st.win_id is not None and st.win_id != w:
                self._finish_window()  # a gap skipped the end of that window
            noise = self._noise_model()
            if noise is not None:  # (warm-up: noise unknown, detect nothing)
                thr = max(cfg.threshold * noise.sigma_sum, cfg.floor)
                ab = ((a[pos:end] if pos or end < n else a) > thr).nonzero()[0]
                if ab.size:
                    self._runs(index, pos, ab, noise, runs)
            if st.win_id is None:
                st.win_id = w
                if st.win_x is None:
                    st.win_x = np.empty((W, C))
                    st.win_s = np.empty(W)
                st.win_fill = 0
            f, m = st.win_fill, end - pos
            if m == n:
                st.win_x[f : f + m] = x
                st.win_s[f : f + m] = s
            else:
                st.win_x[f : f + m] = x[pos:end]
                st.win_s[f : f + m] = s[pos:end]
            segs = st.win_segs
            if segs and segs[-1][1] + segs[-1][2] == i:
                segs[-1][2] += m
            else:
                segs.append([f, i, m])
            st.win_fill = f + m
            if index + end == (w + 1) * W:
                self._finish_window()
            pos = end

        out: list[SpikeEvent] = []
        if runs:  # (a quiet block skips the pulse search altogether)
            self._pulses(index, x, s, a, runs, out)
        # a pulse whose refractory time has passed inside this block is done
        if st.open is not None and st.open.last_above + R <= index + n - 1:
            self._close(out)
        self._keep_ring(x, s)
        st.next_index = index + n
        return out

    def _runs(self, index: int, pos: int, ab: np.ndarray, noise: NoiseModel, runs: list) -> None:
        """Split a segment's above-threshold rows ``ab`` into runs (gaps of at most
        ``refractory``) and extend the pulse mask by each run's [first, last + R]."""
        R = self.config.refractory
        if ab.size == 1:
            firsts = lasts = ab.tolist()
        else:
            brk = ((ab[1:] - ab[:-1]) > R).nonzero()[0].tolist()
            if brk:
                abl = ab.tolist()
                firsts = [abl[0]] + [abl[j + 1] for j in brk]
                lasts = [abl[j] for j in brk] + [abl[-1]]
            else:
                firsts, lasts = [int(ab[0])], [int(ab[-1])]
        ivs = self.state.masked
        base = index + pos
        for f, l in zip(firsts, lasts):
            u0, u1 = base + f, base + l + R + 1
            if ivs and ivs[-1][1] >= u0:
                ivs[-1][1] = max(ivs[-1][1], u1)
            else:
                ivs.append([u0, u1])
            runs.append((pos + f, pos + l, noise))

    # ------------------------------------------------------- fit window
    def _shift_ring(self, index: int) -> None:
        """Make the ring hold samples [index - fit_pre, index): a gap shifts zeros in."""
        st, P = self.state, self.config.fit_pre
        if st.ring is None or st.ring.shape != (P, st.channels) or st.ring_s is None or st.next_index is None:
            st.ring, st.ring_s = np.zeros((P, st.channels)), np.zeros(P)
            return
        jump = index - st.next_index
        if jump > 0 and P:
            keep = max(0, P - jump)
            ring, ring_s = np.zeros((P, st.channels)), np.zeros(P)
            if keep:
                ring[:keep] = st.ring[P - keep:]
                ring_s[:keep] = st.ring_s[P - keep:]
            st.ring, st.ring_s = ring, ring_s

    def _keep_ring(self, x: np.ndarray, s: np.ndarray) -> None:
        st, P = self.state, self.config.fit_pre
        if not P:
            return
        n = x.shape[0]
        if n >= P:
            st.ring, st.ring_s = x[n - P:].copy(), s[n - P:].copy()
        else:
            st.ring, st.ring_s = np.concatenate([st.ring[n:], x]), np.concatenate([st.ring_s[n:], s])

    def _fill(self, op: _OpenPulse, index: int, x: np.ndarray, s: np.ndarray) -> None:
        """Copy the block's samples (and sums) that fall in the pulse's fit window."""
        if op.win is None:
            return
        w0 = op.win_start
        w1 = w0 + op.win.shape[0] // 2  # (the window's own length: a predecessor's may differ)
        a, b = max(op.filled, index, w0), min(w1, index + x.shape[0])
        if a < b:
            C = x.shape[1]
            op.win[a - w0 : b - w0, :C] = x[a - index : b - index]
            op.win[a - w0 : b - w0, C] = s[a - index : b - index]
        op.filled = max(op.filled, b)  # (a gap past the window's end: its missing samples count as 0)

    def _pulses(self, index, x, s, a, runs, out) -> None:
        """Group the above-threshold runs into pulses (a loop over runs, not samples)."""
        st = self.state
        R = self.config.refractory
        for first, last, noise in runs:
            p = first + int(a[first : last + 1].argmax())  # first sample of largest |sum|
            op = st.open
            if op is not None:
                if first + index - op.last_above <= R:  # continues the carried pulse
                    op.last_above = last + index
                    if a[p] > op.peak_abs:
                        self._set_peak(op, index, p, x, s, a, noise)
                    continue
                self._close(out)
            op = _OpenPulse(last + index, 0, 0.0, 0.0, (), 0.0, ())
            self._set_peak(op, index, p, x, s, a, noise)
            st.open = op

    def _set_peak(self, op, index, p, x, s, a, noise) -> None:
        op.peak = index + p
        op.peak_abs = float(a[p])
        op.peak_sum = float(s[p])
        op.peak_values = tuple(x[p].tolist())
        op.sigma_sum = noise.sigma_sum
        op.sigma_ch = noise.sigma_ch
        op.noise = noise
        if not self.fit:
            return  # (no fit: no fit window either)
        # the fit's matrices (and, gated, the noise correlations they come
        # from) now, while the pulse is open, not in the block that closes
        # it: that block's latency is then the fit's alone
        noise._fit_consts(self.config.fit_length)
        # (re)capture the fit window around the new peak: its start from the
        # ring (samples before this block) and this block, the rest as it comes
        cfg, st = self.config, self.state
        P, C = cfg.fit_pre, st.channels
        # the window in the top half; the bottom half is the fit's scratch (_fit)
        op.win = np.zeros((2 * cfg.fit_length, C + 1))
        op.win_start = op.peak - P
        from_ring = P - p  # window rows that precede this block
        if from_ring > 0:
            op.win[:from_ring, :C] = st.ring[P - from_ring:]
            op.win[:from_ring, C] = st.ring_s[P - from_ring:]
        op.filled = index
        self._fill(op, index, x, s)

    def _close(self, out: list[SpikeEvent]) -> None:
        cfg, st = self.config, self.state
        op, st.open = st.open, None
        if op is None:
            return
        # coincidence: every channel has the sum's sign and stands out of its noise
        # (plain Python: four values are cheaper than numpy calls)
        sign = 1.0 if op.peak_sum > 0 else -1.0
        k = cfg.min_channel_snr
        for v, sg in zip(op.peak_values, op.sigma_ch):
            if not (v * sign > 0 and abs(v) > k * max(sg, _TINY_SIGMA)):
                st.rejected += 1
                return
        # (fitting the pulses that close in one block together, stacked, was
        # measured: no fewer instructions at 0.1 s blocks, more at 10 ms ones)
        fit, fit_noise, pulse_snr, misfit = self._fit(op)
        out.append(
            SpikeEvent(
                index=op.peak,
                amplitudes=op.peak_values,
                snr=min(op.peak_abs / max(op.sigma_sum, _TINY_SIGMA), 1e300),
                noise=op.sigma_sum,
                channel_noise=op.sigma_ch,
                fit=fit,
                fit_noise=fit_noise,
                pulse_snr=pulse_snr,
                misfit=misfit,
            )
        )
        st.emitted += 1

    def _fit(self, op: _OpenPulse) -> tuple[tuple[float, ...], tuple[float, ...], float, float]:
        """Matched-filter amplitudes of a closed pulse (see the module docstring).

        Per pulse only its own products, on ``Z = [w s]`` (the window with its
        sum as a last column, captured in the top half of ``op.win``):
        ``G = M Z`` (into the bottom half), ``Z' (M s)``, ``|M s|^2``, and the
        residual with its ``M r`` in one product of ``[Z; G]``; the rest are a
        handful of floats."""
        if not self.fit:
            return (), (), 0.0, 0.0
        C = self.state.channels
        Lf = self.config.fit_length
        if op.win is None or op.noise is None or op.win.shape != (2 * Lf, C + 1):
            return _fallback(op)  # (a predecessor with another window: its open pulse keeps the peak)
        # the part of the window that exists (cut short at the end of a stream)
        L = min(Lf, max(0, op.filled - op.win_start))
        j0 = self.config.fit_pre
        if L <= j0:
            return _fallback(op)
        buf = op.win
        s_peak = float(buf[j0, C])
        if s_peak == 0.0:
            return _fallback(op)
        if L == Lf:
            _, M, _b, bC_rows, bC_total, sg, norm = op.noise._fit_consts(L)
        else:  # rare: a truncated window, its own (uncached) matrices
            buf = np.zeros((2 * L, C + 1))
            buf[:L] = op.win[:L]
            nm = NoiseModel(op.noise.sigma_sum, op.noise.sigma_ch, op.noise.rho, op.noise.corr)
            _, M, _b, bC_rows, bC_total, sg, norm = nm._fit_consts(L)
        Z = buf[:L]
        G = buf[L:]
        np.matmul(M, Z, out=G)  # M w_k, and M s last
        sM = G[:, C]
        v = (sM @ Z).tolist()  # w_k' M s, and s' M s last
        den_raw = v[C]
        num = [u - c for u, c in zip(v[:C], bC_rows)]
        den = den_raw - bC_total
        # at very low SNR the noise correction could swamp the template: keep it uncorrected
        if not den > 0.25 * den_raw:
            num, den = v[:C], den_raw
        if not (den > 0 and math.isfinite(den)):
            return _fallback(op)
        f = s_peak / den
        fit = [u * f for u in num]
        # the template scaled to 1 at the peak, p = s / s_peak, and q = M p = (M s) / s_peak:
        # p' q = den_raw / s_peak^2, and as T M = I - ridge M (M = (T + ridge)^-1),
        # q' T q = (s' M s - ridge |M s|^2) / s_peak^2 (no product with T)
        s2 = s_peak * s_peak
        qTq = (den_raw - FIT_RIDGE * float(sM @ sM)) / s2
        gain = math.sqrt(max(qTq, 0.0)) / abs(den_raw / s2)
        if not (gain > 0 and math.isfinite(gain)):
            return _fallback(op)
        fit_noise = [v * gain for v in sg]
        # Is the window one pulse? Then each channel is its share of one shape
        # and the residual is noise: r' M r ~ sigma_k^2 tr(M T) per channel. Two
        # pulses from different places (two fingers within a few ms) have
        # different splits, and their residual stands out. r = w - p f' =
        # Z [I; -f'/s_peak] and M r = G [I; -f'/s_peak]: one product of [Z; G].
        # (The residual is formed before its quadratic form: expanding r' M r
        # into the window's products would lose the small difference of large
        # ones at these SNRs.)
        A = _eye_below(C)
        A[C] = [-u / s_peak for u in fit]
        rr = buf @ A
        rMr = np.add.reduce(rr[:L] * rr[L:], axis=0).tolist()  # r_k' M r_k per channel
        misfit = sum(r / q for r, q in zip(rMr, norm))
        if not (math.isfinite(misfit) and all(map(math.isfinite, fit)) and all(map(math.isfinite, fit_noise))):
            return _fallback(op)
        return tuple(fit), tuple(fit_noise), _snr(fit, fit_noise), min(misfit, 1e300)

    def flush(self) -> list[SpikeEvent]:
        """End of stream: the open pulse, if any, is complete now."""
        out: list[SpikeEvent] = []
        self._close(out)
        return out
