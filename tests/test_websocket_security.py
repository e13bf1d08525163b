"""Websocket security: bind policy, tokens (header and first message), origins, rate limit, TLS,
and abusive clients (malformed frames, floods, huge messages) that must cost only their own connection.

Everything runs on 127.0.0.1 with ephemeral ports. The sink is never started on
a non-loopback address here: the refusal to start without a token is checked at
``prepare()``, which is where it happens.
"""

from __future__ import annotations

import asyncio
import json
import os
import random
import shutil
import socket
import ssl
import struct
import subprocess

import pytest
from pydantic import ValidationError
from websockets.asyncio.client import connect
from websockets.client import ClientProtocol
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.frames import Frame, Opcode
from websockets.http11 import Response
from websockets.uri import parse_uri

from bioai2d import wsproto
from bioai2d.errors import UserError
from bioai2d.stage import StageContext
from bioai2d_plugins.websocket import WebsocketSink
from test_websocket_sink import Reader, eventually, nonblocking, recv_json, request, touch

TIMEOUT = 10.0
TOKEN = "correct-horse-battery-staple-42"


# ------------------------------------------------------------------ pure


def test_bearer_token_parsing():
    assert wsproto.bearer_token(f"Bearer {TOKEN}") == TOKEN
    assert wsproto.bearer_token(f"bearer   {TOKEN} ") == TOKEN
    for bad in (None, "", "Bearer", "Bearer ", f"Basic {TOKEN}", TOKEN):
        assert wsproto.bearer_token(bad) is None


def test_token_comparison_and_first_message_check():
    assert wsproto.token_ok(TOKEN, TOKEN)
    assert not wsproto.token_ok(TOKEN[:-1], TOKEN) and not wsproto.token_ok(None, TOKEN)
    assert not wsproto.token_ok(123, TOKEN)
    assert wsproto.check_auth(json.dumps({"op": "auth", "token": TOKEN}), TOKEN).ok
    for data in (json.dumps({"op": "auth", "token": "nope"}), json.dumps({"op": "auth"}),
                 json.dumps({"op": "subscribe", "topics": ["touch"]}), "not json", b"\x00binary", "[1, 2]",
                 "[" * 100000):
        res = wsproto.check_auth(data, TOKEN)
        assert not res.ok and res.reason and len(res.reason.encode()) <= 123  # fits a close frame


def test_auth_after_authentication_is_a_harmless_error():
    sub = wsproto.Subscription(["touch"])
    out = wsproto.handle_message(sub, json.dumps({"op": "auth", "token": TOKEN, "id": 7}))
    assert out.replies[0]["op"] == "error" and out.replies[0]["id"] == 7 and not out.changed
    assert TOKEN not in wsproto.encode(out.replies[0])  # never echoed


def test_origin_patterns():
    allowed = ["https://dash.example.org", "http://localhost:*", "null"]
    assert wsproto.origin_allowed(None, allowed)  # not a browser
    assert wsproto.origin_allowed("https://anything", None)  # no list: any origin
    assert wsproto.origin_allowed("https://DASH.example.org", allowed)
    assert wsproto.origin_allowed("http://localhost:3000", allowed)
    assert wsproto.origin_allowed("null", allowed)  # a file:// page
    assert not wsproto.origin_allowed("https://evil.example", allowed)
    assert not wsproto.origin_allowed("https://dash.example.org.evil.example", allowed)


def test_loopback_detection():
    for host in ("127.0.0.1", "127.1.2.3", "::1", "[::1]", "localhost", "LOCALHOST"):
        assert wsproto.is_loopback(host), host
    for host in ("0.0.0.0", "::", "", "192.168.1.10", "robot.local", None):
        assert not wsproto.is_loopback(host), host


def test_rate_limiter_warns_once_then_drops_then_closes_and_forgives_a_client_that_slows_down():
    rl = wsproto.RateLimiter(rate=2.0, burst=3, now=0.0)
    assert [rl.take(0.0) for _ in range(3)] == [wsproto.OK] * 3  # the burst
    assert rl.take(0.0) == wsproto.WARN  # the 1st message past the limit
    assert [rl.take(0.0) for _ in range(2)] == [wsproto.DROP] * 2  # the 2nd .. burst-th
    assert rl.take(0.0) == wsproto.CLOSE  # the (burst + 1)-th message past the limit
    rl = wsproto.RateLimiter(rate=2.0, burst=3, now=0.0)
    for _ in range(3):
        rl.take(0.0)
    assert rl.take(0.0) == wsproto.WARN
    assert rl.take(0.5) == wsproto.OK  # one token back after 1/rate s: forgiven
    assert rl.take(0.5) == wsproto.WARN  # a new episode starts with a warning again
    unlimited = wsproto.RateLimiter(rate=0, burst=1)
    assert all(unlimited.take(0.0) == wsproto.OK for _ in range(1000))


# ------------------------------------------------------------- harness


def sink_for(tmp_path, **params) -> WebsocketSink:
    ctx = StageContext(node="ws", config_dir=tmp_path, topics=["touch"])
    return WebsocketSink(WebsocketSink.Params(**params), ctx)


# ------------------------------------------------------ bind and tokens


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "", "192.168.1.10"])
def test_bound_beyond_loopback_without_a_token_refuses_to_start(tmp_path, host):
    with pytest.raises(UserError, match="not a loopback address.*token"):
        sink_for(tmp_path, host=host).prepare()
    sink_for(tmp_path, host=host, token=TOKEN).prepare()  # with a token it may (not started here)


def test_token_from_params_env_or_file(tmp_path, monkeypatch):
    s = sink_for(tmp_path, token=f"  {TOKEN}\n")
    s.prepare()
    assert s._token == TOKEN
    assert TOKEN not in repr(s.params)  # a SecretStr: not in logs or reprs

    monkeypatch.setenv("BIOAI2D_TEST_WS_TOKEN", TOKEN)
    s = sink_for(tmp_path, host="0.0.0.0", token_env="BIOAI2D_TEST_WS_TOKEN")
    s.prepare()
    assert s._token == TOKEN
    monkeypatch.delenv("BIOAI2D_TEST_WS_TOKEN")
    with pytest.raises(UserError, match="BIOAI2D_TEST_WS_TOKEN is not set"):
        s.prepare()

    (tmp_path / "creds").mkdir()
    (tmp_path / "creds" / "ws.token").write_text(TOKEN + "\n")
    monkeypatch.setenv("BIOAI2D_TEST_CREDS", str(tmp_path / "creds"))
    s = sink_for(tmp_path, token_file="${BIOAI2D_TEST_CREDS}/ws.token")  # like $CREDENTIALS_DIRECTORY
    s.prepare()
    assert s._token == TOKEN
    s = sink_for(tmp_path, token_file="creds/ws.token")  # relative to the config
    s.prepare()
    assert s._token == TOKEN

    with pytest.raises(UserError, match="cannot read the token file"):
        sink_for(tmp_path, token_file="creds/missing.token").prepare()
    (tmp_path / "empty.token").write_text("\n")
    with pytest.raises(UserError, match="empty"):
        sink_for(tmp_path, token_file="empty.token").prepare()
    with pytest.raises(UserError, match="not set"):
        sink_for(tmp_path, token_file="${BIOAI2D_NO_SUCH_VAR}/ws.token").prepare()
    with pytest.raises(ValidationError, match="one way only"):
        WebsocketSink.Params(token=TOKEN, token_file="x")
    with pytest.raises(ValidationError, match="keyfile needs certfile"):
        WebsocketSink.Params(keyfile="k.pem")


def test_limits_and_compression_are_set_deliberately():
    p = WebsocketSink.Params()
    assert p.host == "127.0.0.1"
    assert p.max_message == 65536 and p.max_queue == 16 and p.write_limit == 32768
    assert p.rate_limit > 0 and p.rate_burst >= 1 and p.auth_timeout <= 10


async def test_compression_is_off_even_when_the_client_offers_it(make_sink):
    h = await make_sink()
    async with connect(h.url, compression="deflate") as ws:  # the client offers permessage-deflate
        await recv_json(ws)
        assert ws.response.headers.get("Sec-WebSocket-Extensions") is None


# -------------------------------------------------------- authentication


async def test_a_machine_authenticates_with_an_authorization_header(make_sink):
    h = await make_sink(token=TOKEN)
    async with connect(h.url, additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
        assert (await recv_json(ws))["op"] == "hello"
        await request(ws, {"op": "subscribe", "topics": ["touch"]})
        nonblocking(h.sink.consume("events", "touch", touch(1)))
        assert (await recv_json(ws))["topic"] == "touch"


@pytest.mark.parametrize("header", [f"Bearer {TOKEN}x", "Bearer", f"Basic {TOKEN}"])
async def test_a_wrong_authorization_header_is_refused_with_401(make_sink, header):
    h = await make_sink(token=TOKEN)
    with pytest.raises(InvalidStatus) as info:
        await connect(h.url, additional_headers={"Authorization": header})
    assert info.value.response.status_code == 401
    assert info.value.response.headers["WWW-Authenticate"].startswith("Bearer")
    assert h.sink.auth_failures == 1 and h.sink.clients == 0


async def test_a_browser_authenticates_with_its_first_message(make_sink):
    h = await make_sink(token=TOKEN)
    async with connect(h.url) as ws:
        first = await recv_json(ws)
        assert first["op"] == "auth_required" and "topics" not in first  # nothing revealed before auth
        await ws.send(json.dumps({"op": "auth", "token": TOKEN}))
        hello = await recv_json(ws)
        assert hello["op"] == "hello" and "touch" in hello["topics"]
        assert (await request(ws, {"op": "subscribe", "topics": ["touch"]}))["op"] == "subscribed"


@pytest.mark.parametrize(
    "first, reason",
    [
        (json.dumps({"op": "auth", "token": "wrong"}), "authentication failed"),
        (json.dumps({"op": "subscribe", "topics": ["touch"]}), "authentication required"),
        (b"\x01\x02", "authentication required"),
        (None, "authentication timeout"),
    ],
    ids=["wrong-token", "not-auth", "binary", "silent"],
)
async def test_a_client_that_does_not_authenticate_is_closed_1008_and_sees_no_events(make_sink, first, reason):
    h = await make_sink(token=TOKEN, auth_timeout=0.3)
    good = await connect(h.url, additional_headers={"Authorization": f"Bearer {TOKEN}"})
    await recv_json(good)
    await request(good, {"op": "subscribe", "topics": ["touch"]})
    async with connect(h.url) as ws:
        assert (await recv_json(ws))["op"] == "auth_required"
        if first is not None:
            await ws.send(first)
        nonblocking(h.sink.consume("events", "touch", touch(2)))  # not for the unauthenticated client
        with pytest.raises(ConnectionClosed) as info:
            await recv_json(ws)
        assert info.value.rcvd.code == 1008 and reason in info.value.rcvd.reason
    # The authenticated client got its event and is still served.
    assert (await recv_json(good))["topic"] == "touch"
    nonblocking(h.sink.consume("events", "touch", touch(3)))
    assert (await recv_json(good))["t"] == touch(3).t
    assert h.sink.auth_failures == 1
    assert [k for k, _ in h.reports].count("auth_failed") == 1
    await good.close()


async def test_failed_authentications_are_reported_at_most_once_per_interval(make_sink):
    h = await make_sink(token=TOKEN, auth_timeout=1.0)
    for _ in range(5):
        with pytest.raises(InvalidStatus):
            await connect(h.url, additional_headers={"Authorization": "Bearer guess"})
    assert h.sink.auth_failures == 5
    assert [k for k, _ in h.reports].count("auth_failed") == 1  # a flood of bad clients is not a flood of status


# ----------------------------------------------------------------- origins


async def test_allowed_origins(make_sink):
    h = await make_sink(allowed_origins=["http://localhost:*", "https://dash.example.org"])
    with pytest.raises(InvalidStatus) as info:
        await connect(h.url, origin="https://evil.example")
    assert info.value.response.status_code == 403
    for origin in ("http://localhost:3000", "https://dash.example.org", None):
        async with connect(h.url, origin=origin) as ws:
            assert (await recv_json(ws))["op"] == "hello"
    assert h.sink.origin_rejected == 1


# -------------------------------------------------------------- rate limit


async def test_a_flooding_client_gets_one_error_then_is_closed_1008_and_others_are_unaffected(make_sink):
    # A refill of 0.5 message/s: the test's tight loops never earn a token back.
    h = await make_sink(rate_limit=0.5, rate_burst=5)
    reader = Reader(await connect(h.url))
    await eventually(lambda: reader.got, "the reader's hello")
    await reader.ws.send(json.dumps({"op": "subscribe", "topics": ["touch"]}))
    await eventually(lambda: any(m.get("op") == "subscribed" for m in reader.got), "the reader's subscription")

    flood = await connect(h.url)
    await recv_json(flood)
    sub = json.dumps({"op": "subscribe", "topics": ["spike"]})
    for _ in range(5):  # the burst is served
        assert (await request(flood, sub))["op"] == "subscribed"
    err = await request(flood, sub)  # the first over the limit: one error reply
    assert err["op"] == "error" and "rate limit" in err["error"]
    for _ in range(4):  # further ones (up to burst past the limit) are ignored without a reply...
        await flood.send(sub)
    for i in range(10):  # ...while the signal path keeps serving the other client
        nonblocking(h.sink.consume("events", "touch", touch(i)))
    await flood.send(sub)  # burst + 1 past the limit: closed
    with pytest.raises(ConnectionClosed) as info:
        while True:
            msg = await recv_json(flood)
            assert msg.get("op") != "subscribed", "a message over the limit was handled"
    assert info.value.rcvd.code == 1008 and "rate limit" in info.value.rcvd.reason
    kicked = [d for k, d in h.reports if k == "client_kicked"]
    assert len(kicked) == 1 and kicked[0]["reason"] == "rate limit"
    assert h.sink.rate_kicked == 1 and h.sink.rate_limited == 6
    await eventually(lambda: sum(1 for m in reader.got if m.get("topic") == "touch") == 10, "the reader's events")
    assert [m["t"] for m in reader.got if m.get("topic") == "touch"] == [touch(i).t for i in range(10)]
    await reader.ws.close()


# ------------------------------------------------- malformed and huge frames


class RawClient:
    """A websocket client speaking raw bytes after a correct handshake (to send what no library would)."""

    def __init__(self, port: int):
        self.port = port
        self.proto = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}/"), max_size=None)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setblocking(False)

    async def open(self) -> "RawClient":
        loop = asyncio.get_running_loop()
        await asyncio.wait_for(loop.sock_connect(self.sock, ("127.0.0.1", self.port)), TIMEOUT)
        self.proto.send_request(self.proto.connect())
        await self.flush()
        while not any(isinstance(e, Response) for e in self.proto.events_received()):
            data = await asyncio.wait_for(loop.sock_recv(self.sock, 65536), TIMEOUT)
            assert data
            self.proto.receive_data(data)
        return self

    async def flush(self) -> None:
        loop = asyncio.get_running_loop()
        for data in self.proto.data_to_send():
            if data:
                await loop.sock_sendall(self.sock, data)

    async def send_raw(self, data: bytes) -> None:
        try:
            await asyncio.get_running_loop().sock_sendall(self.sock, data)
        except (BrokenPipeError, ConnectionResetError):
            pass  # the server already closed: what we want to observe next

    async def close_code(self) -> int | None:
        """Read until the server closes; the code of its close frame (None if it just dropped us)."""
        loop = asyncio.get_running_loop()
        while True:
            try:
                data = await asyncio.wait_for(loop.sock_recv(self.sock, 65536), TIMEOUT)
            except ConnectionResetError:
                data = b""
            if not data:
                self.sock.close()
                return self.proto.close_rcvd.code if self.proto.close_rcvd else None
            self.proto.receive_data(data)
            self.proto.events_received()


def masked(opcode: int, payload: bytes, fin: bool = True, rsv: int = 0) -> bytes:
    """A client frame built by hand (any opcode, bits and payload), masked as clients must."""
    head = bytes([(0x80 if fin else 0) | rsv | opcode])
    n = len(payload)
    if n < 126:
        head += bytes([0x80 | n])
    elif n < 65536:
        head += bytes([0x80 | 126]) + struct.pack("!H", n)
    else:
        head += bytes([0x80 | 127]) + struct.pack("!Q", n)
    key = os.urandom(4)
    return head + key + bytes(b ^ key[i % 4] for i, b in enumerate(payload))


ABUSE = {
    # name: (frames to send, the close codes a correct server may answer with)
    "invalid-utf8-text": ([masked(0x1, b"\xff\xfe\xfd")], {1007}),
    "unmasked-frame": ([Frame(Opcode.TEXT, b'{"op":"subscribe"}').serialize(mask=False)], {1002}),
    "reserved-opcode": ([masked(0x3, b"x")], {1002}),
    "reserved-bits": ([masked(0x1, b"{}", rsv=0x40)], {1002}),
    "fragmented-control-frame": ([masked(0x9, b"ping", fin=False)], {1002}),
    "continuation-without-start": ([masked(0x0, b"x")], {1002}),
    # bytes that are no frame: reserved bits and a reserved opcode in the first byte (random bytes
    # could instead declare a length that never arrives, and the server rightly waits for it)
    "garbage": ([b"\xff" + random.Random(7).randbytes(63) + b"\xff" * 64], {1002, 1007, 1009}),
    "huge-single-frame": ([masked(0x1, b"a" * 200_000)], {1009}),
    "huge-fragmented": ([masked(0x1, b"a" * 30_000, fin=False)] + [masked(0x0, b"a" * 30_000, fin=False)] * 5, {1009}),
    "huge-header-claim": ([b"\x81\xff" + struct.pack("!Q", 1 << 62) + os.urandom(4)], {1009}),
}


@pytest.mark.parametrize("name", list(ABUSE))
async def test_an_abusive_client_costs_only_its_own_connection(make_sink, name):
    frames, codes = ABUSE[name]
    h = await make_sink(max_message=65536)
    reader = Reader(await connect(h.url))
    await eventually(lambda: reader.got, "hello")
    await reader.ws.send(json.dumps({"op": "subscribe", "topics": ["touch"]}))
    await eventually(lambda: len(reader.got) >= 2, "subscribed")

    bad = await RawClient(h.port).open()
    n = 0
    for frame in frames:
        await bad.send_raw(frame)
        nonblocking(h.sink.consume("events", "touch", touch(n)))  # the signal path never waits
        n += 1
    code = await bad.close_code()
    assert code in codes, f"{name}: closed with {code}, expected one of {codes}"
    for _ in range(5):
        nonblocking(h.sink.consume("events", "touch", touch(n)))
        n += 1
    await eventually(lambda: sum(1 for m in reader.got if m.get("topic") == "touch") == n, "every event")
    assert [m["t"] for m in reader.got if m.get("topic") == "touch"] == [touch(i).t for i in range(n)]
    await eventually(lambda: h.sink.clients == 1, "the abusive client to be forgotten")
    await reader.ws.close()


async def test_a_connection_flood_that_never_handshakes_does_not_block_a_real_client(make_sink):
    h = await make_sink(handshake_timeout=0.5, max_clients=8)
    loop = asyncio.get_running_loop()
    idle = []
    for _ in range(50):  # open TCP connections that never send a byte (slowloris)
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        s.setblocking(False)
        await loop.sock_connect(s, ("127.0.0.1", h.port))
        idle.append(s)
    async with connect(h.url) as ws:
        assert (await recv_json(ws))["op"] == "hello"
        await request(ws, {"op": "subscribe", "topics": ["touch"]})
        nonblocking(h.sink.consume("events", "touch", touch(9)))
        assert (await recv_json(ws))["t"] == touch(9).t
    # Past handshake_timeout the idle connections are dropped by the server.
    for s in idle:
        data = await asyncio.wait_for(loop.sock_recv(s, 1024), TIMEOUT)
        assert data == b"" or data.startswith(b"HTTP/1.1")
        s.close()


# --------------------------------------------------------------------- TLS


def self_signed(tmp_path) -> tuple[str, str] | None:
    """A self-signed certificate for 127.0.0.1 (cryptography if installed, else the openssl CLI)."""
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    try:
        import datetime

        from cryptography import x509
        from cryptography.hazmat.primitives import hashes, serialization
        from cryptography.hazmat.primitives.asymmetric import ec
        from cryptography.x509.oid import NameOID
    except ImportError:
        openssl = shutil.which("openssl")
        if openssl is None:
            return None
        r = subprocess.run(
            [openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes",
             "-keyout", str(key), "-out", str(cert), "-days", "1", "-subj", "/CN=127.0.0.1",
             "-addext", "subjectAltName=IP:127.0.0.1"],
            capture_output=True, text=True, timeout=60,
        )
        return (str(cert), str(key)) if r.returncode == 0 else None
    import ipaddress

    k = ec.generate_private_key(ec.SECP256R1())
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, "127.0.0.1")])
    now = datetime.datetime.now(datetime.timezone.utc)
    c = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(k.public_key())
         .serial_number(x509.random_serial_number()).not_valid_before(now - datetime.timedelta(minutes=5))
         .not_valid_after(now + datetime.timedelta(days=1))
         .add_extension(x509.SubjectAlternativeName([x509.IPAddress(ipaddress.ip_address("127.0.0.1"))]), False)
         .sign(k, hashes.SHA256()))
    cert.write_bytes(c.public_bytes(serialization.Encoding.PEM))
    key.write_bytes(k.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                    serialization.NoEncryption()))
    return str(cert), str(key)


async def test_tls_with_a_self_signed_certificate(make_sink, tmp_path):
    pair = self_signed(tmp_path)
    if pair is None:
        pytest.skip("neither the cryptography package nor the openssl CLI is available to make a test certificate")
    cert, key = pair
    h = await make_sink(certfile=cert, keyfile=key, token=TOKEN)
    assert h.sink.scheme == "wss" and ("listening", h.reports[0][1]) and h.reports[0][1]["tls"] is True
    client_ctx = ssl.create_default_context(cafile=cert)
    url = f"wss://127.0.0.1:{h.port}/"
    async with connect(url, ssl=client_ctx, additional_headers={"Authorization": f"Bearer {TOKEN}"}) as ws:
        assert (await recv_json(ws))["op"] == "hello"
        await request(ws, {"op": "subscribe", "topics": ["touch"]})
        nonblocking(h.sink.consume("events", "touch", touch(4)))
        assert (await recv_json(ws))["t"] == touch(4).t
    with pytest.raises(Exception):  # plain ws:// to the TLS port fails the handshake
        await asyncio.wait_for(connect(f"ws://127.0.0.1:{h.port}/", open_timeout=2), TIMEOUT)
    with pytest.raises(ssl.SSLCertVerificationError):  # a client that does not trust the cert refuses it
        await asyncio.wait_for(connect(url, ssl=ssl.create_default_context()), TIMEOUT)


def test_a_bad_tls_file_is_a_user_error_at_prepare(tmp_path):
    with pytest.raises(UserError, match="no such TLS file"):
        sink_for(tmp_path, certfile="missing.pem").prepare()
    (tmp_path / "junk.pem").write_text("not a certificate\n")
    with pytest.raises(UserError, match="cannot load"):
        sink_for(tmp_path, certfile="junk.pem").prepare()
