"""``bioai2d bench``: figures measured by commands, never by timed tests.

Sub-benchmarks (docs/bench.md has the figures and what they mean):

* ``scenes``: each stock scene in process mode, touched and idle: the graph
  alone, the whole ``bioai2d process`` command and its start-up, each stage's
  share, activity gating and demand pruning off, and the floor (one bare
  sosfilt) (:mod:`.scenes`); ``process`` is the same for one config;
* ``latency``: block arrival at the source -> touch event at a websocket
  client, p50/p99, at 1 ms and 10 ms blocks (:mod:`.live`);
* ``cpu``: ``bioai2d run`` live at 10 kHz: CPU per second of signal idle and
  touched, peak RSS, what pruning and gating save (:mod:`.live`);
* ``pareto``: run time against error for each knob (:mod:`.pareto`);
* ``overhead``: the runtime's own cost per block with a no-op graph (:mod:`.noop`);
* ``serial``: the serial source over a pty at 10 kHz (:mod:`bioai2d.serialbench`);
* ``locate``: the locator methods against the Cramer-Rao bound (:mod:`bioai2d.locate.bench`);
* ``all``: scenes, latency, cpu, pareto, with the targets checked at the end.

Ratios are what to compare: the machines are shared and noisy, so each
figure is the best of a few repeats taken in the same run, and the load
average is printed with it.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from .common import CONFIGS, SCENES
from .noop import _register_noop, bench_overhead  # noqa: F401  (serialbench uses _register_noop)

#: The issue's targets: (what, limit, unit).
TARGETS = {
    "touchpad x real time (process, touched)": (500.0, "x", "min"),
    "touchpad x real time (process, touched, by CPU)": (500.0, "x", "min"),
    "touchpad x real time (process, idle)": (500.0, "x", "min"),
    "touchpad x real time (process, idle, by CPU)": (500.0, "x", "min"),
    "robot_dog x real time (process, touched)": (50.0, "x", "min"),
    "robot_dog x real time (process, touched, by CPU)": (50.0, "x", "min"),
    "robot_dog x real time (process, idle)": (50.0, "x", "min"),
    "live p99 beyond the block (1 ms blocks)": (2.0, "ms", "max"),
    "live p99 beyond the block (10 ms blocks)": (2.0, "ms", "max"),
    "idle CPU, touchpad live 10 kHz": (3.0, "%", "max"),
    "idle CPU, robot_dog live 10 kHz": (3.0, "%", "max"),
    "peak RSS (largest live run)": (300.0, "MB", "max"),
}


def _print(title: str, res: dict[str, Any]) -> None:
    print(title)
    for k, v in res.items():
        print(f"  {k:32s} {v:.4g}" if isinstance(v, float) else f"  {k:32s} {v}")


def check_targets(measured: dict[str, float]) -> str:
    from .common import table

    rows = []
    for name, (limit, unit, kind) in TARGETS.items():
        v = measured.get(name)
        if v is None:
            continue
        ok = v >= limit if kind == "min" else v <= limit
        ratio = v / limit
        rows.append([name, v, f"{'>=' if kind == 'min' else '<='} {limit:g} {unit}", ratio,
                     "met" if ok else "MISSED"])
    return table("targets", ["target", "measured", "limit", "measured/limit", ""], rows)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bioai2d bench")
    sub = ap.add_subparsers(dest="which", required=True)
    p = sub.add_parser("scenes", help="each stock scene in process mode: x real time, start-up, stages, skipping, floor")
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names or config paths")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of 4 ch x 10 kHz signal")
    p.add_argument("--block", type=float, default=0.1)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--no-command", action="store_true", help="skip the subprocess (whole-command) runs")
    p.add_argument("--png", default="bench_scenes.png", help="bar chart to write ('' for none)")
    p = sub.add_parser("process", help="one scene's process-mode throughput, x real time")
    p.add_argument("--config", default=str(CONFIGS / "touchpad.yaml"))
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--block", type=float, default=0.1)
    p.add_argument("--repeats", type=int, default=3)
    p = sub.add_parser("latency", help="live: block arrival at the source -> event at a websocket client")
    p.add_argument("--scene", default="touchpad")
    p.add_argument("--blocks-ms", default="1,10")
    p.add_argument("--seconds", type=float, default=60.0, help="seconds of touched signal per block length (~18 touches/s: 60 s gives ~1100 events, so the p99 is not a handful of them)")
    p.add_argument("--png", default="bench_latency.png")
    p.add_argument("--no-gate", action="store_true", help="activity gating off")
    p = sub.add_parser("cpu", help="live: CPU per second of signal idle and touched, peak RSS, pruning and gating")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--warmup", type=float, default=3.0)
    p.add_argument("--png", default="bench_cpu.png")
    p = sub.add_parser("pareto", help="run time against error for the filter, detector, locator, CWT and model knobs")
    p.add_argument("--sections", default="filter,detector,locator,cwt,classifier",
                   help="comma-separated; detector includes trains (dense trains, two fingers) and strokes, "
                   "which also run alone")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--models", default="", help="comma-separated extra ONNX models for the classifier section")
    p.add_argument("--participants", type=int, default=3, help="held-out simulated participants (classifier)")
    p.add_argument("--seconds", type=float, default=5.0, help="seconds per label per participant (classifier)")
    p = sub.add_parser("all", help="scenes, latency, cpu and pareto, then the targets")
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--out", default=".", help="directory for the PNGs")
    p.add_argument("--pareto", default="filter,detector,locator,cwt,classifier")
    p = sub.add_parser("overhead", help="runtime cost per block with a no-op graph")
    p.add_argument("--block-ms", type=float, default=1.0)
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of signal pushed through")
    p.add_argument("--stages", type=int, default=3)
    p.add_argument("--repeats", type=int, default=3)
    p = sub.add_parser("serial", help="serial source over a pty at full rate: lost frames, parse CPU share")
    p.add_argument("--seconds", type=float, default=10.0)
    p.add_argument("--rate", type=float, default=10000.0)
    p.add_argument("--frame", type=int, default=10, help="samples per frame")
    p.add_argument("--mode", choices=("binary", "line"), default="binary")
    p.add_argument("--poll", type=float, default=0.005, help="the stage's read batching pause (s)")
    p.add_argument("--format", type=int, choices=(2, 3, 4), default=None, dest="fmt",
                   help="bytes per value in the frames (default: the sensor profile's ADC)")
    p = sub.add_parser("locate", help="locator methods vs the Cramer-Rao bound: RMSE, pixels, us per spike")
    p.add_argument("--snr", default="30,100,300,1000,3000", help="comma-separated SNRs (sum of amplitudes / sigma)")
    p.add_argument("--tables", default="32,64,128,256", help="isoline table resolutions")
    p.add_argument("--grid", type=int, default=12, help="positions per axis")
    p.add_argument("--trials", type=int, default=200, help="pulses per position")
    p.add_argument("--png", default="locate_error.png", help="error map to write ('' for none)")
    p.add_argument("--sections", default="speed,uniform,nonuniform,combined,e2e",
                   help="which parts to run (speed: us per spike of ratio/isoline/ml/bayes, interleaved)")
    p.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.which == "locate":
        from ..locate.bench import bench_locate

        bench_locate(tuple(float(v) for v in a.snr.split(",")), tuple(int(v) for v in a.tables.split(",")),
                     a.grid, a.trials, a.png or None, a.seed, a.sections)
    elif a.which == "serial":
        from ..serialbench import bench_serial

        _print("bench serial", bench_serial(a.seconds, a.rate, a.frame, a.mode, a.poll, fmt=a.fmt))
    elif a.which == "overhead":
        _print("bench overhead", bench_overhead(a.block_ms, a.seconds, a.stages, a.repeats))
    elif a.which == "scenes":
        from .scenes import bench_scenes

        bench_scenes(tuple(s for s in a.scenes.split(",") if s), a.duration, a.block, a.repeats,
                     command=not a.no_command, png=a.png or None)
    elif a.which == "process":
        from .scenes import bench_process

        bench_process(a.config, a.duration, a.block, a.repeats)
    elif a.which == "latency":
        from .live import bench_latency

        bench_latency(a.scene, tuple(float(v) for v in a.blocks_ms.split(",")), a.seconds, png=a.png or None,
                      gate=not a.no_gate)
    elif a.which == "cpu":
        from .live import bench_cpu

        bench_cpu(a.seconds, a.warmup, png=a.png or None)
    elif a.which == "pareto":
        from .pareto import bench_pareto

        bench_pareto(a.sections, a.duration, a.repeats, [m for m in a.models.split(",") if m],
                     a.participants, a.seconds)
    elif a.which == "all":
        return bench_all(a.duration, a.repeats, Path(a.out), a.pareto)
    return 0


def bench_all(duration: float, repeats: int, out: Path, pareto: str) -> int:
    from .live import bench_cpu, bench_latency
    from .pareto import bench_pareto
    from .scenes import bench_scenes

    out.mkdir(parents=True, exist_ok=True)
    m: dict[str, float] = {}
    sc = bench_scenes(duration=duration, repeats=repeats, png=out / "bench_scenes.png")
    for scene in ("touchpad", "robot_dog"):
        for load in ("touched", "idle"):
            r = sc.get((scene, load, "default"))
            if r:
                m[f"{scene} x real time (process, {load})"] = r["x_realtime"]
                m[f"{scene} x real time (process, {load}, by CPU)"] = r["x_realtime_cpu"]
    print()
    lat = bench_latency(png=out / "bench_latency.png")
    for bms in (1.0, 10.0):
        if bms in lat:
            m[f"live p99 beyond the block ({bms:g} ms blocks)"] = lat[bms]["p99_ms"]
    print()
    cpu = bench_cpu(png=out / "bench_cpu.png")
    for (scene, load, topics, prune, gate), r in ((k, v) for k, v in cpu.items() if isinstance(k, tuple)):
        if load == "idle" and prune and gate:
            m[f"idle CPU, {scene} live 10 kHz"] = r["cpu_pct"]
    rss = [v["rss_mb"] for k, v in cpu.items() if isinstance(k, tuple)]
    if rss:
        m["peak RSS (largest live run)"] = max(rss)
    print()
    if pareto:
        bench_pareto(pareto, duration, max(1, repeats - 1))
        print()
    print(check_targets(m))
    return 0
