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
