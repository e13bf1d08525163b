"""The label sets: the seed's 8 gestures x 3 emotions (Supp. Table 5) and their 24 joint labels.

The models have one 24-way softmax over the joint labels ``gesture/emotion``
(index ``g * 3 + e``); the gesture and emotion probabilities are its
marginals, and the joint verdict is the pair of the gesture and the emotion verdicts
(:func:`predicted_joint`), so the three never contradict each other and one head
is trained instead of three.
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


def predicted_joint(joint: np.ndarray, n_gestures: int = len(GESTURES), n_emotions: int = len(EMOTIONS)) -> np.ndarray:
    """The joint label index ``g * E + e`` of the gesture and the emotion verdicts (each its
    marginal's most probable), so that "joint right" means both right. Not the 24-way argmax:
    that can name another gesture or emotion than the marginals do (about 3 % of verdicts)."""
    pg, pe = marginals(joint, n_gestures, n_emotions)
    return pg.argmax(-1) * n_emotions + pe.argmax(-1)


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


#: The classifier stage's default context (s): evidence from this far back, and the quiet time that
#: starts afresh (longer than the pauses between a person's slaps, ~1-3 s: docs/gestures.md).
CONTEXT_S, CONTEXT_GAP_S = 10.0, 5.0


class ContextAccumulator:
    """The verdict on an ongoing interaction: the current episode's windows plus those of the
    earlier episodes of the same gesture within the last ``context`` samples.

    One single touch, slap or press says little about the emotion behind it (its force and
    timing bands overlap between neighbouring emotions, and each person's own force shifts
    them), but people repeat a gesture: the seed's protocol has 20 s of each, and a stroke
    or a pat goes on for seconds. So the evidence of the episodes just before is added to the
    current one's (the mean of the log-probabilities of all those windows, as
    :class:`VerdictAccumulator`), with three limits that keep the context to the *same*
    ongoing interaction:

    * evidence older than ``context`` samples (its window's end before the current window's
      end minus ``context``) is dropped: an emotion that changes is followed within that time;
    * more than ``gap`` samples from the end of the last window to the start of the next one
      (a quiet time between two episodes) starts afresh;
    * an episode whose own evidence so far names another gesture than the context's starts
      afresh (a new gesture is a new interaction).

    The current episode's own windows are always all kept, so with ``context = 0`` this is
    exactly the episode verdict. :meth:`add` returns the probabilities and the number of
    windows of evidence behind them. A pure kernel: its state is the attributes.
    """

    def __init__(self, n: int, n_gestures: int, context: int, gap: int):
        self.n, self.n_gestures, self.context, self.gap = n, n_gestures, int(context), int(gap)
        self.past: list[tuple[int, np.ndarray]] = []  # (window end, log-probs) of earlier episodes
        self.episode: int | None = None
        self.rows: list[tuple[int, np.ndarray]] = []  # the current episode's
        self.last_end: int | None = None

    def _gesture(self, rows) -> int:
        z = np.mean([r for _, r in rows], axis=0)
        return int(np.exp(z - z.max()).reshape(self.n_gestures, -1).sum(-1).argmax())

    def add(self, episode: int, start: int, end: int, joint: np.ndarray) -> tuple[np.ndarray, int]:
        if episode != self.episode:
            if self.episode is not None:
                self.past.extend(self.rows)
            if self.last_end is not None and start - self.last_end > self.gap:
                self.past = []
            self.episode, self.rows = episode, []
        self.rows.append((int(end), np.log(np.maximum(np.asarray(joint, dtype=np.float64), VerdictAccumulator.FLOOR))))
        self.last_end = int(end)
        self.past = [(e, r) for e, r in self.past if e >= end - self.context]
        if self.past and self._gesture(self.past) != self._gesture(self.rows):
            self.past = []
        rows = self.past + self.rows
        z = np.mean([r for _, r in rows], axis=0)
        z = np.exp(z - z.max())
        return z / z.sum(), len(rows)

    def state(self) -> dict:
        return {"past": [(e, r.copy()) for e, r in self.past], "episode": self.episode,
                "rows": [(e, r.copy()) for e, r in self.rows], "last_end": self.last_end}

    def restore(self, s: dict) -> None:
        self.past, self.episode = [(e, r.copy()) for e, r in s["past"]], s["episode"]
        self.rows, self.last_end = [(e, r.copy()) for e, r in s["rows"]], s["last_end"]


def in_context(episode: np.ndarray, start: np.ndarray, end: np.ndarray, joint: np.ndarray, context: int, gap: int,
               n_gestures: int = len(GESTURES)) -> tuple[np.ndarray, np.ndarray]:
    """Replay :class:`ContextAccumulator` over one stream's windows (in index order): the
    verdict after each window and its evidence count, as the stage emits them."""
    acc = ContextAccumulator(joint.shape[-1], n_gestures, context, gap)
    out = np.empty(joint.shape, np.float64)
    count = np.empty(len(joint), np.int64)
    for i in range(len(joint)):
        out[i], count[i] = acc.add(int(episode[i]), int(start[i]), int(end[i]), joint[i])
    return out, count
