"""A simulated calibration session: touches at a grid of known points, and its points file.

For tests, the bench and trying ``bioai2d calibrate`` without a pad: the
simulator (its public API: a scenario, :func:`bioai2d.sensor.simulator.simulate`)
performs a ``touch`` (light) or ``press`` (2-15 N) in a 10 mm region around each
grid point, on the profile given (e.g. the coffee-ring film the nominal model
gets wrong). The points file is written from the ground truth: one row per
true pulse, a few ms around it, at the hair that fired and with its force, as
a probe at a known position with a load cell would give. Rows at the same
position are pooled by ``bioai2d calibrate`` into one point.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


class _NoLines:
    def line(self, loc) -> int:  # scenario_from_data's line lookup (no YAML file here)
        return 0


def calibration_scenario(width: float, height: float, grid: int = 7, margin: float = 5.0, span: float = 5.0,
                         seed: int = 11, forces: bool = True):
    from ..sensor.scenario import scenario_from_data

    g = np.linspace(margin, width - margin, grid)
    gy = np.linspace(margin, height - margin, grid)
    steps: list[dict] = [{"rest": 0.5}]
    k = 0
    for x in g:
        for y in gy:
            x0, y0 = min(max(x - 5.0, 0.0), width - 10.0), min(max(y - 5.0, 0.0), height - 10.0)
            gesture = "press" if forces and k % 2 else "touch"
            steps.append({"gesture": gesture, "emotion": "neutral", "duration": span,
                          "region": [float(x0), float(y0), float(x0 + 10.0), float(y0 + 10.0)]})
            steps.append({"rest": 0.3})
            k += 1
    data = {"version": 1, "name": "calibration", "seed": seed, "participants": {"count": 1},
            "session": steps}
    return scenario_from_data(data, file="<calibration>", lines=_NoLines(), pad=(width, height))


def write_points(path: str | Path, pulses, before: float = 0.002, after: float = 0.004) -> Path:
    """One row per true pulse: t_start,t_end,x,y,force (the detector's peak lags the
    current's by the bandpass delay, ~1 ms, hence the asymmetric window)."""
    path = Path(path)
    lines = ["# calibration points from the simulator's ground truth: one row per pulse",
             "t_start,t_end,x,y,force"]
    for t, x, y, f in zip(pulses.t, pulses.x, pulses.y, pulses.force):
        lines.append(",".join(repr(float(v)) for v in (t - before, t + after, x, y, f)))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def make_calibration_recording(profile, out: str | Path, grid: int = 7, margin: float = 5.0, span: float = 5.0,
                               seed: int = 11, noise: float | None = None) -> tuple[Path, Path]:
    """Simulate the session on ``profile``; write ``out`` (``.csv`` or ``.mcap``) and
    ``<stem>.points.csv``; return both paths."""
    from ..sensor.artefacts import Artefacts
    from ..sensor.simulator import simulate

    sc = calibration_scenario(profile.pad.width, profile.pad.height, grid, margin, span, seed)
    art = None
    if noise is not None:
        art = Artefacts.model_validate({"noise": {"rms": noise}})
    res = simulate(profile, sc, artefacts=art)
    out = Path(out)
    if out.suffix.lower() == ".csv":
        res.write_csv(out)
    else:
        from ..recording import write_recording

        write_recording(out, res.samples, res.rate, profile.to_dict(), pulses=res.pulse_rows(),
                        gestures=res.gesture_rows(), comments=res.comments())
    pts = write_points(out.with_name(out.stem + ".points.csv"), res.pulses)
    return out, pts
