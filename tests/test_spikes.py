"""Spike detector: coincidence, refractory merging, noise estimate, split invariance, hot-swap, demo P/R."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pydantic
import pytest
from hypothesis import given, settings, strategies as st

from pulse_match import filter_lag, match, step_in_pieces
from bioai2d.dsp.spikes import DetectorConfig, SpikeDetector
from bioai2d.errors import ConfigError, InputError
from bioai2d.messages import SampleBlock, Spike
from bioai2d.sensor.demo_recording import generate, ricker
from bioai2d.stage import StageContext
from bioai2d_plugins.bandpass import Bandpass
from bioai2d_plugins.spikes import SpikeDetector as SpikeStage

RATE = 10000.0
SHARES = np.array([0.3, 0.2, 0.3, 0.2])
# small windows so that short test signals exercise many window boundaries
CFG = DetectorConfig(threshold=6.0, refractory=20, window=128, history=3, min_channel_snr=3.0, floor=1e-4)


def _pulse_train(n: int, peaks, amps, seed: int = 0, noise: float = 1e-3, shares=SHARES) -> np.ndarray:
    rng = np.random.default_rng(seed)
    x = rng.normal(0, noise, (n, 4))
    offs = np.arange(-30, 31)
    shape = ricker(offs / RATE, 0.4e-3)
    for p, a in zip(peaks, amps):
        rows = p + offs
        ok = (rows >= 0) & (rows < n)
        x[rows[ok]] += a * shape[ok, None] * np.asarray(shares)[None, :]
    return x


def _events(det: SpikeDetector, x: np.ndarray, sizes, start: int = 0):
    out, i = [], 0
    for s in list(sizes) + [len(x)]:
        if i >= len(x):
            break
        out += det.step(start + i, x[i : i + s])
        i += s
    return out + det.flush()


def _key(events):
    return [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in events]


@functools.lru_cache(maxsize=1)
def _train():
    rng = np.random.default_rng(7)
    # pulses at least 61 samples apart: their above-threshold runs (~+-14 samples)
    # stay more than the refractory time (20 samples) apart
    # (about 30 per 1000 samples - as dense as 40 pulses/s of a few ms each)
    peaks = np.sort(rng.choice(np.arange(200, 5900, 61), 28, replace=False))
    amps = rng.uniform(0.05, 0.3, peaks.size) * rng.choice([-1, 1], peaks.size)
    return peaks, amps, _pulse_train(6000, peaks, amps, seed=8)


def test_finds_pulses_at_their_peaks_with_channel_amplitudes():
    peaks, amps, x = _train()
    ev = _events(SpikeDetector(CFG), x, [len(x)])
    got = np.array([e.index for e in ev])
    assert np.array_equal(got, peaks[peaks >= CFG.window])  # window 0 is the noise warm-up
    for e in ev:
        a = np.array(e.amplitudes)
        assert np.array_equal(a, x[e.index])  # the channel values at the peak
        s = a.sum()
        assert np.all(np.sign(a) == np.sign(s))
        assert e.snr == pytest.approx(abs(s) / e.noise)
        # sum of 4 channels of 1 mV is 2 mV; a MAD estimate over windows that
        # contain pulses is inflated somewhat (here ~25 % of samples are pulse)
        assert 1.6e-3 < e.noise < 3.2e-3
        assert np.all((0.8e-3 < np.array(e.channel_noise)) & (np.array(e.channel_noise) < 1.6e-3))
        # each channel carries its share of the pulse, up to the 1 mV channel noise
        assert np.all(np.abs(a - SHARES * s) < 5e-3)


def test_noise_estimate_is_robust_and_tracks_level():
    n = 4000
    x = _pulse_train(n, [], [], seed=1, noise=1e-3)
    x[2000:] *= 10  # the noise rises tenfold
    det = SpikeDetector(CFG)
    det.step(0, x)
    sig_sum = det._noise()[0]
    assert sig_sum == pytest.approx(2e-2, rel=0.3)
    # pulses a third of the time barely move a MAD estimate
    peaks = np.arange(100, 4000, 150)
    y = _pulse_train(n, peaks, np.full(peaks.size, 0.5), seed=2)
    det2 = SpikeDetector(CFG)
    det2.step(0, y)
    assert det2._noise()[0] == pytest.approx(2e-3, rel=0.5)


def test_rejects_pulses_not_coincident_on_all_channels():
    n = 1500
    peaks = [300, 600, 900, 1200]
    x = _pulse_train(n, peaks[:1], [0.2], seed=3)
    x += _pulse_train(n, peaks[1:2], [0.2], seed=4, noise=0, shares=[0.5, 0.5, 0.0, 0.0])  # two channels only
    x += _pulse_train(n, peaks[2:3], [0.2], seed=5, noise=0, shares=[0.6, 0.3, 0.3, -0.2])  # mixed sign
    x += _pulse_train(n, peaks[3:], [-0.2], seed=6, noise=0)
    det = SpikeDetector(CFG)
    ev = _events(det, x, [n])
    assert [e.index for e in ev] == [300, 1200]
    assert det.state.rejected == 2


def test_refractory_merges_close_runs_into_the_larger_peak():
    n = 2000
    x = _pulse_train(n, [500, 512, 900, 960], [0.1, 0.3, 0.3, 0.1], seed=9)
    ev = _events(SpikeDetector(CFG), x, [n])
    # 500/512 are within 20 samples (one pulse, peak at the bigger); 900/960 are not
    assert [e.index for e in ev] == [512, 900, 960]


def test_floor_is_an_absolute_minimum():
    peaks, amps, x = _train()
    loud = DetectorConfig(**{**CFG.__dict__, "floor": 10.0})
    assert _events(SpikeDetector(loud), x, [len(x)]) == []


def test_warm_up_detects_nothing_before_the_first_window():
    x = _pulse_train(400, [20, 100, 300], [0.3, 0.3, 0.3], seed=10)
    ev = _events(SpikeDetector(CFG), x, [len(x)])
    assert [e.index for e in ev] == [300]


@settings(max_examples=100, deadline=None)
@given(
    sizes=st.lists(st.integers(min_value=1, max_value=6000), min_size=1, max_size=80),
    start=st.sampled_from([0, 5, 127, 128, 1000]),
)
def test_identical_events_for_any_split(sizes, start):
    _, _, x = _train()
    ref = _key(_events(SpikeDetector(CFG), x, [len(x)], start))
    assert len(ref) > 20
    assert _key(_events(SpikeDetector(CFG), x, sizes, start)) == ref


def test_one_sample_blocks_identical():
    _, _, x = _train()
    ref = _key(_events(SpikeDetector(CFG), x, [len(x)]))
    assert _key(_events(SpikeDetector(CFG), x, [1] * len(x))) == ref


@settings(max_examples=60, deadline=None)
@given(
    gaps=st.lists(st.tuples(st.integers(1, 1500), st.integers(0, 400)), min_size=1, max_size=8),
    cuts=st.lists(st.integers(1, 800), min_size=1, max_size=40),
)
def test_identical_events_with_serial_gaps_for_any_split(gaps, cuts):
    """Missing samples (an index jump) are handled the same whatever the blocks."""
    _, _, x = _train()
    # chunks of the signal at increasing indices with jumps between them
    chunks, i, idx = [], 0, 0
    for length, jump in gaps:
        if i >= len(x):
            break
        chunks.append((idx, x[i : i + length]))
        idx += min(length, len(x) - i) + jump
        i += length
    ref_det, det = SpikeDetector(CFG), SpikeDetector(CFG)
    ref, got = [], []
    c = itertools.cycle(cuts)
    for start, chunk in chunks:
        ref += ref_det.step(start, chunk)
        got += step_in_pieces(det, start, chunk, c)
    assert _key(ref + ref_det.flush()) == _key(got + det.flush())


def test_gaps_in_the_index_are_handled():
    _, _, x = _train()
    det = SpikeDetector(CFG)
    ev = det.step(0, x[:1000]) + det.step(1500, x[1000:]) + det.flush()
    assert all(np.isfinite(e.snr) for e in ev)
    with pytest.raises(InputError):
        det.step(10, x[:5])  # going back in time


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e300])
def test_bad_samples_are_zeroed_and_counted(bad):
    peaks, amps, x = _train()
    x = x.copy()
    x[500:700] = bad
    x[1000, 2] = bad
    det = SpikeDetector(CFG)
    ev = _events(det, x, [333] * 20)
    assert det.state.non_finite == 801
    for e in ev:
        assert np.all(np.isfinite(e.amplitudes)) and np.isfinite(e.snr) and np.isfinite(e.noise)


def test_silence_and_huge_values_give_finite_events():
    x = np.zeros((500, 4))
    x[300] = [1e5, 1e5, 1e5, 1e5]  # a blip in digital silence: zero noise estimate
    det = SpikeDetector(CFG)
    ev = _events(det, x, [100] * 5)
    assert [e.index for e in ev] == [300]
    assert np.isfinite(ev[0].snr) and ev[0].snr > 0
    assert np.isfinite(ev[0].noise)


def test_config_errors_name_the_field():
    for kw, field in [
        (dict(threshold=0), "threshold"),
        (dict(refractory=0), "refractory"),
        (dict(window=2), "window"),
        (dict(history=0), "history"),
        (dict(min_channel_snr=-1), "min_channel_snr"),
        (dict(floor=float("nan")), "floor"),
    ]:
        with pytest.raises(ConfigError, match=field):
            DetectorConfig(**kw)
    P = SpikeStage.Params
    for kw, field in [
        (dict(threshold=-1), "threshold"),
        (dict(refractory_ms=0), "refractory_ms"),
        (dict(noise_window_ms=float("inf")), "noise_window_ms"),
        (dict(min_channel_snr=-0.5), "min_channel_snr"),
        (dict(floor=-1), "floor"),
        (dict(treshold=5), "treshold"),
    ]:
        with pytest.raises(pydantic.ValidationError) as ei:
            P(**kw)
        assert field in {str(loc) for e in ei.value.errors() for loc in e["loc"]}


def _stage(**kw) -> SpikeStage:
    return SpikeStage(SpikeStage.Params(**kw), StageContext(node="spikes"))


STAGE_KW = dict(threshold=6.0, refractory_ms=2.0, noise_window_ms=12.8, noise_windows=3, floor=1e-4)


def _stage_run(stage, x, sizes, start=0):
    out, i = [], 0
    for s in list(sizes) + [len(x)]:
        if i >= len(x):
            break
        out += [m for _, m in stage.process("samples", SampleBlock(index=start + i, rate=RATE, data=x[i : i + s]))]
        i += s
    return out + [m for _, m in stage.flush()]


@settings(max_examples=50, deadline=None)
@given(sizes=st.lists(st.integers(min_value=1, max_value=6000), min_size=1, max_size=60))
def test_stage_split_invariant_and_messages(sizes):
    _, _, x = _train()
    ref = _stage_run(_stage(**STAGE_KW), x, [len(x)])
    assert len(ref) > 20 and all(isinstance(m, Spike) and m.rate == RATE for m in ref)
    assert _stage_run(_stage(**STAGE_KW), x, sizes) == ref


def test_stage_needs_four_channels():
    with pytest.raises(InputError):
        list(_stage().process("samples", SampleBlock(index=0, rate=RATE, data=np.zeros((10, 3)))))


@pytest.mark.parametrize("cut", [400, 512, 1301, 5999])  # 512 is inside a merged pulse
def test_hot_swap_mid_stream_identical(cut):
    _, _, x = _train()
    x = x.copy()
    x[505:520] += x[505:520]  # make sure some pulse straddles a cut
    ref = _stage_run(_stage(**STAGE_KW), x, [len(x)])
    a = _stage(**STAGE_KW)
    first = [m for _, m in a.process("samples", SampleBlock(index=0, rate=RATE, data=x[:cut]))]
    snap = a.state()
    a.process("samples", SampleBlock(index=cut, rate=RATE, data=x[cut:]))  # the old one runs on: no effect
    b = _stage(**STAGE_KW)
    b.restore(snap)
    rest = _stage_run(b, x[cut:], [len(x)], start=cut)
    assert first + rest == ref


# ------------------------------------------------------------------ demo
@functools.lru_cache(maxsize=1)
def _demo_events():
    rec = generate()
    bp = Bandpass(Bandpass.Params(), StageContext(node="filter"))
    det = _stage()
    spikes = []
    for i in range(0, rec.samples.shape[0], 1000):  # 0.1 s blocks
        blk = SampleBlock(index=i, rate=rec.rate, data=rec.samples[i : i + 1000])
        for _, f in bp.process("samples", blk):
            spikes += [m for _, m in det.process("samples", f)]
    spikes += [m for _, m in det.flush()]
    return rec, spikes




def test_detector_finds_the_demo_recordings_pulses():
    rec, spikes = _demo_events()
    lag = filter_lag(rec)
    assert 0 <= lag <= 20  # the causal bandpass delays the peak by ~1 ms
    got = np.array([s.index for s in spikes])
    tol = int(round(1.5e-3 * rec.rate))  # +-1.5 ms around the delayed true peak
    pairs, recall, precision = match(rec.truth_index + lag, got, tol)
    print(f"demo: {rec.truth_t.size} true pulses, {got.size} spikes, recall {recall:.4f}, "
          f"precision {precision:.4f} (lag {lag / rec.rate * 1e3:.1f} ms, tol {tol / rec.rate * 1e3:.1f} ms)")
    assert recall >= 0.98
    assert precision >= 0.98
    # nothing at all outside the touches
    quiet = np.ones(rec.samples.shape[0], bool)
    for seg in rec.segments:
        quiet[int(seg.t_start * rec.rate) : int(seg.t_end * rec.rate) + 200] = False
    assert not quiet[got].any()


# ------------------------------------------- a straightforward reference

def _reference_events(x: np.ndarray, cfg: DetectorConfig):
    """The module docstring's algorithm, written plainly over the whole array
    (no blocks, no carried state, no laziness, correlations by direct lag
    sums instead of FFTs): what the streaming, optimised detector must equal."""
    from scipy.linalg import toeplitz

    from bioai2d.dsp.spikes import FIT_RIDGE, MAD_SAMPLES, MAD_TO_SIGMA, SANE_LIMIT

    x = np.where(np.abs(x) <= SANE_LIMIT, x, 0.0)
    n, C = x.shape
    s = x[:, 0].copy()
    for k in range(1, C):
        s += x[:, k]
    a = np.abs(s)
    W, R, L = cfg.window, cfg.refractory, cfg.fit_length

    def upper_median(v):
        return np.sort(v, axis=0)[v.shape[0] // 2]

    def mad(v):
        return MAD_TO_SIGMA * upper_median(np.abs(v - upper_median(v)))

    def correlations(xw, m):
        cnt = np.array([np.sum(m[: xw.shape[0] - l] * m[l:]) for l in range(L)])
        xm = xw * m[:, None]
        num = np.array([np.sum(xm[: xw.shape[0] - l] * xm[l:], axis=0) for l in range(L)])
        acov = num / np.maximum(cnt, 1.0)[:, None]
        ok = acov[0] > 0
        rho = (acov[:, ok] / acov[0][ok]).mean(axis=1)
        cov = (xm.T @ xm) / max(cnt[0], 1.0)
        d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
        return rho, np.clip(cov / np.outer(d, d), -1, 1)

    hist, noise_of_window = [], {}
    above = np.zeros(n, bool)
    for w in range((n + W - 1) // W):
        lo, hi = w * W, min(n, (w + 1) * W)
        h = hist[-cfg.history:]
        if h:
            noise_of_window[w] = (float(np.median([e[0] for e in h])), np.median([e[1] for e in h], axis=0),
                                  np.median([e[2] for e in h], axis=0), np.median([e[3] for e in h], axis=0))
            above[lo:hi] = a[lo:hi] > max(cfg.threshold * noise_of_window[w][0], cfg.floor)
        if hi - lo < W:
            break  # the last, unfinished window is never estimated
        idx = np.arange(hi)
        last = np.maximum.accumulate(np.where(above[:hi], idx, -1))[lo:hi]
        quiet = ~((last >= 0) & (np.arange(lo, hi) - last <= R))
        full = np.column_stack([x[lo:hi], s[lo:hi]])
        use = quiet if quiet.sum() >= 0.5 * W else np.ones(W, bool)
        buf = full[use]
        sig = mad(buf[:: max(1, buf.shape[0] // MAD_SAMPLES)])
        rho, corr = correlations(x[lo:hi], use.astype(float))
        hist.append((float(sig[-1]), sig[:-1], rho, corr))

    out = []
    ab = np.flatnonzero(above)
    for run in np.split(ab, np.flatnonzero(np.diff(ab) > R) + 1) if ab.size else []:
        p = int(run[np.argmax(a[run])])
        sig_sum, sig_ch, rho, corr = noise_of_window[p // W]
        sign = 1.0 if s[p] > 0 else -1.0
        if not all(v * sign > 0 and abs(v) > cfg.min_channel_snr * max(g, 1e-15) for v, g in zip(x[p], sig_ch)):
            continue
        w = np.zeros((L, C))
        j0 = p - cfg.fit_pre
        w[max(0, -j0): min(L, n - j0)] = x[max(0, j0): min(n, j0 + L)]
        Lw = min(L, n - j0)
        w = w[:Lw]
        sw = w.sum(axis=1)
        T = toeplitz(rho[:Lw])
        lam, V = np.linalg.eigh(T)
        if lam.min() < 1e-9:  # not positive definite (a median of estimates need not be): clip
            T = (V * np.maximum(lam, 1e-9)) @ V.T
        M = np.linalg.inv(T + FIT_RIDGE * np.eye(Lw))
        b = np.trace(M @ T)
        Cov = corr * np.outer(sig_ch, sig_ch)
        sp = sw[cfg.fit_pre]
        num, den = w.T @ M @ sw - b * Cov.sum(axis=1), sw @ M @ sw - b * Cov.sum()
        if not den > 0.25 * (sw @ M @ sw):
            num, den = w.T @ M @ sw, sw @ M @ sw
        fit = sp * num / den
        pv = sw / sp
        q = M @ pv
        fit_noise = np.asarray(sig_ch) * np.sqrt(q @ T @ q) / abs(pv @ q)
        resid = w - np.outer(pv, fit)
        misfit = sum(resid[:, k] @ M @ resid[:, k] / sig_ch[k] ** 2 for k in range(C)) / (b * C)
        out.append((p, tuple(x[p]), a[p] / sig_sum, sig_sum, tuple(sig_ch), fit, fit_noise,
                    abs(fit.sum()) / np.sqrt(np.mean(fit_noise ** 2)), misfit))
    return out


@pytest.mark.parametrize("block", [1000, 37, 4096])
def test_events_equal_a_plain_reference_implementation(block):
    # The shipped classifier model and the locator calibrations were made with
    # this detector's output: the optimised streaming code must not change it.
    # Detection (indices, peak values, snr, noise) must be bit-identical; the
    # matched-filter numbers equal to float round-off (the reference sums lags
    # directly where the detector uses FFTs).
    rec = generate(duration=6.0, seed=3)
    y = _bandpassed(rec)
    cfg = DetectorConfig.from_ms(rec.rate, floor=2e-5)
    got = _events(SpikeDetector(cfg, 4), y, itertools.repeat(block, len(y) // block + 1))
    ref = _reference_events(y, cfg)
    assert len(ref) > 50
    assert [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in got] == \
        [(r[0], r[1], r[2], r[3], r[4]) for r in ref]
    for e, r in zip(got, ref):
        # (measured: ~1e-14 for the amplitudes, their noise and the pulse SNR;
        # ~3e-13 for the misfit, a small residual of pulses at SNR ~1000)
        np.testing.assert_allclose(e.fit, r[5], rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(e.fit_noise, r[6], rtol=1e-12, atol=1e-18)
        np.testing.assert_allclose(e.pulse_snr, r[7], rtol=1e-12)
        np.testing.assert_allclose(e.misfit, r[8], rtol=1e-10)


def _bandpassed(rec):
    from bioai2d.dsp.bandpass import BandpassFilter

    return BandpassFilter(rec.rate).process(rec.samples)


def test_gating_changes_nothing_but_skips_the_quiet_correlations():
    from bioai2d.dsp.spikes import _WindowCorr

    rec = generate(duration=6.0, seed=4, start=2.5)  # 2.5 s quiet, then touches
    y = _bandpassed(rec)
    cfg = DetectorConfig.from_ms(rec.rate, floor=2e-5)
    gated, ungated = SpikeDetector(cfg, 4, gate=True), SpikeDetector(cfg, 4, gate=False)
    sizes = list(itertools.repeat(500, 40))
    quiet = int(2.0 * rec.rate)
    # while quiet, the gated detector has estimated no window's correlations
    assert _events(gated, y[:quiet], sizes) == []
    pending = [e[2] for e in gated.state.history]
    assert pending and all(isinstance(c, _WindowCorr) and c._value is None for c in pending)
    g2 = SpikeDetector(cfg, 4, gate=True)
    ev_g = _events(g2, y, sizes * 3)
    ev_u = _events(ungated, y, sizes * 3)
    assert len(ev_g) > 20
    assert [tuple(vars(e).values()) for e in ev_g] == [tuple(vars(e).values()) for e in ev_u]
    assert all(c._value is not None for c in (e[2] for e in ungated.state.history))


# ------------------------------------- the optimised paths (issue 9)

@functools.lru_cache(maxsize=1)
def _touched():
    """A simulated touched session, bandpassed as the touchpad scene does, its
    events in one block, and the plain reference's events."""
    rec = generate(duration=4.0, seed=5)
    y = _bandpassed(rec)
    cfg = DetectorConfig.from_ms(rec.rate, floor=2e-5)
    one = _events(SpikeDetector(cfg, 4), y, [len(y)])
    return y, cfg, one, _reference_events(y, cfg)


def test_touched_session_matches_the_reference_in_one_block():
    _, _, one, ref = _touched()
    assert len(ref) > 30
    assert [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in one] == [r[:5] for r in ref]
    for e, r in zip(one, ref):
        np.testing.assert_allclose(np.r_[e.fit, e.fit_noise, e.pulse_snr], np.r_[r[5], r[6], r[7]], rtol=1e-12)
        np.testing.assert_allclose(e.misfit, r[8], rtol=1e-10)


@settings(max_examples=40, deadline=None)
@given(sizes=st.lists(st.integers(min_value=1, max_value=3000), min_size=1, max_size=60),
       gaps=st.lists(st.tuples(st.integers(0, 40000), st.integers(1, 600)), max_size=2))
def test_touched_events_bit_identical_for_any_split_fit_included(sizes, gaps):
    """Every field of every event - the fit, its noise, the pulse SNR and the
    misfit too - is the same float for any block split, with or without
    serial gaps (the reference above fixes their values)."""
    y, cfg, one, _ = _touched()
    # serial gaps: cut out [at, at + length) and jump the index over it
    keep = np.ones(len(y), bool)
    for at, length in gaps:
        keep[at : at + length] = False
    idx = np.flatnonzero(keep)
    pieces = np.split(idx, np.flatnonzero(np.diff(idx) > 1) + 1)
    ref_det, det = SpikeDetector(cfg, 4), SpikeDetector(cfg, 4)
    want, got = [], []
    c = itertools.cycle(sizes)
    for piece in pieces:
        start = int(piece[0])
        chunk = y[piece]
        want += ref_det.step(start, chunk)
        got += step_in_pieces(det, start, chunk, c)
    want += ref_det.flush()
    got += det.flush()
    if not gaps:
        assert want == one
    assert len(got) > 30 and all(len(e.fit) == 4 for e in got)
    assert got == want


def test_touched_one_sample_blocks_bit_identical():
    y, cfg, _, _ = _touched()
    n = 12000  # (1.2 s: three noise windows of warm-up and history, then pulses)
    ref = _events(SpikeDetector(cfg, 4), y[:n], [n])
    assert len(ref) > 5
    assert _events(SpikeDetector(cfg, 4), y[:n], [1] * n) == ref


def test_fit_false_finds_the_same_pulses_and_gate_false_the_same_events():
    y, cfg, one, _ = _touched()
    sizes = [733] * (len(y) // 733 + 1)
    nofit = _events(SpikeDetector(cfg, 4, fit=False), y, sizes)
    assert [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in nofit] == \
        [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in one]
    assert all(e.fit == () and e.fit_noise == () and e.pulse_snr == 0.0 and e.misfit == 0.0 for e in nofit)
    assert _events(SpikeDetector(cfg, 4, gate=False), y, sizes) == one


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 400), L=st.integers(1, 60),
       cuts=st.lists(st.tuples(st.integers(0, 399), st.integers(1, 120)), max_size=8))
def test_pair_counts_are_the_masks_lag_products(n, L, cuts):
    """The masked correlation's pair counts from the quiet runs equal
    sum_t m_t m_t+l of the 0/1 mask, holes shorter than the lags included."""
    from bioai2d.dsp.spikes import _pair_counts

    m = np.ones(n)
    for a, length in cuts:
        m[a : a + length] = 0.0
    # the mask's zeros as sorted, disjoint [r0, r1) intervals
    z = np.flatnonzero(m == 0)
    runs = np.split(z, np.flatnonzero(np.diff(z) > 1) + 1) if z.size else []
    masked = [[int(r[0]), int(r[-1]) + 1] for r in runs]
    want = np.array([np.dot(m[: n - l], m[l:]) if l < n else 0.0 for l in range(L)])
    assert np.array_equal(_pair_counts(masked, n, L), want)


def test_window_correlations_are_the_masked_estimator():
    """rho and corr of a window equal the docstring's masked estimator, computed plainly."""
    from bioai2d.dsp.spikes import _correlations

    rng = np.random.default_rng(11)
    n, C, L = 700, 4, 46
    x = rng.normal(0, 1, (n, C)) @ np.array([[1, .2, 0, 0], [0, 1, .3, 0], [0, 0, 1, .1], [.2, 0, 0, 1]])
    x = np.cumsum(x, axis=0) * 0.1 + x  # some correlation in time
    for masked in (None, [[0, 60], [200, 251], [300, 320], [650, 700]]):
        m = np.ones(n)
        for r0, r1 in masked or []:
            m[r0:r1] = 0.0
        xm = x * m[:, None]
        cnt = np.array([np.dot(m[: n - l], m[l:]) for l in range(L)])
        acov = np.array([np.sum(xm[: n - l] * xm[l:], axis=0) for l in range(L)]) / cnt[:, None]
        rho = (acov / acov[0]).mean(axis=1)
        cov = xm.T @ xm / cnt[0]
        d = np.sqrt(np.diag(cov))
        got_rho, got_corr = _correlations(x, masked, L)
        np.testing.assert_allclose(got_rho, rho, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(got_corr, cov / np.outer(d, d), rtol=1e-12, atol=1e-15)
