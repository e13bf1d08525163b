"""Small stages for runtime tests: deterministic, counting their calls."""

from __future__ import annotations

import asyncio
from typing import ClassVar

import numpy as np

from bioai2d import registry
from bioai2d.messages import Message, SampleBlock
from bioai2d.stage import Sink, Source, StageParams, Transform


class RampSource(Source):
    """Emits ``blocks`` blocks of ``n`` samples whose values are their sample index."""

    outputs = {"samples": SampleBlock}

    class Params(StageParams):
        blocks: int = 10
        n: int = 4
        channels: int = 4
        rate: float = 1000.0
        # Wait this long between blocks (lets tests act mid-stream).
        pause: float = 0.0

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.next_block = 0

    async def run(self, emit):
        p = self.params
        while self.next_block < p.blocks:
            k = self.next_block
            idx = np.arange(k * p.n, (k + 1) * p.n, dtype=np.float64)
            data = np.repeat(idx[:, None], p.channels, axis=1)
            await emit("samples", SampleBlock(k * p.n, p.rate, data=data))
            self.next_block = k + 1
            await asyncio.sleep(p.pause)

    def state(self):
        return self.next_block

    def restore(self, state):
        self.next_block = state


class Affine(Transform):
    """y = gain * x + offset + (blocks seen so far): the count is state, so a swap
    that failed to hand it over would show in the output."""

    inputs = {"samples": SampleBlock}
    outputs = {"out": SampleBlock}
    calls: ClassVar[int] = 0

    class Params(StageParams):
        gain: float = 1.0
        offset: float = 0.0
        fail_every: int = 0  # raise on every Nth call (supervision tests)

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.n_calls = 0

    def process(self, port, msg):
        type(self).calls += 1
        self.n_calls += 1
        if self.params.fail_every and self.n_calls % self.params.fail_every == 0:
            raise RuntimeError(f"boom at block {msg.index}")
        y = msg.data * self.params.gain + self.params.offset + self.n_calls
        yield "out", SampleBlock(msg.index, msg.rate, data=y)

    def state(self):
        return self.n_calls

    def restore(self, state):
        self.n_calls = state


class Collect(Sink):
    """Keeps everything it consumes; its demand can be set from the test."""

    inputs = {"events": Message}
    wants_status = True
    instances: ClassVar[dict[str, "Collect"]] = {}

    class Params(StageParams):
        delay: float = 0.0

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.got: list[tuple[str, Message]] = []
        self.status: list[Message] = []
        self.want: set[str] | None = None
        Collect.instances[ctx.node] = self

    def demand(self):
        return self.want

    def set_demand(self, want):
        self.want = want
        self.ctx.demand_changed()

    async def consume(self, port, topic, msg):
        if self.params.delay:
            await asyncio.sleep(self.params.delay)
        self.got.append((topic, msg))

    def publish_status(self, msg):
        self.status.append(msg)


def register_all() -> None:
    registry.register("t_ramp", RampSource)
    registry.register("t_affine", Affine)
    # The same class under another name: a reload to it replaces the instance
    # (with state handed over) even when the params are identical.
    registry.register("t_affine_alias", Affine)
    registry.register("t_collect", Collect)


class SpikeCount(Transform):
    """Takes spikes (for port-type checks in config tests)."""

    from bioai2d.messages import Spike as _Spike

    inputs = {"spike": _Spike}
    outputs = {"count": _Spike}

    class Params(StageParams):
        pass

    def process(self, port, msg):
        yield "count", msg


registry.register("t_spikecount", SpikeCount)


class SplitSource(Source):
    """Emits a fixed array in blocks whose sizes cycle through ``splits``."""

    outputs = {"samples": SampleBlock}
    arrays: ClassVar[dict[str, np.ndarray]] = {}

    class Params(StageParams):
        key: str
        rate: float = 10000.0
        splits: list[int] = [100]

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.pos = 0

    async def run(self, emit):
        data = SplitSource.arrays[self.params.key]
        k = 0
        while self.pos < len(data):
            n = self.params.splits[k % len(self.params.splits)]
            k += 1
            block = data[self.pos:self.pos + n]
            await emit("samples", SampleBlock(self.pos, self.params.rate, data=block))
            self.pos += len(block)
            if k % 256 == 0:
                await asyncio.sleep(0)

    def state(self):
        return self.pos

    def restore(self, state):
        self.pos = state


registry.register("t_split", SplitSource)


#: A graph whose ``bad`` stage raises on every 4th block beside a ``good`` twin: the
#: supervision tests (tests/test_runtime.py, and fused in tests/test_runtime_fusion.py).
FAILING_SCENE = """
nodes:
  source: {plugin: t_ramp, params: {blocks: 30}}
  bad: {plugin: t_affine, inputs: {samples: source.samples}, params: {fail_every: 4}}
  good: {plugin: t_affine, inputs: {samples: source.samples}}
  sink: {plugin: t_collect, inputs: {events: [bad.out, good.out]}}
runtime: {backoff_initial: 0.01, backoff_max: 0.04}
"""
