"""The triboelectric pulse of one hair: Supp. Note 1, eq. 11-17.

One hair and a finger form a single-electrode TENG whose electrode is the
pad's film. With ``C_H = C_Air + C_Con`` the finger-hair capacitance, the
short-circuit transferred charge is (eq. 11/12)::

    Q_SC = sigma S / (C_H (1/C_D + 1/C_E) + 1)

* non-contact phase, the finger at distance d(t): ``C_Air = eps0 eps_r0 S / d`` (eq. 13/14);
* contact phase, contact area S1(t): ``C_Con = eps0 eps_r S1 / d1`` (eq. 15/16);
* the current is ``I_SC = dQ_SC/dt`` (eq. 17) and flows through the film to
  the electrodes: with the film (> 100 MOhm) in series and 1 MOhm R_ex at each
  electrode, ``sum_k V_k = I R_ex``. (The seed, too, takes the loaded output as
  "similar to I_SC"; the film-C_0 time constant of a few ms, which would round
  the pulse further, is left out.)

With Supp. Table 2 (sigma 8 uC/m^2, S 10 mm^2, eps_r 3, d1 100 um, C_D 200 pF,
C_E 10 pF): ``sigma S = 80 pC``, and full contact (S1 = S) gives
``C_Con = 2.66 pF``, ``C_Con (1/C_D + 1/C_E) = 0.279`` and ``Q_SC = 62.5 pC``
(62.1 pC with the finger's 0.09 pF air gap): a contact moves at most ~17 pC.
Through R_ex = 1 MOhm a release of that charge in a Gaussian pulse of sigma
0.3 ms peaks at ~23 nA, i.e. ~23 mV summed over the four electrodes.

An event's time course (all four phases are smooth, and the charge returns to
its starting value, so each event's current integrates to zero):

1. approach: the gap closes from the hair height ``d0`` to ``air_gap`` over
   ``t_app`` before contact (smootherstep);
2. contact growth: S1 rises to ``area`` as a smootherstep over ``t_grow``
   from ``g0``. A landing finger compresses the hair as its force rises
   (``g0 = t_in``, ``t_grow`` the force's rise); a sliding finger first bends
   the hair (which decides whether it fires and how much area it can reach,
   :mod:`bioai2d.sensor.hairs`), and the skin closes on it only in the last
   ``hairs.contact_time`` before it slips off (``g0 = t_out - t_grow``): the
   contact-area bump of Supp. Fig. 3, so the current is a biphasic spike;
3. release at ``t_out``: the hair slips off and snaps back, S1 -> 0 as a
   Gaussian-smoothed step of sigma ``snap`` (the spike: the current's
   Gaussian lobe, opposite in sign to the growth lobe);
4. the finger leaves: the gap opens back to ``d0`` over ``t_leave``.

:class:`HairEvents` holds many events as arrays; :meth:`HairEvents.current`
evaluates one event's current at any times, so a stream can be rendered in
any block split with identical results.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np
from scipy.special import erfc

#: Vacuum permittivity (F/m).
EPS0 = 8.8541878128e-12
_SQRT2 = math.sqrt(2.0)
_SQRT2PI = math.sqrt(2.0 * math.pi)
#: Evaluation windows reach this many snap sigmas around a release.
SNAP_SPAN = 6.0


@dataclass(frozen=True)
class Tribo:
    """Supp. Table 2 in SI units, plus the two gaps of the air phase (m)."""

    eps_r: float = 3.0
    eps_r0: float = 1.0
    d1: float = 1.0e-4
    sigma: float = 8.0e-6
    area: float = 1.0e-5
    c_d: float = 2.0e-10
    c_e: float = 1.0e-11
    air_gap: float = 1.0e-3
    d0: float = 5.0e-3

    @classmethod
    def from_profile(cls, profile) -> "Tribo":
        t = profile.tribo
        return cls(t.eps_r, t.eps_r0, t.d1, t.sigma, t.area, t.c_d, t.c_e, t.air_gap,
                   profile.hairs.height * 1e-3)

    @property
    def k(self) -> float:
        """``1/C_D + 1/C_E`` (1/F)."""
        return 1.0 / self.c_d + 1.0 / self.c_e

    def c_air(self, d):
        """Eq. 13: the air-gap capacitance at finger-hair distance ``d`` (m)."""
        return EPS0 * self.eps_r0 * self.area / np.asarray(d, dtype=float)

    def c_con(self, s1):
        """Eq. 15: the contact capacitance for contact area ``s1`` (m^2)."""
        return EPS0 * self.eps_r * np.asarray(s1, dtype=float) / self.d1

    def q_sc(self, c_h):
        """Eq. 11/12: the short-circuit transferred charge (C) for ``C_H`` (F)."""
        return self.sigma * self.area / (np.asarray(c_h, dtype=float) * self.k + 1.0)

    def dq_dch(self, c_h):
        """dQ_SC/dC_H (C/F), for I = dQ/dC_H * dC_H/dt (eq. 17)."""
        return -self.sigma * self.area * self.k / (np.asarray(c_h, dtype=float) * self.k + 1.0) ** 2

    def release_charge(self, s1) -> np.ndarray:
        """Charge (C) a release of contact area ``s1`` moves (the finger still at ``air_gap``)."""
        c0 = self.c_air(self.air_gap)
        return self.q_sc(c0) - self.q_sc(c0 + self.c_con(s1))


def _smooth(u):
    """Smootherstep 6u^5 - 15u^4 + 10u^3 on [0, 1] (clamped) and its derivative.

    C2 at both ends: the current (its derivative) starts and stops with zero
    slope, so a slow ramp stays out of the signal band instead of ringing the
    bandpass at its corners.
    """
    u = np.clip(u, 0.0, 1.0)
    return u * u * u * (u * (6.0 * u - 15.0) + 10.0), 30.0 * u * u * (1.0 - u) ** 2


def bend(u):
    """How far a hair has bent under a sliding finger after ``u = t / tau`` (clamped at 0):
    the step response of a critically damped hair, ``1 - (1 + u) e^-u``, and its
    derivative ``u e^-u``; 1/2 at u = 1.68. (It decides whether and how much a
    hair fires; :mod:`bioai2d.sensor.hairs`.)"""
    u = np.maximum(u, 0.0)
    e = np.exp(-u)
    return 1.0 - (1.0 + u) * e, u * e


@dataclass
class HairEvents:
    """Hair contact events as parallel arrays (one entry per event).

    Times in s; ``area`` the contact area (m^2) the contact grows towards;
    ``x, y`` the hair (mm), where its current enters the film; ``charge_scale``
    the hair's own tribo-charge factor (fabrication spread).
    """

    t_in: np.ndarray
    t_out: np.ndarray
    area: np.ndarray
    landing: np.ndarray  # bool: the contact began with the finger landing (vs sliding in)
    g0: np.ndarray  # contact growth starts
    t_grow: np.ndarray  # ... and takes this long (smootherstep)
    tau: np.ndarray  # the hair's recovery/bending time constant (for the record)
    t_app: np.ndarray  # approach (air phase) before t_in
    t_leave: np.ndarray  # leave (air phase) after t_out
    snap: np.ndarray
    charge_scale: np.ndarray
    x: np.ndarray
    y: np.ndarray
    force: np.ndarray
    gesture: np.ndarray  # int: index into the session's gestures (-1: none)
    contact: np.ndarray  # int: the contact (finger) within its gesture
    hair_i: np.ndarray
    hair_j: np.ndarray

    def __len__(self) -> int:
        return int(self.t_in.size)

    @classmethod
    def empty(cls) -> "HairEvents":
        kw = {f.name: np.zeros(0, dtype=bool if f.name == "landing" else
                              (np.int64 if f.name in ("gesture", "contact", "hair_i", "hair_j") else float))
              for f in fields(cls)}
        return cls(**kw)

    @classmethod
    def concat(cls, parts: list["HairEvents"]) -> "HairEvents":
        if not parts:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)})

    def take(self, idx) -> "HairEvents":
        return HairEvents(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    # ------------------------------------------------------------- windows
    def windows(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Each event's time windows (s) outside which its current is (numerically)
        zero: the approach, the contact growth, the release and leave."""
        return [
            (self.t_in - self.t_app, self.t_in),
            (self.g0, self.g0 + self.t_grow),
            (self.t_out - SNAP_SPAN * self.snap, self.t_out + np.maximum(SNAP_SPAN * self.snap, self.t_leave)),
        ]

    # ------------------------------------------------------------- physics
    def current(self, k, t, tr: Tribo) -> np.ndarray:
        """Eq. 17 for event(s) ``k`` at times ``t`` (s): I = dQ_SC/dt (A).

        ``k`` an int and ``t`` any shape, or ``k`` an index array and ``t`` of
        shape ``(len(k), m)``: one row of times per event.
        """
        t = np.asarray(t, dtype=float)
        if np.ndim(k) == 0:
            P = lambda a: a[k]  # noqa: E731
        else:
            k = np.asarray(k)
            P = lambda a: a[k][:, None]  # noqa: E731
        t_in, t_out = P(self.t_in), P(self.t_out)
        # contact area S1 = A g(t) r(t): growth g, release r
        t_grow = P(self.t_grow)
        g, dg = _smooth((t - P(self.g0)) / t_grow)
        dg = dg / t_grow
        s = P(self.snap)
        z = (t - t_out) / s
        r = 0.5 * erfc(z / _SQRT2)
        dr = -np.exp(-0.5 * z * z) / (_SQRT2PI * s)
        A = P(self.area)
        s1 = A * g * r
        ds1 = A * (dg * r + g * dr)
        # air gap: closes before t_in, opens after t_out
        span = tr.d0 - tr.air_gap
        t_app, t_leave = P(self.t_app), P(self.t_leave)
        ua, dua = _smooth((t - (t_in - t_app)) / t_app)
        ul, dul = _smooth((t - t_out) / t_leave)
        d = tr.air_gap + span * (1.0 - ua + ul)
        dd = span * (-dua / t_app + dul / t_leave)
        c_air = EPS0 * tr.eps_r0 * tr.area / d
        dc_air = -c_air * dd / d
        c_h = c_air + EPS0 * tr.eps_r * s1 / tr.d1
        dc_h = dc_air + EPS0 * tr.eps_r * ds1 / tr.d1
        return P(self.charge_scale) * tr.dq_dch(c_h) * dc_h

    def release_peaks(self, tr: Tribo, points: int = 49, batch: int = 8192) -> tuple[np.ndarray, np.ndarray]:
        """Time (s) and value (A, positive) of each release spike: the current's
        maximum within +-3 snap sigmas of ``t_out`` (the leave phase nudges it)."""
        n = len(self)
        tp, ip = np.zeros(n), np.zeros(n)
        u = np.linspace(-3.0, 3.0, points)
        for a in range(0, n, batch):
            k = np.arange(a, min(n, a + batch))
            tt = self.t_out[k][:, None] + u[None, :] * self.snap[k][:, None]
            cur = self.current(k, tt, tr)
            j = np.argmax(cur, axis=1)
            tp[k], ip[k] = tt[np.arange(k.size), j], cur[np.arange(k.size), j]
        return tp, ip

    def engage_peaks(self, tr: Tribo, idx, points: int = 257, batch: int = 2048) -> tuple[np.ndarray, np.ndarray]:
        """Time (s) and value (A, negative) of the engagement lobe of events ``idx``:
        the current's minimum over approach + growth."""
        idx = np.asarray(idx, dtype=np.int64)
        a0 = self.t_in - self.t_app
        a1 = self.g0 + self.t_grow
        tp, ip = np.zeros(idx.size), np.zeros(idx.size)
        u = np.linspace(0.0, 1.0, points)
        for a in range(0, idx.size, batch):
            m = np.arange(a, min(idx.size, a + batch))
            k = idx[m]
            tt = a0[k][:, None] + u[None, :] * (a1[k] - a0[k])[:, None]
            cur = self.current(k, tt, tr)
            j = np.argmin(cur, axis=1)
            tp[m], ip[m] = tt[np.arange(k.size), j], cur[np.arange(k.size), j]
        return tp, ip
