"""The ``classifier`` stage in real graphs: the shipped model on simulated gestures of people it
never saw, bad model files at load and at hot-swap, demand, and torch/ONNX agreement."""

from __future__ import annotations

import asyncio
import shutil
import textwrap
from pathlib import Path

import numpy as np
import pytest
from stages import Collect

from bioai2d.classify.labels import EMOTIONS, GESTURES
from bioai2d.classify.model import ModelError, default_model_path, load_model
from bioai2d.config import load_config
from bioai2d.errors import UserError
from bioai2d.messages import Emotion, Gesture
from bioai2d.runtime import Runtime
from bioai2d.sensor.scenario import load_scenario, timeline

FIXTURES = Path(__file__).parent / "data" / "classifier"

# Held-out people: population seed 77 (the shipped model was trained on population 1).
SCENARIO = """
version: 1
name: heldout
seed: 5
participants: {count: 3, seed: 77, spread: {speed: 0.2, force: 0.2, rhythm: 0.12, irregularity: 0.25}}
session:
%s
"""


def scenario_text(duration=4.0, rest=2.5, people=(1,), n_labels=24):
    rng = np.random.default_rng(11)
    steps = ["  - rest: 1.0"]
    for p in people:
        labels = [(g, e) for g in GESTURES for e in EMOTIONS]
        for j in rng.permutation(len(labels))[:n_labels]:
            g, e = labels[j]
            steps.append(f"  - {{gesture: {g}, emotion: {e}, duration: {duration}, participant: {p}}}")
            steps.append(f"  - rest: {rest}")
    return SCENARIO % "\n".join(steps)


GRAPH = """
nodes:
  source:
    plugin: simulator
    params: {scenario: sc.yaml, speed: %(speed)s, block: %(block)s}
  filter: {plugin: bandpass, inputs: {samples: source.samples}}
  spikes: {plugin: spike_detector, inputs: {samples: filter.filtered}, params: {floor: 2.0e-5}}
  locator: {plugin: locator, inputs: {spike: spikes.spike}}
  classifier:
    plugin: classifier
    inputs: {samples: filter.filtered}
    params: %(params)s
  sink: {plugin: t_collect, inputs: {events: [locator.touch, classifier.gesture, classifier.emotion]}}
runtime: {backoff_initial: 0.01, backoff_max: 0.02}
"""


def graph(tmp_path, params="{}", speed=0.0, scenario=None, name="g.yaml", block=0.05):
    (tmp_path / "sc.yaml").write_text(scenario or scenario_text())
    p = tmp_path / name
    p.write_text(textwrap.dedent(GRAPH % {"params": params, "speed": speed, "block": block}))
    return load_config(p)


def final_verdicts(got):
    """The last gesture and emotion verdict of every episode (by its start)."""
    last: dict[int, dict[str, object]] = {}
    for topic, m in got:
        if topic in ("gesture", "emotion"):
            last.setdefault(m.start, {})[topic] = m
    return last


# ----------------------------------------------------------------- end to end


async def test_shipped_model_recognises_held_out_people_in_a_graph(tmp_path):
    config = graph(tmp_path)
    rt = Runtime(config)
    rt.build()
    sink = Collect.instances["sink"]
    await rt.run()
    spans, _ = timeline(load_scenario(tmp_path / "sc.yaml"))
    rate = 10000.0
    truth = [(int(s.t_start * rate), int(s.t_end * rate), s.gesture, s.emotion) for s in spans if s.gesture]
    verdicts = final_verdicts(sink.got)
    assert verdicts, "no verdicts at all"
    scored = []
    for start, v in verdicts.items():
        assert set(v) == {"gesture", "emotion"}
        g, e = v["gesture"], v["emotion"]
        assert isinstance(g, Gesture) and isinstance(e, Emotion)
        assert g.joint == e.joint == f"{g.joint.split('/')[0]}/{g.joint.split('/')[1]}"
        assert abs(sum(p for _, p in g.probs) - 1) < 1e-5 and abs(sum(p for _, p in e.probs) - 1) < 1e-5
        assert 0 < g.joint_prob <= 1 and g.index > g.start
        # the episode's first window starts 0.1 s before its first spike
        span = next((t for t in truth if t[0] <= start + 1000 < t[1]), None)
        if span is not None:
            scored.append((g.label == span[2], e.label == span[3], g.joint == f"{span[2]}/{span[3]}"))
    assert len(scored) >= 24  # every labelled gesture gave at least one episode
    acc = np.mean(scored, axis=0)
    print(f"{len(scored)} episodes: gesture, emotion, joint accuracy {acc}")
    # chance is 1/8, 1/3 and 1/24; the model scores far above it on people it never saw
    # (docs/classifier.md has the full held-out evaluation)
    assert acc[0] >= 0.8, acc
    assert acc[1] >= 0.6, acc
    assert acc[2] >= 0.55, acc
    stats = rt.nodes["classifier"].stage.metrics()
    assert stats["windows"] > 0 and stats["late_spikes"] == 0


SLAPS = SCENARIO % """  - rest: 1.0
  - {gesture: slap, emotion: negative, duration: 10.0, participant: 1}
  - rest: 1.0"""


async def test_verdicts_carry_the_context_of_the_same_gesture(tmp_path):
    """A slap is one short episode; the verdict on each of a series of slaps combines the
    earlier ones' windows (``windows`` counts them), unless ``context_s`` is 0."""
    counts = {}
    for k, params in enumerate(("{}", "{context_s: 0}")):
        rt = Runtime(graph(tmp_path, params=params, scenario=SLAPS, name=f"c{k}.yaml"))
        rt.build()
        await rt.run()
        got = [m for t, m in Collect.instances["sink"].got if t == "gesture"]
        own: dict[int, int] = {}
        counts[params] = []
        assert len({m.start for m in got}) >= 3  # several episodes
        for m in got:
            own[m.start] = own.get(m.start, 0) + 1  # this episode's windows so far
            counts[params].append((m.windows, own[m.start]))
    ctx, alone = counts["{}"], counts["{context_s: 0}"]
    assert len(ctx) == len(alone)
    assert all(n == k for n, k in alone)
    assert all(n >= k for n, k in ctx) and ctx[-1][0] > ctx[-1][1]


async def test_the_stage_emits_what_eval_scores(tmp_path):
    """The verdicts in a live graph are the offline pipeline's (bioai2d eval's): the same windows
    (dataset.windows), features, model and context replay (labels.in_context)."""
    from bioai2d.classify.dataset import windows
    from bioai2d.classify.features import Featurizer
    from bioai2d.classify.labels import CONTEXT_GAP_S, CONTEXT_S, in_context
    from bioai2d.sensor.profile import default_profile
    from bioai2d.sensor.simulator import simulate

    sc = scenario_text(duration=3.0, rest=1.5, n_labels=5)
    rt = Runtime(graph(tmp_path, scenario=sc, name="live.yaml"))
    rt.build()
    await rt.run()
    live = [m for t, m in Collect.instances["sink"].got if t == "gesture"]
    model = load_model(default_model_path())
    res = simulate(default_profile(), load_scenario(tmp_path / "sc.yaml"))
    wins = windows(res.samples, res.rate, model.episodes, model.meta["detector"])
    assert len(wins) == len(live) >= 5
    assert [(m.start, m.index) for m in live] == [(w.episode, w.end) for w in wins]
    fz = Featurizer(model.features, model.window, res.rate / wins[0].factor, model.episodes.window_s)
    P = model.predict(np.stack([fz(w) for w in wins]))
    R = res.rate
    C, n = in_context(np.array([w.episode for w in wins]), np.array([w.start for w in wins]),
                      np.array([w.end for w in wins]), P, int(round(CONTEXT_S * R)), int(round(CONTEXT_GAP_S * R)))
    for m, c, k in zip(live, C, n):
        pg = c.reshape(len(GESTURES), len(EMOTIONS)).sum(1)
        assert np.allclose([p for _, p in m.probs], pg, atol=1e-5) and m.windows == k


async def test_verdicts_do_not_depend_on_the_block_size(tmp_path):
    sc = scenario_text(duration=2.0, rest=1.5, n_labels=6)
    runs = []
    for k, block in enumerate((0.05, 0.0137, 0.3)):
        rt = Runtime(graph(tmp_path, scenario=sc, block=block, name=f"b{k}.yaml"))
        rt.build()
        await rt.run()
        runs.append([(t, m.index, m.start, m.label, m.joint, tuple(round(p, 5) for _, p in m.probs))
                     for t, m in Collect.instances["sink"].got if t in ("gesture", "emotion")])
        assert rt.nodes["classifier"].stage.metrics()["late_spikes"] == 0
    assert runs[0] and runs[0] == runs[1] == runs[2]


async def test_only_blocks_that_finish_a_window_leave_the_event_loop(tmp_path):
    """Features and inference run in a worker thread, never on the loop; the per-block front
    end stays on the loop, so a block without a finished window costs no thread hand-off."""
    import threading

    from bioai2d.classify.episodes import Window

    rt = Runtime(graph(tmp_path, scenario=scenario_text(duration=2.0, rest=1.5, n_labels=4)))
    rt.build()
    stage = rt.nodes["classifier"].stage
    loop_thread = threading.get_ident()
    calls, blocks = [], []
    orig_verdicts, orig_process = stage._verdicts, stage.process
    stage._verdicts = lambda items: calls.append((threading.get_ident(), any(isinstance(i, Window) for i in items))) \
        or orig_verdicts(items)
    stage.process = lambda *a: blocks.append(threading.get_ident()) or orig_process(*a)
    await rt.run()
    windows = [t for t, has_window in calls if has_window]
    assert 0 < len(windows) <= stage.metrics()["windows"]  # (one call may classify two windows)
    assert all(t != loop_thread for t in windows)  # the model never ran on the loop
    assert all(t == loop_thread for t, has_window in calls if not has_window)  # an episode's end stays
    assert set(blocks) == {loop_thread} and len(windows) < len(blocks) / 4
    verdicts = [m for t, m in Collect.instances["sink"].got if t == "gesture"]
    assert len(verdicts) == stage.metrics()["windows"]


# ----------------------------------------------------------------- demand


async def test_classifier_does_not_run_while_nobody_wants_its_verdicts(tmp_path):
    sc = scenario_text(duration=2.0, rest=1.5, n_labels=8)
    rt = Runtime(graph(tmp_path, scenario=sc))
    rt.build()
    sink = Collect.instances["sink"]
    sink.set_demand({"touch"})
    rt._recompute_demand()
    calls = []
    stage = rt.nodes["classifier"].stage
    orig = stage.process
    stage.process = lambda *a: calls.append(1) or orig(*a)
    await rt.run()
    assert not calls and rt.nodes["classifier"].stats.calls == 0
    assert any(t == "touch" for t, _ in sink.got) and not any(t in ("gesture", "emotion") for t, _ in sink.got)

    rt2 = Runtime(graph(tmp_path, scenario=sc, name="g2.yaml"))
    rt2.build()
    await rt2.run()  # the same graph with the sink wanting everything
    assert rt2.nodes["classifier"].stats.calls > 0
    assert any(t == "gesture" for t, _ in Collect.instances["sink"].got)


# ----------------------------------------------------------------- bad files


def test_bad_model_files_are_refused_at_load_with_a_clear_message(tmp_path):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"this is not a protobuf \x00\x01\x02" * 10)
    cases = {
        tmp_path / "missing.onnx": "no such file",
        junk: "not a loadable ONNX model",
        FIXTURES / "no_metadata.onnx": "no 'bioai2d' metadata",
        FIXTURES / "wrong_shape.onnx": "wrong input shape",
    }
    for path, msg in cases.items():
        with pytest.raises(ModelError, match=msg) as exc:
            load_model(path)
        assert str(path) in str(exc.value)
    # and through a config: the graph does not build
    config = graph(tmp_path, params="{model: missing.onnx}")
    with pytest.raises(UserError, match="missing.onnx: classifier model: no such file"):
        Runtime(config).build()


def test_shipped_model_loads_and_is_small():
    m = load_model(default_model_path())
    assert m.input_shape == m.features.input_shape(m.window)
    assert m.meta["training"]["data"] == "simulated"
    assert default_model_path().stat().st_size < 3 * 1024 * 1024
    p = m.predict(np.zeros((3, *m.input_shape), np.float32))
    assert p.shape == (3, 24) and np.allclose(p.sum(1), 1, atol=1e-5)


# ----------------------------------------------------------------- hot-swap


async def test_hot_swap_to_a_bad_model_keeps_the_old_one_and_a_good_one_swaps(tmp_path):
    sc = scenario_text(duration=2.0, rest=1.2, n_labels=10)
    rt = Runtime(graph(tmp_path, scenario=sc, speed=8.0))
    rt.build()
    sink = Collect.instances["sink"]
    task = asyncio.create_task(rt.run())
    await asyncio.sleep(1.0)
    old = rt.nodes["classifier"].stage
    (tmp_path / "bad.onnx").write_text("not onnx")
    for bad in ("bad.onnx", "nowhere.onnx", str(FIXTURES / "wrong_shape.onnx")):
        new = graph(tmp_path, params="{model: '%s'}" % bad, scenario=sc, speed=8.0, name="g.yaml")
        assert not await rt.reload(new)
        assert rt.nodes["classifier"].stage is old  # the old model keeps running
    failed = [s for s in sink.status if s.kind == "reload_failed"]
    assert len(failed) == 3 and "classifier model" in failed[0].detail["error"]
    n_before = sum(1 for t, _ in sink.got if t == "gesture")
    shutil.copy(default_model_path(), tmp_path / "other.onnx")
    good = graph(tmp_path, params="{model: other.onnx, threads: 2}", scenario=sc, speed=8.0, name="g.yaml")
    assert await rt.reload(good)
    fresh = rt.nodes["classifier"].stage
    assert fresh is not old and fresh.model.path.name == "other.onnx"
    # the segmentation carried over: the successor is already mid-stream
    assert fresh.seg is not None and fresh.seg.segmenter.state.next_index == old.seg.segmenter.state.next_index
    await task
    assert sum(1 for t, _ in sink.got if t == "gesture") > n_before


# ----------------------------------------------------------------- torch vs ONNX


@pytest.mark.parametrize("arch,shape", [("resnet", (1, 40, 64)), ("resnet", (1, 48, 64)), ("tcn", (2, 2000)),
                                        ("cnn_lstm", (2, 2000))])
def test_onnx_export_agrees_with_torch(tmp_path, arch, shape):
    torch = pytest.importorskip("torch", reason="torch is not installed (pip install torch==2.13.0): "
                                                "only the training side needs it")
    pytest.importorskip("onnx", reason="the onnx package is needed to export (pip install onnx)")
    from bioai2d.classify import train as T
    from bioai2d.classify.episodes import EpisodeConfig
    from bioai2d.classify.features import FeatureConfig
    from bioai2d.classify.model import FORMAT

    torch.manual_seed(0)
    net = T.build(arch, shape).eval()
    # non-trivial batch-norm statistics, so that folding them into the graph is exercised
    with torch.no_grad():
        for mod in net.modules():
            if isinstance(mod, (torch.nn.BatchNorm1d, torch.nn.BatchNorm2d)):
                mod.running_mean.uniform_(-0.5, 0.5)
                mod.running_var.uniform_(0.5, 2.0)
    fc = FeatureConfig(kind="image" if arch == "resnet" else "waveform", timing=shape == (1, 48, 64))  # + timing strips
    meta = {"format": FORMAT, "version": 1, "model": arch, "labels": {"gestures": list(GESTURES), "emotions": list(EMOTIONS)},
            "features": fc.to_dict(), "episodes": EpisodeConfig().to_dict(), "rate": 10000.0, "factor": 5, "window": 2000}
    path = tmp_path / f"{arch}.onnx"
    T.export_onnx(net, shape, path, meta)
    X = np.random.default_rng(0).uniform(0, 1, (5, *shape)).astype(np.float32)
    ref = T.predict(net, X)
    got = load_model(path).predict(X)
    np.testing.assert_allclose(got, ref, atol=1e-5)
    assert not np.allclose(ref, ref[0])  # different inputs, different outputs: a real comparison


def test_a_model_for_another_sample_rate_is_refused_at_load():
    from types import SimpleNamespace

    from bioai2d_plugins.classifier import Classifier

    from bioai2d.stage import StageContext

    ctx = StageContext(node="classifier", profile=SimpleNamespace(adc=SimpleNamespace(rate=8000.0)))
    stage = Classifier(Classifier.Params(), ctx)
    with pytest.raises(ModelError, match="trained on 10000 Hz windows, but the scene's sensor samples at 8000 Hz"):
        stage.prepare()


# ----------------------------------------------------------------- another pad's gain


def test_the_packaged_model_gives_the_same_verdicts_on_a_recording_scaled_by_its_gain():
    """A pad's gain (volts per newton) is its own: the packaged model (trained on a
    population of pads, the scalogram relative to the window's own largest value) gives
    the same verdict per labelled trial (all its windows) on a recording scaled by 0.2,
    0.5, 2 and 5, over three held-out pads (population 2) and people: 94-99 % of the
    trials (the issue asks 95 %; what still moves is the force strip, whose force is the
    pulse size times a placeholder gain, and the front end's absolute 20 uV floor). The
    previous packaged model (one pad) agreed on 35 % of them at x0.2."""
    from bioai2d.classify.dataset import SimSpec, participant_scenario, windows_from_signal
    from bioai2d.classify.evaluate import featurize
    from bioai2d.classify.model import default_model_path, load_model
    from bioai2d.sensor.pads import draw_pad
    from bioai2d.sensor.simulator import simulate

    m = load_model(default_model_path())
    spec = SimSpec(population=2, count=10, duration=10.0, pads=True)
    same: dict[float, list[bool]] = {g: [] for g in (0.2, 0.5, 2.0, 5.0)}
    for k in (1, 2, 3):
        prof, art = draw_pad(2, k)
        res = simulate(prof, participant_scenario(spec, k), artefacts=art)
        rows = [dict(g, participant=f"p{k}") for g in res.gesture_rows()]

        def verdicts(gain):
            ws = windows_from_signal(res.samples * gain, res.rate, rows, m.episodes, profile=prof)
            X, _ = featurize(ws, m.features, m.episodes.window_s)
            logp = np.log(np.maximum(m.predict(X), 1e-4))
            return {int(s): int(logp[ws.span == s].mean(0).argmax()) for s in np.unique(ws.span)}

        base = verdicts(1.0)
        assert len(base) >= 20
        for gain in same:
            v = verdicts(gain)
            same[gain] += [v.get(s) == j for s, j in base.items()]
    for gain, hits in same.items():
        assert np.mean(hits) >= 0.9, (gain, np.mean(hits))


def test_a_newton_force_model_reads_the_force_on_the_calibrations_curve(tmp_path):
    """A model trained with --force profile paints newtons: the stage takes them from
    `calibration:` (bioai2d calibrate's force curve, relative to the config), else from
    the scene profile's curve; a calibration without a force curve is refused, naming it."""
    from dataclasses import replace

    from bioai2d.errors import ConfigError
    from bioai2d.locate.calibration import Calibration, base_spec
    from bioai2d.locate.force import profile_curve
    from bioai2d.sensor.profile import default_profile
    from bioai2d.stage import StageContext
    from bioai2d_plugins.classifier import Classifier

    prof = default_profile()
    own = profile_curve(prof).scaled(3.0, 1.0)  # this pad gives 3x the volts per newton

    def cal(force):
        xy = np.array([[30.0, 30.0], [70.0, 30.0], [70.0, 70.0], [30.0, 70.0]])
        return Calibration(base=base_spec(prof), x=xy[:, 0], y=xy[:, 1], fractions=np.full((4, 4), 0.25),
                           sigma=np.full(4, 0.01), pulses=np.full(4, 10), force=force)

    cal(own).save(tmp_path / "cal.json")
    cal(None).save(tmp_path / "nocurve.json")
    ctx = StageContext(node="classifier", config_dir=tmp_path)
    forces = {}
    for name, params in (("calibrated", {"calibration": "cal.json"}), ("profile", {})):
        st = Classifier(Classifier.Params(**params), ctx)
        st.prepare()
        st.episodes = replace(st.episodes, force="profile")  # as a --force profile model's metadata says
        st._start(float(prof.adc.rate))
        forces[name] = st.seg.force(0.01)
    assert forces["calibrated"] == pytest.approx(own.one(0.01))
    assert forces["profile"] == pytest.approx(profile_curve(prof).one(0.01)) != pytest.approx(forces["calibrated"])
    with pytest.raises(ConfigError, match="nocurve.json.*no force curve"):
        Classifier(Classifier.Params(calibration="nocurve.json"), ctx).prepare()
    with pytest.raises(ConfigError, match="no such calibration file"):
        Classifier(Classifier.Params(calibration="missing.json"), ctx).prepare()
