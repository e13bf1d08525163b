"""When the agent asks its backend: plain objects, no asyncio, time passed in explicitly.

An LLM call costs about a second and money, a touch episode about a second:
asking on every classifier verdict would queue calls behind each other and
spend the budget on repeats. The policy, in the order the stage applies it:

1. :class:`EpisodeTracker` (sample time, in ``process``): joins the gesture
   and emotion verdicts of one episode into one :class:`~bioai2d.agent.cue.Cue`
   and lets it through once per episode, and again only if a later verdict of
   the same episode changes the emotion.
2. :class:`ReplyCache`: a cue already answered in this context (same context
   digest, gesture and emotion labels) is answered from the cache, no request.
3. :class:`Debouncer` (wall time, in the worker): requests arriving closer
   together than ``debounce_s`` are coalesced, the newest wins (a burst of
   quick taps gets one answer, for the latest state), and at most one request
   waits while another is in flight: the queue is bounded by construction.
4. :class:`RateLimiter` (wall time): at most ``max_per_minute`` requests in
   any 60 s, and ``max_per_session`` in all; beyond that the embedded rules
   backend answers.

Time is passed in (``now`` in seconds), so every rule is tested without sleeping.
"""

from __future__ import annotations

from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any, Generic, Hashable, TypeVar

from ..messages import Classified
from .cue import Cue

T = TypeVar("T")


class EpisodeTracker:
    """Gesture + emotion verdicts -> a cue once per episode, or when the episode's emotion changes.

    Verdicts pair by the episode's ``start`` sample. An episode still missing
    one half when ``max_open`` newer episodes have begun is dropped (counted
    ``unpaired``): its other verdict was lost (a lossy edge) or never comes.
    """

    def __init__(self, max_open: int = 8, remember: int = 64) -> None:
        self.max_open = max_open
        self.remember = remember
        self.open: OrderedDict[int, dict[str, Classified]] = OrderedDict()
        self.decided: OrderedDict[int, str] = OrderedDict()  # episode start -> emotion answered
        self.counters = {"verdicts": 0, "episodes": 0, "emotion_changed": 0, "repeats": 0, "unpaired": 0}

    def offer(self, kind: str, verdict: Classified) -> Cue | None:
        if kind not in ("gesture", "emotion"):
            raise ValueError(f"unknown verdict kind {kind!r}")
        self.counters["verdicts"] += 1
        ep = self.open.setdefault(verdict.start, {})
        ep[kind] = verdict  # a later window of the same episode replaces the earlier verdict
        self.open.move_to_end(verdict.start)
        while len(self.open) > self.max_open:
            _, old = self.open.popitem(last=False)
            if len(old) < 2:
                self.counters["unpaired"] += 1
        if len(ep) < 2:
            return None
        g, e = ep["gesture"], ep["emotion"]
        seen = self.decided.get(verdict.start)
        if seen is None:
            reason = "episode"
        elif seen != e.label:
            reason = "emotion_changed"
        else:
            self.counters["repeats"] += 1
            return None
        self.counters["episodes" if reason == "episode" else "emotion_changed"] += 1
        self.decided[verdict.start] = e.label
        self.decided.move_to_end(verdict.start)
        while len(self.decided) > self.remember:
            self.decided.popitem(last=False)
        later = g if g.index >= e.index else e
        return Cue(
            gesture=g.label, emotion=e.label, gesture_probs=tuple(g.probs), emotion_probs=tuple(e.probs),
            index=later.index, rate=later.rate, start=verdict.start, reason=reason,
        )

    def state(self) -> dict[str, Any]:
        return {"open": list(self.open.items()), "decided": list(self.decided.items()), "counters": dict(self.counters)}

    def restore(self, state: dict[str, Any]) -> None:
        self.open = OrderedDict(state["open"])
        self.decided = OrderedDict(state["decided"])
        self.counters.update(state["counters"])


class ReplyCache(Generic[T]):
    """A bounded LRU of answers by key; entries older than ``ttl_s`` (if set) miss."""

    def __init__(self, size: int = 256, ttl_s: float | None = None) -> None:
        self.size, self.ttl_s = size, ttl_s
        self.items: OrderedDict[Hashable, tuple[float, T]] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable, now: float) -> T | None:
        hit = self.items.get(key)
        if hit is None or (self.ttl_s is not None and now - hit[0] > self.ttl_s):
            self.misses += 1
            return None
        self.items.move_to_end(key)
        self.hits += 1
        return hit[1]

    def peek(self, key: Hashable, now: float) -> T | None:
        """Like get, without counting (the worker re-checks a request that waited)."""
        hit = self.items.get(key)
        if hit is None or (self.ttl_s is not None and now - hit[0] > self.ttl_s):
            return None
        return hit[1]

    def put(self, key: Hashable, value: T, now: float) -> None:
        if self.size <= 0:
            return
        self.items[key] = (now, value)
        self.items.move_to_end(key)
        while len(self.items) > self.size:
            self.items.popitem(last=False)

    def __len__(self) -> int:
        return len(self.items)


class RateLimiter:
    """At most ``per_minute`` admissions in any 60 s window and ``per_session`` in all."""

    WINDOW = 60.0

    def __init__(self, per_minute: int, per_session: int) -> None:
        self.per_minute, self.per_session = per_minute, per_session
        self.times: deque[float] = deque()
        self.used = 0
        self.denied = {"rate_limited": 0, "budget_exhausted": 0}

    def check(self, now: float) -> str | None:
        """None if a request may go now, else why not; does not consume."""
        while self.times and now - self.times[0] >= self.WINDOW:
            self.times.popleft()
        if self.used >= self.per_session:
            return "budget_exhausted"
        if len(self.times) >= self.per_minute:
            return "rate_limited"
        return None

    def admit(self, now: float) -> str | None:
        """Consume one slot if allowed; else count the denial and say why."""
        why = self.check(now)
        if why is not None:
            self.denied[why] += 1
            return why
        self.times.append(now)
        self.used += 1
        return None

    @property
    def remaining(self) -> int:
        return max(0, self.per_session - self.used)


@dataclass
class _Pending(Generic[T]):
    item: T
    since: float


class Debouncer(Generic[T]):
    """Latest-wins slot: ``push`` replaces what is waiting; ``take`` once ``debounce_s`` passed quietly."""

    def __init__(self, debounce_s: float) -> None:
        self.debounce_s = debounce_s
        self.pending: _Pending[T] | None = None
        self.superseded = 0

    def push(self, item: T, now: float) -> None:
        if self.pending is not None:
            self.superseded += 1
        self.pending = _Pending(item, now)

    def push_back(self, item: T) -> None:
        """Return an item that was taken but not served (cancelled mid-flight), unless newer work waits."""
        if self.pending is None:
            self.pending = _Pending(item, float("-inf"))

    def due_in(self, now: float) -> float | None:
        """Seconds until the waiting item may go (0: now), or None if nothing waits."""
        if self.pending is None:
            return None
        return max(0.0, self.pending.since + self.debounce_s - now)

    def take(self, now: float) -> T | None:
        due = self.due_in(now)
        if due is None or due > 0:
            return None
        item = self.pending.item  # type: ignore[union-attr]
        self.pending = None
        return item


def backoff_delays(retries: int, base_s: float, cap_s: float) -> list[float]:
    """Sleeps before retry 1..retries: base, 2*base, 4*base, ... capped (deterministic: no jitter,
    a single daemon has no thundering herd to spread)."""
    return [min(cap_s, base_s * 2**k) for k in range(retries)]
