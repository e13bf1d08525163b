"""Fusion (bioai2d/runtime/engine.py): a transform fed by one producer, and a non-blocking sink,
run inline in the producer's task - with the same results, stats, supervision, demand,
hot-swap and end-of-stream ordering as behind a queue."""

from __future__ import annotations

import asyncio
import dataclasses
import textwrap
from typing import ClassVar

import numpy as np

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.messages import Message, SampleBlock
from bioai2d.runtime import Runtime
from bioai2d.stage import AsyncTransform, Sink, StageParams, Transform
from stages import FAILING_SCENE, Affine, Collect  # noqa: F401


class Tail(Transform):
    """Passes blocks through; at end of stream emits one more block (index 10**6)."""

    inputs = {"samples": SampleBlock}
    outputs = {"out": SampleBlock}

    class Params(StageParams):
        pass

    def process(self, port, msg):
        return [("out", msg)]

    def flush(self):
        return [("out", SampleBlock(10**6, 1000.0, data=np.zeros((1, 4))))]


class Offloaded(Affine):
    offload = True


class Later(AsyncTransform):
    inputs = {"samples": SampleBlock}
    outputs = {"out": SampleBlock}

    class Params(StageParams):
        pass

    def process(self, port, msg):
        return [("out", msg)]


class FastCollect(Sink):
    """A sink declaring a consume that never waits; ``suspend`` makes it wait anyway
    (on every call), to check order and exclusion when a declaration is wrong."""

    inputs = {"events": Message}
    nonblocking = True
    instances: ClassVar[dict[str, "FastCollect"]] = {}

    class Params(StageParams):
        suspend: bool = False

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        self.got: list[tuple[str, int]] = []
        self.inside = 0
        self.most_inside = 0
        FastCollect.instances[ctx.node] = self

    async def consume(self, port, topic, msg):
        self.inside += 1
        self.most_inside = max(self.most_inside, self.inside)
        try:
            if self.params.suspend:
                await asyncio.sleep(0)
            self.got.append((topic, msg.index))
        finally:
            self.inside -= 1


class Waits(Transform):
    """Passes blocks through; block 2's result comes from an awaitable that waits for
    ``release`` (like the classifier's worker thread)."""

    inputs = {"samples": SampleBlock}
    outputs = {"out": SampleBlock}
    release: ClassVar[asyncio.Event | None] = None

    class Params(StageParams):
        pass

    def process(self, port, msg):
        if msg.index != 8:
            return [("out", msg)]

        async def later():
            await Waits.release.wait()
            return [("out", msg)]

        return later()


registry.register("t_waits", Waits)
registry.register("t_tail", Tail)
registry.register("t_offloaded", Offloaded)
registry.register("t_later_f", Later)
registry.register("t_fastcollect", FastCollect)


def cfg(tmp_path, text, name="g.yaml", fuse=True):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    c = load_config(p)
    return dataclasses.replace(c, runtime=c.runtime.model_copy(update={"fuse": fuse}))


def run(config):
    rt = Runtime(config)
    rt.build()
    asyncio.run(rt.run())
    return rt


CHAIN = """
nodes:
  source: {plugin: t_ramp, params: {blocks: 25}}
  a: {plugin: t_affine, inputs: {samples: source.samples}, params: {gain: 2.0}}
  b: {plugin: t_affine, inputs: {samples: a.out}, params: {gain: 3.0, offset: 1.0}}
  sink: {plugin: t_collect, inputs: {events: b.out}}
"""


def test_a_chain_runs_inline_with_the_same_outputs_and_per_stage_stats(tmp_path):
    out = {}
    for fuse in (False, True):
        rt = run(cfg(tmp_path, CHAIN, fuse=fuse))
        out[fuse] = [(m.index, m.data.copy()) for _, m in Collect.instances["sink"].got]
        a, b = rt.nodes["a"], rt.nodes["b"]
        assert (a.fused, b.fused) == (fuse, fuse)
        assert not rt.nodes["sink"].fused  # an ordinary sink keeps its queue
        for n in (a, b):
            assert (n.stats.calls, n.stats.emitted, n.stats.errors) == (25, 25, 0)
            assert n.stats.busy_s > 0 and n.latency.count == 25 and n.wait.count == 25
            assert n.in_edges[0].sent == 25
        if fuse:  # every message ran inline: none waited in an inbox
            assert a.wait.sum == 0.0 and b.wait.sum == 0.0
    assert [i for i, _ in out[True]] == [4 * k for k in range(25)]
    assert all(i == j and np.array_equal(x, y) for (i, x), (j, y) in zip(out[True], out[False]))


def test_what_is_not_fused(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 3}}
      other: {plugin: t_ramp, params: {blocks: 3}}
      lossy: {plugin: t_affine, inputs: {samples: {from: source.samples, policy: drop_oldest}}}
      two: {plugin: t_affine, inputs: {samples: [source.samples, other.samples]}}
      thread: {plugin: t_offloaded, inputs: {samples: source.samples}}
      side: {plugin: t_later_f, inputs: {samples: source.samples}}
      after_side: {plugin: t_affine, inputs: {samples: side.out}}
      plain: {plugin: t_affine, inputs: {samples: source.samples}}
      next_to_sink: {plugin: t_affine, inputs: {samples: plain.out}}
      sink: {plugin: t_collect, inputs: {events: [plain.out, lossy.out, two.out, thread.out, after_side.out]}}
      fast: {plugin: t_fastcollect, inputs: {events: [next_to_sink.out, other.samples]}}
    """
    rt = Runtime(cfg(tmp_path, text))
    rt.build()
    fused = {name for name, n in rt.nodes.items() if n.fused}
    # plain: one producer (a source feeding no sink), lossless; fast: a non-blocking sink.
    # next_to_sink: its producer also feeds a sink, which must get its message first.
    assert fused == {"plain", "fast"}
    asyncio.run(rt.run())
    assert len(FastCollect.instances["fast"].got) == 6
    # plain, lossy (less what it dropped), two (both sources), thread, after_side
    assert len(Collect.instances["sink"].got) == 3 * 6 - rt.snapshot()["lossy"]["drops"]
    rt = Runtime(cfg(tmp_path, text, fuse=False))
    rt.build()
    assert not any(n.fused for n in rt.nodes.values())


def test_a_fused_stage_that_raises_is_restarted_by_its_own_task_and_the_rest_keeps_running(tmp_path):
    got = {}
    for fuse in (False, True):
        rt = run(cfg(tmp_path, FAILING_SCENE, fuse=fuse))
        assert rt.nodes["bad"].fused is fuse
        sink = Collect.instances["sink"]
        errors = [s for s in sink.status if s.kind == "error" and s.node == "bad"]
        restarts = [s for s in sink.status if s.kind == "restart" and s.node == "bad"]
        # Each failure is reported, then the restart, in that order, once per failure.
        seq = [s.kind for s in sink.status if s.node == "bad"]
        assert seq == ["error", "restart"] * len(errors)
        assert rt.nodes["bad"].stats.errors == len(errors) == len(restarts) == rt.nodes["bad"].stats.restarts
        assert rt.nodes["good"].stats.calls == 30  # the rest kept running
        # The failed messages are dropped, every other one is processed once, in order:
        outs = [(m.index, float(m.data[0, 0])) for t, m in sink.got]
        got[fuse] = (sorted(outs), len(errors))
        assert len(outs) == 60 - len(errors)
    # A fresh instance counts from 0: the same blocks fail, the same outputs, fused or not.
    assert got[True] == got[False]
    assert got[True][1] >= 7


def test_fused_sink_keeps_each_producers_order_and_never_runs_two_consumes_at_once(tmp_path):
    # Two sources into one sink that (against its declaration) waits in every
    # consume: messages from the other source then queue, and the sink's own
    # task must wait for the inline consume before taking them.
    text = """
    nodes:
      s1: {plugin: t_ramp, params: {blocks: 40}}
      s2: {plugin: t_ramp, params: {blocks: 40, n: 2}}
      a: {plugin: t_affine, inputs: {samples: s1.samples}}
      fast: {plugin: t_fastcollect, inputs: {events: [a.out, s2.samples]}, params: {suspend: true}}
    """
    rt = run(cfg(tmp_path, text))
    assert rt.nodes["fast"].fused and rt.nodes["a"].fused
    fast = FastCollect.instances["fast"]
    assert fast.most_inside == 1
    assert [i for t, i in fast.got if t == "out"] == [4 * k for k in range(40)]
    assert [i for t, i in fast.got if t == "samples"] == [2 * k for k in range(40)]
    st = rt.nodes["fast"].stats
    assert st.calls == 80 and st.errors == 0
    assert 0 < rt.nodes["fast"].wait.count == 80


def test_flush_output_comes_before_end_of_stream_through_a_fused_chain(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 12}}
      tail: {plugin: t_tail, inputs: {samples: source.samples}}
      b: {plugin: t_affine, inputs: {samples: tail.out}}
      fast: {plugin: t_fastcollect, inputs: {events: b.out}}
    """
    rt = run(cfg(tmp_path, text))
    assert all(rt.nodes[n].fused for n in ("tail", "b", "fast"))
    assert FastCollect.instances["fast"].got == [("out", 4 * k) for k in range(12)] + [("out", 10**6)]
    assert rt.nodes["fast"].finished


async def test_demand_pruning_skips_fused_stages_until_something_wants_them(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 60, pause: 0.005}}
      a: {plugin: t_affine, inputs: {samples: source.samples}}
      a2: {plugin: t_affine, inputs: {samples: a.out}}
      sink: {plugin: t_collect, inputs: {events: a2.out}}
    """
    rt = Runtime(cfg(tmp_path, text))
    rt.build()
    sink = Collect.instances["sink"]
    sink.want = set()
    rt._recompute_demand()
    assert rt.nodes["a"].fused and rt.nodes["a2"].fused
    assert not rt.nodes["a"].active and not rt.nodes["a2"].active
    task = asyncio.create_task(rt.run())
    while rt.nodes["source"].stats.emitted < 20:
        await asyncio.sleep(0.005)
    calls_before = rt.nodes["a"].stage.n_calls
    sink.set_demand({"out"})
    await task
    assert calls_before == 0
    n = rt.nodes["a2"].stage.n_calls
    assert 0 < n < 60 and len(sink.got) == n and rt.nodes["a"].stats.calls == n


async def test_hot_swap_of_a_fused_stage_loses_and_duplicates_nothing(tmp_path):
    base = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 40, pause: 0.002}}
      f: {plugin: t_affine, inputs: {samples: source.samples}, params: {gain: 2.0}}
      g: {plugin: %s, inputs: {samples: f.out}, params: {gain: 3.0}}
      sink: {plugin: t_fastcollect, inputs: {events: g.out}}
    """
    rt = Runtime(cfg(tmp_path, base % "t_affine", "a.yaml"))
    rt.build()
    sink = FastCollect.instances["sink"]
    task = asyncio.create_task(rt.run())
    while len(sink.got) < 15:
        await asyncio.sleep(0.002)
    assert await rt.reload(cfg(tmp_path, base % "t_affine_alias", "b.yaml"))
    assert rt.nodes["g"].fused and rt.nodes["sink"].fused
    await task
    assert FastCollect.instances["sink"] is sink  # kept: same params
    assert [i for _, i in sink.got] == [4 * k for k in range(40)]
    assert any(s.kind == "reload" and s.detail["changed"] == ["g"] for s in rt.status_history)


def test_process_mode_events_are_identical_with_fusion_on_and_off(tmp_path, repo):
    from scenes import touchpad_process

    out = {}
    for fuse in (True, False):
        out[fuse], rt = touchpad_process(repo, tmp_path, str(fuse), duration=5.0, seed=4, block=0.02, fuse=fuse)
        assert rt.nodes["spikes"].fused is fuse and rt.nodes["locator"].fused is fuse
    assert out[True].count('"topic":"touch"') > 20
    assert out[True] == out[False]


async def test_a_fused_stage_whose_process_waits_does_not_hold_up_its_producer(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 10}}
      waits: {plugin: t_waits, inputs: {samples: source.samples}}
      b: {plugin: t_affine, inputs: {samples: source.samples}}
      fast: {plugin: t_fastcollect, inputs: {events: [waits.out, b.out]}}
    """
    Waits.release = asyncio.Event()
    rt = Runtime(cfg(tmp_path, text))
    rt.build()
    assert rt.nodes["waits"].fused and rt.nodes["b"].fused
    fast = FastCollect.instances["fast"]
    task = asyncio.create_task(rt.run())
    # The sibling gets every block while block 2's result is still awaited (had
    # the source waited for it, this would never happen: the guard fails the test).
    async def siblings_done():
        while sum(1 for _, i in fast.got) < 12:  # waits: blocks 0, 1; b: all 10
            await asyncio.sleep(0.001)
    await asyncio.wait_for(siblings_done(), 10.0)
    assert [i for _, i in fast.got][:3] == [0, 0, 4]
    Waits.release.set()
    await asyncio.wait_for(task, 10.0)
    outs = [i for _, i in fast.got]
    assert sorted(outs[12:]) == [4 * k for k in range(2, 10)] and outs[12:] == sorted(outs[12:])
    st = rt.nodes["waits"].stats
    assert (st.calls, st.emitted, st.errors) == (10, 10, 0)
