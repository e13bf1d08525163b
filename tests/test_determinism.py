"""Events derive from sample indices: any block split, and a hot-swap, give the same events."""

from __future__ import annotations

import asyncio
import textwrap

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.messages import encode_event
from bioai2d.runtime import Runtime
from bioai2d.sensor.demo_recording import generate
from bioai2d_plugins.bandpass import Bandpass
from stages import Collect, SplitSource

REC = generate(duration=2.6, seed=11)
SplitSource.arrays["rec"] = np.ascontiguousarray(REC.samples)
# The stock bandpass under a second name: a reload to it replaces the instance
# (with its state handed over) even though the params are the same.
registry.register("bandpass_twin", Bandpass)

SCENE = """
nodes:
  source: {plugin: t_split, params: {key: rec, splits: %(splits)s}}
  filter: {plugin: %(filter)s, inputs: {samples: source.samples}, params: {high: %(high)s}}
  spikes: {plugin: spike_detector, inputs: {samples: filter.filtered}}
  locator: {plugin: locator, inputs: {spike: spikes.spike}}
  sink: {plugin: t_collect, inputs: {events: [locator.touch, spikes.spike, filter.filtered]}}
"""


def config(tmp_path, splits, filter="bandpass", high=600.0, name="scene.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(SCENE % {"splits": list(splits), "filter": filter, "high": high}))
    return load_config(p)


def events(sink):
    """Touch and spike events as their JSON, in order per topic (topics fan in to the
    sink in arrival order, which scheduling may interleave), and the filtered signal."""
    ev = [encode_event(m, t) for topic in ("spike", "touch") for t, m in sink.got if t == topic]
    sig = np.concatenate([m.data for t, m in sink.got if t == "filtered"])
    return ev, sig


def run(cfg, during=None):
    async def main():
        rt = Runtime(cfg)
        rt.build()
        task = asyncio.create_task(rt.run())
        if during is not None:
            await during(rt)
        await task
        return Collect.instances["sink"]

    return asyncio.run(main())


REFERENCE: dict[str, object] = {}


def reference(tmp_path_factory=None):
    if not REFERENCE:
        import tempfile
        from pathlib import Path

        with tempfile.TemporaryDirectory() as d:
            ev, sig = events(run(config(Path(d), [len(REC.samples)])))
        REFERENCE.update(ev=ev, sig=sig)
    return REFERENCE["ev"], REFERENCE["sig"]


def test_reference_has_the_recordings_touches():
    ev, _ = reference()
    touches = [e for e in ev if '"topic":"touch"' in e]
    assert len(touches) >= 0.95 * np.sum(REC.truth_t < REC.duration - 0.01)


block_sizes = st.one_of(st.integers(1, 8), st.integers(9, 500), st.integers(501, 10000))


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(splits=st.lists(block_sizes, min_size=1, max_size=6))
def test_any_block_split_gives_identical_events(tmp_path, splits):
    ev_ref, sig_ref = reference()
    ev, sig = events(run(config(tmp_path, splits)))
    assert ev == ev_ref
    assert np.array_equal(sig, sig_ref)  # bit for bit


def test_single_sample_blocks_give_identical_events(tmp_path):
    ev_ref, sig_ref = reference()
    ev, sig = events(run(config(tmp_path, [1])))
    assert ev == ev_ref and np.array_equal(sig, sig_ref)


def _swap_midstream(new_cfg, after_blocks):
    async def during(rt):
        sink = Collect.instances["sink"]
        while sum(1 for t, _ in sink.got if t == "filtered") < after_blocks:
            await asyncio.sleep(0)
        assert await rt.reload(new_cfg)
        during.swapped_at = sum(m.n for t, m in sink.got if t == "filtered")

    return during


def test_swapping_the_filter_midstream_with_the_same_params_is_bit_identical(tmp_path):
    ev_ref, sig_ref = reference()
    cfg = config(tmp_path, [37])
    hook = _swap_midstream(config(tmp_path, [37], filter="bandpass_twin", name="twin.yaml"), after_blocks=300)
    sink = run(cfg, hook)
    assert any(s.kind == "reload" and s.detail["changed"] == ["filter"] for s in sink.status)
    ev, sig = events(sink)
    assert 0 < hook.swapped_at < len(REC.samples)
    assert ev == ev_ref and np.array_equal(sig, sig_ref)


def test_new_filter_params_take_effect_at_the_next_block(tmp_path):
    from bioai2d.dsp.bandpass import BandpassFilter

    _, sig_ref = reference()
    hook = _swap_midstream(config(tmp_path, [50], high=400.0, name="new.yaml"), after_blocks=200)
    sink = run(config(tmp_path, [50]), hook)
    _, sig = events(sink)
    k = hook.swapped_at
    assert k % 50 == 0 and 0 < k < len(REC.samples)
    assert np.array_equal(sig[:k], sig_ref[:k])  # untouched before the swap
    # After it: a 50-400 Hz filter, from the block boundary on, not the old output.
    assert not np.allclose(sig[k:], sig_ref[k:])
    fresh = BandpassFilter(REC.rate, 50.0, 400.0, 4)
    fresh.process(REC.samples[:k])
    tail = fresh.process(REC.samples[k:])
    settled = int(0.1 * REC.rate)  # the handed-over state differs only by its start-up
    np.testing.assert_allclose(sig[k + settled:], tail[settled:], atol=1e-6)
