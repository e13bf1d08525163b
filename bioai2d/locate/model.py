"""The locator's forward model: where a touch's current goes, smooth enough to differentiate.

A touch at (x, y) injects one current pulse; the film splits it over the four
electrodes in fractions ``f_k(x, y)`` (they sum to 1), so the four pulse
amplitudes are ``a_k = A f_k(x, y) + noise`` with ``A`` the pulse's size. Every
locator method, the Cramér–Rao bound and the calibration work on that model.

:class:`ForwardModel` holds the fractions on the film's node grid (from
:class:`bioai2d.sensor.film.Film`, or a calibrated table) and interpolates them
with C1 bicubic Hermite patches, so that Gauss–Newton and the Fisher
information get continuous derivatives (the film's own bilinear interpolation
has a gradient that jumps at every node line). The node derivatives come from
periodic cubic splines through the *mirrored* table: the film's edges carry
no normal current (Neumann), so ``df/dn = 0`` there and the mirror image
``f(-x, y) = f(x, y)`` is the model's natural continuation beyond the pad.
:meth:`ForwardModel.evaluate` folds any point back into the pad that way, so
an iterative fit can step across an edge and come back smoothly instead of
sticking to a clamp. (Between nodes the bicubic and the film's bilinear
interpolation differ by ~0.003 mm RMS in position; at the nodes, where the
simulator's hairs sit, they agree exactly.)

The flat edge is also why the pad resolves poorly near its rim: with point
electrodes the ratios change slowest there, so the bound on x grows from
~1.5 mm (SNR 300) in the centre to ~8 mm 5 mm from the left/right edges.
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from . import cache

# Hermite basis: p(u) = [1, u, u^2, u^3] B [p0, p1, h p0', h p1']
_B = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0], [-3.0, 3.0, -2.0, -1.0], [2.0, -2.0, 1.0, 1.0]])


def _mirror_derivative(F: np.ndarray, h: float, axis: int) -> np.ndarray:
    """dF/d(axis) at the nodes from a periodic cubic spline through the mirrored
    table (period twice the pad), so the derivative is exactly 0 at both edges."""
    from scipy.interpolate import CubicSpline

    F = np.moveaxis(F, axis, 0)
    n = F.shape[0]
    ext = np.concatenate([F, F[-2::-1]], axis=0)  # 2n - 1 samples, first == last
    t = np.arange(ext.shape[0]) * h
    d = CubicSpline(t, ext, axis=0, bc_type="periodic")(t[:n], 1)
    return np.moveaxis(d, 0, axis)


class ForwardModel:
    """Split fractions ``f_k(x, y)`` of a pad, C1 bicubic between the table's nodes.

    ``fractions``: ``(nx, ny, 4)`` at nodes ``(i * W / (nx - 1), j * H / (ny - 1))``
    (row sums are renormalised to 1). ``electrodes``: ``(4, 2)`` mm.
    """

    def __init__(self, fractions: np.ndarray, width: float, height: float, electrodes,
                 name: str = "", near_radius: float | None = None):
        F = np.asarray(fractions, dtype=np.float64)
        if F.ndim != 3 or F.shape[2] != 4 or F.shape[0] < 3 or F.shape[1] < 3:
            raise ConfigError(f"locator: a fraction table must be (nx >= 3, ny >= 3, 4), got {F.shape}")
        if not np.all(np.isfinite(F)):
            raise ConfigError("locator: the fraction table has non-finite values")
        F = np.maximum(F, 1e-12)
        F = F / F.sum(axis=2, keepdims=True)
        self.width, self.height = float(width), float(height)
        self.nodes = F.shape[:2]
        nx, ny = self.nodes
        self.dx = self.width / (nx - 1)
        self.dy = self.height / (ny - 1)
        self.electrodes = np.asarray(electrodes, dtype=np.float64).reshape(4, 2)
        self.electrode_list = [tuple(e) for e in self.electrodes.tolist()]
        self.name = name
        self.table = F
        self.table.setflags(write=False)
        # how close to an electrode R_ex stops being negligible (see electrode_radius)
        self.near_radius = float(near_radius) if near_radius is not None else 2.0 * max(self.dx, self.dy)
        # Everything derived from the table (the patches here, a locator's isoline
        # table) is a function of these bytes: the key of their disk cache
        self.digest = cache.digest("model", [F.tobytes(), repr((F.shape, self.width, self.height))],
                                   ["bioai2d.locate.model"])
        shape = (nx - 1, ny - 1, 4, 4, 4)
        got = cache.cached_arrays(
            "model", self.digest, lambda: {"coef": self._patches(F)},
            check=lambda a: a.get("coef") is not None and a["coef"].shape == shape and a["coef"].dtype == np.float64
            and bool(np.all(np.isfinite(a["coef"]))), keep=6)
        self._coef = np.ascontiguousarray(got["coef"])
        self._coef.setflags(write=False)

    def _patches(self, F: np.ndarray) -> np.ndarray:
        """The bicubic Hermite coefficients ``(nx - 1, ny - 1, 4, 4, 4)`` of the table
        (cached on disk by :mod:`bioai2d.locate.cache`: ~0.2 s with scipy's import)."""
        nx, ny = self.nodes
        Fx = _mirror_derivative(F, self.dx, 0)
        Fy = _mirror_derivative(F, self.dy, 1)
        Fxy = _mirror_derivative(Fy, self.dx, 0)
        hx, hy = self.dx, self.dy
        # K[i, j, k] is the 4x4 Hermite data of cell (i, j), channel k
        K = np.empty((nx - 1, ny - 1, 4, 4, 4))
        for a in (0, 1):
            for b in (0, 1):
                sl = (slice(a, nx - 1 + a), slice(b, ny - 1 + b))
                K[:, :, :, a, b] = F[sl]
                K[:, :, :, a, 2 + b] = Fy[sl] * hy
                K[:, :, :, 2 + a, b] = Fx[sl] * hx
                K[:, :, :, 2 + a, 2 + b] = Fxy[sl] * hx * hy
        # p(u, v) = sum_pq C[p, q] u^p v^q
        return np.ascontiguousarray(np.einsum("ab,ijkbc,dc->ijkad", _B, K, _B))

    # ------------------------------------------------------------ building
    @classmethod
    def from_film(cls, film, name: str = "") -> "ForwardModel":
        return cls(film.node_fractions, film.width, film.height, film.electrodes, name=name or "film",
                   near_radius=_cached_electrode_radius(film))

    def with_table(self, fractions: np.ndarray, name: str) -> "ForwardModel":
        """The same pad with another fraction table (a calibration's)."""
        return ForwardModel(fractions, self.width, self.height, self.electrodes, name=name,
                            near_radius=self.near_radius)

    # ------------------------------------------------------------ queries
    def fold(self, x, y):
        """Mirror points into the pad: (x', y', dx'/dx, dy'/dy)."""
        W, H = self.width, self.height
        x = np.mod(np.asarray(x, dtype=np.float64), 2 * W)
        y = np.mod(np.asarray(y, dtype=np.float64), 2 * H)
        sx = np.where(x > W, -1.0, 1.0)
        sy = np.where(y > H, -1.0, 1.0)
        return np.where(x > W, 2 * W - x, x), np.where(y > H, 2 * H - y, y), sx, sy

    def evaluate(self, x, y, derivatives: bool = True):
        """Fractions ``(..., 4)`` at (x, y) mm, and their x and y derivatives (per mm).

        Points off the pad are mirrored back (see the module docstring).
        """
        xf, yf, sx, sy = self.fold(x, y)
        nx, ny = self.nodes
        gx = xf / self.dx
        gy = yf / self.dy
        i = np.clip(np.floor(gx).astype(np.intp), 0, nx - 2)
        j = np.clip(np.floor(gy).astype(np.intp), 0, ny - 2)
        u = gx - i
        v = gy - j
        c = self._coef[i, j]  # (..., 4, 4, 4)
        one = np.ones_like(u)
        U = np.stack([one, u, u * u, u * u * u], axis=-1)
        V = np.stack([one, v, v * v, v * v * v], axis=-1)
        cv = np.einsum("...kpq,...q->...kp", c, V)
        f = np.einsum("...kp,...p->...k", cv, U)
        if not derivatives:
            return f
        dU = np.stack([0 * one, one, 2 * u, 3 * u * u], axis=-1)
        dV = np.stack([0 * one, one, 2 * v, 3 * v * v], axis=-1)
        fx = np.einsum("...kp,...p->...k", cv, dU) * (sx / self.dx)[..., None]
        fy = np.einsum("...kpq,...p,...q->...k", c, U, dV) * (sy / self.dy)[..., None]
        return f, fx, fy

    def fractions(self, x, y) -> np.ndarray:
        return self.evaluate(x, y, derivatives=False)

    def ratios(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """The seed's ratios rx = (V1+V2)/S, ry = (V1+V4)/S (eq. 22-23)."""
        f = self.fractions(x, y)
        s = f.sum(axis=-1)
        return (f[..., 0] + f[..., 1]) / s, (f[..., 0] + f[..., 3]) / s

    def electrode_distance(self, x, y) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)[..., None]
        y = np.asarray(y, dtype=np.float64)[..., None]
        return np.min(np.hypot(x - self.electrodes[:, 0], y - self.electrodes[:, 1]), axis=-1)

    # ------------------------------------------------------------ the limit
    def fisher(self, x, y, sigma, amplitude=1.0) -> np.ndarray:
        """Fisher information ``(..., 3, 3)`` of (x, y, A) for amplitudes
        ``a_k = A f_k(x, y) + n_k``, ``n_k ~ N(0, sigma_k^2)`` independent."""
        f, fx, fy = self.evaluate(x, y)
        A = np.asarray(amplitude, dtype=np.float64)[..., None]
        J = np.stack([A * fx, A * fy, f], axis=-1) / np.asarray(sigma, dtype=np.float64)[..., None]
        return np.einsum("...ka,...kb->...ab", J, J)

    def crlb(self, x, y, snr) -> np.ndarray:
        """Cramér–Rao bound on the position: the ``(..., 2, 2)`` covariance (mm^2)
        for a pulse of SNR ``snr`` (sum of the four amplitudes over the per-channel
        noise sigma, equal on the four channels), the pulse size unknown."""
        snr = np.asarray(snr, dtype=np.float64)
        sig = np.broadcast_to((1.0 / snr)[..., None], np.broadcast(np.asarray(x), snr).shape + (4,))
        info = self.fisher(x, y, sig)
        return np.linalg.inv(info)[..., :2, :2]

    def crlb_map(self, snr: float, n: int = 51) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(xs, ys, rms) with rms[i, j] = sqrt(tr CRLB / 2) at (xs[i], ys[j])."""
        xs = np.linspace(0.0, self.width, n)
        ys = np.linspace(0.0, self.height, n)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        c = self.crlb(X, Y, snr)
        return xs, ys, np.sqrt((c[..., 0, 0] + c[..., 1, 1]) / 2)


def electrode_radius(film, share: float = 0.01, min_nodes: float = 2.0) -> float:
    """How close (mm) to an electrode a touch must come for R_ex to matter.

    Eq. 24-25 drop R_ex next to the film resistances R_k, which holds while
    ``R_ex / (R_ex + min_k R_k)`` is below ``share``; with the default film
    (1e8 ohm/sq, 1 MOhm) that is everywhere beyond the first film node. Closer
    than two node spacings the model's point electrode (its size *is* a node)
    is no description of a real contact either, so the radius is at least
    ``min_nodes`` spacings.
    """
    nx, ny = film.nodes
    step = max(film.dx, film.dy)
    radius = min_nodes * step
    centre = np.array([film.width / 2, film.height / 2])
    for ex, ey in film.electrodes:
        d = centre - (ex, ey)
        d = d / (np.hypot(*d) or 1.0)
        ks = np.arange(1, 13)
        ix = np.clip(np.rint((ex + ks * step * d[0]) / film.dx).astype(int), 0, nx - 1)
        iy = np.clip(np.rint((ey + ks * step * d[1]) / film.dy).astype(int), 0, ny - 1)
        R = film.effective_resistances(ix, iy)
        frac = film.r_ex / (film.r_ex + np.min(R, axis=-1))
        far = np.flatnonzero(frac >= share)
        if far.size:
            radius = max(radius, float(np.hypot(ix[far[-1]] * film.dx - ex, iy[far[-1]] * film.dy - ey)) + step)
    return radius


def _cached_electrode_radius(film) -> float:
    """:func:`electrode_radius` through the disk cache (four film solves, ~0.1-0.2 s of
    every start-up), keyed by everything the film is made of and its fractions."""
    try:
        th = getattr(film, "thickness", None)
        parts = [repr((film.width, film.height, tuple(film.nodes), film.sheet_resistance, film.r_ex)),
                 np.ascontiguousarray(film.electrodes, dtype=np.float64).tobytes(),
                 b"uniform" if th is None else np.ascontiguousarray(th, dtype=np.float64).tobytes(),
                 np.ascontiguousarray(film.node_fractions, dtype=np.float64).tobytes()]
    except (AttributeError, TypeError, ValueError):  # (not a bioai2d Film: no key, no cache)
        return electrode_radius(film)
    key = cache.digest("radius", parts, ["bioai2d.locate.model", "bioai2d.sensor.film"])
    got = cache.cached_arrays("radius", key, lambda: {"radius": np.array(electrode_radius(film))},
                              check=lambda a: a.get("radius") is not None and a["radius"].shape == ()
                              and bool(np.isfinite(a["radius"])), keep=16)
    return float(got["radius"])


_MODELS: dict[int, tuple[object, ForwardModel]] = {}


def model_for_film(film) -> ForwardModel:
    """The (cached) model of a film; films are cached and read-only, so keyed by identity."""
    got = _MODELS.get(id(film))
    if got is None or got[0] is not film:
        if len(_MODELS) >= 8:
            _MODELS.pop(next(iter(_MODELS)))
        got = (film, ForwardModel.from_film(film))
        _MODELS[id(film)] = got
    return got[1]


def model_for_profile(profile) -> ForwardModel:
    from ..sensor.film import film_for_profile

    return model_for_film(film_for_profile(profile))


@dataclass(frozen=True)
class AxisCurve:
    """A monotone map ratio -> mm along one axis (piecewise linear; beyond its ends
    it extends the end segments, so a ratio past an edge maps off the pad)."""

    r: np.ndarray
    pos: np.ndarray

    @classmethod
    def make(cls, r, pos) -> "AxisCurve":
        r = np.asarray(r, dtype=np.float64)
        pos = np.asarray(pos, dtype=np.float64)
        if not np.all(np.isfinite(r)):
            raise ConfigError("locator: a centre-line ratio curve is not finite")
        if r[-1] < r[0]:
            raise ConfigError("locator: the film's ratios do not grow across the pad")
        # the edges are flat (Neumann) and a non-uniform film may wiggle: keep it
        # strictly increasing so that it can be inverted
        eps = 1e-12 * max(abs(float(r[-1] - r[0])), 1e-300)
        r = np.maximum.accumulate(r) + eps * np.arange(r.size)
        return cls(r, pos)

    def __call__(self, r) -> tuple[np.ndarray, np.ndarray]:
        """(position mm, d position / d ratio)."""
        r = np.asarray(r, dtype=np.float64)
        i = np.clip(np.searchsorted(self.r, r, side="right") - 1, 0, self.r.size - 2)
        slope = (self.pos[i + 1] - self.pos[i]) / (self.r[i + 1] - self.r[i])
        return self.pos[i] + (r - self.r[i]) * slope, slope

    def __post_init__(self) -> None:
        # plain lists for the one-pulse path (bisect on a list beats numpy per call)
        object.__setattr__(self, "_rl", self.r.tolist())
        object.__setattr__(self, "_pl", self.pos.tolist())
        rl, pl = self._rl, self._pl
        object.__setattr__(self, "_sl", [(pl[i + 1] - pl[i]) / (rl[i + 1] - rl[i]) for i in range(len(rl) - 1)])

    def one(self, r: float) -> tuple[float, float]:
        rl, pl = self._rl, self._pl
        i = bisect_right(rl, r) - 1
        if i < 0:
            i = 0
        elif i > len(rl) - 2:
            i = len(rl) - 2
        slope = self._sl[i]
        return pl[i] + (r - rl[i]) * slope, slope


def centre_line(model: ForwardModel, ratio, samples: int = 401) -> tuple[AxisCurve, AxisCurve]:
    """Per-axis curves of ``ratio(f) -> (rx, ry)`` along the pad's centre lines:
    rx(x, H/2) for x in [0, W] and ry(W/2, y) for y in [0, H]."""
    W, H = model.width, model.height
    px = np.linspace(0.0, W, samples)
    py = np.linspace(0.0, H, samples)
    rx, _ = ratio(model.fractions(px, np.full_like(px, H / 2)))
    _, ry = ratio(model.fractions(np.full_like(py, W / 2), py))
    return AxisCurve.make(rx, px), AxisCurve.make(ry, py)


def sum_ratios(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Eq. 22-23 on amplitudes or fractions ``(..., 4)``."""
    s = ((f[..., 0] + f[..., 1]) + f[..., 2]) + f[..., 3]
    return (f[..., 0] + f[..., 1]) / s, (f[..., 0] + f[..., 3]) / s


def inverse_ratios(f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The third formula of Supp. Fig. 12 on amplitudes or fractions ``(..., 4)``.

    The seed writes ``(1/V1 + 1/V3) / sum(1/Vk) ~ (R1 + R3) / sum R`` for the
    coordinate whose electrodes sit on one side of the pad. With DESIGN.md's
    numbering (E1 (W,H), E2 (W,0), E3 (0,0), E4 (0,H)) the pair on the x = 0 side
    is E3, E4 and the pair on the y = 0 side is E2, E3, so that both grow with
    their coordinate like eq. 22-23: ``x3 = (1/V3 + 1/V4) / sum(1/Vk)``,
    ``y3 = (1/V2 + 1/V3) / sum(1/Vk)``. (E1 with E3 is a diagonal pair in this
    numbering; its ratio is not a coordinate.)
    """
    c = 1.0 / f
    s = ((c[..., 0] + c[..., 1]) + c[..., 2]) + c[..., 3]
    return (c[..., 2] + c[..., 3]) / s, (c[..., 1] + c[..., 2]) / s


def approx_curves(film, samples: int = 101) -> tuple[AxisCurve, AxisCurve]:
    """Eq. 24-25's curves: the ratio with R_ex dropped, ``(1/R1 + 1/R2) / sum(1/Rk)``
    (and ``(1/R1 + 1/R4) / ...``), from the film's branch resistances along the
    centre lines. Voltage ratios mapped through them err where R_ex matters."""
    nx, ny = film.nodes
    ix = np.linspace(0, nx - 1, min(samples, nx)).round().astype(int)
    iy = np.linspace(0, ny - 1, min(samples, ny)).round().astype(int)
    Rx = film.effective_resistances(ix, np.full_like(ix, (ny - 1) // 2))
    Ry = film.effective_resistances(np.full_like(iy, (nx - 1) // 2), iy)
    gx, gy = 1.0 / Rx, 1.0 / Ry
    rx = (gx[:, 0] + gx[:, 1]) / gx.sum(axis=1)
    ry = (gy[:, 0] + gy[:, 3]) / gy.sum(axis=1)
    return AxisCurve.make(rx, ix * film.dx), AxisCurve.make(ry, iy * film.dy)


def isfinite_all(*vals: float) -> bool:
    return all(math.isfinite(v) for v in vals)
