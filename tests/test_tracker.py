"""Tracker: two fingers at once keep their ids (parallel and crossing), tracks end after
a quiet gap, swipes point the right way, a held press averages its pulses."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bioai2d.locate.bench import finger_pulses
from bioai2d.locate.methods import TouchLocator
from bioai2d.locate.model import model_for_film
from bioai2d.locate.tracker import Tracker, TrackerConfig
from bioai2d.messages import Swipe, Touch, Track
from bioai2d.sensor.film import get_film
from bioai2d.stage import StageContext
from bioai2d_plugins.tracker import Tracker as TrackerStage

RATE = 10000.0


@pytest.fixture(scope="module")
def loc():
    film = get_film()
    return film, TouchLocator(model_for_film(film), "ml")


def _touches(loc, paths, speed, snr=300.0, pitch=2.0, seed=0):
    """Interleaved pulses of fingers moving along ``paths`` (callables u -> (x, y)),
    one pulse per ``pitch`` mm each, at random phases: (index, finger, x, y, cov, true x, true y)."""
    film, L = loc
    out, r = finger_pulses(L, film, paths, speed, snr, pitch, np.random.default_rng(seed), RATE)
    return [(i, f, float(r.x[k]), float(r.y[k]), (float(r.vxx[k]), float(r.vxy[k]), float(r.vyy[k])), x, y)
            for k, (i, f, x, y) in enumerate(out)]


def _run(touches, cfg=TrackerConfig(), skip=lambda x, y: False):
    """Run the tracker; ids_by_finger: the ids each finger's touches went to (those
    at true positions where ``skip`` holds are left out of it)."""
    tr = Tracker(cfg)
    ids_by_finger: dict[int, set[int]] = {}
    tracks, swipes = [], []
    for i, f, x, y, cov, *true in touches:
        ups, sw = tr.update(i, RATE, x, y, cov)
        swipes += sw
        for u in ups:
            tracks.append(u)
        live = [u for u in ups if not u.ended]
        if live and not (true and skip(*true)):
            ids_by_finger.setdefault(f, set()).add(live[-1].id)
    tracks += tr.flush(RATE)
    return ids_by_finger, tracks, swipes


def test_two_parallel_fingers_are_two_tracks_with_stable_ids(loc):
    paths = [lambda u: (15 + 70 * u, 40.0), lambda u: (15 + 70 * u, 62.0)]
    touches = _touches(loc, paths, speed=60.0)
    ids, tracks, _ = _run(touches)
    assert ids[0] and ids[1] and len(ids[0]) == 1 and len(ids[1]) == 1 and ids[0] != ids[1]
    ended = [t for t in tracks if t.ended]
    assert sorted(t.id for t in ended) == sorted(ids[0] | ids[1])
    for t in (t for t in tracks if not t.ended):
        y_true = 40.0 if t.id in ids[0] else 62.0
        assert abs(t.y - y_true) < 6.0


def test_two_crossing_fingers_keep_their_ids_through_the_crossing(loc):
    # an X: one finger down-left to up-right, the other up-left to down-right
    paths = [lambda u: (15 + 70 * u, 20 + 60 * u), lambda u: (15 + 70 * u, 80 - 60 * u)]
    # where the fingers meet, a pulse could come from either: which track it joins
    # there is a coin toss; what matters is that each finger keeps its id beyond
    near_crossing = lambda x, y: math.hypot(x - 50.0, y - 50.0) < 6.0  # noqa: E731
    swaps = 0
    for seed in range(10):
        touches = _touches(loc, paths, speed=80.0, seed=seed)
        ids, tracks, _ = _run(touches, skip=near_crossing)
        swaps += len(ids[0]) != 1 or len(ids[1]) != 1 or ids[0] == ids[1]
        assert len({t.id for t in tracks}) == 2  # never a third track
    # the constant-velocity prediction carries both tracks through the crossing;
    # at SNR 300 (1.5 mm per pulse) about 1 crossing in 20 still swaps the two
    # (measured over 20 seeds; at accel 3000 it is 1 in 2)
    assert swaps <= 1


def test_a_track_ends_after_a_quiet_gap(loc):
    cfg = TrackerConfig(gap=0.2)
    p = [lambda u: (30 + 40 * u, 50.0)]
    first = _touches(loc, p, speed=50.0, seed=4)
    last_index = first[-1][0]
    later = [(i + last_index + int(0.5 * RATE), f, x, y, cov) for i, f, x, y, cov, *_ in _touches(loc, p, 50.0, seed=5)]
    ids, tracks, _ = _run(first + later, cfg)
    assert len(ids[0]) == 2  # the same finger after 0.5 s is a new contact
    ends = sorted((t for t in tracks if t.ended), key=lambda t: t.index)
    assert ends[0].index == last_index + int(math.ceil(0.2 * RATE))  # when the gap expired, not when noticed


@pytest.mark.parametrize("direction, path", [
    ("right", lambda u: (15 + 70 * u, 50.0)), ("left", lambda u: (85 - 70 * u, 45.0)),
    ("up", lambda u: (50.0, 15 + 70 * u)), ("down", lambda u: (55.0, 85 - 70 * u)),
])
def test_swipes_point_the_way_the_finger_went(loc, direction, path):
    _, _, swipes = _run(_touches(loc, [path], speed=100.0, seed=6))
    assert [s.direction for s in swipes] == [direction]


def test_a_back_and_forth_stroke_swipes_both_ways_and_a_diagonal_not_at_all(loc):
    there = _touches(loc, [lambda u: (15 + 70 * u, 50.0)], speed=100.0, seed=7)
    end = there[-1][0]
    back = [(i + end + 300, f, x, y, cov) for i, f, x, y, cov, *_ in
            _touches(loc, [lambda u: (85 - 70 * u, 50.0)], speed=100.0, seed=8)]
    ids, _, swipes = _run(there + back)
    assert [s.direction for s in swipes] == ["right", "left"]
    _, _, diag = _run(_touches(loc, [lambda u: (15 + 70 * u, 15 + 70 * u)], speed=100.0, seed=9))
    assert diag == []


def test_a_held_press_averages_its_pulses(loc):
    film, L = loc
    rng = np.random.default_rng(10)
    errs = {1: [], 16: []}
    for trial in range(40):
        x0, y0 = rng.uniform(25, 75, 2)
        a = film.split(np.full(16, x0), np.full(16, y0)) + rng.normal(0, 1 / 300, (16, 4))
        r = L.locate(a, 1 / 300)
        tr = Tracker(TrackerConfig(min_hits=1))
        for k in range(16):
            ups, _ = tr.update(k * 500, RATE, float(r.x[k]), float(r.y[k]), (float(r.vxx[k]), float(r.vxy[k]),
                                                                             float(r.vyy[k])))
        errs[1].append((r.x[0] - x0) ** 2 + (r.y[0] - y0) ** 2)
        errs[16].append((ups[-1].x - x0) ** 2 + (ups[-1].y - y0) ** 2)
        assert ups[-1].held
    # 16 pulses: ~1/4 of one pulse's error (sqrt 16), with room for sampling noise
    assert math.sqrt(np.mean(errs[16])) < 0.45 * math.sqrt(np.mean(errs[1]))


def test_stage_publishes_tracks_and_swipes_and_ignores_overlaps(loc):
    st = TrackerStage(TrackerStage.Params(), StageContext(node="tracker"))
    out = []
    for i, f, x, y, cov, *_ in _touches(loc, [lambda u: (15 + 70 * u, 50.0)], speed=100.0, seed=11):
        t = Touch(index=i, rate=RATE, x=x, y=y, sigma=1.0, sigma_x=math.sqrt(cov[0]), sigma_y=math.sqrt(cov[2]),
                  cov_xy=cov[1])
        out += list(st.process("touch", t))
    out += list(st.process("touch", Touch(index=10 ** 6, rate=RATE, x=50, y=50, sigma=1.0, flags=("overlap",))))
    out += list(st.flush())
    tracks = [m for p, m in out if p == "track"]
    swipes = [m for p, m in out if p == "swipe"]
    assert all(isinstance(m, Track) for m in tracks) and {m.id for m in tracks} == {1}
    assert tracks[-1].ended and 60 < tracks[-2].speed < 140
    assert [s.direction for s in swipes] == ["right"] and isinstance(swipes[0], Swipe)
    assert st.ignored == 1 and st.metrics()["tracks_confirmed"] == 1.0
    ev = tracks[0].to_event()
    assert {"id", "x", "y", "vx", "vy", "speed", "n"} <= set(ev)


def _held(film, L, x0, y0, n, rng, stack):
    a = film.split(np.full(n, x0), np.full(n, y0)) + rng.normal(0, 1 / 300, (n, 4))
    r = L.locate(a, 1 / 300)
    tr = Tracker(TrackerConfig(min_hits=1), locator=L if stack else None)
    for k in range(n):
        ups, _ = tr.update(k * 500, RATE, float(r.x[k]), float(r.y[k]), (float(r.vxx[k]), float(r.vxy[k]),
                                                                         float(r.vyy[k])), a[k], (1 / 300,) * 4)
    return ups[-1], a


def test_a_held_press_at_the_rim_is_located_from_its_summed_amplitudes(loc):
    """5-8 mm from an edge one pulse's bound is 5-10 mm and skewed: averaging the
    positions stays biased; the summed amplitudes are one pulse of sqrt(n) x the SNR."""
    film, _ = loc
    L = TouchLocator(model_for_film(film), "bayes")
    rng = np.random.default_rng(12)
    err = {False: [], True: []}
    whole = 0
    for trial in range(16):
        x0, y0 = (rng.uniform(5, 8), rng.uniform(20, 80)) if trial % 2 else (rng.uniform(20, 80), rng.uniform(92, 95))
        for stack in (False, True):
            u, a = _held(film, L, x0, y0, 24, rng, stack)
            err[stack].append((u.x - x0) ** 2 + (u.y - y0) ** 2)
            if stack:  # the one-pulse estimate of the sum (unless a stray chi^2 restarted the stack)
                e = L.locate_one(a.sum(axis=0), [math.sqrt(24) / 300] * 4)
                whole += u.held and (u.x, u.y) == pytest.approx((e.x, e.y), abs=1e-6)
    assert whole >= 14
    assert math.sqrt(np.mean(err[True])) < 0.7 * math.sqrt(np.mean(err[False])), err


def test_a_stroke_is_not_stacked_and_a_slow_one_beats_the_single_pulse_bound(loc):
    # (a stack reported for a moving finger would lag it: 1.0 x the bound when stacks of 4 were)
    film, L = loc
    model = L.model
    rng = np.random.default_rng(13)
    e2, b2 = [], []
    for y in (30.0, 50.0, 70.0):
        xs = np.arange(15.0, 85.0, 2.0)  # a pulse per 2 mm hair at 10 mm/s
        ys = np.full_like(xs, y)
        a = film.split(xs, ys) + rng.normal(0, 1 / 300, (xs.size, 4))
        r = L.locate(a, 1 / 300)
        c = model.crlb(xs, ys, 300.0)
        tr = Tracker(TrackerConfig(min_hits=1), locator=L)
        for k in range(xs.size):
            ups, _ = tr.update(k * 2000, RATE, float(r.x[k]), float(r.y[k]),
                               (float(r.vxx[k]), float(r.vxy[k]), float(r.vyy[k])), a[k], (1 / 300,) * 4)
            if k >= 5:
                e2.append((ups[-1].x - xs[k]) ** 2 + (ups[-1].y - ys[k]) ** 2)
                b2.append(c[k, 0, 0] + c[k, 1, 1])
    assert math.sqrt(np.mean(e2) / np.mean(b2)) < 0.9


def test_stage_stacks_held_presses_from_the_touches_amplitudes(loc):
    from bioai2d.messages import Spike
    from bioai2d_plugins.locator import Locator

    film, _ = loc
    lstage = Locator(Locator.Params(method="bayes"), StageContext(node="locator"))
    tstage = TrackerStage(TrackerStage.Params(stack=True, min_hits=1), StageContext(node="tracker"))
    plain = TrackerStage(TrackerStage.Params(min_hits=1), StageContext(node="tracker"))
    rng = np.random.default_rng(14)
    a = film.split(np.full(20, 6.0), np.full(20, 40.0)) * 4e-3 + rng.normal(0, 4e-3 / 300, (20, 4))
    amps = []
    for k in range(20):
        sp = Spike(index=1000 + 500 * k, rate=RATE, amplitudes=tuple(a[k]), noise=2e-5,
                   channel_noise=(4e-3 / 300,) * 4, pulse_snr=300.0)
        (_, t), = lstage.process("spike", sp)
        assert len(t.amplitudes) == 4 and len(t.channel_noise) == 4
        amps.append(t.amplitudes)
        got = list(tstage.process("touch", t))
        ref = list(plain.process("touch", t))
    e = lstage.kernel.locate_one(np.sum(amps, axis=0), [math.sqrt(20) * 4e-3 / 300] * 4)
    assert (got[-1][1].x, got[-1][1].y) == pytest.approx((e.x, e.y), abs=1e-6) and got[-1][1].held
    assert (ref[-1][1].x, ref[-1][1].y) != pytest.approx((e.x, e.y), abs=1e-3)


_any = st.one_of(st.floats(-1.0, 1.0), st.sampled_from([0.0, np.nan, np.inf, -np.inf, 1e300, 5e-324]))


@settings(max_examples=60, deadline=None)
@given(pulses=st.lists(st.tuples(st.floats(0, 100), st.floats(0, 100), st.lists(_any, min_size=4, max_size=4),
                                 st.lists(_any, min_size=4, max_size=4)), min_size=1, max_size=12))
def test_stacking_never_emits_non_finite_values(loc, pulses):
    film, _ = loc
    L = TouchLocator(model_for_film(film), "bayes")
    tr = Tracker(TrackerConfig(min_hits=1), locator=L)
    out = []
    for k, (x, y, a, s) in enumerate(pulses):
        ups, _ = tr.update(k * 300, RATE, x, y, (4.0, 0.0, 4.0), a, [abs(v) for v in s])
        out += ups
    out += tr.flush(RATE)
    for u in out:
        assert all(math.isfinite(v) for v in (u.x, u.y, u.vx, u.vy, u.sigma, u.speed))


class _MatrixTracker(Tracker):
    """A reference: the tracker's Kalman algebra written as the textbook matrix
    forms in numpy (F, Q, S^-1, K per model). The kernel does the same algebra in
    closed form on floats (for speed); both must tell the same story."""

    def _models(self, dt):
        F = np.eye(4)
        F[0, 2] = F[1, 3] = dt
        Q1 = np.array([[dt ** 4 / 4, 0, dt ** 3 / 2, 0], [0, dt ** 4 / 4, 0, dt ** 3 / 2],
                       [dt ** 3 / 2, 0, dt * dt, 0], [0, dt ** 3 / 2, 0, dt * dt]])
        out = [(F, self.config.accel ** 2 * Q1)]
        if self.config.smooth_accel > 0:
            out.append((F, self.config.smooth_accel ** 2 * Q1))
        return out + [(np.diag([1.0, 1.0, 0.0, 0.0]), np.diag([self.HOLD_Q * dt] * 2 + [1e-6] * 2))]

    @staticmethod
    def _full(P):
        M = np.zeros((4, 4))
        M[np.triu_indices(4)] = P
        return M + np.triu(M, 1).T

    @staticmethod
    def _kf(x, P, z, R):
        S = P[:2, :2] + R
        nu = z - x[:2]
        K = P[:, :2] @ np.linalg.inv(S)
        like = math.exp(-0.5 * float(nu @ np.linalg.solve(S, nu))) / math.sqrt(np.linalg.det(S))
        Pn = P - K @ P[:2, :]
        return x + K @ nu, 0.5 * (Pn + Pn.T), like

    def _gate(self, t, dt, x, y, R):
        F, Q = self._models(dt)[0]
        xc, Pc = F @ np.array(t.cv[0]), F @ self._full(t.cv[1]) @ F.T + Q
        S = Pc[:2, :2] + np.array([[R[0], R[1]], [R[1], R[2]]])
        nu = np.array([x, y]) - xc[:2]
        if t.n == 1 and float(nu @ nu) > self.config.start_jump ** 2:
            return None
        d2 = float(nu @ np.linalg.solve(S, nu))
        return d2 + math.log(np.linalg.det(S)) if d2 < self.config.gate else None

    def _cv(self, t, dt, x, y, R):
        F, Q = self._models(dt)[0]
        xn, Pn, _ = self._kf(F @ np.array(t.cv[0]), F @ self._full(t.cv[1]) @ F.T + Q, np.array([x, y]),
                             np.array([[R[0], R[1]], [R[1], R[2]]]))
        t.cv = (tuple(xn), tuple(Pn[np.triu_indices(4)]))

    def _imm(self, t, dt, x, y, R):
        models = self._models(dt)
        k = len(models)
        Pi = np.full((k, k), (1 - self.STAY) / (k - 1))
        np.fill_diagonal(Pi, self.STAY)
        mu = np.array(t.mu)
        c = Pi.T @ mu
        xs = [np.array(m[0]) for m in t.models]
        Ps = [self._full(m[1]) for m in t.models]
        out, like = [], []
        for j, (F, Q) in enumerate(models):
            w = Pi[:, j] * mu / c[j]
            x0 = sum(w[i] * xs[i] for i in range(k))
            P0 = sum(w[i] * (Ps[i] + np.outer(xs[i] - x0, xs[i] - x0)) for i in range(k))
            xn, Pn, lj = self._kf(F @ x0, F @ P0 @ F.T + Q, np.array([x, y]), np.array([[R[0], R[1]], [R[1], R[2]]]))
            out.append((xn, Pn))
            like.append(lj)
        mu = c * np.array(like)
        mu /= mu.sum()
        X = sum(mu[j] * out[j][0] for j in range(k))
        P = sum(mu[j] * (out[j][1] + np.outer(out[j][0] - X, out[j][0] - X)) for j in range(k))
        t.mu = list(mu)
        t.models = [(tuple(xn), tuple(Pn[np.triu_indices(4)])) for xn, Pn in out]
        t.x, t.P = tuple(X), (P[0, 0], P[0, 1], P[1, 1])


def test_the_closed_form_kalman_algebra_matches_the_matrix_forms(loc):
    """Some 500 touches (two crossing fingers, two parallel ones at SNR 50, held
    presses with and without stacking): the kernel and the matrix-form
    reference give the same updates and swipes, the numbers equal to round-off."""
    film, L = loc
    B = TouchLocator(model_for_film(film), "bayes")
    rng = np.random.default_rng(15)
    held, i0 = [], 0
    for _ in range(6):
        x0, y0 = rng.uniform(5, 95, 2)
        a = film.split(np.full(30, x0), np.full(30, y0)) + rng.normal(0, 1 / 300, (30, 4))
        r = L.locate(a, 1 / 300)
        held += [(i0 + 500 * m, 0, float(r.x[m]), float(r.y[m]), (float(r.vxx[m]), float(r.vxy[m]),
                                                                  float(r.vyy[m])), a[m]) for m in range(30)]
        i0 += 30 * 500 + 4000
    runs = [(_touches(loc, [lambda u: (15 + 70 * u, 20 + 60 * u), lambda u: (15 + 70 * u, 80 - 60 * u)], 80.0,
                      seed=16), None),
            (_touches(loc, [lambda u: (15 + 70 * u, 40.0), lambda u: (85 - 70 * u, 62.0)], 60.0, snr=50.0,
                      seed=17), None),
            (held, None), (held, B)]
    n = 0
    for touches, locator in runs:
        got = []
        for cls in (Tracker, _MatrixTracker):
            tr, out = cls(TrackerConfig(), locator=locator), []
            for i, f, x, y, cov, *rest in touches:
                amps = rest[-1] if locator is not None else None
                ups, sw = tr.update(i, RATE, x, y, cov, amps, (1 / 300,) * 4 if amps is not None else None)
                out += ups + sw
            got.append(out + tr.flush(RATE))
        fast, ref = got
        assert len(fast) == len(ref) and len(fast) > 0.5 * len(touches)
        for a, b in zip(fast, ref):
            assert type(a) is type(b)
            for f, va in vars(a).items():
                vb = getattr(b, f)
                if isinstance(va, float):
                    assert va == pytest.approx(vb, rel=1e-9, abs=1e-9), (f, a, b)
                else:
                    assert va == vb, (f, a, b)
        n += len(touches)
    assert n > 400


def test_the_written_out_three_model_imm_is_the_general_one_to_the_bit():
    """_imm3 (the stock moving/smooth/held IMM, the mixing unrolled) against the
    general loop (_imm_any) on the same tracks: every state and probability equal."""
    import copy

    rng = np.random.default_rng(4)
    fast, ref = Tracker(TrackerConfig()), Tracker(TrackerConfig())
    ref._imm = ref._imm_any  # the general path for every step
    idx = 0
    for k in range(400):
        idx += int(rng.integers(50, 900))
        x, y = 50 + 30 * math.sin(k / 17) + rng.normal(0, 1), 50 + 20 * math.cos(k / 23) + rng.normal(0, 1)
        cov = (rng.uniform(0.5, 9.0), rng.uniform(-0.3, 0.3), rng.uniform(0.5, 9.0))
        a = fast.update(idx, 10000.0, x, y, cov)
        b = ref.update(idx, 10000.0, x, y, cov)
        assert a == b
        for ta, tb in zip(fast.state.tracks, ref.state.tracks):
            assert (ta.x, ta.P, ta.mu, ta.models) == (tb.x, tb.P, tb.mu, tb.models)
    assert fast.flush(10000.0) == ref.flush(10000.0)
    assert fast.state.confirmed > 0
    # two models (no smooth one) take the general path
    two = Tracker(TrackerConfig(smooth_accel=0.0))
    two.update(100, 10000.0, 50.0, 50.0, (1.0, 0.0, 1.0))
    two.update(300, 10000.0, 50.5, 50.2, (1.0, 0.0, 1.0))
    assert len(two.state.tracks[0].mu) == 2 and abs(sum(two.state.tracks[0].mu) - 1) < 1e-12
    assert copy.deepcopy(fast.state) is not None


@settings(max_examples=200, deadline=None)
@given(rate=st.floats(0.0, 400.0, allow_nan=False), hint=st.one_of(st.none(), st.floats(0.0, 5000.0)))
def test_the_rate_speed_scalar_interpolation_is_numpys(rate, hint):
    from bioai2d.locate.speed import RateSpeed
    from bioai2d.sensor.profile import default_profile

    rs = RateSpeed.from_profile(default_profile())
    v, r, k = rs._grid()
    got = rs.branches(rate)
    if rate > 0 and rate < r[k]:
        assert got == (float(np.interp(rate, r[: k + 1], v[: k + 1])), float(np.interp(rate, r[k:][::-1], v[k:][::-1])))
    for xp in (r[: k + 1], r[k:][::-1]):  # at the nodes too
        j = int(len(xp) * min(rate / 400.0, 0.999))
        from bioai2d.locate.speed import _interp

        assert _interp(float(xp[j]), xp.tolist(), v[: len(xp)].tolist()) == float(np.interp(xp[j], xp, v[: len(xp)]))
    rs.speed(rate, hint)


def test_the_stage_messages_are_the_constructors():
    from bioai2d.messages import new_track

    kw = dict(index=12, rate=10000.0, id=3, x=1.5, y=2.5, vx=-0.0, vy=1e-300, speed=3.0, rate_speed=4.0,
              pulse_rate=5.0, n=7, sigma=0.25, ended=True, held=False)
    a, b = new_track(**kw), Track(**kw)
    assert a == b and hash(a) == hash(b) and repr(a) == repr(b) and type(a) is Track
    from dataclasses import FrozenInstanceError

    with pytest.raises(FrozenInstanceError):
        a.x = 2.0  # still frozen


def _two_finger_stroke(pulses: int, lag: float) -> list[tuple[float, int, float, float]]:
    """(t, finger, x, y): two fingers 15 mm apart stroking +y at 60 mm/s, a pulse per 2 mm
    hair each, the second finger's ``lag`` s behind the first's."""
    out = []
    for k in range(pulses):
        for f, (x0, t0) in enumerate(((50.0, 0.0), (65.0, lag))):
            t = t0 + k * 2.0 / 60.0
            out.append((t, f, x0, 30.0 + 60.0 * t))
    return out


def _track_fingers(tr: Tracker, touches, cov, rate: float = 10000.0) -> dict[int, set[int]]:
    """The touches in time order through ``tr``: track id -> the fingers it took."""
    ids: dict[int, set[int]] = {}
    for t, f, x, y in sorted(touches):
        ups, _ = tr.update(int(round(t * rate)), rate, x, y, cov)
        for u in ups:
            ids.setdefault(u.id, set()).add(f)
    return ids


@pytest.mark.parametrize("start_jump, clean", [(8.0, True), (1e9, False)])
def test_two_fingers_starting_together_start_two_tracks_not_one_between_them(start_jump, clean):
    # two fingers 15 mm apart stroke +y at 60 mm/s, their hairs (2 mm) out of step: the
    # first pulse of the second finger comes 20 ms after the first finger's first pulse.
    # A one-touch track has no velocity yet; without start_jump (1e9) its prior takes that
    # pulse, and the track between the fingers swallows both: no clean track comes out
    tr = Tracker(TrackerConfig(start_jump=start_jump))
    ids = _track_fingers(tr, _two_finger_stroke(12, 0.02), (0.25, 0.0, 0.25))
    two_clean = sorted(map(sorted, ids.values())) == [[0], [1]]  # two tracks, one finger each
    assert two_clean == clean, ids


@pytest.mark.parametrize("mix_margin", [3.0, 0.0])
def test_a_touch_between_two_fingers_is_their_two_pulses_at_once_not_a_finger(mix_margin):
    # two fingers 15 mm apart stroke +y at 60 mm/s; once, their hairs fire at the
    # same instant, and the one pulse on the sum of their two splits is located
    # between them (a third of the way across). Taken by the nearer track it drags
    # that track off its finger (on the bench's strokes, `bench pareto --sections
    # strokes`, its next touch then often starts a third track); the rule
    # (mix_margin) leaves it out and counts it
    tr = Tracker(TrackerConfig(mix_margin=mix_margin))
    touches = _two_finger_stroke(14, 0.016)
    t_mix = 5 * 2.0 / 60.0 + 0.004
    touches.append((t_mix, -1, 50.0 + 5.0, 30.0 + 60.0 * t_mix))
    ids = _track_fingers(tr, touches, (0.36, 0.0, 0.36))
    assert sorted(map(sorted, ids.values())) == [[0], [1]]
    if mix_margin:  # left out and counted: no tentative track from it either
        assert tr.state.mixed == 1 and tr.state.started == 2
    else:  # off: outside both gates here, it starts a (tentative) track of its own
        assert tr.state.mixed == 0 and tr.state.started == 3
