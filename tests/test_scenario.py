"""Scenario files: located validation errors, the emotion-experiment protocol, the shipped examples."""

from __future__ import annotations

import textwrap
from collections import Counter
from pathlib import Path

import pytest

from bioai2d.errors import ConfigError
from bioai2d.sensor.gestures import EMOTIONS, GESTURES
from bioai2d.sensor.scenario import load_scenario, timeline, total_duration

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path, text) -> Path:
    p = tmp_path / "s.yaml"
    p.write_text(textwrap.dedent(text))
    return p


@pytest.mark.parametrize("step, words", [
    ("{gesture: strok, duration: 5}", "session.1.gesture"),
    ("{gesture: stroke, emotion: angry}", "session.1.emotion"),
    ("{gesture: stroke, duration: -1}", "session.1.duration"),
    ("{gesture: stroke, participant: P07}", "session.1.participant: no participant 'P07'"),
    ("{gesture: press, fingers: 2}", "session.1.fingers"),
    ("{gesture: stroke, region: [50, 50, 120, 90]}", "session.1.region: [50.0, 50.0, 120.0, 90.0] mm is not on the"),
    ("{wait: 3}", "session.1: a step needs one of gesture, rest, protocol"),
    ("{rest: 1, gesture: touch}", "session.1.rest: Extra inputs"),
])
def test_mistakes_are_located(tmp_path, step, words):
    path = write(tmp_path, f"""\
        version: 1
        participants: {{count: 3}}
        session:
          - rest: 1.0
          - {step}
        """)
    with pytest.raises(ConfigError) as info:
        load_scenario(path, pad=(100.0, 100.0))
    msgs = [str(p) for p in info.value.problems]
    assert msgs[0].startswith(f"{path}:5: ") and words in msgs[0], msgs


def test_the_emotion_experiment_protocol(tmp_path):
    """Supp. Fig. 24b: per participant nine trials (three per emotion), each three different
    gestures of 20 s then a 30 s rest; each emotion's nine slots hold all eight gestures."""
    sc = load_scenario(write(tmp_path, """\
        seed: 11
        participants: {count: 13}
        session:
          - protocol: emotion_experiment
            gap: 2
            rest: 30
        """))
    spans, people = timeline(sc)
    assert len(people) == 13
    gestures = [s for s in spans if s.gesture]
    assert len(gestures) == 13 * 9 * 3
    assert all(s.t_end - s.t_start == 20.0 for s in gestures)
    for p in people:
        mine = [s for s in gestures if s.participant == p.id]
        trials = {}
        for s in mine:
            trials.setdefault(s.trial, []).append(s)
        assert len(trials) == 9
        assert Counter(ts[0].emotion for ts in trials.values()) == {e: 3 for e in EMOTIONS}
        for ts in trials.values():
            assert len({s.gesture for s in ts}) == 3 and len({s.emotion for s in ts}) == 1
        for e in EMOTIONS:
            assert {s.gesture for s in mine if s.emotion == e} == set(GESTURES)
    rests = [s for s in spans if s.gesture is None and s.t_end - s.t_start == 30.0]
    assert len(rests) == 13 * 9
    assert total_duration(sc) == pytest.approx(13 * 9 * (3 * 20 + 2 * 2 + 30))
    # participants' trial orders differ
    orders = {tuple(s.emotion for s in gestures if s.participant == p.id) for p in people}
    assert len(orders) > 1


def test_video_and_questionnaire_can_be_kept(tmp_path):
    sc = load_scenario(write(tmp_path, """\
        participants: {count: 1}
        session:
          - protocol: emotion_experiment
            video: 120
            questionnaire: 30
        """))
    assert total_duration(sc) == pytest.approx(9 * (150 + 3 * 20 + 2 * 2 + 30))


def test_steps_and_explicit_participants(tmp_path):
    sc = load_scenario(write(tmp_path, """\
        seed: 2
        participants:
          count: 2
          people:
            - {id: alice, speed: 0.8}
        session:
          - {gesture: stroke, emotion: positive, duration: 4, participant: alice, fingers: 2}
          - rest: 1.5
          - {gesture: knock, participant: 2}
        """))
    spans, people = timeline(sc)
    assert [p.id for p in people] == ["P01", "P02", "alice"]
    assert [(s.t_start, s.t_end, s.gesture, s.participant, s.fingers) for s in spans] == [
        (0.0, 4.0, "stroke", "alice", 2), (4.0, 5.5, None, None, None), (5.5, 25.5, "knock", "P02", None)]


def test_shipped_scenarios_load():
    for name in ("demo", "emotion_protocol"):
        sc = load_scenario(ROOT / "scenarios" / f"{name}.yaml", pad=(100.0, 100.0))
        assert total_duration(sc) > 10
