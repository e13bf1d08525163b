"""Run a real Runtime with a recorder, reporting what it handed over, until killed.

``python record_kill_helper.py CONFIG SIDEFILE``: the config's ``recorder``
node uses the ``counting_recorder`` plugin registered here, the real recorder
sink plus one thing: after each sample block's ``consume`` returned (the block
is the writer's now), it appends the total number of samples accepted to
SIDEFILE and flushes it, so the test that kills this process knows a lower
bound of what the recorder was given.
"""

from __future__ import annotations

import asyncio
import sys

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.messages import SampleBlock
from bioai2d.runtime import Runtime
from bioai2d_plugins.recorder import RecorderSink


def main(config: str, side: str) -> None:
    out = open(side, "a", buffering=1)

    class CountingRecorder(RecorderSink):
        async def consume(self, port, topic, msg):
            await super().consume(port, topic, msg)
            if isinstance(msg, SampleBlock):
                out.write(f"{self.samples}\n")
                out.flush()

    registry.register("counting_recorder", CountingRecorder)
    asyncio.run(Runtime(load_config(config)).run())


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
