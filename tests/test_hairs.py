"""The hair array: every hair a moving contact passes fires, ~v/p, and the inverted U of Supp. Table 3."""

from __future__ import annotations

import math

import numpy as np
import pytest

from bioai2d.sensor.hairs import Episode, HairArray
from bioai2d.sensor.profile import SensorProfile, default_profile

DT = 1e-3


def sweep(x0, y0, x1, y1, v, force=1.0):
    """A probe sliding from (x0, y0) to (x1, y1) at v mm/s, touching down and lifting off in 20 ms."""
    L = math.hypot(x1 - x0, y1 - y0)
    n = int(round(L / v / DT)) + 1
    u = np.linspace(0, 1, n)
    return Episode(0.0, DT, x0 + (x1 - x0) * u, y0 + (y1 - y0) * u, np.full(n, force), 0.02, 0.02)


def passed(ha, ep):
    """Hairs that fired because the contact moved past them (not the one under it at lift-off)."""
    return int(np.sum(ha.fire([ep]).t_out < ep.t_end))


def rate(ha, v, rows=range(5, 45), length=80.0):
    """Firing rate (hairs/s) of strokes along the lattice, averaged over many rows of hairs."""
    p = ha.pitch
    counts = [passed(ha, sweep(10, ha.oy + (r + 0.5) * p, 10 + length, ha.oy + (r + 0.5) * p, v)) for r in rows]
    return float(np.mean(counts)) / (length / v)


def test_a_slow_stroke_fires_every_hair_it_passes_once():
    ha = HairArray(default_profile())
    ep = sweep(11.0, 41.0, 89.0, 41.0, 5.0)
    ev = ha.fire([ep])
    cells = {(int(i), int(j)) for i, j in zip(*ha.cell(ep.x, ep.y))}
    fired = list(zip(ev.hair_i.tolist(), ev.hair_j.tolist()))
    assert set(fired) == cells and len(fired) == len(cells)
    # each fires as the finger leaves its cell: at v/p, spaced p/v apart
    gaps = np.diff(np.sort(ev.t_out))
    assert np.allclose(gaps[1:-1], ha.pitch / 5.0, rtol=1e-6)
    # and the pulse sits where the hair stands, within half a pitch of the path
    assert np.all(np.abs(ev.y - 41.0) <= ha.pitch / 2)


def firing_interval(ha, v, rows):
    """Mean time between successive hairs firing along strokes on the lattice's rows (s)."""
    p = ha.pitch
    gaps = []
    for r in rows:
        ep = sweep(10, ha.oy + (r + 0.5) * p, 90, ha.oy + (r + 0.5) * p, v)
        t = np.sort(ha.fire([ep]).t_out)
        gaps.extend(np.diff(t[t < ep.t_end]))
    return float(np.mean(gaps))


@pytest.mark.parametrize("v", [2.0, 5.0, 10.0])
def test_slow_strokes_fire_at_v_over_p(v):
    for pitch, rows in ((2.0, range(5, 45)), (4.0, range(2, 22))):
        ha = HairArray(SensorProfile(hairs={"pitch": pitch}))
        # (the rare slow hair that cannot bend in time makes one interval twice as long)
        assert 1.0 / firing_interval(ha, v, rows) == pytest.approx(v / pitch, rel=5e-3)
        # and by counting: all of them fire (+-1 hair at the ends of the 80 mm path)
        assert rate(ha, v, rows) == pytest.approx(v / pitch, abs=1.5 * v / 80)


def test_a_diagonal_stroke_crosses_more_cells():
    ha = HairArray(default_profile())
    # Offsets off the lattice's corners: a path within a hair's bending distance of
    # a corner cuts that cell too short for its hair to fire (the same physics as the
    # inverted U); at 2 mm/s that distance is well under these offsets.
    counts = [passed(ha, sweep(10 + k, 10, 70 + k, 70, 2.0)) for k in np.linspace(0.3, 1.7, 8)]
    # every cell boundary crossed is one hair: |dx|/p + |dy|/p, v (|cos| + |sin|) / p
    assert np.mean(counts) == pytest.approx(2 * 60 / ha.pitch, abs=2)


def test_firing_rate_against_stroking_speed_is_an_inverted_u():
    """Supp. Table 3: optimum 30-80 mm/s, a response over 0-300 mm/s."""
    ha = HairArray(default_profile())
    speeds = np.array([5, 10, 20, 30, 40, 50, 60, 80, 100, 150, 200, 300], dtype=float)
    r = np.array([rate(ha, v) for v in speeds])
    best = speeds[np.argmax(r)]
    assert 30 <= best <= 80, dict(zip(speeds, r.round(2)))
    peak = r.max()
    assert r[0] < 0.3 * peak and r[-1] < 0.3 * peak  # falls off on both sides ...
    assert r[-1] > 0  # ... but still responds at 300 mm/s
    assert np.all(np.diff(r[speeds <= best]) > 0) and np.all(np.diff(r[speeds >= best]) < 0)


def test_the_peak_moves_with_the_hairs_recovery_time():
    """A hair that recovers faster keeps up with faster strokes: the optimum moves up."""
    speeds = [20, 30, 40, 50, 60, 80, 100, 150, 200]
    best = []
    for rec in (0.036, 0.018, 0.009):
        ha = HairArray(SensorProfile(hairs={"recovery": rec}))
        best.append(speeds[int(np.argmax([rate(ha, v, rows=range(5, 25)) for v in speeds]))])
    assert best[0] < best[1] < best[2]


def test_a_hair_engaged_again_before_it_recovered_gives_less():
    prof = SensorProfile(hairs={"variability": 0.0, "charge_variability": 0.0})
    ha = HairArray(prof)
    tau = prof.hairs.recovery

    def tap(t0):
        n = 31  # 30 ms
        return Episode(t0, DT, np.full(n, 41.0), np.full(n, 41.0), np.full(n, 2.0), 0.005, 0.005)

    for gap in (10 * tau, 2 * tau, 1.0 * tau, 0.4 * tau):
        ev = ha.fire([tap(0.0), tap(0.03 + gap)])
        ready = 1 - math.exp(-gap / tau)
        if ready < prof.hairs.fire_fraction:
            assert len(ev) == 1  # not recovered enough to fire at all
        else:
            assert len(ev) == 2 and ev.area[1] / ev.area[0] == pytest.approx(ready, rel=1e-9)


def test_contact_area_grows_with_force_over_the_whole_range_and_saturates():
    ha = HairArray(default_profile())
    f = np.array([0.1, 0.3, 1, 3, 10, 30, 50])
    a = ha.contact_area(f)
    assert np.all(np.diff(a) > 0) and np.all(a < ha.area)
    assert a[-1] > 0.8 * ha.area and a[0] < 0.15 * ha.area
