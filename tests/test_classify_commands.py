"""``bioai2d train`` / ``bioai2d eval`` and the user's own labelled recordings (no torch needed)."""

from __future__ import annotations

import json
import sys

import numpy as np
import pytest

from bioai2d.classify.dataset import from_recordings, previous_episode_ends, read_labels
from bioai2d.classify.episodes import EpisodeConfig
from bioai2d.cli import main
from bioai2d.errors import InputError

SCENARIO = """
version: 1
name: mine
seed: 3
participants: {count: 1, seed: 55}
session:
  - rest: 1.0
  - {gesture: stroke, emotion: positive, duration: 4}
  - rest: 2.5
  - {gesture: knock, emotion: negative, duration: 4}
  - rest: 2.5
  - {gesture: tickle, emotion: neutral, duration: 4}
  - rest: 1.0
"""


@pytest.fixture
def recording(tmp_path):
    sc = tmp_path / "sc.yaml"
    sc.write_text(SCENARIO)
    rec = tmp_path / "rec.csv"
    assert main(["simulate", "--scenario", str(sc), "--out", str(rec)]) == 0
    return rec


def test_train_without_torch_says_how_to_install_it(monkeypatch, tmp_path, capsys):
    monkeypatch.setitem(sys.modules, "torch", None)  # import torch -> ImportError
    assert main(["train", "--out", str(tmp_path / "m.onnx")]) == 2
    err = capsys.readouterr().err
    assert "pip install torch==2.13.0" in err and "CPU" in err
    assert not (tmp_path / "m.onnx").exists()


def test_user_recording_with_its_labels_gives_labelled_windows(recording, tmp_path):
    labels = tmp_path / "labels.csv"
    labels.write_text("# my session\nt_start,t_end,gesture,emotion,participant\n1.0,5.0,stroke,positive,me\n"
                      "7.5,11.5,knock,negative,me\n")
    ws = from_recordings([(recording, labels)], EpisodeConfig())
    assert len(ws) > 4 and ws.participants == ["me"]
    assert set(ws.gesture.tolist()) == {2, 7} and set(ws.emotion.tolist()) == {0, 2}  # stroke/positive, knock/negative
    # every window lies in its labelled span
    t = ws.start / ws.rate
    assert np.all(((t > 0.5) & (t < 5.0)) | ((t > 7.0) & (t < 11.5)))
    # without --labels the simulator's sidecar REC.gestures.csv is used: all three gestures
    ws2 = from_recordings([(recording, None)], EpisodeConfig())
    assert set(ws2.gesture.tolist()) == {2, 7, 5}


def test_each_window_knows_the_previous_episodes_end(recording):
    """The segmenter's ``prev_last`` (for the timing strips) is the last spike of the episode
    before; the same as what old caches derive from the windows' spikes."""
    ws = from_recordings([(recording, None)], EpisodeConfig())
    eps = np.unique(ws.episode)
    assert len(eps) >= 3
    first = ws.episode == eps[0]
    assert (ws.prev_last[first] == -1).all()
    for a, b in zip(eps[:-1], eps[1:]):
        last_a = max(int(ws.window_spikes(i).max()) for i in np.flatnonzero(ws.episode == a))
        assert (ws.prev_last[ws.episode == b] == last_a).all() and last_a < b + 1000
    assert np.array_equal(previous_episode_ends(ws), ws.prev_last)


@pytest.mark.parametrize("text, msg", [
    ("t_start,t_end,gesture\n0,1,stroke\n", "lacks emotion"),
    ("t_start,t_end,gesture,emotion\n2,1,stroke,positive\n", "t_start < t_end"),
    ("t_start,t_end,gesture,emotion\nx,1,stroke,positive\n", "is not a number"),
    ("", "empty labels file"),
])
def test_bad_labels_files(tmp_path, text, msg):
    p = tmp_path / "l.csv"
    p.write_text(text)
    with pytest.raises(InputError, match=msg):
        read_labels(p)


def test_unknown_label_names_the_line(recording, tmp_path):
    p = tmp_path / "l.csv"
    p.write_text("t_start,t_end,gesture,emotion\n1,5,stroke,positive\n7.5,11.5,hug,negative\n")
    with pytest.raises(InputError, match=r"l.csv:3: gesture 'hug' is not one of"):
        from_recordings([(recording, p)], EpisodeConfig())


def test_eval_prints_the_table_and_writes_confusion_pngs(recording, tmp_path, capsys):
    out = tmp_path / "png"
    res = tmp_path / "r.json"
    assert main(["eval", "--recording", str(recording), "--png", str(out), "--json", str(res)]) == 0
    text = capsys.readouterr().out
    assert "Supp. Table 4 analogue" in text and "| default: resnet (cwt_freq_force" in text
    assert "| default | resnet |" in text and "context (headline)" in text and "inference ms" in text
    assert "accuracy against run time" in text and "context 10 s" in text
    for name in ("default_joint.png", "default_gesture.png", "default_emotion.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 500
    r = json.loads(res.read_text())[0]
    assert r["headline"] == "context"
    cm = np.array(r["confusion_joint"])
    # the confusion is at the headline level: one verdict per episode
    assert cm.shape == (24, 24) and cm.sum() == r["context"]["n"] == r["episode"]["n"] > 0
    # only the three labelled rows have episodes
    assert set(np.flatnonzero(cm.sum(1)).tolist()) <= {2 * 3 + 0, 7 * 3 + 2, 5 * 3 + 1}
    assert 0 < r["feature_ms"] and 0 < r["inference_ms"]
    # three trials; the 2 s stretches are at least as many as the trials, at most one per window
    assert r["trial"]["n"] == 3 and 3 <= r["seg5s"]["n"] <= r["seg2s"]["n"] <= r["window"]["n"]
    assert r["context_window"]["n"] == r["window"]["n"]
    assert r["context_sweep"]["0"] == r["episode"]  # no context: the episode's own verdict


def test_a_larger_population_reuses_the_cached_people(tmp_path, monkeypatch):
    """Participant k depends only on (population, k): growing a cached population from 2 to 3
    people simulates only the third, and gives exactly what simulating all 3 gives."""
    from bioai2d.classify import dataset as D

    spec = D.SimSpec(population=7, count=2, duration=0.6, rest=0.3)
    cfg = EpisodeConfig()
    calls: list[int] = []
    real = D._simulate_one
    monkeypatch.setattr(D, "_simulate_one", lambda job: calls.append(job[1]) or real(job))
    D.simulated(spec, cfg, tmp_path, workers=1)
    assert calls == [1, 2]
    grown = D.simulated(D.SimSpec(population=7, count=3, duration=0.6, rest=0.3), cfg, tmp_path, workers=1)
    assert calls == [1, 2, 3]
    fresh = D.simulated(D.SimSpec(population=7, count=3, duration=0.6, rest=0.3), cfg, None, workers=1)
    assert grown.participants == fresh.participants and len(set(fresh.participants)) == 3
    for k, v in vars(fresh).items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(getattr(grown, k), v, err_msg=k)
    # and the grown set is itself cached: asking again simulates nobody
    D.simulated(D.SimSpec(population=7, count=3, duration=0.6, rest=0.3), cfg, tmp_path, workers=1)
    assert calls == [1, 2, 3, 1, 2, 3]
    assert not list(tmp_path.glob(".*tmp"))
