"""The agent's structured reply, validated: sub-emotions with probabilities, an action, words, a reason.

Every backend's answer (the rules kernel's and an LLM's JSON alike) becomes an
:class:`AgentReply` through :func:`validate_reply`, so the stage publishes only
replies that hold these invariants:

* every sub-emotion is in the topology (names normalised: ``"Stressed "`` ->
  ``stressed``), at most once, with a finite probability in [0, 1];
* the probabilities sum to 1 within ``tolerance`` (default 0.02): a model's
  rounding (0.45 + 0.25 + 0.15 + 0.10 + 0.04) is renormalised, a larger drift
  (an answer in percent, or a forgotten option) is rejected, since guessing
  what it meant would publish a distribution the model never gave;
* the action is in the vocabulary (known components, feasible together);
* the utterance is short (longer text is cut at a word boundary: it is spoken
  by a robot dog, not read) and the rationale bounded.

Unknown top-level keys in an LLM's JSON are ignored rather than rejected:
servers without JSON-schema support often add an "interpretation" field, and
it costs nothing to drop.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from ..errors import StageError
from . import topology, vocabulary

UTTERANCE_MAX = 160
RATIONALE_MAX = 600
DEFAULT_TOLERANCE = 0.02


class ReplyError(StageError):
    """A backend's reply that cannot be used (not JSON, wrong shape, invalid values)."""


class SubEmotionP(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
    name: str
    p: float

    @field_validator("name")
    @classmethod
    def _known(cls, v: str) -> str:
        n = topology.normalise_name(v)
        if n not in topology.INDEX:
            raise ValueError(f"unknown sub-emotion {v!r}")
        return n

    @field_validator("p")
    @classmethod
    def _prob(cls, v: float) -> float:
        if not math.isfinite(v) or v < 0 or v > 1:
            raise ValueError(f"probability {v!r} is not in [0, 1]")
        return float(v)


class ActionChoice(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)
    motion: str
    intensity: str
    sound: str
    approach: str

    @model_validator(mode="after")
    def _in_vocabulary(self) -> "ActionChoice":
        try:
            vocabulary.make(self.motion, self.intensity, self.sound, self.approach)
        except vocabulary.ActionError as exc:
            raise ValueError(str(exc)) from None
        return self

    def spec(self) -> vocabulary.ActionSpec:
        return vocabulary.ActionSpec(self.motion, self.intensity, self.sound, self.approach)


def _clip(text: str, limit: int) -> str:
    text = " ".join(str(text).split())
    if len(text) <= limit:
        return text
    cut = text[: limit - 1].rsplit(" ", 1)[0] or text[: limit - 1]
    return cut + "…"


class AgentReply(BaseModel):
    """A validated reply. ``sub_emotions`` sum to 1 exactly after validation."""

    model_config = ConfigDict(extra="ignore", frozen=True)

    sub_emotions: tuple[SubEmotionP, ...] = Field(min_length=1)
    action: ActionChoice
    utterance: str = ""
    rationale: str = ""
    #: |sum - 1| before renormalisation (0 for an exact reply): counted on status.
    drift: float = 0.0

    @field_validator("utterance")
    @classmethod
    def _short(cls, v: str) -> str:
        return _clip(v, UTTERANCE_MAX)

    @field_validator("rationale")
    @classmethod
    def _bounded(cls, v: str) -> str:
        return _clip(v, RATIONALE_MAX)

    @model_validator(mode="after")
    def _distribution(self, info: Any) -> "AgentReply":
        names = [s.name for s in self.sub_emotions]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"sub-emotion listed twice: {', '.join(dup)}")
        tol = (info.context or {}).get("tolerance", DEFAULT_TOLERANCE)
        total = sum(s.p for s in self.sub_emotions)
        drift = abs(total - 1.0)
        if drift > tol:
            raise ValueError(f"probabilities sum to {total:.4g}, not 1 (tolerance {tol:g})")
        if total <= 0:
            raise ValueError("probabilities are all zero")
        if drift > 1e-9:  # float rounding of an exact distribution is not drift
            norm = tuple(SubEmotionP(name=s.name, p=s.p / total) for s in self.sub_emotions)
            object.__setattr__(self, "sub_emotions", norm)  # frozen model: set once, while validating
            object.__setattr__(self, "drift", drift)
        return self

    # ------------------------------------------------------------------ views

    def probs(self) -> dict[str, float]:
        """name -> probability, the listed ones in order of decreasing probability."""
        return dict(sorted(((s.name, s.p) for s in self.sub_emotions), key=lambda kv: -kv[1]))

    def top(self) -> tuple[str, float]:
        return next(iter(self.probs().items()))


def validate_reply(data: Any, tolerance: float = DEFAULT_TOLERANCE) -> AgentReply:
    """A reply object (dict) -> AgentReply, or ReplyError with every problem in one line each."""
    try:
        return AgentReply.model_validate(data, context={"tolerance": tolerance})
    except ValidationError as exc:
        parts = []
        for err in exc.errors():
            where = ".".join(str(p) for p in err["loc"])
            msg = err["msg"].removeprefix("Value error, ")
            parts.append(f"{where}: {msg}" if where else msg)
        raise ReplyError("; ".join(parts)) from None


_FENCE = re.compile(r"^\s*```(?:json)?\s*(.*?)\s*```\s*$", re.DOTALL)


def parse_reply_text(text: str, tolerance: float = DEFAULT_TOLERANCE) -> AgentReply:
    """An LLM's message content (JSON, possibly in a ``` fence) -> AgentReply, or ReplyError."""
    if not isinstance(text, str) or not text.strip():
        raise ReplyError("empty reply")
    m = _FENCE.match(text)
    body = m.group(1) if m else text
    try:
        data = json.loads(body)
    except json.JSONDecodeError as exc:
        raise ReplyError(f"reply is not JSON: {exc.msg} at char {exc.pos}") from None
    if not isinstance(data, dict):
        raise ReplyError(f"reply is a JSON {type(data).__name__}, not an object")
    return validate_reply(data, tolerance)
