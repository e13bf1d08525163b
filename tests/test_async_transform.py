"""The AsyncTransform contract extension: a transform's async side, run and supervised by the runtime.

``process()`` stays synchronous; ``run(emit)`` publishes later. The runtime
must deliver the side's output before end of stream, restart a failing side,
and cancel/restart it on hot-swap without losing the work ``state()`` hands over.
"""

from __future__ import annotations

import asyncio
import textwrap
from collections import deque
from typing import ClassVar

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.messages import SampleBlock
from bioai2d.runtime import Runtime
from bioai2d.stage import AsyncTransform, StageParams
from stages import Collect


class Later(AsyncTransform):
    """Echoes each block from its async side, after a yield to the loop (an 'I/O wait')."""

    inputs = {"samples": SampleBlock}
    outputs = {"out": SampleBlock}
    runs: ClassVar[int] = 0

    class Params(StageParams):
        tag: int = 0
        fail_run_at: int = 0  # the side raises when it is about to emit block #n (counted per class)
        fail_process_at: int = -1

    emitted: ClassVar[int] = 0

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.q: deque[SampleBlock] = deque()
        self.wake = asyncio.Event()
        self.closing = False

    def process(self, port, msg):
        if msg.index // 4 == self.params.fail_process_at:
            raise RuntimeError("process boom")
        self.q.append(msg)
        self.wake.set()
        return ()

    def flush(self):
        self.closing = True
        self.wake.set()
        return ()

    async def run(self, emit):
        type(self).runs += 1
        while True:
            while not self.q:
                if self.closing:
                    return
                self.wake.clear()
                await self.wake.wait()
            msg = self.q[0]
            await asyncio.sleep(0)
            if self.params.fail_run_at and type(self).emitted == self.params.fail_run_at:
                type(self).emitted += 1  # fail once
                raise RuntimeError("side boom")
            await emit("out", msg)
            self.q.popleft()  # delivered only once emit returned: a cancel in between resends it
            type(self).emitted += 1

    def state(self):
        return list(self.q)

    def restore(self, state):
        self.q.extend(state)
        self.wake.set()


registry.register("t_later", Later)
registry.register("t_later_alias", Later)

GRAPH = """
nodes:
  source: {plugin: t_ramp, params: {blocks: %(blocks)d, pause: %(pause)s}}
  f: {plugin: %(plugin)s, inputs: {samples: source.samples}, params: {%(params)s}}
  sink: {plugin: t_collect, inputs: {events: f.out}}
runtime: {backoff_initial: 0.01, backoff_max: 0.02}
"""


def cfg(tmp_path, name="g.yaml", blocks=30, pause=0.0, plugin="t_later", params=""):
    p = tmp_path / name
    p.write_text(textwrap.dedent(GRAPH % {"blocks": blocks, "pause": pause, "plugin": plugin, "params": params}))
    return load_config(p)


def indices(sink):
    return [m.index for _, m in sink.got]


async def test_side_output_arrives_in_order_before_end_of_stream(tmp_path):
    Later.emitted = 0
    rt = Runtime(cfg(tmp_path))
    rt.build()
    await rt.run()
    sink = Collect.instances["sink"]
    assert indices(sink) == [4 * k for k in range(30)]
    assert rt.nodes["f"].side is None  # stopped with the node


async def test_a_failing_side_is_reported_and_restarted(tmp_path):
    Later.emitted = 0
    rt = Runtime(cfg(tmp_path, pause=0.005, params="fail_run_at: 5"))
    rt.build()
    await rt.run()
    sink = Collect.instances["sink"]
    assert any(s.kind == "error" and "side boom" in s.detail["error"] for s in sink.status)
    assert any(s.kind == "restart" and s.node == "f" for s in sink.status)
    got = indices(sink)
    # blocks queued in the failed instance are lost with it (like a failing
    # transform's message); the fresh instance serves everything after
    assert got[:5] == [0, 4, 8, 12, 16] and got[-1] == 4 * 29 and got == sorted(got) and len(got) < 30


async def test_a_failing_process_restarts_the_side_on_the_fresh_instance(tmp_path):
    Later.emitted = 0
    rt = Runtime(cfg(tmp_path, params="fail_process_at: 3"))
    rt.build()
    runs = Later.runs
    await rt.run()
    sink = Collect.instances["sink"]
    got = indices(sink)
    assert 12 not in got and got[-1] == 4 * 29  # the failing block dropped, the rest served
    assert Later.runs == runs + 2  # the first side, then the fresh instance's


async def test_hot_swap_cancels_the_side_and_the_successor_redoes_pending_work(tmp_path):
    Later.emitted = 0
    rt = Runtime(cfg(tmp_path, "a.yaml", blocks=60, pause=0.002))
    rt.build()
    sink = Collect.instances["sink"]
    task = asyncio.create_task(rt.run())
    while len(sink.got) < 20:
        await asyncio.sleep(0.002)
    # a different plugin name for the same class: a fresh instance, restored from state()
    assert await rt.reload(cfg(tmp_path, "b.yaml", blocks=60, pause=0.002, plugin="t_later_alias", params="tag: 1"))
    while len(sink.got) < 40:
        await asyncio.sleep(0.002)
    assert await rt.reload(cfg(tmp_path, "c.yaml", blocks=60, pause=0.002, plugin="t_later_alias", params="tag: 1"))
    await task
    assert indices(sink) == [4 * k for k in range(60)]  # nothing lost, nothing twice
