"""Shared by the sub-benchmarks: recordings, timing, tables and bar-chart PNGs."""

from __future__ import annotations

import contextlib
import logging
import math
import os
import time
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parent.parent.parent


def _configs() -> Path:
    """The stock scenes: the clone's configs/, or the same files installed as bioai2d_scenes."""
    if (REPO / "configs" / "touchpad.yaml").is_file():
        return REPO / "configs"
    import importlib.util

    spec = importlib.util.find_spec("bioai2d_scenes")
    if spec is not None and spec.submodule_search_locations:
        return Path(list(spec.submodule_search_locations)[0])
    return REPO / "configs"


CONFIGS = _configs()
#: The stock scenes (4 channels x 10 kHz), by name.
SCENES = {"touchpad": CONFIGS / "touchpad.yaml", "robot_dog": CONFIGS / "robot_dog.yaml"}


def scene_path(name: str) -> Path:
    return SCENES.get(name, Path(name))


def recordings(duration: float, seed: int = 0) -> dict[str, Any]:
    """The two loads: ``touched`` (the scripted demo session: presses and strokes
    all the time, ~18 pulses/s) and ``idle`` (the same front end, nobody touching)."""
    from ..sensor.demo_recording import generate

    return {"touched": generate(duration=duration, seed=seed),
            "idle": generate(duration=duration, seed=seed, start=duration + 1.0)}


@contextlib.contextmanager
def quiet_logs():
    """The in-process runs' start/stop lines off while benchmarking (restored after)."""
    lg = logging.getLogger("bioai2d")
    old = lg.level
    lg.setLevel(logging.WARNING)
    try:
        yield
    finally:
        lg.setLevel(old)


def best_of(fn: Callable[[], Any], repeats: int) -> float:
    best = math.inf
    for _ in range(max(1, repeats)):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def load_average() -> str:
    try:
        return " ".join(f"{v:.2f}" for v in os.getloadavg())
    except OSError:
        return "?"


def table(title: str, head: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A plain-text table; floats to 4 significant digits."""
    def cell(v: Any) -> str:
        if isinstance(v, float):
            return "-" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    cells = [[cell(v) for v in r] for r in rows]
    w = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(head)]
    out = [title, "  ".join(h.ljust(w[i]) for i, h in enumerate(head)), "  ".join("-" * x for x in w)]
    out += ["  ".join(c.rjust(w[i]) if i else c.ljust(w[i]) for i, c in enumerate(r)) for r in cells]
    return "\n".join(out)


def bar_png(path: str | Path, title: str, labels: Sequence[str], values: Sequence[float], unit: str = "",
            log: bool = False, target: float | None = None) -> Path:
    """A horizontal bar chart (5x7 font of bioai2d.classify.png), one bar per label;
    ``target`` draws a red vertical line."""
    from ..classify.png import text
    from ..png import write_png

    vals = np.array([v if v is not None and math.isfinite(v) else 0.0 for v in values], dtype=float)
    lab_w = 6 * max([len(s) for s in labels] + [4]) + 8
    bar_w, row_h, top = 360, 14, 22
    h = top + row_h * len(labels) + 12
    img = np.full((h, lab_w + bar_w + 90, 3), 255, np.uint8)
    text(img, 4, 4, title[: (img.shape[1] - 8) // 6])
    hi = max([*vals.tolist(), target or 0.0, 1e-300])

    def xpos(v: float) -> int:
        if log:
            lo = max(min([x for x in vals.tolist() + [target or hi] if x > 0] or [1.0]) / 2, 1e-300)
            f = (math.log10(max(v, lo)) - math.log10(lo)) / max(math.log10(hi) - math.log10(lo), 1e-12)
        else:
            f = v / hi
        return lab_w + int(round(max(0.0, min(1.0, f)) * bar_w))

    for i, (s, v) in enumerate(zip(labels, vals)):
        y = top + i * row_h
        text(img, 4, y + 3, s)
        img[y + 2: y + row_h - 2, lab_w: xpos(v)] = (70, 110, 190)
        text(img, xpos(v) + 4, y + 3, f"{v:.3g}{unit}")
    if target is not None:
        img[top - 4: h - 8, xpos(target): xpos(target) + 1] = (220, 30, 30)
    return write_png(path, img)
