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

Held presses, from their amplitudes (``Tracker(locator=...)`` and touches that
carry their four amplitudes and noise): while a track is held, its pulses are
one position with one pulse size each, so the *sum* of their amplitudes is one
pulse of that position with the noise of all (``a_n = A_n f(x) + n_n`` sums to
``(sum A_n) f(x) + sum n_n``): it is located once more, at sqrt(n) times the
SNR, and reported instead of the IMM's position. That is the efficient
combination; averaging positions is not where single pulses are not Gaussian
(near the rim the bound is 4-20 mm, the likelihood flat and skewed, and the
estimates biased). A pulse joins the stack while its amplitudes fit the
stack's position (chi^2, 3 dof, at most ``stack_gate``; the IMM's mode is
not asked: in the corners the touches' positions are too poor for it, the
amplitudes are not); else the stack starts afresh from it, which a moving
finger soon makes it do. The stack is reported when the IMM says held, or
once ``STACK_STILL`` pulses in a row have fitted it.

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
    smooth_accel: float = 20.0  # mm/s^2: the IMM's smooth-stroke model (0: no such model)
    speed0: float = 200.0  # mm/s prior sigma of a new track's velocity
    gap: float = 0.3  # s without a touch ends a track
    min_hits: int = 3
    max_tracks: int = 16
    min_sigma: float = 0.05  # mm: a floor on a touch's sigma (model error)
    rate_pulses: int = 8
    swipe_distance: float = 30.0  # mm
    swipe_ratio: float = 2.0
    swipe_speed: float = 20.0  # mm/s
    stack_gate: float = 16.0  # chi^2 (3 dof, p ~ 1e-3): a pulse that fits a held stack worse starts it afresh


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
    # the models of the IMM (see Tracker._predict): moving, (smooth,) held, and
    # their probabilities; x, P above are their combination (what is reported)
    models: list = field(default_factory=list)  # [(x, P) moving, ((x, P) smooth,) (x, P) held]
    mu: np.ndarray = field(default_factory=lambda: np.array([0.5, 0.5]))
    # a plain constant-velocity filter beside it, for the assignment (a held
    # model mixed in would weaken the velocity that carries fingers through a crossing)
    cv: tuple = ()
    # held presses (see the module docstring): summed sign-aligned amplitudes,
    # summed noise variances, pulses, and the stack's estimate (x, y, cov)
    stack: tuple | None = None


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
                 state: TrackerState | None = None, locator=None):
        self.config = config
        self.speed_model = speed_model
        self.state = state if state is not None else TrackerState()
        #: a :class:`~bioai2d.locate.methods.TouchLocator` to locate held presses'
        #: summed amplitudes with (None: positions are combined by the IMM alone)
        self.locator = locator

    # ------------------------------------------------------------ kalman (IMM)
    #: per-touch probability that the finger keeps moving / keeps still
    STAY = 0.98
    #: the held model's position random walk (mm^2/s): a press or a push drifts a little
    HOLD_Q = 0.2
    #: a stack of this many pulses, each of which fitted it, is reported even if the IMM
    #: is not sure the finger is still (in the corners the touches' positions are too
    #: poor for the IMM to tell; the amplitudes are not)
    STACK_STILL = 12

    def _models(self, dt: float):
        """(F, Q) of the moving (constant velocity, white acceleration ``accel``),
        the smooth (the same with ``smooth_accel``; if > 0) and the held (position
        only, slow random walk; velocity pinned to 0) models."""
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        dt2, dt3, dt4 = dt * dt, dt ** 3, dt ** 4
        Q1 = np.array([[dt4 / 4, 0, dt3 / 2, 0], [0, dt4 / 4, 0, dt3 / 2],
                       [dt3 / 2, 0, dt2, 0], [0, dt3 / 2, 0, dt2]])
        Fh = np.diag([1.0, 1.0, 0.0, 0.0])
        Qh = np.diag([self.HOLD_Q * dt, self.HOLD_Q * dt, 1e-6, 1e-6])
        out = [(F, self.config.accel ** 2 * Q1)]
        if self.config.smooth_accel > 0:
            out.append((F, self.config.smooth_accel ** 2 * Q1))
        out.append((Fh, Qh))
        return out

    def _transitions(self, k: int) -> np.ndarray:
        """Per-touch model transitions: stay with STAY, else to any other alike."""
        Pi = np.full((k, k), (1 - self.STAY) / (k - 1))
        np.fill_diagonal(Pi, self.STAY)
        return Pi

    def _predict(self, t: Track, index: int, rate: float):
        """The IMM's mixing and prediction: per model (x, P), the predicted model
        probabilities c, and their combination (x, P) for gating."""
        dt = max(index - t.last, 0) / rate
        models = self._models(dt)
        k = len(models)
        Pi = self._transitions(k)
        c = Pi.T @ t.mu  # c_j = sum_i Pi_ij mu_i
        preds = []
        for j, (F, Q) in enumerate(models):
            w = Pi[:, j] * t.mu / max(c[j], 1e-300)  # mu_{i|j}
            x0 = sum(w[i] * t.models[i][0] for i in range(k))
            P0 = sum(w[i] * (t.models[i][1] + np.outer(t.models[i][0] - x0, t.models[i][0] - x0)) for i in range(k))
            preds.append((F @ x0, F @ P0 @ F.T + Q))
        xp = sum(c[j] * preds[j][0] for j in range(k))
        Pp = sum(c[j] * (preds[j][1] + np.outer(preds[j][0] - xp, preds[j][0] - xp)) for j in range(k))
        return preds, c, xp, Pp

    def _update(self, t: Track, z: np.ndarray, R: np.ndarray, preds, c) -> None:
        like = np.zeros(len(preds))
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
        t.x = sum(t.mu[j] * models[j][0] for j in range(len(models)))
        t.P = sum(t.mu[j] * (models[j][1] + np.outer(models[j][0] - t.x, models[j][0] - t.x))
                  for j in range(len(models)))

    def _ended(self, t: Track, rate: float) -> TrackUpdate:
        gap = int(math.ceil(self.config.gap * rate))
        return self._report(t, t.last + gap, rate, ended=True)

    def _report(self, t: Track, index: int, rate: float, ended: bool = False) -> TrackUpdate:
        # position: the IMM's; velocity: the moving model's (held, the finger is still)
        v = t.cv[0][2:] if t.mu[-1] <= 0.5 else np.zeros(2)
        vx, vy = float(v[0]), float(v[1])
        speed = math.hypot(vx, vy)
        rate_hz = 0.0
        rate_speed = 0.0
        if len(t.times) >= 3 and t.times[-1] > t.times[0]:
            rate_hz = (len(t.times) - 1) * rate / (t.times[-1] - t.times[0])
            if self.speed_model is not None:
                rate_speed = self.speed_model.speed(rate_hz, hint=speed)
        px, py = float(t.x[0]), float(t.x[1])
        sigma = math.sqrt(max(float(t.P[0, 0] + t.P[1, 1]), 0.0) / 2)
        held = bool(t.mu[-1] > 0.5)
        if t.stack is not None and t.stack[3] is not None and (t.stack[2] >= self.STACK_STILL
                                                               or (held and t.stack[2] >= 2)):
            px, py, c = t.stack[3]
            sigma = math.sqrt(max(c[0] + c[2], 0.0) / 2)
        return TrackUpdate(t.id, index, px, py, vx, vy, speed, rate_speed, rate_hz, t.n, sigma, ended, held)

    @staticmethod
    def _pulse(amps, noise):
        """A touch's pulse as (sign-aligned amplitudes, noise variances), or None
        if it is not a usable one (not 4 channels, not finite, absurd, zero sum)."""
        if amps is None or noise is None:
            return None
        try:
            a = [float(v) for v in amps]
            s = [float(v) for v in noise]
        except (TypeError, ValueError):
            return None
        if len(a) != 4 or len(s) != 4 or not all(math.isfinite(v) and abs(v) <= 1e6 for v in a + s):
            return None
        if min(s) <= 0:
            return None
        tot = ((a[0] + a[1]) + a[2]) + a[3]
        if tot == 0:
            return None
        sign = 1.0 if tot > 0 else -1.0
        return [v * sign for v in a], [v * v for v in s]

    def _stack_match(self, index: int, rate: float, amps, noise, z, R):
        p = self._pulse(amps, noise)
        if p is None:
            return None
        a, s2 = p
        got, best = None, self.config.stack_gate
        for t in self.state.tracks:
            if t.stack is None:
                continue
            c2 = self._stack_chi2(t, a, s2) / (1.0 + 1.0 / t.stack[2])
            if c2 <= best:
                got, best = t, c2
        if got is None:
            return None
        F, Q = self._models(max(index - got.last, 0) / rate)[0]
        xc = F @ got.cv[0]
        Pc = F @ got.cv[1] @ F.T + Q
        return got, (xc, Pc, Pc[:2, :2] + R, z - xc[:2])

    def _stack_chi2(self, t: Track, a, s2) -> float:
        """Does a pulse's split fit a track's stack? chi^2 (3 dof) of its sign-aligned
        amplitudes ``a`` (noise variances ``s2``) against the fractions at the
        stack's position, its own size fitted: tested in amplitude space, where the
        noise is Gaussian even at the rim (a position there is not)."""
        if t.stack is None or t.stack[3] is None:
            return math.inf
        sx, sy, _ = t.stack[3]
        f = self.locator.model.fractions(sx, sy).tolist()
        w = [1.0 / max(v, 1e-300) for v in s2]
        A = sum(wk * ak * fk for wk, ak, fk in zip(w, a, f)) / max(sum(wk * fk * fk for wk, fk in zip(w, f)), 1e-300)
        return sum(wk * (ak - A * fk) ** 2 for wk, ak, fk in zip(w, a, f))

    def _stack(self, t: Track, amps, noise, z: np.ndarray, R: np.ndarray) -> None:
        """Add a touch's pulse to its held track's stack (or start one); locate the sum."""
        p = self._pulse(amps, noise) if self.locator is not None else None
        if p is None:
            t.stack = None
            return
        a, s2 = p
        fresh = (a, s2, 1, (float(z[0]), float(z[1]), (R[0, 0], R[0, 1], R[1, 1])))
        if t.stack is None or t.stack[3] is None:
            t.stack = fresh
            return
        # (the residual's variance: the pulse's plus the stack's own, ~1/n of it)
        if not self._stack_chi2(t, a, s2) / (1.0 + 1.0 / t.stack[2]) <= self.config.stack_gate:
            t.stack = fresh
            return
        sa = [p + q for p, q in zip(t.stack[0], a)]
        sv = [p + q for p, q in zip(t.stack[1], s2)]
        est = self.locator.locate_one(sa, [math.sqrt(v) for v in sv])
        good = est.ok and all(map(math.isfinite, (est.x, est.y, *est.cov)))
        t.stack = (sa, sv, t.stack[2] + 1, (est.x, est.y, est.cov) if good else t.stack[3])

    # ------------------------------------------------------------ main
    def update(self, index: int, rate: float, x: float, y: float, cov, amplitudes=None,
               noise=None) -> tuple[list[TrackUpdate], list[SwipeEvent]]:
        """One touch; ``amplitudes``, ``noise``: its pulse's four amplitudes and
        their noise (optional: for held presses, see the module docstring)."""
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
            F, Q = self._models(max(index - t.last, 0) / rate)[0]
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
        if best is None and self.locator is not None and amplitudes is not None and noise is not None:
            # outside every position gate, but the split of a held press's stack
            # (at the rim and in the corners a single touch's Gaussian is a poor
            # summary of where it is; its amplitudes are not)
            best = self._stack_match(index, rate, amplitudes, noise, z, R)
            if best is not None:
                best_pred = best[1]
                best = best[0]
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
            moving = [(x0.copy(), P.copy()) for _ in range(2 if cfg.smooth_accel > 0 else 1)]
            k = len(moving) + 1
            t = Track(x=x0, P=P, last=index, first=index, times=[index], models=moving + [(x0.copy(), Ph)],
                      mu=np.full(k, 1.0 / k), cv=(x0.copy(), P.copy()))
            st.tracks.append(t)
            if self.locator is not None:
                self._stack(t, amplitudes, noise, z, R)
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
        if self.locator is not None:
            self._stack(t, amplitudes, noise, z, R)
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
