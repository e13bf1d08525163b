"""The one live scene the end-to-end tests run, written as YAML text.

replay → bandpass → spike_detector → locator → a sink (by default a websocket
on a free port that writes the port it took into ``ws.port``). The text keeps
flow style (``params: {order: 4}``) because tests edit it in place to trigger
hot reloads and invalid configs.
"""

from __future__ import annotations

import textwrap
from pathlib import Path

WEBSOCKET_SINK = """\
ws:
  plugin: websocket
  inputs: {{events: [{events}]}}
  params: {{port: 0, port_file: ws.port}}
"""


def replay_scene_text(csv: Path | str, *, speed: float = 1.0, loop: bool = True, order: int = 4,
                      events: tuple[str, ...] = ("locator.touch",), sink: str = WEBSOCKET_SINK,
                      extra_nodes: str = "", runtime: str = "") -> str:
    """The scene as text. ``sink`` and ``extra_nodes`` are node YAML at column 0
    (``sink`` may use ``{events}``); ``runtime`` is the body of a ``runtime:``
    mapping in flow style, e.g. ``"watch: false"``."""
    head = textwrap.dedent(f"""\
        nodes:
          source:
            plugin: replay
            params: {{path: {csv}, speed: {speed}, loop: {str(loop).lower()}, block: 0.01}}
          filter:
            plugin: bandpass
            inputs: {{samples: source.samples}}
            params: {{order: {order}}}
          spikes:
            plugin: spike_detector
            inputs: {{samples: filter.filtered}}
          locator:
            plugin: locator
            inputs: {{spike: spikes.spike}}
        """)
    nodes = textwrap.dedent(sink).format(events=", ".join(events)) + textwrap.dedent(extra_nodes)
    text = head + textwrap.indent(nodes, "  ")
    if runtime:
        text += f"runtime: {{{runtime}}}\n"
    return text


def write_replay_scene(path: Path, csv: Path | str, **kw) -> Path:
    path.write_text(replay_scene_text(csv, **kw))
    return path


def touchpad_process(repo: Path, tmp_path: Path, name: str, *, duration: float, seed: int, block: float,
                     start: float = 0.0, check=None, **runtime):
    """``configs/touchpad.yaml`` in process mode over a generated demo session, with the
    given ``runtime`` options: (the events file's text, the finished Runtime).
    ``check(rt)`` runs after build, before the run (e.g. to look at what an option set)."""
    import asyncio
    import dataclasses

    from bioai2d.config import load_config
    from bioai2d.recording import write_recording
    from bioai2d.runtime import Runtime, for_processing
    from bioai2d.sensor.demo_recording import generate

    path = tmp_path / "rec.mcap"
    if not path.exists():
        rec = generate(duration=duration, seed=seed, start=start)
        write_recording(path, rec.samples, rec.rate)
    events = tmp_path / f"events_{name}.jsonl"
    cfg = for_processing(load_config(repo / "configs" / "touchpad.yaml"), path, events, block=block)
    cfg = dataclasses.replace(cfg, runtime=cfg.runtime.model_copy(update=runtime))
    rt = Runtime(cfg)
    rt.build()
    if check is not None:
        check(rt)
    asyncio.run(rt.run())
    return events.read_text(), rt
