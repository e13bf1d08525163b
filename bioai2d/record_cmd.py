"""``bioai2d record CONFIG --out REC``: run a scene with a recorder attached.

The scene runs as ``bioai2d run`` would (its sinks included), plus one
``recorder`` node wired, losslessly, to the source's sample output and to every
topic the scene publishes (whatever feeds one of its sinks). It ends after
``--duration`` seconds of samples, when the source is exhausted, or on
SIGINT/SIGTERM; in each case the recording is closed properly.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
from pathlib import Path

from . import registry
from .config import EdgeSpec, GraphConfig, NodeSpec, load_config
from .errors import ConfigError, Problem, UserError
from .messages import SampleBlock
from .stage import Sink, Source

HELP = "run a scene and record its samples and published events into a native recording (.mcap)"
RECORDER_PLUGIN = "recorder"
NODE = "_recorder"
log = logging.getLogger("bioai2d")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config")
    p.add_argument("--out", required=True, metavar="REC.mcap", help="the recording to write")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="seconds of samples to record (default: until the source ends or Ctrl-C)")
    p.add_argument("--force", action="store_true", help="replace REC if it exists")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE",
                   help="override a node's param (YAML-typed value); may repeat")


def for_recording(config: GraphConfig, out: str | Path, duration: float | None = None,
                  if_exists: str = "error", status: bool = False) -> GraphConfig:
    """The same graph plus a recorder on the source's samples and on every published topic
    (and with ``status``, the runtime's status messages)."""
    file = str(config.path)
    sources = [s for s in config.nodes.values() if issubclass(s.cls, Source)]
    if len(sources) != 1:
        names = ", ".join(s.name for s in sources)
        raise ConfigError(Problem(file, 0, f"record needs exactly one source node, found: {names or 'none'}"))
    src = sources[0]
    ports = [p for p, t in src.cls.outputs.items() if issubclass(t, SampleBlock)]
    if not ports:
        raise ConfigError(Problem(file, src.line, f"source {src.name!r} has no sample output to record"))
    cls = registry.load(RECORDER_PLUGIN)
    params = {"path": str(Path(out).resolve()), "if_exists": if_exists, "samples_topic": ports[0], "status": status}
    if duration is not None:
        params["duration"] = duration
    try:
        rparams = cls.Params.model_validate(params)
    except Exception as exc:
        raise UserError(Problem("--out/--duration", 0, str(exc).replace("\n", " "))) from None
    name = NODE
    while name in config.nodes:
        name += "_"
    nodes = dict(config.nodes)
    nodes[name] = NodeSpec(name, RECORDER_PLUGIN, cls, rparams, 0)
    cap = config.runtime.queue_capacity
    wanted: list[tuple[str, str]] = [(src.name, ports[0])]
    sinks = {s.name for s in config.nodes.values() if issubclass(s.cls, Sink)}
    for e in config.edges:
        if e.dst in sinks and (e.src, e.src_port) not in wanted:
            wanted.append((e.src, e.src_port))
    in_port = next(iter(cls.inputs))
    edges = list(config.edges) + [EdgeSpec(s, p, name, in_port, "lossless", cap, 0) for s, p in wanted]
    return GraphConfig(path=config.path, nodes=nodes, edges=edges, runtime=config.runtime,
                       order=[*config.order, name])


async def record(graph: GraphConfig) -> int:
    from .runtime import Runtime

    rt = Runtime(graph)
    rt.build()
    node = next(n for n in graph.order if n.startswith(NODE))
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    await rt.start()
    done = asyncio.create_task(rt.wait())
    try:
        while not (done.done() or stop.is_set() or rt.nodes[node].stage.done.is_set()):
            # The recorder may be replaced after a failure: ask whichever instance is current.
            await asyncio.wait([done], timeout=0.05)
    finally:
        await rt.stop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(sig)
    if done.done() and not done.cancelled() and done.exception():
        raise done.exception()  # type: ignore[misc]
    done.cancel()
    rec = rt.nodes[node].stage
    for p in rec.paths:
        print(p)
    log.info("recorded %d samples and %d events into %s%s", rec.samples, rec.events,
             ", ".join(map(str, rec.paths)) or "nothing", f"; dropped {rec.dropped}" if rec.dropped else "")
    return 1 if rec.dead or not rec.paths else 0


def run(args: argparse.Namespace) -> int:
    config = load_config(args.config, args.overrides)
    if args.duration is not None and not args.duration > 0:
        raise UserError(Problem("--duration", 0, f"must be a positive number of seconds, got {args.duration}"))
    out = Path(args.out)
    if out.exists() and not args.force:
        raise UserError.at(out, 0, "already exists (use --force to replace it)")
    # A recorder restarted within this run never replaces its own file: it numbers a new segment.
    graph = for_recording(config, out, args.duration, "number")
    if out.exists():  # --force, and the scene is valid: now the old recording may go
        try:
            out.unlink()
        except OSError as exc:
            raise UserError.at(out, 0, f"cannot replace: {exc.strerror or exc}") from None
    return asyncio.run(record(graph))
