"""The asyncio runtime: build the graph, prune by demand, schedule, supervise, hot-swap.

One task per node. Transforms and sinks read their inbox one message at a
time, so the moment between two messages is a block boundary: that is where a
hot-swap happens. Sources push through ``emit``, which applies back-pressure
and waits at a *gate* that a reload closes while it rewires the graph.

Supervision: a stage that raises has the offending message dropped, is
reported on ``status`` and replaced by a fresh instance after a backoff that
doubles on consecutive failures; the rest of the graph keeps running (its
lossless edges simply back up meanwhile).

Fusion (``runtime: {fuse: true}``, the default): a queue hop costs a task
switch and a loop iteration per message, which at 100 blocks/s is a large
part of an idle daemon's CPU and adds to every event's latency. So a
transform whose every input comes from one producer over lossless edges is
*fused* into that producer: when the producer emits, the transform's
``process()`` runs at once in the producer's task (and its own outputs are
emitted the same way), instead of its message being queued. It is the same
work in the same order - a transform has one producer and handles one message
at a time either way - and everything else stays per node: its stats (calls,
busy time, an inbox wait of 0), its activity (pruned = never called), its
supervision, its hot-swap. The node keeps its task and inbox, and a message
is queued instead of run inline whenever the inline call could reorder or
block something: while the node is handling a message in its own task, while
its inbox holds anything (FIFO), and while it waits out a restart backoff (a
stage that raises inline is reported at once, and its own task sleeps and
restarts it while its producer keeps going and its lossless edge backs up,
exactly as unfused). End of stream always goes through the inbox, behind
every message, so ``flush()`` ordering is unchanged. Not fused: async
transforms (their side emits concurrently), ``offload`` stages (they await a
thread), drop-oldest edges (the producer must never wait for them), and the
consumers of a producer that also feeds a sink (a sink gets its message
before a transform delays it: see ``_wire``). A sink whose ``consume()``
never waits (``Sink.nonblocking``: the websocket sink only queues frames per
client) is fused too, whatever its producers - it is the same one call per
message, in arrival order (inline only while nothing is queued for it) - so a
touch reaches the websocket writer before a transform also taking it (the
tracker) runs. A fused transform whose ``process()`` returns an awaitable
(the classifier, when a block finishes a window: a worker thread) hands it to
its own task, which awaits it and emits the result while the producer goes on;
its next messages queue until then, as unfused. One difference remains: a source cancelled at shutdown while
an inline chain below it waits on back-pressure leaves that message part-way,
as it would a message it had not yet handed over.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, AsyncIterator, Callable

from ..config import EdgeSpec, GraphConfig, NodeSpec
from ..errors import Bioai2dError, ConfigError, UserError
from ..messages import Message, SampleBlock, Status
from ..metrics import Histogram
from ..stage import AsyncTransform, Sink, Source, Stage, StageContext, Transform
from .demand import compute_demand
from .queues import EOS, LOSSLESS, Edge, Inbox

log = logging.getLogger("bioai2d.runtime")


class _Marker:
    """An inbox item from the runtime to a fused node's own task (not a message)."""

    __slots__ = ()


class _Restart(_Marker):
    """A fused node failed inline: its own task restarts it (after the backoff)."""

    __slots__ = ()

    def __repr__(self) -> str:
        return "RESTART"


_RESTART = _Restart()


class _Awaiting(_Marker):
    """A fused node's ``process()`` returned an awaitable (work in a worker thread,
    like the classifier's windows): its own task awaits it and emits the result,
    so that the producer does not wait for it."""

    __slots__ = ("aw", "t0")

    def __init__(self, aw: Any, t0: float):
        self.aw, self.t0 = aw, t0


@dataclass
class NodeStats:
    calls: int = 0
    emitted: int = 0
    skipped: int = 0
    errors: int = 0
    restarts: int = 0
    busy_s: float = 0.0


@dataclass
class Node:
    name: str
    spec: NodeSpec
    stage: Stage
    inbox: Inbox = field(default_factory=Inbox)
    in_edges: list[Edge] = field(default_factory=list)
    out: dict[str, list[Edge]] = field(default_factory=dict)
    task: asyncio.Task | None = None
    # An AsyncTransform's ``run`` task, alive while the node's task is.
    side: asyncio.Task | None = None
    active: bool = True
    demand: set[str] | None = None
    failures: int = 0
    finished: bool = False
    stats: NodeStats = field(default_factory=NodeStats)
    # Per-call duration and inbox wait (bioai2d.metrics): for the stats event and Prometheus.
    latency: Histogram = field(default_factory=Histogram)
    wait: Histogram = field(default_factory=Histogram)
    # Fusion (module docstring): whether its producer may run it inline, and
    # the per-message state that decides whether it does.
    fused: bool = False
    busy: bool = False  # handling a message, inline or in its own task (the call and its emits)
    recovering: bool = False  # failed inline: its own task restarts it; messages queue meanwhile
    restart_in: float = 0.0
    idle_waiter: asyncio.Future | None = None  # the node's own task waiting for an inline call to end

    @property
    def kind(self) -> str:
        return self.spec.kind


class Runtime:
    """A running graph. ``await run()`` until the sources are exhausted or ``stop()``."""

    def __init__(self, config: GraphConfig, status_history: int = 1000, stop_on_config_error: bool = False):
        self.config = config
        #: ``bioai2d process``: a setting a stage finds impossible once it sees the
        #: stream (a band edge above the rate's Nyquist frequency) fails the same
        #: after every restart, so the run ends with that one message instead
        #: (the daemon keeps its restart policy: a hot reload can fix the config)
        self.stop_on_config_error = stop_on_config_error
        self.fatal: ConfigError | None = None  # what ended the run so (wait() raises it)
        self.nodes: dict[str, Node] = {}
        self.edges: list[Edge] = []
        self.gate = asyncio.Event()
        self.gate.set()
        self.inflight = 0
        self._emitting = 0
        self._quiet = asyncio.Event()
        self._quiet.set()
        self._reload_lock = asyncio.Lock()
        self._demand_pending = False
        self._stopping = False
        self._idle_nodes: frozenset[str] = frozenset()
        self.clock_index = 0
        self.clock_rate = 1.0
        self.status_history: deque[Status] = deque(maxlen=status_history)
        self.status_listeners: list[Callable[[Status], None]] = []
        self._finished = asyncio.Event()

    # ------------------------------------------------------------------ build

    def _make_stage(self, spec: NodeSpec, config: GraphConfig | None = None) -> Stage:
        config = config or self.config
        ctx = StageContext(
            node=spec.name,
            config_dir=config.config_dir,
            report=lambda kind, _n=spec.name, **detail: self.report(_n, kind, **detail),
            demand_changed=self._demand_changed,
            topics=_wired_topics(config, spec.name),
            log=logging.getLogger(f"bioai2d.{spec.name}"),
            profile=config.profile,  # None: the packaged default
        )
        stage = spec.cls(spec.params, ctx)
        if hasattr(stage, "gating"):  # a stage that can skip quiet-signal work (RuntimeOptions.gate)
            stage.gating = bool(config.runtime.gate)
        stage.prepare()
        return stage

    def build(self) -> None:
        """Instantiate every stage (``prepare()`` may raise UserError) and wire the edges."""
        for name in self.config.order:
            spec = self.config.nodes[name]
            self.nodes[name] = Node(name, spec, self._make_stage(spec))
        self._wire(self.config.edges)
        self._recompute_demand()

    def _wire(self, specs: list[EdgeSpec]) -> None:
        for node in self.nodes.values():
            node.inbox = Inbox()
            node.in_edges = []
            node.out = {p: [] for p in node.spec.cls.outputs}
        self.edges = []
        for es in specs:
            dst = self.nodes[es.dst]
            edge = Edge(
                es.src, es.src_port, es.dst, es.dst_port, dst.inbox, es.policy, es.capacity,
                on_put=self._on_put, on_drop=self._settle,
            )
            dst.in_edges.append(edge)
            self.nodes[es.src].out[es.src_port].append(edge)
            self.edges.append(edge)
        # Within a port, edges into sinks first: the consumer woken first runs
        # first, so a client gets an event before a transform that also takes
        # it (e.g. the tracker, ~0.5 ms per touch) delays it. Each edge is
        # independent, so the order changes latency only, never the results.
        for node in self.nodes.values():
            for edges in node.out.values():
                edges.sort(key=lambda e: self.nodes[e.dst].kind != "sink")
        for node in self.nodes.values():
            node.busy = node.recovering = False
        self._plan_fusion()

    def _plan_fusion(self) -> None:
        """Which nodes run inline in their producers' tasks (module docstring); at a block boundary."""
        fuse = bool(getattr(self.config.runtime, "fuse", True))
        for node in self.nodes.values():
            node.fused = fuse and self._fusable(node)
        for e in self.edges:
            dst = self.nodes[e.dst]
            e.fused = dst if dst.fused else None

    def _fusable(self, node: Node) -> bool:
        """Whether ``node`` may run inline in its producers' tasks (module docstring)."""
        cls = node.spec.cls
        if not node.in_edges or any(e.policy != LOSSLESS for e in node.in_edges):
            return False
        if node.kind == "sink":
            return bool(getattr(cls, "nonblocking", False))
        if node.kind != "transform" or issubclass(cls, AsyncTransform) or getattr(cls, "offload", False):
            return False
        srcs = {e.src for e in node.in_edges}
        if len(srcs) != 1:
            return False
        src = self.nodes[next(iter(srcs))]
        if src.kind == "sink" or issubclass(src.spec.cls, AsyncTransform):
            return False
        # A producer that also feeds a sink keeps its consumers queued: the
        # sink is woken first and runs before them (see the sort above); an
        # inline transform would run before the sink could (the tracker,
        # ~0.5 ms per touch, would delay every touch to the websocket).
        return not any(self.nodes[e.dst].kind == "sink" for es in src.out.values() for e in es)

    # ----------------------------------------------------------------- status

    def report(self, node: str, kind: str, **detail: Any) -> Status:
        msg = Status(self.clock_index, self.clock_rate, node=node, kind=kind, detail=detail, wall=time.time())
        self.status_history.append(msg)
        level = logging.WARNING if kind in ("error", "reload_failed") else logging.INFO
        # periodic: on the status topic and in the metrics, not every 10 s in the journal; and
        # `bioai2d collect`'s prompts, once a second, which its terminal shows already
        if kind in ("stats", "prompt"):
            level = logging.DEBUG
        log.log(level, "%s %s %s", node or "runtime", kind, detail)
        for n in self.nodes.values():
            if isinstance(n.stage, Sink) and n.stage.wants_status:
                try:
                    n.stage.publish_status(msg)
                except Exception:  # a broken sink must not break reporting
                    log.exception("sink %s failed to publish status", n.name)
        for cb in self.status_listeners:
            cb(msg)
        return msg

    def snapshot(self) -> dict[str, Any]:
        """Per-node counters and queue depths (for status and tests)."""
        return {
            n.name: {
                "kind": n.kind,
                "active": n.active,
                "queued": len(n.inbox),
                "drops": sum(e.drops for e in n.in_edges),
                **vars(n.stats),
            }
            for n in self.nodes.values()
        }

    # ----------------------------------------------------------------- demand

    def _demand_changed(self) -> None:
        # Coalesce bursts (many clients subscribing at once) into one recompute.
        if self._demand_pending:
            return
        self._demand_pending = True
        try:
            asyncio.get_running_loop().call_soon(self._recompute_demand)
        except RuntimeError:  # not running yet: build() computes it
            self._demand_pending = False

    def _recompute_demand(self) -> None:
        self._demand_pending = False
        sink_demand: dict[str, set[str] | None] = {}
        for n in self.nodes.values():
            if isinstance(n.stage, Sink):
                want = n.stage.demand()
                n.demand = None if want is None else set(want)
                sink_demand[n.name] = n.demand
        kinds = {name: n.kind for name, n in self.nodes.items()}
        order = [name for name in self.config.order if name in self.nodes]
        active, active_edges = compute_demand(order, kinds, self.edges, sink_demand, self.config.runtime.prune)
        for e in self.edges:
            e.active = id(e) in active_edges
        for n in self.nodes.values():
            n.active = n.name in active
        idle = frozenset(n for n in self.nodes if n not in active)
        if idle != self._idle_nodes:
            self._idle_nodes = idle
            self.report("", "demand", idle=sorted(idle), active=sorted(active))

    # ------------------------------------------------------------- accounting

    def _on_put(self) -> None:
        self.inflight += 1
        self._quiet.clear()

    def _settle(self) -> None:
        self.inflight -= 1
        if self.inflight == 0 and self._emitting == 0:
            self._quiet.set()

    async def _emit(self, node: Node, port: str, msg: Message) -> None:
        node.stats.emitted += 1
        for e in node.out.get(port, ()):
            if e.active:
                dst = e.fused
                if dst is not None and not dst.busy and not dst.recovering and not dst.inbox.items:
                    if dst.spec.kind == "sink":
                        await self._inline_sink(dst, e, msg)
                    else:
                        await self._inline(dst, e, msg)
                else:
                    await e.put(msg)

    def _inline_failed(self, node: Node, edge: Edge, exc: Exception) -> None:
        """A fused node raised inline: report it now; its own task waits out the
        backoff and restarts it (``_RESTART``), so that the producer keeps going
        and the node's messages queue behind the restart, as if it had failed there."""
        self._failed(node, exc)
        node.recovering = True
        self._on_put()
        node.inbox._push(edge, _RESTART)

    def _inline_done(self, node: Node) -> None:
        """A message handled: ``node`` is free, or handed straight to its own task if that waits."""
        w, node.idle_waiter = node.idle_waiter, None
        if w is not None and not w.done():
            # busy stays set: the node's task holds the next message, and no
            # producer may run one inline before it (FIFO)
            w.set_result(None)
            return
        node.busy = False

    async def _claim(self, node: Node) -> None:
        """The node's own task takes its next message: mark it busy, after an inline call still running."""
        if node.busy:  # an inline call, suspended in a producer's task, has not returned yet
            node.idle_waiter = asyncio.get_running_loop().create_future()
            await node.idle_waiter  # _inline_done hands busy over
        node.busy = True

    async def _inline_sink(self, node: Node, edge: Edge, msg: Message) -> None:
        """``_sink_loop``'s body for a fused (non-blocking) sink, in the producer's task."""
        edge.sent += 1
        if node.demand is not None and edge.topic not in node.demand:
            node.stats.skipped += 1
            return
        node.wait.observe(0.0)
        node.busy = True
        try:
            t0 = time.perf_counter()
            try:
                r = node.stage.consume(edge.dst_port, edge.topic, msg)  # type: ignore[attr-defined]
                if inspect.isawaitable(r):
                    await r
            except Exception as exc:
                self._inline_failed(node, edge, exc)
                return
            _booked(node, time.perf_counter() - t0)
        finally:
            self._inline_done(node)

    async def _inline(self, node: Node, edge: Edge, msg: Message) -> None:
        """Handle ``msg`` for the fused ``node`` in the caller's task: ``_transform_loop``'s body, inline.

        The caller checked that nothing is queued for ``node`` and that it is
        not handling another message, so this is the order its own task would
        have handled it in.
        """
        edge.sent += 1
        if not node.active:  # (an active edge into an idle node does not happen; as the loop does)
            node.stats.skipped += 1
            return
        node.wait.observe(0.0)
        node.busy = True
        handed = False
        try:
            t0 = time.perf_counter()
            try:
                out = node.stage.process(edge.dst_port, msg)  # type: ignore[attr-defined]
                if out.__class__ is not list and out.__class__ is not tuple and inspect.isawaitable(out):
                    # The node's own task waits for it (busy stays set until it has emitted the result).
                    self._on_put()
                    node.inbox._push(edge, _Awaiting(out, t0))
                    handed = True
                    return
                out = list(out) if out else []
            except Exception as exc:
                self._inline_failed(node, edge, exc)
                return
            _booked(node, time.perf_counter() - t0)
            for port, m in out:
                await self._emit(node, port, m)
        finally:
            if not handed:
                self._inline_done(node)

    async def _finish_awaiting(self, node: Node, item: _Awaiting) -> None:
        """In the node's own task: await what its inline ``process()`` returned, then emit it."""
        try:
            try:
                out = await item.aw
                out = list(out) if out else []
            except Exception as exc:
                await self._recover(node, exc)
                return
            _booked(node, time.perf_counter() - item.t0)
            for port, m in out:
                await self._emit(node, port, m)
        finally:
            self._inline_done(node)

    async def _source_emit(self, name: str, port: str, msg: Message) -> None:
        if not self.gate.is_set():
            await self.gate.wait()
        # Looked up per call: a hot-swap may have rewired this source's edges.
        node = self.nodes[name]
        if isinstance(msg, SampleBlock):
            self.clock_index, self.clock_rate = msg.end, msg.rate
        self._emitting += 1
        self._quiet.clear()
        try:
            await self._emit(node, port, msg)
        finally:
            self._emitting -= 1
            if self.inflight == 0 and self._emitting == 0:
                self._quiet.set()

    # ------------------------------------------------------------ supervision

    def _backoff(self, node: Node) -> float:
        ro = self.config.runtime
        return min(ro.backoff_initial * 2 ** max(node.failures - 1, 0), ro.backoff_max)

    async def _recover(self, node: Node, exc: BaseException) -> None:
        """Report a failure, wait out the backoff, replace the stage by a fresh one."""
        self._failed(node, exc)
        await self._restart(node)

    def _failed(self, node: Node, exc: BaseException) -> None:
        """Count and report a failure; ``_restart`` then waits out the backoff it set."""
        node.stats.errors += 1
        node.failures += 1
        delay = node.restart_in = self._backoff(node)
        where = str(exc) if isinstance(exc, Bioai2dError) else f"{type(exc).__name__}: {exc}"
        log.debug("stage %s failed", node.name, exc_info=exc)
        if self.stop_on_config_error and isinstance(exc, ConfigError):
            # every task ends now (this one at its next await); wait() raises the
            # error once all are done, and run() then stops the sinks as usual
            self.fatal = ConfigError(f"{node.name}: {exc}")
            for n in self.nodes.values():
                if n.task is not None and not n.task.done():
                    n.task.cancel()
            return
        self.report(node.name, "error", error=where, restart_in=delay, errors=node.stats.errors)

    async def _restart(self, node: Node) -> None:
        """Wait out the backoff, then replace the stage by a fresh instance."""
        await asyncio.sleep(node.restart_in)
        old = node.stage
        try:
            if isinstance(old, Sink):
                await _quietly(old.stop())
            fresh = self._make_stage(node.spec)
            if isinstance(old, (Source, Sink)):
                # A source resumes where it was (e.g. replay position); a sink
                # keeps its place (e.g. the file it appends to). A transform
                # starts afresh: its state may be what made it fail.
                fresh.restore(old.state())
            if isinstance(fresh, Sink):
                await fresh.start()
        except Exception as exc2:
            self.report(node.name, "error", error=f"restart failed: {exc2}")
            return
        node.stage = fresh
        node.stats.restarts += 1
        self.report(node.name, "restart", restarts=node.stats.restarts)
        if isinstance(fresh, AsyncTransform) and node.side is not None:
            self._start_side(node)  # the failed instance's side goes with it
        if isinstance(fresh, Sink):
            self._demand_changed()

    async def _call(self, node: Node, fn: Callable[..., Any], *args: Any, count: bool = True) -> list[tuple[str, Message]]:
        """Run one stage call under supervision: time it, count it, recover if it raises.

        ``fn`` is a transform's process/flush (returning emitted pairs) or a
        sink's consume (a coroutine).
        """
        t0 = time.perf_counter()
        try:
            if getattr(node.stage, "offload", False):
                out = await asyncio.to_thread(lambda: list(fn(*args)))
            else:
                out = fn(*args)
                # a transform returns a list or tuple (the common case, checked
                # first: inspect.isawaitable costs more than the call it guards)
                if out.__class__ is not list and out.__class__ is not tuple and inspect.isawaitable(out):
                    out = await out
                out = list(out) if out else []
        except Exception as exc:
            await self._recover(node, exc)
            return []
        _booked(node, time.perf_counter() - t0, count)
        return out

    # ------------------------------------------------------------- node tasks

    async def _messages(self, node: Node) -> AsyncIterator[tuple[Edge, Message]]:
        """A node's input messages until every in-edge has ended.

        A message is settled (no longer in flight) once the consumer asks for
        the next one, i.e. after it has been processed and its outputs queued.
        """
        pending = {id(e) for e in node.in_edges}
        while pending:
            edge, msg = await node.inbox.get()
            try:
                if msg is EOS:
                    pending.discard(id(edge))
                else:
                    if not isinstance(msg, _Marker):
                        node.wait.observe(node.inbox.last_wait)
                    yield edge, msg
            finally:
                self._settle()

    async def _transform_loop(self, node: Node) -> None:
        if isinstance(node.stage, AsyncTransform):
            self._start_side(node)
        try:
            async for edge, msg in self._messages(node):
                if msg is _RESTART:  # it failed inline (fused): restart it here, as if it had failed here
                    try:
                        await self._restart(node)
                    finally:
                        node.recovering = False
                    continue
                if msg.__class__ is _Awaiting:  # its inline process() left work that waits
                    await self._finish_awaiting(node, msg)
                    continue
                if not node.active:
                    node.stats.skipped += 1
                    continue
                await self._claim(node)  # a fused node's producer queues for it meanwhile (FIFO)
                stage = node.stage
                assert isinstance(stage, Transform)
                try:
                    for port, m in await self._call(node, stage.process, edge.dst_port, msg):
                        await self._emit(node, port, m)
                finally:
                    self._inline_done(node)
            stage = node.stage
            assert isinstance(stage, Transform)
            for port, m in await self._call(node, stage.flush, count=False):
                await self._emit(node, port, m)
            if node.side is not None:
                # After flush() the side finishes its pending work and returns;
                # its last emits must precede the end-of-stream marker.
                await asyncio.wait([node.side])
        finally:
            await self._stop_side(node)
        self._send_eos(node)

    def _start_side(self, node: Node) -> None:
        """Run the node's AsyncTransform ``run(emit)``, replacing a previous side task."""
        old = node.side
        if old is not None and old is not asyncio.current_task() and not old.done():
            old.cancel()
        stage = node.stage
        assert isinstance(stage, AsyncTransform)
        emit = lambda port, msg, _n=node: self._emit(_n, port, msg)  # noqa: E731
        node.side = asyncio.create_task(self._side_loop(node, stage, emit), name=f"bioai2d:{node.name}:run")

    async def _side_loop(self, node: Node, stage: AsyncTransform, emit: Callable[..., Any]) -> None:
        try:
            await stage.run(emit)
        except asyncio.CancelledError:
            raise
        except Exception as exc:
            if node.stage is stage:  # else the instance was already replaced
                await self._recover(node, exc)  # restarts the side on the fresh instance

    async def _stop_side(self, node: Node) -> None:
        side, node.side = node.side, None
        if side is not None and not side.done():
            side.cancel()
            await _quietly(side)

    async def _sink_loop(self, node: Node) -> None:
        async for edge, msg in self._messages(node):
            if msg is _RESTART:  # it failed inline (fused): restart it here
                try:
                    await self._restart(node)
                finally:
                    node.recovering = False
                continue
            if node.demand is not None and edge.topic not in node.demand:
                node.stats.skipped += 1
                continue
            await self._claim(node)  # a producer queues for it meanwhile (FIFO)
            stage = node.stage
            assert isinstance(stage, Sink)
            try:
                await self._call(node, stage.consume, edge.dst_port, edge.topic, msg)
            finally:
                self._inline_done(node)
        node.finished = True

    async def _source_loop(self, node: Node) -> None:
        emit = lambda port, msg, _n=node.name: self._source_emit(_n, port, msg)  # noqa: E731
        while True:
            stage = node.stage
            assert isinstance(stage, Source)
            try:
                await stage.run(emit)
                break
            except asyncio.CancelledError:
                raise
            except Exception as exc:
                await self._recover(node, exc)
        node.finished = True
        self._send_eos(node)

    def _send_eos(self, node: Node) -> None:
        for edges in node.out.values():
            for e in edges:
                e.put_eos()

    def _start_task(self, node: Node) -> None:
        loop = {"source": self._source_loop, "transform": self._transform_loop, "sink": self._sink_loop}[node.kind]
        node.task = asyncio.create_task(loop(node), name=f"bioai2d:{node.name}")

    # -------------------------------------------------------------- lifecycle

    async def start(self) -> None:
        if not self.nodes:
            self.build()
        for n in self.nodes.values():
            if isinstance(n.stage, Sink):
                await n.stage.start()
        for n in self.nodes.values():
            self._start_task(n)
        self._recompute_demand()
        self.report("", "started", nodes=list(self.nodes))

    async def wait(self) -> None:
        """Until every non-source task ended (sources exhausted and the graph drained)."""
        tasks = [n.task for n in self.nodes.values() if n.task is not None]
        while True:
            tasks = [n.task for n in self.nodes.values() if n.task is not None and n.kind != "source"]
            if all(t.done() for t in tasks):
                break
            await asyncio.wait(tasks, return_when=asyncio.ALL_COMPLETED)
        if self.fatal is not None:
            raise self.fatal
        for n in self.nodes.values():
            if n.task is not None and n.task.done() and not n.task.cancelled() and n.task.exception():
                raise n.task.exception()  # type: ignore[misc]

    async def run(self) -> None:
        """Start, then run until the sources are exhausted and everything drained."""
        await self.start()
        try:
            await self.wait()
        finally:
            await self.stop()

    async def stop(self) -> None:
        """Stop the sources, drain what is queued, stop the sinks. Idempotent."""
        if self._stopping:
            return
        self._stopping = True
        self.gate.set()
        for n in self.nodes.values():
            if n.kind == "source" and n.task is not None and not n.task.done():
                n.task.cancel()
                await _quietly(n.task)
                if not n.finished:
                    n.finished = True
                    self._send_eos(n)
        rest = [n.task for n in self.nodes.values() if n.task is not None and not n.task.done()]
        if rest:
            done, not_done = await asyncio.wait(rest, timeout=self.config.runtime.drain_timeout)
            for t in not_done:
                t.cancel()
            for t in not_done:
                await _quietly(t)
            if not_done:
                log.warning("drain timed out; %d stage(s) cancelled", len(not_done))
        for n in self.nodes.values():
            if isinstance(n.stage, Sink):
                await _quietly(n.stage.stop())
        self.report("", "stopped")

    # ---------------------------------------------------------------- reload

    async def _quiesce(self) -> bool:
        """Close the gate and wait until no message is queued or being processed."""
        self.gate.clear()
        try:
            await asyncio.wait_for(self._quiet.wait(), self.config.runtime.drain_timeout)
        except asyncio.TimeoutError:
            return False
        return True

    async def reload(self, new: GraphConfig) -> bool:
        """Hot-swap to ``new``: replace only the changed stages, at a block boundary.

        Unchanged stages keep their instance; a changed stage of the same plugin
        receives its predecessor's state. Nothing queued is lost or duplicated,
        because the swap waits until the graph is drained with the sources held
        at the gate. Returns False (and reports) if the new graph cannot start;
        the old one then keeps running.
        """
        async with self._reload_lock:
            if self._stopping:
                return False
            if not await self._quiesce():
                self.gate.set()
                self.report("", "reload_failed", error="the graph did not drain in time")
                return False
            try:
                return await self._swap(new)
            finally:
                self.gate.set()

    async def _swap(self, new: GraphConfig) -> bool:
        keep, changed, added = [], [], []
        fresh: dict[str, Stage] = {}
        # A new sensor profile changes what every source and transform derived
        # from it (the simulator's physics, the locator's film): rebuild those.
        # Sinks only do I/O: they keep running (clients stay connected) and
        # find the new profile on their ctx.
        reprofile = new.profile != self.config.profile
        try:
            for name in new.order:
                spec = new.nodes[name]
                old = self.nodes.get(name)
                if old is not None and old.spec.same_as(spec) and not (reprofile and old.kind != "sink"):
                    keep.append(name)
                    continue
                stage = self._make_stage(spec, new)
                if old is not None and old.spec.cls is spec.cls:
                    stage.restore(old.stage.state())
                fresh[name] = stage
                (changed if old is not None else added).append(name)
        except (UserError, Exception) as exc:
            self.report("", "reload_failed", error=str(exc))
            return False
        removed = [n for n in self.nodes if n not in new.nodes]
        old_edges = sorted(e.key() for e in self.config.edges)
        new_edges = sorted(e.key() for e in new.edges)
        if not fresh and not removed and old_edges == new_edges:
            self.config = new  # runtime options may have changed; nothing to swap
            self._plan_fusion()  # (drained: nothing is inline now)
            self.report("", "reload", changed=[], added=[], removed=[])
            return True

        # Idle now: stop tasks (all blocked in inbox.get or at the gate) that will be rebuilt.
        for name, node in self.nodes.items():
            if node.task is None:
                continue
            if node.kind == "source" and name in keep and not node.finished:
                continue  # keeps running: its emit looks its node up by name
            node.task.cancel()
            await _quietly(node.task)
        for name in removed + changed:
            st = self.nodes[name].stage
            if isinstance(st, Sink):
                await _quietly(st.stop())

        old_nodes = self.nodes
        self.config = new
        self.nodes = {}
        for name in new.order:
            if name in keep:
                node = old_nodes[name]
                node.spec = new.nodes[name]
                # A kept sink may have been rewired: it reads its topics from ctx.
                node.stage.ctx.topics[:] = _wired_topics(new, name)
                if reprofile:
                    node.stage.ctx.profile = _make_ctx_profile(new)
            else:
                node = Node(name, new.nodes[name], fresh[name])
            self.nodes[name] = node
        self._wire(new.edges)
        for name in changed + added:
            st = self.nodes[name].stage
            if isinstance(st, Sink):
                await st.start()
        for name, node in self.nodes.items():
            if node.kind == "source" and name in keep and node.task is not None and not node.task.done():
                continue
            if node.kind == "source" and name in keep and node.finished:
                self._send_eos(node)
                continue
            self._start_task(node)
        self._recompute_demand()
        self.report("", "reload", changed=changed, added=added, removed=removed)
        return True


def _booked(node: Node, dt: float, count: bool = True) -> None:
    """A stage call that returned normally: its time (and, unless a flush, the call) in the node's stats."""
    if count:
        node.stats.calls += 1
        node.latency.observe(dt)
    node.stats.busy_s += dt
    node.failures = 0


def _make_ctx_profile(config: GraphConfig) -> Any:
    """The profile a stage of ``config`` sees: its ``sensor:``, else the packaged default."""
    from ..sensor.profile import default_profile

    return config.profile if config.profile is not None else default_profile()


def _wired_topics(config: GraphConfig, node: str) -> list[str]:
    """The topics wired into ``node``, in config order, without repeats."""
    topics: list[str] = []
    for e in config.in_edges(node):
        if e.topic not in topics:
            topics.append(e.topic)
    return topics


async def _quietly(aw: Any) -> None:
    try:
        await aw
    except (asyncio.CancelledError, Exception):
        pass
