"""Film forward model: Kirchhoff, reciprocity, symmetries, monotone ratios, the seed's eq. 22-25."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse.linalg as spla

from bioai2d.errors import ConfigError, InputError
from bioai2d.sensor.film import Film, get_film

W = H = 100.0


@pytest.fixture(scope="module")
def film() -> Film:
    return get_film()


def _points(n=200, seed=0, lo=0.0, hi=1.0):
    rng = np.random.default_rng(seed)
    return rng.uniform(lo * W, hi * W, n), rng.uniform(lo * H, hi * H, n)


def test_fractions_sum_to_one_and_are_positive(film):
    x, y = _points()
    f = film.split(x, y)
    assert f.shape == (200, 4)
    assert np.allclose(f.sum(axis=-1), 1.0, atol=1e-12)
    assert np.all(f > 0)
    # scalar and grid-shaped inputs broadcast
    assert film.split(30.0, 40.0).shape == (4,)
    assert film.split(np.zeros((3, 5)), 1.0).shape == (3, 5, 4)


def test_reciprocity_matches_direct_injection():
    """Four solves + reciprocity == one direct solve per injection node."""
    film = Film(width=60, height=40, nodes=(13, 9))
    L = film._assemble().tocsc() / film.sheet_resistance  # siemens
    nx, ny = film.nodes
    for ix, iy in [(0, 0), (3, 2), (6, 4), (12, 8), (1, 7)]:
        e = np.zeros(nx * ny)
        e[iy * nx + ix] = 1.0  # 1 A injected at the node
        v = spla.spsolve(L, e)
        currents = v[film._corner_nodes] / film.r_ex
        assert currents.sum() == pytest.approx(1.0, rel=1e-9)  # Kirchhoff
        x, y = film.node_xy(ix, iy)
        assert np.allclose(film.split(x, y), currents, rtol=1e-9, atol=1e-12)


def test_mirror_symmetries(film):
    x, y = _points(seed=1)
    f = film.split(x, y)
    # x -> W - x: E1 (W,H) <-> E4 (0,H), E2 (W,0) <-> E3 (0,0)
    assert np.allclose(film.split(W - x, y)[:, [3, 2, 1, 0]], f, atol=1e-12)
    # y -> H - y: E1 (W,H) <-> E2 (W,0), E3 (0,0) <-> E4 (0,H)
    assert np.allclose(film.split(x, H - y)[:, [1, 0, 3, 2]], f, atol=1e-12)
    # square pad, (x, y) -> (y, x): E1 and E3 stay, E2 (W,0) <-> E4 (0,H)
    assert np.allclose(film.split(y, x)[:, [0, 3, 2, 1]], f, atol=1e-12)
    assert np.allclose(film.split(W / 2, H / 2), 0.25, atol=1e-12)


def test_nearest_electrode_gets_the_most(film):
    for (ex, ey), k in zip(film.electrodes, range(4)):
        px = ex + (W / 2 - ex) * 0.2
        py = ey + (H / 2 - ey) * 0.2
        f = film.split(px, py)
        assert np.argmax(f) == k


def test_ratios_grow_with_position(film):
    g = np.linspace(0, W, 41)
    for c in (10.0, 35.0, 50.0, 80.0):
        rx, _ = film.ratios(g, np.full_like(g, c))
        _, ry = film.ratios(np.full_like(g, c), g)
        assert np.all(np.diff(rx) > 0)
        assert np.all(np.diff(ry) > 0)
    rx, ry = film.ratios(W / 2, H / 2)
    assert rx == pytest.approx(0.5) and ry == pytest.approx(0.5)


def test_bilinear_interpolation_exact_at_nodes_and_continuous(film):
    ix, iy = np.array([0, 10, 37, 100]), np.array([0, 64, 50, 100])
    x, y = film.node_xy(ix, iy)
    assert np.allclose(film.split(x, y), film.node_fractions[ix, iy], atol=1e-14)
    # continuous across a cell edge
    eps = 1e-9
    assert np.allclose(film.split(30.0 - eps, 47.3), film.split(30.0 + eps, 47.3), atol=1e-9)


def test_voltages_follow_ohms_law(film):
    x, y = _points(20, seed=2)
    i = np.linspace(1e-7, 1e-6, 20)
    v = film.voltages(x, y, i)
    assert np.allclose(v.sum(axis=-1), i * film.r_ex)  # all current leaves through R_ex
    assert np.allclose(v, film.split(x, y) * (i * film.r_ex)[:, None])


def test_seed_equivalent_circuit_eq22_to_25(film):
    """With R_k the film resistance seen by branch k, eq. 22 holds exactly, and
    eq. 24 (R_ex ignored) agrees in the interior to within R_ex / R_k."""
    ix = np.array([50, 30, 70, 40, 25, 60, 3, 1])
    iy = np.array([50, 40, 65, 25, 75, 55, 2, 1])
    R = film.effective_resistances(ix, iy)  # (n, 4) ohm
    assert np.all(R > 0)
    x, y = film.node_xy(ix, iy)
    rx, ry = film.ratios(x, y)
    g = 1.0 / (film.r_ex + R)  # eq. 22/23
    assert np.allclose(rx, (g[:, 0] + g[:, 1]) / g.sum(axis=1), atol=1e-9)
    assert np.allclose(ry, (g[:, 0] + g[:, 3]) / g.sum(axis=1), atol=1e-9)
    g0 = 1.0 / R  # eq. 24/25
    rx24 = (g0[:, 0] + g0[:, 1]) / g0.sum(axis=1)
    ry24 = (g0[:, 0] + g0[:, 3]) / g0.sum(axis=1)
    err = np.maximum(np.abs(rx24 - rx), np.abs(ry24 - ry))
    bound = film.r_ex / R.min(axis=1)
    interior = slice(0, 6)
    assert np.all(R[interior] > 50 * film.r_ex)  # the seed: film >> R_ex (> 100 MOhm vs 1 MOhm)
    assert np.all(err[interior] < bound[interior])
    assert np.all(err[interior] < 5e-3)
    # close to an electrode R_3 is small and eq. 24 is off by more than in the interior
    assert err[-1] > 5 * err[interior].max()


def test_low_film_resistance_splits_evenly():
    # when R_ex dominates (film << R_ex), the four branches are equal: 1/4 each
    f = Film(nodes=(41, 41), sheet_resistance=1e2).split(*_points(50, seed=3))
    assert np.allclose(f, 0.25, atol=1e-3)


def test_invalid_parameters_and_points():
    for kw, field in [
        (dict(width=0), "width"),
        (dict(height=-5), "height"),
        (dict(sheet_resistance=float("nan")), "sheet_resistance"),
        (dict(r_ex=0), "r_ex"),
        (dict(nodes=(1, 10)), "nodes"),
        (dict(nodes="x"), "nodes"),
    ]:
        with pytest.raises(ConfigError, match=field):
            Film(**kw)
    film = get_film()
    with pytest.raises(InputError):
        film.split(101.0, 50.0)
    with pytest.raises(InputError):
        film.split(np.nan, 50.0)


def test_get_film_is_shared(film):
    assert get_film() is film
    assert get_film(100, 100, 101) is film
    assert not film.node_fractions.flags.writeable


# ------------------------------------------------------- profiles: non-uniform film, electrodes

from bioai2d.sensor.film import film_for_profile, thickness_map  # noqa: E402
from bioai2d.sensor.profile import SensorProfile, default_profile  # noqa: E402


def _ring(edge_thickness=3.0, edge_width=8.0, marangoni=0.0, nodes=61):
    return SensorProfile(film={"nodes": nodes, "nonuniformity": {
        "model": "edge", "edge_thickness": edge_thickness, "edge_width": edge_width, "marangoni": marangoni}})


def test_default_profile_film_is_the_default_film(film):
    f = film_for_profile(default_profile())
    assert f is film_for_profile(default_profile())  # factorised once
    x, y = _points(50, seed=4)
    assert np.allclose(f.split(x, y), film.split(x, y), atol=1e-13)


def test_coffee_ring_film_conserves_current_and_keeps_the_symmetries():
    f = film_for_profile(_ring())
    x, y = _points(100, seed=5)
    s = f.split(x, y)
    assert np.allclose(s.sum(axis=-1), 1.0, atol=1e-12) and np.all(s > 0)
    # a symmetric rim keeps the pad's mirror symmetries
    assert np.allclose(f.split(W - x, y)[:, [3, 2, 1, 0]], s, atol=1e-9)
    assert np.allclose(f.split(y, x)[:, [0, 3, 2, 1]], s, atol=1e-9)
    # the reciprocity shortcut still equals a direct solve of the non-uniform network
    L = f._assemble().tocsc() / f.sheet_resistance
    nx, ny = f.nodes
    for ix, iy in [(5, 7), (30, 30), (50, 12)]:
        e = np.zeros(nx * ny)
        e[iy * nx + ix] = 1.0
        v = spla.spsolve(L, e)
        assert np.allclose(f.split(*f.node_xy(ix, iy)), v[f._corner_nodes] / f.r_ex, rtol=1e-8)


def test_the_rim_thickness_moves_the_ratio_span_monotonically():
    """With point electrodes the split is dominated by the spreading resistance
    round each corner electrode (see the module doc). The corners lie in the
    rim, so a thicker rim lowers that resistance and lets the film's bulk speak:
    the ratios spread; a thinner rim squeezes them. Either way they stay
    monotone: the isolines bend (Supp. Fig. 15a(ii)) but still order the pad."""
    g = np.linspace(10, 90, 9)
    spans = []
    for f in (film_for_profile(_ring(0.3)), Film(nodes=(61, 61)), film_for_profile(_ring(2.0)),
              film_for_profile(_ring(5.0))):
        rx, _ = f.ratios(g, np.full_like(g, 50.0))
        assert np.all(np.diff(rx) > 0)
        spans.append(rx[-1] - rx[0])
    assert spans == sorted(spans) and spans[0] < spans[-1] / 2


def test_uniform_thickness_is_a_lower_sheet_resistance():
    t = np.full((41, 41), 4.0)
    a = Film(nodes=(41, 41), thickness=t)
    b = Film(nodes=(41, 41), sheet_resistance=DEFAULT_SHEET / 4.0)
    x, y = _points(30, seed=6)
    assert np.allclose(a.split(x, y), b.split(x, y), atol=1e-12)


DEFAULT_SHEET = Film(nodes=(3, 3)).sheet_resistance


def test_grid_map_equals_the_same_map_given_parametrically():
    p = _ring(3.0, 10.0, nodes=41)
    t = thickness_map(p.film.nonuniformity, W, H, (41, 41))
    grid = SensorProfile(film={"nodes": 41, "nonuniformity": {"model": "grid", "values": t.T.tolist()}})
    x, y = _points(40, seed=7)
    assert np.allclose(film_for_profile(grid).split(x, y), film_for_profile(p).split(x, y), atol=1e-12)


def test_marangoni_variation_is_a_fixed_pad_and_breaks_the_symmetry():
    a = thickness_map(_ring(marangoni=0.3).film.nonuniformity, W, H, (61, 61))
    b = thickness_map(_ring(marangoni=0.3).film.nonuniformity, W, H, (61, 61))
    assert np.array_equal(a, b)
    sym = thickness_map(_ring().film.nonuniformity, W, H, (61, 61))
    assert np.std(np.log(a / sym)) == pytest.approx(0.3, rel=0.05)
    f = film_for_profile(_ring(marangoni=0.3))
    assert not np.allclose(f.split(30.0, 50.0)[[3, 2, 1, 0]], f.split(70.0, 50.0), atol=1e-3)


def test_electrodes_off_the_corners():
    p = SensorProfile(film={"nodes": 51}, electrodes={"E1": [95, 95], "E2": [95, 5], "E3": [5, 5], "E4": [5, 95]})
    f = film_for_profile(p)
    want = np.array([[95, 95], [95, 5], [5, 5], [5, 95]])
    assert np.all(np.abs(f.electrodes - want) <= f.dx / 2 + 1e-9)  # snapped to the nearest node
    x, y = _points(60, seed=8)
    assert np.allclose(f.split(x, y).sum(axis=-1), 1.0, atol=1e-12)
    for k, (ex, ey) in enumerate(f.electrodes):
        assert np.argmax(f.split(ex + 1.0 * np.sign(50 - ex), ey + 1.0 * np.sign(50 - ey))) == k
    with pytest.raises(ConfigError, match="same film node"):
        Film(nodes=(11, 11), electrodes=[(100, 100), (100, 0), (0, 0), (0.5, 0.5)])
