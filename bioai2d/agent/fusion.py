"""The embedded agent: Bayes fusion of a context prior and a tactile-cue likelihood over the topology.

Supp. Note 8 finds, for ChatGPT, that context alone spreads the probability
over all valences, the tactile cue alone fixes the valence but not the nuanced
mood, and both together concentrate it on one nuanced mood. This kernel gets
the same behaviour from an explicit model, deterministic and without network:

    P(sub | context, cue)  ∝  P(sub | context) · P(cue | sub)

* **Prior** :func:`context_prior`: log-linear over a lexicon of context
  phrases, ``P(sub | context) ∝ exp(beta · Σ_rows (1 + log2 k) · w)``: a
  lexicon row whose phrases occur ``k >= 1`` times in the scenario, the
  owner's profile, the relationship or the notes adds its weights ``w`` to
  some sub-emotions ("work" -> tired, stressed, frustrated, drained,
  relieved); synonyms strengthen a row with diminishing returns, so three
  cheerful adjectives bias the prior without drowning a contrary cue. No
  context -> uniform.
* **Likelihood** :func:`cue_likelihood`: the coarse emotion and the gesture
  are taken as independent given the sub-emotion.
  ``P(emotion label | sub)`` is :data:`EMOTION_GIVEN_COARSE` (0.96 for the
  sub-emotion's own coarse class: the classifier's own uncertainty enters
  through its soft output, so this matrix only says how cleanly a mood shows
  as its coarse class): this is what fixes the valence. The gesture
  informs arousal: ``P(gesture | sub) = N(arousal(sub); mu_g, sigma_g)`` with
  :data:`GESTURE_AROUSAL` (a slow stroke is low-arousal affective touch, the
  C-LTMR range of Supp. Note 6; slaps and knocks are high-arousal). The
  classifier's soft outputs are mixed: ``L(sub) = Σ_l p(l) P(l | sub)``.
  No cue -> flat.

The action follows from the posterior (:func:`choose_action`): the response
strategy with the most posterior mass (each sub-emotion names one, see the
topology), rendered through the robot's own character (an energetic puppy
does the same thing more vigorously than a calm old dog; Supp. Fig. 32's
"same tickle, different context, different action").

Everything is plain numpy on 28-element arrays: about 80 µs per answer, most of it
building and validating the reply (the posterior itself takes ~16 µs).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from . import topology as T
from . import vocabulary as V
from .context import SceneContext
from .cue import Cue
from .reply import AgentReply, validate_reply

# --------------------------------------------------------------------- lexicon

#: Context phrases -> weights on sub-emotions. A phrase matches as a whole word
#: (with an optional plural/verb ending); k phrases of one row found add the
#: row's weights times 1 + log2(k) (two cheerful adjectives are stronger
#: evidence than one, but not twice as strong).
LEXICON: tuple[tuple[tuple[str, ...], dict[str, float]], ...] = (
    # the owner's character
    (("cheerful", "lively", "loves life", "optimistic", "joyful", "outgoing", "sociable", "bubbly", "energetic", "fun-loving"),
     {"happy": 1.5, "excited": 1.0, "playful": 1.0, "amused": 1.0, "proud": 0.5}),
    (("calm", "patient", "easygoing", "easy-going", "laid-back", "serene", "relaxed"),
     {"calm": 1.5, "relaxed": 1.5, "content": 1.0}),
    (("anxious", "nervous", "worrier", "insecure", "perfectionist", "tense"),
     {"anxious": 1.5, "stressed": 1.5, "guilty": 0.5}),
    (("grumpy", "irritable", "short-tempered", "hot-tempered", "impatient", "moody"),
     {"irritated": 1.5, "angry": 1.0, "frustrated": 1.0}),
    (("shy", "introvert", "introverted", "quiet", "reserved", "thoughtful"),
     {"pensive": 1.0, "calm": 1.0, "lonely": 0.5}),
    (("lonely", "lives alone", "alone", "widowed", "divorced", "misses"),
     {"lonely": 2.0, "sad": 1.0, "affectionate": 1.0}),
    (("sad", "grieving", "grief", "depressed", "loss", "passed away", "funeral", "breakup", "broke up"),
     {"sad": 2.0, "depressed": 1.0, "lonely": 1.0, "drained": 1.0}),
    # the scenario
    (("work", "office", "job", "shift", "commute", "boss", "colleague"),
     {"tired": 1.5, "stressed": 1.0, "frustrated": 1.0, "drained": 1.0, "relieved": 1.0}),
    (("comes home", "come home", "came home", "back home", "returns home", "gets home"),
     {"relieved": 1.0, "content": 1.0, "affectionate": 1.0, "tired": 0.5}),
    (("evening", "night", "late"),
     {"tired": 1.0, "relaxed": 1.0, "calm": 0.5, "drained": 0.5}),
    (("morning", "woke up", "wakes up", "breakfast"),
     {"calm": 1.0, "curious": 0.5, "tired": 0.5}),
    (("deadline", "exam", "interview", "presentation", "meeting", "overdue", "bills"),
     {"stressed": 2.0, "anxious": 2.0, "frustrated": 1.0}),
    (("hospital", "doctor", "sick", "ill", "pain", "injured"),
     {"anxious": 1.5, "sad": 1.0, "drained": 1.0}),
    (("promotion", "good news", "won", "success", "passed", "celebrate", "celebration", "raise"),
     {"proud": 2.0, "happy": 2.0, "excited": 1.0}),
    (("birthday", "party", "holiday", "vacation", "weekend", "christmas", "festival"),
     {"happy": 1.5, "excited": 1.5, "playful": 1.0}),
    (("play", "game", "park", "walk", "ball", "fetch", "toy"),
     {"playful": 2.0, "excited": 1.0, "happy": 1.0}),
    (("argument", "fight", "quarrel", "traffic", "stuck", "shouted", "yelled"),
     {"angry": 1.5, "irritated": 1.5, "frustrated": 1.0}),
    (("rain", "rainy", "grey", "gray", "gloomy"),
     {"pensive": 1.0, "bored": 1.0, "sad": 0.5}),
    (("bored", "boring", "nothing to do", "waiting"),
     {"bored": 2.0, "curious": 0.5}),
    (("failed", "rejected", "criticised", "criticized", "mistake", "lost", "missed"),
     {"disappointed": 2.0, "frustrated": 1.0, "guilty": 1.0, "sad": 1.0}),
    (("surprise", "unexpected", "suddenly"),
     {"surprised": 2.0, "curious": 1.0}),
    (("tired", "exhausted", "long day", "overtime", "sleepless"),
     {"tired": 2.0, "drained": 1.5}),
    # the relationship
    (("best friend", "close", "loyal", "bond", "family", "adores", "loves the dog"),
     {"affectionate": 1.5, "grateful": 1.0}),
    (("new", "just adopted", "first day", "stranger", "unfamiliar"),
     {"curious": 1.5, "surprised": 1.0, "anxious": 0.5}),
)

#: The robot's character -> energy in [-1, 1] (how vigorously it expresses itself).
ENERGY_WORDS: dict[str, float] = {
    "energetic": 1.0, "playful": 1.0, "lively": 1.0, "hyper": 1.0, "excitable": 1.0, "bouncy": 1.0,
    "puppy": 1.0, "young": 0.5, "cheeky": 0.5, "curious": 0.5, "vocal": 0.5,
    "calm": -1.0, "gentle": -1.0, "old": -1.0, "senior": -1.0, "lazy": -1.0, "sleepy": -1.0,
    "shy": -0.5, "quiet": -0.5, "timid": -0.5, "patient": -0.5, "wise": -0.5,
}

# ----------------------------------------------------------------- likelihood

#: P(coarse label | sub-emotion's coarse class): rows = the sub's class, columns = the label.
EMOTION_GIVEN_COARSE = np.array(
    [
        # positive neutral negative  <- label
        [0.96, 0.03, 0.01],  # a positive sub-emotion
        [0.02, 0.96, 0.02],  # a neutral one
        [0.01, 0.03, 0.96],  # a negative one
    ]
)

#: gesture -> (mean, sd) of the owner's arousal it suggests. "touch" is nearly uninformative.
GESTURE_AROUSAL: dict[str, tuple[float, float]] = {
    "touch": (0.0, 1.0),
    "pat": (0.3, 0.6),
    "stroke": (-0.4, 0.5),
    "slap": (0.8, 0.5),
    "push": (0.5, 0.6),
    "tickle": (0.6, 0.5),
    "press": (0.1, 0.6),
    "knock": (0.6, 0.6),
}


@dataclass(frozen=True)
class FusionParams:
    """beta: how strongly context phrases shape the prior; gesture_weight: exponent on P(gesture | sub)."""

    beta: float = 0.6
    gesture_weight: float = 1.0


@lru_cache(maxsize=None)
def _pattern(phrase: str) -> re.Pattern[str]:
    return re.compile(r"(?<![\w-])" + re.escape(phrase.lower()) + r"(?:s|es|ed|ing)?(?![\w-])")


def matched_phrases(text: str) -> list[str]:
    """The lexicon phrases found in ``text`` (lower-cased, whole words)."""
    low = text.lower()
    return [p for phrases, _ in LEXICON for p in phrases if _pattern(p).search(low)]


@lru_cache(maxsize=64)
def _context_score(context: SceneContext) -> tuple[np.ndarray, tuple[str, ...]]:
    # A scene's context is fixed while its stage lives, and matching ~170
    # phrases costs ~0.6 ms: computed once per context, not per cue.
    score = np.zeros(len(T.NAMES))
    hits: list[str] = []
    low = context.owner_text().lower()
    for phrases, weights in LEXICON:
        found = [p for p in phrases if _pattern(p).search(low)]
        if found:
            hits += found
            gain = 1.0 + math.log2(len(found))
            for name, w in weights.items():
                score[T.INDEX[name]] += gain * w
    score.flags.writeable = False
    return score, tuple(hits)


def context_prior(context: SceneContext | None, params: FusionParams = FusionParams()) -> tuple[np.ndarray, list[str]]:
    """(P(sub | context) over :data:`topology.NAMES`, the phrases that shaped it)."""
    if context is None or context.is_empty():
        return np.full(len(T.NAMES), 1.0 / len(T.NAMES)), []
    score, hits = _context_score(context)
    prior = np.exp(params.beta * (score - score.max()))
    return prior / prior.sum(), list(hits)


def _gesture_matrix() -> np.ndarray:
    """P(gesture | sub) for every gesture (rows, in GESTURE_AROUSAL order) and sub-emotion (columns)."""
    rows = [np.exp(-0.5 * ((T.AROUSAL - mu) / sd) ** 2) / sd for mu, sd in GESTURE_AROUSAL.values()]
    return np.array(rows)


_GESTURES = tuple(GESTURE_AROUSAL)
_G = _gesture_matrix()
_E = EMOTION_GIVEN_COARSE[T.COARSE_OF]  # (sub, label)


def cue_likelihood(cue: Cue | None, params: FusionParams = FusionParams()) -> np.ndarray:
    """P(cue | sub) up to a constant, over :data:`topology.NAMES`; flat for no cue."""
    like = np.ones(len(T.NAMES))
    if cue is None or cue.is_empty():
        return like
    emo = cue.emotion_dist()
    if emo:
        like = like * (_E @ np.array([emo.get(c, 0.0) for c in T.COARSE]))
    ges = cue.gesture_dist()
    if ges:
        pg = np.array([ges.get(g, 0.0) for g in _GESTURES])
        g = pg @ _G
        like = like * (g if params.gesture_weight == 1.0 else g ** params.gesture_weight)
    return like


def posterior(context: SceneContext | None, cue: Cue | None, params: FusionParams = FusionParams()) -> np.ndarray:
    prior, _ = context_prior(context, params)
    post = prior * cue_likelihood(cue, params)
    return post / post.sum()


def entropy_bits(p: np.ndarray) -> float:
    q = p[p > 0]
    return float(-(q * np.log2(q)).sum())


@lru_cache(maxsize=64)
def robot_energy(context: SceneContext | None) -> float:
    if context is None:
        return 0.0
    words = " ".join([*context.robot.traits, context.robot.description, context.robot.name]).lower()
    total = sum(w for word, w in ENERGY_WORDS.items() if _pattern(word).search(words))
    return max(-1.0, min(1.0, total / 2.0))


# --------------------------------------------------------------------- action

@dataclass(frozen=True)
class _Style:
    motions: tuple[str, ...]  # from calmest to most active
    sounds: tuple[str, ...]  # from quietest to most vocal
    approach: str
    max_intensity: str
    line: str


STYLES: dict[str, _Style] = {
    "celebrate": _Style(("wag_tail", "prance", "spin", "jump"), ("pant", "single_bark", "happy_barks"), "approach", "vigorous",
                        "Woof! You seem {mood} - that makes me happy too!"),
    "play": _Style(("play_bow", "prance", "spin", "roll_over"), ("pant", "yip", "happy_barks"), "circle", "vigorous",
                   "You look {mood}! Play with me?"),
    "bond": _Style(("rest_head", "lean_against", "nuzzle", "lick_hand"), ("silent", "sigh", "soft_whine"), "approach", "moderate",
                   "I'm right here with you."),
    "keep_company": _Style(("lie_down", "sit", "wag_tail", "stretch"), ("silent", "sigh", "pant"), "stay", "moderate",
                           "I'll stay close while you unwind."),
    "engage": _Style(("tilt_head", "perk_ears", "offer_paw", "play_bow"), ("silent", "soft_whine", "single_bark"), "approach", "moderate",
                     "What is it? Tell me!"),
    "comfort": _Style(("rest_head", "nuzzle", "lean_against", "lick_hand"), ("silent", "soft_whine", "soft_whine"), "approach", "moderate",
                      "You seem {mood}. I'm here for you."),
    "soothe": _Style(("lie_down", "rest_head", "lean_against", "sit"), ("silent", "sigh", "sigh"), "stay", "gentle",
                     "Long day? Let's rest together."),
    "give_space": _Style(("lower_head", "sit", "lie_down", "stand_still"), ("silent", "silent", "soft_whine"), "retreat", "moderate",
                         "I'll give you a little space."),
}
_LEVELS = ("gentle", "moderate", "vigorous")


def _pick(options: tuple[str, ...], energy: float) -> str:
    k = int(round((energy + 1.0) / 2.0 * (len(options) - 1)))
    return options[max(0, min(len(options) - 1, k))]


def choose_action(post: np.ndarray, context: SceneContext | None) -> tuple[V.ActionSpec, str]:
    """(action, strategy) for a posterior: the strategy with the most mass, in the robot's style."""
    mass: dict[str, float] = {}
    for s, p in zip(T.TOPOLOGY, post):
        mass[s.strategy] = mass.get(s.strategy, 0.0) + float(p)
    strategy = max(T.STRATEGIES, key=lambda k: (mass.get(k, 0.0), -T.STRATEGIES.index(k)))
    style = STYLES[strategy]
    energy = robot_energy(context)
    arousal = float(post @ T.AROUSAL)
    level = 0.5 * arousal + 0.5 * energy
    intensity = "gentle" if level < -0.25 else "moderate" if level < 0.35 else "vigorous"
    intensity = _LEVELS[min(_LEVELS.index(intensity), _LEVELS.index(style.max_intensity))]
    motion = _pick(style.motions, energy)
    sound = _pick(style.sounds, energy)
    if V.feasible(motion, intensity, sound, style.approach):
        intensity = "moderate"  # a still pose cannot be vigorous; the style's others can
    return V.make(motion, intensity, sound, style.approach), strategy


# ---------------------------------------------------------------------- reply

def rules_reply(context: SceneContext | None, cue: Cue | None, params: FusionParams = FusionParams(), top_k: int = 6) -> AgentReply:
    """The embedded backend's whole answer: top-k sub-emotions (renormalised), an action, words, a reason."""
    prior, hits = context_prior(context, params)
    like = cue_likelihood(cue, params)
    post = prior * like
    post = post / post.sum()
    action, strategy = choose_action(post, context)
    order = np.argsort(-post, kind="stable")[:top_k]
    kept = post[order] / post[order].sum()
    top = T.NAMES[order[0]]
    who = context.owner.name if context is not None and context.owner.name else ""
    line = STYLES[strategy].line.format(mood=top.replace("_", " "))
    utterance = f"{who}, {line[0].lower()}{line[1:]}" if who else line
    mass = T.coarse_mass(post)
    if cue is not None and not cue.is_empty():
        cue_txt = f"cue {cue.gesture or '?'}/{cue.emotion or '?'}"
    else:
        cue_txt = "no tactile cue"
    ctx_txt = f"context ({', '.join(sorted(set(hits)))})" if hits else "no context"
    rationale = (
        f"{ctx_txt} x {cue_txt}: {top} {post[order[0]]:.2f}, "
        + ", ".join(f"{c} {m:.2f}" for c, m in mass.items())
        + f"; strategy {strategy}"
    )
    return validate_reply(
        {
            "sub_emotions": [{"name": T.NAMES[i], "p": float(p)} for i, p in zip(order, kept)],
            "action": action.components(),
            "utterance": utterance,
            "rationale": rationale,
        }
    )


def summary(probs: dict[str, float]) -> dict[str, float]:
    """Expected valence and arousal, and the coarse masses, of a distribution given by name."""
    p = np.zeros(len(T.NAMES))
    for name, v in probs.items():
        p[T.INDEX[name]] = v
    s = p.sum()
    if s > 0:
        p = p / s
    out = {"valence": float(p @ T.VALENCE), "arousal": float(p @ T.AROUSAL)}
    out.update({f"p_{c}": m for c, m in T.coarse_mass(p).items()})
    return {k: (v if math.isfinite(v) else 0.0) for k, v in out.items()}
