"""End to end with the real parts: `bioai2d` subprocesses, a real websockets client, real signals."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from bioai2d.sensor.demo_recording import generate
from scenes import write_replay_scene

REPO = Path(__file__).resolve().parent.parent
BIN = [sys.executable, "-m", "bioai2d.cli"]

# The ratio locator maps ratios linearly onto the pad, which distorts away from
# the centre (Supp. Fig. 14); the demo's touches stay in the central region
# [35, 65] mm, where the distortion plus the hairs' jitter stays below this.
POSITION_TOLERANCE_MM = 6.0


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    rec = generate(duration=8.0, seed=3)
    csv, truth = rec.write(d / "rec.csv")
    return rec, csv


def match(events, rec, tol_s=0.002):
    """Pair each touch event with the nearest true pulse; return (pairs, unmatched events)."""
    tt = rec.truth_t
    pairs, stray = [], []
    for ev in events:
        k = int(np.argmin(np.abs(tt - ev["t"])))
        if abs(tt[k] - ev["t"]) <= tol_s:
            pairs.append((ev, k))
        else:
            stray.append(ev)
    return pairs, stray


def check_touches(events, rec, t_from=0.0):
    pairs, stray = match(events, rec)
    assert not stray, f"{len(stray)} touch events match no true pulse, e.g. {stray[:2]}"
    truth_in_span = int(np.sum(rec.truth_t >= t_from))
    found = len({k for _, k in pairs})
    assert found >= 0.95 * truth_in_span, (found, truth_in_span)
    err = np.array([np.hypot(ev["x"] - rec.truth_x[k], ev["y"] - rec.truth_y[k]) for ev, k in pairs])
    assert np.all(err < POSITION_TOLERANCE_MM), f"max position error {err.max():.2f} mm"
    for ev, _ in pairs:
        assert {"x", "y", "force", "sigma"} <= set(ev) and ev["sigma"] > 0
    return err


def bioai2d(*args, cwd=None, timeout=120):
    return subprocess.run([*BIN, *args], cwd=cwd, capture_output=True, text=True, timeout=timeout)


def read_jsonl(path):
    return [json.loads(line) for line in Path(path).read_text().splitlines()]


# ---------------------------------------------------------------- process


def test_process_touchpad_scene_matches_the_known_touches(recording, tmp_path):
    rec, csv = recording
    out = tmp_path / "ev.jsonl"
    r = bioai2d("process", str(REPO / "configs/touchpad.yaml"), "--input", str(csv), "--out", str(out))
    assert r.returncode == 0, r.stderr
    events = read_jsonl(out)
    # the touchpad scene publishes touches, and the tracker's tracks and swipes
    assert "touch" in {e["topic"] for e in events} <= {"touch", "track", "swipe"}
    check_touches([e for e in events if e["topic"] == "touch"], rec)


def test_process_events_do_not_depend_on_block_size(recording, tmp_path):
    rec, csv = recording
    outs = []
    for block in ("0.0003", "0.0137", "1.0"):  # 3 samples, an odd size, 1 s
        out = tmp_path / f"ev{block}.jsonl"
        r = bioai2d("process", str(REPO / "configs/demo.yaml"), "--input", str(csv), "--out", str(out), "--block", block)
        assert r.returncode == 0, r.stderr
        outs.append(sorted(out.read_text().splitlines()))
    assert outs[0] == outs[1] == outs[2]
    assert len(outs[0]) > 100


@pytest.mark.parametrize(
    "content, line, needle",
    [
        (None, 0, "no such file"),
        ("t,v1,v2,v3,v4\n0.0,1,2,3,4\n0.001,1,2,x,4\n0.002,1,2,3,4\n", 3, ""),
        # rows at 1 ms, except that line 8's t is 0.5 ms late
        ("t,v1,v2,v3,v4\n" + "".join(f"{k / 1000 + (0.0005 if k == 6 else 0)},1,2,3,4\n" for k in range(12)), 8, "not uniform"),
        ("time,a,b\n0,1,2\n", 1, "t,v1,v2,v3,v4"),
    ],
    ids=["missing", "malformed-row", "non-uniform-t", "bad-header"],
)
def test_bad_recording_gives_one_located_message(tmp_path, content, line, needle):
    rec = tmp_path / "bad.csv"
    if content is not None:
        rec.write_text(content)
    r = bioai2d("process", str(REPO / "configs/touchpad.yaml"), "--input", str(rec), "--out", str(tmp_path / "o.jsonl"))
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    where = f"{rec}:{line}:" if line else f"{rec}"
    assert lines[0].startswith(where) and needle in lines[0], lines[0]
    assert "Traceback" not in r.stderr


def test_process_a_live_scene_whose_source_publishes_gaps(recording, tmp_path):
    """configs/serial.yaml publishes the serial source's gap events: a replay has
    none, so process leaves that edge out and runs the rest of the scene."""
    rec, csv = recording
    out = tmp_path / "ev.jsonl"
    r = bioai2d("process", str(REPO / "configs/serial.yaml"), "--input", str(csv), "--out", str(out))
    assert r.returncode == 0, r.stderr
    events = read_jsonl(out)
    assert events and {e["topic"] for e in events} == {"touch"}


def test_validate_stock_scenes():
    for scene in ("demo.yaml", "touchpad.yaml"):
        r = bioai2d("validate", str(REPO / "configs" / scene))
        assert r.returncode == 0, r.stderr


def test_plugins_lists_ports_and_params():
    r = bioai2d("plugins")
    assert r.returncode == 0, r.stderr
    for name in ("replay", "bandpass", "spike_detector", "locator", "websocket", "jsonl"):
        assert f"{name} (" in r.stdout
    assert "param low" in r.stdout and "outputs: filtered: SampleBlock" in r.stdout


# ------------------------------------------------------------------- live


def scene(tmp_path, csv, *, speed, loop, order=4, watch=False):
    return write_replay_scene(tmp_path / "live.yaml", csv, speed=speed, loop=loop, order=order,
                              events=("locator.touch", "spikes.spike"),
                              runtime=f"watch: {str(watch).lower()}, watch_interval: 0.2")


class Daemon:
    def __init__(self, config: Path, *overrides: str, port_file: Path | None = None):
        self.config = config
        self.port_file = port_file or config.parent / "ws.port"
        sets = [a for o in overrides for a in ("--set", o)]
        self.proc = subprocess.Popen(
            [*BIN, "run", str(config), *sets], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            cwd=config.parent,
        )

    async def port(self, timeout=20.0) -> int:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if self.port_file.exists() and self.port_file.read_text().strip():
                return int(self.port_file.read_text())
            if self.proc.poll() is not None:
                raise AssertionError(f"daemon exited: {self.proc.stderr.read()}")
            await asyncio.sleep(0.05)
        raise AssertionError("daemon did not start listening")

    def signal(self, sig):
        self.proc.send_signal(sig)

    def wait(self, timeout=15.0) -> int:
        return self.proc.wait(timeout=timeout)

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


async def recv_json(ws, timeout=10.0):
    return json.loads(await asyncio.wait_for(ws.recv(), timeout))


async def subscribe(ws, topics):
    await ws.send(json.dumps({"op": "subscribe", "topics": topics}))
    while True:
        msg = await recv_json(ws)
        if msg.get("op") == "subscribed":
            return msg


@pytest.mark.parametrize("scene", ["touchpad", "robot_dog"])
async def test_stock_scene_runs_as_shipped_from_a_clone(scene, tmp_path):
    """`bioai2d run configs/SCENE.yaml` with nothing but the repository (no generated file, no
    hardware): its own source plays, and a real client gets touches."""
    port_file = tmp_path / "ws.port"
    d = Daemon(REPO / "configs" / f"{scene}.yaml", "ws.port=0", f"ws.port_file={port_file}", port_file=port_file)
    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await subscribe(ws, ["touch"])
            touches = 0
            while touches < 5:
                msg = await recv_json(ws, timeout=30)
                touches += msg.get("topic") == "touch"
        d.signal(signal.SIGTERM)
        assert d.wait() == 0
    finally:
        d.kill()


async def test_live_daemon_publishes_touches_to_a_websocket_client(recording, tmp_path):
    rec, csv = recording
    d = Daemon(scene(tmp_path, csv, speed=2.0, loop=False))
    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            hello = await recv_json(ws)
            assert hello["op"] == "hello" and hello["protocol"] == 1
            assert {"touch", "spike", "status"} <= set(hello["topics"])
            assert (await subscribe(ws, ["touch"]))["topics"] == ["touch"]
            # A bad client message gets an error reply and the connection stays.
            await ws.send("this is not json")
            events = []
            saw_error = False
            try:
                while True:
                    msg = await recv_json(ws, timeout=30)
                    if msg.get("op") == "error":
                        saw_error = True
                    elif msg.get("topic") == "touch":
                        events.append(msg)
            except ConnectionClosed as exc:
                # The recording ran out: the daemon stopped and said goodbye (1001).
                assert exc.rcvd is not None and exc.rcvd.code == 1001
        assert saw_error
        assert d.wait() == 0
        assert len(events) > 50
        check_touches(events, rec, t_from=events[0]["t"])
    finally:
        d.kill()


async def test_sigterm_closes_clients_1001_and_exits_0(recording, tmp_path):
    rec, csv = recording
    d = Daemon(scene(tmp_path, csv, speed=1.0, loop=True))
    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await recv_json(ws)
            await subscribe(ws, ["spike"])
            await recv_json(ws, timeout=10)  # the graph is running
            d.signal(signal.SIGTERM)
            with pytest.raises(ConnectionClosed) as info:
                while True:
                    await recv_json(ws, timeout=10)
            assert info.value.rcvd.code == 1001
        assert d.wait() == 0
    finally:
        d.kill()


async def test_sighup_reload_keeps_clients_and_rejects_a_bad_config(recording, tmp_path):
    rec, csv = recording
    cfg = scene(tmp_path, csv, speed=1.0, loop=True)
    good = cfg.read_text()
    d = Daemon(cfg)

    async def next_status(ws, kind):
        while True:
            msg = await recv_json(ws, timeout=15)
            if msg.get("topic") == "status" and msg.get("kind") == kind:
                return msg

    async def touches_continue(ws, n=3):
        got = 0
        while got < n:
            msg = await recv_json(ws, timeout=15)
            got += msg.get("topic") == "touch"

    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await recv_json(ws)
            await subscribe(ws, ["touch", "status"])
            await touches_continue(ws)

            cfg.write_text(good.replace("params: {order: 4}", "params: {order: 4, ordr: 2}"))
            d.signal(signal.SIGHUP)
            failed = await next_status(ws, "reload_failed")
            assert f"{cfg}:8:" in failed["error"] and "ordr" in failed["error"]
            await touches_continue(ws)  # the old graph kept running

            cfg.write_text(good.replace("params: {order: 4}", "params: {order: 2}"))
            d.signal(signal.SIGHUP)
            done = await next_status(ws, "reload")
            assert done["changed"] == ["filter"]
            await touches_continue(ws)  # same connection, events still flowing
        d.signal(signal.SIGINT)
        assert d.wait() == 0
    finally:
        d.kill()


async def test_editing_the_config_file_hot_reloads_without_a_signal(recording, tmp_path):
    rec, csv = recording
    cfg = scene(tmp_path, csv, speed=1.0, loop=True, watch=True)
    d = Daemon(cfg)
    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await recv_json(ws)
            await subscribe(ws, ["touch", "status"])
            cfg.write_text(cfg.read_text().replace("params: {order: 4}", "params: {order: 3}"))
            while True:
                msg = await recv_json(ws, timeout=15)
                if msg.get("topic") == "status" and msg.get("kind") == "reload":
                    break
            assert msg["changed"] == ["filter"] and msg["added"] == [] and msg["removed"] == []
            got = 0
            while got < 3:  # still connected, touches still flowing
                got += (await recv_json(ws, timeout=15)).get("topic") == "touch"
        d.signal(signal.SIGTERM)
        assert d.wait() == 0
    finally:
        d.kill()


async def test_client_subscriptions_drive_what_runs(recording, tmp_path):
    """With nobody subscribed to touch or spike the DSP stages idle; a subscription wakes them."""
    rec, csv = recording
    d = Daemon(scene(tmp_path, csv, speed=1.0, loop=True))

    async def demand_status(ws):
        while True:
            msg = await recv_json(ws, timeout=15)
            if msg.get("topic") == "status" and msg.get("kind") == "demand":
                return msg

    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await recv_json(ws)
            await subscribe(ws, ["status"])
            await subscribe(ws, ["touch"])
            woke = await demand_status(ws)
            assert {"filter", "spikes", "locator"} <= set(woke["active"])
            await subscribe(ws, ["touch"])
            await ws.send(json.dumps({"op": "unsubscribe", "topics": ["touch"]}))
            slept = await demand_status(ws)
            assert {"filter", "spikes", "locator"} <= set(slept["idle"])
            # Unknown topics are refused and the connection stays usable.
            await ws.send(json.dumps({"op": "subscribe", "topics": ["nonsense"]}))
            while (msg := await recv_json(ws))["op"] != "error":
                pass
            assert "nonsense" in msg["error"]
            assert (await subscribe(ws, ["spike"]))["topics"] == ["spike", "status"]
        d.signal(signal.SIGTERM)
        assert d.wait() == 0
    finally:
        d.kill()
