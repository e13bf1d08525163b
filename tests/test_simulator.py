"""The simulator: the same samples for any block split (stream and stage), loop, gaps, hot-swap
state, the written recording equal to the stream, and the demo scene running on it in-process."""

from __future__ import annotations

import asyncio
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from bioai2d.config import NodeSpec, YamlLines, load_config
from bioai2d.runtime import Runtime
from bioai2d.sensor.artefacts import Artefacts
from bioai2d.sensor.profile import default_profile
from bioai2d.sensor.scenario import scenario_from_data
from bioai2d.sensor.simulator import Simulation, simulate
from bioai2d.stage import StageContext
from bioai2d_plugins.simulator import SimulatorSource

import stages

ROOT = Path(__file__).resolve().parents[1]
SCENARIO = """\
seed: 3
region: [30, 30, 70, 70]
session:
  - rest: 0.2
  - {gesture: stroke, emotion: neutral, duration: 1.2}
  - {gesture: knock, emotion: negative, duration: 0.6}
"""


@pytest.fixture(scope="module")
def scenario_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("sc") / "s.yaml"
    p.write_text(SCENARIO)
    return p


def stage(scenario_file, **params):
    params = {"scenario": str(scenario_file), "speed": 0, **params}
    return SimulatorSource(SimulatorSource.Params(**params), StageContext(node="source"))


async def collect(src, limit=None):
    got = []

    async def emit(port, msg):
        got.append(msg)
        if limit is not None and len(got) >= limit:
            raise asyncio.CancelledError

    try:
        await src.run(emit)
    except asyncio.CancelledError:
        pass
    return got


def assemble(blocks):
    idx = np.concatenate([np.arange(b.index, b.end) for b in blocks])
    return idx, np.concatenate([b.data for b in blocks])


def _reference(path, **kw):
    from bioai2d.sensor.scenario import load_scenario

    return Simulation(default_profile(), load_scenario(path), **kw)


@settings(max_examples=8, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(block=st.integers(1, 9000))
def test_the_stage_streams_the_same_samples_for_any_block_size(scenario_file, block):
    blocks = asyncio.run(collect(stage(scenario_file, block_samples=block)))
    idx, data = assemble(blocks)
    ref = _reference(scenario_file)
    n = ref.pass_length
    assert np.array_equal(idx, np.arange(n))  # time is the sample index
    assert np.array_equal(data, ref.render(0, n)[0])
    assert all(b.n <= block for b in blocks) and all(b.rate == 10000.0 for b in blocks)
    assert np.all(np.isfinite(data))


def test_simulate_writes_what_the_stage_streams(scenario_file):
    from bioai2d.sensor.scenario import load_scenario

    res = simulate(default_profile(), load_scenario(scenario_file))
    _, data = assemble(asyncio.run(collect(stage(scenario_file, block=0.0137))))
    assert np.array_equal(res.samples, data)
    assert len(res.pulses) > 10 and [g["gesture"] for g in res.gestures] == ["stroke", "knock"]


def test_loop_runs_fresh_takes_and_the_index_never_jumps(scenario_file):
    ref = _reference(scenario_file)
    n = ref.pass_length
    blocks = asyncio.run(collect(stage(scenario_file, loop=True, block_samples=2999), limit=3 * n // 2999 + 3))
    idx, data = assemble(blocks)
    assert np.array_equal(idx, np.arange(idx.size)) and idx.size > 2 * n
    assert np.array_equal(data[:n], ref.render(0, n)[0])  # pass 0 is the finite stream
    looped = _reference(scenario_file, loop=True)
    assert np.array_equal(data, looped.render(0, idx.size)[0])
    # pass 1 is another take of the same scenario: different pulses, same kind of signal
    clean = looped.clean(0, 2 * n)
    assert not np.allclose(clean[:n], clean[n:])
    assert 0.3 < np.abs(clean[n:]).max() / np.abs(clean[:n]).max() < 3


def test_state_restores_mid_stream_without_loss_or_repeat(scenario_file):
    a = stage(scenario_file, block_samples=1000)
    first = asyncio.run(collect(a, limit=7))
    b = stage(scenario_file, block_samples=1000)
    b.restore(a.state())
    # the 7th block's emit was cancelled: it counts as not delivered and comes again
    rest = asyncio.run(collect(b))
    idx, _ = assemble(first[:6] + rest)
    assert np.array_equal(idx, np.arange(idx.size)) and idx.size == _reference(scenario_file).pass_length


@settings(max_examples=6, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(block=st.integers(1, 5000))
def test_dropped_samples_as_gaps_in_the_stream(scenario_file, block):
    drops = Artefacts(drops={"rate": 8.0, "length": 30.0, "fill": "gap"})
    blocks = asyncio.run(collect(stage(scenario_file, block_samples=block, artefacts=drops.model_dump())))
    ref = _reference(scenario_file, artefacts=drops)
    n = ref.pass_length
    data, mask = ref.render(0, n)
    assert mask is not None and mask.sum() > 50
    idx, got = assemble(blocks)
    assert np.array_equal(idx, np.flatnonzero(~mask))  # the dropped indices are skipped ...
    assert np.array_equal(got, data[~mask])
    pos = 0
    for b in blocks:  # ... and each block says how many went missing before it
        assert b.gap_before == b.index - pos
        pos = b.end


async def test_the_demo_scene_runs_on_the_simulator(tmp_path):
    """configs/demo.yaml as shipped (simulator -> bandpass -> spikes -> locator, lif), its
    websocket sink swapped for a collecting one; the touches are where the hairs fired."""
    cfg = load_config(ROOT / "configs" / "demo.yaml",
                      ["source.speed=0", "source.loop=false", "source.duration=12", "source.block=0.05"])
    assert cfg.nodes["source"].plugin == "simulator"
    nodes = dict(cfg.nodes)
    nodes["ws"] = NodeSpec("ws", "t_collect", stages.Collect, stages.Collect.Params(), 0)
    rt = Runtime(replace(cfg, nodes=nodes))
    await asyncio.wait_for(rt.run(), 60)
    got = stages.Collect.instances["ws"].got
    touches = [m for t, m in got if t == "touch"]
    neurons = [m for t, m in got if t == "neuron"]
    assert len(touches) > 30 and len(neurons) > 30
    truth = rt.nodes["source"].stage.sim.session(0).pulses
    t = truth.t[truth.t < 12.0]
    matched = 0
    for m in touches:
        k = int(np.argmin(np.abs(t - m.t)))
        if abs(t[k] - m.t) < 0.002:
            matched += 1
            assert np.hypot(m.x - truth.x[k], m.y - truth.y[k]) < 12.0
    assert matched >= 0.9 * len(touches)
