"""The runtime over small deterministic stages: flow, pruning, supervision, policies, hot-swap."""

from __future__ import annotations

import asyncio
import textwrap

import numpy as np
import pytest

from bioai2d.config import load_config
from bioai2d.runtime import Runtime
from stages import Affine, Collect  # noqa: F401


def cfg(tmp_path, text, name="g.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return load_config(p)


LINEAR = """
nodes:
  source: {plugin: t_ramp, params: {blocks: %(blocks)d, pause: %(pause)s}}
  a: {plugin: t_affine, inputs: {samples: source.samples}, params: {gain: 2.0}}
  b: {plugin: t_affine, inputs: {samples: source.samples}, params: {gain: 3.0, offset: 1000.0}}
  sink: {plugin: t_collect, inputs: {events: [a.out, b.out]}}
runtime: {backoff_initial: 0.01, backoff_max: 0.02}
"""


async def test_linear_flow_delivers_everything_in_order(tmp_path):
    rt = Runtime(cfg(tmp_path, LINEAR % {"blocks": 20, "pause": 0}))
    rt.build()
    await rt.run()
    got = Collect.instances["sink"].got
    assert len(got) == 40
    a = [m for t, m in got if t == "out" and m.data[0, 0] == 2 * m.index + (m.index // 4 + 1)]
    assert [m.index for m in a] == [4 * k for k in range(20)]


async def test_unneeded_stage_is_never_called_and_demand_changes_at_runtime(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 60, pause: 0.005}}
      a: {plugin: t_affine, inputs: {samples: source.samples}}
      a2: {plugin: t_affine, inputs: {samples: a.out}}
      sink: {plugin: t_collect, inputs: {events: [source.samples, a2.out]}}
    """
    rt = Runtime(cfg(tmp_path, text))
    rt.build()
    sink = Collect.instances["sink"]
    sink.want = {"samples"}  # only the raw blocks: a and a2 serve nobody
    rt._recompute_demand()
    assert not rt.nodes["a"].active and not rt.nodes["a2"].active
    task = asyncio.create_task(rt.run())
    while len(sink.got) < 20:
        await asyncio.sleep(0.005)
    a_calls_before = rt.nodes["a"].stage.n_calls
    sink.set_demand({"samples", "out"})  # a client subscribes to a2's output
    await task
    assert a_calls_before == 0
    a2_calls = rt.nodes["a2"].stage.n_calls
    assert 0 < a2_calls < 60  # ran only once something wanted it
    assert sum(1 for t, _ in sink.got if t == "out") == a2_calls
    assert any(s.kind == "demand" and "a" in s.detail["idle"] for s in sink.status)


async def test_prune_off_runs_everything(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 10}}
      a: {plugin: t_affine, inputs: {samples: source.samples}}
      sink: {plugin: t_collect, inputs: {events: [source.samples, a.out]}}
    runtime: {prune: false}
    """
    rt = Runtime(cfg(tmp_path, text))
    rt.build()
    Collect.instances["sink"].want = {"samples"}
    await rt.run()
    assert rt.nodes["a"].stage.n_calls == 10


async def test_failing_stage_is_restarted_with_backoff_and_reported(tmp_path):
    from stages import FAILING_SCENE

    rt = Runtime(cfg(tmp_path, FAILING_SCENE))
    rt.build()
    await rt.run()
    sink = Collect.instances["sink"]
    kinds = [(s.node, s.kind) for s in sink.status]
    errors = [s for s in sink.status if s.kind == "error" and s.node == "bad"]
    restarts = [s for s in sink.status if s.kind == "restart" and s.node == "bad"]
    # A fresh instance counts from 0 again, so it fails on every 4th block it sees.
    assert len(errors) >= 7 and len(restarts) == len(errors)
    assert "boom" in errors[0].detail["error"]
    assert errors[0].detail["restart_in"] == pytest.approx(0.01)
    good = [m for t, m in sink.got if m.index is not None and t == "out"]
    assert rt.nodes["good"].stats.calls == 30  # the rest kept running
    assert len(good) == 30 + 30 - len(errors)
    assert ("", "stopped") in kinds


async def test_drop_oldest_edge_counts_drops_and_lossless_blocks(tmp_path):
    text = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 50}}
      slow: {plugin: t_collect, params: {delay: 0.002}, inputs: {events: {from: source.samples, policy: drop_oldest, capacity: 2}}}
      all: {plugin: t_collect, params: {delay: 0.001}, inputs: {events: {from: source.samples, capacity: 2}}}
    """
    rt = Runtime(cfg(tmp_path, text))
    rt.build()
    await rt.run()
    slow, full = Collect.instances["slow"], Collect.instances["all"]
    drops = rt.snapshot()["slow"]["drops"]
    # Lossless back-pressure paced the source, so the lossy edge lost some, never all.
    assert len(full.got) == 50
    assert drops > 0 and len(slow.got) + drops == 50
    idx = [m.index for _, m in slow.got]
    assert idx == sorted(idx) and idx[-1] == 49 * 4  # the newest survive


def _outputs(sink):
    return [(m.index, m.data.copy()) for t, m in sink.got if t == "out"]


async def test_hot_swap_same_params_is_seamless_and_new_params_apply_next_block(tmp_path):
    base = """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 40, pause: 0.002}}
      f: {plugin: t_affine, inputs: {samples: source.samples}, params: {gain: %s}}
      sink: {plugin: t_collect, inputs: {events: f.out}}
    """
    ref = Runtime(cfg(tmp_path, base % "2.0", "ref.yaml"))
    ref.build()
    await ref.run()
    expected = _outputs(Collect.instances["sink"])

    for gain in ("2.0", "5.0"):
        rt = Runtime(cfg(tmp_path, base % "2.0", "a.yaml"))
        rt.build()
        sink = Collect.instances["sink"]
        task = asyncio.create_task(rt.run())
        while len(sink.got) < 15:
            await asyncio.sleep(0.002)
        # Identical params under the alias still replace the instance.
        new = cfg(tmp_path, (base % gain).replace("plugin: t_affine", "plugin: t_affine_alias"), "b.yaml")
        assert await rt.reload(new)
        swapped_at = len(_outputs(sink))
        await task
        got = _outputs(sink)
        assert [i for i, _ in got] == [i for i, _ in expected]  # nothing lost or duplicated
        if gain == "2.0":
            assert all(np.array_equal(a, b) for (_, a), (_, b) in zip(got, expected))
            assert any(s.kind == "reload" and s.detail["changed"] == ["f"] for s in sink.status)
        else:
            for k, ((_, a), (_, b)) in enumerate(zip(got, expected)):
                if k < swapped_at:
                    assert np.array_equal(a, b)
                else:  # gain 5 from the next block on, with the block count handed over
                    assert np.array_equal(a - (k + 1), (b - (k + 1)) * 2.5)


async def test_invalid_stage_at_reload_keeps_old_graph(tmp_path):
    rt = Runtime(cfg(tmp_path, LINEAR % {"blocks": 30, "pause": 0.002}))
    rt.build()
    sink = Collect.instances["sink"]
    task = asyncio.create_task(rt.run())
    await asyncio.sleep(0.01)
    new = cfg(tmp_path, LINEAR % {"blocks": 30, "pause": 0.002})
    # A stage whose prepare() fails (a user mistake found only when building).
    def broken_prepare(self):
        from bioai2d.errors import InputError
        raise InputError.at("missing.csv", 0, "no such file")
    orig = Affine.prepare
    Affine.prepare = broken_prepare
    try:
        new.nodes["a"] = type(new.nodes["a"])("a", "t_affine", Affine, Affine.Params(gain=9.0), 0)
        assert not await rt.reload(new)
    finally:
        Affine.prepare = orig
    await task
    assert len(sink.got) == 60
    assert any(s.kind == "reload_failed" and "missing.csv" in s.detail["error"] for s in sink.status)


def test_activity_gating_option_reaches_the_stage_and_changes_no_event(tmp_path, repo):
    # runtime.gate (on by default) lets the spike detector skip the noise
    # correlations of quiet windows; the touchpad scene's events must be the
    # same with it on and off, and the option must really reach the stage.
    from scenes import touchpad_process

    out = {}
    for gate in (True, False):
        def check(rt, gate=gate):
            assert rt.nodes["spikes"].stage.gating is gate

        out[gate], rt = touchpad_process(repo, tmp_path, str(gate), duration=6.0, seed=2, start=2.0, block=0.05,
                                         check=check, gate=gate)
        assert rt.nodes["spikes"].stage._kernel.gate is gate
    assert out[True].count("\n") > 20
    assert out[True] == out[False]
    assert load_config(repo / "configs" / "touchpad.yaml").runtime.gate is True
