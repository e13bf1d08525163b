"""What an agent backend is, and how the agent stage finds one (entry-point group ``bioai2d.agent_backends``).

A backend turns a :class:`Request` (the scene context and one tactile cue)
into a validated :class:`~bioai2d.agent.reply.AgentReply`. Two kinds:

* *local* (``local = True``): answers synchronously, without I/O, in well under
  a millisecond (``answer_now``). The stage calls it inside ``process()``, so
  its events are a function of the sample stream (replays reproduce them).
* *remote*: ``await answer(request)`` does network I/O; the stage runs it in
  its async worker, never in the signal path. It raises :class:`BackendError`
  when it cannot answer (after its own retries), and the stage falls back to
  the embedded ``rules`` backend.

Like stages, a backend declares a pydantic ``Params`` (``extra="forbid"``),
validated with the scene config; a third-party package adds one by declaring
an entry point in the group below, e.g. ``anthropic = "pkg.mod:Backend"``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from functools import lru_cache
from importlib.metadata import entry_points
from pathlib import Path
from typing import Any, Callable, ClassVar

from pydantic import BaseModel, ConfigDict

from ..errors import PluginError, StageError
from .context import SceneContext
from .cue import Cue
from .reply import AgentReply

GROUP = "bioai2d.agent_backends"


class BackendParams(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class BackendError(StageError):
    """A remote backend could not answer; ``reason`` is a short machine-readable word."""

    def __init__(self, message: str, reason: str = "error", attempts: int = 0):
        super().__init__(message)
        self.reason = reason
        self.attempts = attempts
        #: Seconds the server asked us to wait (HTTP Retry-After), 0 if it did not say.
        self.retry_after = 0.0


@dataclass(frozen=True)
class Request:
    context: SceneContext | None
    cue: Cue


def _noop(*_a: Any, **_k: Any) -> None:
    return None


@dataclass
class BackendEnv:
    """What the stage lends a backend: where the config lives, a logger, a status hook."""

    config_dir: Path = field(default_factory=Path.cwd)
    log: logging.Logger = field(default_factory=lambda: logging.getLogger("bioai2d.agent"))
    report: Callable[..., None] = _noop

    def resolve(self, path: str | Path) -> Path:
        p = Path(path).expanduser()
        return p if p.is_absolute() else self.config_dir / p


class Backend:
    name: ClassVar[str] = "backend"
    local: ClassVar[bool] = False

    class Params(BackendParams):
        pass

    def __init__(self, params: BackendParams, env: BackendEnv):
        self.params = params
        self.env = env
        self.stats: dict[str, Any] = {}

    def prepare(self) -> None:
        """Synchronous checks at graph build (no network); :class:`BackendError` if unusable.

        Not a config error: the daemon starts anyway and the rules backend answers.
        """
        return None

    async def start(self) -> None:
        """Async readiness check in the worker (is the endpoint reachable?); BackendError if not."""
        return None

    def answer_now(self, request: Request) -> AgentReply:
        raise NotImplementedError(f"backend {self.name!r} is not local")

    async def answer(self, request: Request) -> AgentReply:
        return self.answer_now(request)

    async def close(self) -> None:
        return None

    def describe(self) -> dict[str, Any]:
        """JSON-ready facts for status events (model, endpoint; never a key)."""
        return {"backend": self.name}


_LOCAL: dict[str, type[Backend]] = {}


def register(name: str, cls: type[Backend]) -> None:
    """Register a backend in this process only (tests, embedding)."""
    _LOCAL[name] = cls


def available() -> list[str]:
    return sorted({ep.name for ep in entry_points(group=GROUP)} | set(_LOCAL))


@lru_cache(maxsize=None)
def _load_ep(name: str, value: str) -> type[Backend]:
    from importlib.metadata import EntryPoint

    try:
        cls = EntryPoint(name=name, value=value, group=GROUP).load()
    except Exception as exc:
        raise PluginError(f"agent backend {name!r} ({value}) failed to import: {exc}") from exc
    if not (isinstance(cls, type) and issubclass(cls, Backend)):
        raise PluginError(f"agent backend {name!r}: {cls!r} is not a bioai2d.agent.backend.Backend")
    if cls.Params.model_config.get("extra") != "forbid":
        raise PluginError(f"agent backend {name!r}: Params must forbid unknown keys")
    return cls


def load(name: str) -> type[Backend]:
    if name in _LOCAL:
        return _LOCAL[name]
    for ep in entry_points(group=GROUP):
        if ep.name == name:
            return _load_ep(ep.name, ep.value)
    raise PluginError(f"unknown agent backend {name!r} (installed: {', '.join(available()) or 'none'})")
