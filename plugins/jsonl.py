"""``jsonl``: write every consumed message as one JSON line (``encode_event``).

Lines are buffered and written by a worker thread (a slow disk or a stdout pipe
never blocks the event loop): the buffer is flushed ``flush_interval`` seconds
after the first line written into it (at most ~100 ms by default), when it
grows past ``max_buffer`` bytes (then ``consume`` waits for the write: that is
the back-pressure, nothing grows without bound), and on ``stop()``.

``path: "-"`` writes to standard output. ``status: true`` also writes the
runtime's ``status`` messages (topic ``status``).

Faults. A file is never truncated by the sink's successor (a restart after
an error, a hot-swap: the runtime hands it ``state()``, which names the file
being written): it is appended to, so a full disk followed by a restart
keeps what was written before. A
failed write (disk full, I/O error) is cut back to the file's last whole
line, so the file always reads as complete JSON lines, and the error fails
the next ``consume`` (reported on ``status``; the sink is restarted with
backoff and tries again).
"""

from __future__ import annotations

import asyncio
import os
import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import IO, Any, ClassVar

from pydantic import Field

from bioai2d.errors import StageError, UserError
from bioai2d.messages import Message, encode_event
from bioai2d.stage import StageContext, StageParams

from .filesink import FileSink, FileSinkParams, in_writer


class JsonlSink(FileSink):
    description: ClassVar[str] = "Write events as JSON lines to a file or stdout"
    inputs: ClassVar[dict[str, type[Message]]] = {"events": Message}
    outputs: ClassVar[dict[str, type[Message]]] = {}

    class Params(FileSinkParams):
        path: str = Field(min_length=1, description='output file (relative to the config folder); "-" = stdout')
        flush_interval: float = Field(0.1, ge=0, le=60, allow_inf_nan=False,
                                      description="seconds a written line may wait in the buffer; 0 = flush every line")
        append: bool = Field(False, description="append to an existing file instead of replacing it")
        max_buffer: int = Field(1 << 20, ge=1, description="bytes buffered before consume() waits for the write")

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        self._path: Path | None = None if p.path == "-" else ctx.resolve(p.path)
        self._file: IO[str] | IO[bytes] | None = None
        self._buf: list[str] = []
        self._size = 0
        # One worker thread: writes (and the close) run one at a time, in order,
        # even if the coroutine that submitted one is cancelled meanwhile.
        self._writer: ThreadPoolExecutor | None = None
        self._dirty = asyncio.Event()
        self._flusher: asyncio.Task[None] | None = None
        self._closed = False
        self._error: Exception | None = None
        self.lines = 0  # lines handed to the file so far (for tests/metrics)
        self._continue = False  # a predecessor was writing this file: append to it
        self._opened = False  # this instance opened its file (so a successor must not truncate it)

    # A successor (restart after an error, hot-swap) continues the same file rather than replacing it.
    def state(self) -> Any:
        return {"path": str(self._path)} if self._path is not None and self._opened else None

    def restore(self, state: Any) -> None:
        if isinstance(state, dict) and self._path is not None and state.get("path") == str(self._path):
            self._continue = True

    def metrics(self) -> dict[str, float]:
        return {"lines": self.lines}

    @property
    def path(self) -> Path | None:
        """The resolved output file, or None for stdout."""
        return self._path

    # ----------------------------------------------------------------- setup

    def prepare(self) -> None:
        if self._path is not None:
            self.check_output(self._path, writable=True)

    async def start(self) -> None:
        if self._path is None:
            self._file = sys.stdout
        else:
            try:
                self._path.parent.mkdir(parents=True, exist_ok=True)
                # Unbuffered binary: a failed write leaves nothing hidden in a
                # buffer that a later flush or close would add after the cut.
                keep = self.params.append or self._continue
                self._file = open(self._path, "ab" if keep else "wb", buffering=0)
                self._opened = True
            except OSError as exc:
                raise UserError.at(self._path, 0, f"cannot open for writing: {exc.strerror or exc}") from None
        self._writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix=f"bioai2d-{self.ctx.node}")
        self._closed = False
        if self.params.flush_interval > 0:
            self._flusher = asyncio.create_task(self._flush_loop(), name=f"bioai2d:{self.ctx.node}:flush")
        if self._buf:
            self._dirty.set()

    async def stop(self) -> None:
        await self.stop_flusher()
        await self._flush()
        self._closed = True
        f, self._file = self._file, None
        writer, self._writer = self._writer, None
        if writer is not None:
            if f is not None and f is not sys.stdout:
                await asyncio.get_running_loop().run_in_executor(writer, f.close)
            writer.shutdown(wait=False)

    # --------------------------------------------------------------- writing

    async def consume(self, port: str, topic: str, msg: Message) -> None:
        if self._error is not None:
            exc, self._error = self._error, None
            raise StageError(f"{self.ctx.node}: writing {self._path or 'stdout'} failed: {exc}") from exc
        if not self.wants(topic):
            return
        self._append(encode_event(msg, topic))
        if self.params.flush_interval == 0 or self._size >= self.params.max_buffer:
            await self._flush()

    def publish_status(self, msg: Message) -> None:
        if self.wants_status and not self._closed:
            self._append(encode_event(msg, "status"))

    def _append(self, line: str) -> None:
        self._buf.append(line)
        self._size += len(line) + 1
        self._dirty.set()

    async def _flush_loop(self) -> None:
        try:
            while True:
                await self._dirty.wait()
                await asyncio.sleep(self.params.flush_interval)
                await self._flush()
        except Exception as exc:  # e.g. disk full: fail the next consume(), visibly
            self._error = exc

    async def _flush(self) -> None:
        self._dirty.clear()
        if not self._buf or self._file is None or self._writer is None:
            return
        lines, self._buf, self._size = self._buf, [], 0
        self.lines += len(lines)
        text = "\n".join(lines) + "\n"
        await in_writer(self._writer, self._write, self._file, text)

    @staticmethod
    def _write(f: IO[str] | IO[bytes], text: str) -> None:
        if f is sys.stdout or not hasattr(f, "fileno") or "b" not in getattr(f, "mode", ""):
            f.write(text)  # type: ignore[arg-type]
            f.flush()
            return
        fd = f.fileno()
        start = os.fstat(fd).st_size
        view = memoryview(text.encode("utf-8"))
        try:
            while view:
                n = os.write(fd, view)
                view = view[n:]
        except OSError:
            try:  # back to the last whole line: the file stays valid JSON lines
                os.ftruncate(fd, start)
            except OSError:
                pass
            raise
