"""What the sinks that write a file share (``jsonl``, ``recorder``): the
``path``/``topics``/``status`` params, the topic filter that is also the sink's
demand, and the checks on the output path made before anything runs, so a
typo'd folder fails at startup with the file named rather than at the first
write.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
from pathlib import Path

from pydantic import Field

from bioai2d.errors import ConfigError, Problem
from bioai2d.stage import Sink, StageContext, StageParams


async def in_writer(pool, fn, *args):
    """``fn(*args)`` in the sink's writer thread pool. The write is shielded from
    the caller's cancellation: the caller has already taken the data out of its
    buffer, so a write still queued behind another when a stop cancels the
    timed flush must run, not be dropped (that lost whole buffers of lines)."""
    return await asyncio.shield(asyncio.get_running_loop().run_in_executor(pool, fn, *args))


class FileSinkParams(StageParams):
    path: str = Field(min_length=1, description="output file, relative to the config folder")
    topics: list[str] | None = Field(None, description="topics to write; null = every wired topic")
    status: bool = Field(False, description="also write the runtime's status messages")


class FileSink(Sink):
    """A sink writing the topics it is wired to (or the ``topics`` subset) into one file."""

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        # An instance attribute shadowing the class default: the runtime asks the instance.
        self.wants_status = bool(p.status)  # type: ignore[misc]
        self._topics: frozenset[str] | None = frozenset(p.topics) if p.topics is not None else None

    def demand(self) -> set[str] | None:
        return set(self._topics) if self._topics is not None else None

    def wants(self, topic: str) -> bool:
        return self._topics is None or topic in self._topics

    def check_output(self, path: Path, *, writable: bool = False) -> None:
        """Warn about ``topics`` not wired in; refuse a directory or a missing parent folder."""
        if self._topics is not None and self.ctx.topics:
            unknown = sorted(self._topics - set(self.ctx.topics))
            if unknown:
                self.ctx.log.warning("%s: topics %s are not wired into this sink (wired: %s)",
                                     self.ctx.node, unknown, ", ".join(self.ctx.topics))
        if path.is_dir():
            raise ConfigError(Problem(str(path), 0, f"{self.ctx.node}: output path is a directory"))
        parent = path.parent
        while not parent.exists() and parent != parent.parent:
            parent = parent.parent
        if not parent.is_dir():
            raise ConfigError(Problem(str(path), 0, f"{self.ctx.node}: {parent} is not a directory"))
        if writable and not os.access(parent if not path.exists() else path, os.W_OK):
            raise ConfigError(Problem(str(path), 0, f"{self.ctx.node}: not writable"))

    async def stop_flusher(self) -> None:
        """Cancel the sink's timed-flush task (``self._flusher``), if any, and wait until it is gone."""
        task, self._flusher = getattr(self, "_flusher", None), None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
