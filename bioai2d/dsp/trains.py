"""Dense pulse trains: detection by template pursuit and a joint fit of neighbours.

The "valid peaks" detector (:mod:`bioai2d.dsp.spikes`) treats threshold
crossings within a refractory time as one pulse and estimates the noise on
the samples between pulses. That is right for the seed's sparse trains, but
a hair row stroked at 100-300 mm/s, a tickle or two fingers fire pulses 5 ms
apart or closer, and then the band-pass's ringing (its 50 Hz edge rings for
20-40 ms) and the refractory time merge neighbours, and a dense train leaves
no quiet samples to estimate the noise on. This module models the signal
instead of thresholding it:

* **Templates.** One hair's pulse after the band-pass is the filter's
  response to a short current pulse. A bank of such responses (a Gaussian,
  its first derivative and its second, at widths 0.1-1.8 ms, each filtered
  by the scene's band-pass) spans the pulse shapes of the pads we know of.
  Each is aligned at its raw pulse's centre (its *anchor*), scaled to +-1 at
  its largest sample (the pulse's *peak*, where events are reported), and
  comes with its time derivative and its derivative in width, so a pulse
  between two sample times or two widths of the bank is fitted to first order.
* **The pad's own shape.** A pad has one pulse shape, but after the
  band-pass the bank's shapes are much alike, and the freedom to give every
  pulse its own family and width lets a pursuit explain two overlapping
  pulses as one wide one plus debris. So strong pulses alone in their window
  vote for the template that fits them best; once one family has most of the
  votes, the pursuit uses that family at the voted widths, and every much
  wider template only as a *slow component*: fitted and subtracted, never
  emitted (the humps a finger's approach and departure leave).
* **Pursuit on the residual.** The stream is cut into hops of ``hop``
  samples at absolute multiples of ``hop``. For a hop, the residual is the
  data minus every pulse already committed (their whole filtered response,
  ringing included). Over ``[hop start, hop end + lookahead)`` the largest
  residual sample of the channels' sum that exceeds ``gate`` noise sigmas
  is matched to the allowed templates at every anchor within their reach (one
  matrix product), the best is subtracted, and so on: a greedy matching
  pursuit. A candidate near a fitted pulse must exceed ``guard`` times that
  model's size, so the misfit a bank template leaves on a large pulse is not
  taken for a second pulse.
* **Joint fit.** All pulses found in the hop's window are fitted together by
  linear least squares (template, its time and width derivatives, per pulse)
  on the four channels and their sum at once: a pulse's amplitude on each
  channel is not biased by its neighbours' overlapping responses. Pulses
  whose fitted sum amplitude is under ``threshold`` of its own noise sigma,
  or under ``guard`` of a pulse whose template is much like theirs, are
  dropped and the rest refitted; the pursuit then runs once more on the
  fit's residual.
* **Commit.** The pulses whose anchor falls in the hop are final: they are
  emitted, and their full responses subtracted from the data for every later
  hop. Pulses found in the lookahead are only provisional (they are found
  again, with more data, by the next hop). The latency is the lookahead
  plus up to a hop.
* **Noise on the residual, pulses masked.** The noise sigmas (MAD per
  channel and of the sum) and the sum's temporal correlation are estimated
  on windows of ``window`` samples at absolute multiples, from the residual
  where no committed pulse is large, once every pulse that touches the
  window is committed; a hop uses the median of the last ``history``
  windows. A dense train therefore neither raises its own threshold nor
  counts a template's misfit as noise (a window with too few quiet samples
  keeps the estimate as it was), and everything is a function of the sample
  index alone: the events are the same floats for any block split
  (tests/test_trains.py).
* **Two contacts at once.** Each pulse has its own channel split, so two
  fingers' pulses a few ms apart are two pulses with two positions. Two
  pulses closer than the bank can tell apart show as one pulse whose
  channels do not share one shape: ``misfit``, the reduced chi^2 of the
  channels against the pulse's common shape over its fit window, is ~1 for
  one contact and large for two (the locator flags them ``overlap``).

Everything non-finite is treated as 0 and counted; per hop at most
``max_pulses`` are fitted (a stuck hair or hum that looks like pulses
everywhere is counted in ``overflow``, never an unbounded loop), and the
buffers hold a fixed number of samples.
"""

from __future__ import annotations

import copy
import math
from collections import deque
from dataclasses import dataclass, field
from functools import cached_property, lru_cache

import numpy as np

from ..errors import ConfigError, InputError
from .spikes import MAD_TO_SIGMA, MAD_SAMPLES, MIN_WINDOW_FILL, SANE_LIMIT, SpikeEvent, _median, _snr

_TINY = 1e-15
FAMILIES = ("gauss", "dog", "ricker")
#: Relative ridge on the derivative columns of the joint fit: two neighbours'
#: derivatives can be nearly collinear in a dense train; this keeps the
#: solution bounded at no measurable cost to the amplitudes.
AUX_RIDGE = 1e-3
#: Lobes of a template at least this fraction of its peak count for its reach
#: (how far from a residual maximum its anchor may be).
LOBE_MIN = 0.45
#: A candidate's template must have this fraction of its energy inside the
#: window (a pulse cut by the window's end fits anything; the next hop sees it).
EDGE_IN = 0.9
#: Two pulses' anchors at least this many samples apart (closer is one pulse
#: to any fit: two equal columns).
MIN_SEP = 2
#: Two pulses whose templates correlate at least this much (at their offset,
#: over the fit) are one pulse and its misfit if the smaller is under guard.
OVERLAP_MIN = 0.3
#: A residual sample counts for the noise where the committed pulses' model
#: is under this many noise sigmas (of the sum) ...
QUIET = 1.0
#: ... and a window gives an estimate if at least this fraction of it is quiet.
QUIET_FILL = 0.25
#: ... unless this many windows in a row have none (a train that never stops).
STUCK_WINDOWS = 10
#: A noise window with this share of its power at the mains frequencies is counted (``hum``).
HUM_SHARE = 0.5
#: Shape votes (TrainDetector._vote, _shape_set): a pulse with at least
#: VOTE_SNR whose fit its neighbours inflate less than VOTE_INFL votes (every
#: VOTE_EVERY-th such pulse once the ballot is full) if one template explains
#: VOTE_FIT of the energy around it; the last VOTES_KEPT count once there
#: are VOTES_MIN and one family has VOTE_SHARE of them; the pulse widths are
#: then the voted ones (10-90 %) +- 1 and their median +- WIDTH_MARGIN bank
#: steps, and templates SLOW_STEPS steps wider still are slow components.
VOTE_SNR = 20.0
VOTE_INFL = 2.0
VOTE_FIT = 0.97
VOTE_EVERY = 4
VOTES_KEPT = 32
VOTES_MIN = 6
VOTE_SHARE = 0.6
WIDTH_MARGIN = 2
SLOW_STEPS = 4
FAMILY_PENALTY = 2.0


# ---------------------------------------------------------------- templates
@dataclass(frozen=True)
class Bank:
    """Filtered pulse templates on a common frame ``[-pre, post)`` around their anchor.

    ``h`` (M, pre + post): the responses, the anchor at column ``pre``, scaled
    to +-1 at their peak (column ``pre + peak[m]``); ``hdd`` (M, 3, pre + post)
    each with its time derivative and its derivative in log width (from the
    neighbouring widths of the same family): a pulse's three columns;
    ``lobes[m]`` the offsets of template m's lobes from its anchor; ``fit`` the
    number of columns after the anchor a fit uses."""

    pre: int
    post: int
    fit: int
    h: np.ndarray
    lobes: tuple[np.ndarray, ...]
    names: tuple[str, ...]
    h2cum: np.ndarray  # (M, pre + fit + 1): running sum of h^2 over the fit part, from 0
    reach: int  # the farthest lobe from a peak (samples)
    peak: np.ndarray  # (M,): where each template's largest sample (+-1) is, from its anchor
    widths: int  # widths per family (the templates are family-major)
    pair_m: np.ndarray  # (K,) with pair_d: (template, anchor offset) pairs a residual maximum may belong to
    pair_d: np.ndarray
    pair_h: np.ndarray  # (K, pre + fit): the pairs' templates (their fit part)
    hth: np.ndarray  # (M,): |h|^2 over the fit part
    hdd: np.ndarray  # (M, 3, pre + post): h, d/dt and d/dlog(width) stacked
    acf: np.ndarray  # (M, pre + fit): each fit part's autocorrelation (its noise under correlated noise)

    @property
    def size(self) -> int:
        return self.h.shape[0]


def raw_pulse(family: str, u: np.ndarray) -> np.ndarray:
    """One family's pulse at ``u`` = time / width (its centre at 0), before the band-pass."""
    g = np.exp(-0.5 * u * u)
    if family == "gauss":
        return g
    if family == "dog":
        return -u * g
    if family == "ricker":
        return (1.0 - u * u) * g
    raise ConfigError(f"spike detector: unknown pulse family {family!r}")


@lru_cache(maxsize=8)
def make_bank(rate: float, band: tuple[float, float] | None, order: int, widths_ms: tuple[float, ...],
              pre: int, post: int, fit: int, notch: tuple[float, ...] = (), notch_q: float = 30.0) -> Bank:
    """The template bank for a stream at ``rate`` after the band-pass ``band`` (Hz; None: raw)
    with its ``notch`` es (see :func:`bioai2d.dsp.bandpass.design_bandpass`)."""
    from scipy.signal import sosfilt

    from .bandpass import design_bandpass

    sos = design_bandpass(rate, band[0], band[1], order, notch, notch_q) if band else None
    # Templates are aligned at the raw pulse's centre (plus the band-pass's
    # own delay), not at their largest sample: a wide pulse's largest lobe
    # after the band-pass jumps from one lobe to the next as the width grows,
    # and a frame aligned there would make the width derivative meaningless.
    delay = 0
    if sos is not None:
        imp = np.zeros(int(0.02 * rate) + 8)
        imp[0] = 1.0
        delay = int(np.argmax(np.abs(sosfilt(sos, imp))))
    H, names, peaks = [], [], []
    per_family: list[list[np.ndarray]] = []
    for fam in FAMILIES:
        row = []
        for w in widths_ms:
            tau = w * 1e-3 * rate
            lead = int(8 * tau) + 8
            n = lead + delay + post + pre + 8
            u = (np.arange(n) - lead) / tau
            y = raw_pulse(fam, u)
            if sos is not None:
                y = sosfilt(sos, y)
            k = lead + delay
            frame = np.zeros(pre + post)
            a, b = max(0, k - pre), min(n, k + post)
            frame[a - (k - pre): b - (k - pre)] = y[a:b]
            j = int(np.argmax(np.abs(frame[: pre + fit])))
            row.append(frame / abs(frame[j]))  # by size only: the sign stays the raw pulse's
            peaks.append(j - pre)
            names.append(f"{fam}:{w:g}ms")
        per_family.append(row)
    lw = np.log(np.asarray(widths_ms, dtype=float))
    dws = []
    for row in per_family:
        arr = np.array(row)
        if len(row) > 1:
            d = np.gradient(arr, lw, axis=0)
        else:
            d = np.zeros_like(arr)
        dws.extend(list(d))
        H.extend(row)
    h = np.array(H)
    dt = np.gradient(h, axis=1)
    dw = np.array(dws)
    lobes = []
    fitp = h[:, : pre + fit]
    for m in range(h.shape[0]):
        a = np.abs(fitp[m])
        is_ext = np.r_[False, (a[1:-1] >= a[:-2]) & (a[1:-1] > a[2:]), False] & (a >= LOBE_MIN)
        offs = np.nonzero(is_ext)[0] - pre
        if 0 not in offs:
            offs = np.r_[0, offs]
        lobes.append(np.asarray(sorted(set(offs.tolist()), key=abs), dtype=np.int64))
    h2cum = np.concatenate([np.zeros((h.shape[0], 1)), np.cumsum(fitp * fitp, axis=1)], axis=1)
    reach = max(int(np.abs(o).max()) for o in lobes)
    # (pair_m, pair_d): template m may sit with its anchor d samples before a
    # residual maximum (one of its lobes there, +-2 samples)
    pairs = sorted({(m, o + e) for m, offs in enumerate(lobes) for o in offs.tolist() for e in range(-2, 3)})
    pair_m = np.array([m for m, _ in pairs], dtype=np.int64)
    pair_d = np.array([d for _, d in pairs], dtype=np.int64)
    pair_h = np.ascontiguousarray(fitp[pair_m])
    peak = np.asarray(peaks, dtype=np.int64)
    L = pre + fit
    hth = np.einsum("ml,ml->m", fitp, fitp)
    F = np.fft.rfft(fitp, 2 * L, axis=1)
    acf = np.fft.irfft(F * np.conj(F), 2 * L, axis=1)[:, :L]
    hdd = np.ascontiguousarray(np.stack([h, dt, dw], axis=1))
    for arr in (h, h2cum, peak, pair_m, pair_d, pair_h, hth, acf, hdd):
        arr.setflags(write=False)
    return Bank(pre, post, fit, h, tuple(lobes), tuple(names), h2cum, reach, peak, len(widths_ms),
                pair_m, pair_d, pair_h, hth, hdd, acf)


# ------------------------------------------------------------------- config
@dataclass(frozen=True)
class TrainConfig:
    """Settings in samples (see the module docstring); :meth:`from_ms` takes ms."""

    rate: float
    threshold: float = 5.0  # a pulse's fitted sum amplitude over its noise sigma
    gate: float = 4.0  # a residual sample must exceed this many sigma(sum) to start a match
    guard: float = 0.25  # ... and this fraction of the fitted pulses nearby
    min_channel_snr: float = 3.0
    floor: float = 1e-3  # V: minimum residual size to start a match
    hop: int = 200
    lookahead: int = 120
    fit_post: int = 60
    window: int = 2000
    history: int = 5
    max_pulses: int = 24
    band: tuple[float, float] | None = (50.0, 600.0)
    order: int = 4
    notch: tuple[float, ...] = ()  # the band-pass's notches (Hz), if it has any
    notch_q: float = 30.0
    widths_ms: tuple[float, ...] = tuple(round(0.1 * 1.25 ** i, 4) for i in range(14))

    def __post_init__(self) -> None:
        def bad(name: str, why: str) -> None:
            raise ConfigError(f"spike detector: {name} {why}, got {getattr(self, name)!r}")

        if not (math.isfinite(self.rate) and self.rate > 0):
            bad("rate", "must be a positive sample rate")
        for name in ("threshold", "gate"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                bad(name, "must be a positive number of sigmas")
        if not (math.isfinite(self.guard) and 0 <= self.guard < 1):
            bad("guard", "must be in [0, 1)")
        if not (math.isfinite(self.min_channel_snr) and self.min_channel_snr >= 0):
            bad("min_channel_snr", "must be a non-negative number")
        if not (math.isfinite(self.floor) and self.floor >= 0):
            bad("floor", "must be a non-negative voltage")
        for name, lo in (("hop", 1), ("fit_post", 1), ("window", 8), ("history", 1), ("max_pulses", 1)):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= lo):
                bad(name, f"must be an integer >= {lo}")
        if not (isinstance(self.lookahead, int) and self.lookahead >= self.fit_post):
            bad("lookahead", "must be at least fit_post samples")
        if not self.widths_ms or not all(math.isfinite(w) and w > 0 for w in self.widths_ms):
            bad("widths_ms", "must be positive pulse widths")
        if self.band is not None:
            lo, hi = self.band
            if not (0 < lo < hi < self.rate / 2):
                bad("band", "must be 0 < low < high < rate / 2 (Hz)")

    @cached_property
    def pre(self) -> int:
        """Template samples before the peak: the rise of the widest pulse."""
        return int(math.ceil(3.0 * max(self.widths_ms) * 1e-3 * self.rate)) + 4

    @cached_property
    def post(self) -> int:
        """Template samples after the peak: the band-pass's ringing (50 ms at most)."""
        return max(self.fit_post, int(0.05 * self.rate))

    def bank(self) -> Bank:
        return make_bank(float(self.rate), self.band, int(self.order), tuple(self.widths_ms),
                         self.pre, self.post, self.fit_post, tuple(float(f) for f in self.notch), float(self.notch_q))

    @classmethod
    def from_ms(cls, rate: float, threshold: float = 5.0, gate: float = 4.0, guard: float = 0.25,
                min_channel_snr: float = 3.0, floor: float = 1e-3, hop_ms: float = 20.0,
                lookahead_ms: float = 12.0, fit_post_ms: float = 6.0, noise_window_ms: float = 200.0,
                noise_windows: int = 5, max_pulses: int = 24, band=(50.0, 600.0), order: int = 4,
                widths_ms=None, notch=(), notch_q: float = 30.0) -> "TrainConfig":
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"spike detector: sample rate must be positive, got {rate!r}")
        s = lambda ms, lo=1: max(lo, int(round(ms * 1e-3 * rate)))  # noqa: E731
        kw = {} if widths_ms is None else {"widths_ms": tuple(float(w) for w in widths_ms)}
        fit_post = s(fit_post_ms)
        return cls(rate=float(rate), threshold=float(threshold), gate=float(gate), guard=float(guard),
                   min_channel_snr=float(min_channel_snr), floor=float(floor), hop=s(hop_ms),
                   lookahead=max(fit_post, s(lookahead_ms)), fit_post=fit_post, window=s(noise_window_ms, 8),
                   history=int(noise_windows), max_pulses=int(max_pulses),
                   band=None if band is None else (float(band[0]), float(band[1])), order=int(order),
                   notch=tuple(float(f) for f in notch), notch_q=float(notch_q), **kw)


# -------------------------------------------------------------------- noise
class TrainNoise:
    """Noise in effect for a hop: sigmas of the sum and channels, and each
    template's amplitude noise factor under the sum's temporal correlation
    (made on first use: a quiet stream never pays for it)."""

    def __init__(self, sigma_sum: float, sigma_ch: tuple[float, ...], rho_fn):
        self.sigma_sum, self.sigma_ch = sigma_sum, sigma_ch
        self._rho_fn = rho_fn
        self._gain: np.ndarray | None = None

    def gains(self, bank: Bank) -> np.ndarray:
        """Per template: sigma(amplitude) / sigma(sample) = sqrt(h'Th) / h'h on its fit part."""
        if self._gain is None:
            rho = self._rho_fn()[: bank.pre + bank.fit]
            # h'Th = sum_l rho_l sum_t h_t h_t+l (both signs of l)
            w = np.full(rho.size, 2.0)
            w[0] = 1.0
            q = np.maximum(bank.acf[:, : rho.size] @ (w * rho), 1e-3 * bank.hth)
            self._gain = np.sqrt(q) / bank.hth
        return self._gain


class _WindowNoise:
    """One noise window's estimate: sigmas at once, the sum's normalised
    autocorrelation on first use (an idle stream never needs it)."""

    def __init__(self, sigma_sum: float, sigma_ch: tuple[float, ...], s: np.ndarray, w: np.ndarray, lags: int):
        self.sigma_sum, self.sigma_ch = sigma_sum, sigma_ch
        self._sw = (s, w, lags)
        self._rho: np.ndarray | None = None

    @property
    def rho(self) -> np.ndarray:
        if self._rho is None:
            s, w, lags = self._sw
            # autocorrelation over the pairs of quiet samples only (masked samples 0)
            nf = 1 << int(math.ceil(math.log2(s.size + lags)))
            F, Fw = np.fft.rfft(s, nf), np.fft.rfft(w, nf)
            ac = np.fft.irfft(F * np.conj(F), nf)[:lags]
            pairs = np.fft.irfft(Fw * np.conj(Fw), nf)[:lags]
            ac = np.where(pairs > 0.5, ac / np.maximum(pairs, 1.0), 0.0)
            self._rho = ac / ac[0] if ac[0] > 0 else np.r_[1.0, np.zeros(lags - 1)]
            self._sw = None
        return self._rho


def _window_estimate(res: np.ndarray, quiet: np.ndarray, lags: int) -> _WindowNoise:
    """Sigma of the sum, channel sigmas and (lazily) the sum's normalised
    autocorrelation of a window's residual, on its ``quiet`` samples only."""
    q = res[quiet]
    n, C1 = q.shape
    stride = max(1, n // MAD_SAMPLES)
    sub = np.ascontiguousarray(q[::stride].T)
    med = np.median(sub, axis=1, keepdims=True)
    sig = MAD_TO_SIGMA * np.median(np.abs(sub - med), axis=1)
    w = quiet.astype(float)
    s = (res[:, C1 - 1] - med[-1, 0]) * w
    return _WindowNoise(float(sig[-1]), tuple(float(v) for v in sig[:-1]), s, w, lags)


# -------------------------------------------------------------------- state
@dataclass
class TrainState:
    """Everything carried between blocks (deep-copy it to hand over)."""

    channels: int
    next_index: int | None = None  # one past the last sample seen
    b0: int = 0  # absolute index of buf[0]
    buf: np.ndarray | None = None  # (n, C + 1): samples and their sum
    model: np.ndarray | None = None  # (n + post, C + 1): committed pulses' responses
    next_hop: int | None = None  # hop index to process next
    win_next: int | None = None  # noise window to finish next
    win_fill: dict = field(default_factory=dict)  # window -> real (non-gap) samples seen
    history: deque = field(default_factory=deque)  # _WindowNoise of the last windows
    non_finite: int = 0
    rejected: int = 0
    emitted: int = 0
    overflow: int = 0  # hops that hit max_pulses
    busy: int = 0  # noise windows in a row with too few quiet samples
    stuck: int = 0  # noise windows estimated unmasked (no pause for STUCK_WINDOWS windows)
    hum: int = 0  # noise windows whose power is mostly mains (HUM_SHARE)
    votes: deque = field(default_factory=lambda: deque(maxlen=VOTES_KEPT))  # strong pulses' templates
    vote_tick: int = 0  # pulses eligible to vote so far

    def copy(self) -> "TrainState":
        return copy.deepcopy(self)


@dataclass
class _Pulse:
    t: int  # absolute index of the template's anchor (the raw pulse's centre, delayed)
    m: int  # template
    coef: np.ndarray | None = None  # (3, C + 1): template, d/dt, d/dwidth coefficients per column
    infl: float = 1.0  # the joint fit's variance inflation of its amplitude (overlap with neighbours)
    sig: float = 0.0  # its fitted sum amplitude's noise sigma


class TrainDetector:
    """Stateful dense-train detector with the same interface as :class:`~bioai2d.dsp.spikes.SpikeDetector`:
    ``step(index, block)`` returns finished :class:`SpikeEvent` s, ``flush()`` the rest."""

    def __init__(self, config: TrainConfig, channels: int = 4, state: TrainState | None = None):
        if channels < 1:
            raise ConfigError(f"spike detector: need at least one channel, got {channels}")
        self.config = config
        self.bank = config.bank()
        self.state = state if state is not None else TrainState(channels=channels)
        self._noise: TrainNoise | None = None
        self._fix_history()
        # templates the pursuit may use, and those that are pulses (None: all)
        self._allowed, self._pulses = self._shape_set()
        self._explained = 0.0  # the last match's share of the energy around it
        self._last_fit: tuple = ([], None, None)  # (pulses, design, coefficients) of the last joint fit
        self._mains_basis: np.ndarray | None = None

    def _fix_history(self) -> None:
        st = self.state
        if st.history.maxlen != self.config.history:
            st.history = deque(st.history, maxlen=self.config.history)

    def adopt(self, state: TrainState) -> None:
        """Continue from a predecessor's state (a deep copy is taken); a new hop
        or window length starts its alignment afresh at the next hop or window."""
        self.state = state.copy()
        self._noise = None
        self._fix_history()
        self._allowed, self._pulses = self._shape_set()
        st = self.state
        if st.buf is not None and st.model is not None and st.model.shape[0] < st.buf.shape[0] + self.config.post:
            pad = np.zeros((st.buf.shape[0] + self.config.post - st.model.shape[0], st.channels + 1))
            st.model = np.vstack([st.model, pad])

    # ------------------------------------------------------------ buffers
    def _append(self, index: int, x: np.ndarray, s: np.ndarray) -> None:
        st, cfg = self.state, self.config
        C = st.channels
        post = cfg.post
        if st.buf is None or st.next_index is None or index - st.next_index > self._keep():
            # first block, or a gap longer than anything still needed: start afresh there
            st.b0 = index
            st.buf = np.empty((0, C + 1))
            st.model = np.zeros((post, C + 1))
            if st.next_hop is None or index // cfg.hop > st.next_hop:
                st.next_hop = index // cfg.hop
            if st.win_next is None or index // cfg.window > st.win_next:
                st.win_next = index // cfg.window
        else:
            gap = index - st.next_index
            if gap > 0:
                st.buf = np.vstack([st.buf, np.zeros((gap, C + 1))])
        new = np.empty((x.shape[0], C + 1))
        new[:, :C] = x
        new[:, C] = s
        st.buf = np.vstack([st.buf, new]) if st.buf.size else new
        need = st.buf.shape[0] + post
        if st.model.shape[0] < need:
            st.model = np.vstack([st.model, np.zeros((need - st.model.shape[0], C + 1))])
        # count the real samples per noise window
        W = cfg.window
        i, end = index, index + x.shape[0]
        while i < end:
            w = i // W
            e = min(end, (w + 1) * W)
            st.win_fill[w] = st.win_fill.get(w, 0) + (e - i)
            i = e
        st.next_index = end

    def _keep(self) -> int:
        cfg = self.config
        return cfg.window + cfg.pre + cfg.lookahead + 2 * cfg.hop + cfg.post

    def _trim(self) -> None:
        st, cfg = self.state, self.config
        lo = min(st.win_next * cfg.window, st.next_hop * cfg.hop - cfg.pre)
        cut = lo - st.b0
        if cut > 0 and cut <= st.buf.shape[0]:
            st.buf = st.buf[cut:]
            st.model = st.model[cut:]
            st.b0 += cut

    # -------------------------------------------------------------- noise
    def _noise_model(self) -> TrainNoise | None:
        if self._noise is None:
            h = self.state.history
            if not h:
                return None
            sig = _median([e.sigma_sum for e in h])
            ch = tuple(_median([e.sigma_ch[k] for e in h]) for k in range(len(h[0].sigma_ch)))
            wins = list(h)

            def rho():
                a = np.array([e.rho for e in wins])
                return np.median(a, axis=0) if len(wins) > 1 else a[0]

            self._noise = TrainNoise(sig, ch, rho)
        return self._noise

    def _finish_windows(self, final_end: int) -> None:
        """Estimate every window whose residual is final below ``final_end``."""
        st, cfg = self.state, self.config
        W = cfg.window
        L = cfg.pre + cfg.fit_post
        while (st.win_next + 1) * W <= final_end:
            w = st.win_next
            fill = st.win_fill.pop(w, 0)
            a, b = w * W - st.b0, (w + 1) * W - st.b0
            if fill >= MIN_WINDOW_FILL * W and a >= 0 and b <= st.buf.shape[0]:
                # the noise is estimated where no committed pulse is large:
                # a bank template's misfit on a pulse is not noise, and in a
                # train that never pauses the estimate is kept as it was
                # (counting misfit as noise would raise the gate, miss
                # pulses, leave more misfit: a spiral)
                res = st.buf[a:b] - st.model[a:b]
                quiet = np.ones(b - a, bool)
                prev = self._noise_model()
                if prev is not None:
                    quiet = np.abs(st.model[a:b, -1]) < QUIET * prev.sigma_sum
                if quiet.sum() >= QUIET_FILL * W:
                    st.busy = 0
                else:
                    # no pause for STUCK_WINDOWS windows is no touch (a stuck
                    # hair ringing, or hum the bank fits): the noise is then
                    # the stream itself, which raises the gate over it
                    st.busy += 1
                    if st.busy >= STUCK_WINDOWS:
                        st.stuck += 1
                        quiet[:] = True
                        res = st.buf[a:b]  # the data: its "pulses" are what is to be doubted
                        st.history.clear()  # at once, not after a median's worth of windows
                if quiet.sum() >= QUIET_FILL * W:
                    st.history.append(_window_estimate(res, quiet, L))
                    self._noise = None
                if self._mains_share(st.buf[a:b, -1]) > HUM_SHARE:
                    st.hum += 1
            st.win_next = w + 1
        for k in [k for k in st.win_fill if k < st.win_next]:
            del st.win_fill[k]

    def _mains_share(self, s: np.ndarray) -> float:
        """The share of a window's power (the sum channel) at 50 or 60 Hz and their
        3rd harmonics: mains hum the band-pass let through (its 50 Hz edge is -3 dB)."""
        basis = self._mains_basis
        if basis is None or basis.shape[1] != s.size:
            t = np.arange(s.size) / self.config.rate
            fs = [f for f in (50.0, 60.0, 150.0, 180.0) if f < self.config.rate / 2]
            basis = np.array([g(2 * np.pi * f * t) for f in fs for g in (np.cos, np.sin)])
            self._mains_basis = basis
        x = s - s.mean()
        total = float(x @ x)
        if not total > 0:
            return 0.0
        c = basis @ x
        return float(2.0 * (c @ c) / (s.size * total))

    # --------------------------------------------------------------- main
    def step(self, index: int, block: np.ndarray) -> list[SpikeEvent]:
        st = self.state
        x = np.asarray(block, dtype=np.float64)
        C = st.channels
        if x.ndim != 2 or x.shape[1] != C:
            raise InputError(f"spike detector: block must be (samples, {C}), got shape {x.shape}")
        index = int(index)
        if st.next_index is not None and index < st.next_index:
            raise InputError(
                f"spike detector: block starts at sample {index}, before the end of the "
                f"previous block ({st.next_index}); indices must increase")
        if x.shape[0] == 0:
            return []
        if not np.abs(x).max() <= SANE_LIMIT:
            good = np.abs(x) <= SANE_LIMIT
            st.non_finite += int((~good).sum())
            x = np.where(good, x, 0.0)
        s = x[:, 0].copy()
        for k in range(1, C):
            s += x[:, k]
        self._append(index, x, s)
        out: list[SpikeEvent] = []
        self._run(st.next_index, out)
        return out

    def flush(self) -> list[SpikeEvent]:
        """End of stream: the hops still waiting for their lookahead run on what there is."""
        out: list[SpikeEvent] = []
        st = self.state
        if st.next_index is not None and st.buf is not None:
            self._run(st.next_index + self.config.lookahead + self.config.hop, out, data_end=st.next_index)
        return out

    def _run(self, avail: int, out: list[SpikeEvent], data_end: int | None = None) -> None:
        """Process every hop whose lookahead is in hand (``avail``: one past the last sample)."""
        st, cfg = self.state, self.config
        H, A = cfg.hop, cfg.lookahead
        end = avail if data_end is None else data_end
        while (st.next_hop + 1) * H + A <= avail and st.next_hop * H < end:
            h = st.next_hop
            self._hop(h * H, min(h * H + H, end), min(h * H + H + A, end), out)
            st.next_hop = h + 1
            self._finish_windows(st.next_hop * H - cfg.pre)
        self._trim()

    # ---------------------------------------------------------------- hop
    def _hop(self, hs: int, he: int, hi: int, out: list[SpikeEvent]) -> None:
        st, cfg, bank = self.state, self.config, self.bank
        noise = self._noise_model()
        if noise is None:
            return  # warm-up: the noise is not known yet
        C = st.channels
        b0 = st.b0
        c0, c1 = hs - b0, hi - b0
        if c1 <= c0:
            return
        # A pulse this hop can commit (its anchor in [hs, he)) is found from a
        # residual maximum within its lobes' reach of its anchor: with none
        # there, nothing can be committed (what the lookahead holds is the
        # next hop's), so the hop is skipped, exactly.
        c2 = min(c1, he - b0 + bank.reach + 3)
        seg = st.buf[c0:c2, C] - st.model[c0:c2, C]
        gate = max(cfg.gate * noise.sigma_sum, cfg.floor)
        if not (seg.size and np.abs(seg).max() > gate):
            return  # (the usual quiet hop: one max)
        r0 = max(0, c0 - bank.pre)
        R = st.buf[r0:c1] - st.model[r0:c1]  # residual over the window, (n, C + 1)
        lo = b0 + r0  # absolute index of R's first row
        pulses = self._decompose(R, lo, c0 - r0, gate, noise, self._pulses, self._allowed)
        if self._pulses is None and len(pulses) > 1:
            # The pad's shape is not known yet and the whole bank found more
            # than one pulse (one alone is what it is): each family on its
            # own, and the one whose pulses explain the four channels best for
            # their number (a pulse must pay for itself: FAMILY_PENALTY
            # threshold^2 per channel; a DoG is nearly two Gaussians of
            # opposite sign), scored over the hop and its pulses' fit only:
            # the lookahead's end holds pulses cut short, left for the next hop.
            best, pulses = math.inf, []
            nw = bank.widths
            rows = slice(c0 - r0, min(R.shape[0], he - lo + cfg.fit_post))
            for f in range(len(FAMILIES)):
                use = np.zeros(bank.size, bool)
                use[f * nw: (f + 1) * nw] = True
                cand = self._decompose(R, lo, c0 - r0, gate, noise, use, use)
                cost = FAMILY_PENALTY * C * cfg.threshold ** 2 * sum(p.t < he + cfg.fit_post for p in cand)
                for k in range(C):
                    r = (R[:, k] - self._model_sum(R.shape[0], lo, cand, k))[rows]
                    cost += float(r @ r) / max(noise.sigma_ch[k], _TINY) ** 2
                if cost < best:
                    best, pulses = cost, cand
        if not pulses:
            return
        self._commit(R, lo, pulses, noise, hs, he, out)

    def _decompose(self, R: np.ndarray, lo: int, cstart: int, gate: float, noise: TrainNoise,
                   pulses_use: np.ndarray | None, all_use: np.ndarray | None) -> list[_Pulse]:
        """Pursuit with the pulse templates, joint fit, one more pursuit (the
        slow components too) on what the fit leaves, and the final fit."""
        pulses = self._fitted(R, lo, self._pursue(R, lo, cstart, gate, [], pulses_use), noise)
        if not pulses:
            return []
        A, coef = self._fit_of(R, lo, pulses)
        C = self.state.channels
        if not np.abs(R[cstart:, C] - A[cstart:] @ coef[:, C]).max() > gate:
            return pulses  # the fit leaves nothing a pursuit would start from
        more = self._pursue(R, lo, cstart, gate, pulses, all_use)
        if len(more) > len(pulses):
            pulses = self._fitted(R, lo, more, noise)
        return pulses

    def _fitted(self, R: np.ndarray, lo: int, pulses: list[_Pulse], noise: TrainNoise) -> list[_Pulse]:
        """Fit jointly, drop who fails the threshold, refit (a few rounds): the survivors."""
        for _ in range(3):
            if not pulses:
                break
            _, keep = self._fit(R, lo, pulses, noise)
            if keep.all():
                break
            pulses = [p for p, k in zip(pulses, keep) if k]
        return pulses

    def _place(self, n: int, t: int, rows: np.ndarray) -> tuple[int, int, np.ndarray]:
        """Where template rows (k, pre + post) with peak at window row ``t`` land in ``[0, n)``."""
        a = t - self.bank.pre
        u0, u1 = max(0, a), min(n, a + rows.shape[-1])
        return u0, u1, rows[..., u0 - a: u1 - a]

    def _model_sum(self, n: int, lo: int, pulses: list[_Pulse], col: int) -> np.ndarray:
        out = np.zeros(n)
        bank = self.bank
        for p in pulses:
            if p.coef is None:
                continue
            u0, u1, r = self._place(n, p.t - lo, bank.hdd[p.m])
            if u1 > u0:
                out[u0:u1] += p.coef[:, col] @ r
        return out

    def _pursue(self, R: np.ndarray, lo: int, cstart: int, gate: float, fixed: list[_Pulse],
                use: np.ndarray | None) -> list[_Pulse]:
        """Greedy matching pursuit on the residual sum with the templates ``use``
        (None: all); ``fixed`` pulses (fitted) are kept."""
        cfg, bank = self.config, self.bank
        C = self.state.channels
        n = R.shape[0]
        pulses = list(fixed)
        r = R[:, C] - self._model_sum(n, lo, pulses, C)
        # the model's size (committed pulses and these), for the guard
        b = lo - self.state.b0
        size = np.abs(self.state.model[b: b + n, C]) + np.abs(R[:, C] - r)
        blocked = np.zeros(n, bool)
        blocked[:cstart] = True
        reach = bank.reach
        tries = 0
        while len(pulses) < cfg.max_pulses and tries < 4 * cfg.max_pulses:
            tries += 1
            a = np.abs(r)
            a[blocked] = 0.0
            p = int(a.argmax())
            v = a[p]
            if not v > gate:
                break
            lo_p, hi_p = max(0, p - 2), min(n, p + 3)
            # the guard looks a pulse's reach around: a template's misfit sits
            # anywhere on its lobes, not only where the model is large
            g0, g1 = max(0, p - reach), min(n, p + reach + 1)
            if v < cfg.guard * size[g0:g1].max():
                blocked[lo_p:hi_p] = True  # a bank template's misfit on a larger pulse, not a pulse
                continue
            m, t, amp = self._match(r, p, use, [q.t - lo for q in pulses])
            if m < 0 or not abs(amp) > 0:
                blocked[lo_p:hi_p] = True
                continue
            u0, u1, row = self._place(n, t, bank.h[m])
            r[u0:u1] -= amp * row
            size[u0:u1] += np.abs(amp * row)
            blocked[lo_p:hi_p] = True
            pulses.append(_Pulse(lo + t, m))
        if len(pulses) >= cfg.max_pulses:
            self.state.overflow += 1
        return pulses

    def _match(self, r: np.ndarray, p: int, use: np.ndarray | None, taken=()) -> tuple[int, int, float]:
        """The template and anchor row that explain most of ``r`` near its maximum at ``p``.

        Only templates with a lobe on the maximum (a wide template placed
        anywhere near would explain parts of two pulses at once), at the
        anchors that put one of their lobes there (+-2 samples), are scored,
        by the energy they remove, dot^2 / |h|^2, counting only the part of
        the template inside the window (a pulse at the window's edge)."""
        bank = self.bank
        n = r.size
        Lf = bank.pre + bank.fit
        pm, pd, ph = bank.pair_m, bank.pair_d, bank.pair_h  # every (template, anchor offset) with a lobe at the maximum
        keep = None if use is None else use[pm]
        if taken:  # no second pulse on a pulse's own anchor (a degenerate fit)
            t_all = p - pd
            keep = np.ones(pm.size, bool) if keep is None else keep
            for tq in taken:
                keep &= np.abs(t_all - tq) > MIN_SEP
        if keep is not None:
            pm, pd, ph = pm[keep], pd[keep], ph[keep]
        if pm.size == 0:
            return -1, 0, 0.0
        reach = bank.reach + 2
        s0 = p - reach - bank.pre  # the first row of the farthest-back anchor's window
        span = 2 * reach + Lf
        pad_lo, pad_hi = max(0, -s0), max(0, s0 + span - n)
        seg = r[max(0, s0): min(n, s0 + span)]
        if pad_lo or pad_hi:
            seg = np.concatenate([np.zeros(pad_lo), seg, np.zeros(pad_hi)])
        V = np.lib.stride_tricks.sliding_window_view(seg, Lf)  # row j: anchor p - reach + j
        jj = reach - pd
        dots = np.einsum("kl,kl->k", ph, V[jj])
        starts = p - pd - bank.pre
        a = np.clip(-starts, 0, Lf)
        b = np.clip(n - starts, 0, Lf)
        cs = bank.h2cum
        norms = cs[pm, b] - cs[pm, a]
        # a template mostly outside the window fits anything there: such a
        # pulse is left for the next hop, which sees all of it
        score = np.where(norms > EDGE_IN * cs[pm, -1], dots * dots / np.maximum(norms, _TINY), -1.0)
        k = int(score.argmax())
        if not score[k] > 0:
            return -1, 0, 0.0
        w = V[jj[k]]
        self._explained = float(score[k] / max(float(w @ w), _TINY))  # for a vote
        return int(pm[k]), int(p - pd[k]), float(dots[k] / norms[k])

    def _design(self, n: int, lo: int, pulses: list[_Pulse]) -> np.ndarray:
        """The pulses' three columns each (template, d/dt, d/dwidth, whole responses) over ``n`` rows."""
        bank = self.bank
        A = np.zeros((n, 3 * len(pulses)))
        for j, p in enumerate(pulses):
            u0, u1, r = self._place(n, p.t - lo, bank.hdd[p.m])
            if u1 > u0:
                A[u0:u1, 3 * j: 3 * j + 3] = r.T
        return A

    def _fit_of(self, R: np.ndarray, lo: int, pulses: list[_Pulse]) -> tuple[np.ndarray, np.ndarray]:
        """(design, coefficients) of ``pulses``' joint fit: the last fit's if it was theirs."""
        key, A, coef = self._last_fit
        # by identity of the objects held (an id() of a freed pulse can come back)
        if len(key) == len(pulses) and all(a is b for a, b in zip(key, pulses)):
            return A, coef
        A = self._design(R.shape[0], lo, pulses)
        return A, np.vstack([p.coef for p in pulses])

    def _fit(self, R: np.ndarray, lo: int, pulses: list[_Pulse], noise: TrainNoise) -> tuple[np.ndarray, np.ndarray]:
        """Joint least squares of all pulses on every column; who passes the threshold."""
        cfg = self.config
        n = R.shape[0]
        C = self.state.channels
        A = self._design(n, lo, pulses)
        # the rows a fit may use: up to fit_post after the last pulse's peak
        last = max(p.t for p in pulses) - lo + cfg.fit_post + 1
        rows = slice(0, min(n, last))
        Ar, Rr = A[rows], R[rows]
        G = Ar.T @ Ar
        d = np.diag(G).copy()
        reg = np.zeros_like(d)
        reg[1::3] = AUX_RIDGE * d[1::3]
        reg[2::3] = AUX_RIDGE * d[2::3]
        reg += 1e-12 * max(1.0, float(d.max()))
        G[np.diag_indices_from(G)] += reg
        try:
            Ginv = np.linalg.inv(G)
        except np.linalg.LinAlgError:
            Ginv = np.linalg.pinv(G)
        coef = Ginv @ (Ar.T @ Rr)  # (3J, C + 1)
        self._last_fit = (list(pulses), A, coef)
        gains = noise.gains(self.bank)
        keep = np.ones(len(pulses), bool)
        for j, p in enumerate(pulses):
            p.coef = coef[3 * j: 3 * j + 3]
            hh = float(d[3 * j])
            infl = max(1.0, float(Ginv[3 * j, 3 * j]) * hh) if hh > 0 else 1.0
            p.infl = infl
            sig = max(noise.sigma_sum, _TINY) * gains[p.m] * math.sqrt(infl)
            p.sig = sig
            a = float(p.coef[0, C])
            if not (math.isfinite(a) and abs(a) > cfg.threshold * sig):
                keep[j] = False
        # a small pulse on a large one's template (their columns alike) is
        # that template's misfit, not a pulse: under guard of it, it goes
        J = len(pulses)
        if J > 1:
            amp = np.abs(coef[0::3, C])
            dd = np.sqrt(np.maximum(d[0::3], _TINY))
            rho = np.abs(G[0::3, 0::3] - np.diag(reg[0::3])) / np.outer(dd, dd)
            np.fill_diagonal(rho, 0.0)
            is_pulse = np.array([self._is_pulse(p) for p in pulses])
            big = np.where((rho > OVERLAP_MIN) & is_pulse[None, :], amp[None, :], 0.0).max(axis=1)
            keep &= ~(amp < cfg.guard * big)
        return coef, keep

    def _commit(self, R: np.ndarray, lo: int, pulses: list[_Pulse], noise: TrainNoise, hs: int, he: int,
                out: list[SpikeEvent]) -> None:
        st, bank = self.state, self.bank
        C = st.channels
        full, coef = self._fit_of(R, lo, pulses)
        resid = R - full @ coef
        gains = noise.gains(bank)
        for j, p in sorted(enumerate(pulses), key=lambda jp: jp[1].t):
            if not (hs <= p.t < he):
                continue
            if self._is_pulse(p):
                self._vote(p, full[:, 3 * j: 3 * j + 3] @ p.coef[:, C], resid[:, C])
            # its whole response leaves the data for every later hop
            rows = bank.hdd[p.m]
            a = p.t - bank.pre - st.b0
            mcol = p.coef.T @ rows  # (C + 1, pre + post)
            u0 = max(0, a)
            u1 = min(st.model.shape[0], a + rows.shape[1])
            st.model[u0:u1] += mcol[:, u0 - a: u1 - a].T
            if self._is_pulse(p):  # asked again: its own vote may have just settled the pad's shape
                self._emit(p, resid, lo, noise, gains, out)

    def _is_pulse(self, p: _Pulse) -> bool:
        """A pad's pulse (emitted), not a slow component (see :meth:`_shape_set`)."""
        return self._pulses is None or bool(self._pulses[p.m])

    # ------------------------------------------------------------- shape
    def _vote(self, p: _Pulse, own: np.ndarray, resid: np.ndarray) -> None:
        """A strong pulse that its neighbours do not overlap votes for the bank template fitting it best.

        ``own``: its fitted response on the sum over the window, ``resid``
        the sum's residual. "Not overlapped": its amplitude's variance in the
        joint fit is hardly inflated by its neighbours' columns, so a dense
        train of short pulses votes too, and a train of wide overlapping ones
        does not. The vote is a match against the whole bank, so it follows a
        pad whose pulses change."""
        st = self.state
        if not (p.infl < VOTE_INFL and abs(float(p.coef[0, -1])) > VOTE_SNR * p.sig):
            return
        st.vote_tick += 1
        if len(st.votes) == st.votes.maxlen and st.vote_tick % VOTE_EVERY:
            return  # a full ballot box takes a sample of the pulses: the cost of a match each
        m, _, _ = self._match(resid + own, int(np.abs(own).argmax()), None)
        if m < 0 or self._explained < VOTE_FIT:
            return  # no one template explains it: two pulses, or a pulse and debris
        st.votes.append(m)
        self._allowed, self._pulses = self._shape_set()

    def _shape_set(self) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(templates the pursuit may use, those of them that are the pad's pulses); None: all.

        The pulses: the voted family at the voted widths +- a margin. Every
        template much wider than those (any family) stays in the pursuit as a
        slow component, fitted and subtracted but never emitted: a finger's
        approach and departure leave humps 5-20 ms wide after the band-pass,
        which pulses alone would explain as a row of small false ones."""
        st, bank = self.state, self.bank
        if len(st.votes) < VOTES_MIN:
            return None, None
        nw = bank.widths
        votes = np.asarray(st.votes)
        fam = votes // nw
        counts = np.bincount(fam, minlength=len(FAMILIES))
        f = int(counts.argmax())
        if counts[f] < VOTE_SHARE * votes.size:
            return None, None  # no family stands out (a pad whose pulses vary): the whole bank
        w = np.sort(votes[fam == f] % nw)
        med = int(w[w.size // 2])
        lo_w = max(0, min(int(w[w.size // 10]) - 1, med - WIDTH_MARGIN))
        hi_w = min(nw - 1, max(int(w[(9 * w.size) // 10]) + 1, med + WIDTH_MARGIN))
        pulses = np.zeros(bank.size, bool)
        pulses[f * nw + lo_w: f * nw + hi_w + 1] = True
        slow = (np.arange(bank.size) % nw) >= hi_w + SLOW_STEPS
        return pulses | slow, pulses

    def _emit(self, p: _Pulse, resid: np.ndarray, lo: int, noise: TrainNoise, gains: np.ndarray,
              out: list[SpikeEvent]) -> None:
        st, cfg, bank = self.state, self.config, self.bank
        C = st.channels
        at_peak = bank.hdd[p.m, :, bank.pre + bank.peak[p.m]]  # h (+-1), dt, dw at the peak
        a = p.coef[0] * at_peak[0]  # amplitudes at the peak, per column
        fit = [float(v) for v in a[:C]]
        s_amp = float(a[C])
        g = gains[p.m] * math.sqrt(p.infl)
        fit_noise = [max(v, _TINY) * g for v in noise.sigma_ch]
        sign = 1.0 if s_amp > 0 else -1.0
        k = cfg.min_channel_snr
        if not all(v * sign > 0 and abs(v) > k * fn for v, fn in zip(fit, fit_noise)):
            st.rejected += 1
            return
        # the channels against one shape split over them (one contact): the
        # residual plus each channel's own derivative terms, minus its share
        # of the sum's derivative terms
        t = p.t - lo
        n = resid.shape[0]
        u0, u1 = max(0, t - bank.pre), min(n, t + cfg.fit_post + 1)
        rows = bank.hdd[p.m, 1:, u0 - (t - bank.pre): u1 - (t - bank.pre)]
        f = a[:C] / s_amp if s_amp != 0 else np.zeros(C)
        aux = p.coef[1:, :C] - np.outer(p.coef[1:, C], f)  # (2, C)
        # rank-1: channel k is f_k times the sum, so its residual is compared
        # with f_k times the sum's (a bank template's own misfit cancels)
        rc = resid[u0:u1, :C] - np.outer(resid[u0:u1, C], f) + rows.T @ aux
        sk = np.asarray(noise.sigma_ch)
        var = sk * sk * (1.0 - 2.0 * f) + (f * noise.sigma_sum) ** 2
        sc = np.sqrt(np.maximum(var, (0.1 * sk) ** 2 + _TINY))
        dof = max(1, (u1 - u0) * C)
        misfit = float(((rc / sc) ** 2).sum() / dof)
        peak_row = min(max(t + int(bank.peak[p.m]), 0), n - 1)
        peak = tuple(float(v) for v in (resid[peak_row, :C] + at_peak @ p.coef[:, :C]))
        if not (all(map(math.isfinite, fit)) and math.isfinite(misfit)):
            st.rejected += 1
            return
        out.append(SpikeEvent(
            index=int(p.t + bank.peak[p.m]), amplitudes=peak, snr=min(abs(s_amp) / max(noise.sigma_sum, _TINY), 1e300),
            noise=noise.sigma_sum, channel_noise=noise.sigma_ch, fit=tuple(fit), fit_noise=tuple(fit_noise),
            pulse_snr=_snr(fit, fit_noise), misfit=min(misfit, 1e300)))
        st.emitted += 1
