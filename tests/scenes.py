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
