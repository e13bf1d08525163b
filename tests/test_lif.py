"""Leaky integrate-and-fire encoding (Supp. Note 2): the neuron's law, block-split invariance, the stage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bioai2d.config import YamlLines
from bioai2d.dsp.bandpass import BandpassFilter
from bioai2d.messages import SampleBlock
from bioai2d.sensor.artefacts import Artefacts
from bioai2d.sensor.lif import LifConfig, LifState, lif_gap, lif_step
from bioai2d.sensor.profile import default_profile
from bioai2d.sensor.scenario import scenario_from_data
from bioai2d.sensor.simulator import Simulation
from bioai2d.stage import StageContext
from bioai2d_plugins.lif import Lif

RATE = 10000.0
CFG = LifConfig(rate=RATE, tau_m=5e-3, c_m=1e-12, threshold=0.5, refractory=10)


def run(cfg, current, state=None):
    state = state or LifState.rest(current.shape[1], cfg)
    return lif_step(cfg, state, current), state


@pytest.mark.parametrize("amps", [0.2e-9, 1e-9, 5e-9])
def test_a_constant_current_fires_at_the_lif_rate(amps):
    """Above rheobase (R I > theta, R = tau/C) the interval is refractory + tau ln(RI / (RI - theta))."""
    n = int(2 * RATE)
    spikes, _ = run(CFG, np.full((n, 1), amps))
    R = CFG.tau_m / CFG.c_m
    if R * amps <= CFG.threshold:
        assert spikes == []
        return
    interval = CFG.refractory / RATE + CFG.tau_m * math.log(R * amps / (R * amps - CFG.threshold))
    got = np.diff([s for s, _ in spikes]).mean() / RATE
    assert got == pytest.approx(interval, abs=1.5 / RATE)  # to the sample


def test_a_charge_burst_fires_only_above_the_charge_threshold():
    for q, want in ((0.3e-12, 0), (0.8e-12, 1), (5e-12, 2)):
        x = np.zeros((400, 1))
        x[100:130] = q / (30 / RATE)  # the charge in 3 ms, within tau
        spikes, _ = run(CFG, x)
        assert (len(spikes) >= want) and (len(spikes) > 0) == (want > 0), (q, spikes)


@settings(max_examples=25, deadline=None)
@given(cuts=st.lists(st.integers(1, 3999), max_size=10, unique=True), seed=st.integers(0, 1000))
def test_spikes_and_state_do_not_depend_on_the_block_split(cuts, seed):
    rng = np.random.default_rng(seed)
    x = np.zeros((4000, 3))
    for t in rng.integers(0, 3900, 30):
        x[t : t + 20, rng.integers(0, 3)] += rng.uniform(0, 3e-9)
    whole, s_whole = run(CFG, x)
    state = LifState.rest(3, CFG)
    got = []
    edges = [0, *sorted(cuts), 4000]
    for a, b in zip(edges, edges[1:]):
        got += [(a + o, j) for o, j in lif_step(CFG, state, x[a:b])]
    assert sorted(got) == whole
    assert np.array_equal(state.u, s_whole.u) and np.array_equal(state.refr, s_whole.refr)


def test_a_gap_leaks_like_silence():
    x = np.zeros((300, 2))
    x[:40] = 2e-9
    a = LifState.rest(2, CFG)
    lif_step(CFG, a, x[:50])
    b = a.copy()
    lif_step(CFG, a, np.zeros((237, 2)))
    lif_gap(CFG, b, 237)
    assert np.allclose(a.u, b.u, rtol=1e-12) and np.array_equal(a.refr, b.refr)


def stage(**params):
    return Lif(Lif.Params(**params), StageContext(node="lif"))


def test_the_stage_turns_electrode_current_into_on_and_off_spikes():
    v = np.zeros((2000, 4))
    v[500:520, :] = 1.0e-3  # +1 mV on each electrode for 2 ms: 4 x 1 nA through R_ex = 1 MOhm
    v[1500:1520, :] = -1.0e-3
    st_ = stage(polarity="on_off")
    out = [m for _, m in st_.process("samples", SampleBlock(0, RATE, data=v))]
    on = [m.index for m in out if m.polarity == 1]
    off = [m.index for m in out if m.polarity == -1]
    assert on and off and all(500 <= i < 600 for i in on) and all(1500 <= i < 1600 for i in off)
    assert {m.neuron for m in out} == {0, 1} and all(m.channel == -1 for m in out)
    ev = out[0].to_event()
    assert ev["topic"] == "neuron" and set(ev) >= {"t", "neuron", "channel", "polarity"}
    # one neuron per electrode
    ch = stage(input="channels", threshold=0.1)
    got = [m for _, m in ch.process("samples", SampleBlock(0, RATE, data=v * np.array([1, 0, 0, 1])))]
    assert {m.channel for m in got} == {0, 3}
    # R_ex comes from the profile: a 10x larger one makes a 10x smaller current
    quiet = Lif(Lif.Params(), StageContext(node="q", profile=default_profile().model_copy(
        update={"adc": default_profile().adc.model_copy(update={"r_ex": 1e7})})))
    assert not list(quiet.process("samples", SampleBlock(0, RATE, data=v * 0.3)))
    assert list(stage().process("samples", SampleBlock(0, RATE, data=v * 0.3)))


def test_the_stage_hands_its_membranes_over():
    v = np.zeros((3000, 4))
    v[100:130] = 0.4e-3
    a = stage()
    whole = [m.index for _, m in a.process("samples", SampleBlock(0, RATE, data=v))]
    b, c = stage(), stage()
    first = [m.index for _, m in b.process("samples", SampleBlock(0, RATE, data=v[:115]))]
    c.restore(b.state())
    rest = [m.index for _, m in c.process("samples", SampleBlock(115, RATE, data=v[115:]))]
    assert first + rest == whole and whole


def test_a_simulated_stroke_is_encoded_as_spike_bursts():
    sc = scenario_from_data({"seed": 1, "region": [30, 30, 70, 70], "session": [
        {"rest": 0.3}, {"gesture": "stroke", "emotion": "positive", "duration": 4}]}, file="s", lines=YamlLines())
    sim = Simulation(default_profile(), sc, artefacts=Artefacts(noise={"rms": 1e-5}))
    n = sim.pass_length
    x = BandpassFilter(RATE).process(sim.render(0, n)[0])
    out = [m for _, m in stage().process("samples", SampleBlock(0, RATE, data=x))]
    rel = sim.session(0).pulses
    rel = rel.t[rel.phase == "release"]
    t = np.array([m.t for m in out])
    assert t.size >= rel.size
    # the neuron speaks only around pulses (and their filtered tails): noise alone never reaches threshold
    near = np.min(np.abs(t[:, None] - rel[None, :]), axis=1)
    assert np.all(near < 0.03)
    # and most pulses make it spike
    hit = np.min(np.abs(rel[:, None] - t[None, :]), axis=1) < 0.01
    assert hit.mean() > 0.8
