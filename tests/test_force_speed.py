"""Force from the amplitude sum (position independent, 0-50 N), speed from the spike rate
(the inverted U and its two branches), and the detector's matched-filter amplitudes."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bioai2d.dsp.spikes import DetectorConfig, SpikeDetector
from bioai2d.locate.force import F_MAX, fit_curve, profile_curve
from bioai2d.locate.methods import TouchLocator
from bioai2d.locate.model import model_for_film
from bioai2d.locate.speed import RateSpeed
from bioai2d.messages import SampleBlock
from bioai2d.sensor.demo_recording import ricker
from bioai2d.sensor.film import get_film
from bioai2d.sensor.profile import default_profile
from bioai2d.stage import StageContext
from bioai2d_plugins.spikes import SpikeDetector as SpikeStage

RATE = 10000.0


# ------------------------------------------------------------------ force


def test_force_curve_is_monotone_over_0_to_50_newtons():
    c = profile_curve(default_profile())
    a = np.geomspace(1e-5, 1.0, 300)
    f = c(a)
    assert c.one(0.0) == 0.0 and np.all(np.diff(f) >= 0) and f.max() == F_MAX
    assert np.all(np.isfinite(f)) and c.one(float("inf")) == F_MAX
    for force in (0.05, 0.5, 5.0, 40.0):
        assert c.one(float(c.amplitude_of(force))) == pytest.approx(force, rel=1e-9)


def test_the_amplitude_sum_does_not_depend_on_where_the_pad_is_touched():
    """Supp. Fig. 7: the film only splits the pulse, so the same pulse anywhere has one sum,
    and the locator's amplitude (hence force) is the same up to the noise."""
    film = get_film()
    loc = TouchLocator(model_for_film(film), "ml")
    rng = np.random.default_rng(0)
    xy = rng.uniform(5, 95, (200, 2))
    a = film.split(xy[:, 0], xy[:, 1]) * 6e-3
    amp = loc.locate(a, 6e-3 / 1e5).amplitude
    assert np.ptp(amp) / np.mean(amp) < 1e-4  # (the model is bicubic, the film bilinear between nodes)
    # with noise the amplitude (ml's nuisance parameter) scatters by the noise only
    noisy = a + rng.normal(0, 6e-3 / 500, a.shape)
    amp = loc.locate(noisy, 6e-3 / 500).amplitude
    assert np.std(amp) / np.mean(amp) < 0.005  # ~1/500 relative at SNR 500
    inner = np.all(np.abs(xy - 50) < 20, axis=1)
    force = profile_curve(default_profile())(amp)
    # centre and rim read the same force (within the noise: the curve is steep there)
    assert abs(force[inner].mean() / force[~inner].mean() - 1) < 0.01


def test_a_force_calibration_recovers_the_pads_scales():
    base = profile_curve(default_profile())
    rng = np.random.default_rng(1)
    forces = rng.uniform(0.3, 30.0, 300)
    # a pad whose front end has 1.6x the gain and whose hairs are 30 % stiffer
    truth = base.scaled(1.6, 1 / 1.3)
    amps = truth.amplitude_of(forces) * np.exp(rng.normal(0, 0.2, forces.size))
    fitted, info = fit_curve(base, amps, forces)
    assert info["amp_scale"] == pytest.approx(1.6, rel=0.1)
    assert info["force_scale"] == pytest.approx(1 / 1.3, rel=0.15)
    assert info["median_abs_log_error"] < info["base_median_abs_log_error"]


# ------------------------------------------------------------------ speed


def test_rate_speed_is_an_inverted_u_with_its_optimum_where_the_seed_has_it():
    rs = RateSpeed.from_profile(default_profile())
    v_opt, r_opt = rs.optimum
    assert 30.0 <= v_opt <= 80.0  # Supp. Table 3: optimum 30-80 mm/s
    v = np.array([5.0, 15.0, v_opt, 150.0, 300.0])
    r = rs.rate(v)
    assert r[0] < r[1] < r[2] > r[3] > r[4] > 0


@settings(max_examples=60, deadline=None)
@given(v=st.floats(2.0, 280.0))
def test_each_rate_has_a_slow_and_a_fast_speed_and_the_hint_picks_one(v):
    rs = RateSpeed.from_profile(default_profile())
    rate = float(rs.rate(v))
    slow, fast = rs.branches(rate)
    assert slow <= rs.optimum[0] <= fast
    assert float(rs.rate(slow)) == pytest.approx(rate, rel=2e-2)
    assert float(rs.rate(fast)) == pytest.approx(rate, rel=2e-2)
    h = 1.2  # a track speed 20 % off is enough to choose the branch ...
    got = rs.speed(rate, hint=v * h)
    if abs(math.log(fast / slow)) > 2 * math.log(h):  # ... unless the two are that close (the top)
        assert got == pytest.approx(v, rel=0.03)


def test_without_a_hint_the_slow_branch():
    rs = RateSpeed.from_profile(default_profile())
    slow, fast = rs.branches(5.0)
    assert rs.speed(5.0) == slow < fast


# ------------------------------------------------------------------ matched filter

SHAPE = ricker(np.arange(-40, 41) / RATE, 0.5e-3)


def _train(n=30000, snr=60.0, seed=0, shares=None, overlap=None):
    """Pulses of one shape split over four channels, in band-limited noise."""
    from scipy.signal import butter, sosfilt

    rng = np.random.default_rng(seed)
    sos = butter(4, [50, 600], btype="band", fs=RATE, output="sos")
    noise = sosfilt(sos, rng.normal(0, 1.0, (n + 2000, 4)), axis=0)[2000:]
    noise /= noise.std()
    peaks = np.arange(2500, n - 200, 377)
    x = noise * 1e-3
    f = []
    for k, p in enumerate(peaks):
        share = np.asarray(shares[k % len(shares)] if shares else rng.dirichlet([40, 40, 40, 40]))
        x[p - 40:p + 41] += np.outer(SHAPE, share) * snr * 1e-3
        if overlap is not None and k % 2:
            other = np.array(overlap)
            x[p - 40 + 4:p + 41 + 4] += np.outer(SHAPE, other) * snr * 1e-3  # 0.4 ms later
        f.append(share)
    return x, peaks, np.array(f)


def _detect(x, sizes=None):
    det = SpikeDetector(DetectorConfig(threshold=6.0, refractory=40, window=1000, history=3, floor=1e-5))
    out, i = [], 0
    for s in (sizes or [len(x)]):
        out += det.step(i, x[i:i + s])
        i += s
    if i < len(x):
        out += det.step(i, x[i:])
    return out + det.flush()


def test_matched_filter_amplitudes_beat_the_peak_sample_and_know_their_noise():
    x, peaks, f = _train(snr=40.0)
    ev = _detect(x)
    assert len(ev) == len(peaks)
    fit_err, peak_err, z = [], [], []
    for e, share in zip(ev, f):
        a, p = np.array(e.fit), np.array(e.amplitudes)
        fit_err.append(a / a.sum() - share)
        peak_err.append(p / p.sum() - share)
        A = a.sum()
        z.append((a - A * share) / np.array(e.fit_noise))
        assert e.pulse_snr > 0 and e.misfit < 2.5
    fit_rms, peak_rms = np.sqrt(np.mean(np.square(fit_err))), np.sqrt(np.mean(np.square(peak_err)))
    assert fit_rms < 0.9 * peak_rms  # the whole pulse, not one sample
    # the fitted amplitudes' noise is what they say (z has the constraint's ~sqrt(3/4))
    assert 0.65 < np.std(z) < 1.15
    assert all(abs(sum(e.fit) - sum(e.amplitudes)) < 0.05 * abs(sum(e.amplitudes)) for e in ev)  # peak units


def test_misfit_flags_two_pulses_from_different_places_in_one_window():
    x, peaks, f = _train(snr=60.0, shares=[(0.4, 0.3, 0.2, 0.1)], overlap=(0.05, 0.15, 0.3, 0.5))
    ev = _detect(x)
    single = [e.misfit for k, e in enumerate(ev) if k % 2 == 0]
    double = [e.misfit for k, e in enumerate(ev) if k % 2 == 1]
    assert max(single) < 2.0 < 3.0 < min(double)


@settings(max_examples=15, deadline=None)
@given(sizes=st.lists(st.integers(1, 4000), min_size=1, max_size=30))
def test_fit_is_the_same_for_any_block_split(sizes):
    x, _, _ = _train(n=12000, seed=3)
    key = lambda ev: [(e.index, e.fit, e.fit_noise, e.pulse_snr, e.misfit) for e in ev]  # noqa: E731
    assert key(_detect(x, sizes)) == key(_detect(x))


def test_stage_amplitudes_are_the_fit_or_the_peak():
    x, _, _ = _train(n=12000, seed=4)

    def run(mode):
        st_ = SpikeStage(SpikeStage.Params(amplitudes=mode, floor=1e-5, threshold=6.0, noise_window_ms=100.0),
                         StageContext(node="spikes"))
        out = []
        for i in range(0, len(x), 1000):
            out += [m for _, m in st_.process("samples", SampleBlock(index=i, rate=RATE, data=x[i:i + 1000]))]
        return out + [m for _, m in st_.flush()]

    fit, peak = run("fit"), run("peak")
    assert [m.index for m in fit] == [m.index for m in peak] and fit
    for a, b in zip(fit, peak):
        assert a.peak == b.amplitudes == b.peak and a.amplitudes != b.amplitudes
        assert len(a.channel_noise) == 4 and all(v > 0 for v in a.channel_noise) and a.pulse_snr > 0
        ev = a.to_event()
        assert {"amplitudes", "peak", "channel_noise", "pulse_snr", "misfit"} <= set(ev)


def test_the_profiles_force_curve_reads_the_simulators_forces_within_a_factor_of_two():
    """End to end on the simulator (its truth has each pulse's force): presses and
    touches from 0.3 to 15 N. One pulse's amplitude also depends on how ready and
    how bent its hair was, so per pulse this is a factor-of-2 reading, not better."""
    from bioai2d.dsp.bandpass import BandpassFilter
    from bioai2d.locate.calsession import calibration_scenario
    from bioai2d.sensor.simulator import simulate

    prof = default_profile()
    rec = simulate(prof, calibration_scenario(100.0, 100.0, grid=3, span=4.0, seed=5))
    y = BandpassFilter(rec.rate, *prof.band, 4).process(rec.samples)
    det = SpikeDetector(DetectorConfig.from_ms(rec.rate, floor=2e-5))
    ev = det.step(0, y) + det.flush()
    curve = profile_curve(prof)
    tt = np.rint(rec.pulses.t * rec.rate).astype(int)
    ratio = []
    for e in ev:
        k = int(np.argmin(np.abs(tt - e.index)))
        if abs(tt[k] - e.index) < 20 and e.misfit < 3:
            ratio.append(curve.one(abs(sum(e.fit))) / rec.pulses.force[k])
    ratio = np.array(ratio)
    assert ratio.size >= 15
    assert np.median(np.abs(np.log(ratio))) < math.log(2.0)
    assert rec.pulses.force.max() > 3 * rec.pulses.force.min()  # (a real range of forces was read)
