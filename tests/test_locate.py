"""Locator methods (bioai2d.locate): the model, every method against the truth, ML at the
Cramér–Rao bound, the one-pulse path, numerical care (property tests), the stage."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bioai2d.errors import ConfigError
from bioai2d.locate import methods as M
from bioai2d.locate.methods import (METHODS, NEAR_ELECTRODE, NON_FINITE, OFF_PAD, OK, OVERLAP, SAT_FIT, SATURATED,
                                    SIGN_MIXED, TOO_SMALL, TouchLocator)
from bioai2d.locate.model import model_for_film
from bioai2d.messages import Spike, Touch
from bioai2d.sensor.film import get_film
from bioai2d.stage import StageContext
from bioai2d_plugins.locator import Locator

W = H = 100.0


@pytest.fixture(scope="module")
def film():
    return get_film()


@pytest.fixture(scope="module")
def model(film):
    return model_for_film(film)


@pytest.fixture(scope="module")
def locators(model, film):
    return {m: TouchLocator(model, m, film=film, saturation=2.0) for m in METHODS}


# ------------------------------------------------------------------ model


def test_model_matches_the_film_at_its_nodes_and_is_smooth_between(film, model):
    rng = np.random.default_rng(0)
    ix, iy = rng.integers(0, 101, 200), rng.integers(0, 101, 200)
    x, y = ix * film.dx, iy * film.dy
    assert np.allclose(model.fractions(x, y), film.split(x, y), atol=1e-12)
    # between nodes, away from the electrodes, bicubic and bilinear agree closely
    x, y = rng.uniform(10, 90, 500), rng.uniform(10, 90, 500)
    assert np.abs(model.fractions(x, y) - film.split(x, y)).max() < 2e-4
    f, fx, fy = model.evaluate(x, y)
    h = 1e-5
    assert np.allclose((model.fractions(x + h, y) - model.fractions(x - h, y)) / (2 * h), fx, atol=1e-7)
    assert np.allclose((model.fractions(x, y + h) - model.fractions(x, y - h)) / (2 * h), fy, atol=1e-7)
    assert np.allclose(f.sum(axis=-1), 1.0)


def test_model_mirrors_beyond_the_edges_with_zero_normal_slope(model):
    # the film's edges carry no normal current: f(-x) = f(x), df/dn = 0 at the edge
    for y in (7.0, 50.0, 93.0):
        assert np.allclose(model.fractions(-3.0, y), model.fractions(3.0, y))
        assert np.allclose(model.fractions(W + 4.0, y), model.fractions(W - 4.0, y))
        assert np.allclose(model.evaluate(0.0, y)[1], 0.0, atol=1e-12)


def test_crlb_scales_with_snr_and_grows_towards_the_edges(model):
    c300 = model.crlb(50.0, 50.0, 300.0)
    c3000 = model.crlb(50.0, 50.0, 3000.0)
    assert np.allclose(c300, 100 * c3000)
    assert c300[0, 0] == pytest.approx(c300[1, 1])  # symmetric at the centre
    sx = np.sqrt(model.crlb(np.array([50.0, 25.0, 10.0, 5.0]), np.full(4, 50.0), 300.0)[:, 0, 0])
    assert np.all(np.diff(sx[1:]) > 0) and sx[-1] > 3 * sx[0]


# ------------------------------------------------------------------ methods vs truth


def test_every_method_locates_noise_free_touches(film, locators):
    rng = np.random.default_rng(1)
    x, y = rng.uniform(12, 88, 300), rng.uniform(12, 88, 300)
    a = film.split(x, y) * 3e-3
    err = {}
    for m, loc in locators.items():
        r = loc.locate(a, 1e-6)
        assert np.all(r.reason == OK)
        err[m] = np.sqrt(np.mean((r.x - x) ** 2 + (r.y - y) ** 2))
        assert np.allclose(r.amplitude, a.sum(axis=1), rtol=1e-4)  # (ml: bicubic model, bilinear film)
    # the 2-D inversions are exact up to interpolation; the per-axis maps ignore the isolines' bending
    assert err["ml"] < 0.01 and err["isoline"] < 0.1  # (table 128: its bilinear interpolation)
    assert 1.0 < err["ratio3"] < err["ratio"] < 15.0
    assert err["ratio_approx"] == pytest.approx(err["ratio"], rel=0.05)  # R_ex is ~1 % of the film here


def test_the_per_axis_maps_are_exact_on_the_centre_lines(film, locators):
    line = np.linspace(5, 95, 19)
    for X, Y in ((line, np.full_like(line, 50.0)), (np.full_like(line, 50.0), line)):
        r = locators["ratio"].locate(film.split(X, Y), 1e-6)
        assert np.allclose(r.x, X, atol=0.05) and np.allclose(r.y, Y, atol=0.05)


def test_noisy_touches_land_within_their_reported_uncertainty(film, locators):
    rng = np.random.default_rng(2)
    x, y = rng.uniform(20, 80, 4000), rng.uniform(20, 80, 4000)
    snr = 300.0
    a = film.split(x, y) + rng.normal(0, 1 / snr, (4000, 4))
    for m in ("isoline", "ml", "bayes"):
        r = locators[m].locate(a, 1 / snr)
        z2 = (r.x - x) ** 2 / r.vxx + (r.y - y) ** 2 / r.vyy
        # the covariance is honest: normalised errors have unit variance per axis
        assert 0.85 < np.mean(z2) / 2 < 1.15, m
    worse = locators["ratio"].locate(a, 1 / snr)
    best = locators["ml"].locate(a, 1 / snr)
    assert np.mean((worse.x - x) ** 2 + (worse.y - y) ** 2) > 2 * np.mean((best.x - x) ** 2 + (best.y - y) ** 2)


@pytest.mark.parametrize("snr", [300.0, 1000.0])
def test_ml_reaches_the_cramer_rao_bound(film, model, locators, snr):
    """Monte Carlo (fixed seed): at interior positions the ML's RMSE is the bound's,
    to the sampling error of 400 pulses per position (~3.5 %) plus a little."""
    rng = np.random.default_rng(3)
    pts = [(50.0, 50.0), (30.0, 65.0), (75.0, 25.0), (20.0, 20.0)]
    for x0, y0 in pts:
        n = 400
        a = film.split(np.full(n, x0), np.full(n, y0)) + rng.normal(0, 1 / snr, (n, 4))
        r = locators["ml"].locate(a, 1 / snr)
        rmse = math.sqrt(np.mean((r.x - x0) ** 2 + (r.y - y0) ** 2))
        c = model.crlb(x0, y0, snr)
        bound = math.sqrt(c[0, 0] + c[1, 1])
        assert 0.88 < rmse / bound < 1.12, (x0, y0, rmse, bound)
        # and the bias is small against the spread
        assert math.hypot(np.mean(r.x) - x0, np.mean(r.y) - y0) < 0.2 * bound


def test_bayes_reaches_the_bound_where_ml_cannot_yet(film, model, locators):
    """10-15 mm from the rim at SNR 300 the ratios flatten towards the edge within
    ~2 sigma: ml's errors have an outward tail (RMSE > 1.1 x CRLB, measured 1.11-1.17
    with 4000 pulses); the posterior mean with Jeffreys' prior on the pad pulls it in."""
    rng = np.random.default_rng(7)
    snr, n = 300.0, 3000
    for x0, y0 in [(12.5, 12.5), (50.0, 12.5), (87.5, 70.8)]:
        a = film.split(np.full(n, x0), np.full(n, y0)) + rng.normal(0, 1 / snr, (n, 4))
        c = model.crlb(x0, y0, snr)
        bound = math.sqrt(c[0, 0] + c[1, 1])
        ratio = {}
        for m in ("ml", "bayes"):
            r = locators[m].locate(a, 1 / snr)
            ratio[m] = math.sqrt(np.mean((r.x - x0) ** 2 + (r.y - y0) ** 2)) / bound
        assert ratio["ml"] > 1.1 and ratio["bayes"] < 1.05, (x0, y0, ratio)
    # and in the centre, where the likelihood is Gaussian, the two agree
    a = film.split(np.full(500, 50.0), np.full(500, 45.0)) + rng.normal(0, 1 / snr, (500, 4))
    r0, r1 = locators["ml"].locate(a, 1 / snr), locators["bayes"].locate(a, 1 / snr)
    assert np.sqrt(np.mean((r0.x - r1.x) ** 2 + (r0.y - r1.y) ** 2)) < 0.1 * math.sqrt(np.mean(r0.vxx))


def test_one_pulse_path_agrees_with_the_vectorised_one(film, locators):
    rng = np.random.default_rng(4)
    xs = rng.uniform(0, 100, (200, 2))
    a = film.split(xs[:, 0], xs[:, 1]) * rng.choice([-1, 1], (200, 1)) + rng.normal(0, 1 / 200, (200, 4))
    a[:5] = 0.0
    a[5:10, 1] = np.nan
    a[10:15, 2] *= -1
    a[15:18, 0] = 3.0  # railed
    sig = rng.uniform(0.5, 2, (200, 4)) / 300
    for m, loc in locators.items():
        many = loc.locate(a, sig)
        for i in range(200):
            one = loc.locate_one(a[i], sig[i])
            assert one.reason == many.reason[i], (m, i)
            if one.ok:
                assert one.flags == many.flags[i], (m, i)
                # (ml stops at a step of 1 % of its sigma: both paths converge to within that)
                tol = 0.01 + 0.03 * math.sqrt(many.vxx[i] + many.vyy[i])
                assert abs(one.x - many.x[i]) < tol and abs(one.y - many.y[i]) < tol, (m, i)
                assert one.cov[0] == pytest.approx(many.vxx[i], rel=2e-2, abs=1e-9)


@pytest.mark.parametrize("n", [16, 128])
def test_the_one_pulse_table_lookup_is_the_vectorised_one(model, n):
    # the scalar lookup finds each curve's segment through buckets and keeps the
    # cells' coefficients; it must give the vectorised table's numbers, also at
    # the curves' own nodes, at bucket edges, at the ends and far beyond the table
    T = TouchLocator(model, "isoline", table=n).table
    rng = np.random.default_rng(7)
    rl, r0, k, nb = T._scalar[0], T._scalar[4], T._scalar[5], T._scalar[6]
    edges = r0 + np.arange(0, int(nb), 37) / k
    special = np.concatenate([np.asarray(rl[::7]), edges, np.nextafter(edges, -1.0), [rl[0], rl[-1], -0.5, 1.7]])
    rx = np.concatenate([rng.uniform(-0.2, 1.2, 3000), special, rng.uniform(0.3, 0.7, special.size)])
    ry = np.concatenate([rng.uniform(-0.2, 1.2, 3000), rng.permutation(special), special])
    want = T.lookup(rx, ry)
    got = np.array([M._lookup_one(T, a, b) for a, b in zip(rx.tolist(), ry.tolist())])
    scale = np.maximum(np.abs(want), 1.0)
    assert np.all(np.abs(got - want) <= 1e-9 * scale), np.abs(got - want).max(axis=0)


@pytest.mark.parametrize("method", ["ratio", "ratio_approx", "ratio3", "isoline"])
def test_the_closed_form_methods_one_pulse_path_is_the_vectorised_one_to_round_off(film, locators, method):
    # (no iteration: the two paths are the same arithmetic, whatever the input's
    # type or the noise's form)
    rng = np.random.default_rng(11)
    xs = rng.uniform(-2, 102, (400, 2))
    a = film.split(np.clip(xs[:, 0], 0, W), np.clip(xs[:, 1], 0, H)) * rng.choice([-0.01, 0.01], (400, 1))
    a = a + rng.normal(0, 3e-5, a.shape)
    sig = rng.uniform(0.5, 2, (400, 4)) * 2e-5
    loc = locators[method]
    for noise, many in ((sig, loc.locate(a, sig)), (2e-5, loc.locate(a, 2e-5))):
        for i in range(400):
            s_i = noise if np.ndim(noise) == 0 else (noise[i].tolist() if i % 2 else noise[i])
            one = loc.locate_one(tuple(a[i].tolist()) if i % 3 else a[i], s_i)
            assert (one.reason, one.flags) == (int(many.reason[i]), int(many.flags[i])), (method, i)
            got = (one.x, one.y, *one.cov, one.amplitude)
            want = (many.x[i], many.y[i], many.vxx[i], many.vxy[i], many.vyy[i], many.amplitude[i])
            assert all(type(v) is float for v in got)
            assert np.allclose(got, want, rtol=1e-9, atol=1e-12 * (1 + abs(want[2]) + abs(want[4]))), (method, i)


# ------------------------------------------------------------------ numerical care

finite = st.floats(-10.0, 10.0, allow_nan=False)
any_float = st.one_of(finite, st.sampled_from([0.0, -0.0, np.nan, np.inf, -np.inf, 1e300, -1e300, 5e-324]))


@settings(max_examples=300, deadline=None)
@given(a=st.lists(any_float, min_size=4, max_size=4), s=st.lists(any_float, min_size=4, max_size=4),
       method=st.sampled_from(METHODS))
def test_nothing_non_finite_ever_leaves_the_locator(locators, a, s, method):
    e = locators[method].locate_one(a, [abs(v) if np.isfinite(v) else v for v in s])
    vals = (e.x, e.y, e.amplitude, e.chi2, *e.cov)
    assert all(math.isfinite(v) for v in vals)
    if e.ok:
        assert 0 <= e.x <= W and 0 <= e.y <= H and e.cov[0] >= 0 and e.cov[2] >= 0
    else:
        assert e.reason in (NON_FINITE, TOO_SMALL, SIGN_MIXED, SATURATED) and vals == (0.0,) * 7


@settings(max_examples=100, deadline=None)
@given(a=st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3), method=st.sampled_from(METHODS))
def test_a_zero_sum_gives_no_touch(locators, a, method):
    amps = [*a, -(a[0] + a[1] + a[2])]
    e = locators[method].locate_one(amps, 1e-3)
    assert e.reason in (TOO_SMALL, SIGN_MIXED)


@settings(max_examples=100, deadline=None)
@given(x=st.floats(15, 85), y=st.floats(15, 85), k=st.integers(0, 3), neg=st.floats(0.01, 0.5),
       method=st.sampled_from(METHODS))
def test_a_sign_mixed_pulse_gives_no_touch(film, locators, x, y, k, neg, method):
    a = film.split(x, y) * 0.01
    a[k] = -neg * 0.01  # opposite sign, far beyond the 1e-6 V noise
    assert locators[method].locate_one(a, 1e-6).reason == SIGN_MIXED


def test_ml_tolerates_a_small_share_dipping_below_zero_within_its_noise(film, locators):
    a = film.split(50.0, 50.0) * 0.01
    a[2] = -1e-6
    assert locators["ml"].locate_one(a, 1e-6).reason == OK  # 1 sigma below 0: noise
    assert locators["ml"].locate_one(a, 1e-7).reason == SIGN_MIXED  # 10 sigma: not this pulse's share
    assert locators["isoline"].locate_one(a, 1e-6).reason == SIGN_MIXED  # ratios need same-sign shares


@settings(max_examples=60, deadline=None)
@given(x=st.floats(10, 90), y=st.floats(10, 90), k=st.integers(0, 3), method=st.sampled_from(METHODS))
def test_a_saturated_channel_is_refused_or_fitted_without_it_and_flagged(film, locators, x, y, k, method):
    a = film.split(x, y) * 4.0
    a[k] = 2.5  # at the rail (saturation 2 V)
    e = locators[method].locate_one(a, 1e-4)
    if method in ("ml", "bayes"):
        assert e.ok and e.flags & SAT_FIT
        assert e.cov[0] > 0 and math.isfinite(e.cov[0])
    else:
        assert e.reason == SATURATED
    a[(k + 1) % 4] = 2.5  # two railed channels: nobody can place it
    assert locators[method].locate_one(a, 1e-4).reason == SATURATED


@settings(max_examples=60, deadline=None)
@given(corner=st.integers(0, 3), d=st.floats(0.0, 1.0), method=st.sampled_from(("isoline", "ml", "bayes")))
def test_a_touch_next_to_an_electrode_is_flagged(film, model, locators, corner, d, method):
    # (within the model's near radius, 2 mm: two film nodes, where the point
    # electrode and R_ex matter; SNR 1000)
    ex, ey = model.electrodes[corner]
    x = ex + (d if ex == 0 else -d)
    y = ey + (d if ey == 0 else -d)
    e = locators[method].locate_one(film.split(x, y) * 0.01, 1e-5)
    assert e.ok and e.flags & NEAR_ELECTRODE
    far = locators[method].locate_one(film.split(50.0, 40.0) * 0.01, 1e-5)
    assert far.ok and not far.flags & NEAR_ELECTRODE


@settings(max_examples=60, deadline=None)
@given(k=st.integers(0, 3), share=st.floats(0.9990, 0.99999), method=st.sampled_from(METHODS))
def test_amplitudes_no_point_of_the_pad_makes_are_off_the_pad(film, locators, k, share, method):
    # more of the pulse on one electrode than even a touch on it sends there
    assert share > film.node_fractions.max()
    a = np.full(4, (1 - share) / 3)
    a[k] = share
    e = locators[method].locate_one(a * 0.01, 1e-7)
    assert e.ok and e.flags & OFF_PAD and 0 <= e.x <= W and 0 <= e.y <= H


def test_overlap_flag_from_the_detectors_misfit(film, locators):
    a = film.split(40.0, 60.0) * 0.01
    assert not locators["ml"].locate_one(a, 1e-6, misfit=0.5).flags & OVERLAP
    assert locators["ml"].locate_one(a, 1e-6, misfit=12.0).flags & OVERLAP


def test_unknown_method_and_bad_table():
    m = model_for_film(get_film())
    with pytest.raises(ConfigError, match="method"):
        TouchLocator(m, "isobar")
    with pytest.raises(ConfigError, match="ratio_approx"):
        TouchLocator(m, "ratio_approx")  # needs the film's branch resistances
    with pytest.raises(ConfigError, match="table"):
        TouchLocator(m, "isoline", table=4)


# ------------------------------------------------------------------ stage


def _stage(**kw) -> Locator:
    return Locator(Locator.Params(**kw), StageContext(node="locator"))


@pytest.mark.parametrize("method", METHODS)
def test_stage_touch_carries_covariance_amplitude_and_method(film, method):
    stage = _stage(method=method)
    a = film.split(42.0, 58.0) * -4e-3  # a negative pulse
    sp = Spike(index=777, rate=1e4, amplitudes=tuple(a), snr=80.0, noise=2e-5, peak=tuple(a),
               channel_noise=(1e-5,) * 4, pulse_snr=400.0)
    (port, t), = stage.process("spike", sp)
    assert port == "touch" and isinstance(t, Touch) and t.method == method
    assert t.index == 777 and t.snr == 400.0 and t.amplitude == pytest.approx(a.sum(), rel=1e-4)
    assert t.sigma_x > 0 and t.sigma_y > 0
    assert t.sigma == pytest.approx(math.sqrt((t.sigma_x ** 2 + t.sigma_y ** 2) / 2))
    assert abs(t.cov_xy) <= t.sigma_x * t.sigma_y
    if method in ("isoline", "ml", "bayes"):
        assert abs(t.x - 42.0) < 0.1 and abs(t.y - 58.0) < 0.1
    # the profile's force curve: a 4 mV pulse is a light touch, well inside 0-50 N
    assert 0.1 < t.force < 10.0
    ev = t.to_event()
    assert {"x", "y", "force", "sigma", "sigma_x", "sigma_y", "cov_xy"} <= set(ev)


def test_stage_counts_reasons_and_flags():
    stage = _stage(method="ml")
    for a in [(0.0, 0.0, 0.0, 0.0), (float("nan"), 1.0, 1.0, 1.0), (0.3, 0.2, -0.1, 0.2), (2.4, 2.4, 0.1, 0.1)]:
        assert list(stage.process("spike", Spike(index=1, rate=1e4, amplitudes=a, noise=1e-3))) == []
    assert stage.counters["too_small"] == 1 and stage.counters["non_finite"] == 1
    assert stage.counters["sign_mixed"] == 1 and stage.counters["saturated"] == 1
    assert stage.metrics()["non_finite"] == 1.0
    succ = _stage(method="ml")
    succ.restore(stage.state())
    assert succ.counters == stage.counters


def test_stage_refuses_a_missing_calibration(tmp_path):
    with pytest.raises(ConfigError, match="no such calibration"):
        _stage(calibration=str(tmp_path / "nope.json"))


def test_bench_per_spike_speed_times_every_method_on_the_same_pulses():
    from bioai2d.locate.bench import per_spike_speed
    from bioai2d.locate.model import model_for_film
    from bioai2d.sensor.film import film_for_profile
    from bioai2d.sensor.profile import default_profile

    film = film_for_profile(default_profile())
    rows = per_spike_speed(model_for_film(film), film, [300.0, 1000.0], np.random.default_rng(1), n=20, passes=1)
    assert [r["snr"] for r in rows] == [300.0, 1000.0]
    for r in rows:  # figures, not verdicts: every method timed, finite and positive
        assert all(0 < r[m] < 1e6 for m in ("ratio", "isoline", "ml", "bayes"))
        assert r["ml/isoline"] == pytest.approx(r["ml"] / r["isoline"])


# ------------------------------------------------------------ the disk cache of the tables


def _small_film_model():
    from bioai2d.locate.model import ForwardModel

    f = get_film(60.0, 40.0, (21, 17), 1e8, 1e6)
    return ForwardModel.from_film(f)


def _fingerprint(m, T):
    return (m._coef.tobytes(), T.table.tobytes(), T.curves[0].r.tobytes(), T.curves[0].pos.tobytes(),
            T.curves[1].r.tobytes(), T.curves[1].pos.tobytes())


def test_cached_tables_are_the_built_ones_bit_for_bit(tmp_path, monkeypatch):
    monkeypatch.setenv("BIOAI2D_CACHE", "off")
    m0 = _small_film_model()
    built = _fingerprint(m0, M.IsolineTable(m0, 24))
    monkeypatch.delenv("BIOAI2D_CACHE")
    monkeypatch.delenv("BIOAI2D_CACHE_DIR", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))  # honoured
    m1 = _small_film_model()
    first = _fingerprint(m1, M.IsolineTable(m1, 24))
    files = sorted(p.name.split("-")[0] for p in (tmp_path / "bioai2d").iterdir())
    assert files == ["isoline", "model", "radius"]
    m2 = _small_film_model()
    T2 = M.IsolineTable(m2, 24)
    assert _fingerprint(m2, T2) == first == built
    assert m2.near_radius == m1.near_radius == m0.near_radius
    # and the lookups of a table read back are the built table's
    rx, ry = m0.ratios(np.array([10.0, 30.0, 55.0]), np.array([5.0, 20.0, 39.0]))
    assert np.array_equal(T2.lookup(rx, ry), M.IsolineTable(m0, 24).lookup(rx, ry))


def test_a_damaged_cache_file_is_rebuilt_and_an_unwritable_one_ignored(tmp_path, monkeypatch):
    monkeypatch.setenv("BIOAI2D_CACHE_DIR", str(tmp_path / "c"))
    m = _small_film_model()
    ref = M.IsolineTable(m, 20).table.tobytes()
    for p in (tmp_path / "c").glob("isoline-*.npz"):
        p.write_bytes(p.read_bytes()[:100])  # truncated
    assert M.IsolineTable(_small_film_model(), 20).table.tobytes() == ref
    for p in (tmp_path / "c").glob("isoline-*.npz"):
        p.write_bytes(b"not a zip at all")
    assert M.IsolineTable(_small_film_model(), 20).table.tobytes() == ref
    # a folder that cannot be created (a file in its way): built, nothing raised
    (tmp_path / "blocked").write_text("a file, not a folder")
    monkeypatch.setenv("BIOAI2D_CACHE_DIR", str(tmp_path / "blocked" / "sub"))
    assert M.IsolineTable(_small_film_model(), 20).table.tobytes() == ref


def test_the_cache_keeps_a_bounded_number_of_files(tmp_path, monkeypatch):
    from bioai2d.locate import cache

    monkeypatch.setenv("BIOAI2D_CACHE_DIR", str(tmp_path))
    for k in range(7):
        got = cache.cached_arrays("t", cache.digest("t", [str(k)]), lambda k=k: {"a": np.full(3, float(k))}, keep=3)
        assert got["a"][0] == k
    assert len(list(tmp_path.glob("t-*.npz"))) == 3
    # a hit returns the stored arrays without building
    key = cache.digest("t", ["6"])
    assert cache.cached_arrays("t", key, lambda: pytest.fail("rebuilt"), keep=3)["a"][0] == 6.0
    monkeypatch.setenv("BIOAI2D_CACHE", "off")
    assert cache.cache_dir() is None


def test_the_cache_folder_follows_the_environment(tmp_path, monkeypatch):
    from bioai2d.locate import cache

    for var in ("BIOAI2D_CACHE", "BIOAI2D_CACHE_DIR", "CACHE_DIRECTORY", "XDG_CACHE_HOME"):
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "bioai2d"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/ignored")
    assert cache.cache_dir() == tmp_path / "home" / ".cache" / "bioai2d"
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache.cache_dir() == tmp_path / "xdg" / "bioai2d"
    monkeypatch.setenv("CACHE_DIRECTORY", str(tmp_path / "unit"))  # systemd's CacheDirectory=
    assert cache.cache_dir() == tmp_path / "unit"
    monkeypatch.setenv("BIOAI2D_CACHE_DIR", str(tmp_path / "mine"))
    assert cache.cache_dir() == tmp_path / "mine"
    monkeypatch.setenv("BIOAI2D_CACHE", "off")
    assert cache.cache_dir() is None


def test_the_one_pulse_normal_equations_are_the_models(model):
    """_gauss_newton_at (the ml one-pulse inner loop, written out) against the same
    quantities from ForwardModel.evaluate in numpy, on and off the pad (mirrored)."""
    rng = np.random.default_rng(3)
    for _ in range(200):
        x, y = rng.uniform(-30, 130), rng.uniform(-30, 130)
        b = rng.uniform(0.01, 0.3, 4)
        w = 1.0 / rng.uniform(1e-5, 1e-3, 4) ** 2
        got = M._gauss_newton_at(model, float(x), float(y), b.tolist(), w.tolist(), (w * b).tolist())
        f, fx, fy = (a[0] for a in model.evaluate(np.array([x]), np.array([y])))
        A = np.sum(w * b * f) / np.sum(w * f * f)
        r = b - A * f
        J = np.stack([A * fx, A * fy, f], axis=-1)
        H = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        want = [A, H[0, 0], H[0, 1], H[0, 2], H[1, 1], H[1, 2], H[2, 2], *g, np.sum(w * r * r)]
        scale = [abs(A), *[np.sqrt(abs(H[i, i] * H[j, j])) for i, j in ((0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2))],
                 *np.sqrt(np.diag(H) * np.sum(w * r * r)), np.sum(w * b * b)]
        for k, (a, e, s) in enumerate(zip(got, want, scale)):
            assert abs(a - e) <= 1e-9 * s + 1e-300, (k, a, e)
