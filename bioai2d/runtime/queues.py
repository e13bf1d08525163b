"""Bounded edges feeding one inbox per node.

Each node reads one FIFO inbox, so messages from several edges are processed
in arrival order; every edge keeps its own count and capacity inside that
inbox, with a declared policy:

* ``lossless``: a producer waits (back-pressure) while the edge is full - the
  DSP chain and the recorder, where a lost block would corrupt state;
* ``drop_oldest``: the edge's oldest queued message is dropped and counted -
  for consumers where being current matters more than completeness.

End-of-stream markers bypass the capacity (they must always get through).
"""

from __future__ import annotations

import asyncio
from collections import deque
from time import perf_counter
from typing import Any, Callable

LOSSLESS = "lossless"
DROP_OLDEST = "drop_oldest"


class EndOfStream:
    """Sentinel: the producer of an edge is done."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "EOS"


EOS = EndOfStream()


class Inbox:
    """A node's input FIFO of ``(edge, message, enqueued_at)`` triples.

    ``last_wait`` is how long the message the last ``get()`` returned waited
    in the inbox (seconds; the per-stage queue-wait latency in the metrics).
    """

    __slots__ = ("items", "_nonempty", "last_wait")

    def __init__(self) -> None:
        self.items: deque[tuple["Edge", Any, float]] = deque()
        self._nonempty = asyncio.Event()
        self.last_wait = 0.0

    def __len__(self) -> int:
        return len(self.items)

    async def get(self) -> tuple["Edge", Any]:
        while not self.items:
            self._nonempty.clear()
            await self._nonempty.wait()
        edge, item, t_in = self.items.popleft()
        self.last_wait = perf_counter() - t_in
        edge.queued -= 1
        if edge._space is not None and edge.queued < edge.capacity:
            edge._space.set()
        return edge, item

    def _push(self, edge: "Edge", item: Any) -> None:
        self.items.append((edge, item, perf_counter()))
        edge.queued += 1
        self._nonempty.set()

    def _drop_oldest_of(self, edge: "Edge") -> Any:
        for i, (e, item, _) in enumerate(self.items):
            if e is edge:
                del self.items[i]
                edge.queued -= 1
                return item
        return None


class Edge:
    """One wire ``src.src_port -> dst.dst_port``, bounded, with a policy and counters."""

    __slots__ = (
        "src", "src_port", "dst", "dst_port", "topic", "policy", "capacity",
        "inbox", "queued", "drops", "sent", "active", "fused", "_space", "_on_put", "_on_drop",
    )

    def __init__(
        self,
        src: str,
        src_port: str,
        dst: str,
        dst_port: str,
        inbox: Inbox,
        policy: str = LOSSLESS,
        capacity: int = 64,
        on_put: Callable[[], None] | None = None,
        on_drop: Callable[[], None] | None = None,
    ) -> None:
        if policy not in (LOSSLESS, DROP_OLDEST):
            raise ValueError(f"unknown edge policy {policy!r}")
        self.src, self.src_port, self.dst, self.dst_port = src, src_port, dst, dst_port
        self.topic = src_port
        self.policy, self.capacity = policy, capacity
        self.inbox = inbox
        self.queued = 0
        self.drops = 0
        self.sent = 0
        self.active = True
        # The consumer's runtime node when the runtime runs it inline (fusion, runtime/engine.py), else None.
        self.fused: Any = None
        self._space: asyncio.Event | None = None
        self._on_put = on_put or (lambda: None)
        self._on_drop = on_drop or (lambda: None)

    def __repr__(self) -> str:
        return f"Edge({self.src}.{self.src_port} -> {self.dst}.{self.dst_port})"

    async def put(self, item: Any) -> None:
        if self.queued >= self.capacity:
            if self.policy == DROP_OLDEST:
                self.inbox._drop_oldest_of(self)
                self.drops += 1
                self._on_drop()
            else:
                if self._space is None:
                    self._space = asyncio.Event()
                while self.queued >= self.capacity:
                    self._space.clear()
                    await self._space.wait()
        self.sent += 1
        self._on_put()
        self.inbox._push(self, item)

    def put_eos(self) -> None:
        """End of stream: always accepted, whatever the capacity."""
        self._on_put()
        self.inbox._push(self, EOS)
