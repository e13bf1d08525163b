"""The hair array: which hair a moving contact engages, when it fires, and how much.

Model (one hair per contact at a time, the seed's single-hair analysis of
Supp. Note 1 applied along the contact's path):

* The hairs stand on a square lattice of pitch ``p``; each owns the lattice
  cell around it. A contact (a fingertip, a knuckle, one point of a palm) is
  its centre of pressure; it engages the hair whose cell it is in.
* Moving into another cell releases the hair it leaves (the spike) and
  engages the next; lifting off releases the hair under it. Every hair a
  moving contact passes therefore fires once: a stroke along the lattice at
  speed ``v`` fires at ``v / p`` (at an angle theta, ``v (|cos| + |sin|) / p``).
* A hair needs time. Under a sliding finger it bends as a critically damped
  hair, ``1 - (1 + t/tau) exp(-t/tau)`` of the way, with ``tau`` the time
  constant that also governs how it springs back upright (``hairs.recovery``,
  spread log-normally over the hairs by ``hairs.variability``); the contact
  area it can reach scales with how far it bent (the skin closes on it in the
  last ``contact_time`` before it slips off, :mod:`bioai2d.sensor.tribo`). It
  fires only if it bent ``fire_fraction`` of the way before the finger left its cell,
  and a hair engaged again before it recovered from its last release starts
  from ``1 - exp(-dt / tau)`` of full readiness. So the firing rate rises as
  ``v / p`` at slow strokes, peaks where the dwell ``p / v`` becomes
  comparable to ``tau`` and falls at fast ones: the inverted U of Supp.
  Table 3 (optimum 30-80 mm/s, range 0-300 mm/s with the default hairs).
* A landing finger compresses the hair directly, as fast as its force rises
  (no bending needed). The contact area grows with force as
  ``S (1 - exp(-(F / F0) ** beta))``, ``F0 = stiffness * height``: monotone over
  the whole 0-50 N of the seed's force range, saturating as a hair flattens.

All of it is a function of the trajectories alone (plus the pad's fixed
per-hair spread), so it is computed once per session, not per block.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .tribo import HairEvents, Tribo, bend


@dataclass
class Episode:
    """One contact from touch-down to lift-off, sampled every ``dt`` s from ``t0``.

    ``x, y`` in mm, ``f`` in N (positive throughout); ``rise``/``fall`` are the
    force ramps at both ends (s). ``contact`` numbers the fingers within a
    gesture, ``gesture`` indexes the session's gestures.
    """

    t0: float
    dt: float
    x: np.ndarray
    y: np.ndarray
    f: np.ndarray
    rise: float
    fall: float
    contact: int = 0
    gesture: int = -1

    @property
    def t_end(self) -> float:
        return self.t0 + self.dt * (self.x.size - 1)


class HairArray:
    """The lattice of a profile's hairs and their fixed per-hair spread."""

    def __init__(self, profile):
        h = profile.hairs
        self.pitch = float(h.pitch)
        self.width, self.height = float(profile.pad.width), float(profile.pad.height)
        self.nx = max(1, int(math.floor(self.width / self.pitch + 1e-9)))
        self.ny = max(1, int(math.floor(self.height / self.pitch + 1e-9)))
        # centre the lattice on the pad
        self.ox = 0.5 * (self.width - self.nx * self.pitch)
        self.oy = 0.5 * (self.height - self.ny * self.pitch)
        rng = np.random.default_rng([int(h.seed), 0x4A12])
        self.tau = h.recovery * np.exp(h.variability * rng.standard_normal((self.nx, self.ny)))
        self.charge = np.clip(1.0 + h.charge_variability * rng.standard_normal((self.nx, self.ny)), 0.2, None)
        self.fire_fraction = float(h.fire_fraction)
        self.snap = float(h.snap)
        self.contact_time = float(h.contact_time)
        self.f0 = float(h.stiffness * h.height * 1e-3)  # N
        self.beta = float(h.area_exponent)
        self.area = float(profile.tribo.area)
        self.tribo = Tribo.from_profile(profile)

    def cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        ix = np.clip(np.floor((np.asarray(x) - self.ox) / self.pitch), 0, self.nx - 1).astype(np.int64)
        iy = np.clip(np.floor((np.asarray(y) - self.oy) / self.pitch), 0, self.ny - 1).astype(np.int64)
        return ix, iy

    def position(self, ix, iy) -> tuple[np.ndarray, np.ndarray]:
        """The hair's base (mm): where its current enters the film."""
        return self.ox + (np.asarray(ix) + 0.5) * self.pitch, self.oy + (np.asarray(iy) + 0.5) * self.pitch

    def contact_area(self, force) -> np.ndarray:
        """Full contact area (m^2) a hair reaches under ``force`` (N)."""
        f = np.maximum(np.asarray(force, dtype=float), 0.0)
        return self.area * (1.0 - np.exp(-((f / self.f0) ** self.beta)))

    # --------------------------------------------------------------- visits
    def visits(self, ep: Episode) -> dict[str, np.ndarray]:
        """The cells an episode's contact dwells in, in order, with entry/exit times."""
        ix, iy = self.cell(ep.x, ep.y)
        n = ix.size
        code = ix * self.ny + iy
        ch = np.flatnonzero(code[1:] != code[:-1]) + 1  # first sample in the new cell
        # crossing time between samples k-1 and k: where the path meets the boundary
        if ch.size:
            k0, k1 = ch - 1, ch
            u = np.ones(ch.size)
            for pos, idx, org in ((ep.x, ix, self.ox), (ep.y, iy, self.oy)):
                moved = idx[k1] != idx[k0]
                b = org + np.maximum(idx[k1], idx[k0]) * self.pitch
                dp = pos[k1] - pos[k0]
                with np.errstate(divide="ignore", invalid="ignore"):
                    uu = np.where(moved & (dp != 0), (b - pos[k0]) / dp, 1.0)
                u = np.minimum(u, np.clip(uu, 0.0, 1.0))
            t_cross = ep.t0 + ep.dt * (k0 + u)
            speed = np.hypot(ep.x[k1] - ep.x[k0], ep.y[k1] - ep.y[k0]) / ep.dt
        else:
            t_cross = np.zeros(0)
            speed = np.zeros(0)
        starts = np.concatenate(([0], ch))
        t_in = np.concatenate(([ep.t0], t_cross))
        t_out = np.concatenate((t_cross, [ep.t_end]))
        fmax = np.maximum.reduceat(ep.f, starts)
        m = starts.size
        landing = np.zeros(m, dtype=bool)
        landing[0] = True
        lift = np.zeros(m, dtype=bool)
        lift[-1] = True
        # lateral approach/leave take the time to cross one cell at the local speed
        lateral = np.clip(self.pitch / np.maximum(speed, 1e-6), 1e-3, 0.5)
        t_app = np.concatenate(([ep.rise], lateral))
        t_leave = np.concatenate((lateral, [ep.fall]))
        return dict(ix=ix[starts], iy=iy[starts], t_in=t_in, t_out=t_out, force=fmax,
                    landing=landing, lift=lift, t_app=np.maximum(t_app, 1e-3),
                    t_leave=np.maximum(t_leave, 1e-3), rise=np.full(m, max(ep.rise, 1e-3)),
                    contact=np.full(m, ep.contact), gesture=np.full(m, ep.gesture))

    # --------------------------------------------------------------- firing
    def fire(self, episodes: list[Episode], state: dict | None = None) -> HairEvents:
        """Hair events of the episodes (any order): who fires, with how much contact.

        ``state`` (hair -> time of its last release) carries the hairs'
        recovery across calls; episodes must then come in time order across calls.
        """
        if not episodes:
            return HairEvents.empty()
        parts = [self.visits(ep) for ep in episodes]
        v = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
        order = np.argsort(v["t_in"], kind="stable")
        v = {k: a[order] for k, a in v.items()}
        last = state if state is not None else {}
        keep = np.zeros(order.size, dtype=bool)
        ready = np.ones(order.size)
        tau = self.tau[v["ix"], v["iy"]]
        dwell = v["t_out"] - v["t_in"]
        # engagement reached by the time the contact leaves (landing: compression)
        g_out = np.where(v["landing"], np.minimum(dwell / v["rise"], 1.0), bend(dwell / tau)[0])
        thr = self.fire_fraction
        for m in range(order.size):  # the recovery couples a hair's successive visits
            key = (int(v["ix"][m]), int(v["iy"][m]))
            t_last = last.get(key)
            r = 1.0 if t_last is None else 1.0 - math.exp(-max(v["t_in"][m] - t_last, 0.0) / tau[m])
            if g_out[m] * r >= thr:
                keep[m] = True
                ready[m] = r
                last[key] = float(v["t_out"][m])
        k = np.flatnonzero(keep)
        if not k.size:
            return HairEvents.empty()
        ix, iy = v["ix"][k], v["iy"][k]
        x, y = self.position(ix, iy)
        landing = v["landing"][k]
        t_in, t_out = v["t_in"][k], v["t_out"][k]
        # landing: compressed as the force rises; sliding: bent first (how far decides the
        # area), and the skin closes on it only for the last contact_time before it slips off
        t_grow = np.where(landing, v["rise"][k], np.minimum(self.contact_time, t_out - t_in))
        t_grow = np.maximum(t_grow, 1e-4)
        g0 = np.where(landing, t_in, t_out - t_grow)
        reach = np.where(landing, 1.0, g_out[k])
        return HairEvents(
            t_in=t_in, t_out=t_out,
            area=self.contact_area(v["force"][k]) * ready[k] * reach,
            landing=landing, g0=g0, t_grow=t_grow, tau=tau[k],
            t_app=v["t_app"][k], t_leave=v["t_leave"][k], snap=np.full(k.size, self.snap),
            charge_scale=self.charge[ix, iy], x=x, y=y, force=v["force"][k],
            gesture=v["gesture"][k].astype(np.int64), contact=v["contact"][k].astype(np.int64),
            hair_i=ix, hair_j=iy,
        )
