"""``bioai2d bench serial``: the serial path at full rate, over a real pty.

``bioai2d emulate-device`` runs in its own process (so its cost is not
counted) and streams 4 channels at ``rate`` into a pty; this process runs the
``serial`` source into a null sink under the real runtime. After a warm-up,
over ``seconds``:

* ``frames_per_s`` / ``samples_per_s`` received, and ``lost_frames``: samples
  the sequence numbers say are missing, in frames (the target is 0), plus
  ``corrupt`` frames and ``overruns``;
* ``parse_cpu_share``: CPU time spent in the read callback (parse, convert,
  place), per second of wall time, i.e. the share of one core (target < 5 %);
* ``process_cpu_share``: this whole process (runtime, event loop, reads, the
  null sink), the ceiling of what the serial path costs;
* ``full_read_ms``: the parse of one read of the largest size the stage
  takes at once (``READ_SIZE`` bytes, e.g. after a stall), measured
  in-process: the longest the read callback can hold the event loop;
* ``loop_lag_ms_max`` / ``_p99``: how late a 1 ms timer fires, i.e. how long
  the event loop is ever held, measured after the CPU window (the probe's
  own wakeups cost CPU); ``idle_loop_lag_*`` is the same probe before the
  graph starts: the OS's scheduling noise on this machine.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np


async def _lag_probe(lags: list[float], stop: asyncio.Event) -> None:
    loop = asyncio.get_running_loop()
    while not stop.is_set():
        t = loop.time()
        await asyncio.sleep(0.001)
        lags.append(loop.time() - t - 0.001)


async def _measure(cfg_path: Path, seconds: float, warmup: float, frame: int) -> dict[str, Any]:
    from .config import load_config
    from .runtime import Runtime

    async def probe(duration: float) -> np.ndarray:
        lags: list[float] = []
        stop = asyncio.Event()
        task = asyncio.create_task(_lag_probe(lags, stop))
        await asyncio.sleep(duration)
        stop.set()
        await task
        return np.array(lags) * 1e3 if lags else np.zeros(1)

    idle_lag = await probe(2.0)  # the machine's own scheduling noise, for comparison
    rt = Runtime(load_config(cfg_path))
    rt.build()
    await rt.start()
    try:
        stage = rt.nodes["source"].stage
        t_end = time.monotonic() + 15.0
        while stage.stats.frames == 0:
            if time.monotonic() > t_end:
                raise RuntimeError("bench serial: no frame arrived from the emulator within 15 s")
            await asyncio.sleep(0.05)
        await asyncio.sleep(warmup)
        st = stage.stats
        snap = lambda: (time.monotonic(), time.process_time(), stage.parse_s, st.frames, st.samples,  # noqa: E731
                        st.missing, st.gaps, st.corrupt, stage.overrun_samples, stage.reads, stage.blocks)
        a = snap()
        await asyncio.sleep(seconds)
        b = snap()
        lag = await probe(min(seconds, 3.0))  # separately: the probe's own wakeups cost CPU
    finally:
        await rt.stop()
    wall = b[0] - a[0]
    d = [y - x for x, y in zip(a, b)]
    return {
        "seconds": wall,
        "frames_per_s": d[3] / wall,
        "samples_per_s": d[4] / wall,
        "lost_frames": d[5] / frame,
        "gaps": d[6],
        "corrupt": d[7],
        "overrun_samples": d[8],
        "parse_cpu_share": d[2] / wall,
        "process_cpu_share": d[1] / wall,
        "reads_per_s": d[9] / wall,
        "blocks_per_s": d[10] / wall,
        "loop_lag_ms_p99": float(np.percentile(lag, 99)),
        "loop_lag_ms_max": float(lag.max()),
        "idle_loop_lag_ms_p99": float(np.percentile(idle_lag, 99)),
        "idle_loop_lag_ms_max": float(idle_lag.max()),
    }


def _full_read_ms(fmt: int, mode: str) -> float:
    """Milliseconds to parse one READ_SIZE read (best of 20): the callback's worst case."""
    from bioai2d_plugins.serial_source import READ_SIZE

    from .emulate import DeviceStream
    from .serialproto import FrameParser, IndexClock, LineParser

    sig = np.random.default_rng(0).normal(0, 0.05, (20000, 4))
    wire = DeviceStream(sig, mode=mode, fmt=fmt, scale=2.98e-7 if fmt > 2 else 1e-4, line_counter=True).next_frames(400)
    chunk = wire[:READ_SIZE]
    best = float("inf")
    for _ in range(20):
        parser = FrameParser() if mode == "binary" else LineParser()
        parser.feed(wire[READ_SIZE : READ_SIZE + 400])  # in sync, as mid-stream
        clock = IndexClock(10000.0)
        t0 = time.perf_counter()
        placed, _ = clock.place(parser.feed(chunk), 0.0)
        for pl in placed:
            pl.raw * 1e-4  # noqa: B018 - the conversion to volts the stage does per block
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def bench_serial(
    seconds: float = 10.0,
    rate: float = 10000.0,
    frame: int = 10,
    mode: str = "binary",
    poll: float = 0.005,
    warmup: float = 1.0,
    fmt: int | None = None,
) -> dict[str, Any]:
    from .bench import _register_noop

    _register_noop()
    out: dict[str, Any] = {"mode": mode, "rate": rate, "frame": frame, "poll": poll}
    with tempfile.TemporaryDirectory() as tmp:
        link = Path(tmp) / "device"
        stats = Path(tmp) / "emulator.json"
        cmd = [sys.executable, "-m", "bioai2d.cli", "emulate-device", "--link", str(link), "--rate", str(rate),
               "--frame", str(frame), "--mode", mode, "--stats", str(stats)]
        if mode == "line":
            cmd.append("--line-counter")  # so that lost lines are counted too
        scale = ""
        if fmt is not None:  # default: what the sensor profile's ADC needs (int24)
            cmd += ["--format", str(fmt), "--scale", "1e-4"]
            scale = ", scale: 1.0e-4"
        emu = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            if not emu.stdout or not emu.stdout.readline():
                raise RuntimeError(f"bench serial: the emulator did not start: {emu.stderr.read() if emu.stderr else ''}")
            cfg = Path(tmp) / "serial.yaml"
            cfg.write_text(
                "nodes:\n"
                f"  source: {{plugin: serial, params: {{port: '{link}', rate: {rate}, mode: {mode}, "
                f"poll: {poll}, report_interval: 0{scale}}}}}\n"
                "  sink: {plugin: _bench_null, inputs: {events: [source.samples, source.gap]}}\n"
                "runtime: {watch: false}\n"
            )
            out.update(asyncio.run(_measure(cfg, seconds, warmup, frame)))
        finally:
            emu.terminate()
            try:
                emu.wait(10)
            except subprocess.TimeoutExpired:
                emu.kill()
        if stats.exists():
            emu_stats = json.loads(stats.read_text())
            out["format"] = emu_stats["format"]
            out["full_read_ms"] = _full_read_ms(int(emu_stats["format"]), mode)
            out["emulator_frames"] = emu_stats["frames"]
            out["emulator_bytes"] = emu_stats["bytes"]
            out["emulator_overflow_frames"] = emu_stats["overflow"]  # includes the time before the port opened
            out["emulator_max_late_s"] = emu_stats["max_late"]  # > ~0.2 s: the emulator itself was starved
    return out
