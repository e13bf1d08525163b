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

from .speed import RateSpeed

# ------------------------------------------------------------ kalman algebra
# A touch costs a few dozen 2x2 / 4x4 operations; numpy's per-call overhead
# (~1 us a call, ~150 calls a touch) was ~90 % of the tracker's time, so the
# filters below are closed-form algebra on Python floats. A state is a 4-tuple
# (x, y, vx, vy); a covariance the 10-tuple of its upper triangle, row by row:
# (p00, p01, p02, p03, p11, p12, p13, p22, p23, p33). The results equal the
# matrix forms to round-off (tests/test_tracker.py compares them).


def _predict_cv(x, P, dt: float, q: float):
    """Constant velocity: ``F x``, ``F P F^T + q Q1(dt)`` (white acceleration, q = accel^2)."""
    x0, x1, x2, x3 = x
    a00, a01, a02, a03, a11, a12, a13, a22, a23, a33 = P
    b02 = a02 + dt * a22
    b03 = a03 + dt * a23
    b12 = a12 + dt * a23
    b13 = a13 + dt * a33
    dt2 = dt * dt
    qd4 = q * (dt ** 4 / 4)
    qd3 = q * (dt ** 3 / 2)
    return ((x0 + dt * x2, x1 + dt * x3, x2, x3),
            ((a00 + dt * a02) + dt * b02 + qd4, (a01 + dt * a12) + dt * b03, b02 + qd3, b03,
             (a11 + dt * a13) + dt * b13 + qd4, b12, b13 + qd3,
             a22 + q * dt2, a23, a33 + q * dt2))


def _predict_held(x, P, dt: float, hold_q: float):
    """Held: the position alone (a random walk of ``hold_q`` mm^2/s), the velocity pinned to 0."""
    a00, a01, _, _, a11 = P[:5]
    hq = hold_q * dt
    return (x[0], x[1], 0.0, 0.0), (a00 + hq, a01, 0.0, 0.0, a11 + hq, 0.0, 0.0, 1e-6, 0.0, 1e-6)


def _kf_update(x, P, z0: float, z1: float, r00: float, r01: float, r11: float):
    """A position measurement (z0, z1) of covariance R: the updated (x, P) and the
    innovation's likelihood ``exp(-d^2/2) / sqrt(det S)`` (0 if S is not positive)."""
    p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
    s00, s01, s11 = p00 + r00, p01 + r01, p11 + r11
    det = s00 * s11 - s01 * s01
    n0, n1 = z0 - x[0], z1 - x[1]
    if not det > 0:
        # (a covariance cannot give this; kept like the matrix form: no likelihood)
        return x, P, 0.0
    i00, i01, i11 = s11 / det, -s01 / det, s00 / det
    d2 = n0 * (i00 * n0 + i01 * n1) + n1 * (i01 * n0 + i11 * n1)
    like = math.exp(-0.5 * d2) / math.sqrt(max(det, 1e-300))
    # K = P[:, :2] S^-1 (rows: x, y, vx, vy)
    k00, k01 = p00 * i00 + p01 * i01, p00 * i01 + p01 * i11
    k10, k11 = p01 * i00 + p11 * i01, p01 * i01 + p11 * i11
    k20, k21 = p02 * i00 + p12 * i01, p02 * i01 + p12 * i11
    k30, k31 = p03 * i00 + p13 * i01, p03 * i01 + p13 * i11
    xn = (x[0] + (k00 * n0 + k01 * n1), x[1] + (k10 * n0 + k11 * n1),
          x[2] + (k20 * n0 + k21 * n1), x[3] + (k30 * n0 + k31 * n1))
    # P - K P[:2, :]
    Pn = (p00 - (k00 * p00 + k01 * p01), p01 - (k00 * p01 + k01 * p11), p02 - (k00 * p02 + k01 * p12),
          p03 - (k00 * p03 + k01 * p13), p11 - (k10 * p01 + k11 * p11), p12 - (k10 * p02 + k11 * p12),
          p13 - (k10 * p03 + k11 * p13), p22 - (k20 * p02 + k21 * p12), p23 - (k20 * p03 + k21 * p13),
          p33 - (k30 * p03 + k31 * p13))
    return xn, Pn, like


def _mean(ws, models) -> tuple[float, float, float, float]:
    """``sum w_i x_i``: a mixture's mean."""
    m0 = m1 = m2 = m3 = 0.0
    for w, (x, _) in zip(ws, models):
        m0 += w * x[0]
        m1 += w * x[1]
        m2 += w * x[2]
        m3 += w * x[3]
    return m0, m1, m2, m3


def _mix(ws, models):
    """``sum w_i x_i`` and ``sum w_i (P_i + d_i d_i^T)``, ``d_i = x_i - x``: a mixture's mean and covariance."""
    m0, m1, m2, m3 = _mean(ws, models)
    c00 = c01 = c02 = c03 = c11 = c12 = c13 = c22 = c23 = c33 = 0.0
    for w, (x, P) in zip(ws, models):
        d0, d1, d2, d3 = x[0] - m0, x[1] - m1, x[2] - m2, x[3] - m3
        p00, p01, p02, p03, p11, p12, p13, p22, p23, p33 = P
        c00 += w * (p00 + d0 * d0)
        c01 += w * (p01 + d0 * d1)
        c02 += w * (p02 + d0 * d2)
        c03 += w * (p03 + d0 * d3)
        c11 += w * (p11 + d1 * d1)
        c12 += w * (p12 + d1 * d2)
        c13 += w * (p13 + d1 * d3)
        c22 += w * (p22 + d2 * d2)
        c23 += w * (p23 + d2 * d3)
        c33 += w * (p33 + d3 * d3)
    return (m0, m1, m2, m3), (c00, c01, c02, c03, c11, c12, c13, c22, c23, c33)


def _combine(ws, models):
    """:func:`_mix`'s mean, and of its covariance the position block alone
    (p00, p01, p11): all a track reports."""
    m0, m1, m2, m3 = _mean(ws, models)
    c00 = c01 = c11 = 0.0
    for w, (x, P) in zip(ws, models):
        d0, d1 = x[0] - m0, x[1] - m1
        c00 += w * (P[0] + d0 * d0)
        c01 += w * (P[1] + d0 * d1)
        c11 += w * (P[4] + d1 * d1)
    return (m0, m1, m2, m3), (c00, c01, c11)


@dataclass(frozen=True)
class TrackerConfig:
    gate: float = 16.0  # chi^2 (2 dof); 16 ~ p = 3e-4
    accel: float = 500.0  # mm/s^2 rms white acceleration (bench locate: 300-1000 smooth strokes best)
    smooth_accel: float = 20.0  # mm/s^2: the IMM's smooth-stroke model (0: no such model)
    speed0: float = 200.0  # mm/s prior sigma of a new track's velocity
    start_jump: float = 8.0  # mm: a one-touch track's second touch at most this far (hairs ~2 mm apart)
    gap: float = 0.3  # s without a touch ends a track
    min_hits: int = 3
    max_tracks: int = 16
    min_sigma: float = 0.05  # mm: a floor on a touch's sigma (model error)
    rate_pulses: int = 8
    swipe_distance: float = 30.0  # mm
    swipe_ratio: float = 2.0
    swipe_speed: float = 20.0  # mm/s
    stack_gate: float = 16.0  # chi^2 (3 dof, p ~ 1e-3): a pulse that fits a held stack worse starts it afresh
    # two fingers' pulses at one instant (see Tracker._between): a touch within
    # mix_k of its sigma of the segment between two fresh tracks (touched within
    # mix_fresh s), more than mix_margin mm and mix_k sigmas (of the innovation)
    # from both, is not tracked (mix_margin 0: off)
    mix_margin: float = 3.0
    mix_k: float = 2.5
    mix_fresh: float = 0.1


@dataclass
class Track:
    x: tuple  # x, y, vx, vy (the IMM's combination: what is reported)
    P: tuple  # its position covariance (pxx, pxy, pyy)
    last: int  # sample index of its last touch
    first: int
    n: int = 1
    id: int = 0  # 0 while tentative
    times: list[int] = field(default_factory=list)  # recent touch indices (rate)
    anchor: tuple[float, float, int] | None = None  # swipe start: x, y, index
    last_swipe: str = ""
    # the models of the IMM (see Tracker._imm): moving, (smooth,) held, and
    # their probabilities; x, P above are their combination (what is reported)
    models: list = field(default_factory=list)  # [(x, P) moving, ((x, P) smooth,) (x, P) held]
    mu: list = field(default_factory=lambda: [0.5, 0.5])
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


_new = object.__new__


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
    mixed: int = 0  # touches between two tracks (two fingers at one instant), not tracked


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

    def _cv(self, t: Track, dt: float, x: float, y: float, R) -> None:
        """The plain constant-velocity filter's step (predict ``dt`` ahead, update)."""
        xp, Pp = _predict_cv(t.cv[0], t.cv[1], dt, self.config.accel ** 2)
        xn, Pn, _ = _kf_update(xp, Pp, x, y, R[0], R[1], R[2])
        t.cv = (xn, Pn)

    def _imm(self, t: Track, dt: float, z0: float, z1: float, R) -> None:
        """One IMM step of a track: mix the models (transitions: stay with STAY,
        else to any other alike), predict each (moving: constant velocity at
        ``accel``; smooth: the same at ``smooth_accel``, if > 0; held: the
        position alone), update each with the touch, then reweigh the models
        by their innovations' likelihoods and combine them."""
        if len(t.mu) == 3:
            self._imm3(t, dt, z0, z1, R)
        else:
            self._imm_any(t, dt, z0, z1, R)

    def _imm_any(self, t: Track, dt: float, z0: float, z1: float, R) -> None:
        """:meth:`_imm` for any number of models (two without the smooth one)."""
        cfg = self.config
        r00, r01, r11 = R
        mu = t.mu
        k = len(mu)
        move = (1 - self.STAY) / (k - 1)
        stay = self.STAY
        # c_j = sum_i Pi_ij mu_i: the predicted model probabilities
        c = []
        for j in range(k):
            cj = 0.0
            for i in range(k):
                cj += (stay if i == j else move) * mu[i]
            c.append(cj)
        like = []
        models = []
        for j in range(k):
            cj = max(c[j], 1e-300)
            ws = [(stay if i == j else move) * mu[i] / cj for i in range(k)]  # mu_{i|j}
            x0, P0 = _mix(ws, t.models)
            if j == k - 1:
                xp, Pp = _predict_held(x0, P0, dt, self.HOLD_Q)
            else:
                q = cfg.accel ** 2 if j == 0 else cfg.smooth_accel ** 2
                xp, Pp = _predict_cv(x0, P0, dt, q)
            xn, Pn, lj = _kf_update(xp, Pp, z0, z1, r00, r01, r11)
            models.append((xn, Pn))
            like.append(lj)
        w = [cj * lj for cj, lj in zip(c, like)]
        tot = 0.0
        for v in w:
            tot += v
        t.mu = [v / tot for v in w] if tot > 0 and math.isfinite(tot) else c
        t.models = models
        t.x, t.P = _combine(t.mu, models)

    def _imm3(self, t: Track, dt: float, z0: float, z1: float, R) -> None:
        """:meth:`_imm` for the stock three models (moving, smooth, held), the
        mixing written out: the models' states unpacked once for the three
        mixtures instead of walked by :func:`_mix` three times (the IMM was half of
        the tracker's time). The same arithmetic in the same order (sums from 0.0,
        model by model), so the same bits (tests compare it with :meth:`_imm_any`)."""
        cfg = self.config
        r00, r01, r11 = R
        m0, m1, m2 = t.mu
        stay = self.STAY
        move = (1 - stay) / 2
        # c_j = sum_i Pi_ij mu_i: the predicted model probabilities
        c0 = 0.0 + stay * m0 + move * m1 + move * m2
        c1 = 0.0 + move * m0 + stay * m1 + move * m2
        c2 = 0.0 + move * m0 + move * m1 + stay * m2
        (xa, Pa), (xb, Pb), (xc, Pc) = t.models
        a0, a1, a2, a3 = xa
        b0, b1, b2, b3 = xb
        e0, e1, e2, e3 = xc
        A00, A01, A02, A03, A11, A12, A13, A22, A23, A33 = Pa
        B00, B01, B02, B03, B11, B12, B13, B22, B23, B33 = Pb
        C00, C01, C02, C03, C11, C12, C13, C22, C23, C33 = Pc
        models = []
        like = []
        for j in (0, 1, 2):
            cj = max((c0, c1, c2)[j], 1e-300)
            # mu_{i|j} = Pi_ij mu_i / c_j
            wa = (stay if j == 0 else move) * m0 / cj
            wb = (stay if j == 1 else move) * m1 / cj
            wc = (stay if j == 2 else move) * m2 / cj
            x0 = 0.0 + wa * a0 + wb * b0 + wc * e0
            x1 = 0.0 + wa * a1 + wb * b1 + wc * e1
            x2 = 0.0 + wa * a2 + wb * b2 + wc * e2
            x3 = 0.0 + wa * a3 + wb * b3 + wc * e3
            da0, da1, da2, da3 = a0 - x0, a1 - x1, a2 - x2, a3 - x3
            db0, db1, db2, db3 = b0 - x0, b1 - x1, b2 - x2, b3 - x3
            dc0, dc1, dc2, dc3 = e0 - x0, e1 - x1, e2 - x2, e3 - x3
            P0 = (0.0 + wa * (A00 + da0 * da0) + wb * (B00 + db0 * db0) + wc * (C00 + dc0 * dc0),
                  0.0 + wa * (A01 + da0 * da1) + wb * (B01 + db0 * db1) + wc * (C01 + dc0 * dc1),
                  0.0 + wa * (A02 + da0 * da2) + wb * (B02 + db0 * db2) + wc * (C02 + dc0 * dc2),
                  0.0 + wa * (A03 + da0 * da3) + wb * (B03 + db0 * db3) + wc * (C03 + dc0 * dc3),
                  0.0 + wa * (A11 + da1 * da1) + wb * (B11 + db1 * db1) + wc * (C11 + dc1 * dc1),
                  0.0 + wa * (A12 + da1 * da2) + wb * (B12 + db1 * db2) + wc * (C12 + dc1 * dc2),
                  0.0 + wa * (A13 + da1 * da3) + wb * (B13 + db1 * db3) + wc * (C13 + dc1 * dc3),
                  0.0 + wa * (A22 + da2 * da2) + wb * (B22 + db2 * db2) + wc * (C22 + dc2 * dc2),
                  0.0 + wa * (A23 + da2 * da3) + wb * (B23 + db2 * db3) + wc * (C23 + dc2 * dc3),
                  0.0 + wa * (A33 + da3 * da3) + wb * (B33 + db3 * db3) + wc * (C33 + dc3 * dc3))
            if j == 2:
                xp, Pp = _predict_held((x0, x1, x2, x3), P0, dt, self.HOLD_Q)
            else:
                q = cfg.accel ** 2 if j == 0 else cfg.smooth_accel ** 2
                xp, Pp = _predict_cv((x0, x1, x2, x3), P0, dt, q)
            xn, Pn, lj = _kf_update(xp, Pp, z0, z1, r00, r01, r11)
            models.append((xn, Pn))
            like.append(lj)
        l0, l1, l2 = like
        w0, w1, w2 = c0 * l0, c1 * l1, c2 * l2
        tot = 0.0 + w0 + w1 + w2
        t.mu = [w0 / tot, w1 / tot, w2 / tot] if tot > 0 and math.isfinite(tot) else [c0, c1, c2]
        t.models = models
        t.x, t.P = _combine(t.mu, models)

    def _gate(self, t: Track, dt: float, x: float, y: float, R) -> float | None:
        """A touch against a track's constant-velocity prediction ``dt`` ahead: its
        cost ``d^2 + ln det S``, or None outside the gate (``d^2 >= gate``). Only
        the prediction's position part is needed (the chosen track's whole one follows)."""
        inn = self._innovation(t, dt, x, y, R)
        if inn is None:
            return None
        d2, det, n0, n1 = inn
        if t.n == 1 and n0 * n0 + n1 * n1 > self.config.start_jump ** 2:
            # a one-touch track has no velocity yet, and its prior (speed0)
            # would let it take a touch of another finger 15 mm away; but one
            # finger's next pulse is the next hair's, a pitch or two away
            return None
        if not d2 < self.config.gate:
            return None
        return d2 + math.log(det)

    def _innovation(self, t: Track, dt: float, x: float, y: float, R):
        """(d^2, det S, innovation) of a touch against a track's constant-velocity prediction."""
        (a0, a1, a2, a3), (p00, p01, p02, p03, p11, p12, p13, p22, p23, p33) = t.cv
        qd4 = self.config.accel ** 2 * (dt ** 4 / 4)
        s00 = (p00 + dt * p02) + dt * (p02 + dt * p22) + qd4 + R[0]
        s01 = (p01 + dt * p12) + dt * (p03 + dt * p23) + R[1]
        s11 = (p11 + dt * p13) + dt * (p13 + dt * p33) + qd4 + R[2]
        det = s00 * s11 - s01 * s01
        if not det > 0:
            return None
        n0, n1 = x - (a0 + dt * a2), y - (a1 + dt * a3)
        return (s11 * n0 * n0 - 2.0 * s01 * n0 * n1 + s00 * n1 * n1) / det, det, n0, n1

    def _between(self, index: int, rate: float, x: float, y: float, R) -> bool:
        """Two fingers' pulses at one instant are one pulse on the sum of two
        splits, located between the fingers: a touch on the segment between two
        confirmed, fresh tracks' predictions and far from both is that, not a
        finger (taken by the nearer track it would drag it off its finger)."""
        cfg = self.config
        if cfg.mix_margin <= 0:
            return False
        fresh = [(t, dt) for t in self.state.tracks
                 if t.id and t.n >= cfg.min_hits and (dt := max(index - t.last, 0) / rate) <= cfg.mix_fresh]
        if len(fresh) < 2:
            return False  # (one finger: the usual touch pays nothing more)
        far = []  # fresh confirmed tracks' predictions that explain the touch poorly
        for t, dt in fresh:
            inn = self._innovation(t, dt, x, y, R)
            if inn is None or inn[0] < cfg.mix_k ** 2 or math.hypot(inn[2], inn[3]) <= cfg.mix_margin:
                continue  # a touch its own track explains is that finger's
            far.append((x - inn[2], y - inn[3]))
        if len(far) < 2:
            return False
        tol = cfg.mix_k * math.sqrt(max(R[0], R[2]))
        for i in range(len(far)):
            for j in range(i + 1, len(far)):
                (px, py), (qx, qy) = far[i], far[j]
                dx, dy = qx - px, qy - py
                L2 = dx * dx + dy * dy
                u = ((x - px) * dx + (y - py) * dy) / L2 if L2 > 0 else -1.0
                if 0.0 < u < 1.0 and math.hypot(x - (px + u * dx), y - (py + u * dy)) <= tol:
                    return True
        return False

    def _ended(self, t: Track, rate: float) -> TrackUpdate:
        gap = int(math.ceil(self.config.gap * rate))
        return self._report(t, t.last + gap, rate, ended=True)

    def _report(self, t: Track, index: int, rate: float, ended: bool = False) -> TrackUpdate:
        # position: the IMM's; velocity: the moving model's (held, the finger is still)
        vx, vy = (t.cv[0][2], t.cv[0][3]) if t.mu[-1] <= 0.5 else (0.0, 0.0)
        speed = math.hypot(vx, vy)
        rate_hz = 0.0
        rate_speed = 0.0
        if len(t.times) >= 3 and t.times[-1] > t.times[0]:
            rate_hz = (len(t.times) - 1) * rate / (t.times[-1] - t.times[0])
            if self.speed_model is not None:
                rate_speed = self.speed_model.speed(rate_hz, hint=speed)
        px, py = t.x[0], t.x[1]
        sigma = math.sqrt(max(t.P[0] + t.P[2], 0.0) / 2)
        held = bool(t.mu[-1] > 0.5)
        if t.stack is not None and t.stack[3] is not None and (t.stack[2] >= self.STACK_STILL
                                                               or (held and t.stack[2] >= 2)):
            px, py, c = t.stack[3]
            sigma = math.sqrt(max(c[0] + c[2], 0.0) / 2)
        # (TrackUpdate(...) without the frozen dataclass's per-field object.__setattr__)
        u = _new(TrackUpdate)
        u.__dict__.update(id=t.id, index=index, x=px, y=py, vx=vx, vy=vy, speed=speed, rate_speed=rate_speed,
                          rate=rate_hz, n=t.n, sigma=sigma, ended=ended, held=held)
        return u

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

    def _stack_match(self, amps, noise) -> Track | None:
        """The track whose held stack a touch's pulse fits best (within ``stack_gate``), or None."""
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
        return got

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

    def _stack(self, t: Track, amps, noise, z, R) -> None:
        """Add a touch's pulse to its held track's stack (or start one); locate the sum."""
        p = self._pulse(amps, noise) if self.locator is not None else None
        if p is None:
            t.stack = None
            return
        a, s2 = p
        fresh = (a, s2, 1, (z[0], z[1], R))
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
        c0, c1, c2 = float(cov[0]), float(cov[1]), float(cov[2])
        if not (math.isfinite(c0) and math.isfinite(c1) and math.isfinite(c2)):
            st.dropped += 1
            return updates, swipes
        floor = cfg.min_sigma ** 2
        r00, r01, r11 = c0 + floor, c1, c2 + floor
        R = (r00, r01, r11)
        x, y = float(x), float(y)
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
        if self._between(index, rate, x, y, R):
            st.mixed += 1
            return updates, swipes
        best, best_cost = None, math.inf
        for t in st.tracks:
            cost = self._gate(t, max(index - t.last, 0) / rate, x, y, R)
            if cost is None:
                continue
            # a confirmed track beats a tentative one of similar fit (ids stay on real fingers)
            if t.id == 0:
                cost += 2.0
            if cost < best_cost:
                best, best_cost = t, cost
        if best is None and self.locator is not None and amplitudes is not None and noise is not None:
            # outside every position gate, but the split of a held press's stack
            # (at the rim and in the corners a single touch's Gaussian is a poor
            # summary of where it is; its amplitudes are not)
            best = self._stack_match(amplitudes, noise)
        if best is None:
            if len(st.tracks) >= cfg.max_tracks:
                # drop the stalest tentative track, or ignore the touch
                tent = [t for t in st.tracks if t.id == 0]
                if not tent:
                    st.dropped += 1
                    return updates, swipes
                st.tracks.remove(min(tent, key=lambda t: t.last))
            v0 = cfg.speed0 ** 2
            x0 = (x, y, 0.0, 0.0)
            P = (r00, r01, 0.0, 0.0, r11, 0.0, 0.0, v0, 0.0, v0)
            Ph = (r00, r01, 0.0, 0.0, r11, 0.0, 0.0, 1e-6, 0.0, 1e-6)
            moving = [(x0, P)] * (2 if cfg.smooth_accel > 0 else 1)
            k = len(moving) + 1
            t = Track(x=x0, P=R, last=index, first=index, times=[index], models=moving + [(x0, Ph)],
                      mu=[1.0 / k] * k, cv=(x0, P))
            st.tracks.append(t)
            if self.locator is not None:
                self._stack(t, amplitudes, noise, (x, y), R)
            st.started += 1
            self._maybe_confirm(t, index, rate, updates, swipes)
            return updates, swipes
        t = best
        dt = max(index - t.last, 0) / rate
        self._cv(t, dt, x, y, R)
        self._imm(t, dt, x, y, R)
        if self.locator is not None:
            self._stack(t, amplitudes, noise, (x, y), R)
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
            t.anchor = (t.x[0], t.x[1], index)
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
        dx, dy = t.x[0] - ax, t.x[1] - ay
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
            t.anchor = (t.x[0], t.x[1], index)
            return None
        t.anchor = (t.x[0], t.x[1], index)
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
