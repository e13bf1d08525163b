"""The typed messages that travel on the graph's edges.

Time inside the graph is the sample index: every message carries the index it
derives from and the sample rate, so that a replay gives the same events as the
live run whatever the block size or the replay speed. Seconds (``t``) appear
only when a message becomes an event for the outside world.

Messages are plain frozen dataclasses so that bridges (JSON lines, websocket,
MQTT) stay thin: ``to_event()`` is the one place a message becomes JSON.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np


def _finite(v: float) -> float | None:
    """JSON has no NaN/Inf: a non-finite float becomes null rather than invalid JSON."""
    v = float(v)
    return v if math.isfinite(v) else None


@dataclass(frozen=True, slots=True)
class Message:
    """Base of all edge messages. ``index`` is a sample index at ``rate`` Hz."""

    topic: ClassVar[str] = "message"
    index: int
    rate: float

    @property
    def t(self) -> float:
        """Seconds since the start of the stream."""
        return self.index / self.rate

    def payload(self) -> dict[str, Any]:
        """Message-specific JSON fields (overridden by subclasses)."""
        return {}

    def to_event(self, topic: str | None = None) -> dict[str, Any]:
        """The JSON object published for this message: ``{"topic", "t", ...}``."""
        ev: dict[str, Any] = {"topic": topic or self.topic, "t": self.t}
        ev.update(self.payload())
        return ev


@dataclass(frozen=True, slots=True)
class SampleBlock(Message):
    """A block of samples: ``data`` is (n, channels) float64 volts, ``data[0]`` at ``index``.

    ``gap_before`` counts samples known to be missing just before this block
    (a serial gap); the index already jumps over them.
    """

    topic: ClassVar[str] = "samples"
    data: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))
    gap_before: int = 0

    @property
    def n(self) -> int:
        return int(self.data.shape[0])

    @property
    def end(self) -> int:
        """Index one past the last sample."""
        return self.index + self.n

    def payload(self) -> dict[str, Any]:
        data = np.where(np.isfinite(self.data), self.data, 0.0)
        return {"rate": self.rate, "n": self.n, "data": data.tolist()}


@dataclass(frozen=True, slots=True)
class Spike(Message):
    """One valid pulse: coincident on the four channels, at sample ``index`` (its peak).

    ``amplitudes`` are the four channel amplitudes in volts (channel k = electrode
    E(k+1)); ``snr`` is the sum of amplitudes over the noise of the sum.
    """

    topic: ClassVar[str] = "spike"
    amplitudes: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    snr: float = 0.0
    noise: float = 0.0

    def payload(self) -> dict[str, Any]:
        return {
            "amplitudes": [_finite(a) for a in self.amplitudes],
            "snr": _finite(self.snr),
        }


@dataclass(frozen=True, slots=True)
class Touch(Message):
    """A located touch: position in mm in the pad frame, force in N, sigma in mm.

    ``flags`` names anything that makes the estimate doubtful (clipped onto the
    pad edge, low SNR, ...); an empty tuple means a clean estimate.
    """

    topic: ClassVar[str] = "touch"
    x: float = 0.0
    y: float = 0.0
    force: float = 0.0
    sigma: float = 0.0
    snr: float = 0.0
    flags: tuple[str, ...] = ()

    def payload(self) -> dict[str, Any]:
        return {
            "x": _finite(self.x),
            "y": _finite(self.y),
            "force": _finite(self.force),
            "sigma": _finite(self.sigma),
            "snr": _finite(self.snr),
            "flags": list(self.flags),
        }


@dataclass(frozen=True, slots=True)
class Status(Message):
    """Pipeline health, produced by the runtime (not by stages' ports).

    ``kind`` is e.g. ``started``, ``error``, ``restart``, ``reload``,
    ``reload_failed``, ``demand``; ``detail`` is JSON-ready.
    """

    topic: ClassVar[str] = "status"
    node: str = ""
    kind: str = ""
    detail: dict[str, Any] = field(default_factory=dict)
    wall: float = 0.0

    def payload(self) -> dict[str, Any]:
        return {"node": self.node, "kind": self.kind, "wall": self.wall, **self.detail}


@dataclass(frozen=True, slots=True)
class Classified(Message):
    """A classifier's verdict on one gesture episode (or one window of it).

    ``index`` is the episode's end (when the verdict could be made); ``start``
    its first sample. ``probs`` pairs every label with its probability (they
    sum to 1); ``label`` is the most probable. ``joint`` is the most probable
    of the gesture x emotion labels (e.g. ``"stroke/positive"``) and
    ``joint_prob`` its probability.
    """

    topic: ClassVar[str] = "classified"
    label: str = ""
    probs: tuple[tuple[str, float], ...] = ()
    start: int = 0
    joint: str = ""
    joint_prob: float = 0.0

    def payload(self) -> dict[str, Any]:
        return {
            "label": self.label,
            "probs": {k: _finite(v) for k, v in self.probs},
            "t_start": self.start / self.rate,
            "joint": self.joint,
            "joint_prob": _finite(self.joint_prob),
        }


@dataclass(frozen=True, slots=True)
class Gesture(Classified):
    """Which of the 8 gestures (touch, pat, stroke, slap, push, tickle, press, knock)."""

    topic: ClassVar[str] = "gesture"


@dataclass(frozen=True, slots=True)
class Emotion(Classified):
    """Which coarse emotion (positive, neutral, negative) the touch carries."""

    topic: ClassVar[str] = "emotion"


@dataclass(frozen=True, slots=True)
class Mood(Message):
    """The agent's reading of the owner's mood for one tactile cue, over the emotion topology.

    ``index`` is the cue's (the classifier verdict's) sample, ``start`` the
    episode's first; ``probs`` pairs sub-emotions (``bioai2d.agent.topology``)
    with probabilities summing to 1, most probable first; ``label`` is the top
    one and ``coarse`` its coarse emotion; ``valence``/``arousal`` are the
    expectations over ``probs`` in [-1, 1]. ``backend`` answered (``rules``,
    ``openai``, ...); ``cached``: from the agent's cache, no new request;
    ``fallback``: why the configured backend did not answer ("" if it did).
    ``latency`` is wall-clock seconds from the cue to this answer (metrics only).
    """

    topic: ClassVar[str] = "mood"
    start: int = 0
    label: str = ""
    coarse: str = ""
    probs: tuple[tuple[str, float], ...] = ()
    valence: float = 0.0
    arousal: float = 0.0
    gesture: str = ""
    emotion: str = ""
    backend: str = ""
    rationale: str = ""
    cached: bool = False
    fallback: str = ""
    latency: float = 0.0

    def payload(self) -> dict[str, Any]:
        return {
            "t_start": self.start / self.rate,
            "label": self.label,
            "coarse": self.coarse,
            "probs": {k: _finite(v) for k, v in self.probs},
            "valence": _finite(self.valence),
            "arousal": _finite(self.arousal),
            "gesture": self.gesture,
            "emotion": self.emotion,
            "backend": self.backend,
            "rationale": self.rationale,
            "cached": self.cached,
            "fallback": self.fallback,
            "latency": _finite(self.latency),
        }


@dataclass(frozen=True, slots=True)
class Action(Message):
    """The robot dog's response to one cue: an id of the action vocabulary and its components.

    ``id`` is ``motion.intensity.sound.approach`` (``bioai2d.agent.vocabulary``,
    documented in docs/agent.md); ``utterance`` what the dog "says" (for a
    speaker or a dashboard); ``mood`` the Mood label it answers.
    """

    topic: ClassVar[str] = "action"
    start: int = 0
    id: str = ""
    motion: str = ""
    intensity: str = ""
    sound: str = ""
    approach: str = ""
    utterance: str = ""
    mood: str = ""
    backend: str = ""

    def payload(self) -> dict[str, Any]:
        return {
            "t_start": self.start / self.rate,
            "id": self.id,
            "motion": self.motion,
            "intensity": self.intensity,
            "sound": self.sound,
            "approach": self.approach,
            "utterance": self.utterance,
            "mood": self.mood,
            "backend": self.backend,
        }


def encode_event(msg: Message, topic: str | None = None) -> str:
    """The one JSON encoding of an event (websocket frames and JSON lines alike)."""
    return json.dumps(msg.to_event(topic), separators=(",", ":"), allow_nan=False)


@dataclass(frozen=True, slots=True)
class Gap(Message):
    """Samples known to be missing from a stream: ``missing`` samples from index ``at``.

    ``index`` is where the stream resumes (``at + missing``; the block starting
    there has ``gap_before == missing``): a gap is known only once the next
    sample arrives. ``reason``: ``seq`` (sequence numbers skipped: corrupt or
    lost frames), ``reconnect`` (the device was away), ``reset`` (the device's
    counter jumped), ``overrun`` (the graph fell too far behind the device).
    ``exact`` is False when the count was estimated from the wall clock.
    """

    topic: ClassVar[str] = "gap"
    missing: int = 0
    at: int = 0
    reason: str = ""
    exact: bool = True

    def payload(self) -> dict[str, Any]:
        return {
            "at": self.at / self.rate,
            "missing": self.missing,
            "duration": self.missing / self.rate,
            "reason": self.reason,
            "exact": self.exact,
        }
