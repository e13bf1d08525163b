"""The ``recorder`` sink: in a real Runtime, its files, its write errors, and a real SIGKILL."""

from __future__ import annotations

import errno
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import ClassVar

import numpy as np
import pytest

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.csvio import write_csv
from bioai2d.errors import ConfigError
from bioai2d.messages import Message, SampleBlock, Touch, encode_event
from bioai2d.recording import open_recording
from bioai2d.runtime import Runtime
from bioai2d.stage import StageContext, StageParams, Transform
from bioai2d_plugins.recorder import RecorderSink

HERE = Path(__file__).resolve().parent


class Toucher(Transform):
    """One touch per block, at the block's middle sample: events with known times."""

    inputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}
    outputs: ClassVar[dict[str, type[Message]]] = {"touch": Touch}

    class Params(StageParams):
        pass

    def process(self, port, msg):
        yield "touch", Touch(msg.index + msg.n // 2, msg.rate, x=float(msg.index), y=1.5, force=0.5)


registry.register("t_toucher", Toucher)


def ramp(blocks: int, n: int) -> np.ndarray:
    """What tests/stages.py's t_ramp source emits: every channel holds the sample index."""
    idx = np.arange(blocks * n, dtype=np.float64)
    return np.repeat(idx[:, None], 4, axis=1)


def scene(tmp_path: Path, recorder: str = "", blocks: int = 40, n: int = 37, name: str = "scene.yaml") -> Path:
    text = textwrap.dedent(f"""\
        nodes:
          source: {{plugin: t_ramp, params: {{blocks: {blocks}, n: {n}, rate: 1000.0}}}}
          touches: {{plugin: t_toucher, inputs: {{samples: source.samples}}}}
          recorder:
            plugin: recorder
            inputs: {{record: [source.samples, touches.touch]}}
            params: {{path: rec.mcap{recorder}}}
        """)
    p = tmp_path / name
    p.write_text(text)
    return p


async def run_scene(path: Path) -> Runtime:
    rt = Runtime(load_config(path))
    rt.build()
    await rt.run()
    return rt


async def test_records_samples_and_events_losslessly(tmp_path: Path) -> None:
    rt = await run_scene(scene(tmp_path))
    rec = open_recording(tmp_path / "rec.mcap")
    assert rec.damage is None and rec.complete
    assert np.array_equal(rec.samples, ramp(40, 37)) and rec.rate == 1000.0
    want = [encode_event(Touch(k * 37 + 18, 1000.0, x=float(k * 37), y=1.5, force=0.5)) for k in range(40)]
    assert [encode_event_json(e.data) for e in rec.events] == want
    stage = rt.nodes["recorder"].stage
    assert stage.samples == 40 * 37 and stage.events == 40 and stage.dropped == 0
    # The header carries the sensor profile the stage was given (ctx.profile), as JSON.
    prof = getattr(stage.ctx, "profile", None)
    want_profile = prof.model_dump(mode="json") if prof is not None else {"rate": 1000.0, "channels": 4}
    assert rec.profile == want_profile


def encode_event_json(d: dict) -> str:
    import json

    return json.dumps(d, separators=(",", ":"))


async def test_topics_filter(tmp_path: Path) -> None:
    await run_scene(scene(tmp_path, ", topics: [samples]"))
    rec = open_recording(tmp_path / "rec.mcap")
    assert rec.n == 40 * 37 and rec.events == []


async def test_duration_cuts_at_the_sample(tmp_path: Path) -> None:
    rt = await run_scene(scene(tmp_path, ", duration: 0.5"))
    rec = open_recording(tmp_path / "rec.mcap")
    assert rec.n == 500 and np.array_equal(rec.samples, ramp(40, 37)[:500])
    assert rec.events and all(e.t < 0.5 for e in rec.events)
    assert rt.nodes["recorder"].stage.done.is_set()


async def test_never_replaces_what_this_process_wrote(tmp_path: Path) -> None:
    cfg = scene(tmp_path)
    await run_scene(cfg)
    first = (tmp_path / "rec.mcap").read_bytes()
    await run_scene(cfg)  # e.g. the recorder restarted: a new segment, the first file intact
    assert (tmp_path / "rec.mcap").read_bytes() == first
    assert np.array_equal(open_recording(tmp_path / "rec-1.mcap").samples, ramp(40, 37))


async def test_if_exists(tmp_path: Path) -> None:
    (tmp_path / "rec.mcap").write_bytes(b"not mine")
    with pytest.raises(ConfigError, match=r"rec\.mcap: recorder: already exists \(if_exists: error\)"):
        Runtime(load_config(scene(tmp_path, ", if_exists: error"))).build()
    await run_scene(scene(tmp_path))  # default: number past it
    assert (tmp_path / "rec.mcap").read_bytes() == b"not mine"
    assert open_recording(tmp_path / "rec-1.mcap").n == 40 * 37
    await run_scene(scene(tmp_path, ", if_exists: replace"))  # replaces a file from before...
    assert open_recording(tmp_path / "rec.mcap").n == 40 * 37
    assert open_recording(tmp_path / "rec-1.mcap").n == 40 * 37  # ...never this process's own


def test_path_must_be_native() -> None:
    with pytest.raises(ValueError, match=r"must end in \.mcap"):
        RecorderSink.Params(path="out.csv")
    with pytest.raises(ValueError, match="flush_interval"):
        RecorderSink.Params(path="o.mcap", flush_interval=0.5)  # would break the crash bound


# ----------------------------------------------------------- write errors


class FailingFile:
    """The real file, failing with ENOSPC (after a torn write) once ``limit`` bytes are reached."""

    def __init__(self, f, limit: int):
        self.f, self.limit = f, limit

    def write(self, b: bytes) -> int:
        if self.f.tell() + len(b) > self.limit:
            self.f.write(b[: max(0, self.limit - self.f.tell())])
            raise OSError(errno.ENOSPC, "No space left on device")
        return self.f.write(b)

    def __getattr__(self, name):
        return getattr(self.f, name)


def direct_sink(tmp_path: Path, reports: list, **params) -> RecorderSink:
    ctx = StageContext(node="rec", config_dir=tmp_path, report=lambda kind, **d: reports.append((kind, d)))
    sink = RecorderSink(RecorderSink.Params(path="r.mcap", **params), ctx)
    sink.prepare()
    return sink


@pytest.mark.parametrize("on_error", ["rotate", "stop"])
async def test_write_error_reports_and_keeps_what_was_written(tmp_path: Path, on_error: str) -> None:
    data = ramp(30, 100)
    reports: list = []
    sink = direct_sink(tmp_path, reports, on_error=on_error)
    await sink.start()
    for k in range(10):
        await sink.consume("record", "samples", SampleBlock(k * 100, 1000.0, data=data[k * 100 : (k + 1) * 100]))
    first = sink.writer
    good = first.bytes_written
    first._file = FailingFile(first._file, good + 100)  # the disk fills up
    for k in range(10, 30):
        await sink.consume("record", "samples", SampleBlock(k * 100, 1000.0, data=data[k * 100 : (k + 1) * 100]))
    await sink.stop()
    kinds = [k for k, _ in reports]
    assert "write_error" in kinds
    err = dict(reports)["write_error"]
    assert "No space left" in err["error"] and err["action"] == on_error
    rec = open_recording(tmp_path / "r.mcap")  # cut back to its last whole chunk: reads
    assert rec.n == 1000 and np.array_equal(rec.samples, data[:1000])
    if on_error == "rotate":
        seg = open_recording(tmp_path / "r-1.mcap")
        assert seg.complete and seg.n > 0
        # The new segment continues the stream where it resumed (same indices, same bits).
        assert np.array_equal(seg.samples, data[3000 - seg.n :])
        assert seg.first_index == 3000 - seg.n and seg.first_index <= 1200
    else:
        assert sink.dead and sink.dropped > 0 and "recording_stopped" in kinds
        assert not (tmp_path / "r-1.mcap").exists()


async def test_rate_change_starts_a_new_segment(tmp_path: Path) -> None:
    reports: list = []
    sink = direct_sink(tmp_path, reports)
    await sink.start()
    await sink.consume("record", "samples", SampleBlock(0, 1000.0, data=np.ones((10, 4))))
    await sink.consume("record", "samples", SampleBlock(0, 2000.0, data=np.zeros((20, 4))))
    await sink.stop()
    a, b = open_recording(tmp_path / "r.mcap"), open_recording(tmp_path / "r-1.mcap")
    assert (a.rate, a.n, b.rate, b.n) == (1000.0, 10, 2000.0, 20)


# ---------------------------------------------------------------- SIGKILL


def test_sigkill_loses_at_most_100_ms(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    rate = 10000.0
    data = (np.arange(10000 * 4, dtype=np.float64).reshape(10000, 4) + 0.5) * 1e-4  # 1 s, all distinct
    write_csv(tmp_path / "src.csv", data, rate)
    (tmp_path / "scene.yaml").write_text(textwrap.dedent("""\
        nodes:
          source:
            plugin: replay
            params: {path: src.csv, speed: 4.0, block: 0.01, loop: true}
          recorder:
            plugin: counting_recorder
            inputs: {record: source.samples}
            params: {path: killed.mcap}
        """))
    side = tmp_path / "handed.txt"
    proc = subprocess.Popen([sys.executable, str(HERE / "record_kill_helper.py"), str(tmp_path / "scene.yaml"),
                             str(side)], cwd=tmp_path, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 60
        reported = 0
        while reported < 3 * rate:  # until 3 s of samples were handed over
            assert proc.poll() is None, proc.stderr.read().decode()
            assert time.monotonic() < deadline, "the recorder made no progress"
            time.sleep(0.05)
            lines = side.read_text().splitlines() if side.exists() else []
            reported = int(lines[-1]) if lines else 0
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL
    lines = side.read_text().splitlines()
    handed = int(lines[-1]) if lines[-1] else int(lines[-2])  # a last line may be half written
    rec = open_recording(tmp_path / "killed.mcap")
    assert rec.damage is not None and "ends without" in rec.damage.reason
    lost = handed - rec.n
    # All but the last 100 ms (1000 samples) of what the writer was handed, and exactly those bits.
    assert lost <= 0.1 * rate, f"lost {lost} samples ({lost / rate * 1e3:.0f} ms)"
    assert np.array_equal(rec.samples, np.tile(data, (rec.n // 10000 + 1, 1))[: rec.n])
    with capsys.disabled():
        print(f"\n[sigkill] handed {handed} samples, recovered {rec.n}: lost {max(lost, 0) / rate * 1e3:.1f} ms")
