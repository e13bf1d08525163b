"""Labels of a recording with gaps (samples a serial link lost): a label's time is on the
recording's time axis (``t0 + index / rate``), which runs on over the missing samples, so the
windows after a gap keep the labels of the gestures performed then, no label is refused for lying
"past the end", and the windows are cut at the stream's true indices, as the live stage cuts them.

The recordings are the simulator's (its ground truth says which gesture each pulse belongs to),
written with the project's own writer with a stretch of rows left out as a gap."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest
from stages import Collect

from bioai2d.classify.dataset import from_recordings, windows
from bioai2d.classify.episodes import EpisodeConfig
from bioai2d.classify.labels import EMOTIONS, GESTURES
from bioai2d.errors import InputError
from bioai2d.recording import open_recording, stretches, write_recording
from bioai2d.recording.interchange import Bundle, save_native

RATE = 10000.0
LABELS = [("stroke", "positive"), ("knock", "negative"), ("tickle", "neutral"), ("pat", "positive"),
          ("press", "negative")]
#: The emulated serial run's loss: 3.47 s right after the port opened (rows 0.5 s .. 3.97 s).
EARLY = (5000, 39700)


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    """The simulator's session: 1 s of rest, then 5 gestures of 3 s with 2.5 s rests (28.5 s)."""
    from bioai2d.sensor.profile import default_profile
    from bioai2d.sensor.scenario import load_scenario
    from bioai2d.sensor.simulator import simulate

    steps = ["  - rest: 1.0"]
    for g, e in LABELS:
        steps += [f"  - {{gesture: {g}, emotion: {e}, duration: 3.0}}", "  - rest: 2.5"]
    sc = tmp_path_factory.mktemp("gaps") / "sc.yaml"
    sc.write_text("version: 1\nname: gaps\nseed: 3\nparticipants: {count: 1, seed: 103}\nsession:\n"
                  + "\n".join(steps) + "\n")
    res = simulate(default_profile(), load_scenario(sc))
    assert res.rate == RATE and res.samples.shape[0] == 285000
    return res


def write_gapped(path: Path, samples: np.ndarray, lost: tuple[int, int] | None) -> Path:
    """``samples`` as a native recording, rows ``lost[0]:lost[1]`` missing (a gap in the stream)."""
    if lost is None:
        return write_recording(path, samples, RATE)
    a, b = lost
    save_native(path, Bundle(np.concatenate([samples[:a], samples[b:]]), RATE, gaps=[(a, b - a)]))
    rec = open_recording(path)
    assert rec.gaps == [(a, b - a)] and rec.n == samples.shape[0] - (b - a)
    rec.close()
    return path


def labels_file(path: Path, spans) -> Path:
    path.write_text("t_start,t_end,gesture,emotion,participant\n"
                    + "".join(f"{g['t_start']},{g['t_end']},{g['gesture']},{g['emotion']},anna\n" for g in spans))
    return path


def performed(ws, res, i: int) -> set[str]:
    """The gestures the simulator performed (its true pulses) from window i's first spike to its
    last, the spikes' times taken as index / rate: the recording's time axis."""
    sp = ws.window_spikes(i) / ws.rate
    p = res.pulses
    at = (p.t >= sp.min() - 5e-3) & (p.t <= sp.max() + 5e-3)
    return {f"{res.gestures[g]['gesture']}/{res.gestures[g]['emotion']}" for g in p.gesture[at]}


def window_keys(ws, mask=None) -> list[tuple]:
    idx = np.flatnonzero(np.ones(len(ws), bool) if mask is None else mask)
    return [(int(ws.start[i]), int(ws.end[i]), int(ws.episode[i]), int(ws.k[i]),
             tuple(ws.window_spikes(i).tolist()), tuple(ws.window_touches(i)[:, 0].astype(int).tolist()),
             GESTURES[ws.gesture[i]], EMOTIONS[ws.emotion[i]]) for i in idx]


def test_stretches_put_each_row_at_its_stream_index():
    assert stretches(10) == [(0, 0, 10, 0)]
    assert stretches(10, [(4, 3)]) == [(0, 0, 4, 0), (7, 4, 10, 3)]
    assert stretches(10, [(4, 3), (6, 2)]) == [(0, 0, 4, 0), (7, 4, 6, 3), (11, 6, 10, 2)]


def test_labels_after_a_gap_keep_the_gestures_performed_then(session, tmp_path):
    """The emulated serial run: 3.47 s lost right after the port opened. Every label after the gap
    used to be shifted by it (or refused: 't_end ... is past the recording's end')."""
    res = session
    rec = write_gapped(tmp_path / "anna.mcap", res.samples, EARLY)
    full = write_gapped(tmp_path / "whole.mcap", res.samples, None)
    # the labels are the simulator's truth; the last one ends 3.47 s past rows / rate
    lab = labels_file(tmp_path / "anna.labels.csv", res.gesture_rows())
    assert res.gesture_rows()[-1]["t_end"] > (285000 - (EARLY[1] - EARLY[0])) / RATE
    ws = from_recordings([(rec, lab)], EpisodeConfig())  # no label refused
    assert set(ws.span.tolist()) >= {1, 2, 3, 4}
    for i in range(len(ws)):
        label = f"{GESTURES[ws.gesture[i]]}/{EMOTIONS[ws.emotion[i]]}"
        assert performed(ws, res, i) == {label}, (i, ws.start[i] / RATE)
    # the spans clear of the gap give the very windows the recording without it gives
    ref = from_recordings([(full, lab)], EpisodeConfig())
    after = ws.span >= 1
    assert window_keys(ws, after) == window_keys(ref, ref.span >= 1)
    assert np.allclose(ws.signal[after], ref.signal[ref.span >= 1], rtol=1e-6, atol=1e-9)
    assert np.allclose(ws.subset(after).touches, ref.subset(ref.span >= 1).touches, rtol=1e-9)
    # (the pause before an episode, as the live stage sees it: none before the first one after the gap)
    prev = ref.prev_last[ref.span >= 1]
    assert np.array_equal(np.where(prev >= EARLY[1], prev, -1), ws.prev_last[after])
    # and no window holds a spike of the missing samples
    lost = (ws.spikes >= EARLY[0]) & (ws.spikes < EARLY[1])
    assert not lost.any()


def test_only_spans_past_the_end_of_the_time_axis_are_refused(session, tmp_path):
    res = session
    rec = write_gapped(tmp_path / "anna.mcap", res.samples, EARLY)
    rows = res.gesture_rows()[1:3]  # not reaching rows / rate: once labelled the gestures 3.47 s later
    ws = from_recordings([(rec, labels_file(tmp_path / "some.csv", rows))], EpisodeConfig())
    assert len(ws) and all(performed(ws, res, i) == {f"{GESTURES[ws.gesture[i]]}/{EMOTIONS[ws.emotion[i]]}"}
                           for i in range(len(ws)))
    late = dict(rows[-1], t_start=28.4, t_end=28.6)
    with pytest.raises(InputError, match=r"some2.csv:4: t_end 28.6 is past the recording's end \(28.5001 s\)"):
        from_recordings([(rec, labels_file(tmp_path / "some2.csv", [*rows, late]))], EpisodeConfig())


def test_a_csv_whose_t_jumps_is_refused_not_shifted(session, tmp_path):
    """CSV interchange has a uniform t (bioai2d.csvio): a jump is refused at its line, so its
    labels cannot be silently shifted (and ``convert`` refuses to write a gap as CSV)."""
    from bioai2d.csvio import write_csv

    a, b = 20000, 20500
    p = write_csv(tmp_path / "jump.csv", session.samples[:40000], RATE, decimals=6)
    lines = p.read_text().splitlines()
    p.write_text("\n".join(lines[:1 + a] + lines[1 + b:]) + "\n")  # the header, then rows a..b left out
    lab = labels_file(tmp_path / "jump.labels.csv", session.gesture_rows()[:1])
    with pytest.raises(InputError, match=rf"jump.csv:{a + 2}: t is not uniform"):
        from_recordings([(p, lab)], EpisodeConfig())


GRAPH = """
nodes:
  source: {plugin: replay, params: {path: rec.mcap, speed: 0, block: 0.05}}
  filter: {plugin: bandpass, inputs: {samples: source.samples}}
  classifier: {plugin: classifier, inputs: {samples: filter.filtered}}
  sink: {plugin: t_collect, inputs: {events: [classifier.gesture]}}
runtime: {backoff_initial: 0.01, backoff_max: 0.02}
"""


async def test_offline_windows_are_the_live_stages_across_gaps(session, tmp_path):
    """A replay plays a recording's gaps as index jumps (``gap_before``); the classifier stage cuts
    its windows at those indices. The offline windows (training, eval) are the same ones: a gap in
    a rest and one inside a gesture (its episode spans it; the missing samples are zeros)."""
    from bioai2d.classify.model import default_model_path, load_model
    from bioai2d.config import load_config
    from bioai2d.runtime import Runtime

    res = session
    n = 160000  # the first 16 s: three gestures
    inside = (72500, 76500)  # 0.4 s of the knock (6.5-9.5 s), less than the episode gap
    kept = np.concatenate([res.samples[:EARLY[0]], res.samples[EARLY[1]:inside[0]], res.samples[inside[1]:n]])
    rec = tmp_path / "rec.mcap"
    gaps = [(EARLY[0], EARLY[1] - EARLY[0]), (EARLY[0] + inside[0] - EARLY[1], inside[1] - inside[0])]
    save_native(rec, Bundle(kept, RATE, gaps=gaps))
    (tmp_path / "g.yaml").write_text(textwrap.dedent(GRAPH))
    rt = Runtime(load_config(tmp_path / "g.yaml"))
    rt.build()
    await rt.run()
    live = [m for t, m in Collect.instances["sink"].got if t == "gesture"]
    model = load_model(default_model_path())
    wins = windows(kept, RATE, model.episodes, model.meta["detector"], gaps=gaps)
    assert len(wins) == len(live) >= 6
    assert [(m.start, m.index) for m in live] == [(w.episode, w.end) for w in wins]
    across = [w for w in wins if w.start < inside[0] and w.end > inside[1]]
    assert across  # the knock's episode runs on over its gap
    for w in across:
        j0, j1 = (inside[0] - w.start) // w.factor, (inside[1] - w.start) // w.factor
        m = 20  # (10 ms: the decimator's anti-alias filter smears the edges)
        assert not np.any(w.signal[j0 + m:j1 - m])  # the missing samples are missing, not the next ones
        assert np.all(w.signal[:j0 - m] != 0) and np.all(w.signal[j1 + m:] != 0)
        assert w.spikes.min() < inside[0] and w.spikes.max() >= inside[1]


def test_calibration_spikes_keep_their_time_after_a_gap(session, tmp_path):
    """``bioai2d calibrate`` compares its points' t_start/t_end with t0 + index / rate of the scene's
    spikes: those after a gap are where the recording without the gap has them."""
    from bioai2d.calibrate_cmd import spikes_of
    from bioai2d.config import load_config
    from bioai2d.recording import read_recording

    REPO = Path(__file__).resolve().parent.parent
    samples = session.samples[:100000]
    config = load_config(REPO / "configs/touchpad.yaml")
    got = [s.index for s in spikes_of(config, read_recording(write_gapped(tmp_path / "g.mcap", samples, EARLY)))]
    ref = [s.index for s in spikes_of(config, read_recording(write_gapped(tmp_path / "w.mcap", samples, None)))]
    after = [i for i in ref if i >= EARLY[1] + 500]  # (50 ms for the bandpass to settle)
    assert len(after) > 10 and [i for i in got if i >= EARLY[1] + 500] == after
    assert not [i for i in got if EARLY[0] <= i < EARLY[1]]
