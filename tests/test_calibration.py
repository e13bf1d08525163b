"""Empirical calibration of a non-uniform film: the fit, the file, `bioai2d calibrate` end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bioai2d.errors import ConfigError
from bioai2d.locate.bench import synthetic_calibration
from bioai2d.locate.calibration import Calibration, point_fractions
from bioai2d.locate.methods import TouchLocator
from bioai2d.locate.model import model_for_film
from bioai2d.sensor.film import film_for_profile
from bioai2d.sensor.profile import DEFAULT_PROFILE_PATH, default_profile, load_profile
from bioai2d.stage import StageContext
from bioai2d_plugins.locator import Locator

REPO = Path(__file__).resolve().parent.parent
BIN = [sys.executable, "-m", "bioai2d.cli", "--log-level", "WARNING"]
RING = DEFAULT_PROFILE_PATH.parent / "coffee_ring.yaml"


@pytest.fixture(scope="module")
def pads():
    nominal = default_profile()
    ring = load_profile(RING)
    return nominal, film_for_profile(nominal), film_for_profile(ring)


def _errors(model, truth_film, rng, n=2000, snr=300.0, method="ml"):
    x, y = rng.uniform(10, 90, n), rng.uniform(10, 90, n)
    a = truth_film.split(x, y) + rng.normal(0, 1 / snr, (n, 4))
    r = TouchLocator(model, method).locate(a, 1 / snr)
    return np.sqrt(np.mean((r.x - x) ** 2 + (r.y - y) ** 2))


def test_calibration_on_a_non_uniform_film_beats_the_model_alone(pads):
    nominal, film, ring_film = pads
    base = model_for_film(film)
    cal = synthetic_calibration(ring_film, nominal, grid=9, pulses=8, snr=300.0)
    calibrated = cal.model(base)
    truth = model_for_film(ring_film)
    rng = np.random.default_rng(0)
    alone = _errors(base, ring_film, rng)
    fixed = _errors(calibrated, ring_film, rng)
    best = _errors(truth, ring_film, rng)
    # the drop-cast film's thick rim and uneven interior fool the nominal model by ~20 mm
    assert alone > 10.0
    # 81 points x 8 pulses bring it to within ~10 % of knowing the film exactly
    assert fixed < 1.15 * best + 0.1
    assert fixed < alone / 8
    # on a uniform pad the calibration changes (almost) nothing
    same = synthetic_calibration(film, nominal, grid=9, pulses=8).model(base)
    d = np.abs(same.table - base.table).max()
    assert d < 5e-3


def test_more_points_calibrate_better(pads):
    nominal, film, ring_film = pads
    base = model_for_film(film)
    rng = np.random.default_rng(1)
    coarse = synthetic_calibration(ring_film, nominal, grid=5, pulses=8).model(base)
    fine = synthetic_calibration(ring_film, nominal, grid=11, pulses=8).model(base)
    coarse, fine = (_errors(m, ring_film, rng, snr=1000.0) for m in (coarse, fine))
    assert fine < coarse


def test_point_fractions_weights_by_snr_and_drops_stray_pulses():
    f = np.array([0.3, 0.2, 0.25, 0.25])
    rng = np.random.default_rng(2)
    amps = f * rng.uniform(0.5, 2.0, (40, 1)) + rng.normal(0, 1e-3, (40, 4))
    amps[:3] = [0.1, 0.6, 0.2, 0.1]  # another place
    mean, se, used = point_fractions(amps, 1e-3)
    assert used == 37
    assert np.abs(mean - f).max() < 4 * se and se < 1e-3


def test_calibration_file_round_trip_and_profile_check(tmp_path, pads):
    nominal, film, ring_film = pads
    cal = synthetic_calibration(ring_film, nominal, grid=5, pulses=4)
    path = cal.save(tmp_path / "cal.json")
    back = Calibration.load(path)
    assert np.array_equal(back.fractions, cal.fractions) and np.array_equal(back.x, cal.x)
    back.check_profile(nominal)
    with pytest.raises(ConfigError, match="another sensor profile"):
        back.check_profile(load_profile(RING))
    # the stage takes it, and refuses it for ratio_approx
    stage = Locator(Locator.Params(calibration=str(path)), StageContext(node="locator", config_dir=tmp_path))
    assert stage.calibration is not None and "calibration" in stage.kernel.model.name
    rel = Locator(Locator.Params(calibration="cal.json"), StageContext(node="locator", config_dir=tmp_path))
    assert rel.calibration is not None  # relative to the config's folder
    with pytest.raises(ConfigError, match="ratio_approx"):
        Locator(Locator.Params(method="ratio_approx", calibration=str(path)), StageContext(node="l"))
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(ConfigError, match="not a bioai2d-calibration"):
        Calibration.load(bad)


# ------------------------------------------------------------------ the command


def _run(*args, cwd=None):
    return subprocess.run([*BIN, *args], capture_output=True, text=True, timeout=180, cwd=cwd)


def _touch_errors(events_path, truth_csv):
    import csv

    ev = [json.loads(line) for line in Path(events_path).read_text().splitlines()]
    touches = [e for e in ev if e["topic"] == "touch" and "overlap" not in e["flags"]]
    tr = np.array([[float(r["t"]), float(r["x"]), float(r["y"])] for r in csv.DictReader(open(truth_csv))])
    err = []
    for e in touches:
        k = int(np.argmin(np.abs(tr[:, 0] - e["t"])))
        if abs(tr[k, 0] - e["t"]) < 0.002:
            err.append(np.hypot(e["x"] - tr[k, 1], e["y"] - tr[k, 2]))
    return np.array(err)


def test_calibrate_command_end_to_end(tmp_path):
    """Simulate calibration touches on a drop-cast pad, `bioai2d calibrate` them, then
    process a stroke recording of the same pad with and without the calibration."""
    from bioai2d.locate.calsession import make_calibration_recording

    ring = load_profile(RING)
    rec, pts = make_calibration_recording(ring, tmp_path / "cal.mcap", grid=6, span=4.0, seed=3)
    cal = tmp_path / "pad.cal.json"
    r = _run("calibrate", str(REPO / "configs/touchpad.yaml"), "--recording", str(rec), "--points", str(pts),
             "--out", str(cal))
    assert r.returncode == 0, r.stderr
    assert "position error at the points" in r.stderr
    doc = json.loads(cal.read_text())
    assert doc["format"] == "bioai2d-calibration" and len(doc["points"]) == 36 and doc["force"] is not None
    assert doc["info"]["cv"]["calibrated_rmse"] < doc["info"]["cv"]["model_rmse"] / 4

    scenario = tmp_path / "strokes.yaml"
    scenario.write_text("version: 1\nseed: 21\nregion: [15, 15, 85, 85]\nsession:\n  - rest: 0.4\n"
                        "  - {gesture: stroke, emotion: neutral, duration: 4}\n")
    test_rec = tmp_path / "strokes.csv"
    r = _run("simulate", "--scenario", str(scenario), "--profile", str(RING), "--out", str(test_rec))
    assert r.returncode == 0, r.stderr
    errs = {}
    for label, extra in (("alone", []), ("calibrated", ["--set", f"locator.calibration={cal}"])):
        out = tmp_path / f"{label}.jsonl"
        r = _run("process", str(REPO / "configs/touchpad.yaml"), "--input", str(test_rec), "--out", str(out), *extra)
        assert r.returncode == 0, r.stderr
        errs[label] = _touch_errors(out, tmp_path / "strokes.truth.csv")
    assert errs["alone"].size > 20 and errs["calibrated"].size == errs["alone"].size
    rms = {k: float(np.sqrt(np.mean(v ** 2))) for k, v in errs.items()}
    assert rms["alone"] > 10.0 and rms["calibrated"] < 3.0, rms


def test_calibrate_reports_a_bad_points_file(tmp_path):
    rec = tmp_path / "r.csv"
    rec.write_text("t,v1,v2,v3,v4\n" + "".join(f"{k / 1000},0,0,0,0\n" for k in range(50)))
    pts = tmp_path / "p.csv"
    pts.write_text("# known touches\nx,y,t_start,t_end\n")
    r = _run("calibrate", str(REPO / "configs/touchpad.yaml"), "--recording", str(rec), "--points", str(pts),
             "--out", str(tmp_path / "c.json"))
    assert r.returncode == 2 and f"{pts}:2:" in r.stderr and "t_start,t_end,x,y" in r.stderr
    assert "Traceback" not in r.stderr
