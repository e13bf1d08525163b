"""The ``serial`` source over real pseudo-terminals: the stage opens the slave with pyserial, the test
writes frames into the master. No timing assertions: every wait is bounded, and the one wall-clock
figure checked (the jump after a replug) is checked against bounds the test itself measured."""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path

import numpy as np
import pytest

from bioai2d.config import load_config
from bioai2d.emulate import DeviceStream, Faults, PtyDevice, uart_misread
from bioai2d.errors import ConfigError
from bioai2d.runtime import Runtime
from bioai2d.serialproto import SEQ_MOD, encode_frame, encode_lines, frame_body, cobs_encode
from stages import Collect

RATE = 10000.0
SCALE = 1e-4


def config(tmp_path: Path, params: dict, *, extra: str = "", sink_inputs: str = "[source.samples, source.gap]",
           name: str = "serial.yaml") -> Path:
    lines = [
        "nodes:",
        f"  source: {{plugin: serial, params: {json.dumps(params)}}}",
        f"  sink: {{plugin: t_collect, inputs: {{events: {sink_inputs}}}}}",
        *(f"  {line}" for line in extra.splitlines()),
        "runtime: {watch: false, backoff_initial: 0.05, backoff_max: 0.2}",
    ]
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n")
    return p


def params(link: Path, **kw) -> dict:
    return {"port": str(link), "rate": RATE, "scale": SCALE, "block": 0.005, "report_interval": 0, **kw}


async def until(cond, timeout: float = 10.0, what: str = "condition"):
    t_end = time.monotonic() + timeout
    while True:
        v = cond()
        if v:
            return v
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.01)


async def send(dev: PtyDevice, data: bytes, chunk: int = 700) -> None:
    """Write everything, in pieces (partial reads on the other side), never blocking the loop."""
    view = memoryview(data)
    while view:
        n = dev.write(view[:chunk])
        view = view[n:]
        await asyncio.sleep(0.001 if n else 0.005)


def blocks(sink: Collect):
    return [m for t, m in sink.got if t == "samples"]


def gaps(sink: Collect):
    return [m for t, m in sink.got if t == "gap"]


def delivered(sink: Collect) -> int:
    return sum(b.n for b in blocks(sink))


def statuses(sink: Collect, kind: str, node: str = "source"):
    return [s for s in sink.status if s.node == node and s.kind == kind]


def check_continuity(sink: Collect) -> dict[int, np.ndarray]:
    """Time stays the sample index: each block starts where the last ended plus its declared gap."""
    out: dict[int, np.ndarray] = {}
    end = None
    for b in blocks(sink):
        if end is not None:
            assert b.index == end + b.gap_before, (b.index, end, b.gap_before)
        for k in range(b.n):
            out[b.index + k] = b.data[k]
        end = b.end
    return out


def volts(counts: np.ndarray, offset: float = 0.0) -> np.ndarray:
    v = counts.astype(np.int16) * SCALE  # the stage's own arithmetic, so equality is exact
    if offset:
        v += offset
    return v


@pytest.fixture
def link(tmp_path):
    return tmp_path / "serial" / "by-id" / "usb-BioAI2_pad-if00"


@pytest.fixture
def device(link):
    link.parent.mkdir(parents=True, exist_ok=True)
    devs = [PtyDevice(link)]
    yield devs
    for d in devs:
        d.unplug()


async def started(cfg: Path) -> tuple[Runtime, Collect]:
    rt = Runtime(load_config(cfg))
    rt.build()
    await rt.start()
    return rt, Collect.instances["sink"]


async def connected(sink: Collect, n: int = 1, kind: str = "connected"):
    await until(lambda: len(statuses(sink, kind)) >= n, what=f"{kind} on status")


# ------------------------------------------------------------------ streams


async def test_clean_stream_over_a_pty_reconstructs_the_samples_exactly(tmp_path, link, device):
    rng = np.random.default_rng(1)
    truth = rng.integers(-32768, 32768, (3000, 4))
    seq0 = SEQ_MOD - 1234  # crosses the sequence wrap on the way
    wire = b"".join(encode_frame(seq0 + k, truth[k : k + 10]) for k in range(0, 3000, 10))
    rt, sink = await started(config(tmp_path, params(link, offset=0.5)))
    try:
        await connected(sink)
        await send(device[0], wire, chunk=333)
        await until(lambda: delivered(sink) == 3000, what="all samples")
        got = check_continuity(sink)
        assert sorted(got) == list(range(3000))
        assert np.array_equal(np.array([got[i] for i in range(3000)]), volts(truth, 0.5))
        assert not gaps(sink) and all(b.gap_before == 0 for b in blocks(sink))
        (synced,) = statuses(sink, "synced")
        assert synced.detail["seq"] == seq0 and synced.detail["index"] == 0
        st = rt.nodes["source"].stage.stats
        assert (st.frames, st.corrupt, st.gaps, st.presync) == (300, 0, 0, 0)
    finally:
        await rt.stop()


async def test_corrupt_truncated_and_skipped_frames_are_counted_and_become_exact_gaps(tmp_path, link, device):
    rng = np.random.default_rng(2)
    truth = rng.integers(-3000, 3000, (2000, 4))

    def flip(f: bytes, i: int) -> bytes:  # change byte i, never into a delimiter
        return f[:i] + bytes([f[i] ^ (0x5A if f[i] != 0x5A else 0xA5)]) + f[i + 1 :]

    seqs = list(range(0, 1000, 10)) + list(range(1037, 1990, 10))  # the device skipped 1000..1036
    wire = b""
    for s in seqs:
        f = encode_frame(s, truth[s : s + 10])
        if s == 200:  # bytes changed: CRC
            f = flip(flip(f, 15), 16)
        elif s == 400:  # truncated: its tail and delimiter never came, so frame 410 merges into it
            f = f[: len(f) // 2]
        elif s == 600:  # a zero byte in the middle: two corrupt pieces
            f = f[:30] + b"\x00" + f[31:]
        wire += f
    last = seqs[-1] + 10
    rt, sink = await started(config(tmp_path, params(link)))
    try:
        await connected(sink)
        await send(device[0], wire)
        await until(lambda: blocks(sink) and blocks(sink)[-1].end == last, what="the last frame")
        got = check_continuity(sink)
        for i, row in got.items():  # every delivered sample sits at its true index
            assert np.array_equal(row, volts(truth[i]))
        assert [(g.at, g.missing, g.reason, g.exact) for g in gaps(sink)] == [
            (200, 10, "seq", True), (400, 20, "seq", True), (600, 10, "seq", True), (1000, 37, "seq", True)]
        for g in gaps(sink):
            assert g.index == g.at + g.missing
        assert len(got) == last - 77
        st = rt.nodes["source"].stage.stats
        assert st.gaps == 4 and st.missing == 77
        assert st.corrupt == 4 and st.reasons.get("crc", 0) + st.reasons.get("cobs", 0) >= 2
    finally:
        await rt.stop()


async def test_line_mode_with_a_counter_over_a_pty(tmp_path, link, device):
    rng = np.random.default_rng(3)
    vals = np.round(rng.normal(0, 0.2, (600, 4)), 6)
    text = encode_lines(vals[:300], seq=0) + b"# a comment\n" + encode_lines(vals[305:], seq=305)
    rt, sink = await started(config(tmp_path, params(link, mode="line")))
    try:
        await connected(sink)
        await send(device[0], b"\n" + text)
        await until(lambda: delivered(sink) == 595, what="all lines")
        got = check_continuity(sink)
        expect = np.array([[float(f"{v:.6f}") for v in row] for row in vals])
        assert sorted(got) == [i for i in range(600) if not 300 <= i < 305]
        assert all(np.array_equal(got[i], expect[i]) for i in got)
        assert [(g.at, g.missing) for g in gaps(sink)] == [(300, 5)]
        assert rt.nodes["source"].stage.stats.comments == 1
    finally:
        await rt.stop()


# ------------------------------------------------------------ unplug, replug


async def test_unplug_and_replug_reconnects_reports_and_the_graph_keeps_running(tmp_path, link, device):
    rng = np.random.default_rng(4)
    truth = rng.integers(-3000, 3000, (800, 4))
    extra = "ramp: {plugin: t_ramp, params: {blocks: 100000, n: 10, pause: 0.005}}\n" \
            "other: {plugin: t_collect, inputs: {events: [ramp.samples]}}"
    rt, sink = await started(config(tmp_path, params(link), extra=extra))
    other = Collect.instances["other"]
    try:
        await connected(sink)
        t_first_sent = time.monotonic()  # the last read before the unplug comes after this
        await send(device[0], b"".join(encode_frame(k, truth[k : k + 10]) for k in range(0, 500, 10)))
        await until(lambda: delivered(sink) == 500, what="the first part")

        t_unplug = time.monotonic()
        device[0].unplug()  # the master closes and the by-id link disappears
        await until(lambda: statuses(sink, "disconnected"), what="disconnected")
        await until(lambda: statuses(sink, "waiting"), what="waiting")
        assert "no such port" in statuses(sink, "waiting")[0].detail["error"]
        ramp_then = len(other.got)
        await until(lambda: len(other.got) >= ramp_then + 5, what="the rest of the graph running meanwhile")

        device.append(PtyDevice(link))  # plugged in again (a new tty behind the same link)
        await connected(sink, kind="reconnected")
        t_first_write = time.monotonic()
        # The device restarted: its counter starts again at 0.
        await send(device[1], b"".join(encode_frame(k - 500, truth[k : k + 10]) for k in range(500, 800, 10)))
        await until(lambda: delivered(sink) == 800, what="the second part")
        t_seen = time.monotonic()

        got = check_continuity(sink)
        (gap,) = gaps(sink)
        assert (gap.at, gap.reason, gap.exact) == (500, "reconnect", False)
        # The index jumped by the time the device was away, measured by the wall
        # clock: within what this test itself saw (minus at most the 300 samples
        # that arrived in the first read after the replug).
        assert (t_first_write - t_unplug) * RATE - 301 <= gap.missing <= (t_seen - t_first_sent) * RATE
        assert sorted(got) == list(range(500)) + list(range(500 + gap.missing, 800 + gap.missing))
        assert all(np.array_equal(got[i], volts(truth[i])) for i in range(500))
        assert all(np.array_equal(got[500 + gap.missing + j], volts(truth[500 + j])) for j in range(300))
        (synced,) = [s for s in statuses(sink, "synced") if s.detail["gap"]]
        assert synced.detail["gap"] == gap.missing and synced.detail["exact"] is False
        assert rt.nodes["source"].stage.reconnects == 1
        assert not statuses(sink, "error")
    finally:
        await rt.stop()


# ------------------------------------------------------------- clear errors


async def test_wrong_baud_rate_is_reported_as_garbage_with_a_baudrate_hint(tmp_path, link, device):
    stream = DeviceStream(np.random.default_rng(5).normal(0, 0.1, (4000, 4)), faults=Faults(baud_ratio=0.5))
    rt, sink = await started(config(tmp_path, params(link, baudrate=115200)))
    try:
        await connected(sink)
        for _ in range(20):
            await send(device[0], stream.next_frames(20))
            if statuses(sink, "garbage"):
                break
        (g,) = await until(lambda: statuses(sink, "garbage"), what="garbage on status")
        msg = g.detail["error"]
        assert "baudrate=115200" in msg and "mode=binary" in msg and "no valid one" in msg
        assert not blocks(sink)  # garbage never becomes samples
    finally:
        await rt.stop()


async def test_text_lines_into_a_binary_stage_suggest_line_mode(tmp_path, link, device):
    rt, sink = await started(config(tmp_path, params(link)))
    try:
        await connected(sink)
        text = encode_lines(np.random.default_rng(6).normal(0, 0.1, (2000, 4)))
        await send(device[0], text)
        (g,) = await until(lambda: statuses(sink, "garbage"), what="garbage on status")
        assert "set mode: line" in g.detail["error"]
    finally:
        await rt.stop()


@pytest.mark.parametrize("mode, needle", [("binary", "sends 3 channels per sample"), ("line", "sends 6 values per line")])
async def test_wrong_channel_count_is_a_clear_error_and_the_stage_is_restarted(tmp_path, link, device, mode, needle):
    k = 3 if mode == "binary" else 6
    rt, sink = await started(config(tmp_path, params(link, mode=mode)))
    try:
        await connected(sink)
        for rep in range(50):
            if mode == "binary":
                data = b"".join(cobs_encode(frame_body(j * 10, np.zeros((10, k), int))) + b"\x00"
                                for j in range(rep * 5, rep * 5 + 5))
            else:
                data = b"1,2,3,4,5,6\n" * 20
            await send(device[0], data)
            if statuses(sink, "restart"):
                break
        errors = await until(lambda: statuses(sink, "error"), what="error on status")
        assert needle in errors[0].detail["error"] and "channels=4" in errors[0].detail["error"]
        await until(lambda: statuses(sink, "restart"), what="restart")
        assert not blocks(sink)
    finally:
        await rt.stop()


async def test_a_device_faster_than_the_configured_rate_is_reported(tmp_path, link, device, monkeypatch):
    from bioai2d_plugins.serial_source import SerialSource

    monkeypatch.setattr(SerialSource, "RATE_WINDOW", 0.5)
    rt, sink = await started(config(tmp_path, params(link, rate=5000.0)))
    try:
        await connected(sink)
        t0, sent = time.monotonic(), 0
        while not statuses(sink, "rate_mismatch") and time.monotonic() - t0 < 10:
            due = int((time.monotonic() - t0) * 10000) // 10 * 10  # the device really runs at 10 kHz
            if due > sent:
                await send(device[0], b"".join(encode_frame(k, np.zeros((10, 4), int)) for k in range(sent, due, 10)))
                sent = due
            await asyncio.sleep(0.005)
        (r,) = statuses(sink, "rate_mismatch")
        assert r.detail["measured"] > 1.2 * 5000 and "set rate to the device's sample rate" in r.detail["error"]
    finally:
        await rt.stop()


@pytest.mark.parametrize(
    "bad, needle",
    [
        ({"channels": 5}, "only 4 channels are supported"),
        ({"usb": "2341:0043"}, "exactly one of port"),
        ({"port": None, "usb": "arduino"}, 'expected "VID:PID"'),
        ({"serial_number": "X1"}, "serial_number goes with usb"),
        ({"mode": "ascii"}, "mode"),
    ],
)
def test_bad_params_are_located_config_errors(tmp_path, link, bad, needle):
    cfg = config(tmp_path, {**params(link), **bad})
    with pytest.raises(ConfigError) as info:
        load_config(cfg)
    assert needle in str(info.value) and f"{cfg}:2:" in str(info.value)


def test_a_missing_port_is_an_error_at_load_when_not_waiting(tmp_path, link):
    rt = Runtime(load_config(config(tmp_path, params(link, wait_for_device=False))))
    with pytest.raises(ConfigError, match="no such port"):
        rt.build()


async def test_exclusive_open_a_second_reader_is_told_the_port_is_busy(tmp_path, link, device):
    extra = f"second: {{plugin: serial, params: {json.dumps(params(link))}}}"
    rt, sink = await started(config(tmp_path, params(link), extra=extra))
    try:
        await until(lambda: statuses(sink, "connected") + statuses(sink, "connected", "second"), what="one open")
        await until(lambda: statuses(sink, "waiting") + statuses(sink, "waiting", "second"), what="the other waiting")
        waiting = statuses(sink, "waiting") + statuses(sink, "waiting", "second")
        assert "busy" in waiting[0].detail["error"]
        assert len(statuses(sink, "connected") + statuses(sink, "connected", "second")) == 1
    finally:
        await rt.stop()


async def test_usb_vid_pid_and_serial_number_resolve_through_list_ports(tmp_path, device, monkeypatch):
    from serial.tools import list_ports

    class Port:
        def __init__(self, dev, sn):
            self.device, self.vid, self.pid, self.serial_number = dev, 0x2341, 0x0043, sn

    ports = [Port("/dev/nonexistent-a", "A1"), Port(device[0].path, "B2")]
    monkeypatch.setattr(list_ports, "comports", lambda: ports)
    p = {"usb": "2341:0043", "serial_number": "B2", "rate": RATE, "report_interval": 0}
    rt, sink = await started(config(tmp_path, p))
    try:
        (c,) = await until(lambda: statuses(sink, "connected"), what="connected")
        assert c.detail["device"] == device[0].path
    finally:
        await rt.stop()
    p.pop("serial_number")
    rt, sink = await started(config(tmp_path, p, name="ambiguous.yaml"))
    try:
        (w,) = await until(lambda: statuses(sink, "waiting"), what="waiting")
        assert "2 devices match 2341:0043: set serial_number to one of" in w.detail["error"]
    finally:
        await rt.stop()


# ---------------------------------------------------------------- hot-swap


async def test_hot_swap_continues_the_stream_without_duplicates_and_any_loss_is_an_exact_gap(tmp_path, link, device):
    rng = np.random.default_rng(7)
    truth = rng.integers(-3000, 3000, (20000, 4))
    cfg = config(tmp_path, params(link))
    rt, sink = await started(cfg)
    sent = 0

    async def writer():  # a device: frames at the sample rate, in real time
        nonlocal sent
        t0 = time.monotonic()
        while sent < 20000:
            due = min(20000, int((time.monotonic() - t0) * RATE) // 10 * 10)
            if due > sent:
                await send(device[0], b"".join(encode_frame(k, truth[k : k + 10]) for k in range(sent, due, 10)))
                sent = due
            await asyncio.sleep(0.002)

    try:
        await connected(sink)
        task = asyncio.create_task(writer())
        await until(lambda: delivered(sink) >= 3000, what="streaming")
        assert await rt.reload(load_config(config(tmp_path, params(link, block=0.02), name="new.yaml")))
        await task
        await until(lambda: blocks(sink) and blocks(sink)[-1].end == 20000, what="the last sample")
        got = check_continuity(sink)  # strictly increasing: nothing delivered twice
        assert all(np.array_equal(row, volts(truth[i])) for i, row in got.items())
        assert len(got) + sum(g.missing for g in gaps(sink)) == 20000
        assert all(g.exact and g.reason in ("seq", "reconnect") for g in gaps(sink))
        assert statuses(sink, "reload", node="")
    finally:
        await rt.stop()
