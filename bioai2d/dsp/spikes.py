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
uses, are estimated when a pulse first needs them, not at every window's end,
so a quiet stream costs one MAD per window (the estimate is the same function
of the same samples either way, so the events are identical).

Non-finite samples (and |v| > :data:`SANE_LIMIT`) are treated as 0 and counted,
so nothing non-finite ever reaches an event.
"""

from __future__ import annotations

import bisect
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

    __slots__ = ("_x", "_quiet", "_length", "_value")

    def __init__(self, x: np.ndarray, quiet: np.ndarray | None, length: int):
        self._x, self._quiet, self._length = x, quiet, length
        self._value: tuple[np.ndarray | None, np.ndarray | None] | None = None

    def get(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        if self._value is None:
            self._value = _correlations(self._x, self._quiet, self._length)
            self._x = self._quiet = None  # the samples are no longer needed
        return self._value

    def __deepcopy__(self, memo: dict) -> "_WindowCorr":
        other = _WindowCorr.__new__(_WindowCorr)
        other._x, other._quiet, other._length = self._x, self._quiet, self._length  # never mutated
        other._value = self._value
        return other


def _correlations(x: np.ndarray, quiet: np.ndarray | None, L: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """The window's noise autocorrelation (lags 0..L-1, normalised, averaged
    over the channels) and channel correlation, on its quiet samples only: the
    masked estimator sum(m_t m_t+l x_t x_t+l) / sum(m_t m_t+l) keeps lags exact
    across the holes the pulses leave."""
    n = x.shape[0]
    if n < 2 * L:
        return None, None
    # lags < L of a linear correlation need an FFT of n + L - 1 points, not 2n;
    # the channels go along the last axis (contiguous), which pocketfft does fastest
    nfft = 1 << int(math.ceil(math.log2(n + L - 1)))
    C = x.shape[1]
    if quiet is None:
        xm = x
        rows = np.ascontiguousarray(x.T)
    else:
        m = quiet.astype(np.float64)
        xm = x * m[:, None]
        rows = np.vstack((xm.T, m))  # the mask's own correlation rides along: one FFT call
    f = np.fft.rfft(rows, nfft)
    c = np.fft.irfft(f.real * f.real + f.imag * f.imag, nfft)[:, :L]
    cxx = c[:C].T
    if quiet is None:
        cmm = (n - np.arange(L)).astype(np.float64)  # pair counts of a full window
    else:
        cmm = np.maximum(np.rint(c[C]), 1.0)  # pair counts (FFT round-off removed)
    acov = cxx / cmm[:, None]
    var = acov[0]
    ok = var > 0
    if not ok.any():
        return None, None
    rho = (acov[:, ok] / var[ok]).mean(axis=1)
    cov = (xm.T @ xm) / cmm[0]
    d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
    corr = np.clip(cov / np.outer(d, d), -1.0, 1.0)
    return rho, corr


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
            eye = np.eye(length)
            # a median of estimated autocorrelations need not be positive
            # semi-definite (Cholesky is the cheap test); if not, clip its
            # negative eigenvalues, so that variances stay >= 0
            try:
                np.linalg.cholesky(T + 1e-9 * eye)
            except np.linalg.LinAlgError:
                lam, V = np.linalg.eigh(T)
                T = (V * np.maximum(lam, 1e-9)) @ V.T
            # the inverse from a Cholesky factor: T + ridge is positive definite,
            # and LAPACK's potrf/potri take a fifth of a general (LU) inverse's time
            A = T + FIT_RIDGE * eye
            c, info = lapack.dpotrf(A, lower=False, clean=True)
            if info == 0:
                M, info = lapack.dpotri(c, lower=False)
            if info == 0:
                M = np.triu(M) + np.triu(M, 1).T  # (potri fills the upper triangle)
            else:  # (cannot happen for a PSD T; kept as a guard)
                M = np.linalg.inv(A)
            # tr(M T) = sum_ij M_ij T_ji, without the product
            got = (M, T, float(np.einsum("ij,ji->", M, T)))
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
    win: np.ndarray | None = None  # (fit_length, channels): the samples around the peak
    win_start: int = 0  # absolute index of win[0]
    filled: int = 0  # absolute index one past the last sample copied into win


@dataclass
class DetectorState:
    """Everything the detector carries between blocks (deep-copy it to hand over)."""

    channels: int
    next_index: int | None = None  # index one past the last sample seen
    win_id: int | None = None  # window whose samples are being collected
    win_buf: np.ndarray | None = None  # (window, channels + 2): channels..., sum, pulse mask
    win_fill: int = 0
    last_above: int | None = None  # latest above-threshold sample index (for the noise mask)
    history: deque = field(default_factory=deque)  # of (sigma_sum, sigma_ch, rho, corr) tuples
    open: _OpenPulse | None = None
    ring: np.ndarray | None = None  # the last fit_pre samples before next_index (0 where unknown)
    non_finite: int = 0  # input values treated as 0
    rejected: int = 0  # pulses that failed the coincidence test
    emitted: int = 0

    def copy(self) -> "DetectorState":
        return copy.deepcopy(self)


def _snr(amps: np.ndarray, sigma: np.ndarray) -> float:
    """The issue's pulse SNR: |sum of the amplitudes| / per-channel noise (RMS over channels)."""
    # np.add.reduce is what np.mean and np.sum do, without their Python wrappers
    # (this runs twice per pulse): the same floats
    rms = max(math.sqrt(float(np.add.reduce(sigma * sigma)) / sigma.size), _TINY_SIGMA)
    return min(abs(float(np.add.reduce(amps))) / rms, 1e300)


def _mad_sigma(a: np.ndarray) -> np.ndarray:
    """Column-wise MAD-based sigma of ``(n, m)`` (upper median for even n: plenty robust)."""
    k = a.shape[0] // 2
    med = np.partition(a, k, axis=0)[k]
    return MAD_TO_SIGMA * np.partition(np.abs(a - med), k, axis=0)[k]


def _median(v: list[float]) -> float:
    """np.median of a short list, bit for bit (the middle value, or the mean of the two middle ones)."""
    v = sorted(v)
    n = len(v)
    if n % 2:
        return float(v[n // 2])
    return float((v[n // 2 - 1] + v[n // 2]) / 2.0)


def _history_correlations(entries: list, L: int, channels: int) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Medians over the windows of their noise correlations (see :class:`_WindowCorr`)."""
    rhos, corrs = [], []
    for e in entries:
        if len(e) == 3 and isinstance(e[2], _WindowCorr):
            rho, corr = e[2].get()
        elif len(e) > 3:  # an eagerly estimated entry (a predecessor's state)
            rho, corr = e[2], e[3]
        else:
            continue
        # windows from a predecessor with another fit window carry no usable rho
        if rho is not None and rho.size == L:
            rhos.append(rho)
        if corr is not None and corr.shape == (channels, channels):
            corrs.append(corr)
    return (_median_rows(rhos) if rhos else None, _median_rows(corrs) if corrs else None)


def _median_rows(arrays: list[np.ndarray]) -> np.ndarray:
    """``np.median(np.array(arrays), axis=0)``, the same floats, without its overhead
    (a sort of a handful of rows; NaN, which no estimate holds, would sort last)."""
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


class SpikeDetector:
    """Stateful detector: ``step(index, block)`` then, at end of stream, ``flush()``."""

    def __init__(self, config: DetectorConfig, channels: int = 4, state: DetectorState | None = None,
                 gate: bool = True, fit: bool = True):
        if channels < 1:
            raise ConfigError(f"spike detector: need at least one channel, got {channels}")
        self.config = config
        #: Activity gating: a window's noise correlations (the matched filter's
        #: only input beyond the sigmas) are estimated only if a pulse needs
        #: them. False estimates them at every window's end, as a reference for
        #: what gating saves; the events are the same either way.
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
        if st.win_buf is not None and st.win_buf.shape[0] != self.config.window:
            # the windows no longer line up: start estimating afresh
            st.win_id, st.win_buf, st.win_fill = None, None, 0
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
        if st.win_buf is not None and st.win_fill >= MIN_WINDOW_FILL * self.config.window:
            full = st.win_buf[: st.win_fill]
            quiet = full[:, -1] == 0.0
            use_quiet = quiet.sum() >= MIN_WINDOW_FILL * st.win_fill
            buf = full[quiet] if use_quiet else full
            stride = max(1, buf.shape[0] // MAD_SAMPLES)
            s = _mad_sigma(buf[::stride, :-1])
            # the correlations wait until a pulse needs them (_WindowCorr)
            corr = _WindowCorr(full[:, : st.channels].copy(), quiet if use_quiet else None, self.config.fit_length)
            if not self.gate:
                corr.get()
            st.history.append((float(s[-1]), s[:-1].copy(), corr))
            self._noise_cache = None
        st.win_id, st.win_fill = None, 0

    # -------------------------------------------------------------- main
    def step(self, index: int, block: np.ndarray) -> list[SpikeEvent]:
        """Process ``block`` (``(n, channels)``, first sample at ``index``); return finished spikes."""
        cfg, st = self.config, self.state
        x = np.asarray(block, dtype=np.float64)
        if x.ndim != 2 or x.shape[1] != st.channels:
            raise InputError(
                f"spike detector: block must be (samples, {st.channels}), got shape {x.shape}"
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
        s = x[:, 0].copy()
        for k in range(1, st.channels):
            s += x[:, k]
        self._shift_ring(index)
        if st.open is not None:
            self._fill(st.open, index, x)

        # Thresholds and noise per sample, window segment by segment. The
        # estimate used for window w only involves windows < w, all of which
        # are finished before any sample of w is looked at.
        a = np.abs(s)
        above_mask = np.empty(n, dtype=bool)
        any_above = False
        seg_noise: list[tuple[int, int, float, tuple[float, ...] | None]] = []
        W = cfg.window
        pos = 0
        while pos < n:
            i = index + pos
            w = i // W
            end = min(n, (w + 1) * W - index)
            if st.win_id is not None and st.win_id != w:
                self._finish_window()  # a gap skipped the end of that window
            noise = self._noise_model()
            m = end - pos
            if noise is None:
                above_mask[pos:end] = False  # warm-up: noise unknown, detect nothing
                seg_noise.append((pos, end, 0.0, None, None))
            else:
                thr = max(cfg.threshold * noise.sigma_sum, cfg.floor)
                np.greater(a[pos:end], thr, out=above_mask[pos:end])
                seg_noise.append((pos, end, noise.sigma_sum, noise.sigma_ch, noise))
            if st.win_id is None:
                st.win_id = w
                if st.win_buf is None:
                    st.win_buf = np.empty((W, st.channels + 2))
                st.win_fill = 0
            buf = st.win_buf[st.win_fill : st.win_fill + m]
            buf[:, : st.channels] = x[pos:end]
            buf[:, st.channels] = s[pos:end]
            # backward-looking pulse mask: at or within `refractory` after an above sample
            ab = above_mask[pos:end]
            if noise is not None and ab.any():
                any_above = True
                seg_idx = np.arange(index + pos, index + end)
                last = np.where(ab, seg_idx, -1)
                np.maximum.accumulate(last, out=last)
                if st.last_above is not None:
                    np.maximum(last, st.last_above, out=last)
                st.last_above = int(last[-1])
                buf[:, st.channels + 1] = (last >= 0) & (seg_idx - last <= cfg.refractory)
            else:
                # only the tail of an earlier pulse, if any: a prefix of the segment
                buf[:, st.channels + 1] = 0.0
                if st.last_above is not None:
                    k = st.last_above + cfg.refractory - (index + pos) + 1
                    if k > 0:
                        buf[: min(k, m), st.channels + 1] = 1.0
            st.win_fill += m
            if index + end == (w + 1) * W:
                self._finish_window()
            pos = end

        out: list[SpikeEvent] = []
        if any_above:  # (a quiet block skips the pulse search altogether)
            self._pulses(index, x, s, a, np.flatnonzero(above_mask), seg_noise, out)
        # a pulse whose refractory time has passed inside this block is done
        if st.open is not None and st.open.last_above + cfg.refractory <= index + n - 1:
            self._close(out)
        self._keep_ring(index, x)
        st.next_index = index + n
        return out

    # ------------------------------------------------------- fit window
    def _shift_ring(self, index: int) -> None:
        """Make the ring hold samples [index - fit_pre, index): a gap shifts zeros in."""
        st, P = self.state, self.config.fit_pre
        if st.ring is None or st.ring.shape != (P, st.channels) or st.next_index is None:
            st.ring = np.zeros((P, st.channels))
            return
        jump = index - st.next_index
        if jump > 0 and P:
            keep = max(0, P - jump)
            ring = np.zeros((P, st.channels))
            if keep:
                ring[:keep] = st.ring[P - keep:]
            st.ring = ring

    def _keep_ring(self, index: int, x: np.ndarray) -> None:
        st, P = self.state, self.config.fit_pre
        if not P:
            return
        n = x.shape[0]
        if n >= P:
            st.ring = x[n - P:].copy()
        else:
            st.ring = np.concatenate([st.ring[n:], x])

    def _fill(self, op: _OpenPulse, index: int, x: np.ndarray) -> None:
        """Copy the block's samples that fall in the pulse's fit window."""
        if op.win is None:
            return
        end = op.win_start + op.win.shape[0]
        a, b = max(op.filled, index, op.win_start), min(end, index + x.shape[0])
        if a < b:
            op.win[a - op.win_start : b - op.win_start] = x[a - index : b - index]
        op.filled = max(op.filled, b)

    def _pulses(self, index, x, s, a, above, seg_noise, out) -> None:
        """Group above-threshold samples into pulses (a loop over runs, not samples)."""
        st = self.state
        R = self.config.refractory
        # a new pulse starts where the gap to the previous above sample exceeds R
        brk = (np.flatnonzero(np.diff(above) > R) + 1).tolist()
        bounds = [0, *brk, above.size]
        seg_starts = [sn[0] for sn in seg_noise]
        for b0, b1 in zip(bounds[:-1], bounds[1:]):
            run = above[b0:b1]
            p = int(run[np.argmax(a[run])])  # first sample of largest |sum|
            first, last = int(run[0]) + index, int(run[-1]) + index
            op = st.open
            if op is not None:
                if first - op.last_above <= R:  # continues the carried pulse
                    op.last_above = last
                    if a[p] > op.peak_abs:
                        self._set_peak(op, index, p, x, s, a, seg_noise, seg_starts)
                    continue
                self._close(out)
            op = _OpenPulse(last, 0, 0.0, 0.0, (), 0.0, ())
            self._set_peak(op, index, p, x, s, a, seg_noise, seg_starts)
            st.open = op

    def _set_peak(self, op, index, p, x, s, a, seg_noise, seg_starts) -> None:
        seg = seg_noise[bisect.bisect_right(seg_starts, p) - 1]
        op.peak = index + p
        op.peak_abs = float(a[p])
        op.peak_sum = float(s[p])
        op.peak_values = tuple(x[p].tolist())
        op.sigma_sum = seg[2]
        op.sigma_ch = seg[3]
        op.noise = seg[4]
        if op.noise is not None and self.fit:
            # the fit's matrices (and, gated, the noise correlations they come
            # from) now, while the pulse is open, not in the block that closes
            # it: that block's latency is then the fit's alone
            op.noise.matrices(self.config.fit_length)
        # (re)capture the fit window around the new peak: its start from the
        # ring (samples before this block) and this block, the rest as it comes
        cfg, st = self.config, self.state
        P = cfg.fit_pre
        op.win = np.zeros((cfg.fit_length, st.channels))
        op.win_start = op.peak - P
        from_ring = max(0, P - p)  # window rows that precede this block
        if from_ring:
            op.win[:from_ring] = st.ring[P - from_ring:]
        op.filled = index
        self._fill(op, index, x)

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
        sigma = max(op.sigma_sum, _TINY_SIGMA)
        fit, fit_noise, pulse_snr, misfit = self._fit(op)
        out.append(
            SpikeEvent(
                index=op.peak,
                amplitudes=op.peak_values,
                snr=min(op.peak_abs / sigma, 1e300),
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
        """Matched-filter amplitudes of a closed pulse (see the module docstring)."""
        if not self.fit:
            return (), (), 0.0, 0.0
        # (this runs once per pulse: a few numpy calls fewer each is what is left to gain)
        ch_sigma = np.maximum(np.array(op.sigma_ch, dtype=np.float64), _TINY_SIGMA)

        def fallback():
            return (op.peak_values, tuple(ch_sigma.tolist()),
                    _snr(np.array(op.peak_values, dtype=np.float64), ch_sigma), 0.0)

        if op.win is None or op.noise is None or op.win.shape[0] != self.config.fit_length:
            return fallback()  # (a predecessor with another window: its open pulse keeps the peak)
        # the part of the window that exists (cut short at the end of a stream)
        L = min(op.win.shape[0], max(0, op.filled - op.win_start))
        j0 = self.config.fit_pre
        if L <= j0:
            return fallback()
        w = op.win if L == op.win.shape[0] else np.ascontiguousarray(op.win[:L])
        s = w[:, 0].copy()
        for k in range(1, w.shape[1]):
            s += w[:, k]
        s_peak = float(s[j0])
        if s_peak == 0.0:
            return fallback()
        if L == op.win.shape[0]:
            M, T, b = op.noise.matrices(L)
        else:  # rare: a truncated window, its own (uncached) matrices
            M, T, b = NoiseModel(op.noise.sigma_sum, op.noise.sigma_ch, op.noise.rho, op.noise.corr).matrices(L)
        _, C_rows, C_total = op.noise._channel_cov()
        sM = M @ s
        den_raw = float(s @ sM)
        wsM = sM @ w  # = w' M s
        num = wsM - b * C_rows
        den = den_raw - b * C_total
        # at very low SNR the noise correction could swamp the template: keep it uncorrected
        if not den > 0.25 * den_raw:
            num, den = wsM, den_raw
        if not (den > 0 and math.isfinite(den)):
            return fallback()
        fit = num * (s_peak / den)
        # the template scaled to 1 at the peak, p = s / s_peak, and q = M p = (M s) / s_peak
        p = s / s_peak
        q = sM / s_peak
        gain = math.sqrt(max(float(q @ (T @ q)), 0.0)) / abs(den_raw / (s_peak * s_peak))
        if not (gain > 0 and math.isfinite(gain)):
            return fallback()
        fit_noise = ch_sigma * gain
        # Is the window one pulse? Then each channel is its share of one shape
        # and the residual is noise: r' M r ~ sigma_k^2 tr(M T) per channel. Two
        # pulses from different places (two fingers within a few ms) have
        # different splits, and their residual stands out.
        resid = w - p[:, None] * fit[None, :]  # np.outer(p, fit), without its wrapper
        rMr = np.add.reduce(resid * (M @ resid), axis=0)  # r_k' M r_k per channel
        misfit = float(np.add.reduce(rMr / (ch_sigma * ch_sigma))) / (b * w.shape[1])
        fit_l, noise_l = fit.tolist(), fit_noise.tolist()
        if not (math.isfinite(misfit) and all(map(math.isfinite, fit_l)) and all(map(math.isfinite, noise_l))):
            return fallback()
        return tuple(fit_l), tuple(noise_l), _snr(fit, fit_noise), min(misfit, 1e300)

    def flush(self) -> list[SpikeEvent]:
        """End of stream: the open pulse, if any, is complete now."""
        out: list[SpikeEvent] = []
        self._close(out)
        return out
