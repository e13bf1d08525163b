"""Observability: per-stage counters and latency histograms, the ``stats`` status event, Prometheus text.

What is measured, per stage (the runtime feeds it; see ``runtime/engine.py``):

* throughput: messages processed (``calls``) and emitted, as totals and as
  rates over the last stats interval;
* latency: the time one ``process``/``consume`` call takes (``latency``) and
  the time a message waited in the stage's inbox before that (``wait``), as
  fixed-bucket histograms: observing is one ``bisect`` (well under a µs), the
  buckets serve the ``stats`` event's percentiles and Prometheus alike, and
  percentiles over an interval come from the difference of two snapshots;
* queue depth and capacity, drops (``drop_oldest`` edges), skipped messages
  (demand pruning), errors and restarts (supervision);
* whatever the stage itself counts (``Stage.metrics()``: the bandpass's
  repaired samples, the websocket's clients and dropped frames, ...).

Two outputs, both off the signal path:

* every ``runtime.stats_interval`` seconds a ``status`` event of kind
  ``stats`` (:class:`StatsPublisher`), which websocket clients and the
  JSON-lines sink can take like any status event;
* with ``runtime.metrics`` set, a Prometheus text-format endpoint
  (:class:`MetricsServer`, a few dozen lines of HTTP/1.0 on asyncio; off by
  default, loopback by default).

The pure parts (:class:`Histogram`, :func:`collect`, :func:`stats_payload`,
:func:`render_prometheus`) do no I/O; the two classes at the end are the thin
asyncio adapters.
"""

from __future__ import annotations

import asyncio
import bisect
import logging
import math
import time
from dataclasses import dataclass, field
from typing import Any, Iterable

from . import __version__
from .errors import UserError

log = logging.getLogger("bioai2d.metrics")

#: Histogram bucket upper bounds, seconds: 10 µs .. 10 s, about 3 per decade.
#: Fixed (not configurable) so that figures from different runs compare.
BUCKETS: tuple[float, ...] = (
    1e-5, 2.5e-5, 5e-5, 1e-4, 2.5e-4, 5e-4, 1e-3, 2.5e-3, 5e-3,
    0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0,
)


class Histogram:
    """Cumulative counts of observations per bucket (the last bucket is +Inf), their sum and max."""

    __slots__ = ("counts", "sum", "count", "window_max")

    def __init__(self) -> None:
        self.counts = [0] * (len(BUCKETS) + 1)
        self.sum = 0.0
        self.count = 0
        self.window_max = 0.0  # largest observation since the last take_max()

    def observe(self, v: float) -> None:
        self.counts[bisect.bisect_left(BUCKETS, v)] += 1
        self.sum += v
        self.count += 1
        if v > self.window_max:
            self.window_max = v

    def take_max(self) -> float:
        m, self.window_max = self.window_max, 0.0
        return m

    def snapshot(self) -> "HistSnapshot":
        return HistSnapshot(tuple(self.counts), self.sum, self.count)


@dataclass(frozen=True)
class HistSnapshot:
    counts: tuple[int, ...]
    sum: float
    count: int

    def minus(self, older: "HistSnapshot | None") -> "HistSnapshot":
        if older is None or len(older.counts) != len(self.counts) or older.count > self.count:
            return self  # no baseline (or the stage was replaced): everything is new
        return HistSnapshot(
            tuple(a - b for a, b in zip(self.counts, older.counts)), self.sum - older.sum, self.count - older.count
        )

    def quantile(self, q: float) -> float | None:
        """The q-quantile, interpolated linearly inside its bucket (as Prometheus does); None if empty."""
        if self.count <= 0:
            return None
        rank = q * self.count
        seen = 0
        for i, c in enumerate(self.counts):
            if c and seen + c >= rank:
                lo = BUCKETS[i - 1] if i > 0 else 0.0
                hi = BUCKETS[i] if i < len(BUCKETS) else BUCKETS[-1]
                return lo + (hi - lo) * max(rank - seen, 0.0) / c
            seen += c
        return BUCKETS[-1]

    @property
    def mean(self) -> float | None:
        return self.sum / self.count if self.count > 0 else None


class LoopLag:
    """How late the event loop wakes a periodic task: the time it is blocked by something."""

    def __init__(self) -> None:
        self.hist = Histogram()

    def observe(self, late: float) -> None:
        self.hist.observe(max(late, 0.0))

    async def run(self, period: float = 0.25) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time() + period
        while True:
            await asyncio.sleep(max(due - loop.time(), 0.0))
            now = loop.time()
            self.observe(now - due)
            due = max(due + period, now)  # after a long block, re-base rather than burst


# -------------------------------------------------------------- collecting


@dataclass(frozen=True)
class StageSample:
    """One stage's counters at one moment (plain data: safe to keep and compare)."""

    name: str
    kind: str
    plugin: str
    active: bool
    calls: int
    emitted: int
    skipped: int
    errors: int
    restarts: int
    busy_s: float
    queued: int
    capacity: int
    drops: int
    latency: HistSnapshot
    wait: HistSnapshot
    latency_max: float
    wait_max: float
    extra: dict[str, float] = field(default_factory=dict)


@dataclass(frozen=True)
class Sample:
    wall: float
    mono: float
    t: float  # stream time, s (the runtime's sample clock)
    stages: dict[str, StageSample]


def _stage_metrics(stage: Any) -> dict[str, float]:
    fn = getattr(stage, "metrics", None)
    if fn is None:
        return {}
    try:
        got = fn() or {}
    except Exception:  # a stage's counters must never break the stats
        log.debug("metrics() of %r failed", stage, exc_info=True)
        return {}
    return {str(k): float(v) for k, v in got.items() if isinstance(v, (int, float)) and not isinstance(v, bool)}


def collect(rt: Any, *, take_max: bool = False) -> Sample:
    """Read every node's counters now. ``take_max`` also resets the per-window maxima."""
    stages: dict[str, StageSample] = {}
    for n in rt.nodes.values():
        lat = getattr(n, "latency", None) or Histogram()
        wait = getattr(n, "wait", None) or Histogram()
        s = n.stats
        stages[n.name] = StageSample(
            name=n.name,
            kind=n.kind,
            plugin=n.spec.plugin,
            active=bool(n.active),
            calls=s.calls,
            emitted=s.emitted,
            skipped=s.skipped,
            errors=s.errors,
            restarts=s.restarts,
            busy_s=s.busy_s,
            queued=len(n.inbox),
            capacity=sum(e.capacity for e in n.in_edges),
            drops=sum(e.drops for e in n.in_edges),
            latency=lat.snapshot(),
            wait=wait.snapshot(),
            latency_max=lat.take_max() if take_max else lat.window_max,
            wait_max=wait.take_max() if take_max else wait.window_max,
            extra=_stage_metrics(n.stage),
        )
    rate = getattr(rt, "clock_rate", 1.0) or 1.0
    return Sample(time.time(), time.monotonic(), getattr(rt, "clock_index", 0) / rate, stages)


def _ms(v: float | None) -> float | None:
    return None if v is None else round(v * 1e3, 4)


def _hist_ms(h: HistSnapshot, mx: float) -> dict[str, Any]:
    if not h.count:
        return {"n": 0, "mean": None, "p50": None, "p99": None, "max": None}
    # Interpolation inside a bucket can overshoot the largest value seen: clamp to it.
    q = lambda p: min(h.quantile(p), mx) if mx > 0 else h.quantile(p)  # noqa: E731
    return {"n": h.count, "mean": _ms(h.mean), "p50": _ms(q(0.5)), "p99": _ms(q(0.99)), "max": _ms(mx)}


def stats_payload(cur: Sample, prev: Sample | None, loop_lag: HistSnapshot | None = None,
                  loop_lag_max: float = 0.0) -> dict[str, Any]:
    """The detail of a ``stats`` status event: per-stage figures over the interval since ``prev``."""
    dt = cur.mono - prev.mono if prev is not None else 0.0
    stages: dict[str, Any] = {}
    for name, s in cur.stages.items():
        p = prev.stages.get(name) if prev is not None else None
        # A stage replaced by a reload starts its counters again: no delta across that.
        same = p is not None and p.calls <= s.calls and p.emitted <= s.emitted and p.drops <= s.drops
        d_calls = s.calls - p.calls if same else s.calls
        d_emitted = s.emitted - p.emitted if same else s.emitted
        d_drops = s.drops - p.drops if same else s.drops
        entry: dict[str, Any] = {
            "kind": s.kind,
            "active": s.active,
            "calls": s.calls,
            "emitted": s.emitted,
            "rate": round(d_calls / dt, 3) if dt > 0 else None,
            "emit_rate": round(d_emitted / dt, 3) if dt > 0 else None,
            "latency_ms": _hist_ms(s.latency.minus(p.latency if same else None), s.latency_max),
            "wait_ms": _hist_ms(s.wait.minus(p.wait if same else None), s.wait_max),
            "queued": s.queued,
            "capacity": s.capacity,
            "drops": s.drops,
            "drops_interval": d_drops,
            "skipped": s.skipped,
            "errors": s.errors,
            "restarts": s.restarts,
        }
        if s.extra:
            entry["metrics"] = dict(s.extra)
        stages[name] = entry
    out: dict[str, Any] = {"interval": round(dt, 3) if prev is not None else None, "stages": stages}
    if loop_lag is not None:
        out["loop_lag_ms"] = {"p99": _ms(loop_lag.quantile(0.99)), "max": _ms(loop_lag_max)}
    return out


# ------------------------------------------------------------- prometheus


def _label(v: str) -> str:
    return v.replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _num(v: float) -> str:
    if isinstance(v, int):
        return str(v)
    if math.isnan(v):
        return "NaN"
    if math.isinf(v):
        return "+Inf" if v > 0 else "-Inf"
    return repr(float(v))


def _metric_name(s: str) -> str:
    out = "".join(c if (c.isascii() and (c.isalnum() or c == "_")) else "_" for c in s)
    return out if out and not out[0].isdigit() else "_" + out


def render_prometheus(sample: Sample, *, info: dict[str, Any] | None = None,
                      loop_lag: HistSnapshot | None = None) -> str:
    """The Prometheus text exposition format (version 0.0.4) for one :class:`Sample`."""
    lines: list[str] = []

    def family(name: str, typ: str, help_: str, rows: Iterable[tuple[dict[str, str], float]]) -> None:
        lines.append(f"# HELP {name} {help_}")
        lines.append(f"# TYPE {name} {typ}")
        for labels, value in rows:
            lab = ",".join(f'{k}="{_label(str(v))}"' for k, v in labels.items())
            lines.append(f"{name}{{{lab}}} {_num(value)}" if lab else f"{name} {_num(value)}")

    def hist(name: str, help_: str, rows: Iterable[tuple[dict[str, str], HistSnapshot]]) -> None:
        lines.append(f"# HELP {name} {help_}")
        lines.append(f"# TYPE {name} histogram")
        for labels, h in rows:
            base = ",".join(f'{k}="{_label(str(v))}"' for k, v in labels.items())
            sep = "," if base else ""
            acc = 0
            for bound, c in zip(list(BUCKETS) + [math.inf], h.counts):
                acc += c
                le = "+Inf" if math.isinf(bound) else repr(bound)
                lines.append(f'{name}_bucket{{{base}{sep}le="{le}"}} {acc}')
            lines.append(f"{name}_sum{{{base}}} {_num(h.sum)}" if base else f"{name}_sum {_num(h.sum)}")
            lines.append(f"{name}_count{{{base}}} {h.count}" if base else f"{name}_count {h.count}")

    st = list(sample.stages.values())

    def lab(s: StageSample) -> dict[str, str]:
        return {"stage": s.name, "kind": s.kind, "plugin": s.plugin}

    info = dict(info or {})
    family("bioai2d_info", "gauge", "Build information.", [({"version": __version__}, 1)])
    family("bioai2d_up", "gauge", "1 while the daemon runs.", [({}, 1)])
    family("bioai2d_stream_seconds", "gauge", "Stream time reached by the sources (sample index / rate).",
           [({}, sample.t)])
    for key, help_ in (("reloads", "Successful hot reloads."), ("reload_failures", "Rejected reloads (old graph kept).")):
        if key in info:
            family(f"bioai2d_{key}_total", "counter", help_, [({}, info[key])])
    if "start_time" in info:
        family("bioai2d_start_time_seconds", "gauge", "Unix time the daemon started.", [({}, info["start_time"])])
    family("bioai2d_stage_active", "gauge", "1 if some consumer currently needs the stage (demand).",
           [(lab(s), int(s.active)) for s in st])
    family("bioai2d_stage_messages_total", "counter", "Messages processed by the stage.", [(lab(s), s.calls) for s in st])
    family("bioai2d_stage_emitted_total", "counter", "Messages emitted by the stage.", [(lab(s), s.emitted) for s in st])
    family("bioai2d_stage_skipped_total", "counter", "Messages not processed because nobody needed them.",
           [(lab(s), s.skipped) for s in st])
    family("bioai2d_stage_errors_total", "counter", "Exceptions raised by the stage.", [(lab(s), s.errors) for s in st])
    family("bioai2d_stage_restarts_total", "counter", "Times the stage was replaced after an error.",
           [(lab(s), s.restarts) for s in st])
    family("bioai2d_stage_busy_seconds_total", "counter", "Time spent in the stage's calls.",
           [(lab(s), s.busy_s) for s in st])
    family("bioai2d_stage_queue_depth", "gauge", "Messages waiting in the stage's inbox.", [(lab(s), s.queued) for s in st])
    family("bioai2d_stage_queue_capacity", "gauge", "Sum of the capacities of the stage's input edges.",
           [(lab(s), s.capacity) for s in st])
    family("bioai2d_stage_drops_total", "counter", "Messages dropped on the stage's drop_oldest input edges.",
           [(lab(s), s.drops) for s in st])
    hist("bioai2d_stage_latency_seconds", "Duration of one process/consume call.",
         [(lab(s), s.latency) for s in st if s.kind != "source"])
    hist("bioai2d_stage_queue_wait_seconds", "Time a message waited in the stage's inbox.",
         [(lab(s), s.wait) for s in st if s.kind != "source"])
    rows = [({**lab(s), "name": k}, v) for s in st for k, v in sorted(s.extra.items())]
    family("bioai2d_stage_value", "gauge", "Stage-specific counters and gauges (Stage.metrics()), by name.", rows)
    if loop_lag is not None:
        hist("bioai2d_event_loop_lag_seconds", "How late the event loop woke a periodic task.", [({}, loop_lag)])
    return "\n".join(lines) + "\n"


# --------------------------------------------------------------- adapters


class StatsPublisher:
    """Publishes a ``stats`` status event every ``runtime.stats_interval`` seconds (0 = off).

    The interval is read again at every tick, so a hot reload that changes it
    takes effect at once.
    """

    def __init__(self, rt: Any, loop_lag: LoopLag | None = None):
        self.rt = rt
        self.loop_lag = loop_lag
        self._prev: Sample | None = None
        self._prev_lag: HistSnapshot | None = None
        self.published = 0

    def publish(self) -> dict[str, Any]:
        cur = collect(self.rt, take_max=True)
        lag = lag_max = None
        if self.loop_lag is not None:
            snap = self.loop_lag.hist.snapshot()
            lag = snap.minus(self._prev_lag)
            lag_max = self.loop_lag.hist.take_max()
            self._prev_lag = snap
        detail = stats_payload(cur, self._prev, lag, lag_max or 0.0)
        self._prev = cur
        self.rt.report("", "stats", **detail)
        self.published += 1
        return detail

    async def run(self) -> None:
        self._prev = collect(self.rt, take_max=True)  # the first event covers one full interval
        while True:
            interval = float(getattr(self.rt.config.runtime, "stats_interval", 0) or 0)
            if interval <= 0:
                await asyncio.sleep(1.0)
                self._prev = collect(self.rt, take_max=True)
                continue
            await asyncio.sleep(interval)
            try:
                self.publish()
            except Exception:  # never let a metrics bug take the daemon down
                log.exception("publishing stats failed")


class MetricsServer:
    """A minimal HTTP/1.0 server for ``GET /metrics`` (Prometheus text format).

    Deliberately tiny: one request per connection, a 5 s deadline and an 8 KiB
    cap on the request head, at most 8 connections at once (more are closed
    at once), no keep-alive. It reads counters only: a scrape costs one
    :func:`collect` and never touches the signal path.
    """

    MAX_HEAD = 8192
    TIMEOUT = 5.0
    MAX_CONNECTIONS = 8

    def __init__(self, rt: Any, host: str = "127.0.0.1", port: int = 9464, hooks: Any = None):
        self.rt = rt
        self.host = host
        self.want_port = port
        self.hooks = hooks
        self.port: int | None = None
        self._server: asyncio.base_events.Server | None = None
        self._active = 0
        self.scrapes = 0
        self.start_time = time.time()

    async def start(self) -> None:
        try:
            self._server = await asyncio.start_server(
                self._handle, self.host, self.want_port, limit=self.MAX_HEAD)
        except OSError as exc:
            raise UserError(f"runtime.metrics: cannot listen on {self.host}:{self.want_port}: {exc.strerror or exc}") from exc
        self.port = self._server.sockets[0].getsockname()[1]
        log.info("metrics on http://%s:%s/metrics", self.host, self.port)

    async def stop(self) -> None:
        server, self._server = self._server, None
        if server is not None:
            server.close()
            try:
                await asyncio.wait_for(server.wait_closed(), 2.0)
            except TimeoutError:  # pragma: no cover
                pass

    def body(self) -> str:
        info: dict[str, Any] = {"start_time": self.start_time}
        lag = None
        if self.hooks is not None:
            info["reloads"] = getattr(self.hooks, "reloads", 0)
            info["reload_failures"] = getattr(self.hooks, "reload_failures", 0)
            ll = getattr(self.hooks, "loop_lag", None)
            lag = ll.hist.snapshot() if ll is not None else None
        return render_prometheus(collect(self.rt), info=info, loop_lag=lag)

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self._active >= self.MAX_CONNECTIONS:
            writer.close()
            return
        self._active += 1
        try:
            try:
                head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), self.TIMEOUT)
            except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, TimeoutError, ConnectionError):
                return
            if len(head) > self.MAX_HEAD:
                await self._respond(writer, 431, "request head too large\n")
                return
            parts = head.split(b"\r\n", 1)[0].decode("latin-1").split()
            if len(parts) != 3 or not parts[2].startswith("HTTP/"):
                await self._respond(writer, 400, "bad request\n")
                return
            method, target = parts[0], parts[1].split("?", 1)[0]
            if method not in ("GET", "HEAD"):
                await self._respond(writer, 405, "only GET\n", extra="Allow: GET, HEAD\r\n")
                return
            if target not in ("/metrics", "/"):
                await self._respond(writer, 404, "not found; try /metrics\n")
                return
            self.scrapes += 1
            await self._respond(writer, 200, self.body(), head_only=method == "HEAD",
                                ctype="text/plain; version=0.0.4; charset=utf-8")
        finally:
            self._active -= 1
            try:
                writer.close()
                await asyncio.wait_for(writer.wait_closed(), self.TIMEOUT)
            except (TimeoutError, ConnectionError, OSError):
                pass

    async def _respond(self, writer: asyncio.StreamWriter, code: int, text: str, *, head_only: bool = False,
                       ctype: str = "text/plain; charset=utf-8", extra: str = "") -> None:
        reason = {200: "OK", 400: "Bad Request", 404: "Not Found", 405: "Method Not Allowed",
                  431: "Request Header Fields Too Large"}[code]
        body = text.encode("utf-8")
        head = (f"HTTP/1.0 {code} {reason}\r\nContent-Type: {ctype}\r\nContent-Length: {len(body)}\r\n"
                f"Connection: close\r\n{extra}\r\n").encode("latin-1")
        writer.write(head if head_only else head + body)
        try:
            await asyncio.wait_for(writer.drain(), self.TIMEOUT)
        except (TimeoutError, ConnectionError, OSError):
            pass
