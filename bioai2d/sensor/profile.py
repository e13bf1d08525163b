"""Sensor profiles: one pad, described in YAML, validated once, shared by every stage.

A profile says what the pad *is*: its size, where its four electrodes sit, its
film (sheet resistance and thickness non-uniformity), its ADC, its hairs, the
triboelectric parameters of the seed's Supp. Table 2, and the mains frequency
around it. The simulator turns it into signals; the locator and the force
estimate are calibrated for it; a recording carries it in its header.

Where it comes from:

* the packaged default, ``bioai2d/profiles/default.yaml`` (:func:`default_profile`);
  its values are exactly the model's defaults, so a profile file only needs the
  fields that differ;
* a file (:func:`load_profile`), e.g. ``bioai2d simulate --profile P``;
* a scene config's top-level ``sensor:`` key, a path relative to the config or
  an inline mapping (:func:`resolve_sensor`), which reaches every stage as
  ``ctx.profile``.

Units follow DESIGN.md (positions mm, time s, voltages V, force N); the
triboelectric parameters are SI, as in Supp. Table 2.

Validation reports every problem as ``FILE:LINE: field: message`` through the
config loader's line-keeping YAML reader, so an impossible value (a negative
resistance, an electrode off the pad, a sample rate below twice the band's
upper edge) is refused with the field named where it was written.
"""

from __future__ import annotations

import functools
import math
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from ..errors import ConfigError, Problem

#: The packaged default profile (package data, so it ships in the wheel).
DEFAULT_PROFILE_PATH = Path(__file__).resolve().parent.parent / "profiles" / "default.yaml"

#: Electrode names in channel order (channel k is electrode E(k+1)).
ELECTRODE_NAMES = ("E1", "E2", "E3", "E4")
# Default electrode positions in units of (W, H) (DESIGN.md: E1 (W,H), E2 (W,0), E3 (0,0), E4 (0,H)).
_CORNERS = {"E1": (1.0, 1.0), "E2": (1.0, 0.0), "E3": (0.0, 0.0), "E4": (0.0, 1.0)}

Loc = tuple[Any, ...]


class _Strict(BaseModel):
    # frozen: a profile is shared by every stage and compared on reload
    model_config = ConfigDict(extra="forbid", frozen=True)


def _pos(default: float, desc: str, **kw: Any) -> Any:
    return Field(default, gt=0, allow_inf_nan=False, description=desc, **kw)


class PadProfile(_Strict):
    width: float = _pos(100.0, "pad width, E3 -> E2 (mm)", le=10000)
    height: float = _pos(100.0, "pad height, E3 -> E4 (mm)", le=10000)


class ElectrodeProfile(_Strict):
    """Electrode positions in mm in the pad frame; an omitted one sits at its DESIGN.md corner."""

    E1: tuple[float, float] | None = None
    E2: tuple[float, float] | None = None
    E3: tuple[float, float] | None = None
    E4: tuple[float, float] | None = None


class Nonuniformity(_Strict):
    """The film's thickness map, relative to its thickness at the centre (sheet conductance ~ thickness).

    ``model: edge`` - the coffee-ring rim of a drop-cast film (Supp. Fig. 15a):
    thickness ``1 + (edge_thickness - 1) * exp(-d / edge_width)`` at distance
    ``d`` (mm) from the nearest pad edge, times ``exp(marangoni * g)`` with
    ``g`` a smooth unit-variance random field of correlation length
    ``correlation`` mm (the Marangoni flow's uneven deposit; ``seed`` fixes
    which pad it is).

    ``model: grid`` - a measured map: ``path`` (a CSV of positive numbers,
    relative to the profile file; ``#`` comments allowed) or inline ``values``.
    Row k is at y = k * H / (rows - 1), so the first row is the E3-E2 edge;
    column j at x = j * W / (cols - 1). Bilinear in between.
    """

    model: Literal["edge", "grid"] = "edge"
    edge_thickness: float = _pos(2.0, "rim thickness relative to the centre (coffee ring: > 1)", le=100)
    edge_width: float = _pos(8.0, "e-folding distance of the rim from the edge (mm)")
    marangoni: float = Field(0.0, ge=0, le=1, allow_inf_nan=False,
                             description="log-thickness std of the smooth random variation")
    correlation: float = _pos(15.0, "correlation length of the random variation (mm)")
    seed: int = Field(0, ge=0, description="which random pad (edge model with marangoni > 0)")
    path: str | None = Field(None, description="grid model: CSV file of relative thickness")
    values: tuple[tuple[float, ...], ...] | None = Field(None, description="grid model: inline rows")


class FilmProfile(_Strict):
    sheet_resistance: float = _pos(
        1.0e8, "sheet resistance at the film's centre (ohm/sq); the seed: the layer is > 100 MOhm")
    nodes: int = Field(101, ge=3, le=1001, description="resistor-network nodes per axis (Supp. Fig. 9)")
    nonuniformity: Nonuniformity | None = None


class AdcProfile(_Strict):
    rate: float = _pos(10000.0, "sample rate (Hz)", le=10_000_000)
    bits: int = Field(24, ge=1, le=32, description="resolution (bits)")
    range: tuple[float, float] = Field((-2.5, 2.5), description="input range [low, high] (V)")
    noise: float = Field(1.0e-5, ge=0, allow_inf_nan=False,
                         description="input-referred white noise (V rms); R_ex's own Johnson noise is ~9 uV at 10 kHz")
    r_ex: float = _pos(1.0e6, "input resistance from each electrode to ground, R_ex (ohm)")


class HairProfile(_Strict):
    """The hair array: a square lattice of pitch ``pitch`` covering the pad.

    ``recovery`` is a hair's viscoelastic time constant: the time it needs to
    bend into full contact under a sliding finger and to spring back upright
    after being released (so a stroke fast enough to leave a hair's cell
    before that has no time to make contact: the fall of the inverted U).
    ``stiffness * height`` is the contact force scale: the contact area is
    ``S * (1 - exp(-(F / (stiffness * height)) ** area_exponent))``.
    """

    pitch: float = _pos(2.0, "lattice pitch (mm)")
    height: float = _pos(5.0, "hair height (mm); the finger's approach starts there")
    stiffness: float = _pos(2000.0, "effective stiffness of the hairs under a fingertip (N/m)")
    area_exponent: float = _pos(0.5, "contact area growth exponent with force", le=2)
    recovery: float = _pos(0.018, "time constant to bend into contact and to recover (s)")
    variability: float = Field(0.7, ge=0, le=2, allow_inf_nan=False,
                               description="log-normal sigma of the hairs' recovery times")
    charge_variability: float = Field(0.1, ge=0, lt=1, allow_inf_nan=False,
                                      description="relative spread of the hairs' tribo-charge")
    fire_fraction: float = Field(0.5, gt=0, le=1, allow_inf_nan=False,
                                 description="fraction of full engagement a hair needs to fire")
    snap: float = _pos(3.0e-4, "release snap time scale, the current pulse's sigma (s)")
    contact_time: float = _pos(1.5e-3, "how long the skin closes on a bent hair before it slips off (s)")
    seed: int = Field(0, ge=0, description="which hairs are stiffer/charged more (the pad's own spread)")


class TriboProfile(_Strict):
    """Supp. Table 2 (SI units) and Supp. Note 1's capacitances."""

    eps_r: float = _pos(3.0, "composite relative permittivity of skin and dielectric 1 (eq. 15)")
    eps_r0: float = _pos(1.0, "relative permittivity of air (eq. 13)")
    d1: float = _pos(1.0e-4, "thickness of the contact capacitance (m)")
    sigma: float = _pos(8.0e-6, "tribo-charge surface density (C/m^2)")
    area: float = _pos(1.0e-5, "electrode size S (m^2)")
    c_d: float = _pos(2.0e-10, "dielectric capacitance of the hair C_D (F)")
    c_e: float = _pos(1.0e-11, "capacitance C_E (F)")
    air_gap: float = _pos(1.0e-3, "finger-hair distance at which contact begins (m); C_Air << C_Con there")


class SensorProfile(_Strict):
    version: Literal[1] = 1
    name: str = "default"
    description: str = ""
    pad: PadProfile = Field(default_factory=PadProfile)
    electrodes: ElectrodeProfile = Field(default_factory=ElectrodeProfile)
    film: FilmProfile = Field(default_factory=FilmProfile)
    adc: AdcProfile = Field(default_factory=AdcProfile)
    mains: Literal[50, 60] = Field(50, description="mains frequency (Hz)")
    band: tuple[float, float] = Field((50.0, 600.0), description="the pulses' band [low, high] (Hz)")
    hairs: HairProfile = Field(default_factory=HairProfile)
    tribo: TriboProfile = Field(default_factory=TriboProfile)

    @model_validator(mode="before")
    @classmethod
    def _corner_electrodes(cls, data: Any) -> Any:
        # An omitted electrode sits at its corner of *this* pad: fill it in, so the
        # profile (and a recording's header) always states all four positions.
        if not isinstance(data, dict):
            return data
        pad = data.get("pad") or {}
        get = pad.get if isinstance(pad, dict) else (lambda k, d: getattr(pad, k, d))
        W, H = get("width", 100.0), get("height", 100.0)
        el = data.get("electrodes")
        if el is None:
            el = {}
        if not (isinstance(el, dict) and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                             for v in (W, H))):
            return data  # malformed: leave it to the field validation to report
        filled = dict(el)
        for name, (ux, uy) in _CORNERS.items():
            if filled.get(name) is None:
                filled[name] = (ux * float(W), uy * float(H))
        return {**data, "electrodes": filled}

    # ------------------------------------------------------------- derived
    def electrode_positions(self) -> np.ndarray:
        """(4, 2) electrode positions in mm, channel order, defaults filled in."""
        W, H = self.pad.width, self.pad.height
        out = []
        for name in ELECTRODE_NAMES:
            p = getattr(self.electrodes, name)
            if p is None:
                ux, uy = _CORNERS[name]
                p = (ux * W, uy * H)
            out.append((float(p[0]), float(p[1])))
        return np.array(out)

    @property
    def lsb(self) -> float:
        lo, hi = self.adc.range
        return (hi - lo) / 2.0 ** self.adc.bits

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (a recording header carries this)."""
        return self.model_dump(mode="json")


# --------------------------------------------------------------------- checks


def check_profile(p: SensorProfile) -> list[tuple[Loc, str]]:
    """The cross-field checks pydantic's per-field constraints cannot express: (loc, message)."""
    out: list[tuple[Loc, str]] = []
    W, H = p.pad.width, p.pad.height
    lo, hi = p.band
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
        out.append((("band",), f"[{lo:g}, {hi:g}] Hz: need 0 < low < high"))
    elif p.adc.rate < 2 * hi:
        # reported where the user wrote it: at the rate, or at the band if only that was changed
        where = ("adc", "rate") if "rate" in p.adc.model_fields_set else ("band",)
        out.append((where, f"adc.rate {p.adc.rate:g} Hz is below twice the band's upper edge "
                           f"(2 x {hi:g} Hz = {2 * hi:g} Hz): the pulses would alias"))
    rlo, rhi = p.adc.range
    if not (math.isfinite(rlo) and math.isfinite(rhi) and rlo < rhi):
        out.append((("adc", "range"), f"[{rlo:g}, {rhi:g}] V: need low < high"))
    pos = p.electrode_positions()
    spacing = max(W, H) / (p.film.nodes - 1)
    for k, name in enumerate(ELECTRODE_NAMES):
        x, y = pos[k]
        if not (math.isfinite(x) and math.isfinite(y)):
            out.append((("electrodes", name), "position must be finite"))
        elif not (0 <= x <= W and 0 <= y <= H):
            out.append((("electrodes", name), f"({x:g}, {y:g}) mm is off the {W:g} x {H:g} mm pad"))
        for j in range(k):
            if np.hypot(*(pos[k] - pos[j])) < spacing:
                out.append((("electrodes", name), f"{name} and {ELECTRODE_NAMES[j]} are closer than one "
                                                  f"film node ({spacing:.3g} mm): they would short"))
    h = p.hairs
    if h.pitch > min(W, H) / 2:
        out.append((("hairs", "pitch"), f"{h.pitch:g} mm leaves fewer than two hairs across the pad"))
    if h.height * 1e-3 <= p.tribo.air_gap:
        out.append((("tribo", "air_gap"), f"{p.tribo.air_gap:g} m is not below the hair height "
                                          f"({h.height:g} mm)"))
    if h.contact_time * p.adc.rate < 2:
        out.append((("hairs", "contact_time"), f"{h.contact_time * 1e3:g} ms is shorter than two sample "
                                               f"periods at {p.adc.rate:g} Hz"))
    if h.snap * p.adc.rate < 2:
        out.append((("hairs", "snap"), f"{h.snap * 1e3:g} ms is shorter than two sample periods at "
                                       f"{p.adc.rate:g} Hz: the pulses would not be resolved"))
    nu = p.film.nonuniformity
    if nu is not None:
        base: Loc = ("film", "nonuniformity")
        if nu.model == "edge":
            for f in ("path", "values"):
                if getattr(nu, f) is not None:
                    out.append((base + (f,), "only the grid model takes a map; the edge model is parametric"))
            if nu.edge_width > min(W, H) / 2:
                out.append((base + ("edge_width",), f"{nu.edge_width:g} mm is more than half the pad"))
        else:
            if (nu.path is None) == (nu.values is None):
                out.append((base, "the grid model needs exactly one of path and values"))
            elif nu.values is not None:
                msg = _grid_problem(nu.values)
                if msg:
                    out.append((base + ("values",), msg))
    return out


def _grid_problem(values: tuple[tuple[float, ...], ...]) -> str | None:
    rows = len(values)
    cols = {len(r) for r in values}
    if rows < 2 or len(cols) != 1 or min(cols) < 2:
        return "need at least 2 x 2 values in rows of equal length"
    a = np.asarray(values, dtype=float)
    if not np.all(np.isfinite(a)) or np.any(a <= 0):
        return "every value must be a positive finite thickness"
    return None


# -------------------------------------------------------------------- loading


def _read_grid(path: Path) -> tuple[tuple[float, ...], ...]:
    """A CSV of numbers: ``#`` comments and blank lines skipped. ConfigError at FILE:LINE."""
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(Problem(str(path), 0, "no such thickness map file")) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(Problem(str(path), 0, f"cannot read thickness map: {exc}")) from None
    rows: list[tuple[float, ...]] = []
    width = None
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        try:
            row = tuple(float(c) for c in s.split(","))
        except ValueError:
            raise ConfigError(Problem(str(path), no, f"not a row of numbers: {s[:60]!r}")) from None
        if width is None:
            width = len(row)
        if len(row) != width:
            raise ConfigError(Problem(str(path), no, f"row has {len(row)} values, the first row {width}"))
        if not all(math.isfinite(v) and v > 0 for v in row):
            raise ConfigError(Problem(str(path), no, "every value must be a positive finite thickness"))
        rows.append(row)
    msg = _grid_problem(tuple(rows)) if rows else "no values"
    if msg:
        raise ConfigError(Problem(str(path), 0, msg))
    return tuple(rows)


def profile_from_data(data: Any, *, file: str, lines: Any, base: Loc = (),
                      base_dir: Path | None = None) -> SensorProfile:
    """Validate a loaded mapping (``lines`` from :func:`bioai2d.config.load_yaml`).

    ``base`` is where the mapping sits in its document (``("sensor",)`` for a
    config's inline profile), so every problem points at its own line. A grid
    map's ``path`` is read here (relative to ``base_dir``) and stored inline,
    so the profile is self-contained (a recording's header holds all of it).
    """
    from ..config import pyd_problems  # config imports this module lazily too

    if not isinstance(data, dict):
        raise ConfigError(Problem(file, lines.line(base), "a sensor profile must be a mapping"))
    try:
        prof = SensorProfile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(pyd_problems(exc, base, file, lines, {})) from None
    problems = [Problem(file, lines.line(base + loc), f"{'.'.join(map(str, loc))}: {msg}")
                for loc, msg in check_profile(prof)]
    if problems:
        raise ConfigError(problems)
    nu = prof.film.nonuniformity
    if nu is not None and nu.model == "grid" and nu.path is not None:
        where = Path(nu.path).expanduser()
        if not where.is_absolute():
            where = (base_dir or Path.cwd()) / where
        loc = base + ("film", "nonuniformity", "path")
        if not where.is_file():
            raise ConfigError(Problem(file, lines.line(loc), f"film.nonuniformity.path: no such file {str(where)!r}"))
        values = _read_grid(where)
        prof = prof.model_copy(update={"film": prof.film.model_copy(update={
            "nonuniformity": nu.model_copy(update={"values": values, "path": None})})})
    return prof


def load_profile(path: str | Path) -> SensorProfile:
    """Read and validate a profile file; ConfigError with one FILE:LINE line per problem.

    A bare name with no such file (``dense``, ``coffee_ring``, ``default``) is
    the packaged profile of that name, so a scenario can name one from a wheel."""
    from ..config import read_yaml_file

    path = Path(path)
    packaged = DEFAULT_PROFILE_PATH.parent / f"{path.name}.yaml"
    if not path.is_file() and path.suffix == "" and packaged.is_file():
        path = packaged
    data, lines = read_yaml_file(path, "sensor profile")
    return profile_from_data(data, file=str(path), lines=lines, base_dir=path.parent)


@functools.lru_cache(maxsize=1)
def default_profile() -> SensorProfile:
    """The packaged default profile (read once per process)."""
    return load_profile(DEFAULT_PROFILE_PATH)


def resolve_sensor(value: Any, *, file: str, lines: Any, loc: Loc = ("sensor",),
                   base_dir: Path) -> SensorProfile:
    """A config's ``sensor:`` value: absent -> the default, a string -> a profile file
    (relative to the config's folder), a mapping -> an inline profile."""
    if value is None:
        return default_profile()
    if isinstance(value, str):
        p = Path(value).expanduser()
        if not p.is_absolute():
            p = base_dir / p
        if not p.is_file():
            raise ConfigError(Problem(file, lines.line(loc), f"sensor: no such profile file {str(p)!r}"))
        return load_profile(p)
    if isinstance(value, dict):
        return profile_from_data(value, file=file, lines=lines, base=loc, base_dir=base_dir)
    raise ConfigError(Problem(file, lines.line(loc), "sensor: expected a profile file path or a mapping"))


__all__ = [
    "AdcProfile", "DEFAULT_PROFILE_PATH", "ELECTRODE_NAMES", "ElectrodeProfile", "FilmProfile",
    "HairProfile", "Nonuniformity", "PadProfile", "SensorProfile", "TriboProfile", "check_profile",
    "default_profile", "load_profile", "profile_from_data", "resolve_sensor",
]
