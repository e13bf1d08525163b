"""Spike detector stage: the seed's "valid peaks", or template pursuit for dense trains.

A thin adapter over :class:`bioai2d.dsp.spikes.SpikeDetector` (``method:
peaks``, the seed's way: threshold crossings, a refractory time) or
:class:`bioai2d.dsp.trains.TrainDetector` (``method: train``: the pad's
filtered pulse shape fitted to every pulse and its neighbours jointly, so
that pulses 5 ms apart, or two fingers' pulses overlapping, are found and
measured one by one; see there for the algorithm). Millisecond parameters are turned into samples at the first
block, when the rate is known. Emits one :class:`~bioai2d.messages.Spike` per
valid pulse, at its peak sample index, its ``amplitudes`` the matched-filter
estimate over the pulse (``amplitudes: fit``, the default) or the channel
values at the peak (``peak``, the seed's way), with their noise and the
pulse's SNR; with no touch it emits nothing, which
is what keeps everything downstream idle. A serial gap (an index jump) is
handled by index: the missing samples count as quiet, and the noise windows
stay aligned to absolute indices. A spike within ``RAIL_MS`` of raw samples
the bandpass stage found at the ADC's rail (``SampleBlock.railed``) lists
those channels in ``railed`` (counted in ``railed``): its amplitudes there
are clipped.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

from pydantic import Field, field_validator

from bioai2d.dsp.rails import RailRuns
from bioai2d.dsp.spikes import DetectorConfig, DetectorState, SpikeDetector as _Kernel, SpikeEvent
from bioai2d.dsp.trains import TrainConfig, TrainDetector, TrainState
from bioai2d.errors import InputError
from bioai2d.messages import Message, SampleBlock, Spike
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


@dataclass(frozen=True)
class DetectorHandover:
    """What a SpikeDetector hands its successor: rate, config and a private copy of its state."""

    rate: float
    config: DetectorConfig | TrainConfig
    state: DetectorState | TrainState
    rails: RailRuns | None = None
    railed: int = 0


#: A pulse is railed on a channel whose raw samples sat at the rail this close
#: to its peak (ms): a clipped pulse's rail lies on its raw top, which the
#: band-pass delays by a ms or two, and the widest pulses last 3 ms.
RAIL_MS = 5.0
#: Railed stretches are kept this long behind the newest block (s): longer
#: than either method holds a pulse back before emitting it.
RAIL_KEEP_S = 1.0


def _peak_snr(e: SpikeEvent) -> float:
    """The pulse SNR of the peak amplitudes: |sum| / RMS channel noise."""
    n = len(e.channel_noise)
    if not n:
        return 0.0
    rms = max(math.sqrt(sum(v * v for v in e.channel_noise) / n), 1e-15)
    return min(abs(sum(e.amplitudes)) / rms, 1e300)


class SpikeDetector(Transform):
    description: ClassVar[str] = "hair pulses coincident on the four channels: valid peaks, or template pursuit for dense trains"
    inputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}
    outputs: ClassVar[dict[str, type[Message]]] = {"spike": Spike}

    class Params(StageParams):
        method: Literal["peaks", "train"] = Field(
            "peaks",
            description="peaks: threshold crossings with a refractory time (sparse touches); "
            "train: template pursuit with a joint fit of neighbours (dense trains, two fingers)",
        )
        threshold: float = Field(
            5.0, gt=0, allow_inf_nan=False, description="detection threshold on |sum|, in noise sigmas"
        )
        refractory_ms: float = Field(
            5.0,
            gt=0,
            le=1000,
            allow_inf_nan=False,
            description="above-threshold runs closer than this merge into one pulse (ms)",
        )
        noise_window_ms: float = Field(
            200.0, gt=0, le=60000, allow_inf_nan=False, description="noise-estimation window length (ms)"
        )
        noise_windows: int = Field(5, ge=1, le=100, description="noise = median over this many past windows")
        min_channel_snr: float = Field(
            3.0,
            ge=0,
            allow_inf_nan=False,
            description="every channel at the peak must exceed this many of its noise sigmas",
        )
        floor: float = Field(
            1e-3, ge=0, allow_inf_nan=False, description="absolute minimum threshold on |sum| (V)"
        )
        amplitudes: Literal["fit", "peak"] = Field(
            "fit", description="fit: matched-filter amplitudes over the pulse window; peak: channel values at the peak"
        )
        fit_pre_ms: float = Field(
            1.5, ge=0, le=100, allow_inf_nan=False, description="matched-filter window before the peak (ms)"
        )
        fit_post_ms: float = Field(
            3.0, ge=0, le=1000, allow_inf_nan=False,
            description="matched-filter window after the peak (ms; at most refractory_ms)",
        )
        # method: train
        band_hz: tuple[float, float] = Field(
            (50.0, 600.0),
            description="train: the upstream bandpass stage's low and high edges (Hz); "
            "the templates are that filter's response to a pulse",
        )
        band_order: int = Field(4, ge=1, le=12, description="train: the upstream bandpass stage's order")
        band_notch_hz: tuple[float, ...] = Field(
            (), max_length=8, description="train: the upstream bandpass stage's notch_hz (Hz)")
        band_notch_q: float = Field(30.0, gt=0, le=1000, allow_inf_nan=False,
                                    description="train: the upstream bandpass stage's notch_q")
        hop_ms: float = Field(
            20.0, gt=0, le=1000, allow_inf_nan=False,
            description="train: pulses are committed in hops of this length (ms)",
        )
        lookahead_ms: float = Field(
            12.0, gt=0, le=1000, allow_inf_nan=False,
            description="train: samples after a hop a fit waits for (ms; the latency, with the hop)",
        )
        max_pulses: int = Field(
            24, ge=1, le=200, description="train: most pulses fitted at once (more: counted in overflow)"
        )

        @field_validator("band_hz")
        @classmethod
        def _band(cls, v: tuple[float, float]) -> tuple[float, float]:
            lo, hi = v
            if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo < hi):
                raise ValueError(f"must be [low, high] with 0 < low < high (Hz), got {list(v)}")
            return v

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self._rate: float | None = None
        self._kernel: _Kernel | None = None
        self._rails = RailRuns()
        self.railed = 0  # spikes emitted with railed channels
        #: activity gating (the runtime sets it from ``runtime.gate``): the
        #: kernel estimates noise correlations only when a pulse needs them
        self.gating = True

    def _config(self, rate: float) -> DetectorConfig | TrainConfig:
        p = self.params
        if p.method == "train":
            return TrainConfig.from_ms(
                rate, threshold=p.threshold, min_channel_snr=p.min_channel_snr, floor=p.floor,
                hop_ms=p.hop_ms, lookahead_ms=p.lookahead_ms, noise_window_ms=p.noise_window_ms,
                noise_windows=p.noise_windows, max_pulses=p.max_pulses, band=p.band_hz, order=p.band_order,
                notch=p.band_notch_hz, notch_q=p.band_notch_q)
        return DetectorConfig.from_ms(
            rate,
            threshold=p.threshold,
            refractory_ms=p.refractory_ms,
            noise_window_ms=p.noise_window_ms,
            noise_windows=p.noise_windows,
            min_channel_snr=p.min_channel_snr,
            floor=p.floor,
            fit_pre_ms=p.fit_pre_ms,
            fit_post_ms=p.fit_post_ms,
        )

    def _railed(self, index: int) -> tuple[int, ...]:
        if not self._rails.runs:
            return ()
        w = int(round(RAIL_MS * 1e-3 * self._rate))
        ch = self._rails.channels(index - w, index + w + 1)
        self.railed += bool(ch)
        return ch

    def _spikes(self, events: list[SpikeEvent]) -> Emitted:
        rate = self._rate
        if self.params.amplitudes == "fit":
            return [
                ("spike", Spike(index=e.index, rate=rate, amplitudes=e.fit or e.amplitudes, snr=e.snr,
                                noise=e.noise, peak=e.amplitudes, channel_noise=e.fit_noise or e.channel_noise,
                                pulse_snr=e.pulse_snr, misfit=e.misfit, railed=self._railed(e.index)))
                for e in events
            ]
        return [
            ("spike", Spike(index=e.index, rate=rate, amplitudes=e.amplitudes, snr=e.snr, noise=e.noise,
                            peak=e.amplitudes, channel_noise=e.channel_noise,
                            pulse_snr=_peak_snr(e), railed=self._railed(e.index)))
            for e in events
        ]

    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, SampleBlock):
            raise InputError(f"{self.ctx.node}: expected a SampleBlock on {port!r}, got {type(msg).__name__}")
        if self._kernel is None:
            if msg.data.ndim != 2 or msg.data.shape[1] != 4:
                raise InputError(
                    f"{self.ctx.node}: the spike detector needs 4 channels (one per electrode), "
                    f"got data of shape {msg.data.shape}"
                )
            self._rate = float(msg.rate)
            self._kernel = self._new_kernel(self._config(self._rate), 4)
        elif msg.rate != self._rate:
            raise InputError(
                f"{self.ctx.node}: sample rate changed from {self._rate:g} to {msg.rate:g} Hz mid-stream"
            )
        if msg.railed is not None:
            self._rails.add(msg.index, msg.railed)
        out = self._spikes(self._kernel.step(msg.index, msg.data))
        self._rails.forget(msg.index - int(RAIL_KEEP_S * self._rate))
        return out

    def flush(self) -> Emitted:
        if self._kernel is None:
            return []
        return self._spikes(self._kernel.flush())

    # ------------------------------------------------------------ hot-swap
    def state(self) -> Any:
        if self._kernel is None:
            return None
        return DetectorHandover(self._rate, self._kernel.config, self._kernel.state.copy(),
                                self._rails.copy(), self.railed)

    def restore(self, state: Any) -> None:
        """Continue a predecessor's stream: same params give identical events.

        Changed params take effect from the next block; the open pulse and the
        noise history carry over (a new noise window length restarts the
        estimate, with one window of warm-up).
        """
        if not isinstance(state, DetectorHandover):
            return
        self._rate = state.rate
        kernel = self._new_kernel(self._config(state.rate), state.state.channels)
        if isinstance(state.state, type(kernel.state)):
            kernel.adopt(state.state)  # a new method starts afresh (its own noise warm-up)
        self._kernel = kernel
        if state.rails is not None:
            self._rails = state.rails.copy()
        self.railed = state.railed

    def _new_kernel(self, config: DetectorConfig | TrainConfig, channels: int) -> _Kernel | TrainDetector:
        if isinstance(config, TrainConfig):
            return TrainDetector(config, channels=channels)
        return _Kernel(config, channels=channels, gate=self.gating)

    @property
    def counters(self) -> dict[str, int]:
        """Health counters: input values treated as 0, pulses rejected, spikes emitted,
        spikes with railed (clipped) channels
        (train: also hops that hit max_pulses, ``overflow``; noise windows of a train
        that never paused, ``stuck``; and of mostly mains hum, ``hum``)."""
        out = {"non_finite": 0, "rejected": 0, "emitted": 0, "railed": self.railed}
        if self.params.method == "train":
            out.update(overflow=0, stuck=0, hum=0)
        if self._kernel is None:
            return out
        st = self._kernel.state
        out.update(non_finite=st.non_finite, rejected=st.rejected, emitted=st.emitted)
        if isinstance(st, TrainState):
            out.update(overflow=st.overflow, stuck=st.stuck, hum=st.hum)
        return out
