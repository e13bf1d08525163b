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

Security (docs/websocket.md, "Security"): loopback by default, and bound to
anything else the sink refuses to start without a token; with a token every
client authenticates, by an ``Authorization: Bearer`` header at the handshake
or by an ``auth`` first message within ``auth_timeout``; optional allowed
origins; each client's messages pass a token bucket (over the limit: one
error reply, then a 1008 close if it keeps on); limits on message size,
buffered frames and the write buffer are explicit params; optional TLS.
Whatever a client does, it can only cost its own connection: the signal path
(``consume``) never waits for any client.

Dashboard (``dashboard: true``, docs/dashboard.md): plain HTTP GETs on the same
port (requests without ``Upgrade: websocket``) are answered from a fixed table
of the files shipped in ``bioai2d/dashboard/`` (read once at ``prepare()``),
plus a generated ``config.json`` (the pad's size and electrodes, whether a
token is needed; never the token). A path is looked up in that table as it is,
so no request can reach any other file. The page is then an ordinary client of
the protocol below: it passes the same origin check and authenticates like any
browser, with an ``auth`` first message.
"""

from __future__ import annotations

import asyncio
import http
import itertools
import json
import logging
import os
import socket
import ssl
import weakref
from collections import deque
from pathlib import Path
from typing import Any, ClassVar

from pydantic import Field, SecretStr, model_validator
from websockets.asyncio.server import Server, ServerConnection, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

import bioai2d
from bioai2d import wsproto
from bioai2d.errors import ConfigError, Problem, UserError
from bioai2d.messages import Message, encode_event
from bioai2d.stage import Sink, StageContext, StageParams

CLOSE_GOING_AWAY = 1001
CLOSE_POLICY_VIOLATION = 1008
CLOSE_TRY_AGAIN_LATER = 1013

#: Protocol replies a client may have pending before we stop reading its requests.
_MAX_PENDING_REPLIES = 32

#: The dashboard's static files (package data) and the URL path they are served under.
DASHBOARD_DIR = Path(bioai2d.__file__).resolve().parent / "dashboard"
DASHBOARD_PATH = "/dashboard/"
_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".json": "application/json",
}
# The page loads nothing from elsewhere and talks only to the server it came
# from ('self' covers ws:// to the same host and port in CSP 3 browsers).
_STATIC_HEADERS = (
    ("Cache-Control", "no-cache"),
    ("X-Content-Type-Options", "nosniff"),
    ("Referrer-Policy", "no-referrer"),
    ("X-Frame-Options", "DENY"),
    ("Content-Security-Policy",
     "default-src 'self'; connect-src 'self'; img-src 'self' data:; frame-ancestors 'none'; base-uri 'none'; "
     "form-action 'none'"),
)


def _is_upgrade(request: Request) -> bool:
    """Whether a request asks for a websocket (anything else is a plain HTTP GET)."""
    return any("websocket" in v.lower() for v in request.headers.get_all("Upgrade"))


class _Client:
    """One connected client: its subscriptions, its outgoing FIFO and its counters."""

    __slots__ = (
        "id", "ws", "peer", "sub", "events", "control", "seq", "wake", "reply_room",
        "writer", "closing", "kicked", "sent", "dropped", "lag_since", "limiter", "ignored",
    )

    def __init__(self, cid: int, ws: ServerConnection, available: frozenset[str], queue: int,
                 limiter: wsproto.RateLimiter | None = None):
        self.id = cid
        self.ws = ws
        self.peer = _peer(ws)
        self.sub = wsproto.Subscription(available)
        self.limiter = limiter or wsproto.RateLimiter(0, 1)
        self.ignored = 0  # messages not handled because over the rate limit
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


def _peer(ws: ServerConnection) -> str:
    peer = ws.remote_address
    return f"{peer[0]}:{peer[1]}" if isinstance(peer, tuple) and len(peer) >= 2 else str(peer)


class WebsocketSink(Sink):
    """Serve events to websocket clients; each client chooses its topics at runtime."""

    description: ClassVar[str] = "websocket server publishing events with per-client subscriptions"
    inputs: ClassVar[dict[str, type[Message]]] = {"events": Message}
    outputs: ClassVar[dict[str, type[Message]]] = {}
    wants_status: ClassVar[bool] = True
    # consume() only queues frames (each client's writer task does the I/O):
    # the runtime may call it in the producer's task (bioai2d.stage.Sink.nonblocking).
    nonblocking: ClassVar[bool] = True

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
        # --- security (docs/websocket.md, "Security")
        token: SecretStr | None = Field(
            None, description="shared secret clients must present; prefer token_env or token_file"
        )
        token_env: str | None = Field(None, min_length=1, description="environment variable holding the token")
        token_file: str | None = Field(
            None, min_length=1,
            description="file holding the token (relative to the config; ${VAR}s expanded, "
                        "e.g. ${CREDENTIALS_DIRECTORY}/ws.token)",
        )
        auth_timeout: float = Field(
            5.0, gt=0, le=60, description="seconds a client without an Authorization header has to send its auth message"
        )
        allowed_origins: list[str] | None = Field(
            None, description="browser Origins accepted (shell patterns, e.g. https://*.example.org); null = any"
        )
        max_queue: int = Field(16, ge=1, description="client frames buffered before the server stops reading that client")
        write_limit: int = Field(
            32768, ge=1024, description="bytes buffered towards a client before its writer waits (its queue then fills)"
        )
        send_buffer: int = Field(
            65536, ge=0,
            description="kernel send buffer per client (SO_SNDBUF), bytes; bounds what a client that never reads "
                        "holds (autotuning lets it reach megabytes); 0 = the OS default",
        )
        rate_limit: float = Field(
            20.0, ge=0, allow_inf_nan=False, description="client messages per second (token bucket); 0 = unlimited"
        )
        rate_burst: int = Field(40, ge=1, description="client messages allowed in a burst above rate_limit")
        handshake_timeout: float = Field(10.0, gt=0, description="seconds a client has to complete the opening handshake")
        dashboard: bool = Field(
            False, description="also serve the dashboard page (GET /dashboard/) on this port; docs/dashboard.md"
        )
        certfile: str | None = Field(None, min_length=1, description="TLS certificate chain (PEM): serve wss://")
        keyfile: str | None = Field(None, min_length=1, description="TLS private key (PEM), if not in certfile")

        @model_validator(mode="after")
        def _one_token_source(self) -> "WebsocketSink.Params":
            given = [n for n in ("token", "token_env", "token_file") if getattr(self, n) is not None]
            if len(given) > 1:
                raise ValueError(f"give the token one way only, not {' and '.join(given)}")
            if self.keyfile is not None and self.certfile is None:
                raise ValueError("keyfile needs certfile")
            return self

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
        self.auth_failures = 0  # bad/missing tokens, auth timeouts
        self.origin_rejected = 0
        self.rate_limited = 0  # messages ignored over the rate limit (all clients)
        self.rate_kicked = 0  # clients closed for flooding
        self.address: tuple[str, int] | None = None
        self.scheme = "ws"
        self._token: str | None = None
        self._ssl: ssl.SSLContext | None = None
        self._authed: weakref.WeakSet[ServerConnection] = weakref.WeakSet()  # by header, at the handshake
        self._pending: set[ServerConnection] = set()  # connected, not yet authenticated
        self._last_report: dict[str, tuple[float, int]] = {}  # throttled reports: kind -> (time, suppressed)
        self._static: dict[str, tuple[bytes, str]] | None = None  # URL path -> (body, content type)
        self.http_served = 0  # dashboard GETs answered 200
        self.http_refused = 0  # dashboard GETs answered 404

    # ------------------------------------------------------------ lifecycle

    def prepare(self) -> None:
        p = self.params
        node = self.ctx.node
        if self._port_path is not None and not self._port_path.parent.is_dir():
            raise UserError(
                f"{node}: port_file {p.port_file!r}: folder {self._port_path.parent} does not exist"
            )
        self._token = self._read_token()
        if self._token is None and not wsproto.is_loopback(p.host):
            raise UserError(
                f"{node}: host {p.host!r} is not a loopback address, so clients must authenticate: "
                "set token_env or token_file (or token) on this node, or bind 127.0.0.1"
            )
        if self._token is not None and len(self._token) < 16:
            self.ctx.log.warning("%s: the websocket token is short (%d characters); use 16 or more random ones",
                                 node, len(self._token))
        self._ssl = self._tls_context()
        self.scheme = "wss" if self._ssl is not None else "ws"
        self._static = self._load_dashboard() if p.dashboard else None
        if self._token is not None and self._ssl is None and not wsproto.is_loopback(p.host):
            self.ctx.log.warning("%s: serving on %s without TLS: tokens and events travel in clear text "
                                 "(set certfile/keyfile, or keep the network trusted)", node, p.host)

    def _read_token(self) -> str | None:
        p = self.params
        node = self.ctx.node
        if p.token is not None:
            token = p.token.get_secret_value().strip()
            where = "token"
        elif p.token_env is not None:
            token = os.environ.get(p.token_env, "").strip()
            where = f"token_env: environment variable {p.token_env}"
            if not token:
                raise UserError(f"{node}: {where} is not set or empty")
        elif p.token_file is not None:
            raw = os.path.expandvars(p.token_file)
            if "$" in raw:
                raise UserError(f"{node}: token_file {p.token_file!r}: a variable in it is not set")
            path = self.ctx.resolve(raw)
            try:
                token = path.read_text(encoding="utf-8").strip()
            except (OSError, UnicodeDecodeError) as exc:
                raise UserError.at(path, 0, f"{node}: cannot read the token file: {getattr(exc, 'strerror', None) or exc}") from None
            where = f"token_file {path}"
        else:
            return None
        if not token:
            raise UserError(f"{node}: {where}: the token is empty")
        if any(ch.isspace() for ch in token) or not token.isprintable():
            raise UserError(f"{node}: {where}: the token must be one word of printable characters")
        return token

    def _load_dashboard(self) -> dict[str, tuple[bytes, str]]:
        """The table of everything the dashboard serves: read once, so a request never touches the disk."""
        files: dict[str, tuple[bytes, str]] = {}
        try:
            entries = sorted(DASHBOARD_DIR.iterdir())
        except OSError as exc:
            raise UserError(f"{self.ctx.node}: dashboard: cannot read {DASHBOARD_DIR}: {exc.strerror or exc}") from None
        for f in entries:
            ctype = _CONTENT_TYPES.get(f.suffix)
            if ctype is None or not f.is_file() or f.name.startswith("."):
                continue
            files[DASHBOARD_PATH + f.name] = (f.read_bytes(), ctype)
        index = files.get(DASHBOARD_PATH + "index.html")
        if index is None:
            raise UserError(f"{self.ctx.node}: dashboard: {DASHBOARD_DIR / 'index.html'} is missing "
                            "(is the package installed with its data files?)")
        files[DASHBOARD_PATH] = index
        prof = self.ctx.profile
        conf = {
            "protocol": bioai2d.PROTOCOL_VERSION,
            "auth": self._token is not None,
            "pad": {"width": float(prof.pad.width), "height": float(prof.pad.height)},
            "electrodes": [[float(x), float(y)] for x, y in prof.electrode_positions()],
        }
        files[DASHBOARD_PATH + "config.json"] = (json.dumps(conf).encode(), _CONTENT_TYPES[".json"])
        return files

    def _serve_static(self, connection: ServerConnection, request: Request) -> Response:
        """Answer a plain HTTP GET from the dashboard's table (the only files it can reach)."""
        path = request.path.split("?", 1)[0].split("#", 1)[0]
        if path in ("/", DASHBOARD_PATH.rstrip("/")):
            resp = connection.respond(http.HTTPStatus.FOUND, f"see {DASHBOARD_PATH}\n")
            resp.headers["Location"] = DASHBOARD_PATH
            return resp
        assert self._static is not None
        hit = self._static.get(path)
        if hit is None:
            self.http_refused += 1
            return connection.respond(http.HTTPStatus.NOT_FOUND, "not found\n")
        body, ctype = hit
        self.http_served += 1
        headers = Headers([("Content-Type", ctype), ("Content-Length", str(len(body))), *_STATIC_HEADERS])
        return Response(http.HTTPStatus.OK.value, "OK", headers, body)

    def _tls_context(self) -> ssl.SSLContext | None:
        p = self.params
        if p.certfile is None:
            return None
        cert = self.ctx.resolve(os.path.expandvars(p.certfile))
        key = self.ctx.resolve(os.path.expandvars(p.keyfile)) if p.keyfile else None
        ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER)
        ctx.minimum_version = ssl.TLSVersion.TLSv1_2
        try:
            ctx.load_cert_chain(cert, key)
        except FileNotFoundError as exc:
            raise ConfigError(Problem(str(exc.filename or cert), 0, f"{self.ctx.node}: no such TLS file")) from None
        except (OSError, ssl.SSLError) as exc:
            raise ConfigError(Problem(str(cert), 0, f"{self.ctx.node}: cannot load the TLS certificate/key: {exc}")) from None
        return ctx

    async def start(self) -> None:
        p = self.params
        self._stopping = False
        # websockets logs every connection at INFO: a port scanner would fill the
        # journal. Our own status events report connections; keep its warnings.
        wire = logging.getLogger(f"bioai2d.{self.ctx.node}.websockets")
        if wire.level == logging.NOTSET:
            wire.setLevel(logging.WARNING)
        try:
            self._server = await serve(
                self._handle,
                p.host,
                p.port,
                process_request=self._check_request,
                compression=None,  # permessage-deflate off: small frames, and no zip bombs
                max_size=p.max_message,
                max_queue=p.max_queue,
                write_limit=p.write_limit,
                open_timeout=p.handshake_timeout,
                close_timeout=p.close_timeout,
                ssl=self._ssl,
                logger=wire,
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
            "listening", host=p.host, port=port, addresses=[f"{n[0]}:{n[1]}" for n in names],
            tls=self._ssl is not None, auth=self._token is not None,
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
        closing += [self._close_ws(ws, CLOSE_GOING_AWAY, "server shutting down") for ws in list(self._pending)]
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

    def _check_request(self, connection: ServerConnection, request: Request) -> Response | None:
        """The opening handshake: origin, then the Authorization header if there is one.

        With the dashboard on, a plain HTTP GET (no ``Upgrade: websocket``) is a page request instead.
        """
        if self._static is not None and not _is_upgrade(request):
            return self._serve_static(connection, request)
        headers = request.headers
        origins = headers.get_all("Origin")
        if len(origins) > 1 or not wsproto.origin_allowed(origins[0] if origins else None, self.params.allowed_origins):
            self.origin_rejected += 1
            self._report_throttled("client_rejected", reason="origin not allowed", peer=_peer(connection),
                                   origin=(origins[0] if origins else "")[:200])
            return connection.respond(http.HTTPStatus.FORBIDDEN, "origin not allowed\n")
        if self._token is None:
            return None
        auths = headers.get_all("Authorization")
        if not auths:
            return None  # a browser: it authenticates with its first message
        token = wsproto.bearer_token(auths[0]) if len(auths) == 1 else None
        if token is None or not wsproto.token_ok(token, self._token):
            self.auth_failures += 1
            self._report_throttled("auth_failed", reason="bad Authorization header", peer=_peer(connection))
            resp = connection.respond(http.HTTPStatus.UNAUTHORIZED, "invalid credentials\n")
            resp.headers["WWW-Authenticate"] = 'Bearer realm="bioai2d"'
            return resp
        self._authed.add(connection)
        return None

    async def _authenticate(self, ws: ServerConnection) -> bool:
        """A client without the header: ``auth_required``, then its first message must be the token."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self.params.auth_timeout
        assert self._token is not None
        try:
            await asyncio.wait_for(ws.send(wsproto.encode(wsproto.auth_required())), self.params.auth_timeout)
            data = await asyncio.wait_for(ws.recv(), max(deadline - loop.time(), 0.001))
        except TimeoutError:
            verdict = wsproto.AuthResult(False, "authentication timeout")
        except ConnectionClosed:
            return False
        else:
            verdict = wsproto.check_auth(data, self._token)
            if verdict.ok:
                return True
        self.auth_failures += 1
        self._report_throttled("auth_failed", reason=verdict.reason, peer=_peer(ws))
        await self._close_ws(ws, CLOSE_POLICY_VIOLATION, verdict.reason)
        return False

    async def _close_ws(self, ws: ServerConnection, code: int, reason: str) -> None:
        """Close a connection that has no client record yet, bounded by ``close_timeout``."""
        try:
            await asyncio.wait_for(ws.close(code, reason), self.params.close_timeout)
        except Exception:  # TimeoutError, or anything: never let one connection fail the caller
            ws.transport.abort()

    def _report_throttled(self, kind: str, **detail: Any) -> None:
        """Report ``kind`` at most once per 10 s (a flood of bad clients must not flood ``status``)."""
        now = asyncio.get_running_loop().time()
        last, suppressed = self._last_report.get(kind, (-1e9, 0))
        if now - last < 10.0:
            self._last_report[kind] = (last, suppressed + 1)
            return
        self._last_report[kind] = (now, 0)
        self.ctx.report(kind, suppressed=suppressed, **detail)

    async def _handle(self, ws: ServerConnection) -> None:
        if self._stopping:
            await ws.close(CLOSE_GOING_AWAY, "server shutting down")
            return
        if len(self._clients) + len(self._pending) >= self.params.max_clients:
            self.refused += 1
            await self._close_ws(ws, CLOSE_TRY_AGAIN_LATER, f"too many clients (max {self.params.max_clients})")
            return
        if self._token is not None and ws not in self._authed:
            self._pending.add(ws)
            try:
                if not await self._authenticate(ws):
                    return
            finally:
                self._pending.discard(ws)
            if self._stopping:
                await self._close_ws(ws, CLOSE_GOING_AWAY, "server shutting down")
                return
        # The topics are read at each connection (not frozen at __init__), so a
        # runtime that rewires this sink in place is followed by new clients.
        available = frozenset(self.ctx.topics) | {wsproto.STATUS_TOPIC}
        p = self.params
        if p.send_buffer:
            sock = ws.transport.get_extra_info("socket")
            if sock is not None:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, p.send_buffer)
                except OSError:  # pragma: no cover - not a TCP socket
                    pass
        limiter = wsproto.RateLimiter(p.rate_limit, p.rate_burst, asyncio.get_running_loop().time())
        c = _Client(next(self._ids), ws, available, p.client_queue, limiter)
        self._clients[c.id] = c
        self.connections += 1
        c.push_reply(wsproto.encode(wsproto.hello(available)))
        c.writer = asyncio.get_running_loop().create_task(self._write(c), name=f"{self.ctx.node}-client-{c.id}")
        self.ctx.report("client_connected", client=c.id, peer=c.peer, clients=len(self._clients))
        self.ctx.demand_changed()
        try:
            # Keep reading until the connection is closed, even while we close
            # it: returning early would make websockets close it with 1000.
            loop = asyncio.get_running_loop()
            async for data in ws:
                if c.closing:
                    continue
                verdict = c.limiter.take(loop.time())
                if verdict != wsproto.OK:
                    c.ignored += 1
                    self.rate_limited += 1
                    if verdict == wsproto.WARN:
                        c.push_reply(wsproto.encode(wsproto.rate_limited(p.rate_limit, p.rate_burst)))
                    elif verdict == wsproto.CLOSE:
                        self._kick(c, loop.time(), reason="rate limit",
                                   close_reason="too many messages: rate limit exceeded")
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

    def _kick(self, c: _Client, now: float, reason: str = "too slow",
              close_reason: str = "client too slow: send queue overflowing") -> None:
        """Disconnect a client that could not keep up or would not slow down (1008), and report it."""
        if c.kicked or c.id not in self._clients:
            return
        c.kicked = True
        self.kicked += 1
        if reason == "rate limit":
            self.rate_kicked += 1
        lag = now - (c.lag_since if c.lag_since is not None else now)
        # Forget it at once, so that no more work is spent on it and demand follows.
        self._clients.pop(c.id, None)
        self._reindex()
        self.ctx.demand_changed()
        task = asyncio.get_running_loop().create_task(
            self._close_client(c, CLOSE_POLICY_VIOLATION, close_reason, flush=False)
        )
        self._closing_tasks.add(task)  # the loop only keeps weak references to tasks
        task.add_done_callback(self._closing_tasks.discard)
        self.ctx.report(
            "client_kicked",
            client=c.id,
            peer=c.peer,
            reason=reason,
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
            "auth_failures": self.auth_failures,
            "origin_rejected": self.origin_rejected,
            "rate_limited": self.rate_limited,
            "rate_kicked": self.rate_kicked,
            "http_served": self.http_served,
            "http_refused": self.http_refused,
            "per_client": [c.info() for c in self._clients.values()],
        }

    def metrics(self) -> dict[str, float]:
        s = self.stats()
        s.pop("per_client")
        s["pending_auth"] = len(self._pending)
        return s

    @property
    def clients(self) -> int:
        return len(self._clients)
