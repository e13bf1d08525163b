"""The systemd notify protocol, against real AF_UNIX datagram sockets the tests bind.

Pure parts first (encoding, addresses, the watchdog interval), then the
notifier on a real socket (path and abstract namespace), the watchdog's being
on the event loop, and a real ``bioai2d run`` subprocess under a
``NOTIFY_SOCKET`` and ``WATCHDOG_USEC`` set by the test: READY, STATUS,
WATCHDOG, RELOADING on SIGHUP, STOPPING on SIGTERM, and a second signal
forcing the exit.
"""

from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time
import uuid
from pathlib import Path

import pytest

from bioai2d import service
from bioai2d.sensor.demo_recording import generate
from scenes import write_replay_scene

REPO = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
TIMEOUT = 15.0  # bound on any one wait; never a pass/fail threshold

# `bioai2d` with the test stages (tests/stages.py) registered, for scenes that need them.
WITH_TEST_STAGES = [
    sys.executable, "-c",
    "import sys; sys.path.insert(0, sys.argv.pop(1)); import stages; stages.register_all(); "
    "from bioai2d.cli import main; sys.exit(main(sys.argv[1:]))",
    str(TESTS),
]
BIN = [sys.executable, "-m", "bioai2d.cli"]


# ----------------------------------------------------------------- pure


def test_encode_is_key_value_lines_and_round_trips():
    data = service.encode({"READY": 1, "STATUS": "running: 5 stages\nsecond line"})
    assert data == b"READY=1\nSTATUS=running: 5 stages second line\n"
    assert service.decode(data) == {"READY": "1", "STATUS": "running: 5 stages second line"}
    with pytest.raises(ValueError):
        service.encode({"A=B": 1})
    assert len(service.encode({"STATUS": "x" * 5000})) < 1100  # one short datagram


def test_parse_address():
    assert service.parse_address("/run/systemd/notify") == "/run/systemd/notify"
    assert service.parse_address("@bioai2d-test") == b"\0bioai2d-test"
    assert service.parse_address("") is None and service.parse_address(None) is None
    assert service.parse_address("vsock:2:1234") is None  # not supported: notifications off


def test_watchdog_interval_is_half_of_watchdog_usec_and_honours_watchdog_pid():
    assert service.watchdog_interval({"WATCHDOG_USEC": "4000000"}) == 2.0
    assert service.watchdog_interval({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": str(os.getpid())}) == 2.0
    assert service.watchdog_interval({"WATCHDOG_USEC": "4000000", "WATCHDOG_PID": "1"}) is None  # someone else's
    for bad in ({}, {"WATCHDOG_USEC": "0"}, {"WATCHDOG_USEC": "soon"}, {"WATCHDOG_USEC": "-5"}):
        assert service.watchdog_interval(bad) is None


def test_reloading_carries_clock_monotonic_usec():
    before = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    fields = service.reloading()
    after = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
    assert fields["RELOADING"] == 1 and before <= fields["MONOTONIC_USEC"] <= after
    assert service.encode(fields).startswith(b"RELOADING=1\nMONOTONIC_USEC=")


# -------------------------------------------------------- real sockets


class Listener:
    """A bound AF_UNIX datagram socket, like systemd's notify socket, collecting every datagram."""

    def __init__(self, tmp_path: Path, abstract: bool):
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        if abstract:
            name = f"bioai2d-test-{uuid.uuid4().hex}"
            self.sock.bind(b"\0" + name.encode())
            self.env_value = "@" + name
        else:
            path = tmp_path / "notify.sock"
            self.sock.bind(str(path))
            self.env_value = str(path)
        self.sock.setblocking(False)
        self.got: list[tuple[float, dict[str, str]]] = []
        self.proc: subprocess.Popen | None = None  # the daemon, for diagnostics if it died

    def drain(self) -> list[dict[str, str]]:
        new = []
        while True:
            try:
                data = self.sock.recv(4096)
            except BlockingIOError:
                return new
            fields = service.decode(data)
            self.got.append((time.monotonic(), fields))
            new.append(fields)

    async def until(self, pred, what: str, timeout: float = TIMEOUT) -> dict[str, str]:
        """The next datagram (after those already seen by until) satisfying ``pred``."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        start = getattr(self, "_pos", 0)
        while True:
            self.drain()
            for i in range(start, len(self.got)):
                if pred(self.got[i][1]):
                    self._pos = i + 1
                    return self.got[i][1]
            start = len(self.got)
            if loop.time() > deadline or (self.proc is not None and self.proc.poll() is not None):
                err = ""
                if self.proc is not None and self.proc.poll() is not None:
                    err = f"; the daemon exited {self.proc.returncode}: {self.proc.stderr.read()[-2000:]}"
                pytest.fail(f"no {what} notification; got {[f for _, f in self.got]}{err}")
            await asyncio.sleep(0.02)

    def close(self):
        self.sock.close()


@pytest.mark.parametrize("abstract", [False, True], ids=["path", "abstract"])
def test_notifier_sends_to_a_real_datagram_socket(tmp_path, abstract):
    lst = Listener(tmp_path, abstract)
    try:
        n = service.Notifier.from_env({"NOTIFY_SOCKET": lst.env_value, "WATCHDOG_USEC": "1000000"})
        assert n.enabled and n.watchdog == 0.5
        assert n.notify(service.ready("running"))
        assert n.notify(service.WATCHDOG)
        assert lst.drain() == [{"READY": "1", "STATUS": "running"}, {"WATCHDOG": "1"}]
        n.close()
    finally:
        lst.close()


def test_notifier_without_a_socket_is_a_no_op_and_a_dead_socket_is_not_fatal(tmp_path):
    n = service.Notifier.from_env({})
    assert not n.enabled and n.watchdog is None and n.notify(service.ready()) is False
    gone = service.Notifier(str(tmp_path / "nobody-listens.sock"))
    assert gone.notify(service.ready()) is False and gone.notify(service.WATCHDOG) is False
    assert gone.failed == 2  # counted, logged once, never raised


def test_from_env_consume_removes_the_variables_from_the_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "x.sock"))
    monkeypatch.setenv("WATCHDOG_USEC", "2000000")
    n = service.Notifier.from_env(consume=True)
    assert n.address == str(tmp_path / "x.sock") and n.watchdog == 1.0
    assert "NOTIFY_SOCKET" not in os.environ and "WATCHDOG_USEC" not in os.environ


async def test_watchdog_pings_come_from_the_event_loop_so_a_blocked_loop_stops_them(tmp_path):
    lst = Listener(tmp_path, abstract=True)
    n = service.Notifier(service.parse_address(lst.env_value), watchdog=0.02)
    task = asyncio.create_task(service.watchdog_loop(n, 0.02))
    try:
        await lst.until(lambda f: f.get("WATCHDOG") == "1", "first WATCHDOG")
        await asyncio.sleep(0.1)
        before = len(lst.drain())
        time.sleep(0.2)  # the event loop is blocked for 10 intervals...
        during = lst.drain()
        assert during == [], "a ping was sent while the event loop was blocked"
        await asyncio.sleep(0.1)  # ...and the pings resume once it runs again
        assert any(f == {"WATCHDOG": "1"} for f in lst.drain()), before
    finally:
        task.cancel()
        lst.close()


# ------------------------------------------------------- the daemon


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    d = tmp_path_factory.mktemp("rec")
    rec = generate(duration=4.0, seed=5)
    csv, _ = rec.write(d / "rec.csv")
    return csv


def live_scene(tmp_path: Path, csv: Path, order: int = 4) -> Path:
    return write_replay_scene(tmp_path / "scene.yaml", csv, order=order, runtime="watch: false, stats_interval: 0.2")


def spawn(cmd: list[str], config: Path, listener: Listener, watchdog_usec: int | None = 200_000):
    env = dict(os.environ, NOTIFY_SOCKET=listener.env_value)
    if watchdog_usec is not None:
        env["WATCHDOG_USEC"] = str(watchdog_usec)
    listener.proc = subprocess.Popen([*cmd, "run", str(config)], env=env, cwd=config.parent,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    return listener.proc


@pytest.mark.parametrize("abstract", [True, False], ids=["abstract", "path"])
async def test_daemon_notifies_ready_watchdog_reloading_and_stopping(tmp_path, recording, abstract):
    cfg = live_scene(tmp_path, recording)
    lst = Listener(tmp_path, abstract)
    proc = spawn(BIN, cfg, lst)
    try:
        ready = await lst.until(lambda f: "READY" in f, "READY=1")
        assert ready["READY"] == "1" and ready["STATUS"].startswith("running: 5 stages")
        # READY=1 means started: the websocket sink has bound and written its port by then.
        assert (tmp_path / "ws.port").read_text().strip().isdigit()
        # WATCHDOG_USEC=200000: pings every 0.1 s from the loop (at least two seen; cadence printed).
        await lst.until(lambda f: f.get("WATCHDOG") == "1", "WATCHDOG=1")
        await lst.until(lambda f: f.get("WATCHDOG") == "1", "a second WATCHDOG=1")
        # Every stats event refreshes STATUS= with a few figures (what `systemctl status` shows).
        st = await lst.until(lambda f: "blocks/s in" in f.get("STATUS", ""), "a periodic STATUS=")
        print(f"\nperiodic STATUS: {st['STATUS']}")

        # SIGHUP with a valid change: RELOADING=1 + MONOTONIC_USEC, then READY=1 again.
        cfg.write_text(cfg.read_text().replace("order: 4", "order: 3"))
        t_before = time.clock_gettime_ns(time.CLOCK_MONOTONIC) // 1000
        proc.send_signal(signal.SIGHUP)
        rl = await lst.until(lambda f: "RELOADING" in f, "RELOADING=1")
        assert rl["RELOADING"] == "1" and int(rl["MONOTONIC_USEC"]) >= t_before
        back = await lst.until(lambda f: "READY" in f, "READY=1 after the reload")
        assert "reload failed" not in back["STATUS"]

        # SIGHUP with an invalid config: RELOADING, then READY with a status saying the old one runs.
        cfg.write_text(cfg.read_text().replace("order: 3", "order: 3, ordr: 1"))
        proc.send_signal(signal.SIGHUP)
        await lst.until(lambda f: "RELOADING" in f, "RELOADING=1 (bad config)")
        kept = await lst.until(lambda f: "READY" in f, "READY=1 after the failed reload")
        assert "reload failed, old config kept" in kept["STATUS"] and "ordr" in kept["STATUS"]
        await lst.until(lambda f: f.get("WATCHDOG") == "1", "WATCHDOG=1 after the failed reload")

        proc.send_signal(signal.SIGTERM)
        stopping = await lst.until(lambda f: "STOPPING" in f, "STOPPING=1")
        assert stopping["STOPPING"] == "1"
        assert proc.wait(timeout=TIMEOUT) == 0
        pings = [t for t, f in lst.got if f.get("WATCHDOG") == "1"]
        gaps = sorted(b - a for a, b in zip(pings, pings[1:]))
        print(f"\nwatchdog: {len(pings)} pings at WATCHDOG_USEC=200000 (expected every 0.1 s); "
              f"median gap {gaps[len(gaps) // 2]:.3f} s, max {gaps[-1]:.3f} s")
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        lst.close()


async def test_no_watchdog_pings_without_watchdog_usec(tmp_path, recording):
    cfg = live_scene(tmp_path, recording)
    lst = Listener(tmp_path, abstract=True)
    proc = spawn(BIN, cfg, lst, watchdog_usec=None)
    try:
        await lst.until(lambda f: "READY" in f, "READY=1")
        await asyncio.sleep(0.3)
        proc.send_signal(signal.SIGTERM)
        await lst.until(lambda f: "STOPPING" in f, "STOPPING=1")
        assert proc.wait(timeout=TIMEOUT) == 0
        assert not any("WATCHDOG" in f for _, f in lst.got)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        lst.close()


async def test_a_second_signal_forces_the_exit_while_the_first_is_draining(tmp_path):
    # A sink that takes 60 s per message and a drain timeout of 120 s: the first
    # SIGTERM starts a graceful stop that would take a minute; the second ends it.
    cfg = tmp_path / "slow.yaml"
    cfg.write_text(textwrap.dedent("""\
        nodes:
          source: {plugin: t_ramp, params: {blocks: 1000, pause: 0.01}}
          sink: {plugin: t_collect, inputs: {events: source.samples}, params: {delay: 60.0}}
        runtime: {watch: false, drain_timeout: 120.0}
        """))
    lst = Listener(tmp_path, abstract=True)
    proc = spawn(WITH_TEST_STAGES, cfg, lst, watchdog_usec=None)
    try:
        await lst.until(lambda f: "READY" in f, "READY=1")
        await asyncio.sleep(0.2)  # the sink is inside its first (minute-long) consume
        proc.send_signal(signal.SIGTERM)
        await lst.until(lambda f: "STOPPING" in f, "STOPPING=1")
        await asyncio.sleep(0.2)
        assert proc.poll() is None, "the graceful stop should still be draining"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=TIMEOUT) == 130
        assert "forcing exit" in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait()
        lst.close()
