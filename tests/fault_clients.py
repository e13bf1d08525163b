"""Many reading websocket clients in their own process, for the latency fault test.

``python fault_clients.py PORT N TOPIC``: connects N clients, subscribes each
to TOPIC, prints ``ready`` once all are subscribed, then reads until the
server closes them. Each frame's receipt time is taken with
``time.monotonic()`` (CLOCK_MONOTONIC, the same clock in every process on
Linux), so the test, which notes when it offered each event, can compute the
latency without the clients' work running on the server's event loop. At the
end it prints one JSON object: per client, the list of ``[t, received_at]``
and the close code.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time

from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed


async def one(port: int, topic: str, ready: asyncio.Event, n_ready: list[int], n: int):
    ws = await connect(f"ws://127.0.0.1:{port}/", max_queue=None)  # read everything as it comes
    json.loads(await ws.recv())  # hello
    await ws.send(json.dumps({"op": "subscribe", "topics": [topic]}))
    while json.loads(await ws.recv()).get("op") != "subscribed":
        pass
    n_ready[0] += 1
    if n_ready[0] == n:
        ready.set()
    got: list[tuple[float, float]] = []
    try:
        async for frame in ws:
            now = time.monotonic()
            # Only "t" is needed: find it without decoding kilobytes of samples.
            i = frame.index('"t":') + 4
            j = frame.index(",", i)
            got.append((float(frame[i:j]), now))
    except ConnectionClosed:
        pass
    return {"events": got, "code": ws.close_code}


async def main(port: int, n: int, topic: str) -> None:
    ready = asyncio.Event()
    n_ready = [0]
    tasks = [asyncio.create_task(one(port, topic, ready, n_ready, n)) for _ in range(n)]
    await ready.wait()
    print("ready", flush=True)
    results = await asyncio.gather(*tasks)
    print(json.dumps(results), flush=True)


if __name__ == "__main__":
    asyncio.run(main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]))
