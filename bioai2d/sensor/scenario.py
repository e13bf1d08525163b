"""Scenario files: a scripted session for the simulator (YAML, validated with FILE:LINE).

::

    version: 1
    name: demo
    seed: 7                     # every random choice follows from it
    profile: null               # a sensor profile (relative to this file); default: the packaged one
    region: [10, 10, 90, 90]    # where hands may be (mm), unless a step says otherwise
    artefacts:                  # bioai2d.sensor.artefacts.Artefacts; omitted = the defaults
      noise: {snr_db: 30}
      hum: {amplitude: 5.0e-5, harmonics: {3: 0.3, 5: 0.1}}
    participants:
      count: 13                 # P01 .. P13, factors drawn from `seed` and `spread`
      spread: {speed: 0.2, force: 0.2, rhythm: 0.12}
      people:                   # optional: fix some of them (by id)
        - {id: P01, speed: 0.8, force: 1.3}
    session:                    # steps, in order
      - rest: 1.0
      - {gesture: stroke, emotion: positive, duration: 20, participant: P01, fingers: 2}
      - protocol: emotion_experiment     # Supp. Fig. 24b, for every participant
        gesture_duration: 20
        rest: 30

The emotion-experiment protocol (Supp. Fig. 24b): per participant, nine
trials (one per emotion-evoking video: three positive, three neutral, three
negative, in random order); in each trial, after the video (``video`` s, 120
in the seed, and the SAM questionnaire, ``questionnaire`` s) the participant
performs three different gestures of ``gesture_duration`` s each (``gap`` s
apart), then rests ``rest`` s. Each emotion's nine gesture slots hold all
eight gestures once plus one more. The video and questionnaire leave the pad
idle, so they are left out unless asked for (``video: 120``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError, Problem
from .artefacts import Artefacts
from .gestures import EMOTIONS, GESTURES, Participant, make_participants

GestureName = Literal["touch", "pat", "stroke", "slap", "push", "tickle", "press", "knock"]
EmotionName = Literal["positive", "neutral", "negative"]
Region = tuple[float, float, float, float]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class PersonSpec(_Strict):
    id: str = Field(min_length=1, pattern=r"^[^,\n]+$")
    speed: float = Field(1.0, gt=0, le=10, allow_inf_nan=False)
    force: float = Field(1.0, gt=0, le=10, allow_inf_nan=False)
    rhythm: float = Field(1.0, gt=0, le=10, allow_inf_nan=False)
    irregularity: float = Field(1.0, ge=0, le=10, allow_inf_nan=False)
    tickle_fingers: int = Field(2, ge=1, le=3)
    finger_spacing: float = Field(20.0, ge=5, le=60, allow_inf_nan=False)


class ParticipantsSpec(_Strict):
    count: int = Field(1, ge=1, le=1000)
    seed: int | None = Field(None, ge=0, description="default: the scenario's seed")
    spread: dict[Literal["speed", "force", "rhythm", "irregularity"], float] = Field(default_factory=dict)
    people: list[PersonSpec] = Field(default_factory=list)


class GestureStep(_Strict):
    gesture: GestureName
    emotion: EmotionName = "neutral"
    duration: float = Field(20.0, gt=0, le=36000, allow_inf_nan=False)
    participant: str | int | None = Field(None, description="id, or 1-based number; default: the first")
    fingers: int | None = Field(None, ge=1, le=3)
    region: Region | None = None


class RestStep(_Strict):
    rest: float = Field(gt=0, le=36000, allow_inf_nan=False)


class ProtocolStep(_Strict):
    protocol: Literal["emotion_experiment"]
    participants: Literal["all"] | list[str | int] = "all"
    trials_per_emotion: int = Field(3, ge=1, le=20)
    gestures_per_trial: int = Field(3, ge=1, le=8)
    gesture_duration: float = Field(20.0, gt=0, le=3600, allow_inf_nan=False)
    gap: float = Field(2.0, ge=0, le=600, allow_inf_nan=False)
    rest: float = Field(30.0, ge=0, le=3600, allow_inf_nan=False)
    video: float = Field(0.0, ge=0, le=3600, allow_inf_nan=False)
    questionnaire: float = Field(0.0, ge=0, le=3600, allow_inf_nan=False)
    region: Region | None = None


Step = GestureStep | RestStep | ProtocolStep
_STEP_KINDS = {"protocol": ProtocolStep, "gesture": GestureStep, "rest": RestStep}


class Scenario(_Strict):
    version: Literal[1] = 1
    name: str = ""
    seed: int = Field(0, ge=0)
    profile: str | None = Field(None, description="sensor profile file, relative to the scenario")
    region: Region | None = None
    artefacts: Artefacts = Field(default_factory=Artefacts)
    participants: ParticipantsSpec = Field(default_factory=ParticipantsSpec)
    session: list[Step] = Field(min_length=1)

    def people(self) -> list[Participant]:
        ps = self.participants
        out = make_participants(ps.count, self.seed if ps.seed is None else ps.seed, dict(ps.spread))
        by_id = {p.id: k for k, p in enumerate(out)}
        for spec in ps.people:
            p = Participant(id=spec.id, speed=spec.speed, force=spec.force, rhythm=spec.rhythm,
                            irregularity=spec.irregularity, tickle_fingers=spec.tickle_fingers,
                            finger_spacing=spec.finger_spacing)
            if spec.id in by_id:
                out[by_id[spec.id]] = p
            else:
                by_id[spec.id] = len(out)
                out.append(p)
        return out


@dataclass(frozen=True)
class Span:
    """One stretch of the session: a gesture (with its label) or the pad left alone."""

    t_start: float
    t_end: float
    gesture: str | None = None
    emotion: str | None = None
    participant: str | None = None
    fingers: int | None = None
    region: Region | None = None
    trial: int | None = None


# --------------------------------------------------------------------- checks


def _check(sc: Scenario, pad: tuple[float, float] | None) -> list[tuple[tuple[Any, ...], str]]:
    out: list[tuple[tuple[Any, ...], str]] = []
    people = sc.people()
    ids = {p.id for p in people}
    n = len(people)

    def ref_ok(ref) -> bool:
        return (isinstance(ref, int) and 1 <= ref <= n) or (isinstance(ref, str) and ref in ids)

    ids_seen: set[str] = set()
    for k, spec in enumerate(sc.participants.people):
        if spec.id in ids_seen:
            out.append((("participants", "people", k, "id"), f"duplicate participant {spec.id!r}"))
        ids_seen.add(spec.id)

    def region_ok(loc, r) -> None:
        if r is None:
            return
        x0, y0, x1, y1 = r
        if not (x0 < x1 and y0 < y1):
            out.append((loc, f"{list(r)}: need x0 < x1 and y0 < y1"))
        elif pad is not None and not (0 <= x0 and 0 <= y0 and x1 <= pad[0] and y1 <= pad[1]):
            out.append((loc, f"{list(r)} mm is not on the {pad[0]:g} x {pad[1]:g} mm pad"))
        elif min(x1 - x0, y1 - y0) < 10:
            out.append((loc, f"{list(r)}: a region needs at least 10 mm each way"))

    region_ok(("region",), sc.region)
    for i, step in enumerate(sc.session):
        if isinstance(step, GestureStep):
            if step.participant is not None and not ref_ok(step.participant):
                out.append((("session", i, "participant"),
                            f"no participant {step.participant!r} (there are {n}: {', '.join(sorted(ids)[:5])}...)"))
            if step.fingers is not None and step.gesture not in ("stroke", "tickle") and step.fingers != 1:
                out.append((("session", i, "fingers"), f"only stroke (1-2) and tickle (1-3) take fingers"))
            if step.fingers == 3 and step.gesture == "stroke":
                out.append((("session", i, "fingers"), "a stroke is made with 1 or 2 fingers"))
            region_ok(("session", i, "region"), step.region)
        elif isinstance(step, ProtocolStep):
            if step.participants != "all":
                for j, ref in enumerate(step.participants):
                    if not ref_ok(ref):
                        out.append((("session", i, "participants", j), f"no participant {ref!r}"))
            region_ok(("session", i, "region"), step.region)
    return out


def scenario_from_data(data: Any, *, file: str, lines: Any, pad: tuple[float, float] | None = None) -> Scenario:
    """Validate a loaded mapping; ConfigError with FILE:LINE per problem."""
    from ..config import pyd_problems

    if not isinstance(data, dict):
        raise ConfigError(Problem(file, 1, "a scenario must be a mapping with a 'session' list"))
    problems: list[Problem] = []
    steps = data.get("session")
    if isinstance(steps, list):
        # Dispatch each step on its key, so that a mistake is reported against
        # the step it is in, not once per kind of step pydantic tried.
        typed = []
        for i, raw in enumerate(steps):
            # (a protocol step has a `rest` of its own: the protocol key decides)
            kind = next((k for k in _STEP_KINDS if isinstance(raw, dict) and k in raw), None)
            if kind is None:
                problems.append(Problem(file, lines.line(("session", i)),
                                        f"session.{i}: a step needs one of gesture, rest, protocol"))
                continue
            try:
                typed.append(_STEP_KINDS[kind].model_validate(raw))
            except ValidationError as exc:
                # named from the document's root, like every other problem here
                problems.extend(Problem(q.file, q.line, f"session.{i}.{q.message}")
                                for q in pyd_problems(exc, ("session", i), file, lines, {}))
        if problems:
            raise ConfigError(problems)
        data = {**data, "session": typed}
    try:
        sc = Scenario.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(pyd_problems(exc, (), file, lines, {})) from None
    problems = [Problem(file, lines.line(loc), f"{'.'.join(map(str, loc))}: {msg}") for loc, msg in _check(sc, pad)]
    if problems:
        raise ConfigError(problems)
    return sc


def load_scenario(path: str | Path, pad: tuple[float, float] | None = None) -> Scenario:
    """Read and validate a scenario file (``pad``: check regions against this pad size)."""
    from ..config import read_yaml_file

    path = Path(path)
    data, lines = read_yaml_file(path, "scenario")
    return scenario_from_data(data, file=str(path), lines=lines, pad=pad)


def check_against(sc: Scenario, pad: tuple[float, float], file: str = "") -> None:
    """Re-check a scenario's regions against the pad it will run on (another profile)."""
    bad = [(loc, msg) for loc, msg in _check(sc, pad) if loc[-1] == "region"]
    if bad:
        raise ConfigError([Problem(file, 0, f"{'.'.join(map(str, loc))}: {msg}") for loc, msg in bad])


# ------------------------------------------------------------------ timeline


def timeline(sc: Scenario) -> tuple[list[Span], list[Participant]]:
    """The session as spans (gestures and idle stretches), and the participants."""
    people = sc.people()
    by_id = {p.id: p for p in people}

    def who(ref) -> Participant:
        if ref is None:
            return people[0]
        return people[ref - 1] if isinstance(ref, int) else by_id[ref]

    spans: list[Span] = []
    t = 0.0
    for i, step in enumerate(sc.session):
        if isinstance(step, RestStep):
            spans.append(Span(t, t + step.rest))
            t += step.rest
        elif isinstance(step, GestureStep):
            spans.append(Span(t, t + step.duration, step.gesture, step.emotion, who(step.participant).id,
                              step.fingers, step.region or sc.region))
            t += step.duration
        else:
            refs = people if step.participants == "all" else [who(r) for r in step.participants]
            for pk, person in enumerate(refs):
                rng = np.random.default_rng([sc.seed, 0x9807, i, people.index(person)])
                trials = protocol_trials(step.trials_per_emotion, step.gestures_per_trial, rng)
                for trial, (emotion, _, gestures) in enumerate(trials):
                    idle = step.video + step.questionnaire
                    if idle > 0:
                        spans.append(Span(t, t + idle, trial=trial))
                        t += idle
                    for j, g in enumerate(gestures):
                        spans.append(Span(t, t + step.gesture_duration, g, emotion, person.id, None,
                                          step.region or sc.region, trial))
                        t += step.gesture_duration
                        if j + 1 < len(gestures) and step.gap > 0:
                            spans.append(Span(t, t + step.gap, trial=trial))
                            t += step.gap
                    if step.rest > 0:
                        spans.append(Span(t, t + step.rest, trial=trial))
                        t += step.rest
    return spans, people


def protocol_trials(trials_per_emotion: int, gestures_per_trial: int,
                    rng: np.random.Generator) -> list[tuple[str, int, list[str]]]:
    """The emotion experiment's trials in video order: (emotion, which of that emotion's videos
    (0-based), its distinct gestures), each emotion's slots covering every gesture before any
    repeats. ``bioai2d collect`` draws a real participant's session from the same function."""
    k = gestures_per_trial
    trials: list[tuple[str, int, list[str]]] = []
    for emotion in EMOTIONS:
        slots = trials_per_emotion * k
        for _ in range(200):
            pool: list[str] = []
            while len(pool) < slots:
                pool.extend(rng.permutation(GESTURES).tolist())
            pool = pool[:slots]
            chunks = [pool[j * k:(j + 1) * k] for j in range(trials_per_emotion)]
            if all(len(set(c)) == len(c) for c in chunks):
                break
        trials.extend((emotion, v, c) for v, c in enumerate(chunks))
    order = rng.permutation(len(trials))
    return [trials[j] for j in order]


def total_duration(sc: Scenario) -> float:
    spans, _ = timeline(sc)
    return spans[-1].t_end if spans else 0.0
