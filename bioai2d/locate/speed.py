"""Stroking speed from the spike rate: the inverted U, and which side of it a stroke is on.

A contact sliding at speed ``v`` crosses hair cells at ``kappa v / p`` per
second (``p`` the lattice pitch, ``kappa = |cos| + |sin|`` of the stroke's angle
to the lattice; 4/pi on average over directions). A hair fires only if it bent
to ``fire_fraction`` of full contact before the finger left its cell: with the
critically damped bend ``1 - (1 + u) e^-u`` that takes ``u* tau`` seconds, and
the hairs' time constants are log-normal around ``recovery`` with log-sigma
``variability`` (bioai2d.sensor.hairs, the profile's HairProfile). So

    rate(v) = (kappa v / p) * Phi( ln(p / (kappa v u* tau0)) / s )

rises as v / p for slow strokes (every hair fires), peaks where the dwell
``p / (kappa v)`` is about ``u* tau0``, and falls for fast ones (hairs have no
time to bend): the seed's inverted U (Supp. Table 3: optimum 30-80 mm/s).

The inverse is ambiguous: every rate below the peak is made by one slow and
one fast stroke. :meth:`RateSpeed.speed` resolves it with a hint: the track's
own speed from its positions (unambiguous, but noisy at one pulse per hair
pitch) picks the branch, and the rate then gives the value on that branch.
Without a hint it takes the slow branch (affective touch is slow; the C-LTMR
optimum is 1-10 cm/s). A rate above the curve's maximum maps to the optimum.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr


@dataclass(frozen=True)
class RateSpeed:
    pitch: float  # mm
    tau0: float  # s
    spread: float  # log-sigma of the hairs' time constants
    fire_fraction: float
    kappa: float = 4.0 / math.pi

    @classmethod
    def from_profile(cls, profile, kappa: float = 4.0 / math.pi) -> "RateSpeed":
        h = profile.hairs
        return cls(float(h.pitch), float(h.recovery), float(h.variability), float(h.fire_fraction), kappa)

    @property
    def u_star(self) -> float:
        ff = self.fire_fraction
        from scipy.optimize import brentq  # here: importing scipy.optimize costs ~0.2 s of start-up

        return brentq(lambda u: 1.0 - (1.0 + u) * math.exp(-u) - ff, 1e-9, 100.0)

    def rate(self, v) -> np.ndarray:
        """Expected pulses per second of one contact stroking at ``v`` mm/s."""
        v = np.maximum(np.asarray(v, dtype=float), 1e-9)
        dwell = self.pitch / (self.kappa * v)
        arg = np.log(dwell / (self.u_star * self.tau0))
        p = ndtr(arg / self.spread) if self.spread > 0 else (arg >= 0).astype(float)
        return self.kappa * v / self.pitch * p

    def _grid(self):
        g = self.__dict__.get("_g")
        if g is None:
            v = np.geomspace(0.1, 5000.0, 2000)
            r = self.rate(v)
            k = int(np.argmax(r))
            g = (v, r, k)
            object.__setattr__(self, "_g", g)
        return g

    @property
    def optimum(self) -> tuple[float, float]:
        """(speed mm/s, rate /s) at the top of the inverted U."""
        v, r, k = self._grid()
        return float(v[k]), float(r[k])

    def branches(self, rate: float) -> tuple[float, float]:
        """(slow, fast) speeds that give ``rate`` (both the optimum if it is at or above the peak)."""
        v, r, k = self._grid()
        if not (rate > 0 and math.isfinite(rate)):
            return 0.0, float(v[-1])
        if rate >= r[k]:
            return float(v[k]), float(v[k])
        sides = self._sides()
        if sides is not None:  # (the tracker asks once a touch: np.interp on a scalar was ~5 us)
            (rs, vs), (rf, vf) = sides
            return _interp(float(rate), rs, vs), _interp(float(rate), rf, vf)
        slow = float(np.interp(rate, r[: k + 1], v[: k + 1]))
        # the falling side, reversed so the rates increase
        fast = float(np.interp(rate, r[k:][::-1], v[k:][::-1]))
        return slow, fast

    def _sides(self):
        """The two branches as Python lists (rates increasing) for :func:`_interp`, or
        None if a side is not monotone (then np.interp decides, as it always did)."""
        got = self.__dict__.get("_s", False)
        if got is False:
            v, r, k = self._grid()
            rs, vs = r[: k + 1], v[: k + 1]
            rf, vf = r[k:][::-1], v[k:][::-1]
            got = None
            if np.all(np.diff(rs) >= 0) and np.all(np.diff(rf) >= 0):
                got = ((rs.tolist(), vs.tolist()), (rf.tolist(), vf.tolist()))
            object.__setattr__(self, "_s", got)
        return got

    def speed(self, rate: float, hint: float | None = None) -> float:
        """The speed for a measured rate; ``hint`` (e.g. the track's speed) picks the branch."""
        slow, fast = self.branches(rate)
        if hint is None or not math.isfinite(hint):
            return slow
        # nearer in log speed: the hint is a ratio-scale estimate
        dl = abs(math.log(max(hint, 1e-3) / max(slow, 1e-3)))
        df = abs(math.log(max(hint, 1e-3) / max(fast, 1e-3)))
        return slow if dl <= df else fast


def _interp(x: float, xp: list, fp: list) -> float:
    """``float(np.interp(x, xp, fp))`` for one finite ``x`` and a non-decreasing ``xp``
    (numpy's compiled loop, step by step: the ends held, a node's own value at a
    node, else ``slope * (x - xp[j]) + fp[j]``), in Python floats."""
    n = len(xp)
    if x < xp[0]:
        return fp[0]
    if x >= xp[-1]:
        return fp[-1]
    j = bisect_right(xp, x) - 1  # xp[j] <= x < xp[j + 1]
    if xp[j] == x:
        return fp[j]
    if j >= n - 1:
        return fp[-1]
    slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
    y = slope * (x - xp[j]) + fp[j]
    if y != y:  # (NaN: numpy's second try, from the right node)
        y = slope * (x - xp[j + 1]) + fp[j + 1]
        if y != y and fp[j] == fp[j + 1]:
            y = fp[j]
    return y
