"""Force from the pulse amplitude: a monotone calibration curve, 0-50 N.

The film only splits a pulse, so the *sum* of the four electrode voltages is
the pulse's current times R_ex wherever the touch is (Supp. Fig. 7: the force
reading is position independent; in the model the fractions sum to 1). What
the sum depends on is the charge a hair moves, which grows with the contact
area the finger presses it into, i.e. with force.

The profile's curve (:func:`profile_curve`) follows the simulator's physics as
documented in the profile (bioai2d.sensor.profile.HairProfile and
bioai2d.sensor.tribo): contact area ``S1 = S (1 - exp(-(F / F0)^beta))`` with
``F0 = stiffness * height``; the release moves ``Q(S1)``
(:meth:`~bioai2d.sensor.tribo.Tribo.release_charge`, eq. 11-16); the pulse is a
Gaussian lobe of sigma ``hairs.snap`` whose bandpassed peak (the profile's
band, the filter stage's design) through R_ex gives volts per coulomb. The
curve saturates as a hair flattens (at 50 N the area is 89 % of full), so the
force resolution is coarse at the top of the range, and a pulse's amplitude
also varies with how far the hair was bent (a sliding finger), how ready it
was (recovery) and its own charge: expect a factor of ~2 per pulse (bench/tests
measure it). A calibration with known forces (``bioai2d calibrate`` with a
``force`` column) fits two factors to the curve: an amplitude scale (the
front end's gain, the pulse shape) and a force scale (the hairs' stiffness).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

#: The seed's force range (Supp. Table 1).
F_MAX = 50.0
F_MIN = 0.01


@dataclass(frozen=True)
class ForceCurve:
    """Amplitude (V, the sum of the four channels, |.|) -> force (N), monotone,
    log-log interpolated between its points, 0 at 0, clipped at ``F_MAX``."""

    amplitude: tuple[float, ...]
    force: tuple[float, ...]

    def __post_init__(self) -> None:
        a = np.asarray(self.amplitude, dtype=float)
        f = np.asarray(self.force, dtype=float)
        if a.size < 2 or a.shape != f.shape or not (np.all(np.isfinite(a)) and np.all(np.isfinite(f))):
            raise ConfigError("force curve: need two or more finite (amplitude, force) points")
        if not (np.all(np.diff(a) > 0) and np.all(np.diff(f) > 0) and a[0] > 0 and f[0] > 0):
            raise ConfigError("force curve: amplitudes and forces must be positive and increasing")
        object.__setattr__(self, "_la", np.log(a))
        object.__setattr__(self, "_lf", np.log(f))

    def __call__(self, amplitude) -> np.ndarray:
        a = np.abs(np.asarray(amplitude, dtype=float))
        la = np.log(np.maximum(a, 1e-300))
        lf = np.interp(la, self._la, self._lf)
        # below the curve: proportional to the amplitude, down to 0 N at 0 V
        f = np.where(a < self.amplitude[0], self.force[0] * a / self.amplitude[0], np.exp(lf))
        # above it the hairs are flat: extrapolate the last segment, then clip to the range
        hi = a > self.amplitude[-1]
        if np.any(hi):
            slope = (self._lf[-1] - self._lf[-2]) / (self._la[-1] - self._la[-2])
            f = np.where(hi, np.exp(self._lf[-1] + slope * (la - self._la[-1])), f)
        return np.clip(np.where(np.isfinite(f), f, F_MAX), 0.0, F_MAX)

    def one(self, amplitude: float) -> float:
        return float(self(amplitude))

    def amplitude_of(self, force) -> np.ndarray:
        lf = np.log(np.maximum(np.asarray(force, dtype=float), 1e-300))
        return np.exp(np.interp(lf, self._lf, self._la))

    def scaled(self, amp_scale: float, force_scale: float) -> "ForceCurve":
        """``A(F) = amp_scale * A_self(force_scale * F)`` (see :func:`fit_curve`)."""
        return ForceCurve(tuple((np.asarray(self.amplitude) * amp_scale).tolist()),
                          tuple((np.asarray(self.force) / force_scale).tolist()))

    def to_dict(self) -> dict:
        return {"amplitude": list(self.amplitude), "force": list(self.force)}

    @classmethod
    def from_dict(cls, d) -> "ForceCurve":
        try:
            return cls(tuple(float(v) for v in d["amplitude"]), tuple(float(v) for v in d["force"]))
        except (KeyError, TypeError, ValueError):
            raise ConfigError("force curve: expected {amplitude: [...], force: [...]}") from None


def pulse_gain(profile) -> float:
    """Peak bandpassed electrode-sum voltage per coulomb of a release (V/C)."""
    from ..dsp.bandpass import BandpassFilter

    rate = float(profile.adc.rate)
    snap = float(profile.hairs.snap)
    t = np.arange(-0.05, 0.1, 1.0 / rate)
    lobe = np.exp(-0.5 * (t / snap) ** 2) / (math.sqrt(2 * math.pi) * snap)  # unit charge
    lo, hi = profile.band
    y = BandpassFilter(rate, lo, hi, 4).process(lobe[:, None])[:, 0]
    return float(np.max(np.abs(y))) * float(profile.adc.r_ex)


def profile_curve(profile, points: int = 64) -> ForceCurve:
    """The force curve the profile's physics implies (see the module docstring)."""
    from ..sensor.tribo import Tribo

    h = profile.hairs
    f0 = h.stiffness * h.height * 1e-3  # N (stiffness N/m, height mm)
    F = np.geomspace(F_MIN, F_MAX, points)
    area = profile.tribo.area * (1.0 - np.exp(-((F / f0) ** h.area_exponent)))
    q = np.asarray(Tribo.from_profile(profile).release_charge(area), dtype=float)
    A = np.abs(q) * pulse_gain(profile)
    keep = np.concatenate([[True], np.diff(A) > 0])
    return ForceCurve(tuple(A[keep].tolist()), tuple(F[keep].tolist()))


def fit_curve(base: ForceCurve, amplitude, force) -> tuple[ForceCurve, dict]:
    """Fit ``A = c * A_base(k F)`` to measured (amplitude, force) pairs by robust
    least squares on log A (pulses scatter by tens of %); returns the curve and
    the fit's figures."""
    from scipy.optimize import least_squares

    a = np.abs(np.asarray(amplitude, dtype=float))
    f = np.asarray(force, dtype=float)
    ok = np.isfinite(a) & np.isfinite(f) & (a > 0) & (f > 0)
    a, f = a[ok], np.clip(f[ok], F_MIN, F_MAX)
    if a.size < 3:
        raise ConfigError(f"force calibration: need at least 3 pulses with a known force, got {a.size}")
    la = np.log(a)

    def resid(p):
        c, k = np.exp(p)
        return np.log(c * base.amplitude_of(np.clip(k * f, F_MIN, F_MAX))) - la

    sol = least_squares(resid, np.zeros(2), loss="soft_l1", f_scale=0.3)
    c, k = (float(v) for v in np.exp(sol.x))
    curve = base.scaled(c, k)
    pred = curve(a)
    info = {"pulses": int(a.size), "amp_scale": c, "force_scale": k,
            "median_abs_log_error": float(np.median(np.abs(np.log(np.maximum(pred, 1e-9) / f)))),
            "base_median_abs_log_error": float(np.median(np.abs(np.log(np.maximum(base(a), 1e-9) / f))))}
    return curve, info
