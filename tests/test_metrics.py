"""Observability: histograms, the ``stats`` status event, and the Prometheus endpoint scraped over loopback."""

from __future__ import annotations

import asyncio
import json
import math
import re
import socket
import subprocess
import sys
import textwrap
import time

import pytest
from websockets.asyncio.client import connect

from bioai2d import metrics
from bioai2d.config import load_config
from bioai2d.runtime import Runtime
from stages import Collect

TIMEOUT = 15.0

# ------------------------------------------------------------- histograms


def test_histogram_quantiles_fall_in_the_right_bucket():
    h = metrics.Histogram()
    for _ in range(90):
        h.observe(0.0003)  # in (2.5e-4, 5e-4]
    for _ in range(10):
        h.observe(0.2)  # in (0.1, 0.25]
    snap = h.snapshot()
    assert snap.count == 100 and snap.sum == pytest.approx(90 * 0.0003 + 10 * 0.2)
    assert 2.5e-4 < snap.quantile(0.5) <= 5e-4
    assert 0.1 < snap.quantile(0.99) <= 0.25
    assert h.take_max() == 0.2 and h.take_max() == 0.0  # the window max resets when taken
    h.observe(0.0003)
    delta = h.snapshot().minus(snap)
    assert delta.count == 1 and 2.5e-4 < delta.quantile(0.99) <= 5e-4
    assert metrics.Histogram().snapshot().quantile(0.5) is None
    h.observe(1e9)  # beyond the last bucket: counted in +Inf
    assert h.snapshot().counts[-1] == 1


# ---------------------------------------------------------- the runtime


GRAPH = """
nodes:
  source: {plugin: t_ramp, params: {blocks: 40}}
  bad: {plugin: t_affine, inputs: {samples: source.samples}, params: {fail_every: 10}}
  good: {plugin: t_affine, inputs: {samples: source.samples}}
  sink: {plugin: t_collect, inputs: {events: [bad.out, good.out]}}
runtime: {backoff_initial: 0.001, backoff_max: 0.002}
"""


async def ran_graph(tmp_path) -> Runtime:
    p = tmp_path / "g.yaml"
    p.write_text(textwrap.dedent(GRAPH))
    rt = Runtime(load_config(p))
    rt.build()
    await rt.run()
    return rt


async def test_stats_event_reports_every_stage_from_the_runtime_counters(tmp_path):
    rt = await ran_graph(tmp_path)
    pub = metrics.StatsPublisher(rt)
    pub._prev = None
    detail = pub.publish()
    stats = [s for s in Collect.instances["sink"].status if s.kind == "stats"]
    assert len(stats) == 1 and stats[0].detail == detail
    st = detail["stages"]
    assert set(st) == {"source", "bad", "good", "sink"}
    assert st["good"]["calls"] == rt.nodes["good"].stats.calls == 40
    assert st["source"]["emitted"] == 40
    assert st["bad"]["errors"] == rt.nodes["bad"].stats.errors > 0
    assert st["bad"]["restarts"] == rt.nodes["bad"].stats.restarts == st["bad"]["errors"]
    assert st["sink"]["calls"] == len(Collect.instances["sink"].got)
    lat = st["good"]["latency_ms"]
    assert lat["n"] == 40 and 0 < lat["p50"] <= lat["p99"] and lat["max"] > 0
    assert st["good"]["wait_ms"]["n"] == 40
    assert st["good"]["queued"] == 0 and st["good"]["capacity"] == 64 and st["good"]["drops"] == 0
    json.dumps(detail, allow_nan=False)  # JSON-ready for the websocket and JSON lines


async def test_stats_over_an_interval_are_deltas(tmp_path):
    rt = await ran_graph(tmp_path)
    pub = metrics.StatsPublisher(rt)
    pub._prev = metrics.collect(rt, take_max=True)
    time.sleep(0.01)
    detail = pub.publish()  # nothing ran since the baseline
    assert detail["interval"] > 0
    assert detail["stages"]["good"]["rate"] == 0 and detail["stages"]["good"]["latency_ms"]["n"] == 0
    assert detail["stages"]["good"]["calls"] == 40  # totals stay totals


# --------------------------------------------------------- prometheus


LINE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(\{([a-zA-Z_][a-zA-Z0-9_]*="(?:[^"\\]|\\.)*",?)*\})? (\S+)$')


def parse_prometheus(text: str) -> dict[str, list[tuple[dict[str, str], float]]]:
    """A strict little parser of the text format: every line must be a comment or a sample."""
    assert text.endswith("\n")
    samples: dict[str, list[tuple[dict[str, str], float]]] = {}
    typed: dict[str, str] = {}
    for line in text.splitlines():
        if line.startswith("# HELP "):
            continue
        if line.startswith("# TYPE "):
            _, _, name, typ = line.split(" ", 3)
            assert typ in ("counter", "gauge", "histogram"), line
            typed[name] = typ
            continue
        m = LINE.match(line)
        assert m, f"not a sample line: {line!r}"
        name = m.group(1)
        labels = dict(re.findall(r'([a-zA-Z_][a-zA-Z0-9_]*)="((?:[^"\\]|\\.)*)"', m.group(2) or ""))
        value = float(m.group(4).replace("+Inf", "inf"))
        base = re.sub(r"_(bucket|sum|count)$", "", name)
        assert name in typed or base in typed, f"{name} has no # TYPE"
        samples.setdefault(name, []).append((labels, value))
    return samples


def value(samples, metric, **labels) -> float:
    rows = [v for lab, v in samples[metric] if all(lab.get(k) == x for k, x in labels.items())]
    assert len(rows) == 1, (metric, labels, rows)
    return rows[0]


async def http_get(port: int, target: str = "/metrics", method: str = "GET", raw: bytes | None = None):
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(raw if raw is not None else f"{method} {target} HTTP/1.1\r\nHost: x\r\n\r\n".encode())
    await writer.drain()
    data = await asyncio.wait_for(reader.read(), TIMEOUT)
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    status = int(head.split(b" ", 2)[1]) if head else 0
    headers = dict(h.split(": ", 1) for h in head.decode("latin-1").split("\r\n")[1:] if ": " in h)
    return status, headers, body.decode()


async def test_prometheus_endpoint_scraped_over_loopback(tmp_path):
    rt = await ran_graph(tmp_path)
    server = metrics.MetricsServer(rt, "127.0.0.1", 0)
    await server.start()
    try:
        status, headers, body = await http_get(server.port)
        assert status == 200 and headers["Content-Type"].startswith("text/plain; version=0.0.4")
        s = parse_prometheus(body)
        assert value(s, "bioai2d_up") == 1
        for name in ("good", "bad", "sink"):
            n = rt.nodes[name]
            assert value(s, "bioai2d_stage_messages_total", stage=name) == n.stats.calls
            assert value(s, "bioai2d_stage_errors_total", stage=name) == n.stats.errors
            assert value(s, "bioai2d_stage_restarts_total", stage=name) == n.stats.restarts
            assert value(s, "bioai2d_stage_queue_depth", stage=name) == len(n.inbox)
            assert value(s, "bioai2d_stage_latency_seconds_count", stage=name) == n.latency.count
            buckets = [(lab["le"], v) for lab, v in s["bioai2d_stage_latency_seconds_bucket"] if lab["stage"] == name]
            counts = [v for _, v in buckets]
            assert counts == sorted(counts) and buckets[-1][0] == "+Inf" and counts[-1] == n.latency.count
        assert value(s, "bioai2d_stage_emitted_total", stage="source") == 40

        assert (await http_get(server.port, "/nope"))[0] == 404
        assert (await http_get(server.port, method="POST"))[0] == 405
        assert (await http_get(server.port, raw=b"\x00\x01garbage\r\n\r\n"))[0] == 400
        status, _, body = await http_get(server.port, method="HEAD")
        assert status == 200 and body == ""
        assert server.scrapes == 2
    finally:
        await server.stop()


def test_prometheus_labels_are_escaped():
    sample = metrics.Sample(0.0, 0.0, 1.5, {
        'we"ird\\': metrics.StageSample(
            name='we"ird\\', kind="sink", plugin="x\ny", active=True, calls=1, emitted=0, skipped=0, errors=0,
            restarts=0, busy_s=0.5, queued=0, capacity=4, drops=0, latency=metrics.Histogram().snapshot(),
            wait=metrics.Histogram().snapshot(), latency_max=0, wait_max=0, extra={"clients": 3})})
    text = metrics.render_prometheus(sample)
    assert 'stage="we\\"ird\\\\"' in text and 'plugin="x\\ny"' in text
    s = parse_prometheus(text)
    assert value(s, "bioai2d_stage_value", name="clients") == 3
    assert not math.isnan(value(s, "bioai2d_stream_seconds"))


async def test_metrics_port_in_use_is_a_user_error(tmp_path):
    rt = await ran_graph(tmp_path)
    blocker = socket.socket()
    blocker.bind(("127.0.0.1", 0))
    blocker.listen()
    from bioai2d.errors import UserError

    with pytest.raises(UserError, match="runtime.metrics: cannot listen"):
        await metrics.MetricsServer(rt, "127.0.0.1", blocker.getsockname()[1]).start()
    blocker.close()


# --------------------------------------------------------- the daemon


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_daemon_publishes_stats_on_status_and_serves_metrics(tmp_path):
    from bioai2d.sensor.demo_recording import generate

    csv, _ = generate(duration=3.0, seed=2).write(tmp_path / "rec.csv")
    mport = free_port()
    cfg = tmp_path / "scene.yaml"
    cfg.write_text(textwrap.dedent(f"""\
        nodes:
          source: {{plugin: replay, params: {{path: {csv}, speed: 1.0, loop: true, block: 0.01}}}}
          filter: {{plugin: bandpass, inputs: {{samples: source.samples}}}}
          spikes: {{plugin: spike_detector, inputs: {{samples: filter.filtered}}}}
          locator: {{plugin: locator, inputs: {{spike: spikes.spike}}}}
          ws: {{plugin: websocket, inputs: {{events: [locator.touch]}}, params: {{port: 0, port_file: ws.port}}}}
        runtime: {{watch: false, stats_interval: 0.3, metrics: {{port: {mport}}}}}
        """))
    proc = subprocess.Popen([sys.executable, "-m", "bioai2d.cli", "run", str(cfg)], cwd=tmp_path,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        port_file = tmp_path / "ws.port"
        deadline = time.monotonic() + TIMEOUT
        while not (port_file.exists() and port_file.read_text().strip()):
            assert proc.poll() is None and time.monotonic() < deadline, "daemon did not start"
            await asyncio.sleep(0.05)
        async with connect(f"ws://127.0.0.1:{int(port_file.read_text())}") as ws:
            await ws.recv()
            await ws.send(json.dumps({"op": "subscribe", "topics": ["status", "touch"]}))
            stats = []
            while len(stats) < 2:
                msg = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))
                if msg.get("kind") == "stats":
                    stats.append(msg)
        last = stats[-1]["stages"]
        assert set(last) == {"source", "filter", "spikes", "locator", "ws"}
        assert last["filter"]["active"] and last["filter"]["rate"] > 0  # a touch subscriber wakes the DSP chain
        assert last["filter"]["metrics"]["repaired"] == 0
        assert last["ws"]["metrics"]["clients"] == 1
        print(f"\nstats event (filter): {last['filter']}")
        status, _, body = await http_get(mport)
        assert status == 200
        s = parse_prometheus(body)
        assert value(s, "bioai2d_stage_messages_total", stage="filter") > 0
        assert value(s, "bioai2d_event_loop_lag_seconds_count") > 0
        assert value(s, "bioai2d_reloads_total") == 0
    finally:
        proc.terminate()
        assert proc.wait(TIMEOUT) == 0
