"""Bandpass stage: the seed's 50-600 Hz Butterworth over the raw samples.

A thin adapter over :class:`bioai2d.dsp.bandpass.BandpassFilter`. The filter
is designed at the first block, when the sample rate is known (the rate
travels with the messages); a high edge at or above Nyquist is reported then,
as a :class:`~bioai2d.errors.ConfigError` naming ``high``. A serial gap
(``gap_before``) is bridged: the filter runs on as if the samples were
adjacent (the jump in the signal, if any, rings like any step would).

The stage also sees the raw samples, so it is where clipping is caught: raw
samples at the ADC's rail (``rail: auto``, the scene profile's ``adc.range``
less 1.5 LSB) are counted (``clipped``) and marked on the filtered block
(``SampleBlock.railed``), so the spike detector can say which channels of a
pulse were clipped and the locator treat them as saturated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pydantic import Field, ValidationInfo, field_validator

from bioai2d.dsp.bandpass import BandpassFilter, BandpassState, railed
from bioai2d.errors import InputError
from bioai2d.messages import Message, SampleBlock
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


@dataclass(frozen=True)
class BandpassHandover:
    """What a Bandpass hands its successor: the design it ran and a private copy of its state."""

    rate: float
    low: float
    high: float
    order: int
    state: BandpassState
    notch: tuple[float, ...] = ()
    notch_q: float = 30.0
    clipped: int = 0


class Bandpass(Transform):
    description: ClassVar[str] = "Butterworth bandpass (second-order sections), state carried across blocks"
    inputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}
    outputs: ClassVar[dict[str, type[Message]]] = {"filtered": SampleBlock}

    class Params(StageParams):
        low: float = Field(50.0, gt=0, allow_inf_nan=False, description="lower -3 dB edge (Hz)")
        high: float = Field(
            600.0,
            gt=0,
            allow_inf_nan=False,
            validate_default=True,  # so that the check against `low` runs for the default too
            description="upper -3 dB edge (Hz); must be below rate/2",
        )
        order: int = Field(
            4,
            ge=1,
            le=16,
            description="prototype order (scipy's meaning): 2*order poles, order second-order sections",
        )
        notch_hz: tuple[float, ...] = Field(
            (), max_length=8,
            description="frequencies (Hz) to notch out: mains hum, e.g. [50, 150] or [60, 180] (default none)",
        )
        notch_q: float = Field(30.0, gt=0, le=1000, allow_inf_nan=False, description="the notches' quality factor")
        rail: Literal["auto", "off"] | tuple[float, float] = Field(
            "auto", description="raw values at or beyond these [low, high] (V) are clipped: counted and "
            "marked; auto: the scene profile's adc.range less 1.5 LSB; off: never")

        @field_validator("high")
        @classmethod
        def _above_low(cls, v: float, info: ValidationInfo) -> float:
            low = info.data.get("low")
            if low is not None and not v > low:
                raise ValueError(f"high ({v:g} Hz) must be above low ({low:g} Hz)")
            return v

        @field_validator("rail")
        @classmethod
        def _rail(cls, v):
            if isinstance(v, tuple) and not (math.isfinite(v[0]) and math.isfinite(v[1]) and v[0] < v[1]):
                raise ValueError(f"must be [low, high] (V) with low < high, got {list(v)}")
            return v

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self._filter: BandpassFilter | None = None
        rail = self.params.rail
        if rail == "off":
            self._rail: tuple[float, float, float] | None = None
        elif rail == "auto":
            lo, hi = ctx.profile.adc.range
            self._rail = (float(lo), float(hi), 1.5 * float(ctx.profile.lsb))
        else:
            self._rail = (float(rail[0]), float(rail[1]), 0.0)
        self.clipped = 0  # raw samples (per channel) at the rail

    def _new_filter(self, rate: float) -> BandpassFilter:
        p = self.params
        return BandpassFilter(rate, p.low, p.high, p.order, tuple(p.notch_hz), p.notch_q)

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, SampleBlock):
            raise InputError(
                f"{self.ctx.node}: expected a SampleBlock on {port!r}, got {type(msg).__name__}"
            )
        if self._filter is None:
            self._filter = self._new_filter(msg.rate)
        elif msg.rate != self._filter.rate:
            raise InputError(
                f"{self.ctx.node}: sample rate changed from {self._filter.rate:g} to {msg.rate:g} Hz mid-stream"
            )
        mask = None if self._rail is None else railed(msg.data, *self._rail)
        if mask is not None:
            self.clipped += int(mask.sum())
        y = self._filter.process(msg.data)
        out = SampleBlock(index=msg.index, rate=msg.rate, data=y, gap_before=msg.gap_before, railed=mask)
        return [("filtered", out)]

    def metrics(self) -> dict[str, float]:
        # Input values replaced because they were NaN, Inf or absurd (see
        # bioai2d.dsp.bandpass), and raw samples at the ADC's rail.
        f = self._filter
        return {"repaired": f.state.repaired if f is not None and f.state is not None else 0,
                "clipped": self.clipped}

    # ------------------------------------------------------------ hot-swap
    def state(self) -> Any:
        f = self._filter
        if f is None or f.state is None:
            return None
        return BandpassHandover(f.rate, f.low, f.high, f.order, f.state.copy(), f.notch, f.notch_q, self.clipped)

    def restore(self, state: Any) -> None:
        """Continue a predecessor's stream.

        Same params: bit-identical continuation. Different ``low``/``high``/
        ``order``: the new filter starts in steady state at the last input
        value of each channel, so a parameter change neither rings nor drops
        a sample.
        """
        if not isinstance(state, BandpassHandover):
            return
        f = self._new_filter(state.rate)
        p = self.params
        same = ((float(p.low), float(p.high), int(p.order), tuple(float(v) for v in p.notch_hz), float(p.notch_q))
                == (state.low, state.high, state.order, tuple(state.notch), state.notch_q))
        f.adopt(state.state, same_design=same)
        self._filter = f
        self.clipped = state.clipped
