"""Fault tests (issue 8): each bounded in time, loopback only, each printing its figure.

* a stage that raises every N blocks (and one that raises on every block);
* NaN, Inf and huge values in the input;
* the config made invalid while the daemon runs;
* the recorder's disk full (a tiny tmpfs when this process may mount one, else RLIMIT_FSIZE);
* 100 websocket clients of which 10 never read;
* SIGKILL, then restart: what was written up to the kill reads back.

Timing is measured and printed (``-s`` shows it), never asserted.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.asyncio.client import connect

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.csvio import read_csv
from bioai2d.dsp.bandpass import SANE_LIMIT
from bioai2d.messages import SampleBlock, Touch, encode_event
from bioai2d.runtime import Runtime
from bioai2d.sensor.demo_recording import generate
from bioai2d.stage import StageContext
from bioai2d_plugins.websocket import WebsocketSink
from scenes import write_replay_scene
from stages import Collect, SplitSource
from test_e2e import Daemon, recv_json, subscribe
from test_websocket_sink import raw_client_that_never_reads

TESTS = Path(__file__).resolve().parent
TIMEOUT = 20.0


def cfg(tmp_path: Path, text: str, name: str = "g.yaml"):
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return load_config(p)


@pytest.fixture(scope="module")
def rec_csv(tmp_path_factory):
    d = tmp_path_factory.mktemp("faultrec")
    rec = generate(duration=6.0, seed=21)
    csv, _ = rec.write(d / "rec.csv")
    return rec, csv


# ----------------------------------------------------- a stage that raises


async def test_a_stage_raising_every_n_blocks_is_restarted_with_backoff_and_the_rest_keeps_running(tmp_path):
    c = cfg(tmp_path, """
    nodes:
      source: {plugin: t_ramp, params: {blocks: 40}}
      every7: {plugin: t_affine, inputs: {samples: source.samples}, params: {fail_every: 7}}
      always: {plugin: t_affine, inputs: {samples: source.samples}, params: {fail_every: 1}}
      good: {plugin: t_affine, inputs: {samples: source.samples}}
      sink: {plugin: t_collect, inputs: {events: [every7.out, always.out, good.out]}}
    runtime: {backoff_initial: 0.002, backoff_max: 0.016}
    """)
    rt = Runtime(c)
    rt.build()
    t0 = time.monotonic()
    await asyncio.wait_for(rt.run(), 60)
    took = time.monotonic() - t0
    sink = Collect.instances["sink"]

    def reports(node, kind):
        return [s for s in sink.status if s.node == node and s.kind == kind]

    # every7: a fresh instance counts from 0, so it fails on the 7th block it sees, 6 good blocks apart;
    # a success in between resets the backoff, so every restart waits the initial delay.
    e7 = reports("every7", "error")
    assert len(e7) == 40 // 7 and len(reports("every7", "restart")) == len(e7)
    assert {s.detail["restart_in"] for s in e7} == {0.002}
    assert rt.nodes["every7"].stats.restarts == len(e7)
    # always: consecutive failures double the backoff up to backoff_max.
    ea = reports("always", "error")
    assert len(ea) == 40
    assert [s.detail["restart_in"] for s in ea[:6]] == [0.002, 0.004, 0.008, 0.016, 0.016, 0.016]
    # Each failure drops its one message; everything else was delivered, and the good branch is whole.
    assert len([m for t, m in sink.got if t == "out"]) == 40 + (40 - len(e7)) + 0  # good + every7 + always
    assert rt.nodes["good"].stats.calls == 40
    print(f"\nraise every 7 blocks: {len(e7)} errors -> {len(e7)} restarts, backoff always "
          f"{e7[0].detail['restart_in']} s; raise on every block: 40 errors, backoff "
          f"{[s.detail['restart_in'] for s in ea[:5]]}... capped at 0.016 s; run took {took:.2f} s; "
          f"good branch {rt.nodes['good'].stats.calls}/40 blocks")


# --------------------------------------------------- NaN, Inf, huge values


async def test_nan_inf_and_huge_input_values_are_repaired_and_never_reach_the_touch_events(tmp_path):
    rec = generate(duration=4.0, seed=13)
    clean = np.ascontiguousarray(rec.samples, dtype=np.float64)
    bad = clean.copy()
    rng = np.random.default_rng(7)
    flat = bad.reshape(-1)
    picks = rng.choice(flat.size, 3000, replace=False)
    kinds = np.array([np.nan, np.inf, -np.inf, 1e300, -1e30, 5e6])
    flat[picks] = kinds[rng.integers(0, len(kinds), picks.size)]
    bad[12000:12300, :] = np.nan  # a 30 ms dropout on every channel
    bad[25000:25050, 1] = np.inf  # one channel stuck at +Inf for 5 ms
    bad[30000:30010, 2] = 5e5  # huge but finite (below SANE_LIMIT): filtered like any value
    expected = int(np.sum(~(np.abs(bad) <= SANE_LIMIT)))

    async def run(key, data):
        SplitSource.arrays[key] = data
        c = cfg(tmp_path, f"""
        nodes:
          source: {{plugin: t_split, params: {{key: {key}, rate: {rec.rate}, splits: [97, 256, 1000, 1]}}}}
          filter: {{plugin: bandpass, inputs: {{samples: source.samples}}}}
          spikes: {{plugin: spike_detector, inputs: {{samples: filter.filtered}}}}
          locator: {{plugin: locator, inputs: {{spike: spikes.spike}}}}
          sink: {{plugin: t_collect, inputs: {{events: [locator.touch]}}}}
        """, name=f"{key}.yaml")
        rt = Runtime(c)
        rt.build()
        await asyncio.wait_for(rt.run(), 60)
        touches = [m for _, m in Collect.instances["sink"].got if isinstance(m, Touch)]
        return rt, touches

    _, clean_touches = await run("clean", clean)
    rt, touches = await run("corrupt", bad)
    assert rt.nodes["filter"].stage.metrics()["repaired"] == expected
    assert rt.nodes["filter"].stats.errors == 0 and rt.nodes["spikes"].stats.errors == 0
    assert touches, "no touch found at all in the corrupted stream"
    for t in touches:
        for name in ("x", "y", "force", "sigma", "snr"):
            v = getattr(t, name)
            assert math.isfinite(v), f"{name}={v} in a touch at t={t.t}"
        ev = json.loads(encode_event(t))  # valid JSON, no null where a number belongs
        assert all(ev[k] is not None for k in ("x", "y", "force", "sigma"))
    clean_t = {round(t.t, 3) for t in clean_touches}
    kept = sum(1 for t in touches if round(t.t, 3) in clean_t)
    print(f"\nNaN/Inf/huge input: {expected} values repaired (counted by the bandpass: "
          f"{int(rt.nodes['filter'].stage.metrics()['repaired'])}); touches: {len(clean_touches)} clean run, "
          f"{len(touches)} corrupted run, {kept} of them at the clean run's times; non-finite in touches: 0")


# ------------------------------------------------ config invalid while running


def live_scene(tmp_path, csv, *, order=4, extra_nodes="", watch=True, speed=1.0):
    return write_replay_scene(
        tmp_path / "live.yaml", csv, speed=speed, order=order, extra_nodes=extra_nodes,
        runtime=f"watch: {str(watch).lower()}, watch_interval: 0.1, backoff_initial: 0.05, backoff_max: 0.2")


async def test_config_made_invalid_while_running_keeps_the_old_graph(tmp_path, rec_csv):
    rec, csv = rec_csv
    cfg_path = live_scene(tmp_path, csv)
    good = cfg_path.read_text()
    d = Daemon(cfg_path)

    async def touches(ws, n=3):
        got = 0
        while got < n:
            msg = await recv_json(ws, timeout=TIMEOUT)
            got += msg.get("topic") == "touch"
        return got

    async def status(ws, kind):
        while True:
            msg = await recv_json(ws, timeout=TIMEOUT)
            if msg.get("topic") == "status" and msg.get("kind") == kind:
                return msg

    bad_edits = {
        "yaml syntax error": "nodes: [unclosed\n",
        "unknown plugin": good.replace("plugin: bandpass", "plugin: bandpas"),
        "bad param value": good.replace("order: 4", "order: 99"),
        "missing recording (fails at build)": good.replace(str(csv), str(csv.with_name("gone.csv"))),
        "dangling edge": good.replace("filter.filtered", "filter.filterd"),
        "empty file": "",
    }
    figures = {}
    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await recv_json(ws)
            await subscribe(ws, ["touch", "status"])
            await touches(ws)
            for what, text in bad_edits.items():
                cfg_path.write_text(text)
                failed = await status(ws, "reload_failed")
                figures[what] = failed.get("error", "").splitlines()[0][:90]
                await touches(ws)  # the old graph kept running, same connection
            cfg_path.unlink()  # the file gone: nothing to load, nothing changes
            await touches(ws)
            cfg_path.write_text(good.replace("order: 4", "order: 3"))
            done = await status(ws, "reload")
            assert done["changed"] == ["filter"]
            await touches(ws)
        d.signal(signal.SIGTERM)
        assert d.wait() == 0
    finally:
        d.kill()
    print("\nconfig made invalid while running (old graph kept, touches kept flowing after each):")
    for what, err in figures.items():
        print(f"  {what}: {err}")


# ------------------------------------------------------------ disk full


@pytest.fixture
def tiny_fs(tmp_path):
    """make(kib) -> (folder, how, preexec): a tiny tmpfs if this process may mount one, else RLIMIT_FSIZE."""
    mounted: list[Path] = []

    def make(kib: int):
        folder = tmp_path / "full"
        folder.mkdir()
        limit = kib * 1024
        # BIOAI2D_TEST_NO_MOUNT=1 forces the RLIMIT_FSIZE variant (what a non-root run gets).
        if os.geteuid() == 0 and sys.platform.startswith("linux") and not os.environ.get("BIOAI2D_TEST_NO_MOUNT"):
            r = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={limit},mode=0777", "tmpfs", str(folder)],
                               capture_output=True, text=True)
            if r.returncode == 0:
                mounted.append(folder)
                return folder, f"tmpfs of {kib} KiB (ENOSPC)", None

        def preexec():  # every file the daemon writes is capped (EFBIG; Python ignores SIGXFSZ)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
        return folder, f"RLIMIT_FSIZE of {kib} KiB per file (EFBIG)", preexec

    yield make
    for folder in mounted:
        subprocess.run(["umount", "-l", str(folder)], capture_output=True)


class LimitedDaemon(Daemon):
    def __init__(self, config: Path, preexec=None):
        self.config = config
        self.port_file = config.parent / "ws.port"
        self.proc = subprocess.Popen([sys.executable, "-m", "bioai2d.cli", "run", str(config)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                                     cwd=config.parent, preexec_fn=preexec)


async def _disk_full_run(tmp_path, csv, folder, preexec, sink_yaml, out_node):
    """Run the daemon with ``sink_yaml`` writing into the tiny folder; status goes to a log elsewhere."""
    status_log = tmp_path / "status.jsonl"
    extra = textwrap.dedent(sink_yaml) + textwrap.dedent(f"""\
        statuslog:
          plugin: jsonl
          inputs: {{events: [locator.touch]}}
          params: {{path: {status_log}, topics: [], status: true, flush_interval: 0.02}}
        """)
    cfg_path = live_scene(tmp_path, csv, watch=False, speed=8.0, extra_nodes=extra)
    d = LimitedDaemon(cfg_path, preexec)

    def faults() -> list[dict]:
        if not status_log.exists():
            return []
        lines = status_log.read_text().splitlines()
        return [e for e in map(json.loads, lines[:-1] if lines and not lines[-1] else lines)
                if e.get("node") == out_node and e.get("kind") in ("error", "restart", "write_error",
                                                                     "recording_stopped")]

    n_touch = 0
    try:
        async with connect(f"ws://127.0.0.1:{await d.port()}") as ws:
            await recv_json(ws)
            await subscribe(ws, ["touch"])
            deadline = time.monotonic() + TIMEOUT
            # Run until the sink has reported the full disk a couple of times, touches flowing meanwhile.
            while (len(faults()) < 2 or n_touch < 30) and time.monotonic() < deadline:
                msg = await recv_json(ws, timeout=TIMEOUT)
                n_touch += msg.get("topic") == "touch"
        d.signal(signal.SIGTERM)
        code = d.wait()
    finally:
        d.kill()
    got = faults()
    kinds = lambda k: [e for e in got if e["kind"] == k]  # noqa: E731
    return code, kinds("error"), kinds("restart"), kinds("write_error") + kinds("recording_stopped"), n_touch


async def test_disk_full_under_the_jsonl_sink(tmp_path, rec_csv, tiny_fs):
    rec, csv = rec_csv
    folder, how, preexec = tiny_fs(32)
    out = folder / "events.jsonl"
    code, errors, restarts, _, n_touch = await _disk_full_run(tmp_path, csv, folder, preexec, f"""\
          out:
            plugin: jsonl
            inputs: {{events: [locator.touch]}}
            params: {{path: {out}, flush_interval: 0.02}}
        """, "out")
    assert code == 0  # SIGTERM still exits 0: a full disk is a fault of one sink, not of the daemon
    assert errors and "writing" in errors[0]["error"], errors[:1]
    assert len(restarts) >= 1
    lines = out.read_bytes().split(b"\n")
    tail = lines.pop()  # b"" if the file ends on a newline
    parsed = [json.loads(line) for line in lines]  # every complete line is valid JSON
    ts = [e["t"] for e in parsed]
    assert ts == sorted(ts)
    # What was written before the disk filled is still there: the file starts at the stream's first touches
    # (a restarted sink must not truncate the file it was writing).
    assert parsed and parsed[0]["t"] <= rec.truth_t[3] + 0.01, f"first line at t={parsed[0]['t'] if parsed else None}"
    print(f"\ndisk full ({how}) under jsonl: {out.stat().st_size} bytes on disk, {len(parsed)} whole lines "
          f"(t {ts[0]:.3f}..{ts[-1]:.3f} s) + {len(tail)} bytes of a cut line; "
          f"{len(errors)} errors reported ({errors[0]['error'][:80]!r}), {len(restarts)} restarts "
          f"(backoff {[e['restart_in'] for e in errors[:4]]}); websocket got {n_touch}+ touches meanwhile; exit {code}")


def _recorder_available() -> bool:
    try:
        registry.load("recorder")
        from bioai2d.recording import open_recording  # noqa: F401
    except Exception:
        return False
    return True


needs_recorder = pytest.mark.skipif(not _recorder_available(), reason="the recorder sink is not installed yet")


@needs_recorder
async def test_disk_full_under_the_recorder(tmp_path, rec_csv, tiny_fs):
    from bioai2d.recording import open_recording

    rec, csv = rec_csv
    folder, how, preexec = tiny_fs(160)  # room for a few of the recorder's ~33 kB chunks
    path = folder / "session.mcap"
    code, errors, restarts, write_errors, n_touch = await _disk_full_run(tmp_path, csv, folder, preexec, f"""\
          recorder:
            plugin: recorder
            inputs: {{record: [source.samples, locator.touch]}}
            params: {{path: {path}}}
        """, "recorder")
    assert code == 0
    assert write_errors or errors, "the full disk was never reported"
    segments = sorted(folder.glob("session-*.mcap"), key=lambda f: int(f.stem.rsplit("-", 1)[1]))
    files = [path] + segments
    assert path.exists()
    got = []
    for f in files:
        if f.stat().st_size == 0:  # a segment the full disk did not let start
            got.append((f.name, 0, 0, "empty"))
            continue
        r = open_recording(f)
        got.append((f.name, f.stat().st_size, r.n, r.damage))
        if r.n:
            # What reads back is the recording's own samples, exactly (a prefix of a segment's stream).
            src = read_csv(csv).data  # what the replay played (the CSV's precision)
            first = r.first_index % len(src)
            seg = np.concatenate([src, src])[first:first + r.n]
            assert np.array_equal(r.samples, seg)
        r.close()
    assert got[0][2] > 0, "nothing of the first segment reads back"
    # The first file is cut back to its last whole chunk (no torn record), and a
    # disk that stays full is not answered by a string of empty segments.
    assert got[0][3] is None or "footer" in got[0][3].reason, got[0]
    assert all(n > 0 for _, _, n, _ in got), f"segments without data left behind: {got}"
    assert any(s.get("kind") == "recording_stopped" for s in write_errors + errors) or len(got) <= 3
    print(f"\ndisk full ({how}) under the recorder: {len(write_errors)} write_error reports, {len(errors)} errors, "
          f"{len(restarts)} restarts; files (name, bytes, samples that read back, damage): {got}; "
          f"websocket got {n_touch}+ touches meanwhile; exit {code}")


# --------------------------------------------- 100 clients, 10 never read


def _percentiles(lat: list[float]) -> tuple[float, float, float]:
    a = np.array(lat) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


async def _latency_phase(tmp_path, n_readers: int, n_stuck: int, n_events: int = 300, rate: float = 150.0):
    ctx = StageContext(node="ws", config_dir=tmp_path, topics=["samples"])
    sink = WebsocketSink(WebsocketSink.Params(port=0, max_clients=128, client_queue=128, max_lag=3600.0,
                                              close_timeout=1.0), ctx)
    sink.prepare()
    await sink.start()
    port = sink.address[1]
    stuck = [await raw_client_that_never_reads(port, ["samples"]) for _ in range(n_stuck)]
    child = await asyncio.create_subprocess_exec(
        sys.executable, str(TESTS / "fault_clients.py"), str(port), str(n_readers), "samples",
        stdout=asyncio.subprocess.PIPE)
    try:
        line = await asyncio.wait_for(child.stdout.readline(), TIMEOUT)
        assert line.strip() == b"ready", line
        offered: dict[int, float] = {}
        data = np.full((64, 4), 0.123456789)  # ~2.5 kB frames: a stuck client's buffers fill in ~100 events
        loop = asyncio.get_running_loop()
        t_next = loop.time()
        for i in range(n_events):
            msg = SampleBlock(index=i, rate=1000.0, data=data)
            offered[i] = time.monotonic()
            coro = sink.consume("events", "samples", msg)
            try:
                coro.send(None)
            except StopIteration:
                pass
            else:  # pragma: no cover
                raise AssertionError("consume() waited for a client")
            t_next += 1.0 / rate
            await asyncio.sleep(max(0.0, t_next - loop.time()))
        per_client = sink.stats()["per_client"]
        stuck_drops = sorted(c["dropped"] for c in per_client)[-n_stuck:] if n_stuck else []
        await asyncio.wait_for(sink.stop(), TIMEOUT)
        out, _ = await asyncio.wait_for(child.communicate(), TIMEOUT)
    finally:
        if child.returncode is None:
            child.kill()
            await child.wait()
        for s in stuck:
            s.close()
    results = json.loads(out.decode().strip().splitlines()[-1])
    lat = []
    for r in results:
        seqs = [round(t * 1000.0) for t, _ in r["events"]]
        assert seqs == list(range(n_events)), f"a reading client missed events: got {len(seqs)} of {n_events}"
        assert r["code"] == 1001
        lat += [recv - offered[round(t * 1000.0)] for t, recv in r["events"]]
    return _percentiles(lat), stuck_drops, len(results)


async def test_100_clients_of_which_10_never_read(tmp_path):
    (b50, b99, bmax), _, n0 = await _latency_phase(tmp_path, n_readers=90, n_stuck=0)
    (p50, p99, pmax), drops, n1 = await _latency_phase(tmp_path, n_readers=90, n_stuck=10)
    assert n0 == n1 == 90
    assert len(drops) == 10 and all(x > 0 for x in drops), f"the 10 stuck clients did not fall behind: {drops}"
    print(f"\n100 clients, 10 never read (300 events of 2.5 kB at 150/s): reading clients' latency "
          f"p50 {p50:.2f} ms, p99 {p99:.2f} ms, max {pmax:.2f} ms; baseline 90 readers alone: "
          f"p50 {b50:.2f} ms, p99 {b99:.2f} ms, max {bmax:.2f} ms; every reader got all 300 events; "
          f"stuck clients dropped {min(drops)}..{max(drops)} events each (bounded queue)")


# ------------------------------------------------ SIGKILL, then restart


async def test_sigkill_then_restart_what_was_written_reads_back(tmp_path, rec_csv):
    rec, csv = rec_csv
    out = tmp_path / "events.jsonl"
    mcap = tmp_path / "session.mcap"
    extra = textwrap.dedent(f"""\
        out:
          plugin: jsonl
          inputs: {{events: [locator.touch]}}
          params: {{path: {out}, flush_interval: 0.05, append: true}}
        """)
    if _recorder_available():
        extra += textwrap.dedent(f"""\
        recorder:
          plugin: recorder
          inputs: {{record: [source.samples, locator.touch]}}
          params: {{path: {mcap}}}
        """)
    cfg_path = live_scene(tmp_path, csv, watch=False, speed=2.0, extra_nodes=extra)
    d = Daemon(cfg_path)
    try:
        await d.port()
        deadline = time.monotonic() + TIMEOUT
        while (not out.exists() or out.read_text().count("\n") < 20) and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        d.proc.send_signal(signal.SIGKILL)
        assert d.wait() == -signal.SIGKILL
    finally:
        d.kill()
    first = out.read_bytes()
    lines = first.split(b"\n")
    cut = lines.pop()
    parsed = [json.loads(x) for x in lines]
    assert len(parsed) >= 20 and all(e["topic"] == "touch" for e in parsed)
    rec_fig = ""
    if _recorder_available():
        from bioai2d.recording import open_recording

        r = open_recording(mcap)
        n_before = r.n
        assert n_before > 0 and np.array_equal(r.samples, read_csv(csv).data[:n_before])  # exactly, a prefix
        rec_fig = f"; recorder: {mcap.stat().st_size} bytes, {n_before} samples ({n_before / rec.rate:.2f} s) read back"
        r.close()

    # Restart on the same config: the daemon starts, appends, and the old content is untouched.
    (tmp_path / "ws.port").unlink(missing_ok=True)
    d = Daemon(cfg_path)
    try:
        await d.port()
        deadline = time.monotonic() + TIMEOUT
        while out.stat().st_size <= len(first) + 200 and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        d.signal(signal.SIGTERM)
        assert d.wait() == 0
    finally:
        d.kill()
    after = out.read_bytes()
    assert after.startswith(first)
    whole = after[: len(first) - len(cut)]
    assert [json.loads(x) for x in whole.split(b"\n")[:-1]] == parsed
    if _recorder_available():
        from bioai2d.recording import open_recording

        r = open_recording(mcap)
        assert r.n == n_before  # the killed run's file is kept as it was...
        r.close()
        segs = sorted(tmp_path.glob("session-*.mcap"))
        assert segs, "the restarted recorder wrote no new segment"  # ...and the new run numbered past it
        r2 = open_recording(segs[0])
        assert r2.n > 0 and r2.damage is None
        r2.close()
        rec_fig += f"; after restart a new segment {segs[0].name} ({r2.n} samples), the old one unchanged"
    print(f"\nSIGKILL then restart: jsonl {len(first)} bytes at the kill, {len(parsed)} whole lines read back, "
          f"{len(cut)} bytes of a cut line; after the restart the file grew to {len(after)} bytes with the "
          f"killed run's bytes unchanged{rec_fig}")
