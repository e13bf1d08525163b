"""The plugin contract: what a stage declares and what the runtime calls.

Three kinds of stage:

* :class:`Transform` - pure per-message work: ``process(port, msg)`` is
  synchronous, does no I/O and never sleeps; it returns ``(out_port, message)``
  pairs. Its state can be handed to a successor (``state()``/``restore()``) for
  hot-swap. Kernels live in ``bioai2d.dsp``/``bioai2d.sensor``; a Transform is
  the thin adapter.
* :class:`Source` - async I/O that produces messages: ``await run(emit)``.
* :class:`Sink` - async I/O that consumes messages; it says which topics it
  currently wants through ``demand()``, and tells the runtime when that changes
  through ``ctx.demand_changed()``.

Every stage has a pydantic ``Params`` model (``extra="forbid"``) validated once
when the graph is loaded, never per message, and typed ports: ``inputs`` and
``outputs`` map a port name to the message class it carries. The topic of a
published message is the name of the output port that produced it.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Awaitable, Callable, ClassVar, Iterable

from pydantic import BaseModel, ConfigDict

from .messages import Message

Emitted = Iterable[tuple[str, Message]]
EmitFn = Callable[[str, Message], Awaitable[None]]


class StageParams(BaseModel):
    """Base for every stage's ``Params``: unknown keys are errors, values immutable."""

    model_config = ConfigDict(extra="forbid", frozen=True)


def _noop(*_a: Any, **_k: Any) -> None:
    return None


@dataclass
class StageContext:
    """What the runtime gives a stage: its name, where its config lives, and hooks.

    ``report(kind, **detail)`` publishes a ``status`` event for this node.
    ``demand_changed()`` (sinks) asks the runtime to recompute what must run.
    ``topics`` (sinks) are the topics wired into this sink, in config order.
    ``profile`` is the pad's :class:`~bioai2d.sensor.profile.SensorProfile`
    (the config's ``sensor:``; the packaged default when absent or None).
    """

    node: str
    config_dir: Path = field(default_factory=Path.cwd)
    report: Callable[..., None] = _noop
    demand_changed: Callable[[], None] = _noop
    topics: list[str] = field(default_factory=list)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("bioai2d"))
    profile: Any = None

    def __post_init__(self) -> None:
        if self.profile is None:
            # Imported here: the profile module imports the config module, which imports this one.
            from .sensor.profile import default_profile

            self.profile = default_profile()

    def resolve(self, path: str | Path) -> Path:
        """A path from the config, taken relative to the config file's folder."""
        p = Path(path).expanduser()
        return p if p.is_absolute() else (self.config_dir / p)


class Stage:
    """Common base. Subclass one of Transform, Source or Sink, not this."""

    kind: ClassVar[str] = "stage"
    description: ClassVar[str] = ""
    inputs: ClassVar[dict[str, type[Message]]] = {}
    outputs: ClassVar[dict[str, type[Message]]] = {}

    class Params(StageParams):
        pass

    def __init__(self, params: StageParams, ctx: StageContext):
        self.params = params
        self.ctx = ctx

    def prepare(self) -> None:
        """Called once when the graph is built, before anything runs.

        Open files and check resources here, raising :class:`~bioai2d.errors.UserError`
        (naming the file/line/field) for the user's mistakes, so that they are
        reported before the daemon starts rather than from a running task.
        """
        return None

    def metrics(self) -> dict[str, float]:
        """The stage's own counters and gauges (e.g. samples repaired), for ``stats`` and Prometheus.

        Called from the event loop every stats interval and on each scrape: it
        must be cheap and must not raise. Names are short snake_case words.
        """
        return {}

    # Hot-swap: a successor of the same plugin receives ``restore(old.state())``.
    def state(self) -> Any:
        return None

    def restore(self, state: Any) -> None:
        return None


class Transform(Stage):
    kind: ClassVar[str] = "transform"
    #: Run ``process`` in a worker thread (CPU-heavy stages: CWT, ONNX), so the
    #: event loop never blocks for long.
    offload: ClassVar[bool] = False

    def process(self, port: str, msg: Message) -> Emitted:
        raise NotImplementedError

    def flush(self) -> Emitted:
        """End of stream: emit whatever is still held back (e.g. an open pulse)."""
        return ()


class AsyncTransform(Transform):
    """A transform with an asynchronous side, for work that waits on the network (the LLM agent).

    ``process()`` stays synchronous and I/O-free: it decides, answers at once
    where it can, and hands the rest to the stage's own bounded queue. ``run``
    is a coroutine the runtime runs beside the node's input loop, for as long
    as that loop runs; it does the I/O and publishes through ``emit(port,
    msg)`` on the node's output ports (with back-pressure, like a source's).
    So the signal path never waits on the network, and results need no later
    input message to get out.

    At end of stream the runtime calls ``flush()`` and then waits for ``run``
    to return: the stage finishes its pending work, then returns. ``run`` is
    cancelled on a hot-swap or at shutdown: ``state()`` must include the work
    still pending, for the successor to redo it (a kept instance's ``run`` is
    simply started again). If ``run`` raises, the stage is restarted like any
    failing stage.

    ``offload`` must stay False: ``process`` hands work to ``run`` through
    objects of the event loop (an ``asyncio.Event``), which only the loop's
    thread may touch.
    """

    async def run(self, emit: EmitFn) -> None:
        return None


class Source(Stage):
    kind: ClassVar[str] = "source"

    async def run(self, emit: EmitFn) -> None:
        """Produce messages with ``await emit(port, msg)``; return when exhausted.

        ``emit`` applies back-pressure (and pauses during a hot-swap), so a
        source must not assume it returns at once. A message counts as
        delivered only once ``emit`` has returned: ``state()`` must describe
        the position after the last *returned* emit, so that a successor
        restored from it (after a hot-swap cancelled this ``run``) sends the
        pending message again, neither losing nor duplicating it.
        """
        raise NotImplementedError


class Sink(Stage):
    kind: ClassVar[str] = "sink"

    async def start(self) -> None:
        return None

    async def stop(self) -> None:
        return None

    async def consume(self, port: str, topic: str, msg: Message) -> None:
        raise NotImplementedError

    def demand(self) -> set[str] | None:
        """Topics this sink wants right now; ``None`` means every wired topic."""
        return None

    def publish_status(self, msg: Message) -> None:
        """Receive a ``status`` message from the runtime (non-blocking). Default: ignore."""
        return None

    #: Whether this sink wants the runtime's ``status`` topic delivered
    #: (a class default an instance may override from its params).
    wants_status: bool = False

    #: ``consume()`` never waits: it only hands the message on (the websocket
    #: sink queues a frame per client). The runtime then calls it right in the
    #: producer's task instead of queueing for the sink's own (fusion, see
    #: bioai2d/runtime/engine.py): one task switch less per message, and the
    #: message is handed on before the producer's other consumers run. A
    #: consume that does wait is still correct, but holds up its producer.
    nonblocking: ClassVar[bool] = False
