"""Empirical calibration: measured splits at known points correct the forward model.

A drop-cast film is thicker at its rim and uneven inside (Supp. Fig. 15a); the
profile's nominal (uniform) film then predicts the split of a touch's current
wrongly by up to 0.05 in a fraction, which is ~20 mm RMS of position error for
every model-based method (bench locate). Touching the pad at known points
measures the true split there: each point's pulses give a mean fraction vector
``f_meas`` (weighted by their SNR, outliers dropped).

The correction is a smooth field added to the model's fractions,
``f(x, y) = f_model(x, y) + R(x, y)``, with ``R`` a thin-plate-spline (degree-1
polynomial) interpolation of the residuals ``f_meas - f_model`` at the points,
regularised by each point's noise (``smoothing ~ alpha sigma_i^2``, alpha by
5-fold cross-validation). It is evaluated once on the model's node grid, so
the calibrated model is an ordinary :class:`~bioai2d.locate.model.ForwardModel`
and every method (centre-line curves, isoline table, ML, the CRLB) uses it
unchanged. Why residuals and not a warp of positions: the fractions are what
the film defines, they carry the third degree of freedom ML uses, and the
residual of a physical film is smooth (harmonic away from the rim), so a grid
of points at ~12 mm resolves it (9 x 9 noise-free points: 0.08 mm RMS in
[10, 90]^2, 0.4 mm over the whole pad, from ~21 mm uncorrected).

A calibration file (JSON) holds the points and measured fractions (small, and
the fit is rebuilt in milliseconds when loaded), the base profile's film
description (so a calibration is never applied to another pad), the chosen
smoothing and, optionally, a fitted force curve.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, InputError, Problem
from .force import ForceCurve
from .model import ForwardModel

FORMAT = "bioai2d-calibration"
VERSION = 1


def base_spec(profile) -> dict[str, Any]:
    """What a calibration's base model depends on (the film_for_profile key)."""
    return {"pad": profile.pad.model_dump(mode="json"), "electrodes": profile.electrode_positions().tolist(),
            "film": profile.film.model_dump(mode="json"), "r_ex": float(profile.adc.r_ex)}


@dataclass
class Calibration:
    """Measured fractions at known points (and optionally a force curve) for one pad."""

    base: dict[str, Any]
    x: np.ndarray
    y: np.ndarray
    fractions: np.ndarray  # (m, 4)
    sigma: np.ndarray  # (m,) standard error of each point's mean fraction
    pulses: np.ndarray  # (m,) pulses averaged
    smoothing: float | None = None  # alpha; None: choose by cross-validation
    force: ForceCurve | None = None
    info: dict[str, Any] = field(default_factory=dict)

    # ------------------------------------------------------------------ model
    def model(self, base: ForwardModel) -> ForwardModel:
        """The base model with this calibration's correction."""
        pts = np.column_stack([self.x, self.y])
        alpha = self.smoothing
        if alpha is None:
            alpha = choose_smoothing(base, pts, self.fractions, self.sigma)
        self.smoothing = alpha
        return corrected_model(base, pts, self.fractions, self.sigma, alpha)

    # -------------------------------------------------------------------- I/O
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT, "version": VERSION, "base": self.base,
            "points": [{"x": float(a), "y": float(b), "fractions": [float(v) for v in f], "sigma": float(s),
                        "pulses": int(n)} for a, b, f, s, n in zip(self.x, self.y, self.fractions, self.sigma,
                                                                   self.pulses)],
            "smoothing": self.smoothing,
            "force": self.force.to_dict() if self.force is not None else None,
            "info": self.info,
        }

    def save(self, path: str | Path) -> Path:
        path = Path(path)
        try:
            path.write_text(json.dumps(self.to_dict(), indent=1) + "\n", encoding="utf-8")
        except OSError as exc:
            raise InputError.at(path, 0, f"cannot write calibration: {exc.strerror or exc}") from None
        return path

    @classmethod
    def from_dict(cls, d: Any, file: str = "") -> "Calibration":
        def bad(msg: str) -> ConfigError:
            return ConfigError(Problem(file, 0, f"calibration: {msg}"))

        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise bad(f"not a {FORMAT} file")
        if d.get("version") != VERSION:
            raise bad(f"unsupported version {d.get('version')!r} (this build reads {VERSION})")
        pts = d.get("points")
        if not isinstance(pts, list) or len(pts) < 4:
            raise bad("needs at least 4 points")
        try:
            x = np.array([float(p["x"]) for p in pts])
            y = np.array([float(p["y"]) for p in pts])
            fr = np.array([[float(v) for v in p["fractions"]] for p in pts])
            sg = np.array([float(p.get("sigma", 1e-3)) for p in pts])
            n = np.array([int(p.get("pulses", 1)) for p in pts])
        except (KeyError, TypeError, ValueError):
            raise bad("each point needs x, y and four fractions") from None
        if fr.shape != (x.size, 4) or not (np.all(np.isfinite(fr)) and np.all(np.isfinite(x))
                                           and np.all(np.isfinite(y)) and np.all(sg > 0)):
            raise bad("points must be finite, with four fractions and a positive sigma each")
        force = ForceCurve.from_dict(d["force"]) if d.get("force") else None
        sm = d.get("smoothing")
        return cls(base=d.get("base") or {}, x=x, y=y, fractions=fr, sigma=sg, pulses=n,
                   smoothing=None if sm is None else float(sm), force=force, info=d.get("info") or {})

    @classmethod
    def load(cls, path: str | Path) -> "Calibration":
        path = Path(path)
        try:
            d = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(Problem(str(path), 0, "no such calibration file")) from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ConfigError(Problem(str(path), 0, f"cannot read calibration: {exc}")) from None
        return cls.from_dict(d, str(path))

    def check_profile(self, profile, file: str = "") -> None:
        """A calibration belongs to one pad: refuse it for another film or geometry."""
        if not self.base:
            return
        mine = base_spec(profile)
        diff = [k for k in ("pad", "electrodes", "film", "r_ex") if json.dumps(mine.get(k), sort_keys=True)
                != json.dumps(self.base.get(k), sort_keys=True)]
        if diff:
            raise ConfigError(Problem(file, 0, "calibration: made against another sensor profile (its "
                                               + ", ".join(diff) + " differ from the scene's)"))


# ---------------------------------------------------------------------- fitting


def _rbf(pts: np.ndarray, resid: np.ndarray, smoothing: np.ndarray):
    from scipy.interpolate import RBFInterpolator

    return RBFInterpolator(pts, resid, kernel="thin_plate_spline", degree=1, smoothing=smoothing)


def _smooth_vec(sigma: np.ndarray, alpha: float) -> np.ndarray:
    s = np.asarray(sigma, dtype=float)
    return alpha * (s / np.median(s)) ** 2


#: Candidate smoothing strengths (thin-plate kernel units: r^2 log r with r in mm).
ALPHAS = (0.0, 1e-4, 1e-3, 1e-2, 3e-2, 0.1, 0.3, 1.0, 3.0, 10.0, 100.0)


def choose_smoothing(base: ForwardModel, pts: np.ndarray, fractions: np.ndarray, sigma: np.ndarray,
                     folds: int = 5, seed: int = 0) -> float:
    """Pick the smoothing by k-fold cross-validation (noise-weighted squared error)."""
    resid = fractions - base.fractions(pts[:, 0], pts[:, 1])
    m = pts.shape[0]
    if m < 2 * folds:
        return 0.0
    order = np.random.default_rng(seed).permutation(m)
    w = 1.0 / np.asarray(sigma) ** 2
    best, best_err = 0.0, math.inf
    for a in ALPHAS:
        err = 0.0
        for k in range(folds):
            test = order[k::folds]
            train = np.setdiff1d(order, test)
            try:
                f = _rbf(pts[train], resid[train], _smooth_vec(sigma[train], a))
            except (np.linalg.LinAlgError, ValueError):
                err = math.inf
                break
            e = f(pts[test]) - resid[test]
            err += float(np.sum(w[test, None] * e * e))
        if err < best_err:
            best, best_err = a, err
    return best


def corrected_model(base: ForwardModel, pts: np.ndarray, fractions: np.ndarray, sigma: np.ndarray,
                    alpha: float) -> ForwardModel:
    resid = fractions - base.fractions(pts[:, 0], pts[:, 1])
    f = _rbf(pts, resid, _smooth_vec(sigma, alpha))
    nx, ny = base.nodes
    X, Y = np.meshgrid(np.linspace(0, base.width, nx), np.linspace(0, base.height, ny), indexing="ij")
    R = f(np.column_stack([X.ravel(), Y.ravel()])).reshape(nx, ny, 4)
    table = np.maximum(base.table + R, 1e-6)
    return base.with_table(table / table.sum(axis=2, keepdims=True), name=f"{base.name}+calibration")


def point_fractions(amplitudes: np.ndarray, sigma: np.ndarray, reject: float = 5.0) -> tuple[np.ndarray, float, int]:
    """One calibration point's split from its pulses: ``(mean fractions, standard
    error, pulses used)``. Pulses are weighted by their SNR^2 (a pulse's fraction
    error ~ noise / amplitude); pulses farther than ``reject`` robust sigmas from
    the median split (a stray touch, two fingers) are dropped."""
    a = np.asarray(amplitudes, dtype=float).reshape(-1, 4)
    sg = np.broadcast_to(np.asarray(sigma, dtype=float), a.shape)
    s = a.sum(axis=1)
    ok = np.all(np.isfinite(a), axis=1) & np.all(np.isfinite(sg), axis=1) & (np.abs(s) > 0)
    a, sg, s = a[ok], sg[ok], s[ok]
    if not a.shape[0]:
        return np.full(4, np.nan), math.inf, 0
    f = a / s[:, None]
    snr = np.abs(s) / np.sqrt(np.mean(sg * sg, axis=1))
    med = np.median(f, axis=0)
    dev = np.max(np.abs(f - med), axis=1)
    mad = 1.4826 * np.median(dev) if a.shape[0] >= 4 else math.inf
    keep = dev <= max(reject * mad, 1e-12) if math.isfinite(mad) else np.ones(dev.size, bool)
    w = snr[keep] ** 2
    mean = np.sum(f[keep] * w[:, None], axis=0) / np.sum(w)
    # a fraction's noise from one pulse is ~ sqrt(3/4) / SNR (it shares the sum's)
    se = math.sqrt(0.75 / float(np.sum(w)))
    return mean, se, int(keep.sum())


def calibration_file(ctx, value: str) -> Path:
    """A stage's ``calibration:`` param as a file: relative to the config's folder, else to
    the working directory; a ConfigError naming both places when neither has it."""
    first = ctx.resolve(value)
    if first.is_file():
        return first
    here = Path(value).expanduser()
    if here.is_file():
        return here
    raise ConfigError(Problem(str(first), 0, f"{ctx.node}: no such calibration file "
                                             f"(looked at {first} and {here.resolve()})"))

