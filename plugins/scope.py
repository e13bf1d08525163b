"""``scope``: a decimated min/max envelope of a sample stream, for display.

Wire it after the bandpass (``inputs: {samples: filter.filtered}``); it emits
``scope`` events (:class:`bioai2d.messages.Scope`), one per ``frame`` seconds,
each holding ``points`` per second per channel of min/max pairs: ~150 points/s
instead of the 10 kHz stream, for the dashboard's scope panel. Like every
transform it runs only while some client subscribes to ``scope``. The kernel
is :mod:`bioai2d.dsp.scope` (block-size independent, never NaN).
"""

from __future__ import annotations

from typing import Any, ClassVar

from pydantic import Field

from bioai2d.dsp.scope import ScopeState, scope_flush, scope_layout, scope_step
from bioai2d.errors import InputError
from bioai2d.messages import Message, SampleBlock, Scope as ScopeMsg
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


class Scope(Transform):
    description: ClassVar[str] = "min/max envelope of the samples at ~150 points/s/channel, for display"
    inputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}
    outputs: ClassVar[dict[str, type[Message]]] = {"scope": ScopeMsg}

    class Params(StageParams):
        points: float = Field(150.0, ge=10, le=5000, allow_inf_nan=False,
                              description="min/max pairs per second per channel")
        frame: float = Field(0.1, ge=0.02, le=2.0, allow_inf_nan=False,
                             description="seconds of envelope per event (the display's latency)")
        unit: float = Field(1.0e-7, gt=0, le=1.0, allow_inf_nan=False,
                            description="volts per integer step on the wire (default 0.1 uV)")

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self._state: ScopeState | None = None
        self._rate: float | None = None

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, SampleBlock):
            raise InputError(f"{self.ctx.node}: expected a SampleBlock on {port!r}, got {type(msg).__name__}")
        if self._state is None:
            p = self.params
            self._state = ScopeState(*scope_layout(float(msg.rate), p.points, p.frame))
            self._rate = float(msg.rate)
        elif msg.rate != self._rate:
            raise InputError(f"{self.ctx.node}: sample rate changed from {self._rate:g} to {msg.rate:g} Hz")
        return self._emit(scope_step(self._state, msg.index, msg.data))

    def flush(self) -> Emitted:
        if self._state is None:
            return ()
        return self._emit(scope_flush(self._state))

    def _emit(self, frames: list) -> list[tuple[str, Message]]:
        rate, unit = self._rate, self.params.unit
        return [("scope", ScopeMsg(f.index, rate, bin_len=f.bin_len, lo=f.lo, hi=f.hi, unit=unit))  # type: ignore[arg-type]
                for f in frames]

    def state(self) -> Any:
        if self._state is None:
            return None
        return (self._rate, self._state.copy())

    def restore(self, state: Any) -> None:
        """Carry the open bin and frame over, if the layout is unchanged (else start afresh)."""
        if not isinstance(state, tuple) or len(state) != 2 or not isinstance(state[1], ScopeState):
            return
        rate, st = state
        p = self.params
        if (st.bin_len, st.frame_bins) == scope_layout(rate, p.points, p.frame):
            self._rate, self._state = rate, st.copy()
