"""The websocket subscription protocol, kept free of I/O.

This module knows nothing about sockets, tasks or event loops (the way the
``websockets`` library keeps its own protocol core sans-I/O): it turns one
client message into the reply objects to send back and says whether the
client's subscription set changed. The sink (``bioai2d_plugins.websocket``)
does the I/O around it. The protocol is documented for client authors in
``docs/websocket.md``.

Server -> client, on connect::

    {"op": "hello", "protocol": PROTOCOL_VERSION, "topics": [available topics, sorted]}

Client -> server::

    {"op": "subscribe",   "topics": ["touch", ...]}     # or "topics": "*"
    {"op": "unsubscribe", "topics": ["touch", ...]}     # or "topics": "*"

Reply (to both)::

    {"op": "subscribed", "topics": [current subscriptions, sorted]}

Anything else gets ``{"op": "error", "error": "<message>", ...}`` and changes
nothing; the connection stays open. A request naming an unknown topic is
rejected as a whole (``"unknown"`` lists the offending names). An optional
``"id"`` (a JSON scalar) in a request is echoed in its reply.

Events are text frames ``{"topic": ..., "t": ..., ...}`` exactly as
:func:`bioai2d.messages.encode_event` produces them.
"""

from __future__ import annotations

import json
import math
from typing import Any, Iterable, NamedTuple

from . import PROTOCOL_VERSION

#: The topic of the runtime's status events; always available on a websocket.
STATUS_TOPIC = "status"
#: ``"topics": "*"`` means every available topic.
ALL_TOPICS = "*"
OPS = ("subscribe", "unsubscribe")

# Bounds on what is echoed back, so an error reply stays small whatever was sent.
_MAX_ECHO = 1024  # characters of the offending request echoed in an error reply
_MAX_ID = 256  # characters of an encoded "id" echoed in a reply
_MAX_NAME = 64  # characters of one topic name quoted in an error message


class Subscription:
    """One client's subscription state: the topics it can have, and those it has."""

    __slots__ = ("available", "topics")

    def __init__(self, available: Iterable[str]):
        self.available: frozenset[str] = frozenset(available) | {STATUS_TOPIC}
        self.topics: set[str] = set()

    def wants(self, topic: str) -> bool:
        return topic in self.topics

    def __repr__(self) -> str:
        return f"Subscription(topics={sorted(self.topics)}, available={sorted(self.available)})"


class Outcome(NamedTuple):
    """What handling one client message gives: the replies to send, in order,
    and whether the client's subscription set changed."""

    replies: tuple[dict[str, Any], ...]
    changed: bool


def hello(available: Iterable[str]) -> dict[str, Any]:
    """The greeting sent on connect."""
    topics = frozenset(available) | {STATUS_TOPIC}
    return {"op": "hello", "protocol": PROTOCOL_VERSION, "topics": sorted(topics)}


def encode(reply: dict[str, Any]) -> str:
    """The JSON text of a protocol message (same style as ``encode_event``)."""
    return json.dumps(reply, separators=(",", ":"), allow_nan=False)


def subscribed(sub: Subscription) -> dict[str, Any]:
    return {"op": "subscribed", "topics": sorted(sub.topics)}


def handle_message(sub: Subscription, data: str | bytes) -> Outcome:
    """Handle one client message; update ``sub`` and return the replies.

    Never raises for any input: a bad message gets an ``error`` reply and
    leaves ``sub`` unchanged. Every reply is encodable with :func:`encode`.
    """
    if not isinstance(data, str):
        return _fail("binary frames are not supported: send JSON text frames")
    try:
        req = json.loads(data, parse_constant=_reject_constant, parse_float=_finite_float)
    except json.JSONDecodeError as exc:
        return _fail(f"invalid JSON: {exc.msg} (line {exc.lineno}, column {exc.colno})", text=data)
    except RecursionError:
        return _fail("invalid JSON: nested too deeply", text=data)
    except ValueError as exc:  # NaN/Infinity, non-finite float, too many digits
        return _fail(f"invalid JSON: {exc}", text=data)

    if not isinstance(req, dict):
        return _fail(
            'a request must be a JSON object such as {"op":"subscribe","topics":["touch"]}, '
            f"not {_json_type(req)}",
            request=req,
        )
    extra = _echo_id(req)
    op = req.get("op")
    if op not in OPS:
        if "op" not in req:
            msg = 'missing "op": expected one of ' + ", ".join(OPS)
        elif isinstance(op, str):
            msg = f"unknown op {_show(op)}: expected one of " + ", ".join(OPS)
        else:
            msg = f'"op" must be a string, one of {", ".join(OPS)}; got {_json_type(op)}'
        return _fail(msg, request=req, extra=extra)

    if "topics" not in req:
        return _fail(f'"{op}" needs "topics": a list of topic names, or "*" for all', request=req, extra=extra)
    topics = req["topics"]
    if topics == ALL_TOPICS:
        names = set(sub.available)
    elif isinstance(topics, list):
        bad = [t for t in topics if not isinstance(t, str)]
        if bad:
            return _fail(
                f'"topics" must contain only topic names (strings); got {_json_type(bad[0])}',
                request=req,
                extra=extra,
            )
        names = set(topics)
        unknown = sorted(names - sub.available)
        if unknown:
            shown = ", ".join(_show(t) for t in unknown[:8]) + (", ..." if len(unknown) > 8 else "")
            word = "topic" if len(unknown) == 1 else "topics"
            fail = _fail(
                f"unknown {word} {shown}; nothing changed. Available topics: " + ", ".join(sorted(sub.available)),
                request=req,
                extra=extra,
            )
            fail.replies[0]["unknown"] = [t[:_MAX_NAME] for t in unknown[:8]]
            fail.replies[0]["available"] = sorted(sub.available)
            return fail
    else:
        return _fail(
            f'"topics" must be a list of topic names, or "*" for all; got {_json_type(topics)}',
            request=req,
            extra=extra,
        )

    before = frozenset(sub.topics)
    if op == "subscribe":
        sub.topics |= names
    else:
        sub.topics -= names
    reply = subscribed(sub)
    reply.update(extra)
    return Outcome((reply,), frozenset(sub.topics) != before)


# ------------------------------------------------------------------ helpers


def _fail(message: str, *, request: Any = None, text: str | None = None, extra: dict | None = None) -> Outcome:
    reply: dict[str, Any] = {"op": "error", "error": message}
    if extra:
        reply.update(extra)
    if request is not None:
        echoed = _small(request)
        if echoed is not None:
            reply["request"] = echoed
    elif text is not None:
        reply["request"] = text if len(text) <= _MAX_ECHO else text[:_MAX_ECHO] + "..."
    return Outcome((reply,), False)


def _small(obj: Any) -> Any:
    """``obj`` if its JSON encoding is small enough to echo, else None."""
    try:
        s = json.dumps(obj, separators=(",", ":"), allow_nan=False)
    except (ValueError, TypeError, RecursionError):
        return None
    return obj if len(s) <= _MAX_ECHO else None


def _echo_id(req: dict[str, Any]) -> dict[str, Any]:
    if "id" not in req:
        return {}
    rid = req["id"]
    if rid is None or isinstance(rid, (str, int, float, bool)):
        if len(json.dumps(rid)) <= _MAX_ID:
            return {"id": rid}
    return {}


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not a JSON number")


def _finite_float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"number {s[:_MAX_NAME]} is out of range")
    return v


def _show(name: str) -> str:
    """A topic name or op quoted for an error message, cut short if long."""
    if len(name) > _MAX_NAME:
        name = name[:_MAX_NAME] + "..."
    return json.dumps(name)


def _json_type(v: Any) -> str:
    if v is None:
        return "null"
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, (int, float)):
        return "a number"
    if isinstance(v, str):
        return "a string"
    if isinstance(v, list):
        return "an array"
    if isinstance(v, dict):
        return "an object"
    return type(v).__name__  # pragma: no cover - json.loads yields only the above
