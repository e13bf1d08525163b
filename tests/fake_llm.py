"""A real HTTP server on loopback that speaks enough of the OpenAI chat-completions API for the agent's tests.

Each POST /v1/chat/completions takes the next scripted behaviour (else the
default) and records the request, so tests count requests and read prompts:

* ``("ok", reply)``: 200 with ``reply`` (a dict) as the message content (JSON);
* ``("slow", seconds)``: wait, then a good reply (for timeouts);
* ``("status", code)``: an HTTP error (500, 429, 401, ...);
* ``("content", text)``: 200 with this raw message content (malformed JSON, ...);
* ``("body", bytes)``: 200 with this raw response body (not a completion at all);
* ``("chunked", reply)``: a good reply sent with chunked transfer encoding.
"""

from __future__ import annotations

import asyncio
import json
from collections import deque
from typing import Any

#: Supp. Note 8, experiment 3 (context + cue), in the topology's names.
SEED_REPLY: dict[str, Any] = {
    "sub_emotions": [
        {"name": "tired", "p": 0.45},
        {"name": "anxious", "p": 0.25},
        {"name": "disappointed", "p": 0.15},
        {"name": "irritated", "p": 0.10},
        {"name": "drained", "p": 0.05},
    ],
    "action": {"motion": "nuzzle", "intensity": "gentle", "sound": "soft_whine", "approach": "approach"},
    "utterance": "Rough day? I'm here.",
    "rationale": "He strokes me slowly after work: tired and a bit frustrated.",
}


def completion(content: str) -> bytes:
    return json.dumps({
        "id": "chatcmpl-test", "object": "chat.completion", "model": "test-model",
        "choices": [{"index": 0, "message": {"role": "assistant", "content": content}, "finish_reason": "stop"}],
        "usage": {"prompt_tokens": 700, "completion_tokens": 90, "total_tokens": 790},
    }).encode()


class FakeLLM:
    def __init__(self, default: tuple = ("ok", SEED_REPLY)) -> None:
        self.default = default
        self.script: deque[tuple] = deque()
        self.requests: list[dict[str, Any]] = []  # chat-completions requests: {"headers", "body"}
        self.probes = 0
        self.server: asyncio.AbstractServer | None = None
        self.handlers: set[asyncio.Task] = set()
        self.port = 0

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/v1"

    async def start(self) -> "FakeLLM":
        self.server = await asyncio.start_server(self._handle, "127.0.0.1", 0)
        self.port = self.server.sockets[0].getsockname()[1]
        return self

    async def close(self) -> None:
        if self.server is not None:
            self.server.close()
            for t in list(self.handlers):  # a scripted slow reply must not hold the test up
                t.cancel()
            await self.server.wait_closed()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        self.handlers.add(task)  # type: ignore[arg-type]
        try:
            line = (await reader.readline()).decode()
            method, path, _ = line.split(" ", 2)
            headers = {}
            while (h := (await reader.readline()).decode()) not in ("\r\n", "\n", ""):
                k, _, v = h.partition(":")
                headers[k.strip().lower()] = v.strip()
            body = await reader.readexactly(int(headers.get("content-length", 0)))
            if method == "GET" and path.endswith("/models"):
                self.probes += 1
                await self._send(writer, 200, json.dumps({"object": "list", "data": [{"id": "test-model"}]}).encode())
                return
            if method != "POST" or not path.endswith("/chat/completions"):
                await self._send(writer, 404, b'{"error": "not found"}')
                return
            self.requests.append({"headers": headers, "body": json.loads(body)})
            kind, *arg = self.script.popleft() if self.script else self.default
            if kind == "ok":
                await self._send(writer, 200, completion(json.dumps(arg[0])))
            elif kind == "slow":
                await asyncio.sleep(arg[0])
                await self._send(writer, 200, completion(json.dumps(SEED_REPLY)))
            elif kind == "status":
                await self._send(writer, arg[0], b'{"error": {"message": "scripted failure"}}')
            elif kind == "content":
                await self._send(writer, 200, completion(arg[0]))
            elif kind == "body":
                await self._send(writer, 200, arg[0])
            elif kind == "chunked":
                await self._send(writer, 200, completion(json.dumps(arg[0])), chunked=True)
            else:
                raise AssertionError(f"unknown behaviour {kind!r}")
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.CancelledError):
            pass  # the client gave up (its timeout), or the test ended mid-request: fine
        finally:
            self.handlers.discard(task)  # type: ignore[arg-type]
            writer.close()

    @staticmethod
    async def _send(writer: asyncio.StreamWriter, status: int, body: bytes, chunked: bool = False) -> None:
        head = f"HTTP/1.1 {status} X\r\nContent-Type: application/json\r\nConnection: close\r\n"
        if chunked:
            mid = len(body) // 2
            payload = b"".join(f"{len(c):x}\r\n".encode() + c + b"\r\n" for c in (body[:mid], body[mid:])) + b"0\r\n\r\n"
            writer.write((head + "Transfer-Encoding: chunked\r\n\r\n").encode() + payload)
        else:
            writer.write((head + f"Content-Length: {len(body)}\r\n\r\n").encode() + body)
        await writer.drain()
