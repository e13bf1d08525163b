"""The emotion topology: three coarse emotions, each refined into nuanced sub-emotions.

Supp. Fig. 30 of the seed ("emotion neural topology diagram") shows "a part of
the potential sub-emotions that can be derived from the three main emotions";
the figure itself is an image that the text does not carry, so this table is
built from the sub-emotions the seed *names* (Supp. Note 8's three ChatGPT
answers: happy, relieved, excited, tired, content, calm, stressed, sad,
frustrated, anxious, guilty, angry, depressed, worried, disappointed,
irritated, drained) completed with the usual circumplex neighbours
(Russell; the 12 labels of Li et al. in Supp. Table 5) so that every coarse
emotion has at least 8 children spread over arousal. "Tired" is negative
(slightly unpleasant, low arousal, as on Russell's circumplex and as in the
seed's fused answer "Tired + Frustrated"); the neutral low-arousal state
without displeasure is "sleepy".

Each sub-emotion has a valence and an arousal in [-1, 1] (the SAM scales of
Supp. Fig. 34, 1..9, map as ``sam = 5 + 4 * value``), and a *response
strategy*: what a good dog does for an owner in that mood. The strategy links
the topology to the robot's action vocabulary (:mod:`bioai2d.agent.vocabulary`).

The order of :data:`TOPOLOGY` is part of no contract (ids are the names);
adding a sub-emotion is appending a row.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

COARSE: tuple[str, ...] = ("positive", "neutral", "negative")

#: What the dog does for the owner: each strategy is a set of fitting motions,
#: sounds and approaches in the vocabulary.
STRATEGIES: tuple[str, ...] = ("celebrate", "play", "bond", "keep_company", "engage", "comfort", "soothe", "give_space")


@dataclass(frozen=True, slots=True)
class SubEmotion:
    name: str
    coarse: str
    valence: float
    arousal: float
    strategy: str
    description: str


def _s(name: str, coarse: str, v: float, a: float, strategy: str, description: str) -> SubEmotion:
    return SubEmotion(name, coarse, v, a, strategy, description)


TOPOLOGY: tuple[SubEmotion, ...] = (
    # positive
    _s("happy", "positive", 0.80, 0.40, "celebrate", "pleased, in a good mood"),
    _s("excited", "positive", 0.70, 0.85, "play", "thrilled, full of energy"),
    _s("playful", "positive", 0.70, 0.65, "play", "in the mood to play and tease"),
    _s("affectionate", "positive", 0.80, 0.05, "bond", "loving, wants closeness"),
    _s("proud", "positive", 0.65, 0.50, "celebrate", "something went well, feels accomplished"),
    _s("grateful", "positive", 0.70, -0.10, "bond", "thankful, appreciative"),
    _s("relieved", "positive", 0.55, -0.40, "keep_company", "a weight is off, relaxing now"),
    _s("amused", "positive", 0.65, 0.55, "play", "finds something funny"),
    # neutral
    _s("calm", "neutral", 0.15, -0.70, "keep_company", "at ease, unhurried"),
    _s("content", "neutral", 0.30, -0.45, "keep_company", "satisfied, nothing missing"),
    _s("relaxed", "neutral", 0.25, -0.60, "keep_company", "winding down"),
    _s("sleepy", "neutral", 0.00, -0.85, "keep_company", "drowsy, ready for bed"),
    _s("bored", "neutral", -0.20, -0.50, "engage", "nothing to do, under-stimulated"),
    _s("curious", "neutral", 0.20, 0.35, "engage", "attentive, wondering"),
    _s("pensive", "neutral", 0.00, -0.25, "keep_company", "lost in thought"),
    _s("surprised", "neutral", 0.10, 0.75, "engage", "caught off guard"),
    # negative
    _s("sad", "negative", -0.70, -0.40, "comfort", "down, has had bad news or a hard day"),
    _s("stressed", "negative", -0.60, 0.60, "soothe", "under pressure, tense"),
    _s("frustrated", "negative", -0.60, 0.35, "soothe", "things did not go their way, tired of it"),
    _s("angry", "negative", -0.80, 0.85, "give_space", "mad at someone or something"),
    _s("irritated", "negative", -0.50, 0.50, "give_space", "annoyed, easily set off"),
    _s("anxious", "negative", -0.55, 0.45, "soothe", "worried about something to come"),
    _s("disappointed", "negative", -0.60, -0.20, "comfort", "discouraged, let down"),
    _s("lonely", "negative", -0.60, -0.45, "bond", "misses company"),
    _s("guilty", "negative", -0.50, 0.05, "comfort", "blames themself"),
    _s("tired", "negative", -0.30, -0.75, "soothe", "worn out, low on energy"),
    _s("drained", "negative", -0.50, -0.80, "soothe", "emotionally exhausted, feeling blue"),
    _s("depressed", "negative", -0.85, -0.65, "comfort", "persistently low, hopeless"),
)

NAMES: tuple[str, ...] = tuple(s.name for s in TOPOLOGY)
INDEX: dict[str, int] = {n: i for i, n in enumerate(NAMES)}
BY_NAME: dict[str, SubEmotion] = {s.name: s for s in TOPOLOGY}

#: Arrays over the topology, in :data:`NAMES` order (for the Bayes kernel).
VALENCE = np.array([s.valence for s in TOPOLOGY])
AROUSAL = np.array([s.arousal for s in TOPOLOGY])
COARSE_OF = np.array([COARSE.index(s.coarse) for s in TOPOLOGY])


def children(coarse: str) -> tuple[str, ...]:
    """The sub-emotions of one coarse emotion, in table order."""
    return tuple(s.name for s in TOPOLOGY if s.coarse == coarse)


def normalise_name(name: str) -> str:
    """A sub-emotion name as a model may write it ("Feeling Blue", "Stressed ") -> table key."""
    return "_".join(str(name).strip().lower().replace("-", " ").split())


def coarse_mass(probs: np.ndarray) -> dict[str, float]:
    """Total probability per coarse emotion of a distribution over :data:`NAMES`."""
    return {c: float(probs[COARSE_OF == k].sum()) for k, c in enumerate(COARSE)}


def _check() -> None:
    # The table is data; catch a typo at import rather than in a running stage.
    assert len(set(NAMES)) == len(NAMES), "duplicate sub-emotion"
    for s in TOPOLOGY:
        assert s.coarse in COARSE and s.strategy in STRATEGIES, s
        assert -1.0 <= s.valence <= 1.0 and -1.0 <= s.arousal <= 1.0, s
    for c in COARSE:
        assert children(c), c


_check()
