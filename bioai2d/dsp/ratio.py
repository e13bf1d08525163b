"""The ratio locator: four pulse amplitudes -> position (mm), force (N), sigma (mm).

The seed's coordinates are ratios of the electrode voltages (Supp. Note 3):

    rx = (V1 + V2) / S,   ry = (V1 + V4) / S,   S = V1 + V2 + V3 + V4   (eq. 22-23)

With the frame of DESIGN.md (E1 (W,H), E2 (W,0), E3 (0,0), E4 (0,H)) rx grows
with x and ry with y. The ratios are dimensionless and independent of the
pulse's size, so one pulse gives one position.

To get millimetres each ratio is mapped onto its axis through the film
model's own ratio along that axis's centre line: rx(x, H/2) for x in [0, W]
and ry(W/2, y) for y in [0, H], sampled once from :mod:`bioai2d.sensor.film`
and inverted piecewise linearly. The ratio is far from linear in position
(with corner point electrodes the split is dominated by the spreading
resistance near each electrode, so rx(x) is S-shaped), which is why an affine
map anchored on the mid-edges errs by up to 18 mm in the central
[30, 70]^2 mm square; the centre-line curves are exact on both centre lines
and err by about 5 mm at most in that square. Each axis is still inverted on
its own, so the isolines' bending towards the corners (Supp. Figs. 13-14)
is not undone: the two-dimensional inversions (isoline intersection,
maximum likelihood) are in :mod:`bioai2d.locate`, whose ``ratio`` method maps
the same ratios through the same kind of centre-line curves (of the smooth
model, with per-channel noise and a full covariance); this module is kept as
the plain baseline kernel and for its reason codes.

Force is ``|S| * force_per_volt``: a linear gain (the locator stage uses the
force curve of :mod:`bioai2d.locate.force` unless given ``force_per_volt``).

Uncertainty: first-order propagation of an independent per-channel noise
sigma through the ratio,

    d rx / d V1 = d rx / d V2 = (1 - rx) / S,   d rx / d V3 = d rx / d V4 = -rx / S
    var(rx) = sigma^2 * (2 (1 - rx)^2 + 2 rx^2) / S^2

(same for ry), scaled by the map's local gain (mm per unit ratio); the reported
sigma is the RMS of the two axes, sqrt((sx^2 + sy^2) / 2).
"""

from __future__ import annotations

import math
from bisect import bisect_right
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..sensor.film import Film

#: Reason codes for amplitudes that give no touch (index into REASONS).
OK = 0
NON_FINITE = 1  # an amplitude or the noise is NaN/Inf
TOO_SMALL = 2  # |S| is zero or below the minimum sum
SIGN_MIXED = 3  # some channel has the opposite sign of the sum
REASONS = ("ok", "non_finite", "too_small", "sign_mixed")

#: Sums below this (volts) are numerically zero: no ratio from them.
MIN_SUM = 1e-9


@dataclass(frozen=True)
class RatioMap:
    """Per axis, ratio -> mm through the film model's ratio along the centre line.

    ``r_x[i] -> pos_x[i]`` is strictly increasing; between samples the map is
    linear, beyond the ends it extends the end segments (so a ratio past an
    edge maps off the pad, to be clipped and flagged). The same arithmetic is
    used by the vectorised and the scalar path, so both give the same bits.
    """

    width: float
    height: float
    r_x: tuple[float, ...]
    pos_x: tuple[float, ...]
    r_y: tuple[float, ...]
    pos_y: tuple[float, ...]

    @classmethod
    def from_film(cls, film: Film, samples: int = 201) -> "RatioMap":
        W, H = film.width, film.height
        px = np.linspace(0.0, W, samples)
        py = np.linspace(0.0, H, samples)
        rx, _ = film.ratios(px, np.full_like(px, H / 2))
        _, ry = film.ratios(np.full_like(py, W / 2), py)
        if not (np.all(np.diff(rx) > 0) and np.all(np.diff(ry) > 0)):
            raise ConfigError("locator: the film model's ratios do not grow across the pad")
        return cls(W, H, tuple(map(float, rx)), tuple(map(float, px)), tuple(map(float, ry)), tuple(map(float, py)))

    @staticmethod
    def _axis(r, rp: tuple[float, ...], pp: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
        rp_a, pp_a = np.asarray(rp), np.asarray(pp)
        i = np.clip(np.searchsorted(rp_a, r, side="right") - 1, 0, len(rp) - 2)
        slope = (pp_a[i + 1] - pp_a[i]) / (rp_a[i + 1] - rp_a[i])
        return pp_a[i] + (r - rp_a[i]) * slope, slope

    def to_mm(self, rx, ry) -> tuple[np.ndarray, np.ndarray]:
        """Positions (mm) for ratios (arrays)."""
        return self.locate_axes(rx, ry)[:2]

    def locate_axes(self, rx, ry) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, gain_x, gain_y): positions and local mm per unit ratio."""
        x, gx = self._axis(np.asarray(rx, dtype=np.float64), self.r_x, self.pos_x)
        y, gy = self._axis(np.asarray(ry, dtype=np.float64), self.r_y, self.pos_y)
        return x, y, gx, gy

    def locate_axes_one(self, rx: float, ry: float) -> tuple[float, float, float, float]:
        """:meth:`locate_axes` for two floats, without numpy's per-call overhead."""
        x, gx = _axis_one(rx, self.r_x, self.pos_x)
        y, gy = _axis_one(ry, self.r_y, self.pos_y)
        return x, y, gx, gy


def _axis_one(r: float, rp: tuple[float, ...], pp: tuple[float, ...]) -> tuple[float, float]:
    i = min(max(bisect_right(rp, r) - 1, 0), len(rp) - 2)
    slope = (pp[i + 1] - pp[i]) / (rp[i + 1] - rp[i])
    return pp[i] + (r - rp[i]) * slope, slope


@dataclass(frozen=True)
class Located:
    """Vectorised result of :func:`locate` (arrays of the input's leading shape).

    Where ``reason != OK`` the position, force and sigma are 0 (never NaN) and
    must be ignored.
    """

    x: np.ndarray
    y: np.ndarray
    force: np.ndarray
    sigma: np.ndarray
    rx: np.ndarray
    ry: np.ndarray
    off_pad: np.ndarray  # bool: the raw estimate fell outside the pad and was clipped
    reason: np.ndarray  # int codes, see REASONS

    @property
    def ok(self) -> np.ndarray:
        return self.reason == OK


def locate(
    amplitudes,
    noise,
    mapping: RatioMap,
    force_per_volt: float = 1.0,
    min_sum: float = MIN_SUM,
) -> Located:
    """Locate pulses from their four channel amplitudes.

    ``amplitudes``: ``(..., 4)`` volts (channel k = electrode E(k+1)), e.g. one
    spike's ``(4,)`` or many spikes' ``(n, 4)``. ``noise``: per-channel noise
    sigma in volts, broadcast against the leading shape. A pulse may have
    either polarity (contact and release give opposite signs): the ratios are
    invariant to it, and force uses ``|S|``.
    """
    a = np.asarray(amplitudes, dtype=np.float64)
    if a.shape[-1:] != (4,):
        raise ConfigError(f"locator: amplitudes must have 4 channels, got shape {a.shape}")
    lead = a.shape[:-1]
    sigma_ch = np.broadcast_to(np.asarray(noise, dtype=np.float64), lead)

    finite = np.all(np.isfinite(a), axis=-1) & np.isfinite(sigma_ch)
    a0 = np.where(finite[..., None], a, 0.0)
    # explicit sums (no pairwise-summation surprises), and clip magnitudes so
    # that nothing overflows below: 1e6 V is already far beyond any front end
    a0 = np.clip(a0, -1e6, 1e6)
    s = ((a0[..., 0] + a0[..., 1]) + a0[..., 2]) + a0[..., 3]
    sign = np.where(s < 0, -1.0, 1.0)
    too_small = np.abs(s) <= min_sum
    mixed = np.any(a0 * sign[..., None] < 0, axis=-1)

    reason = np.full(lead, OK, dtype=np.int8)
    reason[mixed] = SIGN_MIXED
    reason[too_small] = TOO_SMALL
    reason[~finite] = NON_FINITE
    ok = reason == OK

    s_safe = np.where(ok, s, 1.0)
    rx = np.where(ok, (a0[..., 0] + a0[..., 1]) / s_safe, 0.5)
    ry = np.where(ok, (a0[..., 0] + a0[..., 3]) / s_safe, 0.5)
    x_raw, y_raw, gx, gy = mapping.locate_axes(rx, ry)
    W, H = mapping.width, mapping.height
    off = ok & ((x_raw < 0) | (x_raw > W) | (y_raw < 0) | (y_raw > H))
    x = np.where(ok, np.clip(x_raw, 0.0, W), 0.0)
    y = np.where(ok, np.clip(y_raw, 0.0, H), 0.0)

    sig = np.where(ok, np.clip(np.abs(np.where(finite, sigma_ch, 0.0)), 0.0, 1e6), 0.0)
    # (products written out, so that locate_one's plain floats give the same bits)
    var_rx = (sig * sig) * (2 * ((1 - rx) * (1 - rx)) + 2 * (rx * rx)) / (s_safe * s_safe)
    var_ry = (sig * sig) * (2 * ((1 - ry) * (1 - ry)) + 2 * (ry * ry)) / (s_safe * s_safe)
    sx2 = var_rx * (gx * gx)
    sy2 = var_ry * (gy * gy)
    sigma = np.where(ok, np.sqrt((sx2 + sy2) / 2), 0.0)
    force = np.where(ok, np.abs(s) * float(force_per_volt), 0.0)
    return Located(
        x=x, y=y, force=force, sigma=sigma, rx=rx, ry=ry, off_pad=off, reason=reason
    )


@dataclass(frozen=True)
class LocatedOne:
    """:func:`locate_one`'s result for a single pulse (plain floats)."""

    x: float
    y: float
    force: float
    sigma: float
    rx: float
    ry: float
    off_pad: bool
    reason: int

    @property
    def ok(self) -> bool:
        return self.reason == OK


def locate_one(
    amplitudes,
    noise: float,
    mapping: RatioMap,
    force_per_volt: float = 1.0,
    min_sum: float = MIN_SUM,
) -> LocatedOne:
    """:func:`locate` for one spike in plain Python floats: the same arithmetic in
    the same order (so the same results), without numpy's per-call overhead that
    dominates for four numbers. The Locator stage calls this once per spike."""
    a = [float(v) for v in amplitudes]
    if len(a) != 4:
        raise ConfigError(f"locator: amplitudes must have 4 channels, got {len(a)}")
    noise = float(noise)
    if not (all(math.isfinite(v) for v in a) and math.isfinite(noise)):
        return LocatedOne(0.0, 0.0, 0.0, 0.0, 0.5, 0.5, False, NON_FINITE)
    a = [min(max(v, -1e6), 1e6) for v in a]
    s = ((a[0] + a[1]) + a[2]) + a[3]
    if abs(s) <= min_sum:
        return LocatedOne(0.0, 0.0, 0.0, 0.0, 0.5, 0.5, False, TOO_SMALL)
    sign = -1.0 if s < 0 else 1.0
    if any(v * sign < 0 for v in a):
        return LocatedOne(0.0, 0.0, 0.0, 0.0, 0.5, 0.5, False, SIGN_MIXED)
    rx = (a[0] + a[1]) / s
    ry = (a[0] + a[3]) / s
    x_raw, y_raw, gx, gy = mapping.locate_axes_one(rx, ry)
    W, H = mapping.width, mapping.height
    off = x_raw < 0 or x_raw > W or y_raw < 0 or y_raw > H
    sig = min(max(abs(noise), 0.0), 1e6)
    var_rx = (sig * sig) * (2 * ((1 - rx) * (1 - rx)) + 2 * (rx * rx)) / (s * s)
    var_ry = (sig * sig) * (2 * ((1 - ry) * (1 - ry)) + 2 * (ry * ry)) / (s * s)
    sx2 = var_rx * (gx * gx)
    sy2 = var_ry * (gy * gy)
    return LocatedOne(
        x=min(max(x_raw, 0.0), W),
        y=min(max(y_raw, 0.0), H),
        force=abs(s) * float(force_per_volt),
        sigma=math.sqrt((sx2 + sy2) / 2),
        rx=rx,
        ry=ry,
        off_pad=off,
        reason=OK,
    )
