"""The LLM prompt, in Supp. Note 8's structure, and the JSON schema of the reply it asks for.

The seed's user turn has three labelled parts::

    [CONTEXTUAL INFORMATION] Imagine a scenario where ... (or: None.)
    [AFFECTIVE TACTILE INPUT] The man strokes the dog and his mood is negative. (or: None.)
    [USER QUERY] I need you to play as the dog to further analyze the owner's mood.
                 Please quantify the possibilities of the owner under different emotions.

:func:`build_messages` keeps those three parts and their wording, and adds
what a machine needs to use the answer: the sub-emotions to choose from (the
topology, grouped by coarse emotion), the action components, and the reply
format. The format goes in a system turn, so the three seed sections stay
readable as the seed wrote them. The reply schema (:func:`reply_schema`) is
the same one :mod:`bioai2d.agent.reply` validates; it is sent as the
``response_format`` where the server supports JSON-schema output.
"""

from __future__ import annotations

import json
from typing import Any

from . import topology as T
from . import vocabulary as V
from .context import Profile, SceneContext
from .cue import Cue

QUERY = (
    "I need you to play as the dog to further analyze the owner's mood. "
    "Please quantify the possibilities of the owner under different emotions"
)


def context_section(context: SceneContext | None) -> str:
    if context is None or context.is_empty():
        return "None."
    parts: list[str] = []
    if context.scenario:
        parts.append(f"Imagine a scenario: {context.scenario.strip()}")
    parts += _profile(context.owner, "The owner")
    parts += _profile(context.robot, "The dog (you)")
    if context.relationship:
        parts.append(f"Their relationship: {context.relationship.strip()}")
    if context.notes:
        parts.append(context.notes.strip())
    return " ".join(_sentence(p) for p in parts)


def tactile_section(cue: Cue | None, owner: str = "") -> str:
    if cue is None or cue.is_empty():
        return "None."
    who = owner or "The owner"
    pg, pe = cue.confidence()
    if cue.gesture and cue.emotion:
        text = f"{who} {_verb(cue.gesture)} the dog and the owner's mood is {cue.emotion}"
    elif cue.gesture:
        text = f"{who} {_verb(cue.gesture)} the dog"
    else:
        text = f"The owner's mood is {cue.emotion}"
    conf = []
    if cue.gesture:
        conf.append(f"gesture {pg:.0%}")
    if cue.emotion:
        conf.append(f"emotion {pe:.0%}")
    return f"{text} (tactile classifier confidence: {', '.join(conf)})."


def options_section() -> str:
    lines = ["Sub-emotions to choose from (name: coarse emotion):"]
    for c in T.COARSE:
        lines.append(f"- {c}: {', '.join(T.children(c))}")
    lines.append("Then choose the dog's response as one value of each component:")
    for kind, comps in V.COMPONENTS.items():
        lines.append(f"- {kind}: {', '.join(comps)}")
    contact = ", ".join(sorted(V.CONTACT_MOTIONS))
    still = ", ".join(sorted(V.STATIC_MOTIONS))
    lines.append(f"({contact} need approach or stay; {still} cannot be vigorous.)")
    return "\n".join(lines)


SYSTEM = (
    "You are the mind of a robot dog that feels its owner's touch through a tactile pad. "
    "Answer only with one JSON object: "
    '{"sub_emotions": [{"name": <sub-emotion>, "p": <probability>}, ...], '
    '"action": {"motion": ..., "intensity": ..., "sound": ..., "approach": ...}, '
    '"utterance": <what the dog would say, at most 20 words>, "rationale": <one or two sentences>}. '
    "List the 3 to 6 most likely sub-emotions; their probabilities are fractions that sum to 1."
)


def build_messages(context: SceneContext | None, cue: Cue | None) -> list[dict[str, str]]:
    """Chat messages (system + user) for one question about one cue in one context."""
    owner = context.owner.name if context is not None and context.owner.name else ""
    user = (
        f"[CONTEXTUAL INFORMATION] {context_section(context)}\n\n"
        f"[AFFECTIVE TACTILE INPUT] {tactile_section(cue, owner)}\n\n"
        f"[USER QUERY] {QUERY}, and choose how the dog responds.\n\n"
        f"{options_section()}"
    )
    return [{"role": "system", "content": SYSTEM}, {"role": "user", "content": user}]


def repair_message(error: str) -> dict[str, str]:
    """The follow-up turn after an invalid reply: say what was wrong, ask again."""
    return {
        "role": "user",
        "content": f"Your reply could not be used: {error}. Answer again with only the JSON object, as specified.",
    }


def reply_schema() -> dict[str, Any]:
    """JSON schema of the reply, within the subset OpenAI's strict mode accepts
    (every property required, no additionalProperties, no numeric/length bounds:
    those are checked by :func:`bioai2d.agent.reply.validate_reply`)."""

    def enum(values: Any) -> dict[str, Any]:
        return {"type": "string", "enum": list(values)}

    return {
        "type": "object",
        "additionalProperties": False,
        "required": ["sub_emotions", "action", "utterance", "rationale"],
        "properties": {
            "sub_emotions": {
                "type": "array",
                "items": {
                    "type": "object",
                    "additionalProperties": False,
                    "required": ["name", "p"],
                    "properties": {"name": enum(T.NAMES), "p": {"type": "number"}},
                },
            },
            "action": {
                "type": "object",
                "additionalProperties": False,
                "required": list(V.COMPONENTS),
                "properties": {kind: enum(comps) for kind, comps in V.COMPONENTS.items()},
            },
            "utterance": {"type": "string"},
            "rationale": {"type": "string"},
        },
    }


def prompt_size(messages: list[dict[str, str]]) -> dict[str, int]:
    """Characters and a rough token count (4 chars/token) of a prompt, schema included."""
    chars = sum(len(m["content"]) for m in messages)
    schema = len(json.dumps(reply_schema(), separators=(",", ":")))
    return {"chars": chars, "schema_chars": schema, "tokens_est": (chars + schema) // 4}


_VERBS = {"touch": "touches", "pat": "pats", "stroke": "strokes", "slap": "slaps", "push": "pushes",
          "tickle": "tickles", "press": "presses", "knock": "knocks"}


def _profile(p: Profile, role: str) -> list[str]:
    if p.is_empty():
        return []
    who = f"{role}, {p.name}," if p.name else role
    out = [f"{who} is {_and(p.traits)}" if p.traits else (f"{role} is {p.name}" if p.name else "")]
    if p.description:
        out.append(p.description)
    return [x for x in out if x]


def _verb(gesture: str) -> str:
    return _VERBS.get(gesture, f"{gesture}s")


def _and(items: tuple[str, ...]) -> str:
    items = tuple(i.strip() for i in items if i.strip())
    if len(items) <= 1:
        return "".join(items)
    return ", ".join(items[:-1]) + " and " + items[-1]


def _sentence(text: str) -> str:
    text = text.strip()
    return text if text.endswith((".", "!", "?")) else text + "."
