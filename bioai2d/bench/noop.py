"""``bioai2d bench overhead``: the runtime's own cost per block, with a no-op graph.

Source -> N pass-through stages -> null sink at 1 ms blocks; the stages are
also the ``serial`` benchmark's sink (:mod:`bioai2d.serialbench`).
"""

from __future__ import annotations

import asyncio
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import registry
from ..messages import Message, SampleBlock
from ..stage import Sink, Source, StageParams, Transform


# ------------------------------------------------------------ no-op stages


class _BlockSource(Source):
    outputs = {"samples": SampleBlock}

    class Params(StageParams):
        blocks: int = 10000
        n: int = 10
        rate: float = 10000.0

    async def run(self, emit):
        data = np.zeros((self.params.n, 4))
        for k in range(self.params.blocks):
            await emit("samples", SampleBlock(k * self.params.n, self.params.rate, data=data))
            if k % 64 == 0:
                await asyncio.sleep(0)


class _Pass(Transform):
    inputs = {"samples": SampleBlock}
    outputs = {"samples": SampleBlock}

    class Params(StageParams):
        pass

    def process(self, port, msg):
        return (("samples", msg),)


class _Null(Sink):
    inputs = {"events": Message}

    class Params(StageParams):
        pass

    async def consume(self, port, topic, msg):
        return None


def _register_noop() -> None:
    registry.register("_bench_source", _BlockSource)
    registry.register("_bench_pass", _Pass)
    registry.register("_bench_null", _Null)


def _noop_config(path: Path, blocks: int, n: int, stages: int) -> Path:
    lines = ["nodes:", f"  source: {{plugin: _bench_source, params: {{blocks: {blocks}, n: {n}}}}}"]
    prev = "source"
    for i in range(stages):
        lines.append(f"  p{i}: {{plugin: _bench_pass, inputs: {{samples: {prev}.samples}}}}")
        prev = f"p{i}"
    lines.append(f"  sink: {{plugin: _bench_null, inputs: {{events: {prev}.samples}}}}")
    lines.append("runtime: {watch: false}")
    path.write_text("\n".join(lines) + "\n")
    return path


def bench_overhead(block_ms: float = 1.0, seconds: float = 20.0, stages: int = 3, repeats: int = 3) -> dict[str, Any]:
    from ..config import load_config
    from ..runtime import Runtime

    _register_noop()
    rate = 10000.0
    n = max(1, int(round(block_ms * 1e-3 * rate)))
    blocks = int(seconds * rate / n)
    out: dict[str, Any] = {"block_ms": n / rate * 1e3, "blocks": blocks, "stages": stages}
    with tempfile.TemporaryDirectory() as tmp:
        for k in (0, stages):
            cfg = load_config(_noop_config(Path(tmp) / f"noop{k}.yaml", blocks, n, k))
            best = float("inf")
            for _ in range(repeats):
                rt = Runtime(cfg)
                rt.build()
                t0 = time.perf_counter()
                asyncio.run(rt.run())
                best = min(best, time.perf_counter() - t0)
            out[f"s_{k}_stages"] = best
    per_block = out[f"s_{stages}_stages"] / blocks
    per_hop = (out[f"s_{stages}_stages"] - out["s_0_stages"]) / blocks / max(stages, 1)
    out["us_per_block_source_to_sink"] = out["s_0_stages"] / blocks * 1e6
    out["us_per_block"] = per_block * 1e6
    out["us_per_stage_hop"] = per_hop * 1e6
    # At 1 ms blocks, the share of one core the runtime itself takes.
    out["core_share_at_block_rate"] = per_block * rate / n
    return out


