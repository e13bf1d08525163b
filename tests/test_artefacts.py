"""Noise and artefacts: each knob does what it says, measured on the rendered samples."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from scipy.ndimage import uniform_filter1d

from bioai2d.config import YamlLines
from bioai2d.sensor.artefacts import Artefacts
from bioai2d.sensor.profile import SensorProfile, default_profile
from bioai2d.sensor.scenario import scenario_from_data
from bioai2d.sensor.simulator import Simulation, simulate

OFF = Artefacts.none()


def scenario(seconds=6.0, **extra):
    return scenario_from_data({"seed": 5, "region": [30, 30, 70, 70], "session": [
        {"rest": 0.2}, {"gesture": "stroke", "emotion": "positive", "duration": seconds / 2},
        {"gesture": "press", "emotion": "neutral", "duration": seconds / 2}], **extra}, file="s", lines=YamlLines())


def only(**kw):
    """Every artefact off except those given."""
    return OFF.model_copy(update={k: getattr(OFF, k).model_copy(update=v) for k, v in kw.items()})


def amplitude_at(x, rate, f):
    """Amplitude of the sinusoid at f Hz in x (exact for whole periods)."""
    t = np.arange(x.size) / rate
    return 2 * abs(np.mean(x * np.exp(-2j * np.pi * f * t)))


@pytest.mark.parametrize("snr_db", [10.0, 30.0])
def test_white_noise_at_a_set_snr(snr_db):
    prof, sc = default_profile(), scenario()
    sim = Simulation(prof, sc, artefacts=only(noise={"snr_db": snr_db}))
    n = sim.pass_length
    noise = sim.render(0, n)[0] - sim.clean(0, n)
    sigma = noise.std(axis=0)
    assert np.allclose(sigma, sigma.mean(), rtol=0.02)  # equal on every channel ...
    assert abs(np.corrcoef(noise.T)[0, 1]) < 0.02  # ... and independent
    rel = sim.session(0).pulses
    rel = rel.select(rel.phase == "release")
    ref = np.median(np.abs(rel.current)) * prof.adc.r_ex / 4  # the mean channel's peak
    assert 20 * np.log10(ref / sigma.mean()) == pytest.approx(snr_db, abs=0.2)
    # that reference is what the clean signal shows at the spikes
    clean = sim.clean(0, n)
    k = np.rint(rel.t * sim.rate).astype(int)
    assert np.median(clean[k].mean(axis=1)) == pytest.approx(ref, rel=0.1)


def test_noise_rms_and_the_profile_default():
    prof = SensorProfile(adc={"noise": 3e-5})
    for spec, want in ((only(noise={"rms": 1e-4}), 1e-4), (only(noise={"rms": None}), 3e-5)):
        sim = Simulation(prof, scenario(2.0), artefacts=spec)
        noise = sim.render(0, 20000)[0] - sim.clean(0, 20000)
        assert noise.std() == pytest.approx(want, rel=0.02)


@pytest.mark.parametrize("mains", [50, 60])
def test_mains_hum_and_its_harmonics(mains):
    prof = SensorProfile(mains=mains)
    sim = Simulation(prof, scenario(2.0), artefacts=only(hum={"amplitude": 2e-4, "harmonics": {3: 0.3, 5: 0.1}, "spread": 0.0}))
    n = int(prof.adc.rate)  # 1 s: whole periods of every harmonic
    hum = sim.render(0, n)[0] - sim.clean(0, n)
    for ch in range(4):
        a = {h: amplitude_at(hum[:, ch], prof.adc.rate, h * mains) for h in (1, 2, 3, 4, 5, 7)}
        assert a[1] == pytest.approx(2e-4, rel=1e-3)
        assert a[3] == pytest.approx(0.3 * 2e-4, rel=1e-3) and a[5] == pytest.approx(0.1 * 2e-4, rel=1e-3)
        assert a[2] < 1e-9 and a[4] < 1e-9 and a[7] < 1e-9  # only the harmonics asked for
    assert np.corrcoef(hum.T).min() > 0.99  # common mode: the same hum on every lead


def test_baseline_drift_is_slow_and_offsets_the_channels():
    prof = default_profile()
    sim = Simulation(prof, scenario(4.0), artefacts=only(drift={"amplitude": 2e-3, "cutoff": 0.2, "offset": 0.05}))
    n = sim.pass_length
    d = sim.render(0, n)[0] - sim.clean(0, n)
    assert np.all(np.abs(d.mean(axis=0)) > 0.01)  # an offset per channel, 0.3-1.5 x 50 mV
    assert np.all(np.abs(d.mean(axis=0)) < 0.08)
    # slow: the sample-to-sample change is tiny against the wander
    assert np.abs(np.diff(d, axis=0)).max() < 2e-3 * 2 * np.pi * 0.2 / prof.adc.rate * 3
    # and nothing but slow: a 0.1 s moving average leaves it (away from the ends) unchanged
    w = int(0.1 * prof.adc.rate)
    smooth = uniform_filter1d(d, w, axis=0)
    assert np.abs(smooth - d)[w:-w].max() < 0.01 * 2e-3
    assert d.std(axis=0).max() > 1e-4  # it does wander


def test_adc_quantisation_step_and_clipping_at_the_rails():
    hi = 0.001
    prof = SensorProfile(adc={"bits": 10, "range": [-0.002, hi]})  # tiny range: the pulses clip
    lsb = (hi + 0.002) / 2 ** 10
    sim = Simulation(prof, scenario(), artefacts=only(adc={"quantize": True, "clip": True}, noise={"rms": 2e-5}))
    n = sim.pass_length
    x = sim.render(0, n)[0]
    codes = (x - (-0.002)) / lsb
    assert np.allclose(codes, np.round(codes), atol=1e-6)  # every value on the ADC's grid
    steps = np.unique(np.round(np.abs(np.diff(x, axis=0)) / lsb))
    assert steps[0] == 0 and steps[1] == 1  # a one-LSB step occurs: the grid is lsb fine
    clean = sim.clean(0, n)
    assert clean.max() > hi and x.max() == pytest.approx(hi - lsb)  # saturates at the top code
    # the rounding error of in-range samples is at most half a step
    raw = Simulation(prof, scenario(), artefacts=only(noise={"rms": 2e-5})).render(0, n)[0]
    inside = (raw > -0.002 + lsb) & (raw < hi - 2 * lsb)
    assert np.abs(x - raw)[inside].max() <= lsb / 2 + 1e-12
    # clipping alone: the rails exactly; neither: values beyond them
    clip = Simulation(prof, scenario(), artefacts=only(adc={"quantize": False, "clip": True})).render(0, n)[0]
    assert clip.max() == hi and clip.min() >= -0.002
    free = Simulation(prof, scenario(), artefacts=OFF).render(0, n)[0]
    assert free.max() > hi


@pytest.mark.parametrize("fill", ["hold", "zero"])
def test_dropped_samples(fill):
    prof = default_profile()
    spec = only(drops={"rate": 5.0, "length": 20.0, "fill": fill}, drift={"offset": 0.01, "amplitude": 0.0})
    res = simulate(prof, scenario(20.0), artefacts=spec)
    spans = res.dropped
    # bursts: Poisson at 5/s over 20 s (merged when they touch), geometric lengths of mean 20
    assert abs(len(spans) - 100) < 4 * 10
    lengths = spans[:, 1] - spans[:, 0]
    assert lengths.mean() == pytest.approx(20, rel=0.25)
    clean = Simulation(prof, scenario(20.0), artefacts=spec.model_copy(update={"drops": spec.drops.model_copy(update={"rate": 0.0})}))
    ref = clean.render(0, res.samples.shape[0])[0]
    mask = np.zeros(res.samples.shape[0], bool)
    for s, e in spans:
        mask[s:e] = True
        want = ref[s - 1] if fill == "hold" else 0.0
        assert np.all(res.samples[s:e] == want)
    assert np.array_equal(res.samples[~mask], ref[~mask])  # nothing else touched
    assert [r["samples"] for r in res.drop_rows()] == lengths.tolist()


@settings(max_examples=12, deadline=None)
@given(cuts=st.lists(st.integers(1, 29999), max_size=8, unique=True))
def test_every_artefact_is_the_same_for_any_block_split(cuts):
    sim = SIM_ALL
    whole = WHOLE
    edges = [0, *sorted(cuts), 30000]
    parts = [sim.render(a, b) for a, b in zip(edges, edges[1:])]
    got = np.concatenate([p[0] for p in parts])
    assert np.array_equal(got, whole[0])
    masks = np.concatenate([p[1] if p[1] is not None else np.zeros(b - a, bool)
                            for p, a, b in zip(parts, edges, edges[1:])])
    assert np.array_equal(masks, whole[1])


SIM_ALL = Simulation(default_profile(), scenario(3.0), artefacts=Artefacts(
    noise={"snr_db": 25}, drops={"rate": 20.0, "length": 5.0, "fill": "hold"}))
WHOLE = SIM_ALL.render(0, 30000)
