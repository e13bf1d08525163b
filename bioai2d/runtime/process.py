"""Turn a scene into a batch job: its source replaced by a replay, its sinks by one JSON-lines file.

``bioai2d process`` must produce the events the live scene would publish, so
the graph between source and sinks is kept exactly as configured; only the
I/O at both ends changes.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from .. import registry
from ..config import EdgeSpec, GraphConfig, NodeSpec
from ..errors import ConfigError, Problem
from ..stage import Sink, Source

REPLAY_PLUGIN = "replay"
JSONL_PLUGIN = "jsonl"
OUT_NODE = "_events"


def with_replay(config: GraphConfig, recording: str | Path, *, speed: float, block: float,
                loop: bool) -> GraphConfig:
    """The same graph with its one source replaced by a replay of ``recording``.

    A live source may publish ports a replay has no equivalent for (a serial
    source's `gap` events): those only fed sinks, so they are simply not
    published from a replay. A stage that computes from one cannot run."""
    file = str(config.path)
    sources = [s for s in config.nodes.values() if issubclass(s.cls, Source)]
    if len(sources) != 1:
        names = ", ".join(s.name for s in sources)
        raise ConfigError(Problem(file, 0, f"a replay needs exactly one source node to replace, found: {names or 'none'}"))
    src = sources[0]
    replay_cls = registry.load(REPLAY_PLUGIN)
    sink_names = {s.name for s in config.nodes.values() if issubclass(s.cls, Sink)}
    unreplayable = [e for e in config.out_edges(src.name) if e.src_port not in replay_cls.outputs]
    for e in unreplayable:
        if e.dst not in sink_names:
            raise ConfigError(
                Problem(file, e.line, f"source port {e.src_port!r} cannot be replayed (a replay provides: {', '.join(replay_cls.outputs)})")
            )
    params = replay_cls.Params.model_validate(
        {"path": str(Path(recording).resolve()), "speed": speed, "block": block, "loop": loop}
    )
    nodes = dict(config.nodes)
    nodes[src.name] = NodeSpec(src.name, REPLAY_PLUGIN, replay_cls, params, src.line)
    edges = [e for e in config.edges if e not in unreplayable]
    return replace(config, nodes=nodes, edges=edges)


def for_processing(
    config: GraphConfig, recording: str | Path, out: str | Path, block: float = 0.1
) -> GraphConfig:
    """The same graph, fed by ``recording`` as fast as possible, writing ``out``."""
    config = with_replay(config, recording, speed=0.0, block=block, loop=False)
    nodes = dict(config.nodes)
    sink_names = {s.name for s in config.nodes.values() if issubclass(s.cls, Sink)}

    kept_edges: list[EdgeSpec] = []
    published: list[EdgeSpec] = []
    seen: set[tuple[str, str]] = set()
    for e in config.edges:
        if e.dst in sink_names:
            if (e.src, e.src_port) not in seen:
                seen.add((e.src, e.src_port))
                published.append(e)
        else:
            kept_edges.append(e)
    for name in sink_names:
        del nodes[name]
    jsonl_cls = registry.load(JSONL_PLUGIN)
    jparams = jsonl_cls.Params.model_validate({"path": str(Path(out).resolve())})
    nodes[OUT_NODE] = NodeSpec(OUT_NODE, JSONL_PLUGIN, jsonl_cls, jparams, 0)
    in_port = next(iter(jsonl_cls.inputs))
    for e in published:
        kept_edges.append(replace(e, dst=OUT_NODE, dst_port=in_port, policy="lossless"))
    # The config's topological order minus the sinks, then the one output sink.
    order = [n for n in config.order if n not in sink_names] + [OUT_NODE]
    # Everything published must be computed in a batch run: no client decides.
    runtime = config.runtime.model_copy(update={"watch": False})
    return GraphConfig(path=config.path, nodes=nodes, edges=kept_edges, runtime=runtime, order=order,
                       profile=config.profile)
