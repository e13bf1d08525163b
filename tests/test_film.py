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
