"""The JSON-lines sink."""

from __future__ import annotations

import asyncio
import json
import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pydantic import ValidationError

from bioai2d.errors import UserError
from bioai2d.messages import SampleBlock, Spike, Status, Touch, encode_event
from bioai2d.stage import StageContext
from bioai2d_plugins.jsonl import JsonlSink


def make(folder: Path, topics_wired: list[str] | None = None, **params) -> JsonlSink:
    params.setdefault("path", "events.jsonl")
    ctx = StageContext(node="recorder", config_dir=folder, topics=topics_wired or [])
    sink = JsonlSink(JsonlSink.Params(**params), ctx)
    sink.prepare()
    return sink


def read_lines(path: Path) -> list[dict]:
    text = path.read_text(encoding="utf-8")
    assert text == "" or text.endswith("\n")
    return [json.loads(line) for line in text.splitlines()]


TOUCH = Touch(index=2500, rate=10000.0, x=12.5, y=80.0, force=0.3, sigma=1.5, snr=20.0, flags=("edge",))
SPIKE = Spike(index=2490, rate=10000.0, amplitudes=(0.1, 0.2, 0.3, float("nan")), snr=9.0)


async def test_one_valid_json_line_per_message(tmp_path: Path) -> None:
    sink = make(tmp_path)
    await sink.start()
    block = SampleBlock(index=100, rate=1000.0, data=np.ones((3, 4)))
    for topic, msg in [("touch", TOUCH), ("spike", SPIKE), ("samples", block), ("touch", TOUCH)]:
        await sink.consume("events", topic, msg)
    await sink.stop()
    raw = (tmp_path / "events.jsonl").read_text().splitlines()
    assert raw[0] == encode_event(TOUCH, "touch")  # the one encoding, not a second one
    lines = read_lines(tmp_path / "events.jsonl")
    assert [ev["topic"] for ev in lines] == ["touch", "spike", "samples", "touch"]
    assert lines[0]["t"] == 0.25 and lines[0]["x"] == 12.5 and lines[0]["flags"] == ["edge"]
    assert lines[1]["t"] == 0.249 and lines[1]["amplitudes"][3] is None  # NaN -> null, still JSON
    assert lines[2]["t"] == 0.1 and lines[2]["n"] == 3 and lines[2]["data"] == [[1.0] * 4] * 3
    assert sink.lines == 4


async def test_topic_is_the_wired_topic_name(tmp_path: Path) -> None:
    sink = make(tmp_path)
    await sink.start()
    await sink.consume("events", "left_touch", TOUCH)
    await sink.stop()
    assert read_lines(tmp_path / "events.jsonl")[0]["topic"] == "left_touch"


async def test_parent_folders_are_created(tmp_path: Path) -> None:
    sink = make(tmp_path, path="out/2024/session/events.jsonl")
    assert not (tmp_path / "out").exists()
    await sink.start()
    await sink.consume("events", "touch", TOUCH)
    await sink.stop()
    assert sink.path == tmp_path / "out/2024/session/events.jsonl"
    assert read_lines(sink.path)[0]["topic"] == "touch"


async def test_absolute_path_is_kept(tmp_path: Path) -> None:
    target = tmp_path / "abs" / "e.jsonl"
    sink = make(tmp_path / "elsewhere", path=str(target))
    await sink.start()
    await sink.consume("events", "touch", TOUCH)
    await sink.stop()
    assert len(read_lines(target)) == 1


async def test_status_param_writes_status_messages(tmp_path: Path) -> None:
    off = make(tmp_path, path="off.jsonl")
    on = make(tmp_path, path="on.jsonl", status=True)
    assert JsonlSink.wants_status is False
    assert off.wants_status is False and on.wants_status is True
    status = Status(index=500, rate=1000.0, node="locator", kind="restart", detail={"restarts": 1}, wall=1.5)
    for sink in (off, on):
        await sink.start()
        sink.publish_status(status)
        await sink.consume("events", "touch", TOUCH)
        await sink.stop()
    assert [e["topic"] for e in read_lines(tmp_path / "off.jsonl")] == ["touch"]
    on_lines = read_lines(tmp_path / "on.jsonl")
    assert [e["topic"] for e in on_lines] == ["status", "touch"]
    assert on_lines[0] == {"topic": "status", "t": 0.5, "node": "locator", "kind": "restart",
                           "wall": 1.5, "restarts": 1}


async def test_topics_filter_and_demand(tmp_path: Path) -> None:
    assert make(tmp_path).demand() is None
    sink = make(tmp_path, topics=["touch"], topics_wired=["touch", "spike"])
    assert sink.demand() == {"touch"}
    await sink.start()
    await sink.consume("events", "spike", SPIKE)
    await sink.consume("events", "touch", TOUCH)
    await sink.stop()
    assert [e["topic"] for e in read_lines(tmp_path / "events.jsonl")] == ["touch"]


async def test_unwired_topic_is_warned_about(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    make(tmp_path, topics=["tuoch"], topics_wired=["touch"])
    assert "tuoch" in caplog.text and "not wired" in caplog.text


async def test_flushed_without_stop(tmp_path: Path) -> None:
    sink = make(tmp_path)  # default flush_interval 0.1 s
    await sink.start()
    await sink.consume("events", "touch", TOUCH)
    path = tmp_path / "events.jsonl"
    for _ in range(200):  # generous: only the fact that it arrives is asserted
        if path.read_text():
            break
        await asyncio.sleep(0.02)
    assert len(read_lines(path)) == 1
    await sink.stop()


async def test_buffered_until_interval_or_stop(tmp_path: Path) -> None:
    sink = make(tmp_path, flush_interval=60)
    await sink.start()
    for _ in range(1000):
        await sink.consume("events", "touch", TOUCH)
    await asyncio.sleep(0.05)
    path = tmp_path / "events.jsonl"
    assert path.read_text() == ""  # buffered: not one write per line
    await sink.stop()
    assert len(read_lines(path)) == 1000


async def test_flush_every_line_and_buffer_limit(tmp_path: Path) -> None:
    for params in (dict(flush_interval=0), dict(flush_interval=60, max_buffer=1)):
        sink = make(tmp_path, **params)
        await sink.start()
        path = tmp_path / "events.jsonl"
        for k in range(1, 4):
            await sink.consume("events", "touch", TOUCH)
            assert len(read_lines(path)) == k  # on disk when consume returns
        await sink.stop()


async def test_append_or_replace(tmp_path: Path) -> None:
    path = tmp_path / "events.jsonl"
    path.write_text('{"topic":"old","t":0}\n')
    sink = make(tmp_path, append=True)
    await sink.start()
    await sink.consume("events", "touch", TOUCH)
    await sink.stop()
    assert [e["topic"] for e in read_lines(path)] == ["old", "touch"]
    sink = make(tmp_path)
    await sink.start()
    await sink.stop()
    assert read_lines(path) == []


async def test_stdout(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sink = make(tmp_path, path="-")
    assert sink.path is None
    await sink.start()
    await sink.consume("events", "touch", TOUCH)
    await sink.consume("events", "spike", SPIKE)
    await sink.stop()
    out = capsys.readouterr().out.splitlines()
    assert [json.loads(line)["topic"] for line in out] == ["touch", "spike"]
    assert not list(tmp_path.iterdir())


def test_output_path_that_is_a_directory(tmp_path: Path) -> None:
    (tmp_path / "events.jsonl").mkdir()
    with pytest.raises(UserError, match="is a directory"):
        make(tmp_path)


def test_output_under_a_file(tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    with pytest.raises(UserError, match="not a directory"):
        make(tmp_path, path="afile/events.jsonl")


@pytest.mark.parametrize("field,value", [("flush_interval", -1.0), ("path", ""), ("topics", "touch"),
                                         ("status", "maybe"), ("max_buffer", 0)])
def test_bad_params_are_refused(field: str, value: object) -> None:
    with pytest.raises(ValidationError) as err:
        JsonlSink.Params(**{"path": "e.jsonl", field: value})
    assert err.value.errors()[0]["loc"][0] == field


def test_unknown_param() -> None:
    with pytest.raises(ValidationError, match="flush_every"):
        JsonlSink.Params(path="e.jsonl", flush_every=3)


async def test_a_successor_appends_to_the_file_instead_of_replacing_it(tmp_path: Path) -> None:
    # A restart after an error (or a hot-swap) hands the successor state(): it must keep what was written.
    path = tmp_path / "events.jsonl"
    first = make(tmp_path)
    await first.start()
    await first.consume("events", "touch", TOUCH)
    await first.stop()
    second = make(tmp_path)
    second.restore(first.state())
    await second.start()
    await second.consume("events", "touch", TOUCH)
    await second.stop()
    assert len(read_lines(path)) == 2
    third = make(tmp_path)  # a fresh start (no predecessor) replaces, as before
    await third.start()
    await third.stop()
    assert read_lines(path) == []


async def test_a_failed_write_is_cut_back_to_the_last_whole_line(tmp_path: Path, monkeypatch) -> None:
    import errno

    path = tmp_path / "events.jsonl"
    sink = make(tmp_path, flush_interval=0)
    await sink.start()
    await sink.consume("events", "touch", TOUCH)
    real_write = os.write

    def half_then_full(fd, data):  # the disk takes 10 bytes, then is full
        if fd == sink._file.fileno():
            monkeypatch.setattr(os, "write", lambda fd, data: (_ for _ in ()).throw(OSError(errno.ENOSPC, "full")))
            return real_write(fd, bytes(data[:10]))
        return real_write(fd, data)

    monkeypatch.setattr(os, "write", half_then_full)
    with pytest.raises(OSError):
        await sink.consume("events", "touch", TOUCH)
    monkeypatch.setattr(os, "write", real_write)
    assert path.read_text().endswith("\n") and len(read_lines(path)) == 1  # no cut line left behind
    await sink.stop()


async def test_a_write_queued_when_stop_cancels_the_timed_flush_is_not_lost(tmp_path: Path, monkeypatch) -> None:
    """A slow disk: the timed flush has taken the buffer and queued its write behind
    another when stop() cancels it. The queued write must still run: every line
    reaches the file (a cancelled executor job used to drop a whole buffer)."""
    import threading

    real, disk = JsonlSink._write, threading.Event()
    calls = []

    def slow(f, text):
        calls.append(text)
        if len(calls) == 1:
            disk.wait(10)  # the first write hangs until the test lets the disk go
        real(f, text)

    monkeypatch.setattr(JsonlSink, "_write", staticmethod(slow))
    # every consumed line fills the buffer (max_buffer 1): consume() writes it itself
    sink = make(tmp_path, flush_interval=0.001, max_buffer=1, status=True)
    await sink.start()
    consuming = asyncio.create_task(sink.consume("events", "touch", TOUCH))
    for _ in range(200):  # ... and the (hung) disk has it
        if calls:
            break
        await asyncio.sleep(0.005)
    sink.publish_status(Status(index=0, rate=10000.0, node="x", kind="ok"))
    await asyncio.sleep(0.05)  # the timed flush takes that line and queues its write behind
    stopping = asyncio.create_task(sink.stop())  # cancels the timed flush mid-wait
    await asyncio.sleep(0.05)
    disk.set()
    await asyncio.wait_for(consuming, 10)
    await asyncio.wait_for(stopping, 10)
    assert len(read_lines(tmp_path / "events.jsonl")) == 2


# encode_event's fast paths (touch, track, swipe) write what json.dumps writes


def _general(msg, topic=None):
    return json.dumps(msg.to_event(topic), separators=(",", ":"), allow_nan=False)


_odd_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.sampled_from([0.0, -0.0, 1e-300, 5e-324,
                                                                                         1e16, 1e22, 0.1, 1 / 3]))
_texts = st.text(max_size=6)


@settings(max_examples=300, deadline=None)
@given(index=st.integers(0, 10**12), rate=st.sampled_from([10000.0, 44100.0, 3.0, 1e-3]), f=st.lists(_odd_floats, min_size=10, max_size=10),
       flags=st.lists(_texts, max_size=3), method=_texts, topic=st.one_of(st.none(), _texts),
       ints=st.lists(st.integers(-(2**63), 2**63), min_size=3, max_size=3), bools=st.lists(st.booleans(), min_size=2, max_size=2))
def test_the_fast_event_encodings_are_json_dumps(index, rate, f, flags, method, topic, ints, bools):
    from bioai2d.messages import Swipe, Track

    msgs = [Touch(index=index, rate=rate, x=f[0], y=f[1], force=f[2], sigma=f[3], snr=f[4], flags=tuple(flags),
                  sigma_x=f[5], sigma_y=f[6], cov_xy=f[7], amplitude=f[8], method=method,
                  amplitudes=(1.0, 2.0, 3.0, 4.0)),
            Track(index=index, rate=rate, id=ints[0], x=f[0], y=f[1], vx=f[2], vy=f[3], speed=f[4], rate_speed=f[5],
                  pulse_rate=f[6], n=ints[1], sigma=f[7], ended=bools[0], held=bools[1]),
            Swipe(index=index, rate=rate, id=ints[2], direction=method, dx=f[0], dy=f[1], speed=f[2],
                  start=ints[1] % (10**9))]
    for m in msgs:
        line = encode_event(m, topic)
        assert line == _general(m, topic)
        assert json.loads(line)["topic"] == (topic or m.topic)


def test_unusual_field_types_take_the_general_path():
    from bioai2d.messages import Track

    # numpy scalars, a bool id: whatever json.dumps does (encode or refuse), encode_event does
    for m in (Touch(index=np.int64(7), rate=10000.0, x=np.float64(1.5), y=np.float32(0.1), flags=("a\u00e9\n",)),
              Track(index=3, rate=10000.0, id=True, n=2),
              Track(index=3, rate=10000.0, id=np.int64(2)),
              Track(index=3, rate=10000.0, ended=np.bool_(True)),
              Touch(index=1, rate=0.0), Touch(index=1, rate=float("nan")), Touch(index=1, rate=10.0, flags=(1,))):
        try:
            want = _general(m)
        except Exception as exc:
            with pytest.raises(type(exc)):
                encode_event(m)
        else:
            assert encode_event(m) == want
