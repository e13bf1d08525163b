"""Gesture generators: the table's force and timing ranges per emotion, emotion ordering,
participants that differ, two-finger strokes, and docs/gestures.md agreeing with the code."""

from __future__ import annotations

import math
import re
from pathlib import Path

import numpy as np
import pytest

from bioai2d.sensor.gestures import (
    EMOTIONS, GESTURES, RANGES, TABLE, Participant, generate, make_participants,
)

ROOT = Path(__file__).resolve().parents[1]
PAD = (100.0, 100.0)


def perform(g, e, p=Participant(), seconds=20.0, seed=0, **kw):
    return generate(g, e, p, 0.0, seconds, np.random.default_rng(seed), **kw)


def action_episodes(tr, a):
    return [ep for ep in tr.episodes if a["t_on"] - 0.02 <= ep.t0 <= a["t_off"] + 0.02]


def measured(tr):
    """What each action *did*, read off its trajectories (not its drawn numbers)."""
    out = []
    for a in tr.actions:
        eps = action_episodes(tr, a)
        if not eps:
            continue
        m = {"force": sum(ep.f.max() for ep in eps), "contact": float(np.median([ep.t_end - ep.t0 for ep in eps]))}
        if tr.gesture == "stroke":
            ep = eps[0]
            v = np.hypot(np.diff(ep.x), np.diff(ep.y)) / ep.dt
            m["speed"] = float(np.percentile(v, 75))  # the plateau
        out.append(m)
    return out


@pytest.mark.parametrize("gesture", GESTURES)
def test_each_emotion_stays_in_the_table_and_orders_force_and_tempo(gesture):
    stats = {}
    for e in EMOTIONS:
        tr = perform(gesture, e, seconds=40.0)
        assert tr.actions and tr.episodes
        for a in tr.actions:
            for q, (lo, hi) in RANGES[gesture].items():
                if q in a and q != "duration" or (q == "duration" and gesture != "tickle" and q in a):
                    assert lo - 1e-9 <= a[q] <= hi + 1e-9, (gesture, e, q, a[q])
            assert a["t_off"] <= 40.0
        # a neutral participant's values lie in the emotion's band (their median does)
        for q, (lo, hi) in TABLE[gesture][e].items():
            vals = [a[q] for a in tr.actions if q in a]
            if vals and q not in ("rise", "pause"):
                assert lo * 0.9 <= np.median(vals) <= hi * 1.1, (gesture, e, q, np.median(vals))
        stats[e] = {q: np.mean([a[q] for a in tr.actions if q in a]) for q in ("force", "speed", "rate", "contact", "duration")
                    if any(q in a for a in tr.actions)}
        # the trajectories do what the actions say: the peak force on the pad, its contact time
        if gesture != "tickle":  # (a tickle is one action of many flicks)
            for a, m in zip(tr.actions, measured(tr)):
                assert m["force"] == pytest.approx(a["force"], rel=0.2)
    P, N, G = (stats[e] for e in EMOTIONS)
    assert P["force"] < N["force"] < G["force"]  # positive gentler, negative harder
    for q in ("speed", "rate"):
        if q in P:
            assert P[q] < N[q] < G[q]  # ... and slower / faster
    for q in ("contact", "duration"):
        if q in P and gesture not in ("tickle",):
            assert P[q] > G[q]


def test_strokes_move_at_their_speed_and_taps_last_their_contact():
    for e in EMOTIONS:
        tr = perform("stroke", e)
        for a, m in zip(tr.actions, measured(tr)):
            assert m["speed"] == pytest.approx(a["speed"], rel=0.1)
    tr = perform("knock", "negative")
    for a, m in zip(tr.actions, measured(tr)):
        assert 0.01 - 1e-6 <= m["contact"] <= 0.03 + 1e-6
    tr = perform("pat", "neutral")
    spot = np.array([[a["x"], a["y"]] for a in tr.actions])
    assert np.all(np.ptp(spot, axis=0) <= 10.0 + 1e-9)  # all within +-5 mm of one spot
    assert all(3 <= len(action_episodes(tr, a)) <= 4 for a in tr.actions)  # fingers


def test_tickle_is_small_fast_moves_of_one_to_three_fingertips():
    for k in (1, 2, 3):
        tr = perform("tickle", "neutral", fingers=k)
        assert {ep.contact for ep in tr.episodes} == set(range(k))
        xy = np.concatenate([np.column_stack([ep.x, ep.y]) for ep in tr.episodes])
        assert np.ptp(xy, axis=0).max() <= 2 * (10 + 8) + 1  # within ~20 mm (+ a flick)
        per = [sorted(ep.t0 for ep in tr.episodes if ep.contact == c) for c in range(k)]
        f = np.mean([1 / np.median(np.diff(t)) for t in per])
        assert 5.0 <= f <= 10.0


def test_slap_is_one_wide_near_simultaneous_impact():
    tr = perform("slap", "negative")
    for a in tr.actions:
        eps = action_episodes(tr, a)
        assert len(eps) >= 3
        land = [ep.t0 for ep in eps]
        assert max(land) - min(land) <= 0.006
        xy = np.array([[ep.x[0], ep.y[0]] for ep in eps])
        assert np.ptp(xy, axis=0).max() > 30  # wide


def test_two_finger_strokes_are_parallel_and_a_finger_spacing_apart():
    p = Participant(finger_spacing=22.0)
    tr = perform("stroke", "neutral", p, fingers=2)
    for a in tr.actions:
        eps = action_episodes(tr, a)
        assert sorted(ep.contact for ep in eps) == [0, 1]
        d = [np.array([ep.x[-1] - ep.x[0], ep.y[-1] - ep.y[0]]) for ep in eps]
        cos = d[0] @ d[1] / np.linalg.norm(d[0]) / np.linalg.norm(d[1])
        assert cos > 0.999  # parallel, same way
        mid = [np.array([ep.x[ep.x.size // 2], ep.y[ep.y.size // 2]]) for ep in eps]
        u = d[0] / np.linalg.norm(d[0])
        sep = mid[1] - mid[0]
        assert abs(sep @ np.array([-u[1], u[0]])) == pytest.approx(22.0, abs=0.5)


def test_participants_differ_and_are_reproducible():
    ps = make_participants(13, seed=3)
    assert [p.id for p in ps] == [f"P{k:02d}" for k in range(1, 14)]
    assert make_participants(13, seed=3) == ps and make_participants(13, seed=4) != ps
    assert len({round(p.speed, 6) for p in ps}) == 13
    assert 0.05 < np.std(np.log([p.speed for p in ps])) < 0.4
    slow, fast = Participant(id="s", speed=0.7), Participant(id="f", speed=1.4)
    vs = [np.mean([a["speed"] for a in perform("stroke", "neutral", p, seconds=60, seed=9).actions]) for p in (slow, fast)]
    assert vs[1] / vs[0] == pytest.approx(2.0, rel=0.25)
    light, hard = Participant(id="l", force=0.7), Participant(id="h", force=1.3)
    fs = [np.mean([a["force"] for a in perform("press", "neutral", p, seconds=60, seed=9).actions]) for p in (light, hard)]
    assert fs[1] / fs[0] == pytest.approx(1.3 / 0.7, rel=0.25)


def test_everything_stays_on_the_pad_and_in_the_region():
    region = (30.0, 30.0, 70.0, 70.0)
    for g in GESTURES:
        tr = perform(g, "negative", seed=2, region=region)
        for ep in tr.episodes:
            assert np.all((ep.x >= 0) & (ep.x <= PAD[0]) & (ep.y >= 0) & (ep.y <= PAD[1]))
            assert np.all(ep.f > 0)
            if g not in ("slap", "push", "pat", "knock", "tickle"):  # hands wider than a point may overhang
                assert np.all((ep.x >= 29) & (ep.x <= 71) & (ep.y >= 29) & (ep.y <= 71)), g


def test_the_docs_table_is_the_code_table():
    text = (ROOT / "docs" / "gestures.md").read_text()
    block = text.split("<!-- gesture-table -->", 1)[1].strip().splitlines()
    head = [c.strip().split(" ")[0] for c in block[0].strip("|").split("|")]
    assert head[:2] == ["gesture", "emotion"]
    seen = 0
    for row in block[2:]:
        if not row.startswith("|"):
            break
        cells = [c.strip() for c in row.strip().strip("|").split("|")]
        g, e = cells[0], cells[1]
        doc = {}
        for q, c in zip(head[2:], cells[2:]):
            if c != "—":
                lo, hi = (float(v) for v in re.split("–", c))
                doc[q] = (lo, hi)
        assert doc == {q: tuple(map(float, v)) for q, v in TABLE[g][e].items()}, (g, e)
        seen += 1
    assert seen == len(GESTURES) * len(EMOTIONS)
    assert math.isclose(RANGES["stroke"]["speed"][1], 300.0)
