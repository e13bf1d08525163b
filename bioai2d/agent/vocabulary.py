"""The robot dog's action vocabulary: motion x intensity x sound x approach, with feasibility rules.

The seed's robot dog picks one of "more than 820" responses (Supp. Table 6); the
seed does not list them. Here a response is the combination of four
documented components, and the vocabulary is *generated* from the component
lists below minus the combinations a dog cannot perform (:func:`feasible`), so
that every id in it is valid and a new component adds a whole slice of
responses at once. ``docs/agent.md`` lists the components; :data:`SIZE` is the
count (a test pins it above 820 and checks the docs agree).

An action id is ``motion.intensity.sound.approach`` (e.g.
``nuzzle.gentle.soft_whine.approach``): made of the component names, so it is
stable whatever the order of the lists, and a client can split it without a
table. Component names never contain ``.``.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

# name -> what the robot does. Order matters only for the docs.
MOTIONS: dict[str, str] = {
    "sit": "sit down facing the owner",
    "lie_down": "lie down",
    "stand_still": "stand still, attentive",
    "wag_tail": "wag the tail",
    "tilt_head": "tilt the head, questioning",
    "perk_ears": "raise the ears, alert",
    "lower_head": "lower the head, ears back (apologetic, unthreatening)",
    "nuzzle": "press the muzzle against the owner",
    "lick_hand": "lick the owner's hand",
    "lean_against": "lean the body against the owner's leg",
    "rest_head": "rest the chin on the owner's lap or hand",
    "offer_paw": "lift a paw onto the owner",
    "play_bow": "front down, rear up: an invitation to play",
    "spin": "turn on the spot",
    "jump": "jump up",
    "roll_over": "roll onto the back",
    "prance": "bouncy trot on the spot",
    "stretch": "a slow full-body stretch",
}
INTENSITIES: dict[str, str] = {
    "gentle": "slow, small amplitude",
    "moderate": "normal speed and amplitude",
    "vigorous": "fast, large amplitude",
}
SOUNDS: dict[str, str] = {
    "silent": "no sound",
    "soft_whine": "a soft, caring whine",
    "sigh": "a contented sigh",
    "pant": "happy panting",
    "single_bark": "one short bark",
    "happy_barks": "a burst of happy barks",
    "yip": "a high playful yip",
    "howl": "a short howl",
}
APPROACHES: dict[str, str] = {
    "approach": "come to the owner",
    "stay": "stay where it is",
    "retreat": "back off a little",
    "circle": "circle around the owner",
    "follow": "follow the owner",
}

COMPONENTS: dict[str, dict[str, str]] = {
    "motion": MOTIONS,
    "intensity": INTENSITIES,
    "sound": SOUNDS,
    "approach": APPROACHES,
}

#: Motions that need the dog at the owner's body (so not while backing off,
#: circling or following at a distance).
CONTACT_MOTIONS = frozenset({"nuzzle", "lick_hand", "lean_against", "rest_head", "offer_paw"})
#: Poses held still: "vigorous" has no meaning for them.
STATIC_MOTIONS = frozenset({"sit", "lie_down", "stand_still", "rest_head"})


def feasible(motion: str, intensity: str, sound: str, approach: str) -> str | None:
    """None if the dog can perform this combination, else the reason it cannot."""
    if motion in CONTACT_MOTIONS and approach not in ("approach", "stay"):
        return f"{motion!r} needs contact with the owner (approach or stay, not {approach!r})"
    if motion in STATIC_MOTIONS and intensity == "vigorous":
        return f"{motion!r} is a still pose; it cannot be vigorous"
    return None


@dataclass(frozen=True, slots=True)
class ActionSpec:
    motion: str
    intensity: str
    sound: str
    approach: str

    @property
    def id(self) -> str:
        return f"{self.motion}.{self.intensity}.{self.sound}.{self.approach}"

    def components(self) -> dict[str, str]:
        return {"motion": self.motion, "intensity": self.intensity, "sound": self.sound, "approach": self.approach}

    def describe(self) -> str:
        return (
            f"{MOTIONS[self.motion]} ({self.intensity}), {SOUNDS[self.sound]}, {APPROACHES[self.approach]}"
        )


class ActionError(ValueError):
    """An action that is not in the vocabulary (unknown component or infeasible)."""


def make(motion: str, intensity: str, sound: str, approach: str) -> ActionSpec:
    """The action with these components; :class:`ActionError` naming the first problem."""
    for kind, value in (("motion", motion), ("intensity", intensity), ("sound", sound), ("approach", approach)):
        if value not in COMPONENTS[kind]:
            raise ActionError(f"unknown {kind} {value!r} (choose from {', '.join(COMPONENTS[kind])})")
    why = feasible(motion, intensity, sound, approach)
    if why:
        raise ActionError(why)
    return ActionSpec(motion, intensity, sound, approach)


def parse(action_id: str) -> ActionSpec:
    """``motion.intensity.sound.approach`` -> :class:`ActionSpec` (ActionError if not in the vocabulary)."""
    parts = str(action_id).split(".")
    if len(parts) != 4:
        raise ActionError(f"{action_id!r} is not motion.intensity.sound.approach")
    return make(*parts)


@lru_cache(maxsize=1)
def vocabulary() -> tuple[ActionSpec, ...]:
    """Every feasible action, in component-list order."""
    return tuple(
        ActionSpec(m, i, s, a)
        for m in MOTIONS
        for i in INTENSITIES
        for s in SOUNDS
        for a in APPROACHES
        if feasible(m, i, s, a) is None
    )


SIZE: int = len(vocabulary())
