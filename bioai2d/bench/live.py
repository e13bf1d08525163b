"""``bioai2d bench latency`` and ``bioai2d bench cpu``: the scenes live, with a real websocket client.

``latency``: the scene's graph in this process, fed by a source that paces a
touched recording at real time in blocks of 1 ms or 10 ms and notes the
monotonic time each block becomes available (its last sample "arrives");
a websocket client in another process (``websockets``, subscribed to
``touch``) notes when each touch event arrives. The spike detector can only
close a pulse ``refractory`` (5 ms) after its last above-threshold sample, so
the block whose processing emits each event is found by running the same
stages over the same blocks beforehand; the latency is the client's
arrival time minus that block's arrival time (the pipeline: detector,
locator, runtime hops, websocket, loopback). Also given: the latency from the
block holding the pulse's peak (what a user feels, including the detector's
hold).

``cpu``: ``bioai2d run`` itself (the daemon's code path, ``bioai2d.cli``) in a
subprocess on the scene with its replay source pointed at an idle or touched
recording (looping), a websocket client subscribed; CPU time from
/proc/PID/stat over ``seconds`` after a warm-up, so CPU per second of
signal, and the peak RSS (VmHWM). Also the robot_dog scene with the client
subscribed to ``touch`` only, demand pruning on and off (on, the classifier
idles), activity gating on and off, and both scenes idle with the runtime's
fusion off (``runtime: {fuse: false}``: every stage behind its own queue).
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import Bioai2dError
from .common import load_average, quiet_logs, recordings, scene_path, table

#: The websocket client, run in its own process: prints "ready" once
#: subscribed, then notes one "MONOTONIC_TIME JSON" line per event. One thread
#: on a blocking socket (websockets' sans-I/O protocol), so that the time noted
#: is when the frame reached the client: the library's sync client reads in a
#: background thread and hands each message over to the caller's thread, two
#: thread wake-ups (and GIL handovers) per frame, which on the loaded 2-core
#: development machine added ~0.3 ms at p50 to what was measured (websocket
#: send -> client: 0.5-0.7 ms with it, 0.3-0.4 ms with this one).
CLIENT = r"""
import json, os, socket, sys, time
from websockets.client import ClientProtocol
from websockets.frames import Opcode
from websockets.http11 import Response
from websockets.uri import parse_uri
url, topics, out, stop = sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], sys.argv[4]
def session(sock):
    proto = ClientProtocol(parse_uri(url), max_size=None)
    proto.send_request(proto.connect())
    def flush():
        data = b"".join(proto.data_to_send())
        if data:
            sock.sendall(data)
    flush()
    state = {"ready": False}
    lines = []  # kept in memory: writing to a pipe nobody reads could stall the client
    sock.settimeout(0.2)
    while True:
        try:
            data = sock.recv(1 << 16)
        except socket.timeout:
            if os.path.exists(stop):
                break
            continue
        t = time.monotonic()
        if not data:
            break
        proto.receive_data(data)
        for ev in proto.events_received():
            if isinstance(ev, Response):
                if ev.status_code != 101:
                    raise OSError("handshake refused")
                continue
            if ev.opcode != Opcode.TEXT:
                continue  # pings are answered by the protocol (flush below)
            text = ev.data.decode()
            if not state["ready"]:
                msg = json.loads(text)
                if msg.get("op") == "hello":
                    proto.send_text(json.dumps({"op": "subscribe", "topics": topics}).encode())
                elif msg.get("op") == "subscribed":
                    state["ready"] = True
                    print("ready", flush=True)
                continue
            lines.append(f"{t!r} {text}")
        flush()
        if state["ready"] and os.path.exists(stop):
            break
    with open(out, "w") as f:
        f.write("\n".join(lines))
u = parse_uri(url)
for attempt in range(400):
    try:
        with socket.create_connection((u.host, u.port), timeout=5) as sock:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            session(sock)
        break
    except OSError:
        time.sleep(0.05)
"""


class Client:
    """The websocket client process (see CLIENT)."""

    def __init__(self, port: int, topics, tmp: str | Path):
        tmp = Path(tmp)
        self.out, self.stopfile = tmp / f"client{port}.txt", tmp / f"client{port}.stop"
        self.p = subprocess.Popen([sys.executable, "-c", CLIENT, f"ws://127.0.0.1:{port}/", json.dumps(topics),
                                   str(self.out), str(self.stopfile)], stdout=subprocess.PIPE, text=True)
        self.pid = self.p.pid

    def wait_ready(self, timeout: float = 60.0) -> None:
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            line = self.p.stdout.readline()
            if line.strip() == "ready":
                return
            if not line and self.p.poll() is not None:
                raise RuntimeError("websocket client exited before subscribing")
        raise RuntimeError("websocket client did not subscribe in time")

    def stop(self) -> str:
        self.stopfile.touch()
        try:
            self.p.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
        return self.out.read_text() if self.out.exists() else ""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(p: subprocess.Popen) -> None:
    p.send_signal(signal.SIGTERM)
    try:
        p.wait(timeout=15)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()


# ------------------------------------------------------------------ latency

FEEDS: dict[str, dict[str, Any]] = {}


def _register_paced() -> None:
    from .. import registry
    from ..messages import SampleBlock
    from ..stage import Source, StageParams

    class PacedSource(Source):
        """Blocks of a recording at real time; notes when each becomes available."""

        outputs = {"samples": SampleBlock}

        class Params(StageParams):
            key: str
            block: int

        async def run(self, emit):
            feed = FEEDS[self.params.key]
            x, rate, n = feed["samples"], feed["rate"], self.params.block
            while not feed["go"]:
                await asyncio.sleep(0.005)
            t0 = time.monotonic()
            times = feed["times"]
            for k in range(x.shape[0] // n):
                due = t0 + (k + 1) * n / rate
                while (wait := due - time.monotonic()) > 0:
                    await asyncio.sleep(wait)
                times.append(time.monotonic())
                await emit("samples", SampleBlock(k * n, rate, data=x[k * n:(k + 1) * n]))

    registry.register("_bench_paced", PacedSource)


def _with_source(cfg, key: str, n: int, gate: bool = True, fuse: bool = True):
    from .. import registry
    from ..config import NodeSpec
    from ..stage import Source

    cls = registry.load("_bench_paced")
    src = next(s for s in cfg.nodes.values() if issubclass(s.cls, Source))
    nodes = dict(cfg.nodes)
    nodes[src.name] = NodeSpec(src.name, "_bench_paced", cls, cls.Params(key=key, block=n), src.line)
    runtime = cfg.runtime.model_copy(update={"watch": False, "stats_interval": 0.0, "gate": gate, "fuse": fuse})
    return dataclasses.replace(cfg, nodes=nodes, runtime=runtime)


def _emitting_blocks(cfg, x: np.ndarray, rate: float, n: int) -> dict[int, int]:
    """Spike index -> the block whose processing emits it, from the scene's own
    filter and detector stages run over the same blocks."""
    from ..messages import SampleBlock
    from ..runtime import Runtime

    rt = Runtime(cfg)
    rt.build()
    filt, det = rt.nodes["filter"].stage, rt.nodes["spikes"].stage
    out: dict[int, int] = {}
    for k in range(x.shape[0] // n):
        for _, f in filt.process("samples", SampleBlock(k * n, rate, data=x[k * n:(k + 1) * n])):
            for _, s in det.process("samples", f):
                out[s.index] = k
    return out


async def _live(cfg, key: str, port: int, seconds: float, tmp: str) -> str:
    from ..runtime import Runtime

    rt = Runtime(cfg)
    rt.build()
    # when each touch reaches the websocket sink (in this process): splits the
    # latency into the graph's part and the websocket's + the client's part
    sink = rt.nodes["ws"].stage
    consume, at_sink = sink.consume, FEEDS[key]["at_sink"]

    def timed(port_, topic, msg, _consume=consume):
        if topic == "touch":
            at_sink[msg.index] = time.monotonic()
        return _consume(port_, topic, msg)

    sink.consume = timed
    await rt.start()
    client = Client(port, ["touch"], tmp)
    try:
        await asyncio.to_thread(client.wait_ready)
        FEEDS[key]["go"] = True
        await asyncio.wait_for(rt.wait(), timeout=seconds + 30)
        await asyncio.sleep(0.5)  # the last events reach the client
    finally:
        text = await asyncio.to_thread(client.stop)
        await rt.stop()
    return text


def bench_latency(scene: str = "touchpad", blocks_ms=(1.0, 10.0), seconds: float = 60.0, seed: int = 1,
                  png: str | Path | None = "bench_latency.png", gate: bool = True,
                  fuse: bool = True) -> dict[str, Any]:
    """``fuse=False`` turns the runtime's fusion off (``runtime: {fuse: false}``), to measure what it saves."""
    with quiet_logs():
        return _bench_latency(scene, blocks_ms, seconds, seed, png, gate, fuse)


def _bench_latency(scene, blocks_ms, seconds, seed, png, gate, fuse=True) -> dict[str, Any]:
    from ..config import load_config

    _register_paced()
    rec = recordings(seconds, seed)["touched"]
    rate = rec.rate
    res: dict[str, Any] = {"load_before": load_average()}
    rows = []
    for bms in blocks_ms:
        n = max(1, int(round(bms * 1e-3 * rate)))
        port = free_port()
        key = f"lat{n}"
        FEEDS[key] = {"samples": rec.samples, "rate": rate, "times": [], "go": False, "at_sink": {}}
        cfg = _with_source(load_config(scene_path(scene), [f"ws.port={port}"]), key, n, gate, fuse)
        emit_block = _emitting_blocks(cfg, rec.samples, rate, n)
        with tempfile.TemporaryDirectory() as tmp:
            text = asyncio.run(_live(cfg, key, port, seconds, tmp))
        times = FEEDS[key]["times"]
        lat, lat_peak, lat_sink = [], [], []
        at_sink = FEEDS[key]["at_sink"]
        for line in text.splitlines():
            t_s, _, js = line.partition(" ")
            try:
                ev = json.loads(js)
                t_recv = float(t_s)
            except ValueError:
                continue
            if ev.get("topic") != "touch":
                continue
            idx = int(round(ev["t"] * rate))
            k = emit_block.get(idx)
            if k is None or k >= len(times):
                continue
            lat.append(t_recv - times[k])
            if idx in at_sink:
                lat_sink.append(at_sink[idx] - times[k])
            lat_peak.append(t_recv - times[min(idx // n, len(times) - 1)])
        a, b, c = np.array(lat) * 1e3, np.array(lat_peak) * 1e3, np.array(lat_sink) * 1e3
        r = {"block_ms": n / rate * 1e3, "events": a.size, "expected": len(emit_block),
             "p50_ms": float(np.median(a)) if a.size else math.nan,
             "p99_ms": float(np.percentile(a, 99)) if a.size else math.nan,
             "max_ms": float(a.max()) if a.size else math.nan,
             "sink_p50_ms": float(np.median(c)) if c.size else math.nan,
             "sink_p99_ms": float(np.percentile(c, 99)) if c.size else math.nan,
             "peak_p50_ms": float(np.median(b)) if b.size else math.nan,
             "peak_p99_ms": float(np.percentile(b, 99)) if b.size else math.nan}
        res[bms] = r
        rows.append([f"{r['block_ms']:g}", r["events"], r["expected"], r["p50_ms"], r["p99_ms"], r["max_ms"],
                     r["sink_p50_ms"], r["sink_p99_ms"], r["peak_p50_ms"], r["peak_p99_ms"],
                     "met" if r["p99_ms"] <= 2.0 else "MISSED"])
        FEEDS.pop(key, None)
    res["load_after"] = load_average()
    print(table(f"bench latency: {scene}{'' if gate else ' (activity gating off)'}{'' if fuse else ' (fusion off)'}, block available at the source -> touch event at a websocket client "
                f"(another process), {seconds:g} s touched (load average {res['load_before']} -> {res['load_after']})",
                ["block ms", "events", "expected", "p50 ms", "p99 ms", "max ms", "to sink p50", "to sink p99",
                 "from peak p50", "from peak p99", "p99 <= 2 ms"], rows))
    print("(to sink: the same start, until the websocket sink's consume() is called, in this process)")
    if png:
        from .common import bar_png

        labels = [f"{r[0]} ms block {q}" for r in rows for q in ("p50", "p99")]
        vals = [v for r in rows for v in (r[3], r[4])]
        bar_png(png, f"{scene}: block arrival -> websocket client (ms), red = 2 ms", labels, vals, " ms",
                target=2.0)
        print(f"wrote {png}")
    return res


# --------------------------------------------------------------------- cpu


def _proc_cpu(pid: int) -> float:
    f = open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()
    return (int(f[11]) + int(f[12])) / os.sysconf("SC_CLK_TCK")


def _proc_hwm(pid: int) -> float:
    for line in open(f"/proc/{pid}/status"):
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024.0
    return math.nan


def serve_worker(argv: list[str]) -> int:
    """``python -m bioai2d.bench.live CONFIG REC PORT BLOCK PRUNE GATE [FUSE]``: ``bioai2d run`` on CONFIG
    with its source replaced by a real-time replay of REC (looping, in BLOCK-second blocks), the
    websocket on PORT, runtime prune/gate/fuse as given (1 or 0)."""
    from ..cli import _serve
    from ..config import load_config
    from ..runtime.process import with_replay

    config, rec, port, block, prune, gate, *rest = argv
    fuse = rest[0] if rest else "1"
    overrides = [f"ws.port={port}"]
    cfg = with_replay(load_config(config, overrides), rec, speed=1.0, block=float(block), loop=True)
    cfg = dataclasses.replace(cfg, runtime=cfg.runtime.model_copy(
        update={"prune": prune == "1", "gate": gate == "1", "fuse": fuse == "1", "watch": False}))
    return asyncio.run(_serve(cfg, overrides))


def floor_worker(block: float, work: str) -> int:
    """``python -m bioai2d.bench.live --floor BLOCK WORK``: the machine's own price of a wake-up.

    An event loop woken once per ``block`` seconds the way the replay source
    paces itself (``asyncio.sleep`` to each block's due time), doing nothing
    (``none``) or filtering one 4 x 10 kHz block with the scenes' bandpass
    (``bandpass``, the stage's kernel). What the daemon costs beyond these is
    the pipeline's own work; what these cost is the machine's (on the shared
    development VM, the first numpy call after a 10 ms sleep takes 10-30x its
    warm time: docs/bench.md)."""
    from ..dsp.bandpass import BandpassFilter

    rate = 10000.0
    x = np.random.default_rng(0).normal(0.0, 1e-3, size=(max(1, int(round(block * rate))), 4))
    filt = BandpassFilter(rate, 50.0, 600.0, 4) if work == "bandpass" else None

    async def run() -> None:
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            due += block
            while (wait := due - loop.time()) > 0:
                await asyncio.sleep(wait)
            if filt is not None:
                filt.process(x)

    asyncio.run(run())
    return 0


def _measure_pid(pid: int, ready, seconds: float, warmup: float) -> tuple[float, float]:
    """CPU % of one core of process ``pid`` over ``seconds`` after ``warmup``, and its peak RSS (MB)."""
    ready()
    time.sleep(warmup)
    c0, t0 = _proc_cpu(pid), time.monotonic()
    time.sleep(seconds)
    c1, t1 = _proc_cpu(pid), time.monotonic()
    # (a process that died meanwhile is a zombie whose /proc still reads: its
    # CPU would be a figure of nothing)
    if _proc_state(pid) in ("Z", "X"):
        raise Bioai2dError(f"bench cpu: the measured process {pid} exited during the measurement")
    return (c1 - c0) / (t1 - t0) * 100.0, _proc_hwm(pid)


def _proc_state(pid: int) -> str:
    return open(f"/proc/{pid}/stat").read().rsplit(")", 1)[1].split()[0]


def measure_floor(block: float, work: str, seconds: float, warmup: float = 3.0) -> dict[str, float]:
    worker = subprocess.Popen([sys.executable, "-m", "bioai2d.bench.live", "--floor", str(block), work])
    try:
        cpu, hwm = _measure_pid(worker.pid, lambda: None, seconds, warmup)
    finally:
        _stop(worker)
    return {"cpu_pct": cpu, "rss_mb": hwm}


def measure_cpu(config: Path, rec: Path, topics, seconds: float, warmup: float = 3.0, block: float = 0.01,
                prune: bool = True, gate: bool = True, fuse: bool = True) -> dict[str, float]:
    port = free_port()
    daemon = subprocess.Popen([sys.executable, "-m", "bioai2d.bench.live", str(config), str(rec), str(port),
                               str(block), "1" if prune else "0", "1" if gate else "0", "1" if fuse else "0"],
                              stderr=subprocess.DEVNULL)
    client = Client(port, topics, rec.parent)
    try:
        cpu, hwm = _measure_pid(daemon.pid, client.wait_ready, seconds, warmup)
        client_cpu = _proc_cpu(client.pid)
    finally:
        client.stop()
        _stop(daemon)
    return {"cpu_pct": cpu, "rss_mb": hwm, "client_cpu_s": client_cpu}


def bench_cpu(seconds: float = 10.0, warmup: float = 3.0, seed: int = 0,
              png: str | Path | None = "bench_cpu.png") -> dict[str, Any]:
    from ..recording import write_recording

    res: dict[str, Any] = {"load_before": load_average()}
    rows = []
    topics = {"touchpad": ["touch", "swipe", "track"], "robot_dog": ["touch", "mood", "action"]}
    with tempfile.TemporaryDirectory() as tmp:
        recs = recordings(max(20.0, seconds + warmup + 2), seed)
        paths = {}
        for name, r in recs.items():
            paths[name] = Path(tmp) / f"{name}.mcap"
            write_recording(paths[name], r.samples, r.rate)
        runs = [(s, load, topics[s], True, True, True) for s in ("touchpad", "robot_dog") for load in ("idle", "touched")]
        runs += [("touchpad", "idle", topics["touchpad"], True, False, True),
                 ("touchpad", "idle", topics["touchpad"], True, True, False),
                 ("robot_dog", "idle", topics["robot_dog"], True, True, False),
                 ("robot_dog", "touched", ["touch"], True, True, True),
                 ("robot_dog", "touched", ["touch"], False, True, True)]
        for scene, load, tops, prune, gate, fuse in runs:
            r = measure_cpu(scene_path(scene), paths[load], tops, seconds, warmup, prune=prune, gate=gate, fuse=fuse)
            if fuse:
                res[(scene, load, ",".join(tops), prune, gate)] = r
            else:  # (not a 5-tuple key: bench all reads those as the default runs)
                res[f"{scene} {load} {','.join(tops)} fusion off"] = r
            rows.append([scene, load, ",".join(tops), 10, "on" if prune else "off", "on" if gate else "off",
                         "on" if fuse else "off", r["cpu_pct"], r["rss_mb"]])
        # The cost is per wake-up, not per sample: the idle daemon at longer
        # blocks, and the machine's own price of a wake-up at each block length
        # (an event loop that only sleeps, or filters one block per wake)
        floors = []
        for ms in FLOOR_BLOCKS_MS:
            if ms != 10:
                r = measure_cpu(scene_path("touchpad"), paths["idle"], topics["touchpad"], seconds, warmup,
                                block=ms / 1e3)
                res[f"touchpad idle {ms} ms blocks"] = r
                rows.append(["touchpad", "idle", ",".join(topics["touchpad"]), ms, "on", "on", "on",
                             r["cpu_pct"], r["rss_mb"]])
            for work in ("none", "bandpass"):
                f = measure_floor(ms / 1e3, work, seconds, warmup)
                res[f"floor {ms} ms {work}"] = f  # (a string key: bench all reads tuple keys as daemon runs)
                floors.append([f"event loop, wakes every {ms} ms", "nothing" if work == "none" else
                               "one bandpass block", f["cpu_pct"]])
    res["load_after"] = load_average()
    print(table(f"bench cpu: `bioai2d run` live at 10 kHz (replay blocks of the given ms), a websocket client "
                f"subscribed; CPU % of one core over {seconds:g} s after {warmup:g} s warm-up, peak RSS "
                f"(load average {res['load_before']} -> {res['load_after']})",
                ["scene", "load", "client topics", "block ms", "prune", "gate", "fuse", "CPU %", "peak RSS MB"], rows))
    print()
    print(table("the machine's price of a wake-up, measured the same way (what the daemon costs beyond "
                "these is its own work)", ["process", "per wake", "CPU %"], floors))
    if png:
        from .common import bar_png

        labels = [f"{r[0]} {r[1]} {r[2]} {r[3]}ms p{r[4]} g{r[5]} f{r[6]}" for r in rows]
        labels += [f"floor: {r[0][len('event loop, '):]}, {r[1]}" for r in floors]
        bar_png(png, "live CPU % of one core (red = 3 %)", labels, [r[7] for r in rows] + [r[2] for r in floors],
                " %", target=3.0)
        print(f"wrote {png}")
    return res


#: Block lengths (ms) at which ``bench cpu`` runs the idle daemon and the wake-up floors.
FLOOR_BLOCKS_MS = (10, 20, 50)


if __name__ == "__main__":
    if sys.argv[1:2] == ["--floor"]:
        sys.exit(floor_worker(float(sys.argv[2]), sys.argv[3]))
    sys.exit(serve_worker(sys.argv[1:]))
