"""A population of pads: sensor profiles and front ends drawn from ranges.

A real pad is never the simulator's default one: its gain (volts per newton),
its pulses' width and shape, its noise and mains hum, its film and hairs all
differ. A model trained on one simulated pad learns that pad, so the
classifier is trained and judged on pads drawn from :class:`PadRanges`
(issue 17): pad k of population p is a pure function of (p, k), so a
training population and a held-out one never share a pad, and growing a
population keeps the pads it had.

What each range moves, in the physics of :mod:`bioai2d.sensor.tribo` and
:mod:`bioai2d.sensor.hairs`:

* ``gain``: the pad's volts per newton against the default pad's, at 5 N on
  the force curve its physics implies (:func:`bioai2d.locate.force.profile_curve`):
  set through the tribo-charge density (``tribo.sigma``, which every pulse's
  charge is proportional to) after the other draws, so that R_ex and the
  pulse width change the shape without widening the gain's range;
* ``width``: the release snap and the contact time (``hairs.snap``,
  ``hairs.contact_time``): the current pulse's width;
* ``eps_r``, ``d1`` (the contact capacitance's permittivity and thickness)
  and ``r_ex`` (the electrodes' input resistance): the pulse's shape and
  its RC tail, Supp. Note 1;
* ``noise``: the ADC's white noise; ``hum``: mains pick-up at 50 or 60 Hz
  (drawn) with odd harmonics, relative to that noise;
* ``rim`` and ``marangoni``: the film's coffee-ring rim and its uneven
  deposit (:class:`~bioai2d.sensor.profile.Nonuniformity`);
* ``pitch`` and ``recovery``: the hair lattice and the hairs' time constant.

Multiplicative ranges are drawn log-uniformly (a factor of 0.2 is as far from
1 as a factor of 5). The sample rate stays the profile's: a model is tied to
its sample rate (bioai2d.classify.model).
"""

from __future__ import annotations

import math

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from .artefacts import Artefacts, HumSpec, NoiseSpec
from .profile import SensorProfile, default_profile


def _span(lo: float, hi: float, desc: str):
    return Field((lo, hi), description=desc)


class PadRanges(BaseModel):
    """Each a [low, high] factor on the default pad's value (log-uniform), unless said otherwise."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    gain: tuple[float, float] = _span(0.2, 5.0, "tribo-charge density (volts per newton)")
    width: tuple[float, float] = _span(0.5, 2.0, "current pulse width (snap and contact time)")
    eps_r: tuple[float, float] = _span(0.7, 1.5, "contact permittivity")
    d1: tuple[float, float] = _span(0.5, 2.0, "contact capacitance thickness")
    r_ex: tuple[float, float] = _span(0.3, 3.0, "electrode input resistance R_ex")
    noise: tuple[float, float] = _span(0.3, 3.0, "ADC white noise")
    hum: tuple[float, float] = _span(0.3, 30.0, "mains hum fundamental, in units of the pad's noise rms")
    rim: tuple[float, float] = Field((1.0, 3.0), description="film rim thickness (relative, linear)")
    marangoni: tuple[float, float] = Field((0.0, 0.3), description="film log-thickness std (linear)")
    pitch: tuple[float, float] = _span(0.7, 1.3, "hair pitch")
    recovery: tuple[float, float] = _span(0.5, 2.0, "hair recovery time")

    @model_validator(mode="after")
    def _ordered(self) -> "PadRanges":
        for name in type(self).model_fields:
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo <= hi):
                raise ValueError(f"{name}: need 0 <= low <= high, got [{lo}, {hi}]")
            if name not in ("rim", "marangoni") and lo <= 0:
                raise ValueError(f"{name}: a factor range must be positive, got [{lo}, {hi}]")
        return self


#: Bumped whenever a drawn pad changes (the classifier's cached windows are keyed by it).
PADS_VERSION = 1

#: Film resistor-network nodes per axis for drawn pads: every pad is its own
#: film to factorise, and 51 nodes are within 0.1 mm of 101 for the ratios.
PAD_NODES = 51


def draw_pad(population: int, k: int, ranges: PadRanges = PadRanges(),
             base: SensorProfile | None = None) -> tuple[SensorProfile, Artefacts]:
    """Pad ``k`` of ``population``: its profile and its front end's artefacts."""
    rng = np.random.default_rng([int(population), int(k), 0x9AD])
    b = base or default_profile()

    def log_u(name: str) -> float:
        lo, hi = getattr(ranges, name)
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi)))) if hi > lo else float(lo)

    def lin_u(name: str) -> float:
        lo, hi = getattr(ranges, name)
        return float(rng.uniform(lo, hi))

    gain, width, eps, d1, rex = log_u("gain"), log_u("width"), log_u("eps_r"), log_u("d1"), log_u("r_ex")
    noise, hum, pitch, rec = log_u("noise"), log_u("hum"), log_u("pitch"), log_u("recovery")
    rim, mar = lin_u("rim"), lin_u("marangoni")
    mains = int(rng.choice([50, 60]))
    seed = int(rng.integers(0, 2**31 - 1))
    data = b.model_dump(mode="python")
    data["name"] = f"pad-{population}-{k}"
    data["description"] = "drawn by bioai2d.sensor.pads.draw_pad"
    data["mains"] = mains
    data["tribo"] = dict(data["tribo"], eps_r=b.tribo.eps_r * eps, d1=b.tribo.d1 * d1)
    data["adc"] = dict(data["adc"], noise=b.adc.noise * noise, r_ex=b.adc.r_ex * rex)
    data["hairs"] = dict(data["hairs"], snap=b.hairs.snap * width, contact_time=b.hairs.contact_time * width,
                         pitch=b.hairs.pitch * pitch, recovery=b.hairs.recovery * rec, seed=seed % 100000)
    data["film"] = dict(data["film"], nodes=PAD_NODES,
                        nonuniformity={"model": "edge", "edge_thickness": rim, "marangoni": mar, "seed": seed % 9973})
    profile = SensorProfile.model_validate(data)
    # the gain as volts per newton: R_ex and the width moved it too
    r = _volts_at(profile, GAIN_AT) / _volts_at(b, GAIN_AT)
    data["tribo"]["sigma"] = b.tribo.sigma * gain / r
    profile = SensorProfile.model_validate(data)
    art = Artefacts(noise=NoiseSpec(rms=profile.adc.noise),
                    hum=HumSpec(amplitude=profile.adc.noise * hum, frequency=mains))
    return profile, art


#: The force (N) at which a pad's gain (volts per newton) is compared.
GAIN_AT = 5.0


def _volts_at(profile: SensorProfile, force: float) -> float:
    from ..locate.force import profile_curve

    return float(profile_curve(profile).amplitude_of(np.array([force]))[0])


def describe(profile: SensorProfile, base: SensorProfile | None = None) -> dict[str, float]:
    """A drawn pad's factors against the default (for logs and reports)."""
    b = base or default_profile()
    return {"gain": _volts_at(profile, GAIN_AT) / _volts_at(b, GAIN_AT), "width": profile.hairs.snap / b.hairs.snap,
            "r_ex": profile.adc.r_ex / b.adc.r_ex, "noise": profile.adc.noise / b.adc.noise,
            "pitch": profile.hairs.pitch / b.hairs.pitch, "recovery": profile.hairs.recovery / b.hairs.recovery,
            "mains": float(profile.mains)}


def parse_pad(text: str) -> tuple[int, int]:
    """``P:K`` (pad K of population P) as a pair; a UserError naming the value otherwise."""
    from ..errors import UserError

    try:
        p, k = (int(v) for v in str(text).split(":"))
    except ValueError:
        raise UserError(f"--pad: expected POPULATION:K (e.g. 3:1), got {text!r}") from None
    if p < 0 or k < 1:
        raise UserError(f"--pad: need a population >= 0 and a pad number >= 1, got {text!r}")
    return p, k

