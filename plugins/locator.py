"""Locator stage: one Spike -> one Touch (position mm, covariance mm^2, force N).

A thin adapter over :class:`bioai2d.locate.methods.TouchLocator` (the methods,
their screening and flags are documented there): ``method`` is one of
``ratio`` (eq. 22-23), ``ratio_approx`` (eq. 24-25), ``ratio3`` (Supp. Fig. 12's
third formula), ``isoline`` (the ratio map inverted through a table of
``table x table`` nodes), ``ml`` (maximum likelihood, the default) and
``bayes`` (the posterior mean around ml's fit, Jeffreys' prior on the pad). The
forward model is the scene's sensor profile's film (``ctx.profile``), or the
film given here by ``width`` ... ``nodes``, corrected by ``calibration`` (a file
written by ``bioai2d calibrate``; relative to the config's folder, else to the
working directory) when one is given.

Each spike's amplitudes are weighed by their own noise (``Spike.channel_noise``,
from the detector's matched filter; else half the sum's noise per channel).
Force: ``force_per_volt`` times |amplitude| if set, else the calibration's
force curve, else the profile's (:mod:`bioai2d.locate.force`).

Spikes that give no position are dropped and counted by reason
(:attr:`Locator.counters`: non_finite, too_small, sign_mixed, saturated); the
flags of emitted touches are counted too (off_pad, near_electrode, poor_fit,
overlap).
"""

from __future__ import annotations

import bisect
import math
from pathlib import Path
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field

from bioai2d.errors import ConfigError, InputError, Problem
from bioai2d.locate.calibration import Calibration, calibration_file
from bioai2d.locate.force import F_MAX, ForceCurve, profile_curve
from bioai2d.locate.methods import FLAGS, OK, REASONS, TouchLocator, flag_names
from bioai2d.locate.model import model_for_film
from bioai2d.messages import Message, Spike, Touch, new_touch
from bioai2d.sensor.film import DEFAULT_R_EX, DEFAULT_SHEET_RESISTANCE, film_for_profile, get_film
from bioai2d.stage import Emitted, StageContext, StageParams, Transform

_CURVES: dict[str, ForceCurve] = {}


def _profile_force(profile) -> ForceCurve:
    key = profile.model_dump_json()
    c = _CURVES.get(key)
    if c is None:
        c = _CURVES[key] = profile_curve(profile)
    return c


class _OneForce:
    """``ForceCurve.one`` for one amplitude, in plain Python floats: the curve's
    numpy calls on a scalar were ~15 us a touch. The same formula (log-log
    linear between the points, proportional below them, the last segment
    extended above, clipped to 0..F_MAX, F_MAX if not finite), equal to the
    curve's own to a few ulps (math.log/exp against numpy's)."""

    def __init__(self, curve: ForceCurve):
        self.a0, self.a1 = float(curve.amplitude[0]), float(curve.amplitude[-1])
        self.f0 = float(curve.force[0])
        self.la = np.log(np.asarray(curve.amplitude, dtype=float)).tolist()
        self.lf = np.log(np.asarray(curve.force, dtype=float)).tolist()
        # np.interp's slopes, (fp[j+1] - fp[j]) / (xp[j+1] - xp[j])
        self.slopes = [(f1 - f0) / (a1 - a0) for a0, a1, f0, f1 in zip(self.la, self.la[1:], self.lf, self.lf[1:])]

    def __call__(self, amplitude: float) -> float:
        a = abs(float(amplitude))
        if not math.isfinite(a):
            return F_MAX
        if a < self.a0:
            f = self.f0 * a / self.a0
        else:
            la, xp = math.log(a), self.la
            if a > self.a1:
                e = self.lf[-1] + self.slopes[-1] * (la - xp[-1])
                f = math.exp(e) if e < 700.0 else math.inf  # (math.exp raises where numpy gives inf)
            else:
                j = bisect.bisect_right(xp, la) - 1
                if j < 0:
                    lf = self.lf[0]
                elif j >= len(xp) - 1:
                    lf = self.lf[-1]
                else:
                    lf = self.slopes[j] * (la - xp[j]) + self.lf[j]
                f = math.exp(lf)
        if not math.isfinite(f):
            return F_MAX
        return min(max(f, 0.0), F_MAX)


class Locator(Transform):
    description: ClassVar[str] = "touch position, covariance and force from a spike's four amplitudes"
    inputs: ClassVar[dict[str, type[Message]]] = {"spike": Spike}
    outputs: ClassVar[dict[str, type[Message]]] = {"touch": Touch}

    class Params(StageParams):
        method: Literal["ratio", "ratio_approx", "ratio3", "isoline", "ml", "bayes"] = Field(
            "ml", description="ratio | ratio_approx | ratio3 (per-axis maps) | isoline (table) | ml (max. likelihood)"
                              " | bayes (posterior mean around ml, Jeffreys prior on the pad)")
        table: int = Field(128, ge=8, le=1024, description="isoline table nodes per ratio axis (isoline, ml's start)")
        calibration: str | None = Field(None, description="calibration file from `bioai2d calibrate`")
        width: float = Field(
            100.0, gt=0, le=10000, allow_inf_nan=False, description="pad width, E3 -> E2 (mm)"
        )
        height: float = Field(
            100.0, gt=0, le=10000, allow_inf_nan=False, description="pad height, E3 -> E4 (mm)"
        )
        sheet_resistance: float = Field(
            DEFAULT_SHEET_RESISTANCE,
            gt=0,
            allow_inf_nan=False,
            description="film sheet resistance (ohm per square)",
        )
        r_ex: float = Field(
            DEFAULT_R_EX, gt=0, allow_inf_nan=False, description="ADC input resistance per electrode (ohm)"
        )
        nodes: int = Field(101, ge=3, le=1001, description="film model grid nodes per axis")
        force_per_volt: float | None = Field(
            None, ge=0, allow_inf_nan=False,
            description="N per V of |amplitude| (linear); default: the calibration's or the profile's force curve",
        )
        saturation: float | Literal["auto", "off"] = Field(
            "auto", description="|amplitude| (V) at which a channel is railed; auto: 90% of the ADC's half range")
        min_snr: float = Field(3.0, ge=0, allow_inf_nan=False,
                               description="a pulse's sum must exceed this many of its own noise sigma")
        chi2_max: float = Field(25.0, gt=0, allow_inf_nan=False,
                                description="ml: chi^2 above this flags poor_fit (1 degree of freedom)")
        off_k: float = Field(
            3.0, gt=0, allow_inf_nan=False,
            description="isoline/ml: off_pad when the ratios are this many sigma outside the pad's image")
        misfit_max: float = Field(3.0, gt=0, allow_inf_nan=False,
                                  description="flag `overlap` when the spike's matched-filter misfit exceeds this")

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        # The film model is factorised once per parameter set and shared (cached).
        # Calibrated for the scene's sensor profile (its size, electrodes, film and
        # its non-uniformity, R_ex) unless the film is given here explicitly.
        explicit = p.model_fields_set & {"width", "height", "sheet_resistance", "r_ex", "nodes"}
        if explicit:
            film = get_film(p.width, p.height, (p.nodes, p.nodes), p.sheet_resistance, p.r_ex)
        else:
            film = film_for_profile(ctx.profile)
        model = model_for_film(film)
        self.calibration: Calibration | None = None
        if p.calibration is not None:
            path = self._calibration_path(p.calibration)
            cal = Calibration.load(path)
            if not explicit:
                cal.check_profile(ctx.profile, str(path))
            if p.method == "ratio_approx":
                raise ConfigError(Problem(str(path), 0, f"{ctx.node}: ratio_approx is the seed's R_ex-free "
                                                        "approximation of the profile's film; it takes no calibration"))
            model = cal.model(model)
            self.calibration = cal
        sat: float | None
        if p.saturation == "off":
            sat = None
        elif p.saturation == "auto":
            lo, hi = ctx.profile.adc.range
            sat = 0.9 * min(abs(lo), abs(hi))
        else:
            sat = float(p.saturation)
        self.kernel = TouchLocator(model, p.method, table=p.table, film=film, saturation=sat,
                                   min_snr=p.min_snr, chi2_max=p.chi2_max, off_k=p.off_k, misfit_max=p.misfit_max)
        if p.force_per_volt is None:
            self.force_curve = (self.calibration.force if self.calibration and self.calibration.force
                                else _profile_force(ctx.profile))
        else:
            self.force_curve = None
        self._force = _OneForce(self.force_curve) if self.force_curve is not None else None
        self._method = p.method
        self.counters: dict[str, int] = {r: 0 for r in REASONS}
        for _, name in FLAGS:
            self.counters.setdefault(name, 0)

    def _calibration_path(self, value: str) -> Path:
        return calibration_file(self.ctx, value)

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, Spike):
            raise InputError(f"{self.ctx.node}: expected a Spike on {port!r}, got {type(msg).__name__}")
        # each amplitude's own noise; an older detector gives only the sum's
        # (independent, equal channel noise: half of it per channel)
        sigma = msg.channel_noise
        if len(sigma) != 4:
            sigma = msg.noise / 2.0
        peak = msg.peak
        misfit = msg.misfit
        est = self.kernel.locate_one(msg.amplitudes, sigma, peak if len(peak) == 4 else None,
                                     misfit if math.isfinite(misfit) else 0.0, msg.railed)
        counters = self.counters
        counters[REASONS[est.reason]] += 1
        if est.reason != OK:
            return []
        flags = flag_names(est.flags)
        for f in flags:
            counters[f] += 1
        amplitude = est.amplitude
        a = abs(amplitude)
        if self._force is None:
            force = a * float(self.params.force_per_volt)
        else:
            force = self._force(a)
        snr = msg.pulse_snr if msg.pulse_snr > 0 else msg.snr
        vxx, vxy, vyy = est.cov
        # (new_touch: Touch(...) with every field, without the frozen __init__'s cost)
        touch = new_touch(
            index=msg.index,
            rate=msg.rate,
            x=est.x,
            y=est.y,
            force=force if math.isfinite(force) else 0.0,
            sigma=math.sqrt(max(vxx + vyy, 0.0) / 2),  # (Estimate.sigma)
            snr=float(snr) if math.isfinite(snr) else 0.0,
            flags=flags,
            sigma_x=math.sqrt(max(vxx, 0.0)),
            sigma_y=math.sqrt(max(vyy, 0.0)),
            cov_xy=vxy,
            amplitude=amplitude,
            method=self._method,
            amplitudes=tuple(msg.amplitudes),
            channel_noise=tuple(sigma) if isinstance(sigma, tuple) else (float(sigma),) * 4,
        )
        return [("touch", touch)]

    def metrics(self) -> dict[str, float]:
        return {k: float(v) for k, v in self.counters.items()}

    def state(self) -> Any:
        # stateless apart from its counters; hand those over so totals continue
        return dict(self.counters)

    def restore(self, state: Any) -> None:
        if isinstance(state, dict):
            for k, v in state.items():
                if k in self.counters:
                    self.counters[k] = int(v)
