"""The label sets: the seed's 8 gestures x 3 emotions (Supp. Table 5) and their 24 joint labels.

The models have one 24-way softmax over the joint labels ``gesture/emotion``
(index ``g * 3 + e``); the gesture and emotion probabilities are its
marginals. So the three verdicts can never contradict each other (the joint
label is always the pair of the two most probable... or close: see
:func:`marginals`), and one head is trained instead of three.
"""

from __future__ import annotations

import numpy as np

from ..sensor.gestures import EMOTIONS, GESTURES

JOINT: tuple[str, ...] = tuple(f"{g}/{e}" for g in GESTURES for e in EMOTIONS)


def joint_index(gesture: str, emotion: str) -> int:
    return GESTURES.index(gesture) * len(EMOTIONS) + EMOTIONS.index(emotion)


def marginals(joint: np.ndarray, n_gestures: int = len(GESTURES), n_emotions: int = len(EMOTIONS)):
    """(P(gesture), P(emotion)) from joint probabilities of shape (..., G * E)."""
    p = np.asarray(joint).reshape(*np.shape(joint)[:-1], n_gestures, n_emotions)
    return p.sum(axis=-1), p.sum(axis=-2)


class VerdictAccumulator:
    """An episode's verdict so far: the windows' joint probabilities combined as a product
    (the mean of their logs, renormalised), i.e. independent evidence from each window.

    A floor of 1e-4 on each probability keeps one confidently wrong window from
    vetoing a label that the other windows agree on.
    """

    FLOOR = 1e-4

    def __init__(self, n: int = len(JOINT)):
        self.logsum = np.zeros(n)
        self.count = 0

    def add(self, joint: np.ndarray) -> np.ndarray:
        self.logsum += np.log(np.maximum(np.asarray(joint, dtype=np.float64), self.FLOOR))
        self.count += 1
        return self.probs()

    def probs(self) -> np.ndarray:
        if self.count == 0:
            return np.full(self.logsum.size, 1.0 / self.logsum.size)
        z = self.logsum / self.count
        z = np.exp(z - z.max())
        return z / z.sum()


def combine(joint: np.ndarray) -> np.ndarray:
    """The accumulator's final verdict over rows of ``joint`` (windows of one episode)."""
    acc = VerdictAccumulator(joint.shape[-1])
    for row in joint:
        acc.add(row)
    return acc.probs()
