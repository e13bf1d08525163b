"""A test source of classifier verdicts for the agent (the classifier itself is a later issue).

``t_cues`` reads ``CueFeed.feeds[key]``: the test puts ``(gesture, emotion,
episode)`` tuples (or None to end) and the source emits, per item, a Gesture
and an Emotion verdict for that episode (``start`` = episode * 1 s), in that
order, with the labels at probability ``confidence``.
"""

from __future__ import annotations

import asyncio
from typing import ClassVar

from bioai2d import registry
from bioai2d.agent.cue import EMOTIONS, GESTURES
from bioai2d.messages import Emotion, Gesture
from bioai2d.stage import Source, StageParams

RATE = 1000.0


def verdicts(gesture: str, emotion: str, episode: int, window: int = 0, confidence: float = 0.9):
    """The classifier's two verdicts on one episode (``window`` > 0: a later window of it)."""
    start = episode * int(RATE)
    end = start + 800 + 100 * window

    def probs(label: str, labels: tuple[str, ...]) -> tuple[tuple[str, float], ...]:
        rest = (1.0 - confidence) / (len(labels) - 1)
        return tuple((k, confidence if k == label else rest) for k in labels)

    joint = f"{gesture}/{emotion}"
    g = Gesture(end, RATE, label=gesture, probs=probs(gesture, GESTURES), start=start, joint=joint, joint_prob=confidence)
    e = Emotion(end, RATE, label=emotion, probs=probs(emotion, EMOTIONS), start=start, joint=joint, joint_prob=confidence)
    return g, e


class CueFeed(Source):
    outputs = {"gesture": Gesture, "emotion": Emotion}
    feeds: ClassVar[dict[str, asyncio.Queue]] = {}

    class Params(StageParams):
        key: str
        confidence: float = 0.9

    async def run(self, emit):
        q = CueFeed.feeds[self.params.key]
        while (item := await q.get()) is not None:
            g, e = verdicts(*item, confidence=self.params.confidence)
            await emit("gesture", g)
            await emit("emotion", e)


registry.register("t_cues", CueFeed)
