"""An enrolment protocol: a small YAML file, validated with FILE:LINE problems.

::

    version: 1
    name: seed
    seed: 2024              # the trial order is drawn from (seed, participant id)
    trials_per_emotion: 3   # trials (videos) per emotion
    gestures_per_trial: 3   # distinct gestures in a trial
    gesture_duration: 20    # s
    countdown: 3            # "3, 2, 1, go" before each gesture (s)
    rest: 30                # s after each trial
    video: 120              # s: the emotion-evoking video's length; 0 = no video step
    videos: {positive: [...], neutral: [...], negative: [...]}   # what to play (names or files)
    sam: after_video        # SAM valence and arousal 1-9: after_video, after_trial or none

The trials are the simulator's own emotion experiment
(:func:`bioai2d.sensor.scenario.protocol_trials`): per emotion ``trials_per_emotion``
trials whose gesture slots cover every gesture before any repeats, in random order.
A participant's order follows from (``seed``, their id), so the same participant
gets the same session from the same file.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from ..errors import ConfigError, Problem
from ..sensor.gestures import EMOTIONS, GESTURES
from ..sensor.scenario import EmotionName, protocol_trials

#: The packaged protocols (package data): ``--protocol seed`` is ``protocols/seed.yaml``.
PROTOCOLS_DIR = Path(__file__).resolve().parent.parent / "protocols"
DEFAULT_PROTOCOL = "seed"


class Protocol(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    version: Literal[1] = 1
    name: str = ""
    seed: int = Field(0, ge=0, description="the trial order is drawn from (seed, participant id)")
    trials_per_emotion: int = Field(3, ge=1, le=20)
    gestures_per_trial: int = Field(3, ge=1, le=len(GESTURES))
    gesture_duration: float = Field(20.0, gt=0, le=600, allow_inf_nan=False)
    countdown: int = Field(3, ge=0, le=10, description="seconds counted down before each gesture")
    rest: float = Field(30.0, ge=0, le=3600, allow_inf_nan=False)
    video: float = Field(120.0, ge=0, le=3600, allow_inf_nan=False)
    videos: dict[EmotionName, list[str]] | None = Field(
        None, description="per emotion, what to play (at least trials_per_emotion each); "
                          "default 'video 1'... numbered as the seed's (positive first)")
    sam: Literal["after_video", "after_trial", "none"] = "after_video"

    def video_name(self, emotion: str, k: int) -> str:
        """The k-th (0-based) video of ``emotion``."""
        if self.videos is not None:
            return self.videos[emotion][k]  # type: ignore[index]
        return f"video {EMOTIONS.index(emotion) * self.trials_per_emotion + k + 1}"


@dataclass(frozen=True)
class TrialPlan:
    """One trial: its 1-based number in the participant's order, emotion, video, gestures."""

    number: int
    emotion: str
    video: str
    gestures: tuple[str, ...]

    def to_json(self) -> dict[str, Any]:
        return {"number": self.number, "emotion": self.emotion, "video": self.video, "gestures": list(self.gestures)}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "TrialPlan":
        return cls(int(d["number"]), str(d["emotion"]), str(d["video"]), tuple(d["gestures"]))


def plan(protocol: Protocol, participant: str) -> list[TrialPlan]:
    """The participant's trials in order (a pure function of the protocol and the id)."""
    # crc32, not hash(): the order must be the same in every process (hash() is salted)
    rng = np.random.default_rng([protocol.seed, zlib.crc32(participant.encode("utf-8"))])
    trials = protocol_trials(protocol.trials_per_emotion, protocol.gestures_per_trial, rng)
    return [TrialPlan(n, emotion, protocol.video_name(emotion, k), tuple(gestures))
            for n, (emotion, k, gestures) in enumerate(trials, 1)]


def protocol_from_data(data: Any, *, file: str, lines: Any) -> Protocol:
    from ..config import pyd_problems

    if not isinstance(data, dict):
        raise ConfigError(Problem(file, 1, "a protocol must be a mapping (version, trials_per_emotion, ...)"))
    try:
        p = Protocol.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(pyd_problems(exc, (), file, lines, {})) from None
    problems = []
    if p.videos is not None:
        for emotion in EMOTIONS:
            names = p.videos.get(emotion)  # type: ignore[call-overload]
            if names is None:
                problems.append(Problem(file, lines.line(("videos",)), f"videos: no list for {emotion}"))
            elif len(names) < p.trials_per_emotion:
                problems.append(Problem(file, lines.line(("videos", emotion)),
                                        f"videos.{emotion}: {len(names)} video(s) for "
                                        f"trials_per_emotion: {p.trials_per_emotion}"))
    if problems:
        raise ConfigError(problems)
    return p


def load_protocol(path: str | Path) -> tuple[Protocol, str]:
    """A protocol file, or a packaged one by name (``seed``); and the file it came from."""
    from ..config import read_yaml_file

    path = Path(path)
    packaged = PROTOCOLS_DIR / f"{path.name}.yaml"
    if not path.is_file() and path.suffix == "" and packaged.is_file():
        path = packaged
    data, lines = read_yaml_file(path, "protocol")
    return protocol_from_data(data, file=str(path), lines=lines), str(path)
