"""YAML graph config → validated, line-annotated models.

A config names nodes by role; each node picks a registered plugin, gives its
params and wires its input ports to other nodes' output ports::

    nodes:
      source:  {plugin: replay, params: {path: ../data/demo.csv}}
      filter:  {plugin: bandpass, inputs: {samples: source.samples}}
      ws:      {plugin: websocket, inputs: {events: [locator.touch, spikes.spike]}}

An input may also be a mapping ``{from: node.port, policy: drop_oldest, capacity: 16}``.

Every problem is collected (not only the first) as ``FILE:LINE: message``: the
YAML is composed by hand so each value keeps the line it came from, and
pydantic's error locations are mapped back onto those lines.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from . import registry
from .errors import ConfigError, PluginError, Problem
from .messages import Message
from .stage import Sink, Source, Stage, StageParams, Transform

Loc = tuple[Any, ...]

# ---------------------------------------------------------------------------
# YAML with line numbers


class _Lines:
    """Maps a path of keys/indices in the loaded document to its 1-based line."""

    def __init__(self) -> None:
        self.map: dict[Loc, int] = {}

    def line(self, loc: Loc) -> int:
        # The deepest prefix of ``loc`` that exists: an unknown or missing key is
        # reported on the line of the mapping that should (not) hold it.
        loc = tuple(loc)
        while loc:
            if loc in self.map:
                return self.map[loc]
            loc = loc[:-1]
        return self.map.get((), 1)


def _construct(node: yaml.Node, loc: Loc, lines: _Lines, problems: list[Problem], file: str) -> Any:
    lines.map[loc] = node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        out: dict[Any, Any] = {}
        for knode, vnode in node.value:
            key = yaml.SafeLoader.construct_object(_SCALAR_LOADER, knode)  # type: ignore[arg-type]
            if key in out:
                problems.append(Problem(file, knode.start_mark.line + 1, f"duplicate key {key!r}"))
            out[key] = _construct(vnode, loc + (key,), lines, problems, file)
            lines.map[loc + (key,)] = knode.start_mark.line + 1
        return out
    if isinstance(node, yaml.SequenceNode):
        return [_construct(v, loc + (i,), lines, problems, file) for i, v in enumerate(node.value)]
    return yaml.SafeLoader.construct_object(_SCALAR_LOADER, node)  # type: ignore[arg-type]


_SCALAR_LOADER = yaml.SafeLoader("")


def load_yaml(text: str, file: str) -> tuple[Any, _Lines]:
    """Parse YAML keeping lines; a syntax error becomes a located ConfigError."""
    lines = _Lines()
    problems: list[Problem] = []
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark is not None else 0
        msg = getattr(exc, "problem", None) or str(exc)
        raise ConfigError(Problem(file, line, f"invalid YAML: {msg}")) from None
    if node is None:
        raise ConfigError(Problem(file, 1, "the config is empty"))
    data = _construct(node, (), lines, problems, file)
    if problems:
        raise ConfigError(problems)
    return data, lines


# ---------------------------------------------------------------------------
# The file's schema (structure only; each stage validates its own params)


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class InputEntry(_Strict):
    from_: str = Field(alias="from")
    policy: Literal["lossless", "drop_oldest"] | None = None
    capacity: int | None = Field(default=None, ge=1)


InputValue = str | InputEntry | list[str | InputEntry]


class NodeEntry(_Strict):
    plugin: str
    params: dict[str, Any] = Field(default_factory=dict)
    inputs: dict[str, InputValue] = Field(default_factory=dict)


class MetricsOptions(_Strict):
    """The Prometheus endpoint (``runtime.metrics``; absent = off). Loopback unless said otherwise."""

    host: str = "127.0.0.1"
    port: int = Field(default=9464, ge=0, le=65535)


class RuntimeOptions(_Strict):
    #: Default capacity of every edge, in messages (blocks, spikes, ...).
    queue_capacity: int = Field(default=64, ge=1)
    #: Demand-driven pruning: never call a stage none of whose outputs is wanted.
    prune: bool = True
    #: Activity gating: stages that declare ``gating`` skip work that cannot
    #: change their output while the signal is quiet (the spike detector's
    #: noise correlations); off only to measure what it saves (``bioai2d bench``).
    gate: bool = True
    #: Fusion: run a transform fed by one producer inline in that producer's
    #: task instead of through a queue (bioai2d/runtime/engine.py); off only to
    #: measure what it saves (``bioai2d bench``).
    fuse: bool = True
    #: Watch the config file and hot-reload when it changes (SIGHUP always works).
    watch: bool = True
    watch_interval: float = Field(default=1.0, gt=0)
    #: Supervision: first restart delay and its cap (doubling in between).
    backoff_initial: float = Field(default=0.1, gt=0)
    backoff_max: float = Field(default=5.0, gt=0)
    #: Seconds the graph may take to drain at shutdown or before a hot-swap.
    drain_timeout: float = Field(default=5.0, gt=0)
    #: Seconds between ``stats`` events on the ``status`` topic (``bioai2d run``); 0 = none.
    stats_interval: float = Field(default=10.0, ge=0, allow_inf_nan=False)
    #: Prometheus text-format endpoint at http://HOST:PORT/metrics; null (the default) = off.
    metrics: MetricsOptions | None = None


class ConfigFile(_Strict):
    version: Literal[1] = 1
    nodes: dict[str, NodeEntry]
    runtime: RuntimeOptions = Field(default_factory=RuntimeOptions)
    #: The pad's sensor profile: a file relative to the config, or an inline
    #: mapping (bioai2d.sensor.profile); absent = the packaged default.
    sensor: str | dict[str, Any] | None = None


# ---------------------------------------------------------------------------
# The validated graph


@dataclass(frozen=True)
class EdgeSpec:
    src: str
    src_port: str
    dst: str
    dst_port: str
    policy: str
    capacity: int
    line: int

    @property
    def topic(self) -> str:
        """A published message's topic is its producing output port's name."""
        return self.src_port

    def key(self) -> tuple[str, str, str, str, str, int]:
        return (self.src, self.src_port, self.dst, self.dst_port, self.policy, self.capacity)


@dataclass
class NodeSpec:
    name: str
    plugin: str
    cls: type[Stage]
    params: StageParams
    line: int

    @property
    def kind(self) -> str:
        return self.cls.kind

    def same_as(self, other: "NodeSpec") -> bool:
        return self.plugin == other.plugin and self.cls is other.cls and self.params == other.params


@dataclass
class GraphConfig:
    path: Path
    nodes: dict[str, NodeSpec]
    edges: list[EdgeSpec]
    runtime: RuntimeOptions
    order: list[str] = field(default_factory=list)  # topological
    #: The validated sensor profile (``sensor:``); None means the default. Stages see it as ``ctx.profile``.
    profile: Any = None

    @property
    def config_dir(self) -> Path:
        return self.path.parent

    def in_edges(self, node: str) -> list[EdgeSpec]:
        return [e for e in self.edges if e.dst == node]

    def out_edges(self, node: str) -> list[EdgeSpec]:
        return [e for e in self.edges if e.src == node]


# ---------------------------------------------------------------------------
# --set overrides


def parse_override(text: str) -> tuple[str, list[str], Any]:
    """``NODE.PARAM[.SUB]=VALUE`` → (node, [param, sub...], YAML-typed value)."""
    if "=" not in text:
        raise ConfigError(Problem("--set", 0, f"{text!r}: expected NODE.PARAM=VALUE"))
    lhs, value = text.split("=", 1)
    parts = lhs.strip().split(".")
    if len(parts) < 2 or not all(parts):
        raise ConfigError(Problem("--set", 0, f"{text!r}: expected NODE.PARAM=VALUE"))
    try:
        typed = yaml.safe_load(value) if value.strip() else ""
    except yaml.YAMLError:
        typed = value
    return parts[0], parts[1:], typed


def apply_overrides(data: Any, overrides: list[str]) -> list[Problem]:
    """Apply ``--set`` overrides to the raw document, before any validation."""
    problems: list[Problem] = []
    nodes = data.get("nodes") if isinstance(data, dict) else None
    for text in overrides:
        try:
            node, path, value = parse_override(text)
        except ConfigError as exc:
            problems.extend(exc.problems)
            continue
        if not isinstance(nodes, dict) or node not in nodes or not isinstance(nodes[node], dict):
            known = ", ".join(sorted(nodes)) if isinstance(nodes, dict) else "none"
            problems.append(Problem("--set", 0, f"{text!r}: no node {node!r} (nodes: {known})"))
            continue
        target = nodes[node].setdefault("params", {})
        for key in path[:-1]:
            target = target.setdefault(key, {}) if isinstance(target, dict) else None
            if target is None:
                break
        if not isinstance(target, dict):
            problems.append(Problem("--set", 0, f"{text!r}: {'.'.join(path[:-1])} is not a mapping"))
            continue
        target[path[-1]] = value
    return problems


# ---------------------------------------------------------------------------
# Loading


def _fmt_loc(loc: Loc) -> str:
    return ".".join(str(p) for p in loc if p not in ("function-after", "function-before"))


def _pyd_problems(
    exc: ValidationError, base: Loc, file: str, lines: _Lines, overridden: dict[Loc, str]
) -> list[Problem]:
    out = []
    for err in exc.errors():
        loc = base + tuple(err["loc"])
        # Union validation reports one error per member; keep the message short.
        where = _fmt_loc(tuple(err["loc"])) or _fmt_loc(base)
        msg = f"{where}: {err['msg']}"
        src = next((t for p, t in overridden.items() if loc[: len(p)] == p), None)
        if src is not None:
            out.append(Problem("--set", 0, f"{src!r}: {msg}"))
        else:
            out.append(Problem(file, lines.line(loc), msg))
    # pydantic lists one error per union member for the same place; dedupe.
    seen: set[tuple[str, int, str]] = set()
    uniq = []
    for p in out:
        k = (p.file, p.line, p.message)
        if k not in seen:
            seen.add(k)
            uniq.append(p)
    return uniq


#: Public names for the other loaders that report ``FILE:LINE`` problems the
#: same way (sensor profiles, scenarios, scene context).
pyd_problems = _pyd_problems
YamlLines = _Lines


def _parse_ref(ref: str) -> tuple[str, str] | None:
    if not isinstance(ref, str) or ref.count(".") != 1:
        return None
    node, port = ref.split(".")
    return (node, port) if node and port else None


def read_yaml_file(path: str | Path, what: str = "config") -> tuple[Any, "YamlLines"]:
    """Read a YAML file keeping lines; a missing or unreadable file is one located ConfigError.

    ``what`` names the kind of file in the message ("config", "sensor profile", ...).
    """
    file = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(Problem(file, 0, f"no such {what} file")) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(Problem(file, 0, f"cannot read {what}: {exc}")) from None
    return load_yaml(text, file)


def load_config(path: str | Path, overrides: list[str] | None = None, text: str | None = None) -> GraphConfig:
    """Read, validate and wire a graph config; ConfigError lists every problem found."""
    path = Path(path)
    file = str(path)
    data, lines = read_yaml_file(path) if text is None else load_yaml(text, file)
    overrides = overrides or []
    problems = apply_overrides(data, overrides)
    overridden: dict[Loc, str] = {}
    for o in overrides:
        try:
            node, ppath, _ = parse_override(o)
            overridden[("nodes", node, "params", *ppath)] = o
        except ConfigError:
            pass
    if problems:
        raise ConfigError(problems)
    if not isinstance(data, dict):
        raise ConfigError(Problem(file, 1, "the config must be a mapping with a 'nodes' key"))
    try:
        doc = ConfigFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_pyd_problems(exc, (), file, lines, overridden)) from None

    profile = None
    if doc.sensor is not None:
        # Imported here: the profile module reuses this module's YAML helpers.
        from .sensor.profile import resolve_sensor

        try:
            profile = resolve_sensor(doc.sensor, file=file, lines=lines, base_dir=path.parent)
        except ConfigError as exc:
            problems.extend(exc.problems)

    raw_nodes = data["nodes"]
    nodes: dict[str, NodeSpec] = {}
    for name, entry in doc.nodes.items():
        nline = lines.line(("nodes", name))
        if "." in name or not name:
            problems.append(Problem(file, nline, f"node name {name!r} must be non-empty and contain no '.'"))
            continue
        try:
            cls = registry.load(entry.plugin)
        except PluginError as exc:
            problems.append(Problem(file, lines.line(("nodes", name, "plugin")), str(exc)))
            continue
        try:
            params = cls.Params.model_validate(raw_nodes[name].get("params") or {})
        except ValidationError as exc:
            problems.extend(_pyd_problems(exc, ("nodes", name, "params"), file, lines, overridden))
            continue
        nodes[name] = NodeSpec(name, entry.plugin, cls, params, nline)

    edges: list[EdgeSpec] = []
    for name, entry in doc.nodes.items():
        spec = nodes.get(name)
        for in_port, value in entry.inputs.items():
            iloc = ("nodes", name, "inputs", in_port)
            items = value if isinstance(value, list) else [value]
            if spec is not None and in_port not in spec.cls.inputs:
                ports = ", ".join(spec.cls.inputs) or "none"
                problems.append(
                    Problem(file, lines.line(iloc), f"{name}: plugin {spec.plugin!r} has no input port {in_port!r} (inputs: {ports})")
                )
                continue
            for i, item in enumerate(items):
                loc = iloc + (i,) if isinstance(value, list) else iloc
                line = lines.line(loc)
                ref = item.from_ if isinstance(item, InputEntry) else item
                parsed = _parse_ref(ref)
                if parsed is None:
                    problems.append(Problem(file, line, f"{name}.{in_port}: {ref!r} is not of the form NODE.PORT"))
                    continue
                src, src_port = parsed
                if src not in doc.nodes:
                    problems.append(Problem(file, line, f"{name}.{in_port}: dangling edge, no node {src!r}"))
                    continue
                src_spec = nodes.get(src)
                if spec is None or src_spec is None:
                    continue  # already reported
                if src_port not in src_spec.cls.outputs:
                    ports = ", ".join(src_spec.cls.outputs) or "none"
                    problems.append(
                        Problem(file, line, f"{name}.{in_port}: dangling edge, {src!r} ({src_spec.plugin}) has no output port {src_port!r} (outputs: {ports})")
                    )
                    continue
                out_t, in_t = src_spec.cls.outputs[src_port], spec.cls.inputs[in_port]
                if not issubclass(out_t, in_t):
                    problems.append(
                        Problem(file, line, f"{name}.{in_port}: port type mismatch, {src}.{src_port} carries {out_t.__name__} but {in_port!r} takes {in_t.__name__}")
                    )
                    continue
                policy = (item.policy if isinstance(item, InputEntry) else None) or "lossless"
                cap = (item.capacity if isinstance(item, InputEntry) else None) or doc.runtime.queue_capacity
                edges.append(EdgeSpec(src, src_port, name, in_port, policy, cap, line))
        if spec is not None and issubclass(spec.cls, (Transform, Sink)):
            for port in spec.cls.inputs:
                if port not in entry.inputs:
                    problems.append(Problem(file, spec.line, f"{name}: input port {port!r} is not connected"))

    order, cycle = _toposort(list(nodes), edges)
    if cycle:
        problems.append(Problem(file, nodes[cycle[0]].line, f"cycle in the graph: {' -> '.join(cycle + [cycle[0]])}"))
    if not any(issubclass(s.cls, Source) for s in nodes.values()) and nodes:
        problems.append(Problem(file, lines.line(("nodes",)), "the graph has no source"))
    if problems:
        raise ConfigError(problems)
    return GraphConfig(path=path, nodes=nodes, edges=edges, runtime=doc.runtime, order=order, profile=profile)


def _toposort(names: list[str], edges: list[EdgeSpec]) -> tuple[list[str], list[str]]:
    """Kahn's order; if a cycle remains, one cycle's nodes (for the message)."""
    succ: dict[str, list[str]] = {n: [] for n in names}
    indeg = {n: 0 for n in names}
    for e in edges:
        succ[e.src].append(e.dst)
        indeg[e.dst] += 1
    ready = [n for n in names if indeg[n] == 0]
    order: list[str] = []
    while ready:
        n = ready.pop(0)
        order.append(n)
        for m in succ[n]:
            indeg[m] -= 1
            if indeg[m] == 0:
                ready.append(m)
    if len(order) == len(names):
        return order, []
    # Walk successors inside the remainder until a node repeats: that is a cycle.
    rest = {n for n in names if n not in order}
    node = min(rest, key=names.index)
    path: list[str] = []
    while node not in path:
        path.append(node)
        node = next(m for m in succ[node] if m in rest)
    return order, path[path.index(node):]


def describe_plugin(name: str) -> dict[str, Any]:
    """Ports and parameter schema of an installed stage (for ``bioai2d plugins``)."""
    cls = registry.load(name)
    return {
        "name": name,
        "kind": cls.kind,
        "description": cls.description or next(iter((cls.__doc__ or "").strip().splitlines()), ""),
        "inputs": {p: t.__name__ for p, t in cls.inputs.items()},
        "outputs": {p: t.__name__ for p, t in cls.outputs.items()},
        "params": cls.Params.model_json_schema(),
    }


__all__ = [
    "ConfigFile",
    "EdgeSpec",
    "GraphConfig",
    "Message",
    "NodeSpec",
    "RuntimeOptions",
    "describe_plugin",
    "load_config",
]
