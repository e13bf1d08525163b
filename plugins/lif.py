"""``lif``: the leaky integrate-and-fire encoding of Supp. Note 2, as an optional stage.

Turns the electrodes' voltages into neuromorphic spikes (address events):
the current ``I = V / R_ex`` (R_ex from the sensor profile) drives one LIF
neuron per input (:mod:`bioai2d.sensor.lif` for the model):

* ``input: sum`` - one neuron for the pad's whole current (the four
  electrode currents add up to the hairs' current); ``channels`` - one per
  electrode (channel k = Ek);
* ``polarity``: ``abs`` (contact and release both excite: the seed's "the
  capacitor will be charged and released, and a spike is generated"),
  ``positive``/``negative`` (one lobe only), ``signed`` (the opposite lobe
  hyperpolarises), or ``on_off`` (two neurons per input, ON for positive and
  OFF for negative current, as event cameras do).

Wire it after the bandpass (the raw samples carry a DC offset that would
keep the neuron charged). Emits one :class:`NeuronSpike` per spike, at its
sample index; a serial gap lets the membranes leak. Block-split invariant,
and its state is handed over on hot-swap.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
from pydantic import Field, model_validator

from bioai2d.errors import InputError
from bioai2d.messages import Message, SampleBlock
from bioai2d.sensor.lif import LifConfig, LifState, lif_gap, lif_step
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


@dataclass(frozen=True, slots=True)
class NeuronSpike(Message):
    """One LIF spike at sample ``index``: ``neuron`` its number; ``channel`` the electrode
    it listens to (-1: the sum); ``polarity`` +1 ON / -1 OFF neuron, 0 otherwise."""

    topic: ClassVar[str] = "neuron"
    neuron: int = 0
    channel: int = -1
    polarity: int = 0

    def payload(self) -> dict[str, Any]:
        return {"neuron": self.neuron, "channel": self.channel, "polarity": self.polarity}


@dataclass(frozen=True)
class LifHandover:
    config: LifConfig
    state: LifState
    next_index: int | None


class Lif(Transform):
    description: ClassVar[str] = "leaky integrate-and-fire neurons driven by the pad's current (Supp. Note 2)"
    inputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}
    outputs: ClassVar[dict[str, type[Message]]] = {"neuron": NeuronSpike}

    class Params(StageParams):
        input: Literal["sum", "channels"] = Field("sum", description="one neuron for the total current, or one per electrode")
        polarity: Literal["abs", "positive", "negative", "signed", "on_off"] = Field(
            "abs", description="which current drives the neuron(s)")
        tau_m: float = Field(5.0e-3, gt=0, le=10, allow_inf_nan=False, description="membrane time constant (s)")
        c_m: float = Field(1.0e-12, gt=0, allow_inf_nan=False, description="membrane capacitance (F)")
        threshold: float = Field(0.5, gt=0, allow_inf_nan=False,
                                 description="spike threshold (V): C_m * threshold of charge fires")
        u_reset: float = Field(0.0, allow_inf_nan=False, description="potential after a spike (V)")
        refractory: float = Field(1.0e-3, ge=0, le=10, allow_inf_nan=False, description="refractory time (s)")
        r_ex: float | None = Field(None, gt=0, allow_inf_nan=False,
                                   description="ohm from volts to current (default: the profile's R_ex)")

        @model_validator(mode="after")
        def _reset_below_threshold(self) -> "Lif.Params":
            if not self.u_reset < self.threshold:
                raise ValueError(f"u_reset ({self.u_reset}) must be below threshold ({self.threshold})")
            return self

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        self._r_ex = p.r_ex if p.r_ex is not None else float(ctx.profile.adc.r_ex)
        self._cfg: LifConfig | None = None
        self._state: LifState | None = None
        self._next: int | None = None  # index of the next sample expected
        inputs = 1 if p.input == "sum" else 4
        self._map = self._neurons(inputs, p.polarity)

    @staticmethod
    def _neurons(inputs: int, polarity: str) -> list[tuple[int, int]]:
        """(channel, polarity) of each neuron."""
        chans = [-1] if inputs == 1 else list(range(4))
        if polarity == "on_off":
            return [(c, s) for c in chans for s in (1, -1)]
        return [(c, 0) for c in chans]

    def _drive(self, data: np.ndarray) -> np.ndarray:
        p = self.params
        cur = data / self._r_ex
        if p.input == "sum":
            cur = cur.sum(axis=1, keepdims=True)
        if p.polarity == "abs":
            return np.abs(cur)
        if p.polarity == "positive":
            return np.maximum(cur, 0.0)
        if p.polarity == "negative":
            return np.maximum(-cur, 0.0)
        if p.polarity == "signed":
            return cur
        return np.column_stack([x for c in range(cur.shape[1]) for x in (np.maximum(cur[:, c], 0.0),
                                                                           np.maximum(-cur[:, c], 0.0))])

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, SampleBlock):
            raise InputError(f"{self.ctx.node}: expected a SampleBlock on {port!r}, got {type(msg).__name__}")
        if msg.data.ndim != 2 or msg.data.shape[1] != 4:
            raise InputError(f"{self.ctx.node}: expected 4 channels, got data of shape {msg.data.shape}")
        p = self.params
        if self._cfg is None:
            self._cfg = LifConfig(rate=float(msg.rate), tau_m=p.tau_m, c_m=p.c_m, threshold=p.threshold,
                                  u_reset=p.u_reset, refractory=int(round(p.refractory * msg.rate)))
            self._state = LifState.rest(len(self._map), self._cfg)
        elif msg.rate != self._cfg.rate:
            raise InputError(f"{self.ctx.node}: sample rate changed from {self._cfg.rate:g} to {msg.rate:g} Hz")
        assert self._state is not None
        if self._next is not None and msg.index > self._next:
            lif_gap(self._cfg, self._state, msg.index - self._next)
        data = np.where(np.isfinite(msg.data), msg.data, 0.0)  # a NaN must not poison the membrane
        spikes = lif_step(self._cfg, self._state, self._drive(data))
        self._next = msg.end
        out = []
        for off, j in spikes:
            ch, pol = self._map[j]
            out.append(("neuron", NeuronSpike(index=msg.index + off, rate=msg.rate, neuron=j, channel=ch,
                                              polarity=pol)))
        return out

    def state(self) -> Any:
        if self._cfg is None or self._state is None:
            return None
        return LifHandover(self._cfg, self._state.copy(), self._next)

    def restore(self, state: Any) -> None:
        """Carry the membranes over (new time constants or thresholds apply from the next block)."""
        if not isinstance(state, LifHandover) or len(state.state.u) != len(self._map):
            return
        p = self.params
        self._cfg = LifConfig(rate=state.config.rate, tau_m=p.tau_m, c_m=p.c_m, threshold=p.threshold,
                              u_reset=p.u_reset, refractory=int(round(p.refractory * state.config.rate)))
        self._state = state.state.copy()
        self._next = state.next_index
