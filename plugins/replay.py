"""``replay``: play a recording file as a stream of :class:`SampleBlock`.

Time is the sample index: index ``i`` is file row ``i`` (t = t0 + i / rate in
the file), so events from a replay carry the same ``t`` (seconds since the
recording's first row) whatever ``block``, ``speed`` or ``start``. With ``loop``
the file is played again from ``start`` and the index keeps counting up: it
never jumps back, and blocks stay full across the wrap.

Pacing: at ``speed > 0`` a block is emitted when its last sample would have
arrived, on an absolute schedule against the event-loop clock
(``start_time + samples_emitted / (rate * speed)``), so sleeps do not add up to
a drift and a slow consumer is caught up with. At ``speed = 0`` nothing sleeps;
the source only yields to the loop once per block.

Hot-swap: ``state()`` is the position of the next block not yet accepted by
``emit`` (a block counts as delivered once ``await emit()`` returned); a
successor given ``restore(state)`` continues from exactly there.

The file is read by the reader registered for its extension in
:data:`bioai2d.recording.READERS` (``.csv`` interchange, ``.mcap`` native), in
``prepare()``, so a missing or malformed recording is reported before anything
runs. A damaged native recording plays what could be read (the reader logs a
warning naming the file and the byte of the damage).

Gaps: a native recording's gaps (samples missing in the stream it recorded, or
chunks lost to damage) are played as they were: a block never spans a gap, and
the block after one has ``gap_before`` set and its index past the missing
samples, so every event keeps its time on the recording's clock.
"""

from __future__ import annotations

import asyncio
import bisect
from collections import OrderedDict
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from bioai2d.errors import ConfigError, InputError, Problem
# The choice of reader by extension lives in the core, shared with the recorder,
# ``process`` and ``convert``; re-exported here for existing callers.
from bioai2d.recording import READERS, Recording, read_recording  # noqa: F401
from bioai2d.messages import Message, SampleBlock
from bioai2d.stage import EmitFn, Source, StageContext, StageParams


# A restarted or hot-swapped replay (built on the event loop) should not re-read
# an unchanged file: keep the last few recordings, keyed by the file's identity.
# Sharing is safe: the data is made read-only.
_CACHE: OrderedDict[Path, tuple[tuple[int, int, int], Recording]] = OrderedDict()
_CACHE_SIZE = 2


def load_recording(path: Path) -> Recording:
    """:func:`read_recording`, reusing the last result while the file is unchanged."""
    try:
        st = path.stat()
        key = (st.st_ino, st.st_size, st.st_mtime_ns)
    except OSError:
        return read_recording(path)  # reports the missing/unreadable file
    hit = _CACHE.get(path)
    if hit is not None and hit[0] == key:
        _CACHE.move_to_end(path)
        return hit[1]
    rec = read_recording(path)
    rec.data.flags.writeable = False
    _CACHE[path] = (key, rec)
    _CACHE.move_to_end(path)
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return rec


# Indirections so that tests can observe pacing without the wall clock.
_sleep = asyncio.sleep


def _clock() -> float:
    return asyncio.get_running_loop().time()


class ReplaySource(Source):
    description: ClassVar[str] = "Play a recording file (CSV or native .mcap) as sample blocks, in real time or faster"
    outputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}

    #: If the schedule falls this far behind (seconds of wall time, e.g. the
    #: consumer stalled), it is re-based instead of bursting to catch up.
    MAX_LAG: ClassVar[float] = 1.0

    class Params(StageParams):
        path: str = Field(min_length=1, description="recording file, relative to the config's folder")
        speed: float = Field(1.0, ge=0, allow_inf_nan=False,
                             description="1 = real time, N = N times faster, 0 = as fast as possible")
        block: float = Field(0.01, gt=0, allow_inf_nan=False, description="block length in seconds")
        block_samples: int | None = Field(None, ge=1, description="block length in samples (overrides block)")
        loop: bool = Field(False, description="play again from start at the end, forever")
        start: float = Field(0.0, ge=0, allow_inf_nan=False,
                             description="seconds into the recording to start from")

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self._rec: Recording | None = None
        self._data: np.ndarray | None = None
        self._block = 1
        self._first = 0  # file row where playing (and each loop) starts
        self._gaps: dict[int, int] = {}
        self._gap_rows: list[int] = []
        self._index: int | None = None  # next stream index to emit
        self._offset: int | None = None  # next file row to emit

    # ----------------------------------------------------------------- setup

    def prepare(self) -> None:
        p = self.params
        path = self.ctx.resolve(p.path)
        rec = load_recording(path)
        data = np.ascontiguousarray(rec.data, dtype=np.float64)
        if data.ndim != 2 or data.shape[1] != 4 or data.shape[0] == 0:
            raise InputError.at(path, 0, f"expected (n, 4) samples, the reader gave {data.shape}")
        if data.flags.writeable:  # blocks are views: nobody may change the recording
            data.flags.writeable = False
        first = int(round(p.start * rec.rate))
        if first >= data.shape[0]:
            raise ConfigError(Problem(str(path), 0,
                                      f"{self.ctx.node}: start={p.start} s is at or past the end of "
                                      f"the recording ({data.shape[0] / rec.rate:.6g} s)"))
        self._rec, self._data, self._first = rec, data, first
        # row -> samples missing before it (rows after the start only: playing starts fresh there)
        self._gaps = {int(r): int(m) for r, m in getattr(rec, "gaps", ()) if first < r < data.shape[0] and m > 0}
        self._gap_rows = sorted(self._gaps)
        self._block = p.block_samples if p.block_samples is not None else max(1, int(round(p.block * rec.rate)))
        if self._index is None:  # not restored
            self._index = self._offset = first
        elif self._offset is not None and self._offset >= data.shape[0]:
            self._offset = first if p.loop else data.shape[0]

    @property
    def rate(self) -> float:
        self._ensure()
        assert self._rec is not None
        return float(self._rec.rate)

    @property
    def block_samples(self) -> int:
        self._ensure()
        return self._block

    def _ensure(self) -> None:
        if self._data is None:
            self.prepare()

    # -------------------------------------------------------------- hot-swap

    def state(self) -> dict[str, int] | None:
        if self._index is None or self._offset is None:
            return None
        return {"index": self._index, "offset": self._offset}

    def restore(self, state: Any) -> None:
        if not isinstance(state, dict) or "index" not in state or "offset" not in state:
            return
        self._index, self._offset = int(state["index"]), int(state["offset"])
        if self._data is not None:
            n = self._data.shape[0]
            if self._offset >= n:
                self._offset = self._first if self.params.loop else n

    # ------------------------------------------------------------------- run

    def _stop(self, off: int) -> int:
        """Where a block starting at row ``off`` must end: the next gap's row, or the end."""
        k = bisect.bisect_right(self._gap_rows, off)
        return self._gap_rows[k] if k < len(self._gap_rows) else self._data.shape[0]  # type: ignore[union-attr]

    def _next_block(self) -> np.ndarray | None:
        """The next block from the current offset (not advancing), or None at the end."""
        data = self._data
        assert data is not None and self._offset is not None
        n, off, size = data.shape[0], self._offset, self._block
        if off >= n:
            if not self.params.loop:
                return None
            off = self._offset = self._first
        stop = self._stop(off)
        if off + size <= stop or not self.params.loop:
            return data[off : min(off + size, stop)]  # a view (only the last block may be short)
        parts, need = [], size
        while need > 0:  # across the wrap: tail + head (+ more, if the loop is short)
            stop = self._stop(off)
            take = min(need, stop - off)
            parts.append(data[off : off + take])
            need -= take
            if off + take < n:
                if off + take == stop:
                    break  # a gap: the block ends before it
                off += take
            else:
                off = self._first
        block = np.concatenate(parts)
        block.flags.writeable = False
        return block

    def _advance(self, count: int) -> None:
        assert self._data is not None and self._index is not None and self._offset is not None
        n, span = self._data.shape[0], self._data.shape[0] - self._first
        self._index += count
        off = self._offset + count
        if self.params.loop and off >= n:
            off = self._first + (off - self._first) % span
            self.ctx.log.debug("%s: replay looped", self.ctx.node)
        self._offset = off

    async def run(self, emit: EmitFn) -> None:
        self._ensure()
        rec, speed = self._rec, self.params.speed
        assert rec is not None and self._index is not None
        rate = float(rec.rate)
        per_s = rate * speed  # samples per wall second
        t_start = _clock()
        base = self._index  # schedule: index i is due at t_start + (i - base) / per_s
        while True:
            block = self._next_block()
            if block is None:
                self.ctx.log.info("%s: end of recording %s", self.ctx.node, rec.path)
                return
            gap = self._gaps.get(self._offset, 0)  # type: ignore[arg-type]
            if speed > 0:  # (a gap's samples take their time too, as they did on the wire)
                due = t_start + (self._index + gap + block.shape[0] - base) / per_s
                now = _clock()
                if now - due > self.MAX_LAG:
                    self.ctx.log.warning("%s: replay %.3g s behind schedule; re-basing",
                                         self.ctx.node, now - due)
                    t_start, base = now, self._index + block.shape[0]
                while (wait := due - _clock()) > 0:
                    await _sleep(wait)
            else:
                await _sleep(0)
            await emit("samples", SampleBlock(index=self._index + gap, rate=rate, data=block, gap_before=gap))
            self._index += gap  # only once emitted: a successor given state() replays the gap itself
            self._advance(block.shape[0])
