"""Calibration end to end through the simulator: the figures in docs/locate.md ("End to end").

On the drop-cast (coffee-ring) pad: a simulated calibration session at a grid of points
(:mod:`bioai2d.locate.calsession`), ``bioai2d calibrate`` on it, then a simulated 12.8 s of
strokes and tickles on the same pad run through ``configs/touchpad.yaml`` with the model alone
and with each calibration; prints each run's touch position error against the simulator's truth
(touches matched to a true pulse within 2 ms, as tests/test_calibration.py does)::

    .venv/bin/python scripts/calibration_e2e.py [--grids 6 7] [--keep DIR]
"""

from __future__ import annotations

import argparse
import csv
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

from bioai2d.locate.calsession import make_calibration_recording
from bioai2d.sensor.profile import DEFAULT_PROFILE_PATH, load_profile

REPO = Path(__file__).resolve().parent.parent
RING = DEFAULT_PROFILE_PATH.parent / "coffee_ring.yaml"
SCENE = REPO / "configs" / "touchpad.yaml"
SCENARIO = """version: 1
seed: 21
region: [15, 15, 85, 85]
session:
  - rest: 0.4
  - {gesture: stroke, emotion: neutral, duration: 6}
  - rest: 0.4
  - {gesture: tickle, emotion: positive, duration: 6}
"""


def bioai2d(*args: str) -> str:
    r = subprocess.run([sys.executable, "-m", "bioai2d.cli", "--log-level", "WARNING", *args],
                       capture_output=True, text=True, check=True)
    return r.stdout + r.stderr


def touch_errors(events: Path, truth: Path) -> np.ndarray:
    tr = np.array([[float(r["t"]), float(r["x"]), float(r["y"])] for r in csv.DictReader(open(truth))])
    err = []
    for line in events.read_text().splitlines():
        e = json.loads(line)
        if e["topic"] != "touch" or "overlap" in e["flags"]:
            continue
        k = int(np.argmin(np.abs(tr[:, 0] - e["t"])))
        if abs(tr[k, 0] - e["t"]) < 0.002:
            err.append(np.hypot(e["x"] - tr[k, 1], e["y"] - tr[k, 2]))
    return np.array(err)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--grids", type=int, nargs="+", default=[6, 7], help="calibration grids (points per side)")
    ap.add_argument("--keep", type=Path, default=None, help="folder to keep the files in")
    a = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        d = a.keep or Path(tmp)
        d.mkdir(parents=True, exist_ok=True)
        (d / "strokes.yaml").write_text(SCENARIO)
        bioai2d("simulate", "--scenario", str(d / "strokes.yaml"), "--profile", str(RING), "--out", str(d / "strokes.csv"))
        runs = {"model alone": []}
        for g in a.grids:
            rec, pts = make_calibration_recording(load_profile(RING), d / f"cal{g}.mcap", grid=g, span=4.0, seed=3)
            said = bioai2d("calibrate", str(SCENE), "--recording", str(rec), "--points", str(pts),
                           "--out", str(d / f"pad{g}.cal.json"))
            print(f"{g} x {g} points:\n" + "\n".join("  " + ln for ln in said.strip().splitlines() if ln.strip()))
            runs[f"{g} x {g} calibration"] = ["--set", f"locator.calibration={d / f'pad{g}.cal.json'}"]
        for label, extra in runs.items():
            out = d / f"{label.replace(' ', '_')}.jsonl"
            bioai2d("process", str(SCENE), "--input", str(d / "strokes.csv"), "--out", str(out), *extra)
            e = touch_errors(out, d / "strokes.truth.csv")
            print(f"{label:>16}: {e.size} touches, position RMS {np.sqrt(np.mean(e ** 2)):.2f} mm, "
                  f"median {np.median(e):.2f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
