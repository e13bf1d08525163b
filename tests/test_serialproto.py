"""The serial protocol core, sans-I/O: COBS, frames, the parsers, the index clock, the faults."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as hs

from bioai2d.emulate import DeviceStream, Faults, uart_misread
from bioai2d.serialproto import (
    BINARY_REASONS,
    CRC_CHECK,
    LINE_REASONS,
    MAX_ENCODED,
    MAX_LINE,
    SEQ_MOD,
    ChannelMismatch,
    FrameParser,
    IndexClock,
    LineParser,
    Samples,
    SeqGap,
    SeqReset,
    cobs_decode,
    cobs_encode,
    crc32,
    encode_frame,
    encode_lines,
    frame_body,
    quantize,
    value_range,
)

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def samples_of(items):
    return [it for it in items if isinstance(it, Samples)]


def by_seq(items, channels=4):
    """{seq: row} for every decoded sample."""
    out = {}
    for s in samples_of(items):
        for k, row in enumerate(s.raw):
            out[(s.seq + k) % SEQ_MOD] = tuple(row.tolist())
    return out


def feed_all(parser, data, cuts=()):
    """Feed ``data`` split at ``cuts``; return all items."""
    items, prev = [], 0
    for c in sorted(set(cuts)) + [len(data)]:
        items += parser.feed(data[prev:c])
        prev = c
    return items


def sync(parser):
    """A delimiter first, as after a real connect: later garbage counts as corrupt, not presync."""
    parser.feed(b"\x00" if isinstance(parser, FrameParser) else b"\n")
    return parser


# ------------------------------------------------------------------ CRC, COBS


def test_crc_is_crc32_iso_hdlc_with_the_documented_check_value():
    assert crc32(b"123456789") == CRC_CHECK == 0xCBF43926


@pytest.mark.parametrize(
    "raw, enc",
    [  # the canonical examples (Cheshire & Baker; as in the reference C code)
        (b"\x00", b"\x01\x01"),
        (b"\x00\x00", b"\x01\x01\x01"),
        (b"\x00\x11\x00", b"\x01\x02\x11\x01"),
        (b"\x11\x22\x00\x33", b"\x03\x11\x22\x02\x33"),
        (b"\x11\x22\x33\x44", b"\x05\x11\x22\x33\x44"),
        (b"\x11\x00\x00\x00", b"\x02\x11\x01\x01\x01"),
        (bytes(range(1, 255)), b"\xff" + bytes(range(1, 255))),
        (bytes(range(0, 255)), b"\x01\xff" + bytes(range(1, 255))),
        (bytes(range(1, 256)), b"\xff" + bytes(range(1, 255)) + b"\x02\xff"),
    ],
)
def test_cobs_known_vectors(raw, enc):
    assert cobs_encode(raw) == enc
    assert cobs_decode(enc) == raw


@SETTINGS
@given(hs.binary(max_size=2000))
def test_cobs_round_trips_and_never_emits_a_zero(data):
    enc = cobs_encode(data)
    assert b"\x00" not in enc
    assert len(enc) <= len(data) + len(data) // 254 + 1
    assert cobs_decode(enc) == data


# ------------------------------------------------------------- frame layout


def test_frame_layout_is_the_documented_one():
    s = np.array([[1, -2, 3, -4], [32767, -32768, 0, 256]])
    body = frame_body(0x01020304, s, fmt=2)
    assert body[:8] == bytes([0x01, 2, 4, 2, 0x04, 0x03, 0x02, 0x01])  # type, format, channels, n, seq LE
    assert body[8:24] == struct.pack("<8h", 1, -2, 3, -4, 32767, -32768, 0, 256)  # sample-major
    assert body[24:] == struct.pack("<I", crc32(body[:24]))
    wire = encode_frame(0x01020304, s)
    assert wire.endswith(b"\x00") and b"\x00" not in wire[:-1]


@SETTINGS
@given(
    fmt=hs.sampled_from([2, 3, 4]),
    seq=hs.one_of(hs.integers(0, SEQ_MOD - 1), hs.integers(SEQ_MOD - 600, SEQ_MOD - 1)),
    sizes=hs.lists(hs.integers(1, 40), min_size=1, max_size=12),
    seed=hs.integers(0, 2**31),
    cuts=hs.lists(hs.integers(0, 20000), max_size=8),
)
def test_encode_then_decode_round_trips_across_the_sequence_wrap(fmt, seq, sizes, seed, cuts):
    lo, hi = value_range(fmt)
    rng = np.random.default_rng(seed)
    total = sum(sizes)
    truth = rng.integers(lo, hi + 1, (total, 4), dtype=np.int64)
    truth[0] = (lo, hi, 0, -1)  # the extremes always appear
    wire, pos = b"", 0
    for n in sizes:
        wire += encode_frame(seq + pos, truth[pos : pos + n], fmt)
        pos += n
    p = FrameParser()
    items = feed_all(p, b"\x00" + wire, [c for c in cuts if c <= len(wire)])
    assert not [it for it in items if not isinstance(it, Samples)]  # no gap, no reset across the wrap
    got = np.concatenate([s.raw for s in samples_of(items)])
    assert np.array_equal(got, truth)
    assert samples_of(items)[0].seq == seq % SEQ_MOD
    st = p.stats
    assert (st.frames, st.samples, st.corrupt, st.gaps) == (len(sizes), total, 0, 0)
    assert p.expected_seq == (seq + total) % SEQ_MOD


# ------------------------------------------------------- parser robustness


@SETTINGS
@given(data=hs.binary(max_size=6000), cuts=hs.lists(hs.integers(0, 6000), max_size=10))
def test_any_bytes_are_parsed_or_rejected_with_the_documented_counters(data, cuts):
    p = FrameParser()
    items = feed_all(p, data, [c for c in cuts if c <= len(data)])  # never raises
    st = p.stats
    assert set(st.reasons) <= set(BINARY_REASONS)
    assert st.corrupt == sum(st.reasons.values())
    assert st.bytes == len(data)
    assert sum(s.n for s in samples_of(items)) == st.samples
    assert len(p._buf) <= MAX_ENCODED  # memory stays bounded whatever arrives
    # Anything decoded passed a CRC-32 over a well-formed frame; re-encoding it
    # must give bytes that really occur in the input.
    for s in samples_of(items):
        fmt = 2 if s.raw.dtype == np.int16 else None
        if fmt is not None:
            assert cobs_encode(frame_body(s.seq, s.raw[: s.n], fmt)) in data


@SETTINGS
@given(
    n_frames=hs.integers(2, 25),
    seed=hs.integers(0, 2**31),
    plan=hs.lists(hs.sampled_from(["ok", "ok", "ok", "flip", "cut", "junk", "drop"]), min_size=25, max_size=25),
    cuts=hs.lists(hs.integers(0, 5000), max_size=6),
)
def test_damage_never_yields_a_wrong_sample_and_gaps_count_exactly(n_frames, seed, plan, cuts):
    rng = np.random.default_rng(seed)
    n = 7
    truth = rng.integers(-2000, 2000, (n_frames * n, 4))
    wire = b"\x00"
    intact, swallowed = set(), set()
    last = None  # what happened to the last frame put on the wire
    for k in range(n_frames):
        frame = encode_frame(k * n, truth[k * n : (k + 1) * n])
        what = plan[k]
        if what == "flip":  # one byte changed (CRC-32 catches every such error)
            i = int(rng.integers(0, len(frame) - 1))
            frame = frame[:i] + bytes([frame[i] ^ int(rng.integers(1, 256))]) + frame[i + 1 :]
        elif what == "cut":  # tail lost; the next frame then merges into it
            frame = frame[: int(rng.integers(1, len(frame) - 1))]
        elif what == "junk":  # garbage, then a delimiter: the frame after it must survive
            frame = rng.integers(0, 256, int(rng.integers(1, 60))).astype(np.uint8).tobytes() + b"\x00" + frame
        elif what == "drop":
            continue
        if what in ("ok", "junk"):
            intact.add(k)
        if last == "cut" and what != "junk":
            swallowed.add(k)  # no delimiter since the cut frame: they arrive as one piece
        last = what
        wire += frame
    p = FrameParser()
    items = feed_all(p, wire, [c for c in cuts if c <= len(wire)])
    got = by_seq(items)
    for s_, row in got.items():  # every decoded sample is the true one
        assert row == tuple(truth[s_].tolist())
    for k in intact - swallowed:  # every intact frame not swallowed by a cut one is recovered
        assert all(k * n + i in got for i in range(n))
    # Between the first and last decoded samples, every missing sample is in a gap.
    seqs = sorted(got)
    if seqs:
        span = seqs[-1] - seqs[0] + 1
        assert span == len(got) + sum(g.missing for g in items if isinstance(g, SeqGap))
    assert p.stats.corrupt == sum(p.stats.reasons.values())


def test_garbage_without_delimiters_is_one_oversize_frame_and_the_next_frame_decodes():
    p = sync(FrameParser())
    frame = encode_frame(5, np.ones((3, 4), int))
    items = p.feed(b"\x55" * 3 * MAX_ENCODED) + p.feed(b"\x66" * 100 + b"\x00" + frame)
    assert p.stats.reasons == {"oversize": 1}
    assert by_seq(items) == {5: (1, 1, 1, 1), 6: (1, 1, 1, 1), 7: (1, 1, 1, 1)}


def test_first_piece_after_a_start_is_presync_not_corrupt():
    frame = encode_frame(0, np.zeros((4, 4), int))
    p = FrameParser()
    items = p.feed(frame[5:] + frame)  # opened mid-frame
    assert (p.stats.presync, p.stats.corrupt, p.stats.frames) == (1, 0, 1)
    p.reset()
    p.feed(frame[3:] + encode_frame(4, np.zeros((4, 4), int)))
    assert (p.stats.presync, p.stats.corrupt, p.stats.frames) == (2, 0, 2)
    assert samples_of(items)[0].seq == 0


def test_sequence_gap_reset_unknown_type_and_channel_mismatch():
    p = sync(FrameParser())
    z = np.zeros((10, 4), int)
    other_type = bytearray(frame_body(0, z))
    other_type[0] = 0x7F
    other_type[-4:] = struct.pack("<I", crc32(other_type[:-4]))
    wire = (encode_frame(100, z) + encode_frame(130, z) + encode_frame(5, z)
            + cobs_encode(other_type) + b"\x00" + cobs_encode(frame_body(15, np.zeros((10, 3), int))) + b"\x00")
    items = p.feed(wire)
    kinds = [type(it).__name__ for it in items]
    assert kinds == ["Samples", "SeqGap", "Samples", "SeqReset", "Samples", "ChannelMismatch"]
    assert items[1] == SeqGap(20, 130)
    assert items[3] == SeqReset(5, 140)
    assert items[5] == ChannelMismatch(3)
    assert (p.stats.unknown, p.stats.mismatched, p.stats.gaps, p.stats.missing, p.stats.resets) == (1, 1, 1, 20, 1)


def test_int24_sign_extends():
    s = np.array([[-(1 << 23), (1 << 23) - 1, -1, 0]])
    p = FrameParser()
    (got,) = samples_of(p.feed(b"\x00" + encode_frame(0, s, fmt=3)))
    assert got.raw.tolist() == s.tolist()


def test_quantize_rounds_and_clips_like_an_adc():
    q = quantize(np.array([[0.00014, -0.00016, 10.0, -10.0]]), 1e-4, 0.0, 2)
    assert q.tolist() == [[1, -2, 32767, -32768]]


# --------------------------------------------------------------- line mode


def test_line_mode_separators_comments_counters_and_errors():
    p = LineParser()
    items = p.feed(b"partial-first-line\n# hello from the board\n1,2,3,4\r\n5 6\t7;8\n9, 10, 11, 12\n"
                   b"x,1,2,3\n1,2\nnan,1,2,3\n" + b"9" * (MAX_LINE + 10) + b"\n13,14,15,16\n")
    assert np.array_equal(np.concatenate([s.raw for s in samples_of(items)]),
                          [[1, 2, 3, 4], [5, 6, 7, 8], [9, 10, 11, 12], [13, 14, 15, 16]])
    st = p.stats
    assert (st.presync, st.comments, st.frames) == (1, 1, 4)
    assert st.reasons == {"value": 2, "fields": 1, "oversize": 1}


def test_line_mode_counter_gives_gaps_and_a_steady_wrong_count_gives_a_mismatch():
    p = sync(LineParser())
    items = p.feed(encode_lines(np.ones((3, 4)), seq=SEQ_MOD - 2) + encode_lines(np.ones((2, 4)), seq=5))
    assert [type(i).__name__ for i in items] == ["Samples", "SeqGap", "Samples"]
    assert items[1] == SeqGap(4, 5)  # 2**32-2, -1, 0, then 1..4 missing
    p = sync(LineParser(mismatch_lines=8))
    items = p.feed(b"1,2,3\n" * 7)
    assert not any(isinstance(i, ChannelMismatch) for i in items)
    assert ChannelMismatch(3) in p.feed(b"1,2,3\n")


@SETTINGS
@given(
    rows=hs.lists(hs.lists(hs.floats(-1e3, 1e3, allow_nan=False), min_size=4, max_size=4), min_size=1, max_size=40),
    counter=hs.one_of(hs.none(), hs.integers(0, SEQ_MOD - 1)),
    noise=hs.lists(hs.sampled_from([b"# c\n", b"\n", b"1,2\n", b"a,b,c,d\n", b"1 2 3 4\r\n"]), max_size=4),
    where=hs.lists(hs.integers(0, 40), max_size=4),
    cuts=hs.lists(hs.integers(0, 4000), max_size=8),
)
def test_line_parsing_is_split_invariant_and_the_fast_path_matches_line_by_line(rows, counter, noise, where, cuts):
    body = encode_lines(np.array(rows), seq=counter).split(b"\n")[:-1]
    lines = [(line + b"\n", list(np.round(r, 6))) for line, r in zip(body, rows)]
    for w, junk in zip(where, noise):
        # a valid line without a counter is a sample too (and is rejected when counters are on)
        row = [1.0, 2.0, 3.0, 4.0] if junk.startswith(b"1 2 3 4") and counter is None else None
        # (after the first good line, which fixes whether lines carry a counter)
        lines.insert(min(max(w, 1), len(lines)), (junk, row))
    data = b"\n" + b"".join(text for text, _ in lines)
    expected = np.array([r for _, r in lines if r is not None])
    whole = LineParser()
    a = whole.feed(data)
    split = LineParser()
    b = feed_all(split, data, [c for c in cuts if c <= len(data)])
    slow = LineParser()
    slow._fast = lambda lines: None  # the reference: line by line only
    c = slow.feed(data)
    for items in (a, b, c):
        got = np.concatenate([s.raw for s in samples_of(items)])
        assert np.allclose(got, expected, rtol=0, atol=1e-9)
        assert not [i for i in items if not isinstance(i, Samples)]  # no gap: the counters are contiguous
    key = lambda st: {**vars(st), "bytes_since_good": None}  # noqa: E731 (per feed, by definition)
    assert key(whole.stats) == key(split.stats) == key(slow.stats)
    assert set(whole.stats.reasons) <= set(LINE_REASONS)
    assert whole.stats.frames == len(expected)


# ------------------------------------------------------------- index clock


def S(seq, n):
    return Samples(seq, np.zeros((n, 4)))


def test_clock_sequence_gap_jumps_the_index_exactly():
    c = IndexClock(1000.0)
    placed, _ = c.place([S(0, 10)], 1.0)
    placed2, _ = c.place([S(10, 10), SeqGap(30, 50), S(50, 10)], 1.05)
    assert [(p.index, p.gap, p.reason, p.exact) for p in placed + placed2] == [
        (0, 0, "", True), (10, 0, "", True), (50, 30, "seq", True)]
    assert c.next_index == 60


def test_clock_reconnect_uses_the_device_count_when_it_agrees_with_the_wall_clock():
    c = IndexClock(1000.0)
    c.place([S(0, 100)], 10.0)
    c.resume()
    # 2 s later, the device kept counting: 1990 samples missed, 10 arriving.
    (p,), _ = c.place([SeqGap(1990, 2090), S(2090, 10)], 12.0)
    assert (p.index, p.gap, p.reason, p.exact) == (2090, 1990, "reconnect", True)


def test_clock_reconnect_after_a_device_restart_jumps_by_the_wall_clock():
    c = IndexClock(1000.0)
    c.place([S(5000, 100)], 10.0)
    c.resume()
    (p,), _ = c.place([SeqReset(0, 5100), S(0, 10)], 13.5)
    assert (p.gap, p.reason, p.exact) == (3490, "reconnect", False)
    assert p.index == 100 + 3490
    c.resume()  # line mode: no counter at all
    (q,), _ = c.place([Samples(None, np.zeros((20, 4)))], 14.5)
    assert (q.gap, q.exact) == (980, False)


def test_clock_backwards_step_is_a_reset_but_a_long_gap_after_a_backlog_is_exact():
    c = IndexClock(1000.0)
    c.place([S(0, 10)], 0.010)
    c.place([S(10, 10)], 0.020)
    # The device restarted without disconnecting (counter back to 0), 0.5 s later.
    (p,), _ = c.place([SeqReset(0, 20), S(0, 10)], 0.520)
    assert (p.index, p.gap, p.reason, p.exact) == (20 + 490, 490, "reset", False)
    # Restarted within one read: nothing measurable lost, but still reported.
    placed, _ = c.place([S(10, 10), SeqReset(0, 20), S(0, 10)], 0.530)
    assert [(q.gap, q.reason) for q in placed] == [(0, ""), (0, "reset")]
    # A port opened on a backlog: 0.12 s of old frames arrive at once, then the
    # first timely frame after 16 s the device dropped meanwhile: a gap, exact.
    c3 = IndexClock(1000.0)
    c3.place([S(500, 30)], 100.000)
    c3.place([S(530, 90)], 100.002)
    (b,), _ = c3.place([SeqGap(16000, 16620), S(16620, 10)], 100.004)
    assert (b.index, b.gap, b.reason, b.exact) == (16120, 16000, "seq", True)
    # The loop was busy for 3 s: the buffered 0.2 s arrive late, then a real
    # 2.8 s gap (the device dropped what did not fit): all at once, but exact.
    c2 = IndexClock(1000.0)
    c2.place([S(0, 10)], 0.010)
    placed, _ = c2.place([S(10, 200), SeqGap(2800, 3010), S(3010, 10)], 3.02)
    assert [(q.index, q.gap, q.reason) for q in placed] == [(10, 0, ""), (3010, 2800, "seq")]


# ------------------------------------------------------------------- faults


def test_uart_at_the_right_rate_or_within_tolerance_reads_the_bytes_and_far_off_reads_garbage():
    frames = b"".join(encode_frame(k * 10, np.full((10, 4), 1000 + k)) for k in range(20))
    assert uart_misread(frames, 1.0) == frames
    assert uart_misread(frames, 1.02) == frames  # a UART tolerates a few percent
    p = sync(FrameParser())
    p.feed(uart_misread(frames, 0.5))
    assert p.stats.frames == 0 and p.stats.corrupt > 0


def test_device_stream_faults_show_up_as_the_parser_counts_them():
    sig = np.random.default_rng(0).normal(0, 0.01, (3000, 4))
    ds = DeviceStream(sig, frame=10, faults=Faults(drop_every=5))
    p = FrameParser()
    items = p.feed(b"\x00" + ds.next_frames(50))
    assert ds.stats.dropped == 10
    assert p.stats.gaps == 9 and p.stats.missing == 90  # the 50th frame, dropped last, is not yet seen
    truth = quantize(sig[:500], 1e-4, 0.0, 2)
    for s_, row in by_seq(items).items():
        assert row == tuple(truth[s_].tolist())
    ds = DeviceStream(sig, frame=10, faults=Faults(truncate=0.3, seed=1))
    p = FrameParser()
    p.feed(b"\x00" + ds.next_frames(100))
    assert ds.stats.truncated > 10 and p.stats.corrupt >= 1
    assert p.stats.missing >= 10 * (ds.stats.truncated - 1)  # every cut frame is lost (the last may be pending)
    ds = DeviceStream(sig, frame=10, faults=Faults(channels=6))
    assert ChannelMismatch(6) in FrameParser().feed(b"\x00" + ds.next_frames(2))
