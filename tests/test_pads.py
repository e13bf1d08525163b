"""A population of pads (bioai2d.sensor.pads): drawn from the ranges, a pure
function of (population, pad), and simulated as a pad of its own."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from bioai2d.sensor.pads import PadRanges, describe, draw_pad
from bioai2d.sensor.profile import default_profile


def test_a_pad_is_a_function_of_population_and_index_and_pads_differ():
    a, art_a = draw_pad(1, 3)
    b, art_b = draw_pad(1, 3)
    assert a == b and art_a == art_b
    others = [draw_pad(1, k)[0] for k in (1, 2, 4)] + [draw_pad(2, 3)[0]]
    assert all(o != a for o in others)
    assert len({describe(o)["gain"] for o in others + [a]}) == 5


def test_the_factors_stay_in_their_ranges_and_cover_them():
    r = PadRanges()
    d = [describe(draw_pad(7, k)[0]) for k in range(1, 201)]
    for name in ("gain", "width", "r_ex", "noise", "pitch", "recovery"):
        lo, hi = getattr(r, name)
        v = np.array([x[name] for x in d])
        assert v.min() >= lo * (1 - 1e-9) and v.max() <= hi * (1 + 1e-9), name
        # log-uniform: the geometric mean near the range's, both ends reached
        assert abs(np.log(v).mean() - 0.5 * (math.log(lo) + math.log(hi))) < 0.15 * math.log(hi / lo), name
        assert v.min() < lo * (hi / lo) ** 0.1 and v.max() > hi / (hi / lo) ** 0.1, name
    assert {x["mains"] for x in d} == {50.0, 60.0}


def test_the_front_end_follows_the_pad():
    p, art = draw_pad(3, 1)
    assert art.noise.rms == p.adc.noise and art.hum.frequency == p.mains
    assert art.hum.amplitude > 0 and p.film.nonuniformity is not None
    base = default_profile()
    assert p.adc.rate == base.adc.rate  # a model is tied to its sample rate


def test_bad_ranges_are_refused_naming_the_field():
    with pytest.raises(ValidationError, match="gain"):
        PadRanges(gain=(5.0, 0.2))
    with pytest.raises(ValidationError, match="noise"):
        PadRanges(noise=(0.0, 2.0))
    fixed = PadRanges(gain=(2.0, 2.0))
    assert describe(draw_pad(1, 1, fixed)[0])["gain"] == pytest.approx(2.0)


def test_a_simulated_participant_on_a_drawn_pad_gives_labelled_windows():
    from bioai2d.classify.dataset import SimSpec, _cache_path, _simulate_one
    from bioai2d.classify.episodes import EpisodeConfig

    spec = SimSpec(population=5, count=1, duration=3.0, pads=True)
    ws = _simulate_one((spec, 1, EpisodeConfig()))
    assert len(ws) > 20 and set(ws.gesture.tolist()) == set(range(8))
    # the cache tells pads from the default pad, and keeps the default's old key
    from pathlib import Path

    a = _cache_path(Path("c"), spec, EpisodeConfig())
    b = _cache_path(Path("c"), SimSpec(population=5, count=1, duration=3.0), EpisodeConfig())
    assert a != b and "pads" in a.name and "pads" not in b.name


def test_the_profile_force_is_the_same_on_a_weak_and_a_strong_pad():
    """episodes.force "profile": the force strip's newtons come from the pad's own force
    curve, so one person's touches read the same on pads of gain x0.3 and x3, where the
    placeholder (the pulse sum times a fixed gain) reads ten times more on the strong one."""
    from bioai2d.classify.dataset import SimSpec, participant_scenario, windows_from_signal
    from bioai2d.classify.episodes import EpisodeConfig
    from bioai2d.sensor.simulator import simulate

    fixed = {name: (1.0, 1.0) for name in PadRanges.model_fields}
    fixed.update(marangoni=(0.0, 0.0), hum=(0.3, 0.3))
    spec = SimSpec(population=5, count=1, duration=3.0)
    touches = {}
    for gain in (0.3, 3.0):
        prof, art = draw_pad(1, 1, PadRanges(**{**fixed, "gain": (gain, gain)}))
        res = simulate(prof, participant_scenario(spec, 1), artefacts=art)
        rows = [dict(g, participant="p") for g in res.gesture_rows()]
        for mode in ("placeholder", "profile"):
            ws = windows_from_signal(res.samples, res.rate, rows, EpisodeConfig(force=mode), profile=prof)
            touches[gain, mode] = dict(zip(ws.touches[:, 0].astype(int).tolist(), ws.touches[:, 1].tolist()))

    def ratio(mode):  # the same pulses on both pads (the weak pad misses the smallest)
        weak, strong = touches[0.3, mode], touches[3.0, mode]
        both = sorted(set(weak) & set(strong))
        assert len(both) >= 50
        return float(np.median([strong[i] / weak[i] for i in both]))

    assert 5.0 < ratio("placeholder") < 20.0
    assert 0.8 < ratio("profile") < 1.25
    assert 0.05 < float(np.median(list(touches[0.3, "profile"].values()))) < 20.0  # newtons, in the seed's 0-50 N


def test_a_profile_force_needs_the_pads_curve():
    from bioai2d.classify.episodes import EpisodeConfig
    from bioai2d.classify.frontend import EpisodeFrontEnd
    from bioai2d.dsp.ratio import RatioMap
    from bioai2d.errors import ConfigError
    from bioai2d.sensor.film import film_for_profile

    with pytest.raises(ConfigError, match="force curve"):
        EpisodeFrontEnd(10000.0, EpisodeConfig(force="profile"), {"threshold": 5.0},
                        RatioMap.from_film(film_for_profile(default_profile())))
    with pytest.raises(ConfigError, match="force must be one of"):
        EpisodeConfig(force="kilograms")
