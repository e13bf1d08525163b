"""``bioai2d agent``: try the agent outside the daemon - list the actions, print a prompt, ask once.

    bioai2d agent actions [--json]                     # the action vocabulary, one id a line
    bioai2d agent prompt CONFIG --gesture stroke --emotion negative
    bioai2d agent ask CONFIG --gesture stroke --emotion negative [--set agent.backend=openai]

``prompt`` and ``ask`` use the scene's agent node (``--node``, default
``agent``): its context and backend, exactly as the daemon would. ``ask``
makes one call (with the backend's timeout and retries) and prints the
validated reply, the latency and, if the backend could not answer, why and
what the rules backend said instead; it is the quickest check of an API key
or a local llama.cpp/Ollama server.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import time

from ..errors import ConfigError, Problem

HELP = "the affective agent: list its actions, show its prompt, ask its backend once"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="agent_cmd", required=True, metavar="ACTION")
    a = sub.add_parser("actions", help="list the action vocabulary")
    a.add_argument("--json", action="store_true", help="one JSON object per action")
    for name, text in (("prompt", "print the prompt for a cue"), ("ask", "ask the scene's backend once")):
        q = sub.add_parser(name, help=text)
        q.add_argument("config")
        q.add_argument("--node", default="agent", help="the agent node's name (default: agent)")
        q.add_argument("--gesture", default="", help="touch, pat, stroke, slap, push, tickle, press, knock")
        q.add_argument("--emotion", default="", help="positive, neutral, negative")
        q.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE")


def run(args: argparse.Namespace) -> int:
    if args.agent_cmd == "actions":
        from . import vocabulary

        for a in vocabulary.vocabulary():
            print(json.dumps({"id": a.id, **a.components(), "description": a.describe()}) if args.json else a.id)
        return 0
    stage = _stage(args)
    from .backend import BackendError, Request
    from .cue import Cue
    from .prompt import build_messages, prompt_size

    cue = Cue(args.gesture, args.emotion)
    if args.agent_cmd == "prompt":
        msgs = build_messages(stage.context, cue)
        for m in msgs:
            print(f"--- {m['role']}\n{m['content']}")
        print(f"--- size: {json.dumps(prompt_size(msgs))}")
        return 0

    async def ask() -> dict:
        req = Request(stage.context, cue)
        backend = stage.backend
        out: dict = {"backend": backend.name, **backend.describe()}
        t0 = time.perf_counter()
        try:
            if backend.local:
                reply = backend.answer_now(req)
            else:
                if stage.down:
                    raise BackendError(stage.down_message, stage.down)
                await backend.start()
                reply = await backend.answer(req)
        except BackendError as exc:
            out.update(fallback=exc.reason, error=str(exc), attempts=exc.attempts)
            reply = stage.rules.answer_now(req)
            out["backend"] = stage.rules.name
        out["latency_s"] = round(time.perf_counter() - t0, 4)
        out["reply"] = reply.model_dump(mode="json")
        out["action_id"] = reply.action.spec().id
        if getattr(backend, "stats", None):
            out["stats"] = backend.stats
        return out

    print(json.dumps(asyncio.run(ask()), indent=2))
    return 0


def _stage(args: argparse.Namespace):
    from ..config import load_config
    from ..stage import StageContext

    config = load_config(args.config, args.overrides)
    spec = config.nodes.get(args.node)
    if spec is None or spec.cls.__name__ != "AffectiveAgent":
        agents = [n for n, s in config.nodes.items() if s.plugin == "agent"]
        raise ConfigError(Problem(str(config.path), 0, f"no agent node {args.node!r} (agent nodes: {', '.join(agents) or 'none'})"))
    import logging

    stage = spec.cls(spec.params, StageContext(node=spec.name, config_dir=config.config_dir, log=logging.getLogger(f"bioai2d.{spec.name}")))
    stage.prepare()
    return stage
