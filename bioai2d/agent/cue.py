"""The affective tactile cue: one gesture episode's gesture and coarse emotion, with their probabilities.

The classifier publishes two verdicts per episode (a :class:`~bioai2d.messages.Gesture`
and an :class:`~bioai2d.messages.Emotion`, sharing the episode's ``start``);
the agent reasons over the pair, so :class:`~bioai2d.agent.policy.EpisodeTracker`
joins them into one :class:`Cue`.
"""

from __future__ import annotations

from dataclasses import dataclass

from .topology import COARSE

#: The seed's 8 gestures (Supp. Table 5), as the classifier labels them.
GESTURES: tuple[str, ...] = ("touch", "pat", "stroke", "slap", "push", "tickle", "press", "knock")
EMOTIONS: tuple[str, ...] = COARSE

Probs = tuple[tuple[str, float], ...]


@dataclass(frozen=True, slots=True)
class Cue:
    """``gesture``/``emotion`` are labels ("" = not given); ``*_probs`` the classifier's soft output.

    ``index`` is the sample index of the latest verdict (the cue's time),
    ``start`` the episode's first sample; ``reason`` says why the agent was
    asked (``episode``: a new episode, ``emotion_changed``: a later verdict of
    the same episode changed its emotion).
    """

    gesture: str = ""
    emotion: str = ""
    gesture_probs: Probs = ()
    emotion_probs: Probs = ()
    index: int = 0
    rate: float = 1.0
    start: int = 0
    reason: str = "episode"

    @property
    def key(self) -> tuple[str, str]:
        """What the cache keys on: the labels, not the probabilities (they vary with every touch)."""
        return (self.gesture, self.emotion)

    def is_empty(self) -> bool:
        return not (self.gesture or self.emotion)

    def gesture_dist(self) -> dict[str, float]:
        """P(gesture): the classifier's probabilities, or certainty on the label if it gave none."""
        return _dist(self.gesture, self.gesture_probs, GESTURES)

    def emotion_dist(self) -> dict[str, float]:
        return _dist(self.emotion, self.emotion_probs, EMOTIONS)

    def confidence(self) -> tuple[float, float]:
        """(P(gesture label), P(emotion label))."""
        return self.gesture_dist().get(self.gesture, 0.0), self.emotion_dist().get(self.emotion, 0.0)


def _dist(label: str, probs: Probs, known: tuple[str, ...]) -> dict[str, float]:
    d = {k: float(v) for k, v in probs if k in known and v == v and v > 0}  # v == v: not NaN
    s = sum(d.values())
    if s > 0:
        return {k: v / s for k, v in d.items()}
    return {label: 1.0} if label in known else {}
