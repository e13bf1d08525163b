"""Stage discovery through the ``bioai2d.plugins`` entry-point group.

The core never imports a stage by module path: YAML names a stage by its
registered name, so a third-party package adds a stage by declaring an entry
point, without touching bioai2d.
"""

from __future__ import annotations

from functools import lru_cache
from importlib.metadata import EntryPoint, entry_points

from .errors import PluginError
from .stage import Sink, Source, Stage, StageParams, Transform

GROUP = "bioai2d.plugins"


_LOCAL: dict[str, type[Stage]] = {}


def register(name: str, cls: type[Stage]) -> None:
    """Register a stage class in this process only (embedding applications, tests).

    Installed packages use the entry-point group instead; a local registration
    shadows an entry point of the same name.
    """
    check_contract(name, cls)
    _LOCAL[name] = cls


def unregister(name: str) -> None:
    _LOCAL.pop(name, None)


def available() -> dict[str, EntryPoint | type[Stage]]:
    """Registered stage names → entry points (not loaded) or locally registered classes."""
    found: dict[str, EntryPoint | type[Stage]] = {ep.name: ep for ep in entry_points(group=GROUP)}
    found.update(_LOCAL)
    return found


@lru_cache(maxsize=None)
def _load(name: str, value: str) -> type[Stage]:
    ep = EntryPoint(name=name, value=value, group=GROUP)
    try:
        cls = ep.load()
    except Exception as exc:  # a broken third-party package must not crash validation
        raise PluginError(f"plugin {name!r} ({value}) failed to import: {exc}") from exc
    check_contract(name, cls)
    return cls


def load(name: str) -> type[Stage]:
    """The stage class registered as ``name``; PluginError if unknown or broken."""
    eps = available()
    if name not in eps:
        known = ", ".join(sorted(eps)) or "none"
        raise PluginError(f"unknown plugin {name!r} (installed: {known})")
    found = eps[name]
    return found if isinstance(found, type) else _load(name, found.value)


def check_contract(name: str, cls: object) -> None:
    """Refuse a class that does not honour the stage contract, with the reason."""
    if not (isinstance(cls, type) and issubclass(cls, (Transform, Source, Sink))):
        raise PluginError(f"plugin {name!r}: {cls!r} is not a Transform, Source or Sink")
    params = getattr(cls, "Params", None)
    if not (isinstance(params, type) and issubclass(params, StageParams)):
        raise PluginError(f"plugin {name!r}: Params must subclass bioai2d.stage.StageParams")
    if params.model_config.get("extra") != "forbid":
        raise PluginError(f"plugin {name!r}: Params must forbid unknown keys (extra='forbid')")
    for ports in (cls.inputs, cls.outputs):
        for port, typ in ports.items():
            from .messages import Message

            if not (isinstance(typ, type) and issubclass(typ, Message)):
                raise PluginError(f"plugin {name!r}: port {port!r} is not typed by a Message class")
