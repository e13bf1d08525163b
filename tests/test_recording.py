"""The native recording format: round trips, annotations and events, damage, writer errors."""

from __future__ import annotations

import errno
import json
import logging
import random
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from bioai2d.errors import InputError, UserError
from bioai2d.messages import SampleBlock, Spike, Status, Touch, encode_event
from bioai2d.recording import (READERS, RecordingWriter, open_recording, read_recording,
                               write_recording)
from bioai2d.recording import format as fmt
from bioai2d.recording import mcap

RATE = 10000.0


def bits(a: np.ndarray) -> np.ndarray:
    """The raw bit patterns: equal bits, not merely equal values (NaN payloads, -0.0)."""
    return np.ascontiguousarray(a, dtype=np.float64).view(np.uint64)


def distinct(n: int, channels: int = 4) -> np.ndarray:
    return (np.arange(n * channels, dtype=np.float64).reshape(n, channels) + 0.25) * 1e-3


def write_blocks(path: Path, data: np.ndarray, cuts: list[int], rate: float = RATE, **kw) -> RecordingWriter:
    w = RecordingWriter(path, rate, {"pad": {"width": 100.0}}, channels=data.shape[1], **kw)
    edges = [0, *sorted(set(c for c in cuts if 0 < c < data.shape[0])), data.shape[0]]
    for a, b in zip(edges, edges[1:]):
        w.append(SampleBlock(a, rate, data=data[a:b]))
    w.close()
    return w


# ------------------------------------------------------------ round trips

finite_or_not = st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True, width=64)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=hnp.arrays(np.float64, st.tuples(st.integers(0, 700), st.integers(1, 6)), elements=finite_or_not),
       cuts=st.lists(st.integers(0, 700), max_size=12),
       rate=st.sampled_from([RATE, 44100.0, 1000.0 / 3.0, 250.0]))
def test_samples_round_trip_bit_exact_for_any_block_split(tmp_path: Path, data: np.ndarray, cuts: list[int],
                                                          rate: float) -> None:
    path = tmp_path / "rt.mcap"
    write_blocks(path, data, cuts, rate=rate, chunk_seconds=0.013)
    rec = open_recording(path)
    assert rec.damage is None and rec.complete
    assert rec.rate == rate and rec.channels == data.shape[1] and rec.n == data.shape[0]
    assert rec.samples.shape == data.shape
    assert np.array_equal(bits(rec.samples), bits(data))
    # A range read straight from the file gives the same bits as the whole.
    if data.shape[0]:
        a, b = sorted(random.Random(len(cuts)).sample(range(data.shape[0] + 1), 2))
        assert np.array_equal(bits(open_recording(path).read(a, b)), bits(data[a:b]))


def test_header_carries_profile_rate_and_t0(tmp_path: Path) -> None:
    profile = {"pad": {"width": 100.0, "height": 80.0}, "adc": {"bits": 16, "range": [-5, 5]}, "name": "pad-3"}
    w = RecordingWriter(tmp_path / "h.mcap", 12345.678, profile, channels=4, t0=-0.0125)
    w.append(distinct(10), index=7)
    w.close()
    rec = open_recording(tmp_path / "h.mcap")
    assert rec.profile == profile and rec.rate == 12345.678
    assert rec.first_index == 7 and rec.t0 == -0.0125 + 7 / 12345.678
    assert rec.created.endswith("+00:00")


def test_profile_defaults_to_rate_and_channels(tmp_path: Path) -> None:
    write_recording(tmp_path / "p.mcap", distinct(5, 3), 500.0)
    assert open_recording(tmp_path / "p.mcap").profile == {"rate": 500.0, "channels": 3}


def test_annotations_and_events_round_trip(tmp_path: Path) -> None:
    pulses = np.array([[0.0101, 50.5, 49.25, 0.8], [0.5, 10.0, 90.0, 1.25]])
    gestures = [dict(t_start=0.1, t_end=0.9, gesture="stroke", emotion="positive", participant="P07", speed=42.0)]
    labels = [dict(t_start=0.2, t_end=0.2, text="tap here")]
    touch = Touch(1234, RATE, x=50.123456789, y=12.5, force=0.75, sigma=2.0, snr=30.0, flags=("edge",))
    spike = Spike(1300, RATE, amplitudes=(0.1, 0.2, 0.3, float("nan")), snr=12.0)
    status = Status(0, RATE, node="x", kind="started", detail={"nodes": ["a"]}, wall=1.5)
    write_recording(tmp_path / "a.mcap", distinct(10000), RATE, pulses=pulses, gestures=gestures,
                    labels=labels, comments=["first line\nsecond line"], events=[touch, spike, status])
    rec = open_recording(tmp_path / "a.mcap")
    assert np.array_equal(rec.pulses, pulses)
    assert rec.gestures == [{**gestures[0], "t_start": 0.1, "t_end": 0.9}]
    assert [a.fields for a in rec.annotations_of("label")] == labels
    assert [a.fields["text"] for a in rec.annotations_of("comment")] == ["first line", "second line"]
    # Sorted by time; each event is the exact JSON the daemon publishes.
    assert [a.t for a in rec.annotations] == sorted(a.t for a in rec.annotations)
    assert [(e.topic, e.data) for e in rec.events] == [
        (m.topic, json.loads(encode_event(m))) for m in sorted([touch, spike, status], key=lambda m: m.t)]
    assert rec.events[-1].t == spike.t and rec.events[0].t == status.t


def test_event_dicts_and_topic_override(tmp_path: Path) -> None:
    w = RecordingWriter(tmp_path / "e.mcap", RATE)
    w.event({"topic": "mood", "t": 2.5, "valence": -0.25})
    w.event(Touch(10, RATE, x=1.0, y=2.0), topic="touch_left")
    w.close()
    rec = open_recording(tmp_path / "e.mcap")
    assert [(e.topic, e.t) for e in rec.events] == [("touch_left", 0.001), ("mood", 2.5)]
    assert rec.events[1].data == {"topic": "mood", "t": 2.5, "valence": -0.25}
    assert rec.n == 0 and rec.samples.shape == (0, 4)


@pytest.mark.parametrize("kind,fields,match", [
    ("pulse", dict(t=0.1, x=1, y=2), "misses force"),
    ("pulse", dict(t="soon", x=1, y=2, force=1), "t must be a number"),
    ("pulse", dict(t=float("nan"), x=1, y=2, force=1), "must be finite"),
    ("gesture", dict(t_start=2.0, t_end=1.0, gesture="pat", emotion="neutral", participant="1"), "ends before"),
    ("mystery", dict(value=1), "needs a time"),
    ("a/b", dict(t=0), "no '/'"),
])
def test_bad_annotations_are_refused_naming_the_field(tmp_path: Path, kind: str, fields: dict, match: str) -> None:
    w = RecordingWriter(tmp_path / "b.mcap", RATE)
    with pytest.raises(ValueError, match=match):
        w.annotate(kind, **fields)
    w.close()


def test_gaps_are_recorded_and_overlaps_refused(tmp_path: Path) -> None:
    data = distinct(300)
    w = RecordingWriter(tmp_path / "g.mcap", RATE)
    w.append(SampleBlock(0, RATE, data=data[:100]))
    w.append(SampleBlock(150, RATE, data=data[100:200], gap_before=50))  # 50 samples lost on the wire
    with pytest.raises(ValueError, match="overlaps"):
        w.append(SampleBlock(240, RATE, data=data[200:]))
    with pytest.raises(ValueError, match="rate"):
        w.append(SampleBlock(250, 2 * RATE, data=data[200:]))
    w.append(SampleBlock(250, RATE, data=data[200:]))
    w.close()
    rec = open_recording(tmp_path / "g.mcap")
    assert rec.gaps == [(100, 50)] and rec.n == 300 and np.array_equal(rec.samples, data)


def test_existing_file_kept_with_exclusive(tmp_path: Path) -> None:
    p = tmp_path / "x.mcap"
    p.write_bytes(b"precious")
    with pytest.raises(UserError, match="already exists"):
        RecordingWriter(p, RATE, exclusive=True)
    assert p.read_bytes() == b"precious"


def test_reader_dispatch_by_extension(tmp_path: Path) -> None:
    data = distinct(50)
    write_recording(tmp_path / "R.MCAP", data, RATE)
    assert set(READERS) == {".csv", ".mcap"}
    rec = read_recording(tmp_path / "R.MCAP")
    assert np.array_equal(rec.data, data) and rec.rate == RATE and rec.t0 == 0.0


# ----------------------------------------------------------------- damage


class Ref(tuple):
    def __repr__(self) -> str:  # hypothesis prints its arguments on failure: keep that short
        return f"<reference recording, {len(self[0])} bytes>"


def header_end(raw: bytes) -> int:
    """Where the header (MCAP header + the bioai2d.recording metadata) ends: the first chunk."""
    for off, op, _b0, _b1 in mcap.iter_records(raw, len(mcap.MAGIC), len(raw)):
        if op == mcap.OP_CHUNK:
            return off
    raise AssertionError("no chunk")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[bytes, np.ndarray, list[str]]:
    """A small finished recording: 0.35 s of samples in 100-sample blocks, events between them."""
    path = tmp_path_factory.mktemp("ref") / "ref.mcap"
    data = distinct(3500)
    w = RecordingWriter(path, RATE, {"k": "v"}, chunk_seconds=0.05, wall_clock=False)
    events = []
    for a in range(0, 3500, 100):
        w.append(SampleBlock(a, RATE, data=data[a : a + 100]))
        t = Touch(a + 50, RATE, x=float(a), y=1.0)
        w.event(t)
        events.append(encode_event(t))
    w.close()
    return Ref((path.read_bytes(), data, events))


def check_prefix(rec, data: np.ndarray, events: list[str]) -> None:
    """What was read is what was written, less the spans lost to damage (each one a gap in the
    samples, so every sample read keeps its row): nothing invented, nothing reordered."""
    assert rec.n <= data.shape[0]
    kept, row, src = [], 0, 0
    for at, missing in [*rec.gaps, (rec.n, 0)]:
        kept.append(data[src : src + at - row])
        src += at - row + missing
        row = at
    assert src <= data.shape[0]
    assert np.array_equal(bits(rec.samples), bits(np.concatenate(kept)))
    got = [json.dumps(e.data, separators=(",", ":")) for e in rec.events]
    it = iter(events)
    assert all(g in it for g in got), "events read are not a subsequence of the events written"
    if all(d.resumed_at is None for d in getattr(rec, "damages", [])):  # nothing skipped: a prefix
        assert got == events[: len(got)]


def read_damaged(path: Path, caplog: pytest.LogCaptureFixture):
    """Open; return the recording or the InputError, and the warnings logged."""
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="bioai2d.recording"):
        try:
            rec = open_recording(path)
        except InputError as exc:
            return exc, [r.getMessage() for r in caplog.records]
    return rec, [r.getMessage() for r in caplog.records]


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cut=st.floats(0.0, 1.0, exclude_max=True))
def test_truncated_file_reads_up_to_the_cut(tmp_path: Path, caplog, reference, cut: float) -> None:
    raw, data, events = reference
    at = int(cut * len(raw))
    path = tmp_path / "cut.mcap"
    path.write_bytes(raw[:at])
    rec, warnings = read_damaged(path, caplog)
    if isinstance(rec, InputError):
        # Only a cut inside the header leaves nothing readable; it says so, naming the file.
        assert at < header_end(raw) and str(rec).startswith(f"{path}: ")
        return
    check_prefix(rec, data, events)
    assert rec.damage is not None and not rec.complete
    assert len(warnings) == 1 and str(path) in warnings[0] and f"byte {rec.damage.offset}" in warnings[0]
    assert rec.damage.offset <= at
    if not rec.damage.data_complete:
        assert f"{rec.damage.t:.3f} s" in warnings[0]
        # A cut loses at most the chunk it falls into (0.05 s here) and what follows.
        share = (at - header_end(raw)) / (len(raw) - header_end(raw))  # of the data section
        assert rec.n >= int(data.shape[0] * share) - 500 - 100  # 100: events' and summary's share


@settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.lists(st.floats(0.0, 1.0, exclude_max=True), min_size=1, max_size=3),
       flip=st.integers(1, 255))
def test_corrupted_bytes_are_always_noticed(tmp_path: Path, caplog, reference, where: list[float],
                                            flip: int) -> None:
    raw, data, events = reference
    buf = bytearray(raw)
    spots = sorted({int(w * len(raw)) for w in where})
    for s in spots:
        buf[s] ^= flip
    path = tmp_path / "flip.mcap"
    path.write_bytes(bytes(buf))
    rec, warnings = read_damaged(path, caplog)
    if isinstance(rec, InputError):
        assert spots[0] < header_end(raw) and str(rec).startswith(f"{path}: byte ")
        return
    check_prefix(rec, data, events)
    # Every changed byte is caught: by a chunk CRC, the header's or the summary's
    # checksum, or MCAP's data-section CRC; the damage is at or before it.
    assert rec.damage is not None, f"flip at {spots} went unnoticed"
    # MCAP's own Header record (profile and library strings) has no checksum but
    # the data section's, checked at the end: a flip there is located only when
    # nothing else stops the reading first. Every other byte is located at once.
    header_record_end = next(off for off, op, _b0, _b1 in mcap.iter_records(raw, len(mcap.MAGIC), len(raw))
                             if op != mcap.OP_HEADER)
    located = [s for s in spots if s >= header_record_end]
    first = located[0] if located else spots[0]
    assert rec.damage.offset <= first or rec.damage.data_complete
    # one warning per damaged span, each naming the file
    assert len(warnings) == len(rec.damages) >= 1 and all(str(path) in w for w in warnings)


def test_unfinished_file_says_where_it_ends(tmp_path: Path, caplog, reference) -> None:
    raw, data, events = reference
    w = RecordingWriter(tmp_path / "open.mcap", RATE, chunk_seconds=0.05)
    w.append(data[:1234])
    w.flush()  # like a recorder killed right after a flush: no footer
    rec, warnings = read_damaged(tmp_path / "open.mcap", caplog)
    assert rec.n == 1234 and np.array_equal(rec.samples, data[:1234])
    assert rec.damage.offset == (tmp_path / "open.mcap").stat().st_size
    assert "ends without" in rec.damage.reason and "0.123 s" in warnings[0]


@pytest.mark.parametrize("content,match", [
    (b"", "empty file"),
    (b"t,v1,v2,v3,v4\n", "bad magic"),
    (b"\x89MCAP0\r\n", "no 'bioai2d.recording' metadata"),
])
def test_not_a_recording(tmp_path: Path, content: bytes, match: str) -> None:
    (tmp_path / "n.mcap").write_bytes(content)
    with pytest.raises(InputError, match=match) as err:
        open_recording(tmp_path / "n.mcap")
    assert str(err.value).startswith(str(tmp_path / "n.mcap"))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(InputError, match="no such file"):
        open_recording(tmp_path / "none.mcap")


# ----------------------------------------------------------- write errors


class FailingFile:
    """A real file that fails with ENOSPC once ``limit`` bytes were written (a full disk)."""

    def __init__(self, f, limit: int):
        self.f, self.limit, self.size = f, limit, f.tell()

    def write(self, b: bytes) -> int:
        if self.size + len(b) > self.limit:
            keep = self.limit - self.size
            self.f.write(b[:keep])  # a torn write, as a full disk leaves it
            self.size += keep
            raise OSError(errno.ENOSPC, "No space left on device")
        self.size += len(b)
        return self.f.write(b)

    def __getattr__(self, name):
        return getattr(self.f, name)


def test_failed_write_keeps_what_was_written(tmp_path: Path) -> None:
    path = tmp_path / "full.mcap"
    data = distinct(5000)
    w = RecordingWriter(path, RATE, chunk_seconds=0.01)
    w.append(data[:2000])
    good = w.bytes_written
    w._file = FailingFile(w._file, good + 1500)
    with pytest.raises(UserError, match=rf"{path}: write failed at byte {good}: No space left"):
        w.append(data[2000:])
    with pytest.raises(UserError, match="not writable any more"):
        w.append(data[:10], index=6000)
    w.close()
    assert path.stat().st_size == good  # the torn chunk was cut off
    rec = open_recording(path)
    assert rec.n == 2000 and np.array_equal(rec.samples, data[:2000])
    assert "ends without" in rec.damage.reason  # no footer: it was never finished


def test_write_recording_is_atomic(tmp_path: Path) -> None:
    path = tmp_path / "w.mcap"
    write_recording(path, distinct(100), RATE)
    before = path.read_bytes()
    with pytest.raises(ValueError):
        write_recording(path, distinct(100), RATE, pulses=np.zeros((2, 2)))
    assert path.read_bytes() == before and list(tmp_path.iterdir()) == [path]


def test_samples_message_layout_is_the_documented_cdr(tmp_path: Path) -> None:
    """docs/recording.md promises this byte layout to other tools; check it on a real file."""
    head = fmt.encode_samples_head(7, 2, 250.0, 3, 4)
    assert head[:4] == b"\x00\x01\x00\x00" and len(head) == fmt.SAMPLES_DATA_OFFSET == 36
    assert int.from_bytes(head[4:12], "little") == 7 and int.from_bytes(head[12:20], "little") == 2
    assert np.frombuffer(head[20:28], "<f8")[0] == 250.0
    assert int.from_bytes(head[28:32], "little") == 4 and int.from_bytes(head[32:36], "little") == 12
