"""Forward model of the pad's resistive film: where does a touch's current go?

The seed (Supp. Note 3, Supp. Fig. 9) models the conductive layer as an M x N
rectangular resistor network; the pulse current injected where the hairs are
touched flows through the film to the four corner electrodes, each of which is
tied to ground through the ADC's input resistance R_ex (1 MOhm). The electrode
voltage is V_k = I_k * R_ex (eq. 18).

This module builds that network once and answers "which fraction of a unit
current injected at (x, y) reaches electrode k?" for any point, vectorised.

Discretisation. Nodes sit on a regular grid covering the W x H pad, corners
included. A link between two neighbouring nodes stands for the strip of film
between them: a strip of length ``dx`` and width ``dy`` of a film with sheet
resistance ``R_s`` (ohm per square) has resistance ``R_s * dx / dy``. Links
along the pad's boundary only carry half a strip (the node's cell is cut by
the edge), so their conductance is halved. This is the standard finite-volume
discretisation of the sheet, so the model converges as the grid is refined
(except at the point electrodes and injection points themselves, where a
point contact has a logarithmic spreading resistance: the split *fractions*
converge, the absolute node voltages there do not).

Electrodes are single corner nodes, so the node spacing plays the part of
the electrodes' contact size: the spreading resistance near each electrode
(which dominates the split: with point electrodes the ratios only span about
0.43-0.57 across the default pad) depends on ``nodes``. Keep a recording's
simulation and the locator on the same grid.

Reciprocity. With ``L`` the nodal conductance matrix (Laplacian of the links,
plus ``1/R_ex`` on the diagonal at the four corner nodes), unit injection at
node j gives node voltages ``v = L^{-1} e_j``, and the current to electrode k
is ``v[c_k] / R_ex``. ``L`` is symmetric, so ``v[c_k] = (L^{-1} e_{c_k})[j]``:
four solves (one per electrode) give the split for *every* injection node at
once. ``L`` is factorised once with SuperLU.

Frame (DESIGN.md): origin at E3; E1 (W, H), E2 (W, 0), E3 (0, 0), E4 (0, H);
channel k (0-based) is electrode E(k+1). Other electrode positions (a sensor
profile's ``electrodes``) are snapped to the nearest node.

Non-uniform film. A drop-cast film is thicker at its rim (the coffee-ring
effect) and uneven inside (Marangoni flow), Supp. Fig. 15a. The sheet
conductance is proportional to the local thickness, so ``thickness`` (a
``(nx, ny)`` map of thickness relative to the nominal one, at the nodes)
scales each link's conductance by the harmonic mean of its two end nodes'
thickness (the series resistance of a strip whose thickness changes between
them, to first order). :func:`thickness_map` builds that map from a profile's
``film.nonuniformity``; :func:`film_for_profile` builds (once) the film of a
profile.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from ..errors import ConfigError, InputError

#: Default sheet resistance (ohm/sq). The seed says the conductive layer is
#: > 100 MOhm, much larger than R_ex = 1 MOhm; with 1e8 ohm/sq the film
#: resistance between a touch point and a corner is a few hundred MOhm on a
#: 101 x 101 grid, so R_ex is a ~1 % correction in the interior (eq. 24/25).
DEFAULT_SHEET_RESISTANCE = 1.0e8
#: The ADC input resistance from each corner electrode to ground (ohm).
DEFAULT_R_EX = 1.0e6

# Corner electrode positions in units of (W, H), in channel order E1..E4.
ELECTRODES_UNIT = ((1.0, 1.0), (1.0, 0.0), (0.0, 0.0), (0.0, 1.0))

# How far outside the pad (as a fraction of the side) a point may lie and
# still be treated as on the edge: absorbs float round-off of callers.
_EDGE_TOL = 1e-9


def _positive(name: str, value: float) -> float:
    v = float(value)
    if not math.isfinite(v) or v <= 0:
        raise ConfigError(f"film: {name} must be a positive finite number, got {value!r}")
    return v


@dataclass(frozen=True)
class FilmSpec:
    """The parameters that define a film model (hashable, so models can be cached)."""

    width: float = 100.0
    height: float = 100.0
    nodes: tuple[int, int] = (101, 101)
    sheet_resistance: float = DEFAULT_SHEET_RESISTANCE
    r_ex: float = DEFAULT_R_EX


class Film:
    """The M x N resistor-network model of the pad (Supp. Fig. 9).

    ``nodes = (nx, ny)``: grid nodes along x (width) and y (height), corners
    included, so the node spacing is ``width / (nx - 1)``.

    The heavy work (assembly, factorisation, four solves) happens once in the
    constructor; :meth:`split`, :meth:`voltages` and :meth:`ratios` are cheap
    vectorised look-ups with bilinear interpolation between nodes. For repeated
    construction with the same parameters use :func:`get_film` (cached).
    """

    def __init__(
        self,
        width: float = 100.0,
        height: float = 100.0,
        nodes: tuple[int, int] | int = (101, 101),
        sheet_resistance: float = DEFAULT_SHEET_RESISTANCE,
        r_ex: float = DEFAULT_R_EX,
        *,
        electrodes: np.ndarray | None = None,
        thickness: np.ndarray | None = None,
    ):
        self.width = _positive("width", width)
        self.height = _positive("height", height)
        self.sheet_resistance = _positive("sheet_resistance", sheet_resistance)
        self.r_ex = _positive("r_ex", r_ex)
        if isinstance(nodes, (int, np.integer)):
            nodes = (int(nodes), int(nodes))
        try:
            nx, ny = (int(n) for n in nodes)
        except (TypeError, ValueError):
            raise ConfigError(f"film: nodes must be an int or a pair of ints, got {nodes!r}") from None
        if nx < 2 or ny < 2 or nx * ny > 4_000_000:
            raise ConfigError(f"film: nodes must be >= 2 per axis and <= 4e6 in total, got {nodes!r}")
        self.nodes = (nx, ny)
        self.spec = FilmSpec(self.width, self.height, self.nodes, self.sheet_resistance, self.r_ex)
        self.dx = self.width / (nx - 1)
        self.dy = self.height / (ny - 1)
        if electrodes is None:
            electrodes = [(ux * self.width, uy * self.height) for ux, uy in ELECTRODES_UNIT]
        el = np.asarray(electrodes, dtype=float)
        if el.shape != (4, 2) or not np.all(np.isfinite(el)):
            raise ConfigError(f"film: electrodes must be four finite (x, y) points, got {electrodes!r}")
        if np.any((el < 0) | (el > (self.width, self.height))):
            raise ConfigError(f"film: electrodes must lie on the {self.width:g} x {self.height:g} mm pad")
        ex = np.rint(el[:, 0] / self.dx).astype(int)
        ey = np.rint(el[:, 1] / self.dy).astype(int)
        # the nodes they are tied to (an electrode is one node; the spacing is its size)
        self._corner_nodes = np.array([self._node(i, j) for i, j in zip(ex, ey)])
        if len(set(self._corner_nodes.tolist())) != 4:
            raise ConfigError("film: two electrodes fall on the same film node")
        self.electrodes = np.column_stack([ex * self.dx, ey * self.dy])
        self.electrodes.setflags(write=False)
        if thickness is not None:
            t = np.asarray(thickness, dtype=float)
            if t.shape != (nx, ny) or not np.all(np.isfinite(t)) or np.any(t <= 0):
                raise ConfigError(f"film: thickness must be a positive finite ({nx}, {ny}) map")
            thickness = np.ascontiguousarray(t)
            thickness.setflags(write=False)
        self.thickness = thickness  # relative to nominal, [ix, iy]; None = uniform
        self._lu = spla.splu(self._assemble().tocsc())
        # We factorise L' = R_s * L (see _assemble), so L^{-1} e = R_s L'^{-1} e
        # and, by reciprocity, I_k(j) = R_s (L'^{-1} e_ck)_j / R_ex.
        rhs = np.zeros((nx * ny, 4))
        rhs[self._corner_nodes, np.arange(4)] = 1.0
        u = self._lu.solve(rhs)  # (nodes, 4) of L'^{-1} e_ck
        frac = u * (self.sheet_resistance / self.r_ex)
        # Kirchhoff: all injected current leaves through the four R_ex, so the
        # fractions sum to 1 up to solver round-off; renormalising removes
        # that round-off so that ratios are exactly consistent.
        frac /= frac.sum(axis=1, keepdims=True)
        # grid layout [ix, iy, k] for interpolation
        self._frac = np.ascontiguousarray(frac.reshape(ny, nx, 4).transpose(1, 0, 2))
        self._frac.setflags(write=False)

    # node numbering: j = iy * nx + ix (row-major in y)
    def _node(self, ix: int, iy: int) -> int:
        return int(iy) * self.nodes[0] + int(ix)

    def _assemble(self) -> sp.csr_matrix:
        """Nodal conductance matrix scaled by R_s (dimensionless, well conditioned)."""
        nx, ny = self.nodes
        gx = self.dy / self.dx  # conductance * R_s of a full-width x link
        gy = self.dx / self.dy
        idx = np.arange(nx * ny).reshape(ny, nx)
        # x links: between (ix, iy) and (ix+1, iy); half strip on the y edges
        wx = np.full((ny, nx - 1), gx)
        wx[0, :] *= 0.5
        wx[-1, :] *= 0.5
        # y links: between (ix, iy) and (ix, iy+1); half strip on the x edges
        wy = np.full((ny - 1, nx), gy)
        wy[:, 0] *= 0.5
        wy[:, -1] *= 0.5
        if self.thickness is not None:
            t = self.thickness.T  # (ny, nx), like idx
            wx *= 2 * t[:, :-1] * t[:, 1:] / (t[:, :-1] + t[:, 1:])
            wy *= 2 * t[:-1, :] * t[1:, :] / (t[:-1, :] + t[1:, :])
        a = np.concatenate([idx[:, :-1].ravel(), idx[:-1, :].ravel()])
        b = np.concatenate([idx[:, 1:].ravel(), idx[1:, :].ravel()])
        w = np.concatenate([wx.ravel(), wy.ravel()])
        n = nx * ny
        rows = np.concatenate([a, b])
        cols = np.concatenate([b, a])
        off = sp.coo_matrix((np.concatenate([-w, -w]), (rows, cols)), shape=(n, n))
        diag = np.bincount(a, weights=w, minlength=n) + np.bincount(b, weights=w, minlength=n)
        # the four electrodes' R_ex to ground, in the same R_s scaling
        diag[self._corner_nodes] += self.sheet_resistance / self.r_ex
        return (off + sp.diags(diag)).tocsr()

    # ------------------------------------------------------------------ queries
    def _locate(self, x, y):
        """Grid cell and bilinear weights for points (x, y) in mm (broadcast)."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=float), np.asarray(y, dtype=float))
        if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
            raise InputError("film: point coordinates must be finite")
        tx = self.width * _EDGE_TOL
        ty = self.height * _EDGE_TOL
        if np.any((x < -tx) | (x > self.width + tx) | (y < -ty) | (y > self.height + ty)):
            raise InputError(
                f"film: point outside the {self.width:g} x {self.height:g} mm pad"
            )
        nx, ny = self.nodes
        fx = np.clip(x / self.dx, 0.0, nx - 1)
        fy = np.clip(y / self.dy, 0.0, ny - 1)
        ix = np.minimum(np.floor(fx).astype(np.intp), nx - 2)
        iy = np.minimum(np.floor(fy).astype(np.intp), ny - 2)
        return ix, iy, fx - ix, fy - iy

    def split(self, x, y) -> np.ndarray:
        """Fractions of a current injected at (x, y) mm reaching E1..E4: shape ``(..., 4)``.

        Bilinear interpolation between nodes is the same as sharing the
        injected current among the cell's four nodes, so fractions still sum
        to 1 and are exact at the nodes.
        """
        ix, iy, ax, ay = self._locate(x, y)
        f = self._frac
        ax = ax[..., None]
        ay = ay[..., None]
        return (
            f[ix, iy] * (1 - ax) * (1 - ay)
            + f[ix + 1, iy] * ax * (1 - ay)
            + f[ix, iy + 1] * (1 - ax) * ay
            + f[ix + 1, iy + 1] * ax * ay
        )

    def voltages(self, x, y, current) -> np.ndarray:
        """Electrode voltages (V) for a current (A) injected at (x, y) mm: ``(..., 4)``.

        ``V_k = I_k * R_ex`` (eq. 18); ``current`` broadcasts against x, y.
        """
        return self.split(x, y) * (np.asarray(current, dtype=float)[..., None] * self.r_ex)

    def ratios(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """The seed's ratios rx = (V1+V2)/S and ry = (V1+V4)/S at (x, y) (eq. 22-23)."""
        f = self.split(x, y)
        s = f.sum(axis=-1)
        return (f[..., 0] + f[..., 1]) / s, (f[..., 0] + f[..., 3]) / s

    @property
    def node_fractions(self) -> np.ndarray:
        """Read-only ``(nx, ny, 4)`` split fractions at the grid nodes."""
        return self._frac

    def node_xy(self, ix, iy) -> tuple[np.ndarray, np.ndarray]:
        """Position in mm of grid node(s) (ix, iy)."""
        return np.asarray(ix) * self.dx, np.asarray(iy) * self.dy

    def effective_resistances(self, ix, iy) -> np.ndarray:
        """The seed's equivalent-circuit resistances R_1..R_4 (ohm) for injection at node(s).

        The network is not a star, but for a given injection node j the seed's
        circuit (Fig. 2j) holds exactly if R_k is *defined* as the film
        resistance seen by branch k: ``R_k = (V_j - V_k) / I_k`` with V_j the
        injection node's voltage and V_k = I_k R_ex the electrode's. One solve
        per point (it needs V_j), so this is for analysis and tests, not the hot
        path. Returns ``(..., 4)``.
        """
        ix = np.atleast_1d(np.asarray(ix, dtype=np.intp))
        iy = np.atleast_1d(np.asarray(iy, dtype=np.intp))
        ix, iy = np.broadcast_arrays(ix, iy)
        j = (iy * self.nodes[0] + ix).ravel()
        rhs = np.zeros((self.nodes[0] * self.nodes[1], j.size))
        rhs[j, np.arange(j.size)] = 1.0
        v = self._lu.solve(rhs) * self.sheet_resistance  # volts per ampere injected
        vj = v[j, np.arange(j.size)]
        vk = v[self._corner_nodes, :].T  # (points, 4)
        ik = vk / self.r_ex
        return ((vj[:, None] - vk) / ik).reshape(ix.shape + (4,))


@functools.lru_cache(maxsize=8)
def _cached(spec: FilmSpec) -> Film:
    return Film(spec.width, spec.height, spec.nodes, spec.sheet_resistance, spec.r_ex)


def get_film(
    width: float = 100.0,
    height: float = 100.0,
    nodes: tuple[int, int] | int = (101, 101),
    sheet_resistance: float = DEFAULT_SHEET_RESISTANCE,
    r_ex: float = DEFAULT_R_EX,
) -> Film:
    """A shared :class:`Film` for these parameters (built once per process).

    Films are read-only after construction, so sharing one between stages (and
    between a stage and its hot-swapped successor) is safe.
    """
    try:
        if isinstance(nodes, (int, np.integer)):
            nodes = (int(nodes), int(nodes))
        key = FilmSpec(float(width), float(height), tuple(int(n) for n in nodes),
                       float(sheet_resistance), float(r_ex))
    except (TypeError, ValueError):
        raise ConfigError(
            f"film: invalid parameters {(width, height, nodes, sheet_resistance, r_ex)!r}"
        ) from None
    return _cached(key)


# ------------------------------------------------------------------ profiles


def thickness_map(nonuniformity, width: float, height: float, nodes: tuple[int, int]) -> np.ndarray | None:
    """The ``(nx, ny)`` relative thickness at the film nodes for a profile's
    ``film.nonuniformity`` (:class:`bioai2d.sensor.profile.Nonuniformity`); None if uniform.

    ``edge``: ``1 + (edge_thickness - 1) exp(-d / edge_width)`` with ``d`` the
    distance to the nearest edge (the coffee ring), times ``exp(marangoni g)``
    where ``g`` is white noise smoothed by a Gaussian of ``correlation`` mm and
    scaled to unit variance (seeded: a given pad). ``grid``: the measured map,
    bilinear between its points (row k at y = k H / (rows - 1)).
    """
    if nonuniformity is None:
        return None
    nx, ny = nodes
    x = np.linspace(0.0, width, nx)[:, None]
    y = np.linspace(0.0, height, ny)[None, :]
    nu = nonuniformity
    if nu.model == "grid":
        from scipy.interpolate import RegularGridInterpolator

        g = np.asarray(nu.values, dtype=float)  # rows along y
        gy = np.linspace(0.0, height, g.shape[0])
        gx = np.linspace(0.0, width, g.shape[1])
        f = RegularGridInterpolator((gx, gy), g.T)
        xx, yy = np.broadcast_arrays(x, y)
        return f(np.column_stack([xx.ravel(), yy.ravel()])).reshape(nx, ny)
    from scipy.ndimage import gaussian_filter

    d = np.minimum(np.minimum(x, width - x), np.minimum(y, height - y))
    t = 1.0 + (nu.edge_thickness - 1.0) * np.exp(-d / nu.edge_width)
    if nu.marangoni > 0:
        rng = np.random.default_rng([int(nu.seed), 0xF11A])
        g = gaussian_filter(rng.standard_normal((nx, ny)),
                            (nu.correlation / (width / (nx - 1)), nu.correlation / (height / (ny - 1))),
                            mode="reflect")
        g = (g - g.mean()) / (g.std() or 1.0)
        t = t * np.exp(nu.marangoni * g)
    return t


_PROFILE_FILMS: "dict[str, Film]" = {}


def film_for_profile(profile) -> Film:
    """The film of a :class:`~bioai2d.sensor.profile.SensorProfile` (built once per process).

    Keyed by everything the film depends on (pad, electrodes, film, R_ex), so
    profiles that differ elsewhere (hairs, ADC rate) share one factorisation.
    """
    import json

    key = json.dumps([profile.pad.model_dump(mode="json"), profile.electrode_positions().tolist(),
                      profile.film.model_dump(mode="json"), profile.adc.r_ex], sort_keys=True)
    film = _PROFILE_FILMS.get(key)
    if film is None:
        n = profile.film.nodes
        W, H = profile.pad.width, profile.pad.height
        film = Film(W, H, (n, n), profile.film.sheet_resistance, profile.adc.r_ex,
                    electrodes=profile.electrode_positions(),
                    thickness=thickness_map(profile.film.nonuniformity, W, H, (n, n)))
        if len(_PROFILE_FILMS) >= 8:  # a few pads per process at most
            _PROFILE_FILMS.pop(next(iter(_PROFILE_FILMS)))
        _PROFILE_FILMS[key] = film
    return film
