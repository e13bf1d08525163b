"""The classifier's pure kernels: decimation, CWT, episodes, features (no model, no torch)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bioai2d.classify.cwt import MorletBank, reference_cwt
from bioai2d.classify.decimate import Decimator, decimation_factor, design
from bioai2d.classify.episodes import (
    EpisodeConfig,
    EpisodeEnd,
    EpisodeSegmenter,
    Window,
)
from bioai2d.classify.features import VARIANTS, FeatureConfig, Featurizer
from bioai2d.classify.labels import (
    JOINT,
    ContextAccumulator,
    VerdictAccumulator,
    combine,
    in_context,
    marginals,
)
from bioai2d.errors import ConfigError

RATE = 10000.0


def tone(f, n, rate=RATE, amp=1e-3, phase=0.3):
    return amp * np.sin(2 * np.pi * f * np.arange(n) / rate + phase)


# ----------------------------------------------------------------- decimation


def test_decimation_factor_keeps_the_band():
    assert decimation_factor(10000.0) == 5
    assert decimation_factor(2000.0) == 1
    assert decimation_factor(48000.0) == 24


@pytest.mark.parametrize("f", [50.0, 120.0, 300.0, 450.0, 600.0])
def test_decimation_passes_the_band_untouched(f):
    dec = Decimator(RATE, 5)
    x = tone(f, 20000)
    j0, y = dec.step(0, x)
    assert j0 == 0
    # sample j is the input at index 5 j (the FIR's delay is compensated): compare away from the start
    ref = x[::5][: y.size]
    core = slice(200, y.size - 200)
    assert np.max(np.abs(y[core] - ref[core])) < 1e-3 * 1e-3  # < 0.1 % of the amplitude


@pytest.mark.parametrize("f", [1400.0, 1700.0, 2500.0, 3600.0])
def test_decimation_stops_what_would_alias_into_the_band(f):
    # at 2 kHz these fold onto 600, 300, 500, 400 Hz: they must be gone (> 60 dB down)
    _, y = Decimator(RATE, 5).step(0, tone(f, 20000))
    assert np.max(np.abs(y[200:-200])) < 1e-3 * 1e-3


def test_design_is_linear_phase():
    h = design(RATE, 5)
    assert h.size % 2 == 1 and np.allclose(h, h[::-1])


@given(st.lists(st.integers(1, 3000), min_size=1, max_size=12))
@settings(max_examples=25, deadline=None)
def test_decimator_is_block_split_independent(cuts):
    x = np.random.default_rng(1).normal(size=12000)
    _, whole = Decimator(RATE, 5).step(0, x)
    d = Decimator(RATE, 5)
    parts, pos = [], 0
    for c in cuts + [len(x)]:
        c = min(c, len(x) - pos)
        if c <= 0:
            break
        j0, y = d.step(pos, x[pos:pos + c])
        assert j0 == sum(p.size for p in parts)
        parts.append(y)
        pos += c
    if pos < len(x):
        parts.append(d.step(pos, x[pos:])[1])
    np.testing.assert_allclose(np.concatenate(parts), whole, rtol=1e-12, atol=1e-15)


def test_cwt_after_decimation_equals_cwt_at_full_rate():
    """Decimating before the transform loses nothing: the 50-600 Hz scalogram is the same."""
    rng = np.random.default_rng(2)
    n = 10000
    t = np.arange(n) / RATE
    x = rng.normal(0, 1e-5, n)
    for t0, f in zip(rng.uniform(0.1, 0.9, 6), rng.uniform(60, 550, 6)):
        x += 2e-3 * np.exp(-0.5 * ((t - t0) / 1e-3) ** 2) * np.sin(2 * np.pi * f * (t - t0))
    _, y = Decimator(RATE, 5).step(0, np.concatenate([x, np.zeros(200)]))
    full = MorletBank(n, RATE).image(x)
    dec = MorletBank(n // 5, RATE / 5).image(y[: n // 5])
    assert np.linalg.norm(dec - full) / np.linalg.norm(full) < 0.01


# ----------------------------------------------------------------------- CWT


def test_cwt_shape_and_sinusoid_amplitude():
    b = MorletBank(2000, 2000.0, scales=32, cols=64)
    assert b.image(np.zeros(2000)).shape == (32, 64)
    for row in (0, 10, 31):
        f = b.freqs[row]
        n_per = 2000 / f
        # a whole number of periods in the window (it is transformed as one period)
        f = round(2000 / n_per) * 1.0
        im = b.image(tone(f, 2000, rate=2000.0, amp=2e-3))
        assert im[row].mean() == pytest.approx(2e-3, rel=0.05)
        assert im.mean(axis=1).argmax() == pytest.approx(row, abs=1)


def test_cwt_bank_matches_full_resolution_reference():
    rng = np.random.default_rng(3)
    n, fs = 2000, 2000.0
    t = np.arange(n) / fs
    x = rng.normal(0, 1e-5, n)
    for t0 in rng.uniform(0.05, 0.95, 8):
        x += rng.uniform(1e-4, 3e-3) * np.exp(-0.5 * ((t - t0) / 8e-4) ** 2) * np.sin(2 * np.pi * rng.uniform(80, 500) * t)
    b = MorletBank(n, fs)
    ref = reference_cwt(x, fs, b.freqs, b.cycles, b.cols)
    assert np.linalg.norm(b.image(x) - ref) / np.linalg.norm(ref) < 0.08


@pytest.mark.parametrize("cols", [64, 16, 40])
def test_cwt_bank_is_the_documented_per_scale_computation(cols):
    """The bank's fast path (gains pre-scaled, column maxima by halving) gives, to 1e-12, the
    transform the shipped model was trained on, written out one scale at a time: the rfft's
    band around f_c times the Gaussian, an L-point inverse FFT rescaled by L / n, |.|, and
    the maximum over each column's L / cols points."""
    rng = np.random.default_rng(11)
    n, fs = 2000, 2000.0
    x = rng.normal(0, 1e-4, n)
    x[700:720] += 3e-3 * np.hanning(20)
    b = MorletBank(n, fs, cols=cols)
    X = np.fft.rfft(x)
    df, nb = fs / n, n // 2 + 1
    sigma = b.freqs / b.cycles
    ref = np.empty((b.freqs.size, cols))
    for r, fc in enumerate(b.freqs):
        L = cols
        while L < np.ceil(b.oversample * 8 * sigma[r] / df) and L < n:
            L *= 2
        k = int(round(fc / df)) - L // 2 + np.arange(L)
        g = 2.0 * np.exp(-0.5 * ((k * df - fc) / sigma[r]) ** 2) * ((k >= 0) & (k < nb))
        env = np.fft.ifft(X[np.clip(k, 0, nb - 1)] * g) * (L / n)
        ref[r] = np.abs(env).reshape(cols, L // cols).max(axis=-1)
    got = b.image(x)
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=0)
    assert {g.L // cols for g in b.groups} & {2, 4, 8, 16}  # the halving path ran


def test_cwt_refuses_a_band_above_nyquist():
    with pytest.raises(ConfigError, match="Nyquist"):
        MorletBank(2000, 1000.0, fmax=600.0)


# ------------------------------------------------------------------ episodes


def burst(starts, rate=RATE, per_s=20, dur=0.6, rng=None):
    rng = rng or np.random.default_rng(0)
    out = []
    for s in starts:
        k = int(per_s * dur)
        out.extend(sorted(int((s + u) * rate) for u in rng.uniform(0, dur, k)))
    return sorted(set(out))


def run_segmenter(n, spikes, touches, cuts, cfg=EpisodeConfig(), lag_deliver=0.1):
    """Feed samples in blocks; deliver each spike/touch once the samples passed it by up to
    ``lag_deliver`` s (the spike detector's delay), always within the configured lag."""
    rng = np.random.default_rng(4)
    x = rng.normal(0, 1e-5, (n, 4))
    for s in spikes:
        x[s:s + 20] += 1e-3 * np.hanning(20)[:, None]
    seg = EpisodeSegmenter(cfg, RATE)
    out = []
    pending = sorted([(s + int(rng.uniform(0, lag_deliver) * RATE), 0, s, 0.0) for s in spikes]
                     + [(i + int(rng.uniform(0, lag_deliver) * RATE), 1, i, f) for i, f in touches])
    bounds = sorted(set([0, *cuts, n]))
    for a, b in zip(bounds[:-1], bounds[1:]):
        out += seg.samples(a, x[a:b])
        while pending and pending[0][0] < b:
            _, kind, i, f = pending.pop(0)
            out += seg.spike(i) if kind == 0 else seg.touch(i, f)
    for _, kind, i, f in pending:
        out += seg.spike(i) if kind == 0 else seg.touch(i, f)
    out += seg.flush()
    return out, seg


def key(items):
    return [(type(w).__name__, w.episode, getattr(w, "k", None), getattr(w, "start", None),
             tuple(getattr(w, "spikes", ())), tuple(map(tuple, getattr(w, "touches", np.zeros((0, 2)))))) for w in items]


def test_episodes_split_at_the_quiet_gap():
    spikes = burst([0.5, 1.3, 4.0, 9.0])  # 0.5-1.1 and 1.3-1.9 are one episode (gap < 1 s); 4.0 and 9.0 alone
    out, seg = run_segmenter(120000, spikes, [], [7000, 50000])
    ends = [w for w in out if isinstance(w, EpisodeEnd)]
    wins = [w for w in out if isinstance(w, Window)]
    assert len(ends) == 3
    assert [e.episode for e in ends] == sorted({w.episode for w in wins})
    for e in ends:
        mine = [w for w in wins if w.episode == e.episode]
        assert e.windows == len(mine)
        # every spike of the episode is in some window; windows are hop apart, 1 s long
        assert all(w.end - w.start == 10000 and (w.start - e.episode) % 5000 == 0 for w in mine)
    covered = set(np.concatenate([w.spikes for w in wins]).tolist())
    assert covered == set(spikes)
    assert all(w.signal.shape == (2000,) for w in wins)
    assert seg.state.late == 0


def test_window_holds_the_decimated_sum_at_its_indices():
    spikes = [30000]
    out, _ = run_segmenter(60000, spikes, [(30000, 0.5)], [])
    w = next(w for w in out if isinstance(w, Window))
    j = (30000 + 10 - w.start) // w.factor  # the hanning bump's centre
    assert abs(w.signal[j]) > 3e-3  # the sum of four 1 mV channels
    assert w.touches.tolist() == [[30000.0, 0.5]]


@given(st.lists(st.integers(1, 30000), min_size=0, max_size=10), st.floats(0.0, 0.2))
@settings(max_examples=20, deadline=None)
def test_episodes_are_block_split_and_arrival_independent(cuts, lag):
    spikes = burst([0.3, 2.0, 2.9, 6.5], rng=np.random.default_rng(5))
    touches = [(s, 0.01 * (k % 7 + 1)) for k, s in enumerate(spikes[::3])]
    ref, _ = run_segmenter(90000, spikes, touches, [], lag_deliver=0.0)
    got, seg = run_segmenter(90000, spikes, touches, sorted(set(cuts)), lag_deliver=lag)
    assert key(got) == key(ref)
    for a, b in zip(got, ref):
        if isinstance(a, Window):
            np.testing.assert_allclose(a.signal, b.signal, rtol=1e-9, atol=1e-15)
    assert seg.state.late == 0


def test_a_late_spike_is_counted_and_still_used():
    cfg = EpisodeConfig(lag_s=0.05)
    out, seg = run_segmenter(60000, [20000, 20100], [], list(range(0, 60000, 500)), cfg=cfg, lag_deliver=0.2)
    assert seg.state.late >= 1
    assert {s for w in out if isinstance(w, Window) for s in w.spikes} == {20000, 20100}


def test_episode_config_is_checked():
    with pytest.raises(ConfigError, match="hop_s"):
        EpisodeConfig(hop_s=2.0)
    with pytest.raises(ConfigError, match="gap_s"):
        EpisodeConfig(gap_s=0)


# ------------------------------------------------------------------ features


def a_window(n_spikes=5, forces=(0.01, 0.02)):
    rng = np.random.default_rng(6)
    sig = rng.normal(0, 1e-5, 2000)
    spikes = np.sort(rng.integers(0, 10000, n_spikes))
    for s in spikes:
        sig[s // 5:s // 5 + 4] += 2e-3
    touches = np.array([[s, forces[k % len(forces)]] for k, s in enumerate(spikes)]).reshape(-1, 2)
    return Window(episode=0, k=0, start=0, end=10000, rate=RATE, factor=5, signal=sig, spikes=spikes, touches=touches)


@pytest.mark.parametrize("variant", VARIANTS)
def test_image_variants_share_one_shape_and_differ_in_their_strips(variant):
    fc = FeatureConfig(variant=variant)
    fz = Featurizer(fc, 2000, 2000.0, 1.0)
    x = fz(a_window())
    assert x.shape == (1, 40, 64) == fc.input_shape(2000) and x.dtype == np.float32
    freq, force, cwt = x[0, :4], x[0, 4:8], x[0, 8:]
    assert (freq.max() > 0) == ("freq" in variant)
    assert (force.max() > 0) == ("force" in variant)
    assert cwt.max() > 0.3 and np.isfinite(x).all()


def test_frequency_strip_grows_with_the_spike_rate_and_force_strip_sits_in_its_column():
    fz = Featurizer(FeatureConfig(), 2000, 2000.0, 1.0)
    few, many = fz(a_window(3)), fz(a_window(30))
    assert many[0, 0, 0] > few[0, 0, 0] > 0
    w = Window(0, 0, 0, 10000, RATE, 5, np.zeros(2000), np.array([5000]), np.array([[5000.0, 0.05]]))
    strip = fz(w)[0, 4]
    assert strip.argmax() == 32 and (strip > 0).sum() == 1


def test_timing_strips_paint_the_pause_before_the_episode_and_the_time_into_it():
    fc = FeatureConfig(timing=True)
    fz = Featurizer(fc, 2000, 2000.0, 1.0)
    assert fc.input_shape(2000) == (1, 48, 64)
    base = a_window()

    def at(start, episode, prev_last):
        w = Window(episode=episode, k=0, start=start, end=start + 10000, rate=RATE, factor=5, signal=base.signal,
                   spikes=base.spikes + start, touches=base.touches + [start, 0.0], prev_last=prev_last)
        x = fz(w)
        return x[0, 8:12], x[0, 12:16], x[0, 16:]

    p1, i1, c1 = at(50000, 50000, 40000)  # 1 s after the previous episode, its first window
    p2, i2, c2 = at(65000, 50000, 20000)  # 3 s after, 1.5 s into the episode
    p0, _, _ = at(50000, 50000, -1)  # no episode before: the cap
    assert np.ptp(p1) == 0 and p1[0, 0] == pytest.approx(np.log10(2.0)) and i1.max() == 0
    assert p2[0, 0] == pytest.approx(np.log10(4.0)) and i2[0, 0] == pytest.approx(np.log10(2.5) / 1.5)
    assert p0[0, 0] == pytest.approx(np.log10(11.0))
    assert np.array_equal(c1, c2)  # the scalogram does not depend on the timing
    # without the option the image and its first strips are what they were
    plain = Featurizer(FeatureConfig(), 2000, 2000.0, 1.0)(base)
    assert plain.shape == (1, 40, 64) and np.array_equal(plain[0, 8:], fz(base)[0, 16:])


def test_waveform_features():
    fc = FeatureConfig(kind="waveform")
    x = Featurizer(fc, 2000, 2000.0, 1.0)(a_window())
    assert x.shape == (2, 2000) == fc.input_shape(2000)
    assert np.abs(x[0]).max() > 0.3 and np.isfinite(x).all()


def test_feature_config_round_trip_and_checks():
    fc = FeatureConfig(variant="cwt_force", scales=16, cols=32)
    assert FeatureConfig.from_dict(fc.to_dict()) == fc
    with pytest.raises(ConfigError, match="variant"):
        FeatureConfig(variant="nope")
    with pytest.raises(ConfigError, match="unknown"):
        FeatureConfig.from_dict({"bogus": 1})


# -------------------------------------------------------------------- labels


def test_marginals_and_accumulator():
    p = np.zeros(24)
    p[JOINT.index("stroke/positive")] = 0.6
    p[JOINT.index("stroke/negative")] = 0.3
    p[JOINT.index("pat/positive")] = 0.1
    g, e = marginals(p)
    assert g.argmax() == 2 and g[2] == pytest.approx(0.9) and e[0] == pytest.approx(0.7)
    acc = VerdictAccumulator()
    q = np.full(24, 0.5 / 23)
    q[JOINT.index("pat/positive")] = 0.5
    acc.add(p)
    out = acc.add(q)
    assert out.sum() == pytest.approx(1.0)
    # two windows: pat/positive is the label both give substantial weight to
    assert out.argmax() == JOINT.index("pat/positive")


def verdict(label, p=0.5):
    """Joint probabilities leaning to ``label``."""
    q = np.full(24, (1 - p) / 23)
    q[JOINT.index(label)] = p
    return q


def test_context_with_no_history_is_the_episode_verdict():
    rng = np.random.default_rng(3)
    P = rng.dirichlet(np.ones(24), size=9)
    episode = np.repeat([100, 9000, 30000], 3)
    start = episode + np.tile([0, 5000, 10000], 3)
    out, n = in_context(episode, start, start + 10000, P, context=0, gap=50000)
    for j in range(3):
        for k in range(3):
            i = 3 * j + k
            assert np.allclose(out[i], combine(P[3 * j:i + 1])) and n[i] == k + 1


def test_context_carries_evidence_of_the_same_gesture_and_drops_it_at_a_change():
    R = 10000
    acc = ContextAccumulator(24, 8, context=10 * R, gap=5 * R)
    # three slaps, 2 s apart, one window each: the evidence adds up
    for j, lab in enumerate(["slap/negative", "slap/neutral", "slap/negative"]):
        p, n = acc.add(episode=j * 2 * R, start=j * 2 * R, end=j * 2 * R + R, joint=verdict(lab))
        assert n == j + 1
    assert p.argmax() == JOINT.index("slap/negative")
    # the same gesture 12 s later: all but the evidence of the last 10 s is forgotten
    p, n = acc.add(episode=15 * R, start=15 * R - 1, end=16 * R - 1, joint=verdict("slap/positive"))
    # (the gap since the last window, 10 s, also exceeds 5 s: afresh)
    assert n == 1 and p.argmax() == JOINT.index("slap/positive")
    p, n = acc.add(episode=19 * R, start=19 * R, end=20 * R, joint=verdict("slap/positive"))
    assert n == 2
    # another gesture: a new interaction
    p, n = acc.add(episode=22 * R, start=22 * R, end=23 * R, joint=verdict("stroke/neutral"))
    assert n == 1 and p.argmax() == JOINT.index("stroke/neutral")
    # a hand-over keeps the context
    twin = ContextAccumulator(24, 8, context=10 * R, gap=5 * R)
    twin.restore(acc.state())
    a = acc.add(episode=22 * R, start=23 * R, end=24 * R, joint=verdict("stroke/positive", 0.3))
    b = twin.add(episode=22 * R, start=23 * R, end=24 * R, joint=verdict("stroke/positive", 0.3))
    assert np.array_equal(a[0], b[0]) and a[1] == b[1] == 2


def test_context_limits_old_evidence_but_keeps_the_whole_current_episode():
    R = 10000
    acc = ContextAccumulator(24, 8, context=3 * R, gap=5 * R)
    for k in range(8):  # one 4.5 s stroke episode: all its windows count
        p, n = acc.add(episode=0, start=k * R // 2, end=k * R // 2 + R, joint=verdict("stroke/positive"))
    assert n == 8
    counts = []
    for k in range(4):  # the next stroke episode: only the first's windows of the last 3 s remain
        p, n = acc.add(episode=6 * R, start=6 * R + k * R // 2, end=7 * R + k * R // 2, joint=verdict("stroke/negative"))
        counts.append(n)
    # the first episode's windows end at 1.0 .. 4.5 s: at 7.0 s those ending >= 4.0 s remain (2),
    # at 7.5 s one, then none
    assert counts == [3, 3, 3, 4] and p.argmax() == JOINT.index("stroke/negative")


# ----------------------------------------------------------------- front end


def _filtered_demo(seconds):
    from bioai2d.dsp.bandpass import BandpassFilter
    from bioai2d.sensor.demo_recording import generate

    rec = generate(duration=seconds, seed=3)
    return BandpassFilter(rec.rate).process(rec.samples), rec.rate


def _front_end(rate, detector=None):
    from bioai2d.classify.frontend import EpisodeFrontEnd
    from bioai2d.dsp.ratio import RatioMap
    from bioai2d.sensor.film import film_for_profile
    from bioai2d.sensor.profile import default_profile

    settings_ = {"floor": 2e-05, "refractory_ms": 5.0, "threshold": 5.0}  # the shipped model's
    fe = EpisodeFrontEnd(rate, EpisodeConfig(), settings_, RatioMap.from_film(film_for_profile(default_profile())))
    if detector is not None:
        fe.detector = detector(fe.detector.config)
    return fe


def test_front_end_detector_skips_the_fit_and_finds_the_same_pulses_and_windows(monkeypatch):
    """The front end's detector runs with ``fit=False``: the same spikes (index, peak
    amplitudes, snr, noise) as the full detector, hence the same windows, and no noise
    correlation or fit matrix is ever computed."""
    import bioai2d.dsp.spikes as spikes_mod

    x, rate = _filtered_demo(6.0)
    blocks = [(i, x[i:i + 730]) for i in range(0, x.shape[0], 730)]
    full = _front_end(rate, detector=lambda cfg: spikes_mod.SpikeDetector(cfg, channels=4))
    ref_spikes, ref_items = [], []
    for i, b in blocks:
        ev = full.detector.step(i, b)
        ref_spikes += ev
        ref_items += full._feed(ev) + full.segmenter.samples(i, b)
    ref_items += full.flush()
    assert ref_spikes and all(len(e.fit) == 4 for e in ref_spikes)  # the full detector did fit

    def boom(*a, **k):
        raise AssertionError("the front end computed a fit's noise matrices")

    monkeypatch.setattr(spikes_mod.NoiseModel, "matrices", boom)
    monkeypatch.setattr(spikes_mod._WindowCorr, "get", boom)
    fe = _front_end(rate)
    got_spikes, got_items = [], []
    for i, b in blocks:
        ev = fe.detector.step(i, b)
        got_spikes += ev
        got_items += fe._feed(ev) + fe.segmenter.samples(i, b)
    got_items += fe.flush()
    assert [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in got_spikes] == \
        [(e.index, e.amplitudes, e.snr, e.noise, e.channel_noise) for e in ref_spikes]
    assert fe.touches == full.touches > 0
    assert key(got_items) == key(ref_items) and any(isinstance(w, Window) for w in got_items)
    for a, b in zip(got_items, ref_items):
        if isinstance(a, Window):
            assert np.array_equal(a.signal, b.signal) and np.array_equal(a.touches, b.touches)
