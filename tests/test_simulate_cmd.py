"""`bioai2d simulate` end to end: it writes a recording that `bioai2d process` consumes, and the
touches found in it are the pulses its ground truth says were there."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from bioai2d.csvio import read_csv

REPO = Path(__file__).resolve().parent.parent
BIN = [sys.executable, "-m", "bioai2d.cli"]

# Central region, where the ratio locator's own distortion (Supp. Fig. 14) is small.
SCENARIO = """\
version: 1
name: e2e
seed: 21
region: [32, 32, 68, 68]
participants: {count: 2}
session:
  - rest: 1.0
  - {gesture: stroke, emotion: positive, duration: 6, participant: P01}
  - rest: 0.5
  - {gesture: touch, emotion: neutral, duration: 3, participant: P02}
  - rest: 0.5
  - {gesture: press, emotion: negative, duration: 3, participant: P01}
  - rest: 0.5
  - {gesture: tickle, emotion: positive, duration: 3, participant: P02, fingers: 1}
  - rest: 0.5
"""


def bioai2d(*args, cwd=None):
    return subprocess.run([*BIN, *args], cwd=cwd, capture_output=True, text=True, timeout=120)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("sim")
    (d / "s.yaml").write_text(SCENARIO)
    r = bioai2d("simulate", "--scenario", str(d / "s.yaml"), "--out", str(d / "rec.csv"))
    assert r.returncode == 0, r.stderr
    assert "x real time" in r.stderr
    return d


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def test_simulate_writes_the_recording_and_its_truth(recording):
    rec = read_csv(recording / "rec.csv")
    assert rec.rate == 10000.0 and rec.data.shape == (int(18.0 * 10000), 4)
    assert np.all(np.isfinite(rec.data))
    head = (recording / "rec.csv").read_text(encoding="utf-8")[:4000]
    assert "# bioai2d-profile: {" in head
    pulses = rows(recording / "rec.truth.csv")
    assert list(pulses[0])[:4] == ["t", "x", "y", "force"]
    assert {p["phase"] for p in pulses} <= {"release", "engage"} and len(pulses) > 50
    gestures = rows(recording / "rec.gestures.csv")
    assert list(gestures[0])[:5] == ["t_start", "t_end", "gesture", "emotion", "participant"]
    assert [(g["gesture"], g["emotion"], g["participant"]) for g in gestures] == [
        ("stroke", "positive", "P01"), ("touch", "neutral", "P02"), ("press", "negative", "P01"),
        ("tickle", "positive", "P02")]
    spans = [(float(g["t_start"]), float(g["t_end"])) for g in gestures]
    for p in pulses:  # every pulse belongs to its gesture's span
        a, b = spans[int(p["gesture"])]
        assert a <= float(p["t"]) <= b + 0.05


def test_process_finds_the_true_pulses(recording, tmp_path):
    out = tmp_path / "ev.jsonl"
    r = bioai2d("process", str(REPO / "configs" / "touchpad.yaml"), "--input", str(recording / "rec.csv"),
                "--out", str(out))
    assert r.returncode == 0, r.stderr
    events = [json.loads(line) for line in out.read_text().splitlines()]
    # (the touchpad scene also publishes the tracker's tracks and swipes)
    assert "touch" in {e["topic"] for e in events} <= {"touch", "track", "swipe"}
    touches = [e for e in events if e["topic"] == "touch"]
    truth = rows(recording / "rec.truth.csv")
    t = np.array([float(p["t"]) for p in truth])
    xy = np.array([[float(p["x"]), float(p["y"])] for p in truth])
    release = np.array([p["phase"] == "release" for p in truth])
    found = np.zeros(t.size, bool)
    err, echoes = [], 0
    for ev in touches:
        k = int(np.argmin(np.abs(t - ev["t"])))
        if abs(t[k] - ev["t"]) <= 0.002:  # the bandpass delays the peak by < 1 ms
            found[k] = True
            err.append(np.hypot(ev["x"] - xy[k, 0], ev["y"] - xy[k, 1]))
            continue
        # Otherwise it must be an echo: the bandpass's ringing after a big one-sided
        # release (a lift-off) outlasting the detector's refractory time.
        assert np.any((t < ev["t"]) & (t > ev["t"] - 0.04)), ev
        echoes += 1
    assert echoes <= 0.06 * len(touches), echoes
    assert found[release].mean() >= 0.9, found[release].mean()
    err = np.array(err)
    assert np.median(err) < 2.0 and np.percentile(err, 90) < 5.0, (np.median(err), np.percentile(err, 90))


def test_the_native_converter_reads_it_back(recording):
    interchange = pytest.importorskip("bioai2d.recording.interchange")
    b = interchange.load_csv(recording / "rec.csv")
    assert b.profile["name"] == "default" and b.profile["tribo"]["sigma"] == 8e-6
    kinds = {a.kind for a in b.annotations}
    assert {"pulse", "gesture"} <= kinds
    assert sum(a.kind == "pulse" for a in b.annotations) == len(rows(recording / "rec.truth.csv"))


def test_duration_participants_and_a_bad_scenario(tmp_path):
    sc = REPO / "scenarios" / "emotion_protocol.yaml"
    r = bioai2d("simulate", "--scenario", str(sc), "--participants", "1", "--duration", "3",
                "--out", str(tmp_path / "p.csv"))
    assert r.returncode == 0, r.stderr
    assert read_csv(tmp_path / "p.csv").data.shape[0] == 30000
    bad = tmp_path / "bad.yaml"
    bad.write_text(textwrap.dedent("""\
        session:
          - {gesture: stroke}
          - {gesture: slapp, duration: 2}
        """))
    r = bioai2d("simulate", "--scenario", str(bad), "--out", str(tmp_path / "b.csv"))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines()[0].startswith(f"{bad}:3: session.1.gesture:")
    r = bioai2d("simulate", "--scenario", str(sc), "--out", str(tmp_path / "b.wav"))
    assert r.returncode == 2 and "unsupported recording format" in r.stderr
