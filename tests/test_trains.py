"""Dense-train detector (method: train): recall and amplitudes on trains of another pad's
pulses, two fingers out of step, split invariance, hand-over, bad input, the stage."""

from __future__ import annotations

import functools
import itertools

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from pulse_match import step_in_pieces
from bioai2d.dsp.bandpass import BandpassFilter
from bioai2d.dsp.spikes import DetectorConfig, SpikeDetector
from bioai2d.dsp.trains import TrainConfig, TrainDetector
from bioai2d.errors import ConfigError, InputError
from bioai2d.messages import SampleBlock, Spike
from bioai2d.sensor.pulsetrain import render_train, score_events
from bioai2d.stage import StageContext
from bioai2d_plugins.spikes import SpikeDetector as SpikeStage

FS = 10000.0


def _detector(**kw) -> TrainDetector:
    return TrainDetector(TrainConfig.from_ms(FS, floor=2e-5, **kw), channels=4)


def _run(det, x: np.ndarray, sizes=(100,), start: int = 0):
    """Feed ``x`` in pieces cycling through ``sizes``; then flush."""
    return step_in_pieces(det, start, x, itertools.cycle(sizes)) + det.flush()


@functools.lru_cache(maxsize=None)
def _train(rate: float, width: float, family: str, alternate: bool, seconds: float = 2.0, overlap=None, warm=0.0):
    return render_train(rate, width, family, alternate=alternate, seconds=seconds, seed=3, overlap_ms=overlap,
                        warm_s=warm)


@pytest.mark.parametrize("rate,width,family,alternate", [
    (150, 1.0, "dog", True),  # the case: a DoG of ~1 ms, alternating hairs
    (200, 0.3, "gauss", False),  # the narrowest pulses, one polarity, 5 ms apart
    (200, 3.0, "dog", False),  # the widest DoG
])
def test_dense_trains_are_found_pulse_by_pulse(rate, width, family, alternate):
    # on a pad touched before: its first pulses have shown the detector their shape
    tr = _train(rate, width, family, alternate, warm=1.0)
    s = score_events(tr, _run(_detector(), tr.samples))
    assert s["recall"] >= 0.98 and s["precision"] >= 0.99, s
    assert s["amp_rms"] <= 0.03 and s["split_rms"] <= 0.01, s


def test_the_peak_detector_merges_the_same_train():
    # the reason for the method: on the first case above the seed's way loses most pulses
    tr = _train(150, 1.0, "dog", True, warm=1.0)
    s = score_events(tr, _run(SpikeDetector(DetectorConfig.from_ms(FS, floor=2e-5), 4), tr.samples))
    assert s["recall"] < 0.7, s


def test_sparse_pulses_agree_with_the_peak_detector():
    tr = _train(10, 1.0, "dog", True, seconds=4.0)
    a = _run(_detector(), tr.samples)
    b = _run(SpikeDetector(DetectorConfig.from_ms(FS, floor=2e-5), 4), tr.samples)
    assert len(a) == len(b) == len(tr.t)
    for ea, eb in zip(a, b):
        assert abs(ea.index - eb.index) <= 1
        assert np.allclose(ea.fit, eb.fit, rtol=0.03, atol=0.02 * abs(sum(eb.fit)))
        assert 0.3 < ea.misfit < 3.0  # one contact


def test_two_fingers_out_of_step_are_two_pulses_with_their_own_split():
    tr = _train(20, 1.0, "dog", False, seconds=3.0, overlap=2.0)  # second finger 2 ms after the first
    ev = _run(_detector(), tr.samples)
    s = score_events(tr, ev)
    assert s["recall"] >= 0.95 and s["precision"] >= 0.95, s
    assert s["split_rms"] <= 0.02, s  # each pulse located with its own finger's split


@pytest.mark.parametrize("overlap", [0.5, 0.8])
def test_two_fingers_too_close_to_part_are_flagged_by_the_misfit(overlap):
    # under a ms apart: the pair is two events, or one whose channels share no one shape
    tr = _train(20, 1.0, "dog", False, seconds=3.0, overlap=overlap)
    ev = _run(_detector(), tr.samples)
    idx = np.array([e.index for e in ev])
    lag = 12  # where a DoG's filtered peak lies after its centre (samples)
    first = tr.t[tr.contact == 0] * FS + lag
    ok = 0
    for t in first:
        near = [e for e, i in zip(ev, idx) if -10 <= i - t <= overlap * 10 + 10]
        ok += len(near) >= 2 or any(e.misfit > 3.0 for e in near)
    assert ok >= 0.8 * len(first), (ok, len(first))


def test_two_fingers_at_the_same_instant_are_one_pulse_between_them():
    # the same shape at the same time on two splits is one shape on their sum:
    # no detector can part them; the event lies between the two fingers
    tr = _train(20, 1.0, "dog", False, seconds=3.0, overlap=0.0)
    ev = _run(_detector(), tr.samples)
    assert len(ev) == len(tr.t) // 2
    a, b = tr.split[tr.contact == 0], tr.split[tr.contact == 1]
    got = np.array([np.asarray(e.fit) / sum(e.fit) for e in ev])
    lo, hi = np.minimum(a, b) - 0.01, np.maximum(a, b) + 0.01
    assert np.mean(((got >= lo) & (got <= hi)).all(axis=1)) >= 0.95


@settings(max_examples=25, deadline=None)
@given(sizes=st.lists(st.integers(min_value=1, max_value=2500), min_size=1, max_size=20))
def test_events_are_the_same_floats_for_any_block_split(sizes):
    tr = _train(120, 1.0, "dog", True, seconds=1.2)
    ref = _run(_detector(), tr.samples, sizes=(len(tr.samples),))
    assert len(ref) > 80
    assert _run(_detector(), tr.samples, sizes=sizes) == ref


@pytest.mark.parametrize("cut", [3001, 5555, 8000])
def test_a_hand_over_mid_train_continues_identically(cut):
    tr = _train(120, 1.0, "dog", True, seconds=1.2)
    x = tr.samples
    ref = _run(_detector(), x, sizes=(len(x),))
    a = _detector()
    first = a.step(0, x[:cut])
    b = _detector()
    b.adopt(a.state)
    a.step(cut, x[cut:])  # the old one runs on: no effect on the copy
    assert first + _run(b, x[cut:], sizes=(len(x),), start=cut) == ref


def test_non_finite_input_is_counted_and_no_event_is_made_of_it():
    tr = _train(20, 1.0, "dog", True, seconds=2.0)
    x = tr.samples.copy()
    x[5000:5040, 1] = np.nan
    x[9000, 2] = np.inf
    det = _detector()
    ev = _run(det, x)
    assert det.state.non_finite == 41
    assert all(np.isfinite(e.fit).all() and np.isfinite(e.misfit) for e in ev)
    assert len(ev) <= len(tr.t)


def test_a_stuck_hair_is_counted_and_its_flood_stops():
    tr = render_train(20, 1.0, "dog", seconds=6.0, seed=4)
    t = np.arange(len(tr.samples)) / FS
    ring = (t > 2.0)[:, None] * 0.03 * np.sin(2 * np.pi * 250 * t)[:, None] * np.array([0.4, 0.3, 0.2, 0.1])
    det = _detector()
    ev = _run(det, tr.samples + ring)
    assert det.state.stuck >= 1
    late = [e for e in ev if e.index > 5.0 * FS]
    assert len(late) <= int(np.sum(tr.t > 5.0))  # no more events than there are pulses, once counted
    assert det.state.buf.shape[0] <= det._keep() + 2 * det.config.hop + 10_000  # bounded memory


def test_hum_larger_than_the_pulses_makes_no_flood():
    tr = render_train(20, 1.0, "dog", seconds=3.0, seed=5)
    t = np.arange(len(tr.samples)) / FS
    hum = BandpassFilter(FS).process(0.05 * np.sin(2 * np.pi * 50 * t)[:, None] * np.array([1.0, 0.9, 1.1, 1.0]))
    det = _detector()
    ev = _run(det, tr.samples + hum)
    assert len(ev) <= len(tr.t)
    assert det.state.hum >= 10  # of the 15 noise windows, counted
    clean = _detector()
    _run(clean, tr.samples)
    assert clean.state.hum == 0


def test_clipped_channels_make_no_flood():
    tr = render_train(100, 1.0, "dog", seconds=2.0, seed=6)
    ev = _run(_detector(), np.clip(tr.samples, -0.004, 0.004))
    assert len(ev) <= len(tr.t)


def test_bad_blocks_and_settings_are_refused_with_a_message():
    det = _detector()
    det.step(0, np.zeros((100, 4)))
    with pytest.raises(InputError, match="before the end"):
        det.step(50, np.zeros((10, 4)))
    with pytest.raises(InputError, match="block must be"):
        det.step(100, np.zeros((10, 3)))
    with pytest.raises(ConfigError, match="band"):
        TrainConfig.from_ms(FS, band=(50.0, 6000.0))
    with pytest.raises(ConfigError, match="hop"):
        TrainConfig(rate=FS, hop=0)


# ------------------------------------------------------------------ the stage
def _stage(**params) -> SpikeStage:
    return SpikeStage(SpikeStage.Params(method="train", floor=2e-5, **params), StageContext(node="spikes"))


def _stage_run(stage, x, sizes, start: int = 0):
    out, i, k = [], 0, 0
    while i < len(x):
        s = sizes[k % len(sizes)]
        out += [m for _, m in stage.process("samples", SampleBlock(index=start + i, rate=FS, data=x[i: i + s]))]
        i += s
        k += 1
    return out + [m for _, m in stage.flush()]


def test_the_stage_runs_the_train_method_and_hands_over():
    tr = _train(120, 1.0, "dog", True, seconds=1.2)
    x = tr.samples
    ref = _stage_run(_stage(), x, [len(x)])
    assert len(ref) > 80 and all(isinstance(m, Spike) for m in ref)
    a = _stage()
    first = [m for _, m in a.process("samples", SampleBlock(index=0, rate=FS, data=x[:4321]))]
    b = _stage()
    b.restore(a.state())
    assert first + _stage_run(b, x[4321:], [1000], start=4321) == ref
    assert b.counters["emitted"] == len(ref) and b.counters["overflow"] == 0  # the counts carry over


def test_the_stage_refuses_a_bad_band():
    with pytest.raises(Exception, match="low < high"):
        SpikeStage.Params(method="train", band_hz=(600.0, 50.0))


# ------------------------------------------------------------------ end to end
def test_a_fast_stroke_is_located_and_tracked_through_the_train_method():
    # detector -> ml locator (the film's own model: a calibrated pad) -> tracker, at 300 mm/s
    # (150 pulses/s): the train method locates nearly every pulse, the peak detector almost none
    from bioai2d.bench.pareto import _stroke_row
    from bioai2d.locate.methods import TouchLocator
    from bioai2d.locate.model import model_for_film
    from bioai2d.sensor.film import film_for_profile
    from bioai2d.sensor.profile import default_profile
    from bioai2d.sensor.pulsetrain import render_strokes

    film = film_for_profile(default_profile())
    loc = TouchLocator(model_for_film(film), "ml")
    sk = render_strokes(film, 300.0, strokes=4, seed=2, snr=300.0)
    within, tracks, _, n = _stroke_row("train", sk, loc, 1000)
    assert n == 100 and within >= 0.95 and tracks == 1.0
    within_peaks, _, _, _ = _stroke_row("peaks", sk, loc, 1000)
    assert within_peaks < 0.5


def test_the_dense_simulated_pad_gives_dense_trains_the_train_method_finds():
    # profiles/dense.yaml: hairs that recover in 3 ms, so a fast stroke fires nearly every hair
    from bioai2d.sensor.profile import load_profile
    from bioai2d.sensor.scenario import scenario_from_data
    from bioai2d.sensor.simulator import simulate

    class _Lines:
        def line(self, loc):
            return 0

    sc = scenario_from_data({"version": 1, "seed": 4, "region": [20, 20, 80, 80], "participants": {"count": 1},
                             "session": [{"rest": 0.5}, {"gesture": "stroke", "emotion": "negative", "duration": 3}]},
                            file="<test>", lines=_Lines())
    prof = load_profile("dense")
    rec = simulate(prof, sc)
    t = np.sort(rec.pulses.t)
    assert np.median(1.0 / np.diff(t)) > 60  # pulses/s while stroking: dense
    y = BandpassFilter(rec.rate, *prof.band, 4).process(rec.samples)
    got, n = {}, {}
    for name, det in (("train", _detector()), ("peaks", SpikeDetector(DetectorConfig.from_ms(FS, floor=2e-5), 4))):
        idx = np.array([e.index for e in _run(det, y, sizes=(1000,))])
        lag = np.median([idx[np.abs(idx - x).argmin()] - x for x in t * FS])
        got[name] = np.mean([np.abs(idx - x - lag).min() <= 15 for x in t * FS])
        n[name] = idx.size
    assert got["train"] >= 0.9 and got["train"] > got["peaks"] + 0.2, got
    # the debris the simulator's slow humps leave (docs/detector.md, "What is still short"), bounded
    assert n["train"] <= 1.5 * t.size, n


def test_a_notch_before_the_detector_lets_pulses_through_hum_twenty_times_their_size():
    # the band-pass stage's notch_hz, and the spike stage told of it (band_notch_hz)
    import dataclasses

    raw = render_train(60, 1.0, "dog", seconds=5.0, seed=5, band=None)
    t = np.arange(len(raw.samples)) / FS
    hum = 20 * 0.01 / 4 * (np.sin(2 * np.pi * 50 * t + 0.3) + 0.3 * np.sin(2 * np.pi * 150 * t))
    x = raw.samples + hum[:, None] * np.array([1.0, 0.9, 1.1, 1.0])
    notch = (50.0, 150.0)
    y = BandpassFilter(FS, notch=notch).process(x)
    det = TrainDetector(TrainConfig.from_ms(FS, floor=2e-5, notch=notch), 4)
    # after the notches' own start-up (their time constant Q / (pi f) is 0.2 s)
    s = score_events(dataclasses.replace(raw, start=2.0), _run(det, y))
    assert s["recall"] >= 0.98 and s["precision"] >= 0.98, s
    unnotched = _run(_detector(), BandpassFilter(FS).process(x))
    assert len(unnotched) < 0.1 * len(raw.t)  # without it: no flood, and no pulses
