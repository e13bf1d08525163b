"""Clipped channels inside a pulse train: caught on the raw samples by the
bandpass stage, carried to the spike as its ``railed`` channels, treated as
saturated by the locator; never a flood of false pulses."""

from __future__ import annotations

import numpy as np
import pytest

from bioai2d.dsp.bandpass import railed
from bioai2d.dsp.rails import MAX_RUNS, RailRuns
from bioai2d.sensor.pulsetrain import FWHM_PER_SIGMA, render_train
from bioai2d.stage import StageContext
from bioai2d_plugins.bandpass import Bandpass
from bioai2d_plugins.locator import Locator
from bioai2d_plugins.spikes import SpikeDetector as SpikeStage

from bioai2d.messages import SampleBlock


def test_railed_marks_the_samples_at_either_rail_and_nothing_on_a_clean_block():
    x = np.array([[0.0, 1.0], [2.5, -0.1], [0.3, -2.5], [2.49, -2.4]])
    m = railed(x, -2.5, 2.5, 0.02)
    assert m.tolist() == [[False, False], [True, False], [False, True], [True, False]]
    assert railed(x * 0.5, -2.5, 2.5, 0.02) is None
    assert railed(np.zeros((0, 4)), -2.5, 2.5, 0.0) is None


def test_rail_runs_join_across_blocks_answer_by_channel_and_stay_bounded():
    r = RailRuns()
    m = np.zeros((10, 4), bool)
    m[8:, 1] = True  # a stretch on channel 1 that goes on into the next block
    r.add(100, m)
    m2 = np.zeros((10, 4), bool)
    m2[:3, 1] = True
    m2[2, 3] = True
    r.add(110, m2)
    assert list(r.runs) == [(108, 113, 0b1010)]
    assert r.channels(100, 109) == (1, 3)
    assert r.channels(113, 200) == ()
    assert r.channels(0, 108) == ()
    r.forget(113)
    assert not r.runs
    one = np.zeros((2, 4), bool)
    one[0, 0] = True
    for k in range(3 * MAX_RUNS):  # a channel bouncing on its rail for ever
        r.add(2 * k, one)
    assert len(r.runs) == MAX_RUNS and r.runs[-1][0] == 2 * (3 * MAX_RUNS - 1)


def _clipped_train(rate: float = 60.0, frac: float = 0.45):
    """A DoG train (raw, no band-pass), with every channel clipped at ``frac`` of
    its largest raw value; per pulse, the channels clipped on it."""
    tr = render_train(rate, 1.0, "dog", alternate=True, seconds=3.0, seed=3, warm_s=1.0, band=None)
    x = tr.samples.copy()
    lim = frac * np.abs(x).max()
    mask = np.abs(x) >= lim
    x = np.clip(x, -lim, lim)
    half = int(3 * 1.0 / FWHM_PER_SIGMA["dog"] * 1e-3 * tr.rate) + 2
    per = []
    for t in tr.t:
        c = int(round(t * tr.rate))
        per.append(tuple(np.flatnonzero(mask[max(0, c - half): c + half].any(axis=0)).tolist()))
    return tr, x, lim, mask, per


@pytest.mark.parametrize("method", ["train", "peaks"])
def test_clipped_pulses_are_counted_flagged_and_never_multiplied(method):
    tr, x, lim, mask, per = _clipped_train()
    assert sum(1 for p in per if p) >= 10 and sum(1 for p in per if not p) >= 10  # both kinds present
    bp = Bandpass(Bandpass.Params(rail=(-lim, lim)), StageContext(node="bandpass"))
    sp = SpikeStage(SpikeStage.Params(method=method, floor=2e-5), StageContext(node="spikes"))
    loc = Locator(Locator.Params(), StageContext(node="locator"))
    spikes, touches = [], []
    B = 487  # blocks that cut the railed stretches
    for i in range(0, x.shape[0], B):
        for _, f in bp.process("samples", SampleBlock(index=i, rate=tr.rate, data=x[i:i + B])):
            for _, s in sp.process("samples", f):
                spikes.append(s)
                touches += [t for _, t in loc.process("spike", s)]
    for _, s in sp.flush():
        spikes.append(s)
        touches += [t for _, t in loc.process("spike", s)]
    assert bp.metrics()["clipped"] == int(mask.sum())
    # no flood: at most one spike per pulse, and each pulse found once
    idx = np.array([s.index for s in spikes]) / tr.rate
    lag = np.median([idx[np.argmin(np.abs(idx - t))] - t for t in tr.t])
    near = [np.flatnonzero(np.abs(idx - lag - t) < 1.5e-3) for t in tr.t]
    found = [n for n in near if n.size]
    if method == "train":  # (the valid-peaks detector merges some neighbours, never splits one)
        assert len(found) >= 0.97 * tr.t.size
    assert len(spikes) <= tr.t.size and all(n.size <= 1 for n in near)
    # the clipped channels named on the spike, and only on clipped pulses
    right = [set(spikes[n[0]].railed) == set(p) for n, p in zip(near, per) if n.size]
    assert np.mean(right) >= 0.95
    assert sp.counters["railed"] == sum(1 for s in spikes if s.railed) > 0
    # the locator: one railed channel fitted around and flagged, more not located
    by_index = {t.index: t for t in touches}
    one = [s for s in spikes if len(s.railed) == 1]
    many = [s for s in spikes if len(s.railed) > 1]
    assert one and all("saturated" in by_index[s.index].flags for s in one if s.index in by_index)
    assert all(s.index not in by_index for s in many)
    assert loc.counters["saturated"] >= len(many)
    clean = [by_index[s.index] for s in spikes if not s.railed and s.index in by_index]
    assert clean and not any("saturated" in t.flags for t in clean)


def test_rail_off_and_a_clean_stream_mark_nothing():
    tr, x, lim, mask, _ = _clipped_train()
    bp = Bandpass(Bandpass.Params(rail="off"), StageContext(node="bandpass"))
    out = bp.process("samples", SampleBlock(index=0, rate=tr.rate, data=x))
    assert out[0][1].railed is None and bp.metrics()["clipped"] == 0
    auto = Bandpass(Bandpass.Params(), StageContext(node="bandpass"))  # the profile's +-2.5 V
    out = auto.process("samples", SampleBlock(index=0, rate=tr.rate, data=x))
    assert out[0][1].railed is None and auto.metrics()["clipped"] == 0
    rail = float(StageContext(node="b").profile.adc.range[1])
    out = auto.process("samples", SampleBlock(index=x.shape[0], rate=tr.rate, data=np.full((5, 4), rail)))
    assert out[0][1].railed.all() and auto.metrics()["clipped"] == 20
