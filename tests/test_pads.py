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
