"""Locator stage: one Spike -> one Touch (position mm, force N, sigma mm).

``method = "ratio"``: the seed's voltage ratios (eq. 22-23), each mapped onto
its axis through the film model's ratio along the centre line (see
:mod:`bioai2d.dsp.ratio` for what that gets wrong: it distorts towards the
corners). A later issue adds the isoline and learned methods.

Spikes whose amplitudes give no position (zero / non-finite / sign-mixed sum)
produce no touch and are counted by reason (:attr:`Locator.counters`); a
position that maps off the pad is clipped onto it and flagged ``off_pad``.
"""

from __future__ import annotations

import math
from typing import Any, ClassVar, Literal

from pydantic import Field

from bioai2d.dsp.ratio import OK, REASONS, RatioMap, locate_one
from bioai2d.errors import InputError
from bioai2d.messages import Message, Spike, Touch
from bioai2d.sensor.film import DEFAULT_R_EX, DEFAULT_SHEET_RESISTANCE, film_for_profile, get_film
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


class Locator(Transform):
    description: ClassVar[str] = "touch position, force and uncertainty from a spike's four amplitudes"
    inputs: ClassVar[dict[str, type[Message]]] = {"spike": Spike}
    outputs: ClassVar[dict[str, type[Message]]] = {"touch": Touch}

    class Params(StageParams):
        method: Literal["ratio"] = Field("ratio", description="ratio: eq. 22-23, each ratio mapped through the film model's centre-line curve")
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
        force_per_volt: float = Field(
            2.0,
            ge=0,
            allow_inf_nan=False,
            description="N per V of the amplitude sum: a placeholder until force calibration exists",
        )

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        # The film model is factorised once per parameter set and shared (cached).
        # Calibrated for the scene's sensor profile (its size, electrodes, film and
        # its non-uniformity, R_ex) unless the film is given here explicitly.
        if p.model_fields_set & {"width", "height", "sheet_resistance", "r_ex", "nodes"}:
            film = get_film(p.width, p.height, (p.nodes, p.nodes), p.sheet_resistance, p.r_ex)
        else:
            film = film_for_profile(ctx.profile)
        self._map = RatioMap.from_film(film)
        self.counters: dict[str, int] = {r: 0 for r in REASONS}
        self.counters["off_pad"] = 0

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, Spike):
            raise InputError(f"{self.ctx.node}: expected a Spike on {port!r}, got {type(msg).__name__}")
        # Spike carries the noise sigma of the *sum*; for independent,
        # equal channel noise each channel's sigma is half of it.
        loc = locate_one(msg.amplitudes, msg.noise / 2.0, self._map, self.params.force_per_volt)
        reason = loc.reason
        self.counters[REASONS[reason]] += 1
        if reason != OK:
            return []
        flags: tuple[str, ...] = ()
        if loc.off_pad:
            flags = ("off_pad",)
            self.counters["off_pad"] += 1
        touch = Touch(
            index=msg.index,
            rate=msg.rate,
            x=loc.x,
            y=loc.y,
            force=loc.force,
            sigma=loc.sigma,
            snr=float(msg.snr) if math.isfinite(msg.snr) else 0.0,
            flags=flags,
        )
        return [("touch", touch)]

    def state(self) -> Any:
        # stateless apart from its counters; hand those over so totals continue
        return dict(self.counters)

    def restore(self, state: Any) -> None:
        if isinstance(state, dict):
            for k, v in state.items():
                if k in self.counters:
                    self.counters[k] = int(v)
