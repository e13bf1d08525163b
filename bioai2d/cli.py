"""The one ``bioai2d`` command.

Exit codes: 0 success; 2 a user mistake (config, recording, flag), printed as
one ``FILE:LINE: message`` line per problem, never a traceback; 1 a failure at
run time; 130 a forced stop (second signal).
"""

from __future__ import annotations

import argparse
import asyncio
import importlib
import json
import logging
import os
import signal
import sys
from pathlib import Path

from . import __version__, registry
from .config import GraphConfig, describe_plugin, load_config
from .errors import Bioai2dError, PluginError, UserError

log = logging.getLogger("bioai2d")


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE",
        help="override a node's param (YAML-typed value); may repeat",
    )


#: Further subcommands, each in its own module (imported only when listed or
#: run) exposing ``HELP``, ``add_arguments(parser)`` and ``run(args) -> int``.
#: A user mistake raises UserError there, like everywhere else.
COMMANDS: dict[str, str] = {
    "record": "bioai2d.record_cmd",
    "convert": "bioai2d.convert_cmd",
    "emulate-device": "bioai2d.emulate",
    "simulate": "bioai2d.simulate_cmd",
    "agent": "bioai2d.agent.command",
    "calibrate": "bioai2d.calibrate_cmd",
    "train": "bioai2d.train_cmd",
    "eval": "bioai2d.eval_cmd",
    "collect": "bioai2d.collect_cmd",
}


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="bioai2d", description="Daemon for the BioAI2 hairy triboelectric touch pad.")
    ap.add_argument("--version", action="version", version=f"bioai2d {__version__}")
    ap.add_argument("--log-level", default=os.environ.get("BIOAI2D_LOG", "INFO"), help="DEBUG, INFO, WARNING, ...")
    sub = ap.add_subparsers(dest="cmd", required=True, metavar="COMMAND")

    p = sub.add_parser("run", help="run the daemon on a scene config")
    p.add_argument("config")
    _add_set(p)

    p = sub.add_parser("process", help="run a scene over a recording as fast as possible, writing events as JSON lines")
    p.add_argument("config")
    p.add_argument("--input", required=True, metavar="RECORDING")
    p.add_argument("--out", required=True, metavar="EVENTS.jsonl")
    p.add_argument("--block", type=float, default=0.1, help="replay block in seconds (results do not depend on it)")
    _add_set(p)

    p = sub.add_parser("validate", help="check a config; exit 2 with FILE:LINE: messages if invalid")
    p.add_argument("config")
    _add_set(p)

    p = sub.add_parser("bench", help="benchmarks: scenes, latency, cpu, pareto, all, ... (docs/bench.md)", add_help=False)
    p.add_argument("rest", nargs=argparse.REMAINDER)

    p = sub.add_parser("plugins", help="list the installed stages, their ports and parameter schema")
    p.add_argument("--json", action="store_true", help="machine-readable output")

    for name, module in COMMANDS.items():
        mod = importlib.import_module(module)
        mod.add_arguments(sub.add_parser(name, help=mod.HELP))
    return ap


# --------------------------------------------------------------------- daemon


async def _serve(config: GraphConfig, overrides: list[str]) -> int:
    from .runtime import Runtime
    from .service import ServiceHooks

    rt = Runtime(config)
    rt.build()
    # systemd's notify protocol, watchdog, stats events and the metrics endpoint (bioai2d.service).
    svc = ServiceHooks(rt)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    signals = {"count": 0}
    background: set[asyncio.Task] = set()  # the loop keeps only weak references to tasks

    def on_stop(signame: str) -> None:
        signals["count"] += 1
        if signals["count"] > 1:
            log.warning("second %s: forcing exit", signame)
            os._exit(130)
        log.info("%s: shutting down", signame)
        svc.stopping()
        stop.set()

    async def reload_from_file(reason: str) -> None:
        if stop.is_set():
            return
        svc.reloading(reason)
        try:
            new = load_config(config.path, overrides)
        except UserError as exc:
            rt.report("", "reload_failed", reason=reason, error=str(exc))
            svc.reloaded(False, str(exc))
            return
        ok = await rt.reload(new)
        failed = next((s for s in reversed(rt.status_history) if s.kind == "reload_failed"), None)
        svc.reloaded(ok, None if ok or failed is None else str(failed.detail.get("error", "")))

    def on_hup() -> None:
        task = asyncio.ensure_future(reload_from_file("SIGHUP"))
        background.add(task)
        task.add_done_callback(background.discard)

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_stop, sig.name)
    loop.add_signal_handler(signal.SIGHUP, on_hup)

    async def watch() -> None:
        path = Path(config.path)
        try:
            last = path.stat().st_mtime_ns
        except OSError:
            last = 0
        while True:
            await asyncio.sleep(rt.config.runtime.watch_interval)
            try:
                now = path.stat().st_mtime_ns
            except OSError:
                continue
            if now != last:
                last = now
                await reload_from_file("file changed")

    await rt.start()
    try:
        await svc.started()  # READY=1: every sink started, every stage's task running
    except BaseException:
        await rt.stop()
        await svc.close()
        raise
    watcher = asyncio.create_task(watch()) if config.runtime.watch else None
    done = asyncio.create_task(rt.wait())
    stopper = asyncio.create_task(stop.wait())
    await asyncio.wait([done, stopper], return_when=asyncio.FIRST_COMPLETED)
    if not stop.is_set():
        svc.stopping()  # the sources ran out (or a stage failed): stopping on our own
    if watcher:
        watcher.cancel()
    stopper.cancel()
    if background:  # a reload in progress finishes first (bounded by its drain timeout)
        await asyncio.wait(list(background), timeout=rt.config.runtime.drain_timeout + 1.0)
    await rt.stop()
    await svc.close()
    if done.done() and not done.cancelled() and done.exception():
        raise done.exception()  # type: ignore[misc]
    done.cancel()
    return 0


async def _process(config: GraphConfig) -> int:
    from .runtime import Runtime

    rt = Runtime(config, stop_on_config_error=True)
    rt.build()
    await rt.run()
    return 0


# ----------------------------------------------------------------------- main


def _plugins(as_json: bool) -> int:
    out = []
    for name in sorted(registry.available()):
        try:
            out.append(describe_plugin(name))
        except PluginError as exc:
            out.append({"name": name, "error": str(exc)})
    if as_json:
        print(json.dumps(out, indent=2))
        return 0
    for d in out:
        if "error" in d:
            print(f"{d['name']}: BROKEN: {d['error']}\n")
            continue
        print(f"{d['name']} ({d['kind']}): {d['description']}")
        for label in ("inputs", "outputs"):
            if d[label]:
                print(f"  {label}: " + ", ".join(f"{p}: {t}" for p, t in d[label].items()))
        props = d["params"].get("properties", {})
        for pname, schema in props.items():
            typ = schema.get("type") or " | ".join(
                str(s.get("type", s.get("const", "?"))) for s in schema.get("anyOf", schema.get("enum", []) and [])
            ) or ("enum " + str(schema.get("enum")) if "enum" in schema else "any")
            default = f" = {schema['default']!r}" if "default" in schema else ""
            desc = f"  # {schema['description']}" if "description" in schema else ""
            print(f"  param {pname}: {typ}{default}{desc}")
        print()
    return 0


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args, extra = ap.parse_known_args(argv)
    if args.cmd == "bench":
        # `bench` hands everything on to its own parser; argparse's REMAINDER
        # leaves out a first word that looks like an option (`bench -h`)
        args.rest = extra + args.rest
    elif extra:
        ap.parse_args(argv)  # the usual error for an unknown argument
    logging.basicConfig(
        level=getattr(logging, str(args.log_level).upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        if args.cmd == "plugins":
            return _plugins(args.json)
        if args.cmd == "bench":
            from . import bench

            return bench.main(args.rest)
        if args.cmd in COMMANDS:
            return int(importlib.import_module(COMMANDS[args.cmd]).run(args))
        config = load_config(args.config, args.overrides)
        if args.cmd == "validate":
            print(f"{args.config}: ok ({len(config.nodes)} nodes, {len(config.edges)} edges)")
            return 0
        if args.cmd == "run":
            return asyncio.run(_serve(config, args.overrides))
        if args.cmd == "process":
            from .runtime import for_processing

            return asyncio.run(_process(for_processing(config, args.input, args.out, args.block)))
    except UserError as exc:
        for p in exc.problems:
            print(str(p), file=sys.stderr)
        return 2
    except Bioai2dError as exc:
        print(f"bioai2d: {exc}", file=sys.stderr)
        return 2 if isinstance(exc, PluginError) else 1
    except KeyboardInterrupt:
        return 130
    return 0


if __name__ == "__main__":
    sys.exit(main())
