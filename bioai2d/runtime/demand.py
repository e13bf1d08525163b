"""Demand: which stages must run, as a pure function of the wiring and the sinks' wishes.

An edge is *active* when its consumer needs it: a sink that currently wants
the edge's topic, or a transform that is itself active. A transform is active
when at least one of its outgoing edges is. Sources always run (they are I/O),
but feed only their active edges. Computed from the sinks backwards over the
topological order, so one pass suffices.
"""

from __future__ import annotations

from typing import Iterable, Protocol


class _EdgeLike(Protocol):
    src: str
    dst: str
    topic: str


def compute_demand(
    order: list[str],
    kinds: dict[str, str],
    edges: Iterable[_EdgeLike],
    sink_demand: dict[str, set[str] | None],
    prune: bool = True,
) -> tuple[set[str], set[int]]:
    """Return (active node names, ids of active edges).

    ``sink_demand[name]`` is the set of topics a sink wants (``None`` = all).
    With ``prune=False`` everything is active (for measuring what pruning saves).
    """
    edges = list(edges)
    if not prune:
        return set(order), {id(e) for e in edges}
    out_edges: dict[str, list[_EdgeLike]] = {n: [] for n in order}
    for e in edges:
        out_edges[e.src].append(e)
    active_nodes: set[str] = set()
    active_edges: set[int] = set()
    for name in reversed(order):
        kind = kinds[name]
        if kind == "sink":
            active_nodes.add(name)
            continue
        for e in out_edges[name]:
            dkind = kinds[e.dst]
            if dkind == "sink":
                want = sink_demand.get(e.dst)
                needed = want is None or e.topic in want
            else:
                needed = e.dst in active_nodes
            if needed:
                active_edges.add(id(e))
        if kind == "source" or any(id(e) in active_edges for e in out_edges[name]):
            active_nodes.add(name)
    return active_nodes, active_edges
