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
  (first such sample on ties). The channel amplitudes are the channel values
  at that index.
* Coincidence ("valid" peak): every channel at the peak has the sign of the
  sum and exceeds ``min_channel_snr`` times that channel's noise sigma
  (estimated the same way). A pulse failing this is counted and dropped.
* A pulse is only complete once ``refractory`` samples have passed after its
  last above-threshold sample, so a pulse still open at the end of a block is
  carried in the state and emitted by a later block (or :meth:`flush`). Hence
  the events are identical - same indices, same float values - for any split.

The hot path is vectorised per block; Python loops run only over noise windows
touched by the block and over detected pulses.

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


@dataclass(frozen=True)
class SpikeEvent:
    """One valid pulse. ``amplitudes`` are the channel values at the peak (V)."""

    index: int
    amplitudes: tuple[float, ...]
    snr: float  # |sum| / sigma(sum)
    noise: float  # sigma of the sum (V) in effect at the peak
    channel_noise: tuple[float, ...] = ()  # sigma of each channel (V)


@dataclass(frozen=True)
class DetectorConfig:
    """Detector settings in samples (see the module docstring)."""

    threshold: float = 5.0
    refractory: int = 50
    window: int = 2000
    history: int = 5
    min_channel_snr: float = 3.0
    floor: float = 1e-3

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
    ) -> "DetectorConfig":
        if not (math.isfinite(rate) and rate > 0):
            raise ConfigError(f"spike detector: sample rate must be positive, got {rate!r}")
        return cls(
            threshold=float(threshold),
            refractory=max(1, int(round(refractory_ms * 1e-3 * rate))),
            window=max(8, int(round(noise_window_ms * 1e-3 * rate))),
            history=int(noise_windows),
            min_channel_snr=float(min_channel_snr),
            floor=float(floor),
        )


@dataclass
class _OpenPulse:
    last_above: int  # index of the pulse's latest above-threshold sample
    peak: int  # index of its peak so far
    peak_abs: float  # |sum| at the peak
    peak_sum: float
    peak_values: tuple[float, ...]  # channel values at the peak
    sigma_sum: float  # noise in effect at the peak
    sigma_ch: tuple[float, ...]


@dataclass
class DetectorState:
    """Everything the detector carries between blocks (deep-copy it to hand over)."""

    channels: int
    next_index: int | None = None  # index one past the last sample seen
    win_id: int | None = None  # window whose samples are being collected
    win_buf: np.ndarray | None = None  # (window, channels + 2): channels..., sum, pulse mask
    win_fill: int = 0
    last_above: int | None = None  # latest above-threshold sample index (for the noise mask)
    history: deque = field(default_factory=deque)  # of (sigma_sum, sigma_ch) tuples
    open: _OpenPulse | None = None
    non_finite: int = 0  # input values treated as 0
    rejected: int = 0  # pulses that failed the coincidence test
    emitted: int = 0

    def copy(self) -> "DetectorState":
        return copy.deepcopy(self)


def _mad_sigma(a: np.ndarray) -> np.ndarray:
    """Column-wise MAD-based sigma of ``(n, m)`` (upper median for even n: plenty robust)."""
    k = a.shape[0] // 2
    med = np.partition(a, k, axis=0)[k]
    return MAD_TO_SIGMA * np.partition(np.abs(a - med), k, axis=0)[k]


class SpikeDetector:
    """Stateful detector: ``step(index, block)`` then, at end of stream, ``flush()``."""

    def __init__(self, config: DetectorConfig, channels: int = 4, state: DetectorState | None = None):
        if channels < 1:
            raise ConfigError(f"spike detector: need at least one channel, got {channels}")
        self.config = config
        self.state = state if state is not None else DetectorState(channels=channels)
        self._noise_cache: tuple[float, tuple[float, ...]] | None = None  # derived from history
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
        if self._noise_cache is None:
            h = self.state.history
            if not h:
                return None
            sums = np.array([e[0] for e in h])
            chans = np.array([e[1] for e in h])
            self._noise_cache = (float(np.median(sums)), tuple(np.median(chans, axis=0).tolist()))
        return self._noise_cache

    def _finish_window(self) -> None:
        st = self.state
        if st.win_buf is not None and st.win_fill >= MIN_WINDOW_FILL * self.config.window:
            buf = st.win_buf[: st.win_fill]
            quiet = buf[:, -1] == 0.0
            if quiet.sum() >= MIN_WINDOW_FILL * st.win_fill:
                buf = buf[quiet]
            stride = max(1, buf.shape[0] // MAD_SAMPLES)
            s = _mad_sigma(buf[::stride, :-1])
            st.history.append((float(s[-1]), s[:-1].copy()))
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
        good = np.abs(x) <= SANE_LIMIT  # False for NaN too (and for +-inf)
        if not good.all():
            st.non_finite += int((~good).sum())
            x = np.where(good, x, 0.0)
        # explicit left-to-right sum: the same float result for a row whatever
        # the block's shape or memory layout
        s = x[:, 0].copy()
        for k in range(1, st.channels):
            s += x[:, k]

        # Thresholds and noise per sample, window segment by segment. The
        # estimate used for window w only involves windows < w, all of which
        # are finished before any sample of w is looked at.
        a = np.abs(s)
        above_mask = np.empty(n, dtype=bool)
        seg_noise: list[tuple[int, int, float, tuple[float, ...] | None]] = []
        W = cfg.window
        pos = 0
        while pos < n:
            i = index + pos
            w = i // W
            end = min(n, (w + 1) * W - index)
            if st.win_id is not None and st.win_id != w:
                self._finish_window()  # a gap skipped the end of that window
            noise = self._noise()
            m = end - pos
            if noise is None:
                above_mask[pos:end] = False  # warm-up: noise unknown, detect nothing
                seg_noise.append((pos, end, 0.0, None))
            else:
                thr = max(cfg.threshold * noise[0], cfg.floor)
                np.greater(a[pos:end], thr, out=above_mask[pos:end])
                seg_noise.append((pos, end, noise[0], noise[1]))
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
            if ab.any():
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
        above = np.flatnonzero(above_mask)
        if above.size:
            self._pulses(index, x, s, a, above, seg_noise, out)
        # a pulse whose refractory time has passed inside this block is done
        if st.open is not None and st.open.last_above + cfg.refractory <= index + n - 1:
            self._close(out)
        st.next_index = index + n
        return out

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

    @staticmethod
    def _set_peak(op, index, p, x, s, a, seg_noise, seg_starts) -> None:
        seg = seg_noise[bisect.bisect_right(seg_starts, p) - 1]
        op.peak = index + p
        op.peak_abs = float(a[p])
        op.peak_sum = float(s[p])
        op.peak_values = tuple(x[p].tolist())
        op.sigma_sum = seg[2]
        op.sigma_ch = seg[3]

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
        out.append(
            SpikeEvent(
                index=op.peak,
                amplitudes=op.peak_values,
                snr=min(op.peak_abs / sigma, 1e300),
                noise=op.sigma_sum,
                channel_noise=op.sigma_ch,
            )
        )
        st.emitted += 1

    def flush(self) -> list[SpikeEvent]:
        """End of stream: the open pulse, if any, is complete now."""
        out: list[SpikeEvent] = []
        self._close(out)
        return out
