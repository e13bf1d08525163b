"""A minimal async HTTP/1.1 client on asyncio streams, for the agent's LLM calls.

Why not a library: the agent makes about one request per touch episode, to one
endpoint; what it needs is a request that is *cancellable* as a whole (a
timeout or a shutdown must abort it at once, wherever it is), which asyncio
streams give for free. ``urllib`` in a thread cannot be cancelled (the thread
runs on until its socket timeout, and its timeout bounds each socket
operation, not the whole exchange), and aiohttp or httpx would add half a
dozen packages, some compiled, for one POST a second. Measured on loopback:
about 0.4 ms per request including the Python test server (connect, send,
parse) - nothing next to the LLM's own ~1 s.

Scope, deliberately small: ``http`` and ``https`` (system CA store), one
request per connection (``Connection: close``; a TLS handshake per call costs
~50-100 ms against a model that answers in ~1 s), ``Content-Length`` or
chunked response bodies, a cap on the body size. No proxies, redirects or
cookies: none of the supported servers needs them.
"""

from __future__ import annotations

import asyncio
import ssl
from dataclasses import dataclass, field
from urllib.parse import urlsplit

MAX_BODY = 4 * 1024 * 1024
_SSL: ssl.SSLContext | None = None


class TransportError(Exception):
    """The request did not produce an HTTP response. ``reason``: ``timeout``, ``unreachable`` or ``protocol``."""

    def __init__(self, message: str, reason: str):
        super().__init__(message)
        self.reason = reason


@dataclass
class Response:
    status: int
    headers: dict[str, str] = field(default_factory=dict)
    body: bytes = b""


def _ssl_context() -> ssl.SSLContext:
    global _SSL
    if _SSL is None:
        _SSL = ssl.create_default_context()
    return _SSL


async def request(
    method: str,
    url: str,
    body: bytes | None = None,
    headers: dict[str, str] | None = None,
    timeout: float = 10.0,
    max_body: int = MAX_BODY,
) -> Response:
    """One HTTP request; the whole exchange (connect to last byte) is bounded by ``timeout``."""
    parts = urlsplit(url)
    if parts.scheme not in ("http", "https") or not parts.hostname:
        raise TransportError(f"not an http(s) URL: {url!r}", "protocol")
    tls = parts.scheme == "https"
    host = parts.hostname
    port = parts.port or (443 if tls else 80)
    path = (parts.path or "/") + (f"?{parts.query}" if parts.query else "")
    host_header = f"[{host}]" if ":" in host else host
    if parts.port:
        host_header += f":{parts.port}"
    head = [f"{method} {path} HTTP/1.1", f"Host: {host_header}", "Connection: close",
            "User-Agent: bioai2d", "Accept: application/json"]
    for k, v in (headers or {}).items():
        head.append(f"{k}: {v}")
    if body is not None:
        head.append(f"Content-Length: {len(body)}")
    raw = ("\r\n".join(head) + "\r\n\r\n").encode("latin-1") + (body or b"")
    try:
        async with asyncio.timeout(timeout):
            reader, writer = await asyncio.open_connection(
                host, port, ssl=_ssl_context() if tls else None, server_hostname=host if tls else None
            )
            try:
                writer.write(raw)
                await writer.drain()
                return await _read_response(reader, max_body)
            finally:
                writer.close()
                try:
                    await writer.wait_closed()
                except (OSError, ssl.SSLError):
                    pass
    except TimeoutError:
        raise TransportError(f"no complete response from {host}:{port} within {timeout:g} s", "timeout") from None
    except (ConnectionError, OSError) as exc:  # refused, reset, no route, DNS, TLS
        raise TransportError(f"cannot reach {host}:{port}: {exc}", "unreachable") from None
    except (asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError, UnicodeDecodeError) as exc:
        raise TransportError(f"malformed HTTP response from {host}:{port}: {exc}", "protocol") from None


async def _read_response(reader: asyncio.StreamReader, max_body: int) -> Response:
    status_line = (await reader.readline()).decode("latin-1").strip()
    bits = status_line.split(" ", 2)
    if len(bits) < 2 or not bits[0].startswith("HTTP/") or not bits[1].isdigit():
        raise ValueError(f"bad status line {status_line[:80]!r}")
    status = int(bits[1])
    headers: dict[str, str] = {}
    while True:
        line = (await reader.readline()).decode("latin-1")
        if line in ("\r\n", "\n", ""):
            break
        k, _, v = line.partition(":")
        headers[k.strip().lower()] = v.strip()
    if headers.get("transfer-encoding", "").lower() == "chunked":
        chunks = []
        total = 0
        while True:
            size = int((await reader.readline()).split(b";")[0].strip() or b"0", 16)
            if size == 0:
                await reader.readline()  # the blank line after the last chunk (no trailers expected)
                break
            total += size
            if total > max_body:
                raise ValueError(f"response body over {max_body} bytes")
            chunks.append(await reader.readexactly(size))
            await reader.readexactly(2)
        body = b"".join(chunks)
    elif "content-length" in headers:
        n = int(headers["content-length"])
        if n > max_body:
            raise ValueError(f"response body over {max_body} bytes")
        body = await reader.readexactly(n)
    else:
        body = await reader.read(max_body + 1)
        if len(body) > max_body:
            raise ValueError(f"response body over {max_body} bytes")
    return Response(status, headers, body)
