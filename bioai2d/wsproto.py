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

Security (the pure parts; the sink applies them):

* Authentication, when the sink has a token: either an HTTP header
  ``Authorization: Bearer <token>`` on the opening handshake (machines:
  :func:`bearer_token`), or, for browsers, which cannot set headers on a
  websocket, a first message ``{"op": "auth", "token": "<token>"}`` within a
  short deadline after the server's ``{"op": "auth_required", ...}``
  (:func:`check_auth`). Tokens are compared in constant time.
* Allowed origins (:func:`origin_allowed`): shell-style patterns matched
  against a browser's ``Origin`` header.
* A per-client token bucket on client messages (:class:`RateLimiter`).
* Whether a bind address is loopback (:func:`is_loopback`): bound anywhere
  else, the sink refuses to start without a token.
"""

from __future__ import annotations

import fnmatch
import hmac
import ipaddress
import json
import math
from typing import Any, Iterable, NamedTuple, Sequence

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
    if op == AUTH_OP:  # a client that sends its token again (or without need): harmless
        return _fail("already authenticated (or no authentication needed); nothing changed", extra=extra)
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


# ------------------------------------------------------------ authentication

AUTH_OP = "auth"


def auth_required() -> dict[str, Any]:
    """The greeting sent instead of ``hello`` to a client that must still authenticate."""
    return {
        "op": "auth_required",
        "protocol": PROTOCOL_VERSION,
        "hint": 'send {"op":"auth","token":"..."} as the first message, or connect with an '
                "Authorization: Bearer header",
    }


def bearer_token(header: str | None) -> str | None:
    """The token of an ``Authorization: Bearer <token>`` header value; None if absent or another scheme."""
    if not header:
        return None
    scheme, _, rest = header.strip().partition(" ")
    if scheme.lower() != "bearer":
        return None
    token = rest.strip()
    return token or None


def token_ok(given: Any, expected: str) -> bool:
    """Constant-time comparison (timing does not reveal how much of a guess was right)."""
    if not isinstance(given, str):
        return False
    return hmac.compare_digest(given.encode("utf-8", "surrogateescape"), expected.encode("utf-8", "surrogateescape"))


class AuthResult(NamedTuple):
    ok: bool
    reason: str  # the close reason when not ok (short: a close reason is at most 123 bytes)


def check_auth(data: str | bytes, expected: str) -> AuthResult:
    """Judge a client's first message against the token. Never raises.

    The reasons stay vague on purpose (no "wrong token" vs "malformed"
    distinction beyond what a legitimate client author needs).
    """
    if not isinstance(data, str):
        return AuthResult(False, "authentication required: send a JSON text frame")
    try:
        req = json.loads(data)
    except (ValueError, RecursionError):
        return AuthResult(False, "authentication required: first message must be an auth request")
    if not isinstance(req, dict) or req.get("op") != AUTH_OP:
        return AuthResult(False, "authentication required: first message must be an auth request")
    if not token_ok(req.get("token"), expected):
        return AuthResult(False, "authentication failed")
    return AuthResult(True, "")


def origin_allowed(origin: str | None, allowed: Sequence[str] | None) -> bool:
    """Whether a handshake's ``Origin`` passes ``allowed`` (None: every origin).

    A request without ``Origin`` does not come from a browser page (browsers
    always send it on websocket handshakes), so the cross-site attack the
    check defends against does not apply: it passes. Patterns are
    shell-style (``https://*.example.org``, ``http://localhost:*``), compared
    case-insensitively; ``null`` is what a ``file://`` page sends.
    """
    if allowed is None or origin is None:
        return True
    o = origin.strip().lower()
    return any(fnmatch.fnmatchcase(o, pat.strip().lower()) for pat in allowed)


def is_loopback(host: str | None) -> bool:
    """Whether binding ``host`` keeps the server reachable from this machine only."""
    if host is None:
        return False
    h = host.strip().strip("[]")
    if h.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(h).is_loopback
    except ValueError:
        return False  # "", "0.0.0.0"-like wildcards are addresses; a hostname may resolve anywhere


# --------------------------------------------------------------- rate limit

OK, WARN, DROP, CLOSE = "ok", "warn", "drop", "close"


class RateLimiter:
    """A token bucket over client messages: ``rate`` per second, bursts of ``burst``.

    :meth:`take` says what to do with one message at time ``now`` (seconds,
    any monotonic clock):

    * ``ok``: handle it;
    * ``warn``: the first message over the limit: not handled, the client
      gets one error reply (:func:`rate_limited`);
    * ``drop``: further messages over the limit: silently not handled (no
      reply, so that a flood cannot make the server write);
    * ``close``: the client went on for more than ``burst`` messages past the
      limit without slowing down: close it (1008).

    One message within the limit again resets the count: a client that
    backs off after the warning is fine. ``rate <= 0`` disables the limit.
    """

    __slots__ = ("rate", "burst", "tokens", "last", "excess")

    def __init__(self, rate: float, burst: int, now: float = 0.0):
        self.rate = float(rate)
        self.burst = max(int(burst), 1)
        self.tokens = float(self.burst)
        self.last = now
        self.excess = 0

    def take(self, now: float) -> str:
        if self.rate <= 0:
            return OK
        if now > self.last:
            self.tokens = min(self.burst, self.tokens + (now - self.last) * self.rate)
            self.last = now
        if self.tokens >= 1.0:
            self.tokens -= 1.0
            self.excess = 0
            return OK
        self.excess += 1
        if self.excess == 1:
            return WARN
        if self.excess > self.burst:
            return CLOSE
        return DROP


def rate_limited(rate: float, burst: int) -> dict[str, Any]:
    """The one error reply a client gets when it first exceeds the rate limit."""
    return {
        "op": "error",
        "error": f"rate limit exceeded ({rate:g} messages/s, bursts of {burst}): this message and further "
                 "ones until you slow down are ignored; keep going and the connection is closed (1008)",
    }
