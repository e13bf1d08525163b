"""Locator methods: four pulse amplitudes (and their noise) -> position, covariance, amplitude.

All methods share the forward model ``a_k = A f_k(x, y) + n_k``
(:mod:`bioai2d.locate.model`) and one screening of the input:

* ``ratio`` (eq. 22-23): ``rx = (V1+V2)/S``, ``ry = (V1+V4)/S``, each mapped on
  its axis through the model's ratio along the centre line. Exact on the centre
  lines; elsewhere the isolines bend (Supp. Figs. 13-14) and it errs.
* ``ratio_approx`` (eq. 24-25): the same voltage ratios mapped through the
  R_ex-free ratio of the film's branch resistances, ``(1/R1+1/R2)/sum(1/Rk)``:
  what the seed's approximation gives (it needs the profile's film; no calibration).
* ``ratio3`` (Supp. Fig. 12, third formula): ``x3 = (1/V3+1/V4)/sum(1/Vk)``,
  ``y3 = (1/V2+1/V3)/sum(1/Vk)`` (DESIGN.md's electrode numbering; see
  :func:`bioai2d.locate.model.inverse_ratios`), through the centre-line curves.
* ``isoline``: the two ratios inverted *jointly* through a table: a
  ``table x table`` grid whose nodes hold the pad point with
  those ratios (found once by Gauss-Newton on the model), the local inverse
  Jacobian (for the covariance) and the distance of the node from the pad's
  image in ratio space (0 inside: the off-pad test). The table is regular not
  in the ratios but in their per-axis centre-line positions (see
  :class:`IsolineTable`), so its nodes are spread evenly over the pad. A
  lookup is a bilinear interpolation: the isoline intersection of Supp. Note 5.
* ``ml``: maximum likelihood over (x, y, A) with independent Gaussian channel
  noise: Gauss-Newton with step halving on the model, warm-started from the
  isoline table; the covariance is the inverse Fisher information at the
  estimate. It uses all three degrees of freedom of the four fractions (the
  ratio methods use two combinations of them), and weighs each channel by its
  own noise. The mirror continuation of the model lets it step over an edge.
* ``bayes``: ``ml``'s fit, then the posterior mean and covariance of the
  position on a small grid around it (:meth:`TouchLocator._posterior`):
  the pulse size marginalised, the prior Jeffreys' for the position on the
  pad (``1/sqrt(det CRLB)``; 0 off the pad). Where the likelihood is Gaussian
  it equals ``ml``; 10-15 mm from the rim at SNR 300, where the ratios flatten
  into the edge within ~2 sigma and the ML's errors have an outward tail, it
  is the one that stays within 1.1x the bound (a Bayes estimator: slightly
  biased inwards there). docs/locate.md has the figures.

Screening (every method): a non-finite amplitude or noise (``non_finite``), a
sum below ``min_sum`` or below ``min_snr`` times its own noise (``too_small``:
no ratio from noise), a channel of the opposite sign (``sign_mixed``; for
``ml`` only if it is opposite by more than ``mixed_k`` of its own sigma, since
``A f_k + noise`` may dip below 0 for a small share), or a channel at the ADC
rail (``saturated``: its share is wrong) give no estimate and a counted reason.
``ml`` instead fits the remaining channels when at least three are unsaturated,
flagging the touch ``saturated``. An estimate can be flagged ``off_pad``
(clipped onto the pad; for ``isoline``/``ml``: the ratios lie farther than
``off_k`` of their own sigma from anything the pad produces), ``near_electrode``
(within the model's ``near_radius``, where R_ex and the electrode's size
matter) and, for ``ml``, ``poor_fit`` (chi^2 of the 1 remaining degree of
freedom above ``chi2_max``: not one point's split, e.g. two simultaneous
contacts), and ``overlap`` when the detector's matched filter says the pulse
window held more than one pulse (``misfit > misfit_max``: two fingers' pulses
within a few ms; their split is a mixture, typically 5-15 mm off). No output
is ever NaN or Inf: where ``reason != OK`` everything is 0.

Everything is vectorised over pulses (the bench and the calibration fit
thousands at once); the stage calls it with one pulse (:meth:`TouchLocator.locate_one`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from ..errors import ConfigError
from . import cache
from .model import AxisCurve, ForwardModel, approx_curves, centre_line, inverse_ratios, sum_ratios

OK, NON_FINITE, TOO_SMALL, SIGN_MIXED, SATURATED = 0, 1, 2, 3, 4
REASONS = ("ok", "non_finite", "too_small", "sign_mixed", "saturated")
#: Flag bits of an estimate.
OFF_PAD, NEAR_ELECTRODE, POOR_FIT, SAT_FIT, OVERLAP = 1, 2, 4, 8, 16
FLAGS = ((OFF_PAD, "off_pad"), (NEAR_ELECTRODE, "near_electrode"), (POOR_FIT, "poor_fit"), (SAT_FIT, "saturated"),
         (OVERLAP, "overlap"))
METHODS = ("ratio", "ratio_approx", "ratio3", "isoline", "ml", "bayes")
Method = Literal["ratio", "ratio_approx", "ratio3", "isoline", "ml", "bayes"]
#: the methods that fit the model by maximum likelihood (bayes refines ml's fit)
FITTED = ("ml", "bayes")

#: Sums below this (V) are numerically zero.
MIN_SUM = 1e-12
#: Amplitudes beyond this (V) are treated as non-finite (no front end makes them).
SANE = 1e6


def flag_names(bits: int) -> tuple[str, ...]:
    if 0 <= bits < len(_FLAG_NAMES):
        return _FLAG_NAMES[bits]
    return tuple(name for bit, name in FLAGS if bits & bit)


_FLAG_NAMES = tuple(tuple(name for bit, name in FLAGS if b & bit) for b in range(32))


@dataclass(frozen=True)
class Located:
    """Vectorised result (arrays of the input's leading shape). Where
    ``reason != OK`` the numbers are 0 (never NaN) and must be ignored.

    ``amplitude`` is the fitted pulse size A (V, signed like the pulse; for the
    ratio methods the amplitude sum). ``vxx, vxy, vyy``: covariance (mm^2)."""

    x: np.ndarray
    y: np.ndarray
    vxx: np.ndarray
    vxy: np.ndarray
    vyy: np.ndarray
    amplitude: np.ndarray
    reason: np.ndarray
    flags: np.ndarray
    chi2: np.ndarray

    @property
    def ok(self) -> np.ndarray:
        return self.reason == OK

    @property
    def sigma(self) -> np.ndarray:
        """RMS of the two axes' standard errors (mm)."""
        return np.sqrt(np.maximum(self.vxx + self.vyy, 0.0) / 2)

    def one(self, i=()) -> "Estimate":
        g = lambda a: a[i].item() if np.ndim(a) else float(a)  # noqa: E731
        return Estimate(g(self.x), g(self.y), (g(self.vxx), g(self.vxy), g(self.vyy)), g(self.amplitude),
                        int(self.reason[i]), int(self.flags[i]), g(self.chi2))


@dataclass(frozen=True)
class Estimate:
    """One pulse's result (plain floats); see :class:`Located`."""

    x: float
    y: float
    cov: tuple[float, float, float]
    amplitude: float
    reason: int
    flags: int
    chi2: float = 0.0

    @property
    def ok(self) -> bool:
        return self.reason == OK

    @property
    def sigma(self) -> float:
        return math.sqrt(max(self.cov[0] + self.cov[2], 0.0) / 2)

    @property
    def flag_names(self) -> tuple[str, ...]:
        return flag_names(self.flags)


# ------------------------------------------------------------------ isoline table


class IsolineTable:
    """(rx, ry) -> (x, y) through a ``n x n`` table.

    Each ratio is first taken through its distribution over the pad (u =
    the fraction of the pad's area whose rx is below this one, v likewise for
    ry; piecewise linear in 1001 quantiles): near the rim the ratios change
    slowly and a table regular in ratio space would spend few nodes there,
    while the corners' ratios reach far out. Regular in (u, v), the nodes are
    spread in proportion to the pad's area, and the map (u, v) -> (x, y) left
    to the table is gentle (monotone in each coordinate).
    """

    def __init__(self, model: ForwardModel, n: int = 128, margin: float = 0.01):
        if not 8 <= n <= 2048:
            raise ConfigError(f"locator: table resolution must be 8..2048, got {n}")
        self.model = model
        self.n = n
        W, H = model.width, model.height
        self.u0, self.u1 = -margin * W, (1 + margin) * W
        self.v0, self.v1 = -margin * H, (1 + margin) * H
        self.hu = (self.u1 - self.u0) / (n - 1)
        self.hv = (self.v1 - self.v0) / (n - 1)
        # ~0.5-1 s of CPU to build (the Gauss-Newton over n^2 nodes): kept in the
        # disk cache under the model's digest (bioai2d.locate.cache), same bits
        build = lambda: self._build(model, n)  # noqa: E731
        base = getattr(model, "digest", None)
        if base is None:
            got = build()
        else:
            key = cache.digest("isoline", [base, repr((n, float(margin)))],
                               ["bioai2d.locate.methods", "bioai2d.locate.model"])
            got = cache.cached_arrays("isoline", key, build, check=lambda a: _table_ok(a, n), keep=16)
        self.curves = (AxisCurve(got["rx_r"], got["rx_pos"]), AxisCurve(got["ry_r"], got["ry_pos"]))
        self.table = np.ascontiguousarray(got["table"])
        self.table.setflags(write=False)
        cx, cy = self.curves
        # (for the one-pulse path, :func:`_lookup_one`: per axis the curve as Python
        # lists, with its node positions and slopes already in table steps, and
        # buckets over the ratio giving each one's first segment (a bisection of
        # the 1001 nodes costs more); the end slopes; the cells' bilinear
        # coefficients, built as touched)
        self._sx = float((cx.r[-1] - cx.r[-2]) / (cx.pos[-1] - cx.pos[-2]))
        self._sy = float((cy.r[-1] - cy.r[-2]) / (cy.pos[-1] - cy.pos[-2]))
        self._cells: dict[int, tuple[float, ...]] = {}
        axes = []
        for c, lo, h in ((cx, self.u0, self.hu), (cy, self.v0, self.hv)):
            rl = c.r.tolist()
            nb = 4 * len(rl)
            k = nb / (rl[-1] - rl[0])
            first = np.clip(np.searchsorted(c.r, rl[0] + np.arange(nb) / k, side="right") - 1, 0, len(rl) - 2)
            axes.append((rl, [(p - lo) / h for p in c._pl], [s / h for s in c._sl], first.tolist(), rl[0], k,
                         float(nb), len(rl) - 2))
        self._scalar = (*axes[0], *axes[1], n - 1.0, n - 2, n, self._cells)

    def _build(self, model: ForwardModel, n: int) -> dict[str, np.ndarray]:
        """The curves (their ratios and positions) and the ``(n, n, 7)`` table."""
        W, H = model.width, model.height
        g = 201
        X, Y = np.meshgrid(np.linspace(0, W, g), np.linspace(0, H, g), indexing="ij")
        rx, ry = model.ratios(X, Y)
        q = np.linspace(0.0, 1.0, 1001)
        cx, cy = AxisCurve.make(np.quantile(rx, q), q * W), AxisCurve.make(np.quantile(ry, q), q * H)
        U, V = np.meshgrid(np.linspace(self.u0, self.u1, n), np.linspace(self.v0, self.v1, n), indexing="ij")
        R = np.column_stack([_curve_inverse(cx, U.ravel()), _curve_inverse(cy, V.ravel())])
        # start each node at the nearest sampled pad point in ratio space, then Gauss-Newton
        from scipy.spatial import cKDTree

        _, k = cKDTree(np.column_stack([rx.ravel(), ry.ravel()])).query(R)
        px, py, d, G = _invert_ratios(model, R, X.ravel()[k], Y.ravel()[k])
        table = np.stack([px, py, d, G[:, 0, 0], G[:, 0, 1], G[:, 1, 0], G[:, 1, 1]], axis=-1)
        return {"rx_r": cx.r, "rx_pos": cx.pos, "ry_r": cy.r, "ry_pos": cy.pos, "table": table.reshape(n, n, 7)}

    def lookup(self, rx, ry) -> np.ndarray:
        """(..., 7): x, y, distance outside the image (in ratio), dx/drx, dx/dry, dy/drx, dy/dry."""
        n = self.n
        cx, cy = self.curves
        u, _ = cx(rx)
        v, _ = cy(ry)
        fu = np.clip((u - self.u0) / self.hu, 0.0, n - 1.0)
        fv = np.clip((v - self.v0) / self.hv, 0.0, n - 1.0)
        i = np.minimum(np.floor(fu).astype(np.intp), n - 2)
        j = np.minimum(np.floor(fv).astype(np.intp), n - 2)
        a = (fu - i)[..., None]
        b = (fv - j)[..., None]
        t = self.table
        out = (t[i, j] * (1 - a) * (1 - b) + t[i + 1, j] * a * (1 - b)
               + t[i, j + 1] * (1 - a) * b + t[i + 1, j + 1] * a * b)
        # off the pad only if every surrounding node is (an interpolated distance is
        # > 0 just inside the image's edge too), plus how far beyond the table's box
        out[..., 2] = np.minimum(np.minimum(t[i, j, 2], t[i + 1, j, 2]), np.minimum(t[i, j + 1, 2], t[i + 1, j + 1, 2]))
        out[..., 2] += self._beyond(u, v, rx, ry)
        return out

    def _beyond(self, u, v, rx, ry):
        ou = np.maximum(self.u0 - u, 0) + np.maximum(u - self.u1, 0)
        ov = np.maximum(self.v0 - v, 0) + np.maximum(v - self.v1, 0)
        # (in ratio units, through the end slopes of the curves)
        return np.hypot(ou * self._sx, ov * self._sy)

    def _beyond_one(self, u: float, v: float) -> float:
        ou = max(self.u0 - u, 0.0) + max(u - self.u1, 0.0)
        ov = max(self.v0 - v, 0.0) + max(v - self.v1, 0.0)
        return math.hypot(ou * self._sx, ov * self._sy)

    def _cell(self, i: int, j: int) -> tuple[float, ...]:
        """Cell (i, j)'s bilinear coefficients for :func:`_lookup_one`: per column
        ``q00, q10 - q00, q01 - q00, q11 - q10 - q01 + q00`` (x, y, then the four of
        dxy/dr) and, after x and y, the corners' least distance (see :meth:`lookup`)."""
        t = self.table
        c00, c10, c01, c11 = t[i, j].tolist(), t[i + 1, j].tolist(), t[i, j + 1].tolist(), t[i + 1, j + 1].tolist()
        out: list[float] = []
        for q in (0, 1, 2, 3, 4, 5, 6):
            if q == 2:
                out.append(min(c00[2], c10[2], c01[2], c11[2]))
            else:
                out += [c00[q], c10[q] - c00[q], c01[q] - c00[q], (c11[q] - c10[q]) - (c01[q] - c00[q])]
        cells = self._cells
        if len(cells) >= 4096:  # (bounded, ~3.5 MB: a 2048 table has 4M cells; touches revisit few)
            cells.clear()
        cells[i * self.n + j] = c = tuple(out)
        return c


def _table_ok(a: dict[str, np.ndarray], n: int) -> bool:
    """A cached isoline table has the arrays a build gives (else it is rebuilt)."""
    try:
        curves = [a[k] for k in ("rx_r", "rx_pos", "ry_r", "ry_pos")]
        t = a["table"]
    except KeyError:
        return False
    return (t.shape == (n, n, 7) and t.dtype == np.float64 and bool(np.all(np.isfinite(t)))
            and all(c.ndim == 1 and c.size >= 2 and c.size == curves[0].size and c.dtype == np.float64
                    and bool(np.all(np.isfinite(c))) for c in curves))


def _curve_inverse(c: AxisCurve, pos: np.ndarray) -> np.ndarray:
    """The ratio at a position along a centre-line curve (its end segments extended)."""
    pos = np.asarray(pos, dtype=np.float64)
    i = np.clip(np.searchsorted(c.pos, pos, side="right") - 1, 0, c.pos.size - 2)
    slope = (c.r[i + 1] - c.r[i]) / (c.pos[i + 1] - c.pos[i])
    return c.r[i] + (pos - c.pos[i]) * slope


def _invert_ratios(model: ForwardModel, R: np.ndarray, px, py, iters: int = 30):
    """Pad points whose ratios are nearest to ``R`` (m, 2): damped Gauss-Newton in
    the mirrored model, folded back; returns x, y, |r(x) - R| and dxy/dr (m, 2, 2)."""
    W, H = model.width, model.height
    lam = np.full(px.shape, 1e-6)

    def resid(x, y):
        f, fx, fy = model.evaluate(x, y)
        rx = f[:, 0] + f[:, 1]
        ry = f[:, 0] + f[:, 3]
        J = np.empty((x.size, 2, 2))
        J[:, 0, 0] = fx[:, 0] + fx[:, 1]
        J[:, 0, 1] = fy[:, 0] + fy[:, 1]
        J[:, 1, 0] = fx[:, 0] + fx[:, 3]
        J[:, 1, 1] = fy[:, 0] + fy[:, 3]
        return np.column_stack([rx, ry]) - R, J

    r, J = resid(px, py)
    cost = np.sum(r * r, axis=1)
    for _ in range(iters):
        JtJ = np.einsum("nka,nkb->nab", J, J)
        g = np.einsum("nka,nk->na", J, r)
        scale = np.trace(JtJ, axis1=1, axis2=2)[:, None, None] + 1e-30
        step = -np.linalg.solve(JtJ + lam[:, None, None] * scale * np.eye(2), g[..., None])[..., 0]
        # keep steps to a few mm: the fold makes the map non-convex near the edges
        s = np.hypot(step[:, 0], step[:, 1])
        step *= np.minimum(1.0, 5.0 / np.maximum(s, 1e-300))[:, None]
        nx_, ny_, _, _ = model.fold(px + step[:, 0], py + step[:, 1])
        rn, Jn = resid(nx_, ny_)
        cn = np.sum(rn * rn, axis=1)
        better = cn < cost
        px = np.where(better, nx_, px)
        py = np.where(better, ny_, py)
        r = np.where(better[:, None], rn, r)
        J = np.where(better[:, None, None], Jn, J)
        cost = np.where(better, cn, cost)
        lam = np.where(better, lam * 0.3, lam * 10.0)
        lam = np.clip(lam, 1e-9, 1e6)
        if np.all(~better | (np.hypot(step[:, 0], step[:, 1]) < 1e-7)):
            break  # every node has converged (or cannot improve)
    d = np.sqrt(cost)
    # local inverse (regularised where the map folds at an edge: there the
    # position is poorly determined and the covariance says so)
    JtJ = np.einsum("nka,nkb->nab", J, J)
    eps = 1e-10 * (np.trace(JtJ, axis1=1, axis2=2) + 1e-30)
    G = np.linalg.solve(JtJ + eps[:, None, None] * np.eye(2), np.transpose(J, (0, 2, 1)))
    return np.clip(px, 0, W), np.clip(py, 0, H), d, G


# ------------------------------------------------------------------ the kernel


class TouchLocator:
    """One method on one forward model, with its screening and flags (see the module docstring).

    ``film``: the profile's :class:`~bioai2d.sensor.film.Film` (needed by
    ``ratio_approx`` only). ``saturation``: |amplitude| (V) at which a channel
    counts as railed (None: never).
    """

    def __init__(self, model: ForwardModel, method: str = "ml", *, table: int = 128, film=None,
                 saturation: float | None = None, min_snr: float = 3.0, min_sum: float = MIN_SUM,
                 mixed_k: float = 3.0, off_k: float = 3.0, chi2_max: float = 25.0, iterations: int = 12,
                 tolerance: float = 1e-3, near_radius: float | None = None, misfit_max: float = 3.0):
        if method not in METHODS:
            raise ConfigError(f"locator: unknown method {method!r} (methods: {', '.join(METHODS)})")
        self.model = model
        self.method = method
        self.saturation = saturation
        self.min_snr = float(min_snr)
        self.min_sum = float(min_sum)
        self.mixed_k = float(mixed_k)
        self.off_k = float(off_k)
        self.chi2_max = float(chi2_max)
        self.iterations = int(iterations)
        self.tolerance = float(tolerance)
        self.misfit_max = float(misfit_max)
        self.near_radius = model.near_radius if near_radius is None else float(near_radius)
        # (constants of the one-pulse path, :func:`_one`)
        self._fitted = method in FITTED
        self._wh = (model.width, model.height)
        self._electrodes = model.electrode_list
        self.curves: tuple[AxisCurve, AxisCurve] | None = None
        self.table: IsolineTable | None = None
        if method == "ratio":
            self.curves = centre_line(model, sum_ratios)
        elif method == "ratio3":
            self.curves = centre_line(model, inverse_ratios)
        elif method == "ratio_approx":
            if film is None:
                raise ConfigError("locator: ratio_approx needs the profile's film (it uses its branch resistances)")
            self.curves = approx_curves(film)
        if method in ("isoline", "ml", "bayes"):
            self.table = _table(model, table)

    # -------------------------------------------------------------- screening
    def _screen(self, a, sigma, peak, railed=None):
        a = np.asarray(a, dtype=np.float64)
        if a.shape[-1:] != (4,):
            raise ConfigError(f"locator: amplitudes must have 4 channels, got shape {a.shape}")
        sig = np.broadcast_to(np.asarray(sigma, dtype=np.float64), a.shape)
        finite = np.all(np.isfinite(a) & (np.abs(a) <= SANE), axis=-1) & np.all(
            np.isfinite(sig) & (sig >= 0) & (sig <= SANE), axis=-1)
        a0 = np.where(finite[..., None], a, 0.0)
        sig0 = np.where(finite[..., None], sig, 1.0)
        s = ((a0[..., 0] + a0[..., 1]) + a0[..., 2]) + a0[..., 3]
        sign = np.where(s < 0, -1.0, 1.0)
        b = a0 * sign[..., None]  # the pulse as if positive
        s_noise = np.sqrt(np.sum(sig0 * sig0, axis=-1))
        too_small = (np.abs(s) <= self.min_sum) | (np.abs(s) <= self.min_snr * s_noise)
        if self.method in FITTED:
            mixed = np.any(b < -self.mixed_k * sig0, axis=-1)
        elif self.method == "ratio3":
            mixed = np.any(b <= 0, axis=-1)  # 1/V needs every share positive
        else:
            mixed = np.any(b < 0, axis=-1)
        sat_ch = np.zeros(a.shape, dtype=bool)
        if self.saturation is not None:
            sat_ch = np.abs(a0) >= self.saturation
            if peak is not None:
                p = np.asarray(peak, dtype=np.float64)
                if p.shape == a.shape:
                    sat_ch |= np.where(np.isfinite(p), np.abs(p), 0.0) >= self.saturation
        if railed is not None:  # the detector's word: the raw samples sat at the ADC's rail
            sat_ch = sat_ch | np.broadcast_to(np.asarray(railed, dtype=bool), a.shape)
        n_sat = sat_ch.sum(axis=-1)
        saturated = n_sat > 0
        if self.method in FITTED:
            saturated = n_sat > 1  # one railed channel: fit the other three
        reason = np.full(a.shape[:-1], OK, dtype=np.int8)
        reason[saturated] = SATURATED
        reason[mixed] = SIGN_MIXED
        reason[too_small] = TOO_SMALL
        reason[~finite] = NON_FINITE
        # a zero sigma (digital silence) would give infinite weights
        sig0 = np.maximum(sig0, 1e-9 * np.abs(s)[..., None] + 1e-300)
        return b, sig0, s, sign, reason, sat_ch

    # -------------------------------------------------------------- methods
    def locate(self, amplitudes, sigma, peak=None, railed=None) -> Located:
        """Locate pulses: ``amplitudes`` ``(..., 4)`` V, ``sigma`` their noise (broadcast),
        ``peak`` the peak-sample values (for the saturation test; optional),
        ``railed`` a bool mask (broadcast) of channels known to be clipped."""
        b, sig, s, sign, reason, sat_ch = self._screen(amplitudes, sigma, peak, railed)
        ok = reason == OK
        shape = reason.shape
        b = b.reshape(-1, 4)
        sig = sig.reshape(-1, 4)
        okf = ok.reshape(-1)
        idx = np.flatnonzero(okf)
        z = np.zeros(okf.size)
        out = {k: z.copy() for k in ("x", "y", "vxx", "vxy", "vyy", "amp", "chi2")}
        flags = np.zeros(okf.size, dtype=np.int16)
        if idx.size:
            bb, ss = b[idx], sig[idx]
            if self.method in ("ratio", "ratio_approx", "ratio3"):
                res = self._axes(bb, ss)
            elif self.method == "isoline":
                res = self._isoline(bb, ss)
            else:
                w = np.where(sat_ch.reshape(-1, 4)[idx], 0.0, 1.0 / (ss * ss))
                res = self._ml(bb, ss, w)
                if self.method == "bayes":
                    fit_xy = res[0], res[1]
                    res = self._posterior(bb, w, res)
                flags[idx] |= np.where(sat_ch.reshape(-1, 4)[idx].any(axis=1), SAT_FIT, 0).astype(np.int16)
            x, y, vxx, vxy, vyy, amp, chi2, fl = res
            good = np.isfinite(x) & np.isfinite(y) & np.isfinite(vxx) & np.isfinite(vxy) & np.isfinite(vyy)
            bad = idx[~good]
            for k, v in zip(("x", "y", "vxx", "vxy", "vyy", "amp", "chi2"), (x, y, vxx, vxy, vyy, amp, chi2)):
                out[k][idx] = np.where(good, v, 0.0)
            flags[idx] |= fl.astype(np.int16)
            okf = okf.copy()
            okf[bad] = False
            near = self.model.electrode_distance(out["x"][idx], out["y"][idx]) < self.near_radius
            if self.method == "bayes":
                # (the prior pulls a touch on an electrode inwards; the fit says where it is)
                near |= self.model.electrode_distance(*fit_xy) < self.near_radius
            flags[idx] |= np.where(near, NEAR_ELECTRODE, 0).astype(np.int16)
            rflat = reason.reshape(-1).copy()
            rflat[bad] = TOO_SMALL  # (cannot happen with finite, screened input; never NaN out)
            reason = rflat.reshape(shape)
        sgn = sign.reshape(-1)
        return Located(
            x=out["x"].reshape(shape), y=out["y"].reshape(shape), vxx=out["vxx"].reshape(shape),
            vxy=out["vxy"].reshape(shape), vyy=out["vyy"].reshape(shape),
            amplitude=(out["amp"] * sgn).reshape(shape), reason=reason,
            flags=np.where(reason == OK, flags.reshape(shape), 0), chi2=out["chi2"].reshape(shape))

    def locate_one(self, amplitudes, sigma, peak=None, misfit: float = 0.0, railed: tuple[int, ...] = ()) -> Estimate:
        """:meth:`locate` for one pulse, in plain Python floats (numpy's per-call
        overhead, ~0.2 ms for this many small operations, would dominate). The same
        model and arithmetic as the vectorised path, to round-off (tested).
        ``misfit``: the detector's (flags ``overlap`` above ``misfit_max``);
        ``railed``: the channels the detector found clipped (saturated here)."""
        if railed:  # rare: the vectorised path, with those channels saturated
            mask = np.zeros(4, dtype=bool)
            mask[[k for k in railed if 0 <= k < 4]] = True
            p = None if peak is None or len(peak) != 4 else np.array([peak], dtype=np.float64)
            est = self.locate(np.array([amplitudes], dtype=np.float64),
                              np.broadcast_to(np.asarray(sigma, dtype=np.float64), (1, 4)), p, mask).one(0)
        else:
            est = _one(self, amplitudes, sigma, peak)
        if misfit > self.misfit_max and est.reason == OK:
            est = _estimate(est.x, est.y, est.cov, est.amplitude, est.reason, est.flags | OVERLAP, est.chi2)
        return est

    # per-axis ratio maps
    def _axes(self, b, sig):
        W, H = self.model.width, self.model.height
        S = ((b[:, 0] + b[:, 1]) + b[:, 2]) + b[:, 3]
        if self.method == "ratio3":
            c = 1.0 / b
            C = ((c[:, 0] + c[:, 1]) + c[:, 2]) + c[:, 3]
            rx = (c[:, 2] + c[:, 3]) / C
            ry = (c[:, 1] + c[:, 2]) / C
            ex = np.array([0.0, 0.0, 1.0, 1.0])
            ey = np.array([0.0, 1.0, 1.0, 0.0])
            gx = -(ex - rx[:, None]) * c * c / C[:, None]
            gy = -(ey - ry[:, None]) * c * c / C[:, None]
        else:
            rx = (b[:, 0] + b[:, 1]) / S
            ry = (b[:, 0] + b[:, 3]) / S
            ex = np.array([1.0, 1.0, 0.0, 0.0])
            ey = np.array([1.0, 0.0, 0.0, 1.0])
            gx = (ex - rx[:, None]) / S[:, None]
            gy = (ey - ry[:, None]) / S[:, None]
        v2 = sig * sig
        crr = np.sum(v2 * gx * gx, axis=1), np.sum(v2 * gx * gy, axis=1), np.sum(v2 * gy * gy, axis=1)
        cx, cy = self.curves
        x, mx = cx(rx)
        y, my = cy(ry)
        off = (x < 0) | (x > W) | (y < 0) | (y > H)
        return (np.clip(x, 0, W), np.clip(y, 0, H), crr[0] * mx * mx, crr[1] * mx * my, crr[2] * my * my, S,
                np.zeros_like(S), np.where(off, OFF_PAD, 0))

    def _ratio_cov(self, b, sig, S, rx, ry):
        gx = (np.array([1.0, 1.0, 0.0, 0.0]) - rx[:, None]) / S[:, None]
        gy = (np.array([1.0, 0.0, 0.0, 1.0]) - ry[:, None]) / S[:, None]
        v2 = sig * sig
        return np.sum(v2 * gx * gx, axis=1), np.sum(v2 * gx * gy, axis=1), np.sum(v2 * gy * gy, axis=1)

    def _isoline(self, b, sig):
        S = ((b[:, 0] + b[:, 1]) + b[:, 2]) + b[:, 3]
        rx = (b[:, 0] + b[:, 1]) / S
        ry = (b[:, 0] + b[:, 3]) / S
        t = self.table.lookup(rx, ry)
        cxx, cxy, cyy = self._ratio_cov(b, sig, S, rx, ry)
        G = t[:, 3:7].reshape(-1, 2, 2)
        Cr = np.stack([np.stack([cxx, cxy], -1), np.stack([cxy, cyy], -1)], -2)
        C = G @ Cr @ np.transpose(G, (0, 2, 1))
        off = t[:, 2] > self.off_k * np.sqrt((cxx + cyy) / 2) + 1e-9
        W, H = self.model.width, self.model.height
        return (np.clip(t[:, 0], 0, W), np.clip(t[:, 1], 0, H), C[:, 0, 0], C[:, 0, 1], C[:, 1, 1], S,
                np.zeros_like(S), np.where(off, OFF_PAD, 0))

    def _ml(self, b, sig, w):
        m = self.model
        S = ((b[:, 0] + b[:, 1]) + b[:, 2]) + b[:, 3]
        rx = (b[:, 0] + b[:, 1]) / S
        ry = (b[:, 0] + b[:, 3]) / S
        t = self.table.lookup(rx, ry)
        cxx, cxy, cyy = self._ratio_cov(b, sig, S, rx, ry)
        off = t[:, 2] > self.off_k * np.sqrt((cxx + cyy) / 2) + 1e-9
        x, y = t[:, 0].copy(), t[:, 1].copy()
        g00, g01, g10, g11 = t[:, 3], t[:, 4], t[:, 5], t[:, 6]
        sxx = g00 * g00 * cxx + 2 * g00 * g01 * cxy + g01 * g01 * cyy
        syy = g10 * g10 * cxx + 2 * g10 * g11 * cxy + g11 * g11 * cyy
        tol = np.maximum(self.tolerance, 0.01 * np.sqrt(np.maximum(np.minimum(sxx, syy), 0.0)))
        partial = np.flatnonzero(np.any(w == 0, axis=1))
        if partial.size:
            # a railed channel spoils the ratios the table would start from:
            # start these at the best point of a coarse grid instead
            x[partial], y[partial] = self._grid_start(b[partial], w[partial])

        def fit_amp(f):
            # the pulse size for a given split has a closed form (weighted LS)
            return np.sum(w * b * f, axis=1) / np.maximum(np.sum(w * f * f, axis=1), 1e-300)

        f, fx, fy = m.evaluate(x, y)
        A = fit_amp(f)
        r = b - A[:, None] * f
        cost = np.sum(w * r * r, axis=1)
        active = np.ones(x.size, dtype=bool)
        for _ in range(self.iterations):
            ia = np.flatnonzero(active)
            if not ia.size:
                break
            fa, fxa, fya, Aa, wa, ra = f[ia], fx[ia], fy[ia], A[ia], w[ia], r[ia]
            J = np.stack([Aa[:, None] * fxa, Aa[:, None] * fya, fa], axis=-1)  # (n, 4, 3)
            Hm = np.einsum("nka,nk,nkb->nab", J, wa, J)
            g = np.einsum("nka,nk,nk->na", J, wa, ra)
            Hm = Hm + 1e-12 * np.trace(Hm, axis1=1, axis2=2)[:, None, None] * np.eye(3)
            d = np.linalg.solve(Hm, g[..., None])[..., 0]
            step = d[:, :2]
            sl = np.hypot(step[:, 0], step[:, 1])
            small = sl < tol[ia]  # converged: no need to try the step
            active[ia[small]] = False
            if small.all():
                break
            keep = ~small
            ia, step, sl = ia[keep], step[keep], sl[keep]
            wa = wa[keep]
            step = step * np.minimum(1.0, 10.0 / np.maximum(sl, 1e-300))[:, None]
            done = np.zeros(ia.size, dtype=bool)
            accepted = np.zeros(ia.size, dtype=bool)
            taken = step.copy()  # each pulse's accepted step (its own, whatever else is in the batch)
            for _h in range(4):  # step halving until the cost drops
                xn, yn = x[ia] + step[:, 0], y[ia] + step[:, 1]
                fn, fxn, fyn = m.evaluate(xn, yn)
                An = fit_amp_w(wa, b[ia], fn)
                rn = b[ia] - An[:, None] * fn
                cn = np.sum(wa * rn * rn, axis=1)
                take = (cn <= cost[ia]) & ~accepted
                if take.any():
                    k = ia[take]
                    x[k], y[k] = xn[take], yn[take]
                    f[k], fx[k], fy[k] = fn[take], fxn[take], fyn[take]
                    A[k], r[k], cost[k] = An[take], rn[take], cn[take]
                    taken[take] = step[take]
                    accepted |= take
                if accepted.all():
                    break
                step = step * 0.5
            conv = (np.hypot(taken[:, 0], taken[:, 1]) < tol[ia]) | ~accepted
            done |= conv
            active[ia[done]] = False
        xf, yf, _, _ = m.fold(x, y)
        f, fx, fy = m.evaluate(xf, yf)
        A = fit_amp(f)
        J = np.stack([A[:, None] * fx, A[:, None] * fy, f], axis=-1)
        info = np.einsum("nka,nk,nkb->nab", J, w, J)
        info = info + 1e-15 * np.trace(info, axis1=1, axis2=2)[:, None, None] * np.eye(3)
        C = np.linalg.inv(info)
        r = b - A[:, None] * f
        chi2 = np.sum(w * r * r, axis=1)
        poor = chi2 > self.chi2_max
        fl = np.where(off, OFF_PAD, 0) | np.where(poor, POOR_FIT, 0)
        return xf, yf, C[:, 0, 0], C[:, 0, 1], C[:, 1, 1], A, chi2, fl

    # the posterior mean (bayes), around ml's fit
    def _posterior(self, b, w, res):
        """ml's fit -> the posterior mean and covariance of the position, on a
        ``POST_N x POST_N`` grid around it (see :data:`POST_N` and :class:`PosteriorTables`)."""
        x, y, vxx, vxy, vyy, A, chi2, fl = res
        T = _post_tables(self.model)
        step = 2048  # (in chunks: the grid's gather is ~13 kB per pulse)
        parts = [_posterior_core(T, b[i:i + step], w[i:i + step], x[i:i + step], y[i:i + step], vxx[i:i + step],
                                 vyy[i:i + step]) for i in range(0, x.shape[0], step)]
        mx, my, cxx, cxy, cyy, good = (np.concatenate(z) for z in zip(*parts)) if parts else (x, y, vxx, vxy, vyy,
                                                                                              np.isfinite(x))
        out = [np.where(good, val, v0) for val, v0 in ((mx, x), (my, y), (cxx, vxx), (cxy, vxy), (cyy, vyy))]
        return (*out, A, chi2, fl)


def _posterior_core(T: PosteriorTables, b, w, x, y, vxx, vyy):
    """(p, 4) amplitudes and weights, (p,) ml's estimates and variances -> the
    posterior's mean, covariance and where it is usable (finite, some mass)."""
    n = POST_N
    ok = np.isfinite(vxx) & np.isfinite(vyy)
    hx = np.where(ok, np.clip(POST_SPAN * np.sqrt(np.where(ok, np.maximum(vxx, 0.0), 0.0)), POST_MIN, POST_MAX),
                  POST_MAX)
    hy = np.where(ok, np.clip(POST_SPAN * np.sqrt(np.where(ok, np.maximum(vyy, 0.0), 0.0)), POST_MIN, POST_MAX),
                  POST_MAX)
    x0, x1 = np.clip(x - hx, 0.0, T.width), np.clip(x + hx, 0.0, T.width)
    y0, y1 = np.clip(y - hy, 0.0, T.height), np.clip(y + hy, 0.0, T.height)
    gx = x0[:, None] + (x1 - x0)[:, None] * T.t  # (p, n)
    gy = y0[:, None] + (y1 - y0)[:, None] * T.t
    # bilinear in the tables: separable indices, one gather of the four corners
    fx_ = np.minimum(gx * T.inv_hx, T.nx - 1.0)
    fy_ = np.minimum(gy * T.inv_hy, T.ny - 1.0)
    i = np.minimum(fx_.astype(np.intp), T.nx - 2)
    j = np.minimum(fy_.astype(np.intp), T.ny - 2)
    u = (fx_ - i)[:, :, None]
    v = (fy_ - j)[:, None, :]
    k = (i * T.ny)[:, :, None] + j[:, None, :]  # (p, n, n)
    uv = u * v
    wc = np.stack([1.0 - u - v + uv, v - uv, u - uv, uv], axis=-1)  # corners (0,0) (0,1) (1,0) (1,1)
    g = np.einsum("pijcd,pijc->pijd", T.G[k[..., None] + T.corners], wc)
    f = g[..., :4]
    num = np.einsum("pijk,pk->pij", f, w * b)
    den = np.maximum(np.einsum("pijk,pk->pij", f * f, w), 1e-300)
    # -2 log of the likelihood with the pulse size A profiled out, up to a
    # constant: -(sum w b f)^2 / sum w f^2; marginalising A (flat prior) adds
    # den^-1/2; then the prior
    nll = -num * num / den
    lp = -0.5 * (nll - np.min(nll, axis=(1, 2), keepdims=True)) - 0.5 * np.log(den) + g[..., 4]
    lp = np.where(np.isfinite(lp), lp, -np.inf)
    top = np.max(lp, axis=(1, 2), keepdims=True)
    q = np.exp(lp - np.where(np.isfinite(top), top, 0.0))
    tot = np.sum(q, axis=(1, 2))
    good = ok & np.isfinite(tot) & (tot > 0)
    q = q / np.where(good, tot, 1.0)[:, None, None]
    qx = np.sum(q, axis=2)  # marginals over the grid's x and y values
    qy = np.sum(q, axis=1)
    mx = np.sum(qx * gx, axis=1)
    my = np.sum(qy * gy, axis=1)
    dx, dy = gx - mx[:, None], gy - my[:, None]
    # + the grid's own resolution (a posterior narrower than a step still has
    # a step's uncertainty)
    cxx = np.sum(qx * dx * dx, axis=1) + ((x1 - x0) * (1.0 / (n - 1))) ** 2 / 12.0
    cyy = np.sum(qy * dy * dy, axis=1) + ((y1 - y0) * (1.0 / (n - 1))) ** 2 / 12.0
    cxy = np.einsum("pij,pi,pj->p", q, dx, dy)
    return mx, my, cxx, cxy, cyy, good


def _posterior_one(T: PosteriorTables, b, w, x: float, y: float, vxx: float, vyy: float):
    """:func:`_posterior_core` for one pulse: the same grid and arithmetic with
    the scalar set-up in Python and the fewest numpy calls (each costs ~1-5 us
    however small its array; this is the stage's per-spike path)."""
    n = POST_N
    hx = min(max(POST_SPAN * math.sqrt(max(vxx, 0.0)), POST_MIN), POST_MAX)
    hy = min(max(POST_SPAN * math.sqrt(max(vyy, 0.0)), POST_MIN), POST_MAX)
    x0, x1 = min(max(x - hx, 0.0), T.width), min(max(x + hx, 0.0), T.width)
    y0, y1 = min(max(y - hy, 0.0), T.height), min(max(y + hy, 0.0), T.height)
    g = T.t2 * np.array([[x1 - x0], [y1 - y0]]) + np.array([[x0], [y0]])  # (2, n): the grid's x and y values
    fr = np.minimum(g * T.inv_h, T.lim1)
    ij = np.minimum(fr.astype(np.intp), T.lim2)
    uv = fr - ij
    wt = np.stack([1.0 - uv, uv], axis=-1)  # (2, n, 2): per axis, per value, the two nodes' weights
    k = (ij[0] * T.ny)[:, None] + ij[1]  # (n, n)
    gg = np.einsum("abcdk,ac,bd->abk", T.G[k[:, :, None, None] + T.quad], wt[0], wt[1])  # (n, n, 5)
    f = gg[..., :4]
    wv = np.array(w)
    num = f @ (wv * np.array(b))
    den = np.maximum((f * f) @ wv, 1e-300)
    lp = (0.5 / den) * (num * num) - 0.5 * np.log(den) + gg[..., 4]
    q = np.exp(lp - lp.max())
    tot = float(q.sum())
    if not (tot > 0 and math.isfinite(tot)):
        return None
    gx, gy = g[0], g[1]
    qx = q.sum(axis=1) / tot
    qy = q.sum(axis=0) / tot
    mx = float(qx @ gx)
    my = float(qy @ gy)
    cxx = float(qx @ (gx * gx)) - mx * mx + ((x1 - x0) / (n - 1)) ** 2 / 12.0
    cyy = float(qy @ (gy * gy)) - my * my + ((y1 - y0) / (n - 1)) ** 2 / 12.0
    cxy = float(gx @ q @ gy) / tot - mx * my
    if not (math.isfinite(mx) and math.isfinite(my) and math.isfinite(cxx) and math.isfinite(cyy)
            and math.isfinite(cxy)):
        return None
    return mx, my, (max(cxx, 0.0), cxy, max(cyy, 0.0))


#: bayes: the posterior is evaluated on POST_N x POST_N points over +-POST_SPAN
#: of ml's sigma per axis (at least POST_MIN, at most POST_MAX mm), clipped to
#: the pad (its support: the prior is 0 off it). 9 x 9 over +-4 sigma: a step
#: of one sigma, which integrates a Gaussian posterior to ~1e-4 of sigma; a
#: 15 x 15 grid changed the bench's figures by < 1 %.
POST_N = 9
POST_SPAN = 4.0
POST_MIN = 1e-3
POST_MAX = 30.0
#: the posterior's tables: the model sampled every POST_STEP mm (bilinear between)
POST_STEP = 0.25


class PosteriorTables:
    """The forward model and the log prior sampled on a regular grid, for
    ``bayes``'s posterior (a bilinear gather is far cheaper than the bicubic
    per grid point; at 0.25 mm its error in f is ~1e-7, far below the noise).

    The prior is Jeffreys' for the position with the pulse size A a nuisance:
    ``sqrt(det I_eff(x, y))``, ``I_eff`` the Fisher information of (x, y) with
    A profiled out (equal channel noise), i.e. ``1 / sqrt(det CRLB)``: uniform
    in what the four amplitudes can tell apart, so the flat, poorly resolved
    rim gets no more weight than it resolves. It is 0 off the pad (the grid
    never leaves it) and vanishes on the edges (``df/dn = 0``)."""

    def __init__(self, model: ForwardModel, step: float = POST_STEP):
        W, H = model.width, model.height
        self.nx = max(int(math.ceil(W / step)) + 1, 3)
        self.ny = max(int(math.ceil(H / step)) + 1, 3)
        self.inv_hx = (self.nx - 1) / W
        self.inv_hy = (self.ny - 1) / H
        X, Y = np.meshgrid(np.linspace(0, W, self.nx), np.linspace(0, H, self.ny), indexing="ij")
        # evaluated a few grid rows at a time: the model's temporaries for all
        # ~160,000 nodes at once added ~130 MB to the daemon's peak RSS
        f, fx, fy = (np.empty(X.shape + (4,)) for _ in range(3))
        for i in range(0, self.nx, 16):
            f[i : i + 16], fx[i : i + 16], fy[i : i + 16] = model.evaluate(X[i : i + 16], Y[i : i + 16])
        den = np.sum(f * f, -1)
        ixx = np.sum(fx * fx, -1) - np.sum(fx * f, -1) ** 2 / den
        iyy = np.sum(fy * fy, -1) - np.sum(fy * f, -1) ** 2 / den
        ixy = np.sum(fx * fy, -1) - np.sum(fx * f, -1) * np.sum(fy * f, -1) / den
        det = np.maximum(ixx * iyy - ixy * ixy, 0.0)
        # (a floor, so that the edges' zero is a very small, finite prior)
        lp = 0.5 * np.log(det + 1e-12 * float(det.max()) + 1e-300)
        # one row per node: f_1..f_4 and the log prior (one gather for both)
        self.G = np.ascontiguousarray(np.concatenate([f, (lp - lp.max())[..., None]], axis=-1).reshape(-1, 5))
        self.G.setflags(write=False)
        self.corners = np.array([0, 1, self.ny, self.ny + 1], dtype=np.intp)
        self.width, self.height = W, H
        self.t = np.linspace(0.0, 1.0, POST_N)
        # (for the one-pulse path)
        self.t2 = np.stack([self.t, self.t])
        self.inv_h = np.array([[self.inv_hx], [self.inv_hy]])
        self.lim1 = np.array([[self.nx - 1.0], [self.ny - 1.0]])
        self.lim2 = np.array([[self.nx - 2], [self.ny - 2]], dtype=np.intp)
        self.quad = np.array([[0, 1], [self.ny, self.ny + 1]], dtype=np.intp)


_POST: dict[int, tuple[ForwardModel, PosteriorTables]] = {}


def _post_tables(model: ForwardModel) -> PosteriorTables:
    got = _POST.get(id(model))
    if got is None or got[0] is not model:
        if len(_POST) >= 8:
            _POST.pop(next(iter(_POST)))
        got = (model, PosteriorTables(model))
        _POST[id(model)] = got
    return got[1]


def _grid_points(model: ForwardModel, n: int = 41):
    g = np.linspace(0.0, 1.0, n)
    X, Y = np.meshgrid(g * model.width, g * model.height, indexing="ij")
    X, Y = X.ravel(), Y.ravel()
    return X, Y, model.fractions(X, Y)


def _grid_start(self, b, w):
    X, Y, F = _grid_points(self.model)
    # profiled cost over the grid: min_A sum w (b - A f)^2 = sum w b^2 - (sum w b f)^2 / sum w f^2
    num = np.einsum("nk,gk->ng", w * b, F)
    den = np.einsum("nk,gk->ng", w, F * F)
    k = np.argmax(num * num / np.maximum(den, 1e-300), axis=1)
    return X[k], Y[k]


TouchLocator._grid_start = _grid_start


def fit_amp_w(w, b, f):
    return np.sum(w * b * f, axis=1) / np.maximum(np.sum(w * f * f, axis=1), 1e-300)


_TABLES: dict[tuple[int, int], tuple[ForwardModel, IsolineTable]] = {}


def _table(model: ForwardModel, n: int) -> IsolineTable:
    """Tables are built once per (model, resolution) and shared (read-only)."""
    key = (id(model), int(n))
    got = _TABLES.get(key)
    if got is None or got[0] is not model:
        if len(_TABLES) >= 16:
            _TABLES.pop(next(iter(_TABLES)))
        got = (model, IsolineTable(model, n))
        _TABLES[key] = got
    return got[1]


# ------------------------------------------------------------------ scalar path


def _estimate(x, y, cov, amplitude, reason, flags, chi2):
    """``Estimate(...)`` without the frozen dataclass's per-field ``object.__setattr__``
    (0.9 us of a 4 us isoline call): the same object, its fields set in one go."""
    e = _new(Estimate)
    d = e.__dict__
    d["x"] = x
    d["y"] = y
    d["cov"] = cov
    d["amplitude"] = amplitude
    d["reason"] = reason
    d["flags"] = flags
    d["chi2"] = chi2
    return e


_new = object.__new__


def _one(L: TouchLocator, amplitudes, sigma, peak) -> Estimate:
    # (written out for four channels, in plain floats with the constants in
    # locals: this runs once per spike in the stage, and every attribute
    # lookup, call or temporary object shows in its ~4 us)
    a0, a1, a2, a3 = amplitudes
    a0, a1, a2, a3 = float(a0), float(a1), float(a2), float(a3)
    if isinstance(sigma, (int, float)):
        s0 = s1 = s2 = s3 = float(sigma)
    elif len(sigma) == 4:
        s0, s1, s2, s3 = sigma
        s0, s1, s2, s3 = float(s0), float(s1), float(s2), float(s3)
    else:
        sg = [float(v) for v in sigma]
        s0, s1, s2, s3 = sg * 4 if len(sg) == 1 else sg
    # finite, and within SANE (NaN fails every comparison, +-inf the bounds)
    if not (-SANE <= a0 <= SANE and -SANE <= a1 <= SANE and -SANE <= a2 <= SANE and -SANE <= a3 <= SANE
            and 0.0 <= s0 <= SANE and 0.0 <= s1 <= SANE and 0.0 <= s2 <= SANE and 0.0 <= s3 <= SANE):
        return _NONE[NON_FINITE]
    s = ((a0 + a1) + a2) + a3
    S = -s if s < 0 else s
    if S <= L.min_sum or S <= L.min_snr * math.sqrt(s0 * s0 + s1 * s1 + s2 * s2 + s3 * s3):
        return _NONE[TOO_SMALL]
    if s < 0:
        sign = -1.0
        b0, b1, b2, b3 = -a0, -a1, -a2, -a3
    else:
        sign = 1.0
        b0, b1, b2, b3 = a0, a1, a2, a3
    meth = L.method
    fitted = L._fitted
    if fitted:
        k = L.mixed_k
        if b0 < -k * s0 or b1 < -k * s1 or b2 < -k * s2 or b3 < -k * s3:
            return _NONE[SIGN_MIXED]
    elif meth == "ratio3":
        if b0 <= 0 or b1 <= 0 or b2 <= 0 or b3 <= 0:
            return _NONE[SIGN_MIXED]
    elif b0 < 0 or b1 < 0 or b2 < 0 or b3 < 0:
        return _NONE[SIGN_MIXED]
    sat = None
    lim = L.saturation
    if lim is not None:
        q0, q1, q2, q3 = abs(a0) >= lim, abs(a1) >= lim, abs(a2) >= lim, abs(a3) >= lim
        if peak is not None and len(peak) == 4:
            # (a peak sample at the rail counts too; a non-finite one does not)
            p0, p1, p2, p3 = peak
            p0, p1, p2, p3 = abs(float(p0)), abs(float(p1)), abs(float(p2)), abs(float(p3))
            q0 = q0 or (lim <= p0 < math.inf)
            q1 = q1 or (lim <= p1 < math.inf)
            q2 = q2 or (lim <= p2 < math.inf)
            q3 = q3 or (lim <= p3 < math.inf)
        n_sat = q0 + q1 + q2 + q3
        sat = [q0, q1, q2, q3]
        if n_sat > (1 if fitted else 0):
            return _NONE[SATURATED]
        if not n_sat:
            sat = None
        else:  # rare: the vectorised path's grid start (a railed channel spoils the table's)
            return L.locate(np.array([[a0, a1, a2, a3]]), np.array([[s0, s1, s2, s3]]),
                            None if peak is None or len(peak) != 4 else np.array([peak], dtype=np.float64)).one(0)
    # (a zero sigma, digital silence, would give infinite weights)
    floor = 1e-9 * S + 1e-300
    if s0 < floor:
        s0 = floor
    if s1 < floor:
        s1 = floor
    if s2 < floor:
        s2 = floor
    if s3 < floor:
        s3 = floor
    v0, v1, v2, v3 = s0 * s0, s1 * s1, s2 * s2, s3 * s3
    flags = 0
    chi2 = 0.0
    amp = S
    if meth == "ratio3":
        c0, c1, c2, c3 = 1.0 / b0, 1.0 / b1, 1.0 / b2, 1.0 / b3
        C = ((c0 + c1) + c2) + c3
        rx, ry = (c2 + c3) / C, (c1 + c2) / C
        # d r / d b_k = -(e_k - r) c_k^2 / C
        q0, q1, q2, q3 = c0 * c0 / C, c1 * c1 / C, c2 * c2 / C, c3 * c3 / C
        gx0, gx1, gx2, gx3 = rx * q0, rx * q1, (rx - 1.0) * q2, (rx - 1.0) * q3
        gy0, gy1, gy2, gy3 = ry * q0, (ry - 1.0) * q1, (ry - 1.0) * q2, ry * q3
        cxx = v0 * gx0 * gx0 + v1 * gx1 * gx1 + v2 * gx2 * gx2 + v3 * gx3 * gx3
        cxy = v0 * gx0 * gy0 + v1 * gx1 * gy1 + v2 * gx2 * gy2 + v3 * gx3 * gy3
        cyy = v0 * gy0 * gy0 + v1 * gy1 * gy1 + v2 * gy2 * gy2 + v3 * gy3 * gy3
    else:
        rx, ry = (b0 + b1) / S, (b0 + b3) / S
        # d rx / d b = (1 - rx, 1 - rx, -rx, -rx) / S, d ry / d b = (1 - ry, -ry, -ry, 1 - ry) / S
        px, qx, py, qy = (1.0 - rx) / S, rx / S, (1.0 - ry) / S, ry / S
        cxx = (v0 + v1) * (px * px) + (v2 + v3) * (qx * qx)
        cxy = (v0 * py - v1 * qy) * px + (v2 * qy - v3 * py) * qx
        cyy = (v0 + v3) * (py * py) + (v1 + v2) * (qy * qy)
    W, H = L._wh
    if L.curves is not None:
        cx, cy = L.curves
        x, mx = cx.one(rx)
        y, my = cy.one(ry)
        if x < 0 or x > W or y < 0 or y > H:
            flags = OFF_PAD
        x = 0.0 if x < 0.0 else (W if x > W else x)
        y = 0.0 if y < 0.0 else (H if y > H else y)
        cov = (cxx * mx * mx, cxy * mx * my, cyy * my * my)
    else:
        x, y, d, g00, g01, g10, g11 = _lookup_one(L.table, rx, ry)
        if d > L.off_k * math.sqrt((cxx + cyy) / 2) + 1e-9:
            flags = OFF_PAD
        x = 0.0 if x < 0.0 else (W if x > W else x)
        y = 0.0 if y < 0.0 else (H if y > H else y)
        if not fitted:
            # G Cr G'
            e00 = g00 * cxx + g01 * cxy
            e01 = g00 * cxy + g01 * cyy
            e10 = g10 * cxx + g11 * cxy
            e11 = g10 * cxy + g11 * cyy
            cov = (e00 * g00 + e01 * g01, e00 * g10 + e01 * g11, e10 * g10 + e11 * g11)
        else:
            m = L.model
            w = [1.0 / v0, 1.0 / v1, 1.0 / v2, 1.0 / v3]
            if sat is not None:
                w = [0.0 if q else wk for q, wk in zip(sat, w)]
                flags |= SAT_FIT
            # stop iterating once a step is 1 % of the estimate's own sigma (the
            # table's isoline covariance): the rest is far below the noise
            sxx = g00 * g00 * cxx + 2 * g00 * g01 * cxy + g01 * g01 * cyy
            syy = g10 * g10 * cxx + 2 * g10 * g11 * cxy + g11 * g11 * cyy
            tol = max(L.tolerance, 0.01 * math.sqrt(max(min(sxx, syy), 0.0)))
            x, y, amp, cov, chi2 = _ml_one(L, [b0, b1, b2, b3], w, x, y, tol)
            if chi2 > L.chi2_max:
                flags |= POOR_FIT
            fit_xy = x, y
            if meth == "bayes" and math.isfinite(cov[0]) and math.isfinite(cov[1]) and math.isfinite(cov[2]):
                r = _posterior_one(_post_tables(m), [b0, b1, b2, b3], w, x, y, cov[0], cov[2])
                if r is not None:
                    x, y, cov = r
    c0, c1, c2 = cov
    # (x - x is 0 for a finite x, NaN for inf and NaN)
    if not (x - x == 0.0 and y - y == 0.0 and c0 - c0 == 0.0 and c1 - c1 == 0.0 and c2 - c2 == 0.0
            and amp - amp == 0.0):
        return _NONE[TOO_SMALL]  # (cannot happen with screened input; never NaN out)
    r = L.near_radius
    for ex, ey in L._electrodes:
        if -r < x - ex < r and -r < y - ey < r and math.hypot(x - ex, y - ey) < r:
            flags |= NEAR_ELECTRODE
            break
    if meth == "bayes":  # (the prior pulls a touch on an electrode inwards; the fit says where it is)
        fx_, fy_ = fit_xy
        if any(math.hypot(fx_ - ex, fy_ - ey) < r for ex, ey in L._electrodes):
            flags |= NEAR_ELECTRODE
    return _estimate(x, y, cov, amp * sign, OK, flags, chi2)


_NONE = {r: Estimate(0.0, 0.0, (0.0, 0.0, 0.0), 0.0, r, 0, 0.0) for r in range(len(REASONS))}


def _lookup_one(T: IsolineTable, rx: float, ry: float):
    """:meth:`IsolineTable.lookup` for one point: x, y, d, dx/drx, dx/dry, dy/drx, dy/dry."""
    (rl, fl, sl, bl, r0, k, nb, last, ql, gl, tl, cl, q0, kq, nq, lastq, n1, n2, n, cells) = T._scalar
    # each curve's segment (bisect_right - 1, clipped to the end segments): the
    # bucket's first, then forward (buckets hold ~1 node: 4 per node on average)
    t = (rx - r0) * k
    if t < 0.0:
        i = 0
    elif t >= nb:
        i = last
    else:
        i = bl[int(t)]
        while i > 0 and rl[i] > rx:  # (round-off at a bucket's edge)
            i -= 1
        while i < last and rl[i + 1] <= rx:
            i += 1
    t = (ry - q0) * kq
    if t < 0.0:
        j = 0
    elif t >= nq:
        j = lastq
    else:
        j = cl[int(t)]
        while j > 0 and ql[j] > ry:
            j -= 1
        while j < lastq and ql[j + 1] <= ry:
            j += 1
    # the position in table steps (the curves' u and v, less the table's origin, over its step)
    fu = fl[i] + (rx - rl[i]) * sl[i]
    fv = gl[j] + (ry - ql[j]) * tl[j]
    beyond = fu < 0.0 or fu > n1 or fv < 0.0 or fv > n1
    if beyond:
        ou, ov = fu, fv
    fu = 0.0 if fu < 0.0 else (n1 if fu > n1 else fu)
    fv = 0.0 if fv < 0.0 else (n1 if fv > n1 else fv)
    i = int(fu)
    if i > n2:
        i = n2
    j = int(fv)
    if j > n2:
        j = n2
    a, b = fu - i, fv - j
    c = cells.get(i * n + j)
    if c is None:
        c = T._cell(i, j)
    (x0, xa, xb, xab, y0, ya, yb, yab, d, p0, pa, pb, pab, q0, qa, qb, qab, r0, ra, rb, rab, z0, za, zb, zab) = c
    if beyond:
        d += T._beyond_one(T.u0 + ou * T.hu, T.v0 + ov * T.hv)
    return (x0 + a * xa + b * (xb + a * xab), y0 + a * ya + b * (yb + a * yab), d,
            p0 + a * pa + b * (pb + a * pab), q0 + a * qa + b * (qb + a * qab),
            r0 + a * ra + b * (rb + a * rab), z0 + a * za + b * (zb + a * zab))


def _cell_coefficients(m: ForwardModel, i: int, j: int) -> list:
    """Cell (i, j)'s patch as 4 tuples (one per channel) of its 16 coefficients
    ``c[p][q]`` (u^p v^q), row by row: converting them costs more than the
    arithmetic, and touches come back to the same few cells, so some are kept."""
    cache = m.__dict__.get("_cells")
    if cache is None:
        cache = m.__dict__["_cells"] = {}
    elif len(cache) >= 4096:
        cache.clear()
    C = cache[i * m.nodes[1] + j] = [tuple(c) for c in m._coef[i, j].reshape(4, 16).tolist()]
    return C


def _patch(m: ForwardModel, x: float, y: float):
    """The folded point's cell coefficients, (u, v) in it and d/dx, d/dy scales."""
    W, H = m.width, m.height
    x = x % (2 * W)
    y = y % (2 * H)
    sx = sy = 1.0
    if x > W:
        x, sx = 2 * W - x, -1.0
    if y > H:
        y, sy = 2 * H - y, -1.0
    nx, ny = m.nodes
    gx, gy = x / m.dx, y / m.dy
    i = int(gx)
    i = 0 if i < 0 else (nx - 2 if i > nx - 2 else i)
    j = int(gy)
    j = 0 if j < 0 else (ny - 2 if j > ny - 2 else j)
    C = m.__dict__.get("_cells", _NO_CELLS).get(i * ny + j)
    if C is None:
        C = _cell_coefficients(m, i, j)
    return C, gx - i, gy - j, sx / m.dx, sy / m.dy


_NO_CELLS: dict = {}


def _horner(c, u: float, v: float, kx: float, ky: float) -> tuple[float, float, float]:
    """One channel's bicubic patch ``c`` (16 coefficients, row-major in u) at (u, v): the
    value and its x and y derivatives, by Horner in v, then in u (ForwardModel.evaluate's
    arithmetic, in Python floats)."""
    (r00, r01, r02, r03, r10, r11, r12, r13, r20, r21, r22, r23, r30, r31, r32, r33) = c
    a0 = r00 + v * (r01 + v * (r02 + v * r03))
    a1 = r10 + v * (r11 + v * (r12 + v * r13))
    a2 = r20 + v * (r21 + v * (r22 + v * r23))
    a3 = r30 + v * (r31 + v * (r32 + v * r33))
    f = a0 + u * (a1 + u * (a2 + u * a3))
    fx = (a1 + u * (2.0 * a2 + 3.0 * u * a3)) * kx
    fy = ((r01 + v * (2.0 * r02 + 3.0 * v * r03)) + u * ((r11 + v * (2.0 * r12 + 3.0 * v * r13))
          + u * ((r21 + v * (2.0 * r22 + 3.0 * v * r23)) + u * (r31 + v * (2.0 * r32 + 3.0 * v * r33))))) * ky
    return f, fx, fy


def _gauss_newton_at(m: ForwardModel, x: float, y: float, b, w, wb):
    """At one point: the pulse size A fitted (weighted least squares) and Gauss-Newton's
    normal equations for (x, y, A): ``(A, h00, h01, h02, h11, h12, h22, g0, g1, g2, cost)``.

    The model's evaluation (:meth:`ForwardModel.evaluate`: per channel the bicubic
    patch by Horner in v, then in u) and the sums over the four channels
    written out: this is the ml locator's inner loop (two or three calls a pulse),
    where every list, call and index showed. The arithmetic is that of the loop
    form it replaced, term for term and in the same order, so the same bits (``wb``
    is ``w * b``, the numerator's first product)."""
    C, u, v, kx, ky = _patch(m, x, y)
    f0, x0, y0 = _horner(C[0], u, v, kx, ky)
    f1, x1, y1 = _horner(C[1], u, v, kx, ky)
    f2, x2, y2 = _horner(C[2], u, v, kx, ky)
    f3, x3, y3 = _horner(C[3], u, v, kx, ky)
    b0, b1, b2, b3 = b
    w0, w1, w2, w3 = w
    q0, q1, q2, q3 = w0 * f0, w1 * f1, w2 * f2, w3 * f3
    # the pulse size: sum w b f / sum w f^2 (as sum() adds: from 0.0, in channel order)
    num = 0.0 + wb[0] * f0 + wb[1] * f1 + wb[2] * f2 + wb[3] * f3
    den = 0.0 + q0 * f0 + q1 * f1 + q2 * f2 + q3 * f3
    A = num / den if den > 0 else 0.0
    # per channel: residual r, Jacobian (A fx, A fy, f), weighted
    r0, r1, r2, r3 = b0 - A * f0, b1 - A * f1, b2 - A * f2, b3 - A * f3
    jx0, jx1, jx2, jx3 = A * x0, A * x1, A * x2, A * x3
    jy0, jy1, jy2, jy3 = A * y0, A * y1, A * y2, A * y3
    e0, e1, e2, e3 = w0 * r0, w1 * r1, w2 * r2, w3 * r3
    u0, u1, u2, u3 = w0 * jx0, w1 * jx1, w2 * jx2, w3 * jx3
    v0, v1, v2, v3 = w0 * jy0, w1 * jy1, w2 * jy2, w3 * jy3
    return (A,
            0.0 + u0 * jx0 + u1 * jx1 + u2 * jx2 + u3 * jx3,
            0.0 + u0 * jy0 + u1 * jy1 + u2 * jy2 + u3 * jy3,
            0.0 + u0 * f0 + u1 * f1 + u2 * f2 + u3 * f3,
            0.0 + v0 * jy0 + v1 * jy1 + v2 * jy2 + v3 * jy3,
            0.0 + v0 * f0 + v1 * f1 + v2 * f2 + v3 * f3,
            0.0 + q0 * f0 + q1 * f1 + q2 * f2 + q3 * f3,
            0.0 + e0 * jx0 + e1 * jx1 + e2 * jx2 + e3 * jx3,
            0.0 + e0 * jy0 + e1 * jy1 + e2 * jy2 + e3 * jy3,
            0.0 + e0 * f0 + e1 * f1 + e2 * f2 + e3 * f3,
            0.0 + e0 * r0 + e1 * r1 + e2 * r2 + e3 * r3)


def _ml_one(L: TouchLocator, b, w, x, y, tol: float):
    """Gauss-Newton with step halving on (x, y, A) for one pulse; the symmetric 3x3
    systems solved by Cramer's rule (well conditioned here: damped), of which only
    the position rows are needed (the step) and the position block (the covariance)."""
    m = L.model
    wb = (w[0] * b[0], w[1] * b[1], w[2] * b[2], w[3] * b[3])
    A, h00, h01, h02, h11, h12, h22, g0, g1, g2, cost = _gauss_newton_at(m, x, y, b, w, wb)
    hypot = math.hypot
    for _ in range(L.iterations):
        e = 1e-12 * (h00 + h11 + h22)
        a, bb, c, ee, f_, i = h00 + e, h01 + 0.0, h02 + 0.0, h11 + e, h12 + 0.0, h22 + e
        m00 = ee * i - f_ * f_
        det = a * m00 - bb * (bb * i - f_ * c) + c * (bb * f_ - ee * c)
        if det == 0 or not math.isfinite(det):
            break
        sx_ = (m00 / det) * g0 + ((c * f_ - bb * i) / det) * g1 + ((bb * f_ - c * ee) / det) * g2
        sy_ = ((f_ * c - bb * i) / det) * g0 + ((a * i - c * c) / det) * g1 + ((c * bb - a * f_) / det) * g2
        sl = hypot(sx_, sy_)
        if sl < tol:
            break  # converged: the step would not move it measurably
        if sl > 10.0:
            sx_, sy_ = sx_ * 10.0 / sl, sy_ * 10.0 / sl
        accepted = False
        for _h in range(4):
            xn, yn = x + sx_, y + sy_
            got = _gauss_newton_at(m, xn, yn, b, w, wb)
            if got[10] <= cost:
                x, y = xn, yn
                A, h00, h01, h02, h11, h12, h22, g0, g1, g2, cost = got
                accepted = True
                break
            sx_, sy_ = sx_ * 0.5, sy_ * 0.5
        if not accepted or hypot(sx_, sy_) < tol:
            break
    W, H = m.width, m.height
    if not (0.0 <= x <= W and 0.0 <= y <= H):
        x = x % (2 * W)
        y = y % (2 * H)
        x = 2 * W - x if x > W else x
        y = 2 * H - y if y > H else y
        A, h00, h01, h02, h11, h12, h22, _, _, _, cost = _gauss_newton_at(m, x, y, b, w, wb)
    e = 1e-15 * (h00 + h11 + h22)
    a, bb, c, ee, f_, i = h00 + e, h01 + 0.0, h02 + 0.0, h11 + e, h12 + 0.0, h22 + e
    m00 = ee * i - f_ * f_
    det = a * m00 - bb * (bb * i - f_ * c) + c * (bb * f_ - ee * c)
    if det == 0 or not math.isfinite(det):
        return x, y, A, (float("inf"),) * 3, cost
    return x, y, A, (m00 / det, (c * f_ - bb * i) / det, (a * i - c * c) / det), cost
