"""The websocket sink, with real websockets clients on 127.0.0.1 (ephemeral ports)."""

from __future__ import annotations

import asyncio
import json
import socket
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
import pytest
from pydantic import ValidationError
from websockets.asyncio.client import ClientConnection, connect
from websockets.client import ClientProtocol
from websockets.exceptions import ConnectionClosed
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.uri import parse_uri

from bioai2d import PROTOCOL_VERSION
from bioai2d.errors import UserError
from bioai2d.messages import Message, SampleBlock, Spike, Status, Touch, encode_event
from bioai2d_plugins.websocket import WebsocketSink
from ws_harness import Harness

TIMEOUT = 10.0  # generous bound on any single wait; never a pass/fail threshold


async def recv_json(ws: ClientConnection) -> dict[str, Any]:
    return json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))


async def request(ws: ClientConnection, obj: Any) -> dict[str, Any]:
    await ws.send(obj if isinstance(obj, str) else json.dumps(obj))
    return await recv_json(ws)


async def client(h: Harness, *topics: str, **kw: Any) -> ClientConnection:
    """A connected client that has read its greeting (and subscribed to ``topics``)."""
    ws = await asyncio.wait_for(connect(h.url, **kw), TIMEOUT)
    hello = await recv_json(ws)
    assert hello["op"] == "hello"
    if topics:
        reply = await request(ws, {"op": "subscribe", "topics": list(topics)})
        assert reply["op"] == "subscribed" and set(topics) <= set(reply["topics"])
    return ws


async def eventually(cond, what: str) -> None:
    """Wait (bounded) until ``cond()`` holds."""

    async def poll():
        while not cond():
            await asyncio.sleep(0.005)

    try:
        await asyncio.wait_for(poll(), TIMEOUT)
    except TimeoutError:
        pytest.fail(f"timed out waiting for {what}")


def nonblocking(coro) -> None:
    """Run a coroutine that must complete without ever suspending (consume never waits)."""
    try:
        coro.send(None)
    except StopIteration:
        return
    coro.close()
    pytest.fail("consume() suspended: it must never wait for a client")


def touch(i: int) -> Touch:
    return Touch(index=i, rate=1000.0, x=10.0 + i, y=20.0, force=0.5, sigma=1.0, snr=30.0)


def spike(i: int) -> Spike:
    return Spike(index=i, rate=1000.0, amplitudes=(0.1, 0.2, 0.3, 0.4), snr=12.0)


def emit(h: Harness, topic: str, msg: Message) -> None:
    nonblocking(h.sink.consume("events", topic, msg))


# ---------------------------------------------------------------- basics


def test_default_params_bind_loopback_only():
    p = WebsocketSink.Params()
    assert p.host == "127.0.0.1"
    assert p.port == 8765 and p.client_queue == 256 and p.max_message == 65536 and p.port_file is None
    with pytest.raises(ValidationError):
        WebsocketSink.Params(hots="0.0.0.0")
    with pytest.raises(ValidationError):
        WebsocketSink.Params(client_queue=0)
    assert WebsocketSink.inputs == {"events": Message} and WebsocketSink.outputs == {}
    assert WebsocketSink.wants_status


async def test_listens_on_loopback_by_default_and_reports_it(make_sink):
    h = await make_sink()  # only port=0 given
    assert [s.getsockname()[0] for s in h.sink._server.sockets] == ["127.0.0.1"]
    listening = [d for k, d in h.reports if k == "listening"]
    assert listening == [{"host": "127.0.0.1", "port": h.port, "addresses": [f"127.0.0.1:{h.port}"],
                          "tls": False, "auth": False}]
    assert h.port != 0


async def test_greeting(make_sink):
    h = await make_sink()
    async with connect(h.url) as ws:
        hello = await recv_json(ws)
        assert hello == {"op": "hello", "protocol": PROTOCOL_VERSION, "topics": ["spike", "status", "touch"]}


async def test_port_file_is_written_relative_to_the_config_and_removed_at_stop(make_sink, tmp_path):
    with pytest.raises(UserError, match="does not exist"):
        await make_sink(start=False, port_file="run/ws.port")
    (tmp_path / "run").mkdir()
    h = await make_sink(port_file="run/ws.port")
    written = int((tmp_path / "run" / "ws.port").read_text())
    assert written == h.port
    async with connect(f"ws://127.0.0.1:{written}/") as ws:
        assert (await recv_json(ws))["op"] == "hello"
    await asyncio.wait_for(h.sink.stop(), 30)
    assert not (tmp_path / "run" / "ws.port").exists()


async def test_a_busy_port_is_a_user_error(make_sink):
    h = await make_sink()
    other = await make_sink(start=False, port=h.port)
    with pytest.raises(UserError, match=f"cannot listen on 127.0.0.1:{h.port}"):
        await other.sink.start()


# ---------------------------------------------------------- subscriptions


async def test_subscribed_topics_arrive_and_others_do_not(make_sink):
    h = await make_sink()
    async with connect(h.url) as ws:
        await recv_json(ws)
        assert await request(ws, {"op": "subscribe", "topics": ["touch"]}) == {"op": "subscribed", "topics": ["touch"]}
        emit(h, "spike", spike(1))
        emit(h, "touch", touch(2))
        emit(h, "spike", spike(3))
        emit(h, "touch", touch(4))
        # Frames are FIFO per client, so a spike would have come before these touches.
        first, second = await recv_json(ws), await recv_json(ws)
        assert first == json.loads(encode_event(touch(2), "touch"))
        assert second == json.loads(encode_event(touch(4), "touch"))


async def test_events_are_exactly_encode_event(make_sink):
    h = await make_sink()
    async with connect(h.url) as ws:
        await recv_json(ws)
        await request(ws, {"op": "subscribe", "topics": ["spike"]})
        emit(h, "spike", spike(7))
        assert await asyncio.wait_for(ws.recv(), TIMEOUT) == encode_event(spike(7), "spike")


async def test_unsubscribe_stops_events(make_sink):
    h = await make_sink()
    async with connect(h.url) as ws:
        await recv_json(ws)
        await request(ws, {"op": "subscribe", "topics": ["touch", "spike"]})
        emit(h, "touch", touch(1))
        assert (await recv_json(ws))["topic"] == "touch"
        reply = await request(ws, {"op": "unsubscribe", "topics": ["touch"]})
        assert reply == {"op": "subscribed", "topics": ["spike"]}
        emit(h, "touch", touch(2))
        emit(h, "spike", spike(3))
        assert await recv_json(ws) == json.loads(encode_event(spike(3), "spike"))


async def test_star_and_status(make_sink):
    h = await make_sink()
    async with connect(h.url) as ws:
        await recv_json(ws)
        reply = await request(ws, {"op": "subscribe", "topics": "*"})
        assert reply == {"op": "subscribed", "topics": ["spike", "status", "touch"]}
        st = Status(index=5, rate=1000.0, node="locator", kind="restart", detail={"restarts": 1}, wall=1.5)
        h.sink.publish_status(st)
        assert await recv_json(ws) == json.loads(encode_event(st, "status"))
        emit(h, "touch", touch(6))
        assert (await recv_json(ws))["topic"] == "touch"


async def test_demand_follows_subscriptions(make_sink):
    h = await make_sink()
    assert h.sink.demand() == set()
    a = await client(h)
    await eventually(lambda: len(h.demand_calls) >= 1, "demand_changed on connect")
    assert h.sink.demand() == set()

    calls = len(h.demand_calls)
    await request(a, {"op": "subscribe", "topics": ["touch", "status"]})
    assert len(h.demand_calls) > calls
    assert h.sink.demand() == {"touch"}  # status is not a wired topic

    calls = len(h.demand_calls)
    await request(a, {"op": "subscribe", "topics": ["touch"]})  # no change
    assert len(h.demand_calls) == calls

    b = await client(h, "spike")
    assert h.sink.demand() == {"touch", "spike"}

    calls = len(h.demand_calls)
    await a.close()
    await eventually(lambda: h.sink.clients == 1, "the server to see the client go")
    assert len(h.demand_calls) > calls
    assert h.sink.demand() == {"spike"}

    await request(b, {"op": "unsubscribe", "topics": "*"})
    assert h.sink.demand() == set()
    await b.close()
    await eventually(lambda: h.sink.clients == 0, "the server to see the client go")
    assert h.sink.demand() == set()


_payload_calls: list[int] = []


@dataclass(frozen=True, slots=True)
class Counted(Message):
    topic: ClassVar[str] = "touch"

    def payload(self) -> dict[str, Any]:
        _payload_calls.append(1)
        return {"x": 1.0}


async def test_encodes_once_and_only_when_someone_listens(make_sink):
    h = await make_sink()
    clients = [await client(h, "touch") for _ in range(3)]
    _payload_calls.clear()
    emit(h, "spike", Counted(index=1, rate=1.0))  # nobody subscribes to spike
    assert _payload_calls == []
    emit(h, "touch", Counted(index=2, rate=1.0))
    assert _payload_calls == [1]
    for ws in clients:
        assert await recv_json(ws) == {"topic": "touch", "t": 2.0, "x": 1.0}
        await ws.close()


async def test_unencodable_status_is_counted_not_raised(make_sink):
    h = await make_sink()
    ws = await client(h, "status", "touch")
    h.sink.publish_status(Status(index=0, rate=1.0, kind="x", detail={"bad": float("nan")}))
    assert h.sink.encode_errors == 1
    emit(h, "touch", touch(1))
    assert (await recv_json(ws))["topic"] == "touch"
    await ws.close()


# ----------------------------------------------------------------- errors


async def test_bad_requests_get_errors_and_the_connection_keeps_working(make_sink):
    h = await make_sink()
    async with connect(h.url) as ws:
        await recv_json(ws)
        reply = await request(ws, "this is not json")
        assert reply["op"] == "error" and "invalid JSON" in reply["error"]
        reply = await request(ws, ["subscribe"])
        assert reply["op"] == "error" and "JSON object" in reply["error"]
        reply = await request(ws, {"op": "subscribe_all"})
        assert reply["op"] == "error" and "unknown op" in reply["error"]
        reply = await request(ws, {"op": "subscribe", "topics": ["touch", "mood"]})
        assert reply["op"] == "error" and '"mood"' in reply["error"]
        assert reply["request"] == {"op": "subscribe", "topics": ["touch", "mood"]}
        await ws.send(b"\x00\x01")
        reply = await recv_json(ws)
        assert reply["op"] == "error" and "binary" in reply["error"]
        assert h.sink.demand() == set()  # nothing was subscribed by the bad requests

        assert (await request(ws, {"op": "subscribe", "topics": ["touch"], "id": 1})) == {
            "op": "subscribed",
            "topics": ["touch"],
            "id": 1,
        }
        emit(h, "touch", touch(9))
        assert (await recv_json(ws))["t"] == touch(9).t


async def test_oversized_client_message_closes_with_1009(make_sink):
    h = await make_sink(max_message=1024)
    async with connect(h.url) as ws:
        await recv_json(ws)
        await ws.send(json.dumps({"op": "subscribe", "topics": ["x" * 2000]}))
        with pytest.raises(ConnectionClosed) as info:
            await asyncio.wait_for(ws.recv(), TIMEOUT)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009


async def test_too_many_clients_are_refused_with_1013(make_sink):
    h = await make_sink(max_clients=1)
    first = await client(h)
    async with connect(h.url) as second:
        with pytest.raises(ConnectionClosed) as info:
            await asyncio.wait_for(second.recv(), TIMEOUT)
        assert info.value.rcvd.code == 1013
    assert h.sink.refused == 1
    await first.close()


# ------------------------------------------------------------------ stop


async def test_stop_flushes_then_closes_every_client_with_1001(make_sink):
    h = await make_sink()
    a = await client(h, "touch")
    b = await client(h)
    for i in range(5):
        emit(h, "touch", touch(i))
    await asyncio.wait_for(h.sink.stop(), 30)
    got = []
    with pytest.raises(ConnectionClosed) as info:
        while True:
            got.append(await recv_json(a))
    assert [m["t"] for m in got] == [touch(i).t for i in range(5)]
    assert info.value.rcvd.code == 1001
    with pytest.raises(ConnectionClosed) as info:
        await asyncio.wait_for(b.recv(), TIMEOUT)
    assert info.value.rcvd.code == 1001
    assert h.sink.clients == 0 and h.sink.demand() == set()


# ------------------------------------------------------------ slow clients


def big_event(i: int) -> SampleBlock:
    # A large frame (a few kB), so that a stuck client's socket buffers fill with few events.
    # (The sink serialises any Message under whatever topic it is wired as.)
    return SampleBlock(index=i, rate=1000.0, data=np.full((64, 4), 0.123456789 + i))


async def raw_client_that_never_reads(port: int, topics: list[str]) -> socket.socket:
    """A TCP socket that does the websocket handshake and subscribes, then never reads again."""
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)  # a small receive window
    sock.setblocking(False)
    await asyncio.wait_for(loop.sock_connect(sock, ("127.0.0.1", port)), TIMEOUT)
    proto = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}/"))
    proto.send_request(proto.connect())

    async def flush():
        for data in proto.data_to_send():
            if data:
                await loop.sock_sendall(sock, data)

    pending: list = []

    async def until(pred):
        while True:
            pending.extend(proto.events_received())
            while pending:
                ev = pending.pop(0)
                if pred(ev):
                    return ev
            data = await asyncio.wait_for(loop.sock_recv(sock, 65536), TIMEOUT)
            assert data, "server closed the connection"
            proto.receive_data(data)

    await flush()
    response = await until(lambda ev: isinstance(ev, Response))
    assert response.status_code == 101
    await until(lambda ev: isinstance(ev, Frame) and ev.opcode is Opcode.TEXT)  # hello
    proto.send_text(json.dumps({"op": "subscribe", "topics": topics}).encode())
    await flush()
    reply = await until(lambda ev: isinstance(ev, Frame) and ev.opcode is Opcode.TEXT)
    assert json.loads(reply.data)["op"] == "subscribed"
    return sock  # from here on, nobody reads this socket


class Reader:
    """A well-behaved client reading everything into a list."""

    def __init__(self, ws: ClientConnection):
        self.ws = ws
        self.got: list[dict[str, Any]] = []
        self.task = asyncio.get_running_loop().create_task(self._run())

    async def _run(self):
        try:
            async for frame in self.ws:
                self.got.append(json.loads(frame))
        except ConnectionClosed:
            pass


async def produce_until(h: Harness, reader: Reader, stop, limit: int = 20_000, batch: int = 8) -> int:
    """Consume big events in batches, waiting for ``reader`` to take each batch, until ``stop()``."""
    n = 0
    while n < limit and not stop():
        for _ in range(batch):
            emit(h, "touch", big_event(n))
            n += 1
        await eventually(lambda: len(reader.got) >= n, f"the reading client to receive {n} events")
    return n


def client_info(h: Harness, cid: int) -> dict[str, Any] | None:
    return next((c for c in h.sink.stats()["per_client"] if c["id"] == cid), None)


async def test_a_client_that_never_reads_does_not_delay_a_reading_client(make_sink):
    h = await make_sink(client_queue=16, max_lag=3600.0, close_timeout=0.5)
    fast = Reader(await client(h, "touch"))
    sock = await raw_client_that_never_reads(h.port, ["touch"])
    await eventually(lambda: h.sink.clients == 2, "both clients")
    slow_id = max(c["id"] for c in h.sink.stats()["per_client"])
    fast_id = min(c["id"] for c in h.sink.stats()["per_client"])

    n = await produce_until(h, fast, lambda: client_info(h, slow_id)["dropped"] > 0)

    slow = client_info(h, slow_id)
    assert slow["dropped"] > 0, f"the stuck client never overflowed in {n} events"
    assert slow["queued"] <= 16  # bounded, whatever was produced
    assert client_info(h, fast_id)["dropped"] == 0
    # The reading client got every event, in order, exactly as encoded.
    assert [m["t"] for m in fast.got] == [big_event(i).t for i in range(n)]
    stats = h.sink.stats()
    assert stats["frames_dropped"] == slow["dropped"]
    assert stats["clients"] == 2

    # stop() is bounded even with a stuck client (its connection is aborted past close_timeout).
    await asyncio.wait_for(h.sink.stop(), 30)
    await asyncio.wait_for(fast.task, TIMEOUT)
    assert fast.ws.close_code == 1001
    sock.close()


async def test_a_lagging_client_is_disconnected_with_1008_and_reported(make_sink):
    h = await make_sink(client_queue=16, max_lag=0.0, close_timeout=30.0)
    fast = Reader(await client(h, "touch"))

    # A websockets client whose reading we pause: with max_queue=1 it stops
    # reading its socket at once, and the socket's receive window is small.
    loop = asyncio.get_running_loop()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    sock.setblocking(False)
    await asyncio.wait_for(loop.sock_connect(sock, ("127.0.0.1", h.port)), TIMEOUT)
    slow = await client(h, "touch", sock=sock, max_queue=1)

    await produce_until(h, fast, lambda: "client_kicked" in h.kinds())
    kicked = [d for k, d in h.reports if k == "client_kicked"]
    assert len(kicked) == 1 and kicked[0]["reason"] == "too slow" and kicked[0]["dropped"] > 0
    assert h.sink.kicked == 1
    assert h.sink.clients == 1 and h.sink.demand() == {"touch"}

    # The reading client is unaffected and keeps receiving.
    emit(h, "touch", touch(123))
    await eventually(lambda: fast.got and fast.got[-1]["t"] == touch(123).t, "the reading client's next event")

    # When the slow client reads again it finds the close frame: 1008.
    with pytest.raises(ConnectionClosed) as info:
        while True:
            await asyncio.wait_for(slow.recv(), TIMEOUT)
    assert info.value.rcvd is not None and info.value.rcvd.code == 1008
    await fast.ws.close()


async def test_a_client_left_behind_is_disconnected_even_when_no_more_events_come(make_sink):
    h = await make_sink(client_queue=16, max_lag=0.2, close_timeout=0.5)
    fast = Reader(await client(h, "touch"))
    sock = await raw_client_that_never_reads(h.port, ["touch"])
    await eventually(lambda: h.sink.clients == 2, "both clients")
    slow_id = max(c["id"] for c in h.sink.stats()["per_client"])

    await produce_until(h, fast, lambda: (client_info(h, slow_id) or {"dropped": 1})["dropped"] > 0)
    # No more events: the lag watchdog still notices the client stays behind.
    await eventually(lambda: "client_kicked" in h.kinds(), "the stuck client to be disconnected")
    assert client_info(h, slow_id) is None and h.sink.clients == 1
    assert h.sink.demand() == {"touch"}
    emit(h, "touch", touch(5))
    await eventually(lambda: fast.got and fast.got[-1]["t"] == touch(5).t, "the reading client's next event")
    await fast.ws.close()
    sock.close()
