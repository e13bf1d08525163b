"""Multi-finger tracking: touches -> tracks with stable ids, their speed, and swipes.

Each pulse is one hair under one finger, so touches arrive one at a time, in
sample order, and two fingers stroking at once (Supp. Fig. 19) interleave
their pulses. A track is a constant-velocity Kalman filter (state x, y, vx,
vy; white acceleration of ``accel`` mm/s^2 rms) whose measurement noise is
each touch's own covariance (the locator's), so a pulse near an edge (sigma ~
8 mm) moves a track less than one in the centre (~1.5 mm at SNR 300).

Assignment: a touch goes to the track whose predicted position explains it
best, ``d^2 + ln det S`` (the negative log-likelihood of the innovation), among
those within the gate ``d^2 < gate`` (chi^2, 2 degrees of freedom); otherwise
it starts a tentative track. Because touches come singly, this per-touch
choice is the whole assignment problem (a 1 x N one: batching touches into a
joint assignment, e.g. scipy's linear_sum_assignment, would make the result
depend on how they were grouped, i.e. on block boundaries). A track is
confirmed, gets the next id and is published from its ``min_hits``-th touch
on (a stray pulse never becomes a track); it ends after ``gap`` seconds
without a touch. Time is the sample index: a track's end is decided by the
first touch after the gap (or the end of the stream), and the end event
carries the index at which the gap expired, so the output is the same for any
block split and any replay speed.

Held still: each track is an interacting-multiple-model (IMM) filter of two
Kalman filters, the moving one above and a "held" one (the position alone, a
random walk of ``HOLD_Q`` mm^2/s, the velocity pinned to 0), mixed at each
touch with a ``STAY`` probability of keeping the current mode; the track's
estimate is their probability-weighted combination (``held`` when the held
model is the likelier). A press's pulses then average as ~1/n, where the
moving model alone would give ~4/n (it spends pulses on a velocity); a slow
stroke, which the held model explains nearly as well, gets a blend of both
instead of a lagging mean.

Speed: the Kalman velocity (from positions), and the spike rate of the track
(its last ``rate_pulses`` touches) inverted through the inverted U
(:class:`bioai2d.locate.speed.RateSpeed`), the Kalman speed choosing the branch.

Swipes (the touchpad scene, Supp. Fig. 21): once a confirmed track has moved
``swipe_distance`` mm from where the current swipe started, mostly along one
axis (``swipe_ratio`` times more than across it) and at ``swipe_speed`` mm/s
or more on average, a swipe ``right`` (+x, towards E2), ``left``, ``up`` (+y,
towards E4) or ``down`` is emitted at once (not when the finger lifts); the
next swipe of the same track must go another way (a back-and-forth stroke
swipes left, right, left ...).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .speed import RateSpeed


@dataclass(frozen=True)
class TrackerConfig:
    gate: float = 16.0  # chi^2 (2 dof); 16 ~ p = 3e-4
    accel: float = 500.0  # mm/s^2 rms white acceleration (bench locate: 300-1000 smooth strokes best)
    speed0: float = 200.0  # mm/s prior sigma of a new track's velocity
    gap: float = 0.3  # s without a touch ends a track
    min_hits: int = 3
    max_tracks: int = 16
    min_sigma: float = 0.05  # mm: a floor on a touch's sigma (model error)
    rate_pulses: int = 8
    swipe_distance: float = 30.0  # mm
    swipe_ratio: float = 2.0
    swipe_speed: float = 20.0  # mm/s


@dataclass
class Track:
    x: np.ndarray  # (4,) x, y, vx, vy
    P: np.ndarray  # (4, 4)
    last: int  # sample index of its last touch
    first: int
    n: int = 1
    id: int = 0  # 0 while tentative
    times: list[int] = field(default_factory=list)  # recent touch indices (rate)
    anchor: tuple[float, float, int] | None = None  # swipe start: x, y, index
    last_swipe: str = ""
    # the two models of the IMM (see Tracker._predict): moving and held, and
    # their probabilities; x, P above are their combination (what is reported)
    models: list = field(default_factory=list)  # [(x, P) moving, (x, P) held]
    mu: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.5]))
    # a plain constant-velocity filter beside it, for the assignment (a held
    # model mixed in would weaken the velocity that carries fingers through a crossing)
    cv: tuple = ()


@dataclass(frozen=True)
class TrackUpdate:
    id: int
    index: int
    x: float
    y: float
    vx: float
    vy: float
    speed: float
    rate_speed: float
    rate: float
    n: int
    sigma: float
    ended: bool = False
    held: bool = False


@dataclass(frozen=True)
class SwipeEvent:
    id: int
    index: int
    start: int
    direction: str
    dx: float
    dy: float
    speed: float


@dataclass
class TrackerState:
    tracks: list[Track] = field(default_factory=list)
    next_id: int = 1
    last_index: int | None = None
    started: int = 0
    confirmed: int = 0
    dropped: int = 0  # touches ignored (capacity, bad input)


class Tracker:
    """Kernel: ``update(index, rate, x, y, cov) -> (track updates, swipes)``; ``flush()`` at the end."""

    def __init__(self, config: TrackerConfig = TrackerConfig(), speed_model: RateSpeed | None = None,
                 state: TrackerState | None = None):
        self.config = config
        self.speed_model = speed_model
        self.state = state if state is not None else TrackerState()

    # ------------------------------------------------------------ kalman (IMM)
    #: per-touch probability that the finger keeps moving / keeps still
    STAY = 0.98
    #: the held model's position random walk (mm^2/s): a press or a push drifts a little
    HOLD_Q = 0.2

    def _models(self, dt: float):
        """(F, Q) of the moving (constant velocity, white acceleration) and the held
        (position only, slow random walk; velocity pinned to 0) models."""
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        q = self.config.accel ** 2
        dt2, dt3, dt4 = dt * dt, dt ** 3, dt ** 4
        Q = q * np.array([[dt4 / 4, 0, dt3 / 2, 0], [0, dt4 / 4, 0, dt3 / 2],
                          [dt3 / 2, 0, dt2, 0], [0, dt3 / 2, 0, dt2]])
        Fh = np.diag([1.0, 1.0, 0.0, 0.0])
        Qh = np.diag([self.HOLD_Q * dt, self.HOLD_Q * dt, 1e-6, 1e-6])
        return (F, Q), (Fh, Qh)

    def _predict(self, t: Track, index: int, rate: float):
        """The IMM's mixing and prediction: per model (x, P), the predicted model
        probabilities c, and their combination (x, P) for gating."""
        dt = max(index - t.last, 0) / rate
        Pi = np.array([[self.STAY, 1 - self.STAY], [1 - self.STAY, self.STAY]])
        c = Pi.T @ t.mu  # c_j = sum_i Pi_ij mu_i
        preds = []
        for j, (F, Q) in enumerate(self._models(dt)):
            w = Pi[:, j] * t.mu / max(c[j], 1e-300)  # mu_{i|j}
            x0 = sum(w[i] * t.models[i][0] for i in range(2))
            P0 = sum(w[i] * (t.models[i][1] + np.outer(t.models[i][0] - x0, t.models[i][0] - x0)) for i in range(2))
            preds.append((F @ x0, F @ P0 @ F.T + Q))
        xp = c[0] * preds[0][0] + c[1] * preds[1][0]
        Pp = sum(c[j] * (preds[j][1] + np.outer(preds[j][0] - xp, preds[j][0] - xp)) for j in range(2))
        return preds, c, xp, Pp

    def _update(self, t: Track, z: np.ndarray, R: np.ndarray, preds, c) -> None:
        like = np.zeros(2)
        models = []
        for j, (xp, Pp) in enumerate(preds):
            S = Pp[:2, :2] + R
            nu = z - xp[:2]
            Si = np.linalg.inv(S)
            det = float(np.linalg.det(S))
            like[j] = math.exp(-0.5 * float(nu @ Si @ nu)) / math.sqrt(max(det, 1e-300)) if det > 0 else 0.0
            K = Pp[:, :2] @ Si
            x = xp + K @ nu
            P = Pp - K @ Pp[:2, :]
            models.append((x, 0.5 * (P + P.T)))
        mu = c * like
        tot = float(mu.sum())
        t.mu = mu / tot if tot > 0 and math.isfinite(tot) else c
        t.models = models
        t.x = t.mu[0] * models[0][0] + t.mu[1] * models[1][0]
        t.P = sum(t.mu[j] * (models[j][1] + np.outer(models[j][0] - t.x, models[j][0] - t.x)) for j in range(2))

    def _ended(self, t: Track, rate: float) -> TrackUpdate:
        gap = int(math.ceil(self.config.gap * rate))
        return self._report(t, t.last + gap, rate, ended=True)

    def _report(self, t: Track, index: int, rate: float, ended: bool = False) -> TrackUpdate:
        # position: the IMM's; velocity: the moving model's (held, the finger is still)
        v = t.cv[0][2:] if t.mu[1] <= 0.5 else np.zeros(2)
        vx, vy = float(v[0]), float(v[1])
        speed = math.hypot(vx, vy)
        rate_hz = 0.0
        rate_speed = 0.0
        if len(t.times) >= 3 and t.times[-1] > t.times[0]:
            rate_hz = (len(t.times) - 1) * rate / (t.times[-1] - t.times[0])
            if self.speed_model is not None:
                rate_speed = self.speed_model.speed(rate_hz, hint=speed)
        sigma = math.sqrt(max(float(t.P[0, 0] + t.P[1, 1]), 0.0) / 2)
        return TrackUpdate(t.id, index, float(t.x[0]), float(t.x[1]), vx, vy, speed, rate_speed, rate_hz, t.n,
                           sigma, ended, bool(t.mu[1] > 0.5))

    # ------------------------------------------------------------ main
    def update(self, index: int, rate: float, x: float, y: float, cov) -> tuple[list[TrackUpdate], list[SwipeEvent]]:
        cfg, st = self.config, self.state
        updates: list[TrackUpdate] = []
        swipes: list[SwipeEvent] = []
        if not (math.isfinite(x) and math.isfinite(y) and rate > 0):
            st.dropped += 1
            return updates, swipes
        R = np.array([[cov[0], cov[1]], [cov[1], cov[2]]], dtype=float)
        if not np.all(np.isfinite(R)):
            st.dropped += 1
            return updates, swipes
        floor = cfg.min_sigma ** 2
        R = R + np.eye(2) * floor
        gap = int(math.ceil(cfg.gap * rate))
        # tracks whose quiet gap expired before this touch are over
        alive = []
        for t in st.tracks:
            if index - t.last > gap:
                if t.id:
                    updates.append(self._ended(t, rate))
            else:
                alive.append(t)
        st.tracks = alive
        st.last_index = index
        z = np.array([x, y])
        best, best_cost, best_pred = None, math.inf, None
        for t in st.tracks:
            (F, Q), _ = self._models(max(index - t.last, 0) / rate)
            xc = F @ t.cv[0]
            Pc = F @ t.cv[1] @ F.T + Q
            S = Pc[:2, :2] + R
            det = float(np.linalg.det(S))
            if not det > 0:
                continue
            nu = z - xc[:2]
            d2 = float(nu @ np.linalg.solve(S, nu))
            if d2 >= cfg.gate:
                continue
            cost = d2 + math.log(det)
            # a confirmed track beats a tentative one of similar fit (ids stay on real fingers)
            if t.id == 0:
                cost += 2.0
            if cost < best_cost:
                best, best_cost, best_pred = t, cost, (xc, Pc, S, nu)
        if best is None:
            if len(st.tracks) >= cfg.max_tracks:
                # drop the stalest tentative track, or ignore the touch
                tent = [t for t in st.tracks if t.id == 0]
                if not tent:
                    st.dropped += 1
                    return updates, swipes
                st.tracks.remove(min(tent, key=lambda t: t.last))
            P = np.zeros((4, 4))
            P[:2, :2] = R
            P[2, 2] = P[3, 3] = cfg.speed0 ** 2
            x0 = np.array([x, y, 0.0, 0.0])
            Ph = P.copy()
            Ph[2, 2] = Ph[3, 3] = 1e-6
            t = Track(x=x0, P=P, last=index, first=index, times=[index], models=[(x0.copy(), P), (x0.copy(), Ph)],
                      cv=(x0.copy(), P.copy()))
            st.tracks.append(t)
            st.started += 1
            self._maybe_confirm(t, index, rate, updates, swipes)
            return updates, swipes
        t = best
        xc, Pc, S, nu = best_pred
        K = Pc[:, :2] @ np.linalg.inv(S)
        Pn = Pc - K @ Pc[:2, :]
        t.cv = (xc + K @ nu, 0.5 * (Pn + Pn.T))
        preds, c, _, _ = self._predict(t, index, rate)
        self._update(t, z, R, preds, c)
        t.last = index
        t.n += 1
        t.times.append(index)
        if len(t.times) > cfg.rate_pulses:
            del t.times[0]
        self._maybe_confirm(t, index, rate, updates, swipes)
        return updates, swipes

    def _maybe_confirm(self, t: Track, index: int, rate: float, updates, swipes) -> None:
        cfg, st = self.config, self.state
        if t.id == 0 and t.n >= cfg.min_hits:
            t.id = st.next_id
            st.next_id += 1
            st.confirmed += 1
            t.anchor = (float(t.x[0]), float(t.x[1]), index)
        if t.id:
            updates.append(self._report(t, index, rate))
            sw = self._swipe(t, index, rate)
            if sw is not None:
                swipes.append(sw)

    def _swipe(self, t: Track, index: int, rate: float) -> SwipeEvent | None:
        cfg = self.config
        if t.anchor is None:
            return None
        ax, ay, ai = t.anchor
        dx, dy = float(t.x[0]) - ax, float(t.x[1]) - ay
        dist = math.hypot(dx, dy)
        if dist < cfg.swipe_distance or index <= ai:
            return None
        speed = dist * rate / (index - ai)
        if abs(dx) >= cfg.swipe_ratio * abs(dy):
            direction = "right" if dx > 0 else "left"
        elif abs(dy) >= cfg.swipe_ratio * abs(dx):
            direction = "up" if dy > 0 else "down"
        else:
            # a diagonal: no swipe, start measuring afresh from here
            t.anchor = (float(t.x[0]), float(t.x[1]), index)
            return None
        t.anchor = (float(t.x[0]), float(t.x[1]), index)
        if speed < cfg.swipe_speed or direction == t.last_swipe:
            return None
        t.last_swipe = direction
        return SwipeEvent(t.id, index, ai, direction, dx, dy, speed)

    def flush(self, rate: float) -> list[TrackUpdate]:
        """End of the stream: every confirmed track ends."""
        st = self.state
        out = [self._ended(t, rate) for t in st.tracks if t.id]
        st.tracks = []
        return out
