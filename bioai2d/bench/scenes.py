"""``bioai2d bench scenes`` (and ``process``): process-mode throughput of the stock scenes.

For each scene, on a ``touched`` and an ``idle`` recording (4 channels x
10 kHz, :func:`bioai2d.bench.common.recordings`):

* ``graph``: the graph alone, in-process (the recording already parsed:
  the replay caches it, so after one warm-up run this times the stages and
  the runtime), best of ``repeats``, with each stage's busy time; "x RT by
  CPU" divides by the process's CPU time instead of the wall time (on a
  loaded machine the wall time also counts waiting for a core);
* the same with activity gating off, and with gating and demand pruning
  off (in process mode every published topic is written, so pruning can only
  skip stages nothing consumes: the stock scenes have none; live, pruning is
  what idles the classifier, see ``bench cpu``);
* ``command``: ``bioai2d process`` as a user runs it (a subprocess: start-up,
  reading the file and writing the events included), and ``start-up``:
  the same command on a 0.2 s recording (imports, config, building the
  stages, e.g. the locator's tables);
* the floor: one bare ``scipy.signal.sosfilt`` over the whole array, and its
  ratio to the touchpad scene's graph time.
"""

from __future__ import annotations

import asyncio
import dataclasses
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from .common import SCENES, best_of, load_average, quiet_logs, recordings, scene_path, table


def _graph_config(config: str | Path, rec: Path, out: Path, block: float, prune: bool = True, gate: bool = True):
    from ..config import load_config
    from ..runtime import for_processing

    cfg = for_processing(load_config(config), rec, out, block=block)
    return dataclasses.replace(cfg, runtime=cfg.runtime.model_copy(update={"prune": prune, "gate": gate}))


def run_graph(cfg, repeats: int) -> dict[str, Any]:
    """Best-of-``repeats`` wall and CPU time of one in-process run (after a warm-up run)."""
    from ..runtime import Runtime

    best: dict[str, Any] = {"s": float("inf")}
    for k in range(repeats + 1):
        rt = Runtime(cfg)
        rt.build()
        t0, c0 = time.perf_counter(), time.process_time()
        asyncio.run(rt.run())
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if k and dt < best["s"]:  # run 0 warms the replay's cache and the imports
            snap = rt.snapshot()
            best = {"s": dt, "cpu_s": dc, "stages": {n: v["busy_s"] for n, v in snap.items()},
                    "pulses": snap["spikes"]["emitted"] if "spikes" in snap else 0}
    return best


def _command(config: str | Path, rec: Path, out: Path, block: float) -> list[str]:
    return [sys.executable, "-m", "bioai2d.cli", "--log-level", "WARNING", "process", str(config),
            "--input", str(rec), "--out", str(out), "--block", str(block)]


def floor_sosfilt(samples, rate: float, repeats: int) -> float:
    from scipy.signal import sosfilt

    from ..dsp.bandpass import design_bandpass

    sos = design_bandpass(rate, 50.0, 600.0, 4)
    return best_of(lambda: sosfilt(sos, samples, axis=0), repeats)


def bench_scenes(scenes=tuple(SCENES), duration: float = 60.0, block: float = 0.1, repeats: int = 3,
                 command: bool = True, variants: bool = True, png: str | Path | None = "bench_scenes.png",
                 seed: int = 0) -> dict[str, Any]:
    with quiet_logs():
        return _bench_scenes(scenes, duration, block, repeats, command, variants, png, seed)


def _bench_scenes(scenes, duration, block, repeats, command, variants, png, seed) -> dict[str, Any]:
    from ..recording import write_recording

    res: dict[str, Any] = {"duration_s": duration, "block_s": block, "load_before": load_average()}
    rows, stage_rows = [], []
    with tempfile.TemporaryDirectory() as tmp:
        tmpd = Path(tmp)
        recs = recordings(duration, seed)
        paths = {}
        for name, r in recs.items():
            paths[name] = tmpd / f"{name}.mcap"
            write_recording(paths[name], r.samples, r.rate)
        tiny = tmpd / "tiny.mcap"
        write_recording(tiny, recs["idle"].samples[: int(0.2 * recs["idle"].rate)], recs["idle"].rate)
        out = tmpd / "events.jsonl"
        for scene in scenes:
            config = scene_path(scene)
            startup = best_of(lambda: subprocess.run(_command(config, tiny, out, block), check=True), repeats) \
                if command else float("nan")
            for load, path in paths.items():
                kinds = [("default", True, True)]
                if variants:
                    kinds += [("gate off", True, False), ("prune+gate off", False, False)]
                base = None
                for label, prune, gate in kinds:
                    g = run_graph(_graph_config(config, path, out, block, prune, gate), repeats)
                    events = sum(1 for _ in open(out))
                    base = base or g["s"]
                    cmd = float("nan")
                    if command and label == "default":
                        cmd = best_of(lambda: subprocess.run(_command(config, path, out, block), check=True), repeats)
                    rows.append([scene, load, label, g["s"], duration / g["s"], duration / g["cpu_s"],
                                 g["s"] / base, cmd, duration / cmd, startup, duration / (cmd - startup) if cmd > startup else float("nan"),
                                 events])
                    res[(scene, load, label)] = {**g, "x_realtime": duration / g["s"],
                                                 "x_realtime_cpu": duration / g["cpu_s"], "command_s": cmd,
                                                 "startup_s": startup, "events": events}
                    if label == "default":
                        stage_rows.append([scene, load, *(f"{n}={v * 1e3:.0f}" for n, v in g["stages"].items())])
        floor = floor_sosfilt(recs["touched"].samples, recs["touched"].rate, repeats)
    res["floor_sosfilt_s"] = floor
    res["load_after"] = load_average()
    print(table(f"bench scenes: process mode, {duration:g} s of 4 ch x 10 kHz, {block:g} s blocks, best of {repeats} "
                f"(load average {res['load_before']} -> {res['load_after']})",
                ["scene", "load", "variant", "graph s", "graph x RT", "x RT by CPU", "vs default", "command s",
                 "command x RT", "start-up s", "x RT w/o start-up", "events"], rows))
    print("\nper-stage busy time (ms) of the default runs:")
    for r in stage_rows:
        print("  " + "  ".join(r))
    tp = res.get(("touchpad", "touched", "default"))
    print(f"\nfloor: one sosfilt over the whole array {floor * 1e3:.1f} ms = {duration / floor:.0f}x real time"
          + (f"; the touchpad scene (touched) takes {tp['s'] / floor:.1f}x the floor" if tp else ""))
    if tp:
        res["touchpad_over_floor"] = tp["s"] / floor
    idle = res.get(("touchpad", "idle", "default"))
    if tp and idle and tp["pulses"]:
        # What a pulse costs and what 500x would leave it: the idle run is the
        # same front end with no pulses, so the difference is the pulses' own work
        per = (tp["s"] - idle["s"]) / tp["pulses"]
        budget = (duration / 500.0 - idle["s"]) / tp["pulses"]
        res["touchpad_per_pulse_s"], res["touchpad_pulse_budget_s"] = per, budget
        print(f"touchpad, touched: {tp['pulses']} pulses; each costs {per * 1e6:.0f} us beyond the idle run "
              f"({idle['s'] * 1e3:.0f} ms); 500x real time would leave {budget * 1e6:.0f} us per pulse")
    if png:
        from .common import bar_png

        labels = [f"{r[0]} {r[1]} {r[2]}" for r in rows] + ["floor sosfilt"]
        bar_png(png, "process mode: x real time (log), red = 500x", labels, [r[4] for r in rows] + [duration / floor],
                "x", log=True, target=500.0)
        print(f"wrote {png}")
    return res


def bench_process(config: str | Path, duration: float = 60.0, block: float = 0.1, repeats: int = 3,
                  png: str | Path | None = None) -> dict[str, Any]:
    """One scene (any config): ``bench scenes`` for it alone."""
    return bench_scenes((str(config),), duration, block, repeats, command=True, variants=False, png=png)
