"""Ratio locator kernel and Locator stage."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest

from bioai2d.dsp.ratio import NON_FINITE, OK, SIGN_MIXED, TOO_SMALL, RatioMap, locate, locate_one
from bioai2d.messages import Spike, Touch
from bioai2d.sensor.film import get_film
from bioai2d.stage import StageContext
from bioai2d_plugins.locator import Locator

W = H = 100.0


@pytest.fixture(scope="module")
def film():
    return get_film()


@pytest.fixture(scope="module")
def amap(film):
    return RatioMap.from_film(film)


def test_anchors_map_to_the_mid_edges_and_centre(film, amap):
    pts = np.array([(0, H / 2), (W, H / 2), (W / 2, 0), (W / 2, H), (W / 2, H / 2)])
    v = film.voltages(pts[:, 0], pts[:, 1], 3e-7)
    loc = locate(v, 0.0, amap)
    assert np.all(loc.reason == OK)
    assert np.allclose(loc.x[:2], [0, W], atol=1e-9)
    assert np.allclose(loc.y[2:4], [0, H], atol=1e-9)
    assert np.allclose([loc.x[4], loc.y[4]], [W / 2, H / 2], atol=1e-9)
    assert np.allclose(loc.x[2:], W / 2, atol=1e-9) and np.allclose(loc.y[:2], H / 2, atol=1e-9)


def test_centre_line_map_is_exact_on_the_centre_lines_and_beats_an_affine_map(film, amap):
    """Exact on both centre lines (where each axis's curve was sampled); elsewhere
    the per-axis inversion ignores the isolines' bending, so it errs more towards
    the corners - but far less than an affine map anchored on the mid-edges."""
    line = np.linspace(5, 95, 19)
    for X, Y in ((line, np.full_like(line, H / 2)), (np.full_like(line, W / 2), line)):
        loc = locate(film.voltages(X, Y, 1e-7), 0.0, amap)
        assert np.allclose(loc.x, X, atol=0.05) and np.allclose(loc.y, Y, atol=0.05)
    g = np.linspace(30, 70, 9)
    X, Y = np.meshgrid(g, g)
    loc = locate(film.voltages(X, Y, 1e-7), 0.0, amap)
    assert np.all(np.diff(loc.x, axis=1) > 0) and np.all(np.diff(loc.y, axis=0) > 0)
    err = np.hypot(loc.x - X, loc.y - Y)
    assert err[0, 0] > err[2, 2] > err[4, 4] - 1e-12  # grows towards the corners
    rx0, rx1 = film.ratios(0.0, H / 2)[0], film.ratios(W, H / 2)[0]
    ry0, ry1 = film.ratios(W / 2, 0.0)[1], film.ratios(W / 2, H)[1]
    rx, ry = film.ratios(X, Y)
    affine = np.hypot((rx - rx0) / (rx1 - rx0) * W - X, (ry - ry0) / (ry1 - ry0) * H - Y)
    assert err.max() < 0.5 * affine.max()
    assert np.all(err <= affine + 1e-9)


def test_polarity_and_scale_invariance(film, amap):
    v = film.voltages(37.0, 61.0, 2e-7)
    a = locate(v, 1e-3, amap, force_per_volt=2.0)
    b = locate(-3 * v, 3e-3, amap, force_per_volt=2.0)
    assert a.x == pytest.approx(b.x) and a.y == pytest.approx(b.y)
    assert b.force == pytest.approx(3 * a.force) and a.force == pytest.approx(2.0 * 0.2)
    assert b.sigma == pytest.approx(a.sigma)  # 3x the signal, 3x the noise


def test_vectorised_equals_one_by_one(film, amap):
    rng = np.random.default_rng(0)
    x, y = rng.uniform(20, 80, 50), rng.uniform(20, 80, 50)
    v = film.voltages(x, y, rng.uniform(1e-7, 1e-6, 50))
    noise = rng.uniform(5e-4, 2e-3, 50)
    many = locate(v, noise, amap, 1.5)
    for i in range(50):
        one = locate(v[i], noise[i], amap, 1.5)
        for f in ("x", "y", "force", "sigma", "rx", "ry"):
            assert getattr(one, f) == getattr(many, f)[i]


def test_scalar_path_gives_the_same_bits(film, amap):
    rng = np.random.default_rng(5)
    x, y = rng.uniform(0, 100, 300), rng.uniform(0, 100, 300)
    v = film.voltages(x, y, rng.uniform(-1e-6, 1e-6, 300)) + rng.normal(0, 2e-3, (300, 4))
    v[:10] = 0.0
    v[10:20, 1] = np.nan
    v[20:30] *= 1e300
    v[30:40, 2] *= -1
    noise = rng.uniform(0, 3e-3, 300)
    noise[40] = np.inf
    many = locate(v, noise, amap, 1.7)
    assert set(many.reason.tolist()) == {OK, NON_FINITE, TOO_SMALL, SIGN_MIXED}
    for i in range(300):
        one = locate_one(v[i], noise[i], amap, 1.7)
        assert one.reason == many.reason[i] and one.off_pad == many.off_pad[i]
        for f in ("x", "y", "force", "sigma", "rx", "ry"):
            assert getattr(one, f) == getattr(many, f)[i], (i, f)


def test_sigma_matches_monte_carlo(film, amap):
    rng = np.random.default_rng(1)
    sigma = 2e-3
    for x0, y0 in [(50, 50), (35, 60)]:
        v = film.voltages(x0, y0, 2e-7)
        noisy = v + rng.normal(0, sigma, (20000, 4))
        loc = locate(noisy, sigma, amap)
        emp = np.sqrt((np.var(loc.x) + np.var(loc.y)) / 2)
        assert np.median(loc.sigma) == pytest.approx(emp, rel=0.1)


@pytest.mark.parametrize(
    "amps, reason",
    [
        ((0.0, 0.0, 0.0, 0.0), TOO_SMALL),
        ((0.1, -0.1, 0.1, -0.1), TOO_SMALL),  # sums to zero
        ((np.nan, 0.1, 0.1, 0.1), NON_FINITE),
        ((np.inf, 0.1, 0.1, 0.1), NON_FINITE),
        ((0.2, 0.1, -0.01, 0.1), SIGN_MIXED),
        ((-0.2, -0.1, 0.01, -0.1), SIGN_MIXED),
    ],
)
def test_no_position_from_bad_amplitudes(amap, amps, reason):
    loc = locate(np.array(amps), 1e-3, amap)
    assert loc.reason == reason and not loc.ok
    for f in ("x", "y", "force", "sigma", "rx", "ry"):
        assert np.isfinite(getattr(loc, f))


def test_huge_and_nan_noise_stay_finite(amap):
    loc = locate(np.array([[1e300, 1e300, 1e300, 1e300], [0.1, 0.1, 0.1, 0.1]]), [1e300, np.nan], amap)
    for f in ("x", "y", "force", "sigma"):
        assert np.all(np.isfinite(getattr(loc, f)))
    assert loc.reason[0] == OK and loc.reason[1] == NON_FINITE


def test_off_pad_is_clipped_and_flagged(amap):
    # nearly all current on E2 (W, 0): ratios beyond the mid-edge anchors
    loc = locate(np.array([0.01, 0.9, 0.01, 0.01]), 1e-3, amap)
    assert loc.ok and loc.off_pad
    assert 0 <= loc.x <= W and 0 <= loc.y <= H
    assert loc.x == W and loc.y == 0


# ------------------------------------------------------------------ stage
def _stage(**kw) -> Locator:
    return Locator(Locator.Params(**kw), StageContext(node="locator"))


def test_stage_makes_touches_with_the_spikes_index(film):
    stage = _stage(method="ratio", force_per_volt=2.0)
    v = film.voltages(42.0, 58.0, -4e-7)  # a negative pulse
    spike = Spike(index=12345, rate=10000.0, amplitudes=tuple(v), snr=80.0, noise=4e-3)
    (port, t), = stage.process("spike", spike)
    assert port == "touch" and isinstance(t, Touch)
    assert t.index == 12345 and t.rate == 10000.0 and t.snr == 80.0
    assert 30 < t.x < 42 and 58 < t.y < 70  # the affine map pushes it outwards
    assert t.force == pytest.approx(0.4 * 2.0) and t.sigma > 0 and t.flags == ()
    assert stage.counters["ok"] == 1


def test_stage_drops_bad_spikes_and_counts_reasons():
    stage = _stage(method="ratio")
    bad = [(0.0, 0.0, 0.0, 0.0), (float("nan"), 1.0, 1.0, 1.0), (0.3, 0.2, -0.1, 0.2)]
    for a in bad:
        assert list(stage.process("spike", Spike(index=1, rate=1e4, amplitudes=a, noise=1e-3))) == []
    (_, t), = stage.process("spike", Spike(index=2, rate=1e4, amplitudes=(0.01, 0.9, 0.01, 0.01), noise=1e-3))
    # clipped onto the corner nearest E2: off the pad, and within reach of the electrode
    assert t.flags == ("off_pad", "near_electrode")
    assert stage.counters == {"ok": 1, "non_finite": 1, "too_small": 1, "sign_mixed": 1, "saturated": 0,
                              "off_pad": 1, "near_electrode": 1, "poor_fit": 0, "overlap": 0}
    succ = _stage(method="ratio")
    succ.restore(stage.state())
    assert succ.counters == stage.counters


def test_stage_params_validation():
    for kw, field in [
        (dict(method="isobar"), "method"),
        (dict(table=4), "table"),
        (dict(saturation="sometimes"), "saturation"),
        (dict(width=-1), "width"),
        (dict(height=float("nan")), "height"),
        (dict(sheet_resistance=0), "sheet_resistance"),
        (dict(r_ex=-1), "r_ex"),
        (dict(force_per_volt=-2), "force_per_volt"),
        (dict(colour="red"), "colour"),
    ]:
        with pytest.raises(pydantic.ValidationError) as ei:
            Locator.Params(**kw)
        assert field in {str(loc) for e in ei.value.errors() for loc in e["loc"]}
