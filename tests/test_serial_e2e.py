"""End to end over the serial path: ``bioai2d emulate-device`` (a subprocess streaming a recording with
known touches as COBS frames into a pty, at real time) -> the real runtime with a scene reading it
through the ``serial`` source -> bandpass -> spikes -> locator -> a JSON-lines sink: touches arrive,
where the recording says they are."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bioai2d.config import load_config
from bioai2d.runtime import Runtime
from bioai2d.sensor.demo_recording import generate

BIN = [sys.executable, "-m", "bioai2d.cli"]
POSITION_TOLERANCE_MM = 6.0  # as tests/test_e2e.py: the ratio locator in the pad's central region


def read_events(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


async def test_emulated_device_to_touch_events(tmp_path):
    rec = generate(duration=8.0, seed=3)
    csv, _ = rec.write(tmp_path / "rec.csv")
    link = tmp_path / "ttyBIOAI"
    emu = subprocess.Popen([*BIN, "emulate-device", "--input", str(csv), "--link", str(link)],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    out = tmp_path / "events.jsonl"
    cfg = tmp_path / "serial_scene.yaml"
    cfg.write_text(
        "nodes:\n"
        f"  source: {{plugin: serial, params: {{port: '{link}'}}}}\n"  # scale, rate: the profile's ADC
        "  filter: {plugin: bandpass, inputs: {samples: source.samples}}\n"
        "  spikes: {plugin: spike_detector, inputs: {samples: filter.filtered}}\n"
        "  locator: {plugin: locator, inputs: {spike: spikes.spike}}\n"
        f"  out: {{plugin: jsonl, inputs: {{events: [locator.touch, source.gap]}}, "
        f"params: {{path: '{out}', status: true, flush_interval: 0.05}}}}\n"
        "runtime: {watch: false}\n"
    )
    try:
        pty_path = await asyncio.wait_for(asyncio.to_thread(emu.stdout.readline), 30)
        assert pty_path.startswith("/dev/"), emu.stderr.read()
        rt = Runtime(load_config(cfg))
        rt.build()
        await rt.start()
        try:
            t_end = time.monotonic() + 30
            while sum(e["topic"] == "touch" for e in read_events(out)) < 40:
                assert time.monotonic() < t_end, "no touches arrived"
                assert emu.poll() is None, emu.stderr.read()
                await asyncio.sleep(0.1)
        finally:
            await rt.stop()
    finally:
        emu.terminate()
        emu.wait(10)

    events = read_events(out)
    status = [e for e in events if e["topic"] == "status" and e["node"] == "source"]
    (synced,) = [e for e in status if e["kind"] == "synced"]
    assert synced["index"] == 0 and synced["gap"] == 0
    # While the emulator streamed before this graph opened the port, its buffer
    # overflowed: that shows as a gap in the backlog read first, exact (from
    # the sequence numbers); once streaming, nothing is lost at 10 kHz.
    gap_events = [e for e in events if e["topic"] == "gap"]
    assert all(g["exact"] and g["reason"] == "seq" for g in gap_events), gap_events
    assert all(g["at"] < 0.5 for g in gap_events), gap_events
    # Stream index i is device sample seq0 + i, i.e. recording row (seq0 + i) mod n.
    seq0, n = synced["seq"], rec.samples.shape[0]
    touches = [e for e in events if e["topic"] == "touch"]
    assert len(touches) >= 40
    errors = []
    for ev in touches:
        row = (round(ev["t"] * rec.rate) + seq0) % n
        k = int(np.argmin(np.abs(rec.truth_index - row)))
        assert abs(int(rec.truth_index[k]) - row) <= 20, f"a touch at row {row} matches no true pulse"
        errors.append(np.hypot(ev["x"] - rec.truth_x[k], ev["y"] - rec.truth_y[k]))
        assert ev["sigma"] > 0 and ev["force"] > 0
    assert max(errors) < POSITION_TOLERANCE_MM, f"max position error {max(errors):.2f} mm"


async def test_emulator_unplug_and_replug_each_connection_is_exactly_the_recording(tmp_path):
    import stages  # noqa: F401  (registers t_collect)
    from stages import Collect

    from bioai2d.csvio import read_csv
    from bioai2d.serialproto import quantize

    rec = generate(duration=4.0, seed=5)
    csv, _ = rec.write(tmp_path / "rec.csv")
    link = tmp_path / "ttyBIOAI"
    emu = subprocess.Popen([*BIN, "emulate-device", "--input", str(csv), "--link", str(link), "--format", "2",
                            "--scale", "1e-4", "--unplug-every", "0.7", "--unplug-for", "0.3"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    cfg = tmp_path / "g.yaml"
    cfg.write_text(
        "nodes:\n"
        f"  source: {{plugin: serial, params: {{port: '{link}', scale: 1.0e-4, offset: 0.0, report_interval: 0,"
        " reconnect_initial: 0.05, reconnect_max: 0.1}}\n"
        "  sink: {plugin: t_collect, inputs: {events: [source.samples, source.gap]}}\n"
        "runtime: {watch: false}\n"
    )
    try:
        assert (await asyncio.wait_for(asyncio.to_thread(emu.stdout.readline), 30)).startswith("/dev/")
        rt = Runtime(load_config(cfg))
        rt.build()
        await rt.start()
        sink = Collect.instances["sink"]
        try:
            t_end = time.monotonic() + 30
            while len([s for s in sink.status if s.kind == "synced"]) < 3:
                assert time.monotonic() < t_end, [(s.kind, s.detail) for s in sink.status]
                await asyncio.sleep(0.05)
        finally:
            await rt.stop()
    finally:
        emu.terminate()
        emu.wait(10)
    kinds = [s.kind for s in sink.status if s.node == "source"]
    assert kinds.count("disconnected") >= 2 and kinds.count("reconnected") >= 2
    synced = [s.detail for s in sink.status if s.kind == "synced"]
    blocks = [m for t, m in sink.got if t == "samples"]
    n = rec.samples.shape[0]
    # what the emulator streams: the CSV's values (7 digits), quantised as an int16 ADC at 0.1 mV
    expect = quantize(read_csv(csv).data, 1e-4, 0.0, 2).astype(np.int16) * 1e-4
    # Within each connection, stream index i is device sample seq + (i - index): exactly the recording.
    bounds = [d["index"] for d in synced] + [float("inf")]
    checked = 0
    for b in blocks:
        k = max(j for j, start in enumerate(bounds[:-1]) if start <= b.index)
        rows = (synced[k]["seq"] + b.index - synced[k]["index"] + np.arange(b.n)) % n
        assert np.array_equal(b.data, expect[rows])
        checked += b.n
    assert checked > 10000
    gaps = [m for t, m in sink.got if t == "gap"]
    assert [g.reason for g in gaps if g.reason == "reconnect"] and all(g.missing >= 0 for g in gaps)
    for d in synced[1:]:  # every replug jumped the index forward: time stays the sample index
        assert d["gap"] > 0


@pytest.mark.parametrize("mode", ["binary", "line"])
def test_a_long_read_pause_loses_nothing_from_a_device_at_full_rate(mode):
    """``poll`` may ask for pauses (up to 50 ms) in which a 10 kHz stream brings more than one tty
    read takes (4 kB) and, in line mode (~0.4 MB/s), more than the pty holds; the emulator, like a
    device, drops what the pty cannot take. The reader reads again at once after a 4 kB read and
    cuts its pause to the measured byte rate, so every frame arrives, in fewer reads than frames
    (before: a quarter of the binary frames lost, and a few lines in line mode)."""
    from bioai2d.serialbench import bench_serial

    r = bench_serial(seconds=3.0, poll=0.05, warmup=0.5, mode=mode)
    assert r["emulator_frames"] > 2000  # (the stream ran: ~1000 frames or ~10000 lines a second)
    assert r["lost_frames"] == 0 and r["gaps"] == 0 and r["corrupt"] == 0
    assert 0 < r["reads_per_s"] < r["frames_per_s"]
