"""The locator stage's force: its plain-float evaluation of the force curve is the curve's own."""

from __future__ import annotations

import math

import numpy as np

from bioai2d.locate.force import F_MAX, ForceCurve
from bioai2d.stage import StageContext
from bioai2d_plugins.locator import Locator, _OneForce


def test_the_stages_scalar_force_is_the_force_curves_to_round_off():
    st = Locator(Locator.Params(), StageContext(node="locator"))
    curve, fast = st.force_curve, st._force
    a0, a1 = curve.amplitude[0], curve.amplitude[-1]
    amps = np.concatenate([
        np.geomspace(a0 / 100, a1 * 1e6, 5000), -np.geomspace(a0 / 10, a1 * 10, 500), np.asarray(curve.amplitude),
        [0.0, 5e-324, np.nextafter(a0, 0), np.nextafter(a1, np.inf), 1e300]])
    with np.errstate(over="ignore"):
        for a in amps:
            want, got = curve.one(a), fast(a)
            assert math.isfinite(got) and 0.0 <= got <= F_MAX
            assert abs(got - want) <= 1e-12 * want, (a, want, got)
    # no number: the curve's answer (the stage then reports it as is)
    for bad in (np.nan, np.inf, -np.inf):
        assert fast(bad) == curve.one(bad) == F_MAX


def test_a_calibrations_curve_is_evaluated_the_same_way():
    c = ForceCurve((1e-3, 2e-3, 8e-3), (0.5, 3.0, 40.0))
    fast = _OneForce(c)
    for a in np.linspace(0, 2e-2, 2001):
        assert abs(fast(a) - c.one(a)) <= 1e-12 * max(c.one(a), 1e-300)
