"""``bioai2d bench``: figures measured by commands, never by timed tests.

Sub-benchmarks:

* ``process``: ``bioai2d process`` throughput on a generated 4-channel 10 kHz
  recording, in × real time, for a stock scene (default: touchpad), and the
  bare scipy ``sosfilt`` over the same array as the floor.
* ``overhead``: the runtime's own cost per block, with a no-op graph
  (source → N pass-through stages → null sink) at 1 ms blocks.
* ``serial``: the ``serial`` source at 4 channels × 10 kHz over a pty fed by
  ``bioai2d emulate-device``: frames/s, lost frames, parse CPU share
  (see :mod:`bioai2d.serialbench`).
* ``locate``: every locator method against the Cramér–Rao bound over the pad
  at several SNRs, uniform and calibrated non-uniform films, pulses combined
  by the tracker, and a PNG of the error map (see :mod:`bioai2d.locate.bench`).

Ratios are what to compare: the machines are shared and noisy, so each
figure is the best of a few repeats taken in the same run.
"""

from __future__ import annotations

import argparse
import asyncio
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from . import registry
from .messages import Message, SampleBlock
from .stage import Sink, Source, StageParams, Transform

REPO = Path(__file__).resolve().parent.parent


# ------------------------------------------------------------ no-op stages


class _BlockSource(Source):
    outputs = {"samples": SampleBlock}

    class Params(StageParams):
        blocks: int = 10000
        n: int = 10
        rate: float = 10000.0

    async def run(self, emit):
        data = np.zeros((self.params.n, 4))
        for k in range(self.params.blocks):
            await emit("samples", SampleBlock(k * self.params.n, self.params.rate, data=data))
            if k % 64 == 0:
                await asyncio.sleep(0)


class _Pass(Transform):
    inputs = {"samples": SampleBlock}
    outputs = {"samples": SampleBlock}

    class Params(StageParams):
        pass

    def process(self, port, msg):
        return (("samples", msg),)


class _Null(Sink):
    inputs = {"events": Message}

    class Params(StageParams):
        pass

    async def consume(self, port, topic, msg):
        return None


def _register_noop() -> None:
    registry.register("_bench_source", _BlockSource)
    registry.register("_bench_pass", _Pass)
    registry.register("_bench_null", _Null)


def _noop_config(path: Path, blocks: int, n: int, stages: int) -> Path:
    lines = ["nodes:", f"  source: {{plugin: _bench_source, params: {{blocks: {blocks}, n: {n}}}}}"]
    prev = "source"
    for i in range(stages):
        lines.append(f"  p{i}: {{plugin: _bench_pass, inputs: {{samples: {prev}.samples}}}}")
        prev = f"p{i}"
    lines.append(f"  sink: {{plugin: _bench_null, inputs: {{events: {prev}.samples}}}}")
    lines.append("runtime: {watch: false}")
    path.write_text("\n".join(lines) + "\n")
    return path


def bench_overhead(block_ms: float = 1.0, seconds: float = 20.0, stages: int = 3, repeats: int = 3) -> dict[str, Any]:
    from .config import load_config
    from .runtime import Runtime

    _register_noop()
    rate = 10000.0
    n = max(1, int(round(block_ms * 1e-3 * rate)))
    blocks = int(seconds * rate / n)
    out: dict[str, Any] = {"block_ms": n / rate * 1e3, "blocks": blocks, "stages": stages}
    with tempfile.TemporaryDirectory() as tmp:
        for k in (0, stages):
            cfg = load_config(_noop_config(Path(tmp) / f"noop{k}.yaml", blocks, n, k))
            best = float("inf")
            for _ in range(repeats):
                rt = Runtime(cfg)
                rt.build()
                t0 = time.perf_counter()
                asyncio.run(rt.run())
                best = min(best, time.perf_counter() - t0)
            out[f"s_{k}_stages"] = best
    per_block = out[f"s_{stages}_stages"] / blocks
    per_hop = (out[f"s_{stages}_stages"] - out["s_0_stages"]) / blocks / max(stages, 1)
    out["us_per_block_source_to_sink"] = out["s_0_stages"] / blocks * 1e6
    out["us_per_block"] = per_block * 1e6
    out["us_per_stage_hop"] = per_hop * 1e6
    # At 1 ms blocks, the share of one core the runtime itself takes.
    out["core_share_at_block_rate"] = per_block * rate / n
    return out


# ---------------------------------------------------------------- process


def bench_process(
    config: str | Path = REPO / "configs" / "touchpad.yaml",
    duration: float = 60.0,
    block: float = 0.1,
    repeats: int = 3,
    seed: int = 0,
) -> dict[str, Any]:
    """``bioai2d process`` on a generated recording, as a user runs it (a subprocess,
    start-up and file reading included) for each recording format, and the graph
    alone (in-process, the file already parsed); the floor is one sosfilt call."""
    import subprocess
    import sys

    from scipy.signal import sosfilt

    from .config import load_config
    from .dsp.bandpass import design_bandpass
    from .recording import write_recording
    from .runtime import Runtime, for_processing
    from .sensor.demo_recording import generate

    out: dict[str, Any] = {"config": str(config), "duration_s": duration, "block_s": block}
    with tempfile.TemporaryDirectory() as tmp:
        rec = generate(duration=duration, seed=seed)
        paths = {"csv": rec.write(Path(tmp) / "bench.csv")[0], "mcap": Path(tmp) / "bench.mcap"}
        write_recording(paths["mcap"], rec.samples, rec.rate)
        events_path = Path(tmp) / "events.jsonl"
        for fmt, path in paths.items():
            cmd = [sys.executable, "-m", "bioai2d.cli", "--log-level", "WARNING", "process", str(config),
                   "--input", str(path), "--out", str(events_path), "--block", str(block)]
            best = float("inf")
            for _ in range(repeats):
                t0 = time.perf_counter()
                subprocess.run(cmd, check=True)
                best = min(best, time.perf_counter() - t0)
            out[f"cli_{fmt}_s"] = best
            out[f"cli_{fmt}_x_realtime"] = duration / best
        out["events"] = sum(1 for _ in open(events_path))
        # In-process: the replay caches the parsed file, so after one warm-up run
        # this times the graph alone.
        cfg = for_processing(load_config(config), paths["mcap"], events_path, block=block)
        times = []
        for _ in range(repeats + 1):
            rt = Runtime(cfg)
            t0 = time.perf_counter()
            rt.build()
            asyncio.run(rt.run())
            times.append(time.perf_counter() - t0)
        best = min(times[1:])
        out["graph_s"] = best
        out["graph_x_realtime"] = duration / best
        sos = design_bandpass(10000.0, 50.0, 600.0, 4)
        fbest = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            sosfilt(sos, rec.samples, axis=0)
            fbest = min(fbest, time.perf_counter() - t0)
        out["floor_sosfilt_s"] = fbest
        out["floor_x_realtime"] = duration / fbest
        out["graph_over_floor"] = best / fbest
    return out


def _print(title: str, res: dict[str, Any]) -> None:
    print(title)
    for k, v in res.items():
        print(f"  {k:32s} {v:.4g}" if isinstance(v, float) else f"  {k:32s} {v}")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="bioai2d bench")
    sub = ap.add_subparsers(dest="which", required=True)
    p = sub.add_parser("process", help="process-mode throughput of a scene, × real time")
    p.add_argument("--config", default=str(REPO / "configs" / "touchpad.yaml"))
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--block", type=float, default=0.1)
    p.add_argument("--repeats", type=int, default=3)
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
    p.add_argument("--sections", default="uniform,nonuniform,combined,e2e")
    p.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    if a.which == "locate":
        from .locate.bench import bench_locate

        bench_locate(tuple(float(v) for v in a.snr.split(",")), tuple(int(v) for v in a.tables.split(",")),
                     a.grid, a.trials, a.png or None, a.seed, a.sections)
        return 0
    if a.which == "serial":
        from .serialbench import bench_serial

        _print("bench serial", bench_serial(a.seconds, a.rate, a.frame, a.mode, a.poll, fmt=a.fmt))
        return 0
    if a.which == "process":
        _print("bench process", bench_process(a.config, a.duration, a.block, a.repeats))
    else:
        _print("bench overhead", bench_overhead(a.block_ms, a.seconds, a.stages, a.repeats))
    return 0
