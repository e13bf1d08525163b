"""Websocket sink: publishes events to websocket clients, each with its own subscriptions.

The protocol itself (greeting, subscribe/unsubscribe, error replies) lives in
the I/O-free :mod:`bioai2d.wsproto`; this module is the asyncio shell around it
(``websockets.asyncio.server``). See ``docs/websocket.md``.

Flow of an event::

    consume(port, topic, msg)            (never awaits a client)
      -> nobody subscribes to topic?  return, nothing encoded
      -> frame = encode_event(msg, topic)          (once, whatever the number of clients)
      -> each subscribed client's bounded queue    (drop oldest when full, counted)
      -> that client's writer task -> websocket    (only this task waits for the client)

A client whose queue keeps overflowing for longer than ``max_lag`` seconds is
disconnected (close code 1008) and reported on ``status``. Protocol replies go
through the same per-client FIFO as events, so every event a client receives
after a ``subscribed`` reply matches the set in that reply; replies are never
dropped, and a client that sends requests without reading its replies is
simply not read from until it does (its own back-pressure, nobody else's).
"""

from __future__ import annotations

import asyncio
import itertools
import os
from collections import deque
from typing import Any, ClassVar

from pydantic import Field
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.exceptions import ConnectionClosed

from bioai2d import wsproto
from bioai2d.errors import UserError
from bioai2d.messages import Message, encode_event
from bioai2d.stage import Sink, StageContext, StageParams

CLOSE_GOING_AWAY = 1001
CLOSE_POLICY_VIOLATION = 1008
CLOSE_TRY_AGAIN_LATER = 1013

#: Protocol replies a client may have pending before we stop reading its requests.
_MAX_PENDING_REPLIES = 32


class _Client:
    """One connected client: its subscriptions, its outgoing FIFO and its counters."""

    __slots__ = (
        "id", "ws", "peer", "sub", "events", "control", "seq", "wake", "reply_room",
        "writer", "closing", "kicked", "sent", "dropped", "lag_since",
    )

    def __init__(self, cid: int, ws: ServerConnection, available: frozenset[str], queue: int):
        self.id = cid
        self.ws = ws
        peer = ws.remote_address
        self.peer = f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else str(peer)
        self.sub = wsproto.Subscription(available)
        # Two FIFOs merged by sequence number: events may be dropped (oldest
        # first), replies never are; the writer sends whichever is older.
        self.events: deque[tuple[int, str]] = deque(maxlen=queue)
        self.control: deque[tuple[int, str]] = deque()
        self.seq = itertools.count()
        self.wake = asyncio.Event()
        self.reply_room = asyncio.Event()
        self.reply_room.set()
        self.writer: asyncio.Task[None] | None = None
        self.closing = False
        self.kicked = False
        self.sent = 0  # frames sent (events and replies)
        self.dropped = 0  # events dropped because the queue was full
        self.lag_since: float | None = None  # loop time of the first drop since the queue last emptied

    def push_event(self, frame: str, now: float) -> None:
        if len(self.events) == self.events.maxlen:
            self.dropped += 1  # the deque drops the oldest on append
            if self.lag_since is None:
                self.lag_since = now
        self.events.append((next(self.seq), frame))
        self.wake.set()

    def push_reply(self, frame: str) -> None:
        self.control.append((next(self.seq), frame))
        if len(self.control) >= _MAX_PENDING_REPLIES:
            self.reply_room.clear()
        self.wake.set()

    def pop(self) -> str | None:
        ev, ctl = self.events, self.control
        if ctl and (not ev or ctl[0][0] < ev[0][0]):
            frame = ctl.popleft()[1]
            if len(ctl) < _MAX_PENDING_REPLIES:
                self.reply_room.set()
            return frame
        if ev:
            return ev.popleft()[1]
        return None

    @property
    def queued(self) -> int:
        return len(self.events) + len(self.control)

    def info(self) -> dict[str, Any]:
        return {
            "id": self.id,
            "peer": self.peer,
            "topics": sorted(self.sub.topics),
            "sent": self.sent,
            "dropped": self.dropped,
            "queued": self.queued,
        }


class WebsocketSink(Sink):
    """Serve events to websocket clients; each client chooses its topics at runtime."""

    description: ClassVar[str] = "websocket server publishing events with per-client subscriptions"
    inputs: ClassVar[dict[str, type[Message]]] = {"events": Message}
    outputs: ClassVar[dict[str, type[Message]]] = {}
    wants_status: ClassVar[bool] = True

    class Params(StageParams):
        host: str = Field("127.0.0.1", description="address to bind; the default is loopback only")
        port: int = Field(8765, ge=0, le=65535, description="TCP port; 0 picks a free one")
        port_file: str | None = Field(
            None, description="write the bound port number to this file after start (relative to the config)"
        )
        client_queue: int = Field(256, ge=1, description="frames queued per client before the oldest are dropped")
        max_lag: float = Field(
            5.0, ge=0, description="seconds a client may keep overflowing its queue before it is disconnected"
        )
        max_message: int = Field(65536, ge=256, description="largest client message in bytes")
        max_clients: int = Field(64, ge=1, description="further clients are refused with close code 1013")
        close_timeout: float = Field(
            2.0, gt=0, description="seconds stop() gives each client to take its last frames and close"
        )

    params: "WebsocketSink.Params"

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self._server: Server | None = None
        self._watchdog: asyncio.Task[None] | None = None
        self._clients: dict[int, _Client] = {}
        self._index: dict[str, tuple[_Client, ...]] = {}  # topic -> subscribed clients
        self._ids = itertools.count(1)
        self._stopping = False
        self._closing_tasks: set[asyncio.Task[None]] = set()  # closes of kicked clients
        self._port_path = None if self.params.port_file is None else ctx.resolve(self.params.port_file)
        # Cumulative counters (over every client, connected or gone).
        self.connections = 0
        self.frames_sent = 0
        self.frames_dropped = 0
        self.kicked = 0
        self.refused = 0
        self.encode_errors = 0
        self.address: tuple[str, int] | None = None

    # ------------------------------------------------------------ lifecycle

    def prepare(self) -> None:
        if self._port_path is not None and not self._port_path.parent.is_dir():
            raise UserError(
                f"{self.ctx.node}: port_file {self.params.port_file!r}: folder {self._port_path.parent} does not exist"
            )

    async def start(self) -> None:
        p = self.params
        self._stopping = False
        try:
            self._server = await serve(
                self._handle,
                p.host,
                p.port,
                compression=None,
                max_size=p.max_message,
                close_timeout=p.close_timeout,
            )
        except OSError as exc:
            raise UserError(f"{self.ctx.node}: cannot listen on {p.host}:{p.port}: {exc.strerror or exc}") from exc
        names = [s.getsockname() for s in self._server.sockets]
        port = names[0][1] if names else p.port
        self.address = (p.host, port)
        if self._port_path is not None:
            tmp = self._port_path.with_name(self._port_path.name + ".tmp")
            tmp.write_text(f"{port}\n")
            os.replace(tmp, self._port_path)
        self._watchdog = asyncio.get_running_loop().create_task(self._watch_lag())
        self.ctx.report(
            "listening", host=p.host, port=port, addresses=[f"{n[0]}:{n[1]}" for n in names]
        )

    async def stop(self) -> None:
        """Send the clients their queued frames, close them with 1001, stop the server."""
        server, self._server = self._server, None
        if server is None:
            return
        self._stopping = True
        if self._watchdog is not None:
            self._watchdog.cancel()
            self._watchdog = None
        server.close(close_connections=False)  # stop accepting; we close the clients ourselves
        clients = list(self._clients.values())
        closing = [self._close_client(c, CLOSE_GOING_AWAY, "server shutting down", flush=True) for c in clients]
        closing += list(self._closing_tasks)  # kicked clients still closing (bounded by close_timeout too)
        if closing:
            await asyncio.gather(*closing)
        try:
            await asyncio.wait_for(server.wait_closed(), self.params.close_timeout + 1.0)
        except TimeoutError:  # pragma: no cover - every connection was closed or aborted above
            self.ctx.log.warning("%s: websocket server did not close in time", self.ctx.node)
        if self._port_path is not None:
            try:
                self._port_path.unlink(missing_ok=True)
            except OSError:  # pragma: no cover
                pass

    # --------------------------------------------------------- signal path

    async def consume(self, port: str, topic: str, msg: Message) -> None:
        self._offer(topic, msg)

    def publish_status(self, msg: Message) -> None:
        self._offer(wsproto.STATUS_TOPIC, msg)

    def demand(self) -> set[str] | None:
        wanted: set[str] = set()
        for c in self._clients.values():
            wanted |= c.sub.topics
        return wanted & set(self.ctx.topics)

    def _offer(self, topic: str, msg: Message) -> None:
        """Queue ``msg`` for every client subscribed to ``topic``; never waits."""
        targets = self._index.get(topic)
        if not targets:
            return
        try:
            frame = encode_event(msg, topic)
        except (ValueError, TypeError) as exc:  # e.g. a NaN in a status detail
            self.encode_errors += 1
            self.ctx.log.warning("%s: cannot encode a %s event: %s", self.ctx.node, topic, exc)
            return
        now = asyncio.get_running_loop().time()
        max_lag = self.params.max_lag
        too_slow: list[_Client] = []
        for c in targets:
            before = c.dropped
            c.push_event(frame, now)
            if c.dropped != before:
                self.frames_dropped += 1
                if now - c.lag_since >= max_lag:  # type: ignore[operator]
                    too_slow.append(c)
        for c in too_slow:
            self._kick(c, now)

    # ------------------------------------------------------------- clients

    async def _handle(self, ws: ServerConnection) -> None:
        if self._stopping:
            await ws.close(CLOSE_GOING_AWAY, "server shutting down")
            return
        if len(self._clients) >= self.params.max_clients:
            self.refused += 1
            await ws.close(CLOSE_TRY_AGAIN_LATER, f"too many clients (max {self.params.max_clients})")
            return
        # The topics are read at each connection (not frozen at __init__), so a
        # runtime that rewires this sink in place is followed by new clients.
        available = frozenset(self.ctx.topics) | {wsproto.STATUS_TOPIC}
        c = _Client(next(self._ids), ws, available, self.params.client_queue)
        self._clients[c.id] = c
        self.connections += 1
        c.push_reply(wsproto.encode(wsproto.hello(available)))
        c.writer = asyncio.get_running_loop().create_task(self._write(c), name=f"{self.ctx.node}-client-{c.id}")
        self.ctx.report("client_connected", client=c.id, peer=c.peer, clients=len(self._clients))
        self.ctx.demand_changed()
        try:
            # Keep reading until the connection is closed, even while we close
            # it: returning early would make websockets close it with 1000.
            async for data in ws:
                if c.closing:
                    continue
                outcome = wsproto.handle_message(c.sub, data)
                for reply in outcome.replies:
                    c.push_reply(wsproto.encode(reply))
                if outcome.changed and c.id in self._clients:
                    self._reindex()
                    self.ctx.demand_changed()
                if not c.reply_room.is_set():
                    await c.reply_room.wait()  # stop reading until the client reads its replies
        except ConnectionClosed:
            pass
        finally:
            if not c.closing:
                # The client went away (or broke the protocol); let its writer end.
                c.closing = True
                c.wake.set()
            await self._forget(c)
            if c.writer is not None and not c.writer.done():
                try:
                    await asyncio.wait_for(asyncio.shield(c.writer), self.params.close_timeout)
                except TimeoutError:
                    c.writer.cancel()
            if not c.kicked:
                self.ctx.report(
                    "client_disconnected",
                    client=c.id,
                    peer=c.peer,
                    code=ws.close_code,
                    sent=c.sent,
                    dropped=c.dropped,
                    clients=len(self._clients),
                )

    async def _write(self, c: _Client) -> None:
        """The only task that waits for this client: send its frames in order."""
        ws = c.ws
        try:
            while True:
                frame = c.pop()
                if frame is None:
                    c.lag_since = None  # caught up
                    if c.closing:
                        return
                    c.wake.clear()
                    await c.wake.wait()
                    continue
                await ws.send(frame)
                c.sent += 1
                self.frames_sent += 1
        except ConnectionClosed:
            pass
        except Exception:  # pragma: no cover - a bug; never take the sink down for one client
            self.ctx.log.exception("%s: writer for client %s failed", self.ctx.node, c.id)
            ws.transport.abort()
        finally:
            c.closing = True
            c.reply_room.set()  # release a reader waiting for reply room

    async def _forget(self, c: _Client) -> None:
        if self._clients.pop(c.id, None) is not None:
            if c.sub.topics:
                self._reindex()
            self.ctx.demand_changed()

    def _reindex(self) -> None:
        index: dict[str, list[_Client]] = {}
        for c in self._clients.values():
            for t in c.sub.topics:
                index.setdefault(t, []).append(c)
        self._index = {t: tuple(cs) for t, cs in index.items()}

    def _kick(self, c: _Client, now: float) -> None:
        """Disconnect a client that could not keep up (1008), and report it."""
        if c.kicked or c.id not in self._clients:
            return
        c.kicked = True
        self.kicked += 1
        lag = now - (c.lag_since if c.lag_since is not None else now)
        # Forget it at once, so that no more work is spent on it and demand follows.
        self._clients.pop(c.id, None)
        self._reindex()
        self.ctx.demand_changed()
        task = asyncio.get_running_loop().create_task(
            self._close_client(c, CLOSE_POLICY_VIOLATION, "client too slow: send queue overflowing", flush=False)
        )
        self._closing_tasks.add(task)  # the loop only keeps weak references to tasks
        task.add_done_callback(self._closing_tasks.discard)
        self.ctx.report(
            "client_kicked",
            client=c.id,
            peer=c.peer,
            reason="too slow",
            lag=round(lag, 3),
            dropped=c.dropped,
            sent=c.sent,
            clients=len(self._clients),
        )

    async def _close_client(self, c: _Client, code: int, reason: str, *, flush: bool) -> None:
        """Close one client, bounded by ``close_timeout``; abort its TCP connection past that."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.params.close_timeout
        c.closing = True
        if not flush:
            c.events.clear()
            c.control.clear()
        c.wake.set()
        c.reply_room.set()
        writer = c.writer
        if writer is not None and not writer.done():
            if flush:
                try:
                    await asyncio.wait_for(asyncio.shield(writer), max(deadline - loop.time(), 0.001))
                except TimeoutError:
                    pass
            writer.cancel()
        try:
            # close() waits for the client to take the buffered data, which a
            # stuck client never does: bound it and abort past the deadline.
            await asyncio.wait_for(c.ws.close(code, reason), max(deadline - loop.time(), 0.001))
        except TimeoutError:
            c.ws.transport.abort()
        except Exception:  # pragma: no cover - closing must never fail the caller
            c.ws.transport.abort()

    async def _watch_lag(self) -> None:
        """Disconnect clients that stay behind even when no new frames arrive."""
        max_lag = self.params.max_lag
        period = min(max(max_lag / 2, 0.05), 1.0)
        loop = asyncio.get_running_loop()
        while True:
            await asyncio.sleep(period)
            now = loop.time()
            for c in list(self._clients.values()):
                if c.lag_since is not None and c.events and now - c.lag_since >= max_lag:
                    self._kick(c, now)

    # ------------------------------------------------------------- counters

    def stats(self) -> dict[str, Any]:
        """Counters for status reporting: totals over the sink's life, and per client."""
        return {
            "clients": len(self._clients),
            "connections": self.connections,
            "frames_sent": self.frames_sent,
            "frames_dropped": self.frames_dropped,
            "kicked": self.kicked,
            "refused": self.refused,
            "encode_errors": self.encode_errors,
            "per_client": [c.info() for c in self._clients.values()],
        }

    @property
    def clients(self) -> int:
        return len(self._clients)
