"""The websocket sink under test: a sink on a free loopback port, with the
reports and demand calls it makes recorded (``Harness``), made by the
``make_sink`` fixture (registered in conftest.py) and stopped after the test."""

from __future__ import annotations

import asyncio
from dataclasses import dataclass, field
from typing import Any

import pytest

from bioai2d.stage import StageContext
from bioai2d_plugins.websocket import WebsocketSink


@dataclass
class Harness:
    sink: WebsocketSink
    reports: list[tuple[str, dict[str, Any]]] = field(default_factory=list)
    demand_calls: list[int] = field(default_factory=list)

    @property
    def port(self) -> int:
        return self.sink.address[1]

    @property
    def url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/"

    def kinds(self) -> list[str]:
        return [k for k, _ in self.reports]


@pytest.fixture
async def make_sink(tmp_path):
    made: list[WebsocketSink] = []

    async def make(start: bool = True, **params: Any) -> Harness:
        params.setdefault("port", 0)
        h = Harness(sink=None)  # type: ignore[arg-type]
        ctx = StageContext(
            node="ws",
            config_dir=tmp_path,
            topics=["touch", "spike"],
            demand_changed=lambda: h.demand_calls.append(1),
            report=lambda kind, **detail: h.reports.append((kind, detail)),
        )
        h.sink = WebsocketSink(WebsocketSink.Params(**params), ctx)
        h.sink.prepare()
        if start:
            await h.sink.start()
            made.append(h.sink)
        return h

    yield make
    for sink in made:
        await asyncio.wait_for(sink.stop(), 30)
