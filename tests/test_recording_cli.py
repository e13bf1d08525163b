"""Native recordings through the commands: replay, ``process``, ``convert``, ``record``."""

from __future__ import annotations

import asyncio
import json
import logging
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import bioai2d_plugins.replay as replay_mod
from bioai2d.cli import main
from bioai2d.csvio import read_csv, write_csv
from bioai2d.messages import SampleBlock, Touch
from bioai2d.recording import RecordingWriter, open_recording, write_recording
from bioai2d.recording.interchange import convert
from bioai2d.sensor.demo_recording import generate
from bioai2d.stage import StageContext
from bioai2d_plugins.replay import ReplaySource
from scenes import write_replay_scene

RATE = 1000.0


def distinct(n: int) -> np.ndarray:
    return (np.arange(n * 4, dtype=np.float64).reshape(n, 4) + 0.125) * 1e-3


def make(folder: Path, **params) -> ReplaySource:
    params.setdefault("path", "rec.mcap")
    return ReplaySource(ReplaySource.Params(**params), StageContext(node="source", config_dir=folder))


async def collect(src: ReplaySource, limit: int | None = None) -> list[SampleBlock]:
    out: list[SampleBlock] = []

    class Enough(Exception):
        pass

    async def emit(port: str, msg: SampleBlock) -> None:
        if limit is not None and len(out) >= limit:
            raise Enough
        out.append(msg)

    try:
        await src.run(emit)
    except Enough:
        pass
    return out


# ------------------------------------------------------------------ replay


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(size=st.integers(1, 400), start=st.integers(0, 999))
def test_replay_native_any_block_size_and_offset(tmp_path: Path, size: int, start: int) -> None:
    data = distinct(1000)
    write_recording(tmp_path / "rec.mcap", data, RATE)
    src = make(tmp_path, speed=0, block_samples=size, start=start / RATE)
    src.prepare()
    blocks = asyncio.run(collect(src))
    index = start
    for b in blocks:
        assert b.index == index and b.rate == RATE and b.data.dtype == np.float64
        index = b.end
    assert np.array_equal(np.concatenate([b.data for b in blocks]), data[start:])
    assert src.state() == {"index": 1000, "offset": 1000}


@pytest.mark.parametrize("speed", [1.0, 5.0])
async def test_replay_native_paced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, speed: float) -> None:
    write_recording(tmp_path / "rec.mcap", distinct(300), RATE)
    clock = {"now": 10.0}

    async def sleep(d: float) -> None:
        clock["now"] += max(d, 0.0)
        await asyncio.sleep(0)

    monkeypatch.setattr(replay_mod, "_clock", lambda: clock["now"])
    monkeypatch.setattr(replay_mod, "_sleep", sleep)
    stamps: list[tuple[float, int]] = []

    async def emit(port: str, msg: SampleBlock) -> None:
        stamps.append((clock["now"], msg.end))

    src = make(tmp_path, speed=speed, block=0.05, start=0.1)
    src.prepare()
    await src.run(emit)
    # Each block goes out exactly when its last sample is due at this speed.
    assert [t - 10.0 for t, _ in stamps] == pytest.approx([(end - 100) / (RATE * speed) for _, end in stamps])
    assert stamps[-1][1] == 300


async def test_replay_native_hot_swap_state(tmp_path: Path) -> None:
    data = distinct(500)
    write_recording(tmp_path / "rec.mcap", data, RATE)
    old = make(tmp_path, speed=0, block_samples=64)
    old.prepare()
    first = await collect(old, limit=3)
    new = make(tmp_path, speed=0, block_samples=100)
    new.restore(old.state())
    new.prepare()
    rest = await collect(new)
    assert rest[0].index == first[-1].end == 192
    assert np.array_equal(np.concatenate([b.data for b in first + rest]), data)


def test_replay_of_a_damaged_recording_plays_up_to_the_damage(tmp_path: Path, caplog) -> None:
    data = distinct(2000)
    w = RecordingWriter(tmp_path / "rec.mcap", RATE)
    w.append(data)
    w.close()
    raw = (tmp_path / "rec.mcap").read_bytes()
    (tmp_path / "rec.mcap").write_bytes(raw[: len(raw) * 2 // 3])
    src = make(tmp_path, speed=0, block_samples=128)
    with caplog.at_level(logging.WARNING):
        src.prepare()
    blocks = asyncio.run(collect(src))
    got = np.concatenate([b.data for b in blocks])
    assert 0 < got.shape[0] < 2000 and np.array_equal(got, data[: got.shape[0]])
    assert any(str(tmp_path / "rec.mcap") in r.getMessage() and "byte" in r.getMessage() for r in caplog.records)


# ----------------------------------------------------------------- convert


def test_convert_csv_with_sidecars_to_native_and_back(tmp_path: Path) -> None:
    rec = generate(duration=2.5, seed=5)
    csv, truth = rec.write(tmp_path / "demo.csv")
    assert rec.truth_t.size > 5
    (tmp_path / "demo.gestures.csv").write_text(
        "t_start,t_end,gesture,emotion,participant\n0.1,0.6,press,neutral,P01\n")
    assert main(["convert", str(csv), str(tmp_path / "demo.mcap")]) == 0
    nat = open_recording(tmp_path / "demo.mcap")
    src = read_csv(csv)
    assert nat.rate == src.rate and np.array_equal(nat.samples, src.data)
    assert np.array_equal(nat.pulses, np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2))
    assert nat.gestures == [dict(t_start=0.1, t_end=0.6, gesture="press", emotion="neutral", participant="P01")]
    comments = [a.fields["text"] for a in nat.annotations_of("comment")]
    assert comments[0].startswith("bioai2d demo recording") and len(comments) == 4

    # And back: samples bit for bit, the same sidecars, the comments.
    back = tmp_path / "back" / "demo.csv"
    assert main(["convert", str(tmp_path / "demo.mcap"), str(back)]) == 0
    again = read_csv(back)
    assert again.rate == src.rate and np.array_equal(again.data, src.data)
    assert np.array_equal(np.loadtxt(back.with_name("demo.truth.csv"), delimiter=",", skiprows=1, ndmin=2),
                          np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2))
    assert back.with_name("demo.gestures.csv").read_text().splitlines()[1] == "0.1,0.6,press,neutral,P01"
    assert all(f"# {c}" in back.read_text() for c in comments)


def test_convert_native_keeps_profile_events_and_labels(tmp_path: Path) -> None:
    profile = {"pad": {"width": 80.0}, "adc": {"rate": 1000.0}}
    data = np.random.default_rng(1).normal(size=(500, 4))
    write_recording(tmp_path / "a.mcap", data, RATE, profile, t0=2.5,
                    labels=[dict(t_start=0.1, t_end=0.2, text="hello")],
                    events=[Touch(100, RATE, x=1.0, y=2.0), {"topic": "mood", "t": 0.3, "valence": 0.5}])
    convert(tmp_path / "a.mcap", tmp_path / "a.csv")
    assert read_csv(tmp_path / "a.csv").t0 == 2.5
    assert (tmp_path / "a.labels.csv").exists() and (tmp_path / "a.events.jsonl").exists()
    convert(tmp_path / "a.csv", tmp_path / "b.mcap")
    a, b = open_recording(tmp_path / "a.mcap"), open_recording(tmp_path / "b.mcap")
    assert b.profile == profile and b.t0 == a.t0 == 2.5
    assert np.array_equal(a.samples, b.samples)
    assert [e.data for e in a.events] == [e.data for e in b.events]
    assert [x.fields for x in a.annotations] == [x.fields for x in b.annotations]


def test_convert_repairs_an_unfinished_recording(tmp_path: Path, caplog) -> None:
    w = RecordingWriter(tmp_path / "k.mcap", RATE)
    w.append(distinct(1500))
    w.flush()  # never closed, as after a crash
    assert main(["convert", str(tmp_path / "k.mcap"), str(tmp_path / "fixed.mcap")]) == 0
    fixed = open_recording(tmp_path / "fixed.mcap")
    assert fixed.complete and fixed.damage is None and np.array_equal(fixed.samples, distinct(1500))


@pytest.mark.parametrize("args,message", [
    (["in.mcap", "out.wav"], "out.wav: unsupported recording format ('.wav') to write; supported: .csv, .mcap"),
    (["in.mcap", "in.mcap"], "in.mcap: the output is the input file"),
    (["none.mcap", "out.csv"], "none.mcap: no such file"),
    (["in.mcap", "exists.csv"], "exists.csv: already exists (use --force to replace it)"),
])
def test_convert_refusals(tmp_path: Path, monkeypatch, capsys, args: list[str], message: str) -> None:
    monkeypatch.chdir(tmp_path)
    write_recording("in.mcap", distinct(10), RATE)
    Path("exists.csv").write_text("keep")
    assert main(["convert", *args]) == 2
    assert capsys.readouterr().err.strip() == message
    assert Path("exists.csv").read_text() == "keep"


def test_bad_sidecar_is_named_with_its_line(tmp_path: Path, capsys) -> None:
    write_csv(tmp_path / "r.csv", distinct(10), RATE)
    (tmp_path / "r.truth.csv").write_text("t,x,y,force\n0.1,1,2,3\n0.2,1,oops,3\n")
    assert main(["convert", str(tmp_path / "r.csv"), str(tmp_path / "r.mcap")]) == 2
    assert capsys.readouterr().err.strip() == f"{tmp_path / 'r.truth.csv'}:3: pulse annotation: y must be a number, got 'oops'"


# ------------------------------------------------------- process, record


SCENE_SINK = """\
out:
  plugin: jsonl
  inputs: {{events: [{events}]}}
  params: {{path: live.jsonl}}
"""


@pytest.fixture(scope="module")
def demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("demo")
    generate(duration=3.0, seed=11).write(d / "demo.csv")
    write_replay_scene(d / "scene.yaml", "demo.csv", speed=0, loop=False, sink=SCENE_SINK,
                       events=("locator.touch", "spikes.spike"))
    return d


def by_topic(path: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        out.setdefault(json.loads(line)["topic"], []).append(line)
    return out


def test_process_native_gives_the_events_of_the_csv(demo: Path, tmp_path: Path) -> None:
    assert main(["convert", str(demo / "demo.csv"), str(tmp_path / "demo.mcap")]) == 0
    scene = str(demo / "scene.yaml")
    runs = {"csv": (demo / "demo.csv", "0.1"), "native": (tmp_path / "demo.mcap", "0.1"),
            "native_other_block": (tmp_path / "demo.mcap", "0.037")}
    for name, (rec, block) in runs.items():
        out = tmp_path / f"{name}.jsonl"
        assert main(["process", scene, "--input", str(rec), "--out", str(out), "--block", block]) == 0
    csv_text = (tmp_path / "csv.jsonl").read_text()
    assert csv_text.count('"topic":"touch"') > 20
    assert (tmp_path / "native.jsonl").read_text() == csv_text  # byte for byte
    # Another block size interleaves the topics differently, but each topic's events are the same.
    assert by_topic(tmp_path / "native_other_block.jsonl") == by_topic(tmp_path / "csv.jsonl")


def test_record_end_to_end(demo: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "rec.mcap"
    scene = str(demo / "scene.yaml")
    assert main(["record", scene, "--out", str(out), "--duration", "2.0"]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    rec = open_recording(out)
    assert rec.complete and rec.damage is None
    src = read_csv(demo / "demo.csv")
    assert rec.n == 20000 and np.array_equal(rec.samples, src.data[:20000])
    # The published topics were recorded as the scene published them ...
    topics = {e.topic for e in rec.events}
    assert topics == {"touch", "spike"}
    assert all(e.t < 2.0 for e in rec.events)
    # ... the same events that processing the recording gives (away from its cut-off end).
    assert main(["process", scene, "--input", str(out), "--out", str(tmp_path / "p.jsonl")]) == 0
    processed = [json.loads(line) for line in (tmp_path / "p.jsonl").read_text().splitlines()]
    recorded = [e.data for e in rec.events]
    early = lambda evs: sorted((json.dumps(e, sort_keys=True) for e in evs if e["t"] < 1.9))  # noqa: E731
    assert early(recorded) == early(processed) and len(early(recorded)) > 10
    # An existing recording is not replaced without --force.
    assert main(["record", scene, "--out", str(out), "--duration", "0.5"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert main(["record", scene, "--out", str(out), "--duration", "0.5", "--force"]) == 0
    assert open_recording(out).n == 5000


def test_record_refuses_bad_duration(demo: Path, tmp_path: Path, capsys) -> None:
    assert main(["record", str(demo / "scene.yaml"), "--out", str(tmp_path / "r.mcap"), "--duration", "-1"]) == 2
    assert "--duration" in capsys.readouterr().err


# ------------------------------------------------- damage in the middle, gaps


def _chunk_offsets(raw: bytes) -> list[int]:
    from bioai2d.recording import mcap

    end = len(raw) - len(mcap.MAGIC)  # before the closing magic
    return [off for off, op, _b0, _b1 in mcap.iter_records(raw, len(mcap.MAGIC), end) if op == mcap.OP_CHUNK]


def _damaged_in_the_middle(tmp_path: Path, n: int = 20000) -> tuple[Path, np.ndarray]:
    """A 2 s recording (0.1 s chunks) with one byte flipped inside its 11th chunk."""
    data = distinct(n)
    w = RecordingWriter(tmp_path / "rec.mcap", RATE)
    w.append(data)
    w.close()
    raw = bytearray((tmp_path / "rec.mcap").read_bytes())
    chunks = _chunk_offsets(bytes(raw))
    raw[(chunks[10] + chunks[11]) // 2] ^= 0x20
    (tmp_path / "rec.mcap").write_bytes(bytes(raw))
    return tmp_path / "rec.mcap", data


def test_a_damaged_chunk_in_the_middle_costs_only_that_chunk(tmp_path: Path, caplog) -> None:
    path, data = _damaged_in_the_middle(tmp_path)
    with caplog.at_level(logging.WARNING, logger="bioai2d.recording"):
        rec = open_recording(path)
    assert not rec.complete and len(rec.damages) == 1
    d = rec.damage
    assert d.resumed_at is not None and d.resumed_at > d.offset and "checksum" in d.reason
    # the chunk's samples are lost, as a gap: every later sample keeps its row
    assert len(rec.gaps) == 1
    row, missing = rec.gaps[0]
    assert d.lost_samples == missing and 0 < missing <= 1100 and rec.n == data.shape[0] - missing
    assert np.array_equal(rec.samples[:row], data[:row])
    assert np.array_equal(rec.samples[row:], data[row + missing:])
    (msg,) = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert str(path) in msg and f"byte {d.offset}" in msg and "resumed" in msg and f"{missing} samples" in msg


@pytest.mark.parametrize("block", [7, 128, 1000])
def test_replay_plays_a_recordings_gaps_as_gap_before(tmp_path: Path, block: int) -> None:
    path, data = _damaged_in_the_middle(tmp_path)
    rec = open_recording(path)
    (row, missing), = rec.gaps
    blocks = asyncio.run(collect(make(tmp_path, speed=0, block_samples=block)))
    # no block spans the gap; the one after it says so, and its index is past the missing samples
    assert [b.gap_before for b in blocks if b.gap_before] == [missing]
    after = next(b for b in blocks if b.gap_before)
    assert after.index == row + missing
    rows = np.concatenate([b.data for b in blocks])
    assert np.array_equal(rows, rec.samples)
    for a, b in zip(blocks, blocks[1:]):
        assert b.index == a.end + b.gap_before


def test_convert_keeps_gaps_and_refuses_csv_for_a_gappy_recording(tmp_path: Path, capsys) -> None:
    path, _data = _damaged_in_the_middle(tmp_path)
    rec = open_recording(path)
    assert main(["convert", str(path), str(tmp_path / "fixed.mcap")]) == 0
    fixed = open_recording(tmp_path / "fixed.mcap")
    assert fixed.complete and fixed.damage is None and fixed.gaps == rec.gaps
    assert np.array_equal(fixed.samples, rec.samples)
    capsys.readouterr()
    assert main(["convert", str(path), str(tmp_path / "out.csv")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"{path}:") and "1 gap(s)" in err and "CSV" in err
    assert not (tmp_path / "out.csv").exists()


def test_process_ends_with_one_message_on_a_setting_the_stream_makes_impossible(demo: Path, tmp_path: Path,
                                                                               capsys) -> None:
    # a band edge above the recording's Nyquist frequency is only known wrong at its first block:
    # the run ends there with one line naming the node (exit 2), not a stage restarted every 5 s
    scene = str(demo / "scene.yaml")
    out = tmp_path / "events.jsonl"
    for override, words in (("filter.high=6000", "filter: bandpass: high (6000 Hz) must be below"),
                            ("filter.notch_hz=[5000]", "filter: bandpass: a notch must lie")):
        rc = main(["process", scene, "--input", str(demo / "demo.csv"), "--out", str(out), "--set", override])
        err = capsys.readouterr().err
        assert rc == 2 and words in err, err
        assert err.count(words) == 1 and "restart_in" not in err
