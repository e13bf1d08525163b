"""The seed's 8 gestures x 3 emotions as generators of contact trajectories.

A gesture is performed for a span of time (the seed's protocol: 20 s) as a
train of *actions* (one touch, one pat, one stroke sweep, ...). Each action is
one or more :class:`~bioai2d.sensor.hairs.Episode` (one per contact point:
fingertip, knuckle, a point of the palm), sampled every :data:`CONTROL_DT` s:
position (mm), normal force (N), contact from touch-down to lift-off.

The kinematics per gesture and emotion are the table :data:`TABLE` (the
issue's table refined from the literature the seed cites; docs/gestures.md
gives the table and the sources). ``force`` is the hand's total normal force
at the action's peak, shared among its contact points; ``speed`` a stroke's
plateau speed; ``rate`` actions per second; ``contact`` an action's contact
time; ``duration`` a sweep's or a hold's time; ``rise`` the force's onset
ramp; ``pause`` the time between actions.

Emotion moves each quantity within the issue's range the way Teyssier et al.
(velocity 3.8 vs 16 cm/s, force 0.3 vs 1.2 N modulate valence and arousal)
and the C-tactile literature report: positive is slower, lighter, smoother
(strokes near the C-LTMR optimum, ~3 cm/s), negative faster, harder and more
irregular (:data:`IRREGULARITY`: the coefficient of variation of intervals
and forces). Each synthetic :class:`Participant` scales speed, force and
rhythm by their own factors, so a classifier can be tested on people it
never saw; values are finally clipped to the issue's ranges (:data:`RANGES`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .hairs import Episode

EMOTIONS = ("positive", "neutral", "negative")
GESTURES = ("touch", "pat", "stroke", "slap", "push", "tickle", "press", "knock")
#: Trajectory sampling step (s): 1 kHz resolves a 10 ms knock and a 300 mm/s stroke (0.3 mm/step).
CONTROL_DT = 1.0e-3

# The table: the overall range of each quantity over emotions and people.
# stroke duration is refined from 0.5-2 s to 0.25-2 s: a sweep at 300 mm/s
# across the 100 mm pad takes less than 0.35 s.
RANGES: dict[str, dict[str, tuple[float, float]]] = {
    "touch": {"force": (0.2, 1.0), "contact": (0.3, 1.0)},
    "pat": {"force": (0.5, 3.0), "rate": (2.0, 4.0), "contact": (0.06, 0.15)},
    "stroke": {"force": (0.3, 2.0), "speed": (10.0, 300.0), "duration": (0.25, 2.0)},
    "slap": {"force": (10.0, 50.0), "contact": (0.02, 0.06)},
    "push": {"force": (5.0, 30.0), "duration": (1.0, 3.0)},
    "tickle": {"force": (0.1, 0.8), "rate": (5.0, 10.0)},
    "press": {"force": (2.0, 15.0), "duration": (1.0, 3.0)},
    "knock": {"force": (3.0, 20.0), "rate": (2.0, 5.0), "contact": (0.01, 0.03)},
}

# The refined table: TABLE[gesture][emotion][quantity] = (low, high), before the
# participant's factors. Values are drawn log-uniformly within a band.
_P, _N, _G = "positive", "neutral", "negative"
TABLE: dict[str, dict[str, dict[str, tuple[float, float]]]] = {
    "touch": {
        _P: {"force": (0.2, 0.45), "contact": (0.6, 1.0), "rise": (0.08, 0.15), "pause": (0.8, 1.5)},
        _N: {"force": (0.3, 0.7), "contact": (0.4, 0.8), "rise": (0.05, 0.1), "pause": (0.6, 1.2)},
        _G: {"force": (0.5, 1.0), "contact": (0.3, 0.5), "rise": (0.02, 0.05), "pause": (0.4, 0.9)},
    },
    "pat": {
        _P: {"force": (0.5, 1.2), "rate": (2.0, 2.6), "contact": (0.11, 0.15)},
        _N: {"force": (0.8, 2.0), "rate": (2.5, 3.3), "contact": (0.08, 0.12)},
        _G: {"force": (1.5, 3.0), "rate": (3.2, 4.0), "contact": (0.06, 0.09)},
    },
    "stroke": {
        _P: {"force": (0.3, 0.8), "speed": (20.0, 60.0), "duration": (0.8, 2.0), "pause": (0.4, 0.8)},
        _N: {"force": (0.5, 1.2), "speed": (50.0, 120.0), "duration": (0.5, 1.2), "pause": (0.3, 0.6)},
        _G: {"force": (1.0, 2.0), "speed": (120.0, 300.0), "duration": (0.25, 0.6), "pause": (0.15, 0.4)},
    },
    "slap": {
        _P: {"force": (10.0, 20.0), "contact": (0.045, 0.06), "pause": (2.0, 3.0)},
        _N: {"force": (15.0, 30.0), "contact": (0.03, 0.05), "pause": (1.5, 2.5)},
        _G: {"force": (25.0, 50.0), "contact": (0.02, 0.035), "pause": (1.0, 1.8)},
    },
    "push": {
        _P: {"force": (5.0, 10.0), "duration": (2.2, 3.0), "rise": (0.8, 1.2), "drift": (1.0, 2.0), "pause": (1.0, 2.0)},
        _N: {"force": (8.0, 18.0), "duration": (1.6, 2.4), "rise": (0.5, 0.8), "drift": (2.0, 4.0), "pause": (0.8, 1.5)},
        _G: {"force": (15.0, 30.0), "duration": (1.0, 1.6), "rise": (0.25, 0.5), "drift": (3.0, 8.0), "pause": (0.5, 1.0)},
    },
    "tickle": {
        _P: {"force": (0.1, 0.3), "rate": (5.0, 6.5)},
        _N: {"force": (0.2, 0.5), "rate": (6.0, 8.0)},
        _G: {"force": (0.4, 0.8), "rate": (8.0, 10.0)},
    },
    "press": {
        _P: {"force": (2.0, 5.0), "duration": (2.2, 3.0), "rise": (0.2, 0.3), "pause": (1.0, 2.0)},
        _N: {"force": (4.0, 9.0), "duration": (1.6, 2.4), "rise": (0.12, 0.2), "pause": (0.8, 1.5)},
        _G: {"force": (8.0, 15.0), "duration": (1.0, 1.6), "rise": (0.06, 0.12), "pause": (0.5, 1.0)},
    },
    "knock": {
        _P: {"force": (3.0, 6.0), "rate": (2.0, 2.8), "contact": (0.022, 0.03)},
        _N: {"force": (5.0, 10.0), "rate": (2.8, 3.8), "contact": (0.015, 0.022)},
        _G: {"force": (10.0, 20.0), "rate": (3.8, 5.0), "contact": (0.01, 0.015)},
    },
}

#: Coefficient of variation of intervals, forces and speeds within a gesture.
IRREGULARITY = {_P: 0.08, _N: 0.15, _G: 0.3}
#: Relative force tremor (8-12 Hz) during a contact; position tremor in mm.
TREMOR = {_P: (0.03, 0.05), _N: (0.05, 0.08), _G: (0.1, 0.15)}

# which participant factor scales which quantity (durations shrink with a faster rhythm)
_SCALE = {"force": "force", "speed": "speed", "rate": "rhythm", "contact": "-rhythm",
          "duration": "-rhythm", "pause": "-rhythm", "rise": "-rhythm", "drift": None}


@dataclass(frozen=True)
class Participant:
    """A synthetic person: multiplicative factors on speed, force and rhythm (tempo),
    irregularity, a preferred spot (offset from a gesture's spot, mm), fingers they
    tickle with, and the spacing of their two stroking fingers (mm)."""

    id: str = "P01"
    speed: float = 1.0
    force: float = 1.0
    rhythm: float = 1.0
    irregularity: float = 1.0
    bias: tuple[float, float] = (0.0, 0.0)
    tickle_fingers: int = 2
    finger_spacing: float = 20.0

    def factor(self, quantity: str) -> float:
        how = _SCALE.get(quantity)
        if how is None:
            return 1.0
        if how.startswith("-"):
            return 1.0 / getattr(self, how[1:])
        return getattr(self, how)


def make_participants(n: int, seed: int, spread: dict[str, float] | None = None,
                      prefix: str = "P") -> list[Participant]:
    """``n`` participants P01.. with log-normal factors (sigma per factor from ``spread``)."""
    s = {"speed": 0.2, "force": 0.2, "rhythm": 0.12, "irregularity": 0.25, **(spread or {})}
    rng = np.random.default_rng([int(seed), 0xBE0])
    width = max(2, len(str(n)))
    out = []
    for k in range(n):
        z = rng.standard_normal(4)
        out.append(Participant(
            id=f"{prefix}{k + 1:0{width}d}",
            speed=float(math.exp(s["speed"] * z[0])),
            force=float(math.exp(s["force"] * z[1])),
            rhythm=float(math.exp(s["rhythm"] * z[2])),
            irregularity=float(math.exp(s["irregularity"] * z[3])),
            bias=(float(rng.normal(0, 6.0)), float(rng.normal(0, 6.0))),
            tickle_fingers=int(rng.integers(1, 4)),
            finger_spacing=float(rng.uniform(15.0, 25.0)),
        ))
    return out


@dataclass
class GestureTrace:
    """One performed gesture: its contact episodes and what each action was."""

    gesture: str
    emotion: str
    participant: str
    t_start: float
    t_end: float
    fingers: int
    episodes: list[Episode] = field(default_factory=list)
    actions: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, float]:
        """Means of the actions' drawn quantities (the truth's kinematics)."""
        keys = sorted({k for a in self.actions for k in a if isinstance(a[k], float) and k not in ("t_on", "t_off")})
        return {k: float(np.mean([a[k] for a in self.actions if k in a])) for k in keys}


# ------------------------------------------------------------------ helpers


def _smooth(u):
    u = np.clip(u, 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


class _Gen:
    """Shared state of one gesture's generation."""

    def __init__(self, gesture: str, emotion: str, p: Participant, rng: np.random.Generator,
                 region: tuple[float, float, float, float], pad: tuple[float, float], gesture_index: int):
        self.g, self.e, self.p, self.rng = gesture, emotion, p, rng
        self.region, self.pad, self.index = region, pad, gesture_index
        self.cv = IRREGULARITY[emotion] * p.irregularity
        self.ftrem, self.ptrem = TREMOR[emotion]

    def draw(self, q: str, jitter: bool = False) -> float:
        """A quantity: log-uniform in its emotion band, times the participant's
        factor (and within-gesture jitter), clipped to the issue's range."""
        lo, hi = TABLE[self.g][self.e][q]
        v = math.exp(self.rng.uniform(math.log(lo), math.log(hi))) * self.p.factor(q)
        if jitter:
            v *= max(0.3, 1.0 + self.cv * self.rng.standard_normal())
        rlo, rhi = RANGES[self.g].get(q, (lo / 3.0, hi * 3.0))
        return float(min(max(v, rlo), rhi))

    def vary(self, v: float, lo: float | None = None, hi: float | None = None, q: str | None = None) -> float:
        """``v`` with the gesture's irregularity (a per-action jitter), clipped to ``q``'s range."""
        v = v * max(0.3, 1.0 + self.cv * self.rng.standard_normal())
        if q is not None and q in RANGES[self.g]:
            lo, hi = RANGES[self.g][q]
        if lo is not None:
            v = max(v, lo)
        if hi is not None:
            v = min(v, hi)
        return float(v)

    def spot(self, margin: float = 0.0) -> tuple[float, float]:
        x0, y0, x1, y1 = self.region
        mx = min(margin, 0.45 * (x1 - x0))
        my = min(margin, 0.45 * (y1 - y0))
        x = self.rng.uniform(x0 + mx, x1 - mx) + self.p.bias[0]
        y = self.rng.uniform(y0 + my, y1 - my) + self.p.bias[1]
        return float(np.clip(x, x0 + mx, x1 - mx)), float(np.clip(y, y0 + my, y1 - my))

    def on_pad(self, x: float, y: float) -> bool:
        return 0.0 <= x <= self.pad[0] and 0.0 <= y <= self.pad[1]

    def episode(self, t_on: float, contact: float, force: float, rise: float, fall: float,
                x, y, finger: int) -> Episode | None:
        """An episode on the control grid: force ramps up over ``rise``, holds with
        tremor, ramps down over ``fall``; ``x``/``y`` scalars or callables of u in [0, 1]."""
        n = max(3, int(round(contact / CONTROL_DT)) + 1)
        t = np.arange(n) * CONTROL_DT
        T = t[-1]
        rise = min(rise, 0.45 * T)
        fall = min(fall, 0.45 * T)
        env = _smooth(t / rise) * _smooth((T - t) / fall)
        trem = 1.0 + self.ftrem * np.sin(2 * np.pi * self.rng.uniform(8, 12) * t + self.rng.uniform(0, 2 * np.pi))
        f = np.maximum(force * env * trem, force * 1e-3)
        u = t / T
        px = x(u) if callable(x) else np.full(n, float(x))
        py = y(u) if callable(y) else np.full(n, float(y))
        if self.ptrem > 0:
            ph = self.rng.uniform(0, 2 * np.pi, 2)
            ft = self.rng.uniform(8, 12)
            px = px + self.ptrem * np.sin(2 * np.pi * ft * t + ph[0])
            py = py + self.ptrem * np.sin(2 * np.pi * ft * t + ph[1])
        W, H = self.pad
        return Episode(t0=float(t_on), dt=CONTROL_DT, x=np.clip(px, 0.0, W), y=np.clip(py, 0.0, H), f=f,
                       rise=float(rise), fall=float(fall), contact=finger, gesture=self.index)

    def shares(self, k: int, weights=None) -> np.ndarray:
        w = np.ones(k) if weights is None else np.asarray(weights, dtype=float)
        w = w * np.clip(1.0 + 0.1 * self.rng.standard_normal(k), 0.5, 1.5)
        return w / w.sum()


def _rot(dx: float, dy: float, a: float) -> tuple[float, float]:
    c, s = math.cos(a), math.sin(a)
    return c * dx - s * dy, s * dx + c * dy


# ------------------------------------------------------------------ gestures
# Each returns the actions; episodes are appended to tr.episodes.


def _stationary(G: _Gen, tr: GestureTrace, t: float, t1: float, hold_q: str, points: list[tuple[float, float]],
                weights=None, fall_q: str | None = None, drift: bool = False) -> None:
    """touch / press / push: hold, lift, pause, repeat at a new spot."""
    while True:
        hold = G.draw(hold_q, jitter=True)
        rise = min(G.draw("rise", jitter=True), 0.4 * hold)
        if t + hold > t1:
            return
        force = G.draw("force", jitter=True)
        cx, cy = G.spot(margin=15.0)
        ang = G.rng.uniform(0, 2 * np.pi)
        dvec = (0.0, 0.0)
        if drift:
            dist = G.draw("drift")
            da = G.rng.uniform(0, 2 * np.pi)
            dvec = (dist * math.cos(da), dist * math.sin(da))
        fall = rise if fall_q is None else min(G.draw(fall_q), 0.4 * hold)
        for finger, (share, (ox, oy)) in enumerate(zip(G.shares(len(points), weights), points)):
            rx, ry = _rot(ox, oy, ang)
            x0, y0 = cx + rx, cy + ry
            if not G.on_pad(x0, y0):
                continue
            ep = G.episode(t, hold, force * share, rise, fall,
                           (lambda u, a=x0: a + dvec[0] * _smooth(u)) if drift else x0,
                           (lambda u, a=y0: a + dvec[1] * _smooth(u)) if drift else y0, finger)
            tr.episodes.append(ep)
        tr.actions.append({"t_on": t, "t_off": t + hold, "force": force, "contact": hold, "duration": hold,
                           "rise": rise, **({"drift": float(math.hypot(*dvec))} if drift else {})})
        t += hold + G.draw("pause", jitter=True)


def _touch(G, tr, t, t1):
    _stationary(G, tr, t, t1, "contact", [(0.0, 0.0)])


def _press(G, tr, t, t1):
    _stationary(G, tr, t, t1, "duration", [(0.0, 0.0)])


def _push(G, tr, t, t1):
    # the heel of the hand: two contact points ~25 mm apart, slow ramp, small drift
    _stationary(G, tr, t, t1, "duration", [(-12.5, 0.0), (12.5, 0.0)], drift=True)


def _taps(G, tr, t, t1, points, weights, jitter_mm: float, land_spread: float, rise_frac: float,
          interval_q: str | None, lift_spread: float = 0.0) -> None:
    """pat / knock / slap: repeated short impacts at about one spot."""
    cx, cy = G.spot(margin=20.0)
    ang = G.rng.uniform(0, 2 * np.pi)
    rate = G.draw("rate") if interval_q is None else None
    while True:
        contact = G.vary(G.draw("contact"), q="contact")
        if t + contact * (1 + lift_spread) + land_spread > t1:
            return
        force = G.draw("force", jitter=True)
        jx, jy = (G.rng.uniform(-jitter_mm, jitter_mm, 2) if jitter_mm > 0 else (0.0, 0.0))
        rise = rise_frac * contact
        for finger, (share, (ox, oy)) in enumerate(zip(G.shares(len(points), weights), points)):
            rx, ry = _rot(ox, oy, ang)
            x0, y0 = cx + jx + rx, cy + jy + ry
            if not G.on_pad(x0, y0):
                continue
            # fingers neither land nor lift at quite the same moment
            dt0 = G.rng.uniform(0, land_spread)
            c = contact * G.rng.uniform(1.0 - lift_spread, 1.0 + lift_spread)
            tr.episodes.append(G.episode(t + dt0, c, force * share, rise, rise, x0, y0, finger))
        a = {"t_on": t, "t_off": t + contact, "force": force, "contact": contact,
             "x": cx + jx, "y": cy + jy}
        if rate is not None:
            a["rate"] = rate
            interval = G.vary(1.0 / rate, lo=contact + 0.02)
        else:
            interval = contact + G.draw("pause", jitter=True)
        tr.actions.append(a)
        t += interval


def _pat(G, tr, t, t1):
    nf = 3 if G.p.finger_spacing < 20 else 4
    pts = [((k - (nf - 1) / 2) * 12.0, 0.0) for k in range(nf)]
    _taps(G, tr, t, t1, pts, None, jitter_mm=5.0, land_spread=0.012, rise_frac=0.3, interval_q=None,
          lift_spread=0.1)


def _knock(G, tr, t, t1):
    pts = [(0.0, 0.0)] if G.p.tickle_fingers == 1 else [(-9.0, 0.0), (9.0, 0.0)]
    _taps(G, tr, t, t1, pts, None, jitter_mm=2.0, land_spread=0.002, rise_frac=0.3, interval_q=None)


def _slap(G, tr, t, t1):
    # four fingers and the heel of the palm; fingers land first, all within a few ms
    pts = [(-27.0, 30.0), (-9.0, 35.0), (9.0, 35.0), (27.0, 30.0), (0.0, 0.0)]
    spread = {_P: 0.006, _N: 0.004, _G: 0.002}[G.e]
    _taps(G, tr, t, t1, pts, [0.15, 0.15, 0.15, 0.15, 0.4], jitter_mm=0.0, land_spread=spread,
          rise_frac=0.25, interval_q="pause")


def _stroke(G, tr, t, t1, fingers: int):
    x0, y0, x1, y1 = G.region
    spacing = G.p.finger_spacing if fingers == 2 else 0.0
    # leave room for the second finger beside the line
    usable = math.hypot(x1 - x0, y1 - y0) * 0.6 - spacing
    back_and_forth = G.e == _G
    direction = 1.0
    line = None
    while True:
        v = G.draw("speed", jitter=True)  # the plateau speed
        T = G.draw("duration", jitter=True)  # the sweep's time, ramps included
        ramp = min(0.1 * T, 0.05)
        lo_t, hi_t = RANGES["stroke"]["duration"]
        L = v * (T - ramp)
        L = min(max(L, 20.0), max(20.0, min(usable, 85.0)), v * (hi_t - ramp))
        T = L / v + ramp
        rise = G.rng.uniform(0.04, 0.08)
        total = T + 2 * rise
        if t + total > t1:
            return
        force = G.draw("force", jitter=True)
        if line is None or not back_and_forth:
            line = _fit_line(G, L, spacing)
            direction = 1.0
        (ax, ay), ux, uy = line
        sx, sy = (ax, ay) if direction > 0 else (ax + ux * L, ay + uy * L)
        dx, dy = ux * L * direction, uy * L * direction
        # a smooth trapezoid: plateau speed v = L / (T - ramp)

        def path(u, s0, d, T=T, total=total, rise=rise, ramp=ramp):
            tt = u * total - rise  # stationary while the force rises and falls
            return s0 + d * _trapezoid(np.clip(tt, 0.0, T), T, ramp)

        nx, ny = -uy, ux
        per = G.shares(fingers)
        for finger in range(fingers):
            off = (finger - (fingers - 1) / 2) * spacing
            px, py = sx + nx * off, sy + ny * off
            lag = G.rng.uniform(0.0, 0.01) if finger else 0.0
            ep = G.episode(t + lag, total, force * per[finger], rise, rise,
                           lambda u, s0=px, d=dx: path(u, s0, d), lambda u, s0=py, d=dy: path(u, s0, d), finger)
            tr.episodes.append(ep)
        tr.actions.append({"t_on": t, "t_off": t + total, "force": force, "speed": v,
                           "duration": T, "length": L})
        direction = -direction
        t += total + (G.rng.uniform(0.03, 0.06) if back_and_forth else G.draw("pause", jitter=True))


def _trapezoid(tt, T, ramp):
    """Fraction of the way at time tt for constant speed with smooth ramps of ``ramp`` s at both ends."""
    tt = np.asarray(tt, dtype=float)
    vmax = 1.0 / (T - ramp)  # area under the speed profile = 1
    # integral of a smoothstep ramp: vmax * ramp * (u^3 - u^4 / 2)
    u1 = np.clip(tt / ramp, 0, 1)
    up = vmax * ramp * (u1 ** 3 - 0.5 * u1 ** 4)
    mid = vmax * np.clip(tt - ramp, 0.0, T - 2 * ramp)
    u2 = np.clip((tt - (T - ramp)) / ramp, 0, 1)
    down = vmax * ramp * (u2 - (u2 ** 3 - 0.5 * u2 ** 4))
    return np.clip(up + mid + down, 0.0, 1.0)


def _fit_line(G: _Gen, L: float, spacing: float):
    """A start point and direction so that a sweep of length L (and the finger beside it) fits the region."""
    x0, y0, x1, y1 = G.region
    for _ in range(100):
        a = G.rng.uniform(0, 2 * np.pi)
        ux, uy = math.cos(a), math.sin(a)
        cx, cy = G.spot()
        sx, sy = cx - ux * L / 2, cy - uy * L / 2
        ends = [(sx + ux * L * s + (-uy) * o, sy + uy * L * s + ux * o) for s in (0, 1)
                for o in (-spacing / 2, spacing / 2)]
        if all(x0 <= x <= x1 and y0 <= y <= y1 for x, y in ends):
            return (sx, sy), ux, uy
    # fall back: along x through the region's middle
    cy = 0.5 * (y0 + y1)
    return (0.5 * (x0 + x1) - L / 2, cy), 1.0, 0.0


def _tickle(G, tr, t, t1, fingers: int):
    cx, cy = G.spot(margin=12.0)
    per = G.shares(fingers)
    force = G.draw("force")
    rate = G.draw("rate")
    for finger in range(fingers):
        tf = t + G.rng.uniform(0, 1.0 / rate)
        while True:
            period = G.vary(1.0 / rate, lo=0.06)
            contact = period * G.rng.uniform(0.5, 0.7)
            if tf + contact > t1:
                break
            r = 10.0 * math.sqrt(G.rng.uniform())
            a = G.rng.uniform(0, 2 * np.pi)
            sx, sy = cx + r * math.cos(a), cy + r * math.sin(a)
            L = G.rng.uniform(3.0, 8.0)
            b = G.rng.uniform(0, 2 * np.pi)
            dx, dy = L * math.cos(b), L * math.sin(b)
            f = G.vary(force) * per[finger]
            ep = G.episode(tf, contact, f, 0.25 * contact, 0.25 * contact,
                           lambda u, s=sx, d=dx: s + d * _smooth(u), lambda u, s=sy, d=dy: s + d * _smooth(u), finger)
            tr.episodes.append(ep)
            tf += period
    tr.actions.append({"t_on": t, "t_off": t1, "force": force, "rate": rate, "fingers": float(fingers)})


def generate(gesture: str, emotion: str, participant: Participant, t_start: float, t_end: float,
             rng: np.random.Generator, *, region: tuple[float, float, float, float] | None = None,
             pad: tuple[float, float] = (100.0, 100.0), fingers: int | None = None,
             gesture_index: int = 0) -> GestureTrace:
    """Perform ``gesture`` with ``emotion`` from ``t_start`` to ``t_end`` (s).

    ``region`` (x0, y0, x1, y1 mm) is where the hand may be (default: the pad
    less 10 mm); ``fingers``: 1 or 2 for a stroke (Supp. Fig. 19), 1-3 for a
    tickle (default: the participant's habit).
    """
    if gesture not in GESTURES:
        raise ValueError(f"unknown gesture {gesture!r} (gestures: {', '.join(GESTURES)})")
    if emotion not in EMOTIONS:
        raise ValueError(f"unknown emotion {emotion!r} (emotions: {', '.join(EMOTIONS)})")
    W, H = pad
    region = region or (10.0, 10.0, W - 10.0, H - 10.0)
    if gesture == "stroke":
        nf = fingers or 1
    elif gesture == "tickle":
        nf = fingers or participant.tickle_fingers
    else:
        nf = fingers or 1
    G = _Gen(gesture, emotion, participant, rng, region, pad, gesture_index)
    tr = GestureTrace(gesture, emotion, participant.id, float(t_start), float(t_end), nf)
    t = t_start + rng.uniform(0.1, 0.4)
    if gesture == "stroke":
        _stroke(G, tr, t, t_end, nf)
    elif gesture == "tickle":
        _tickle(G, tr, t, t_end, nf)
    else:
        {"touch": _touch, "press": _press, "push": _push, "pat": _pat, "knock": _knock, "slap": _slap}[gesture](
            G, tr, t, t_end)
    return tr
