"""Noise and artefacts of the front end, each configurable, all block-split invariant.

Every artefact is a pure function of the absolute sample index (and a seed),
so a stream rendered in blocks of any size gives the very same samples:

* **white noise**, independent per channel: ``rms`` volts, the profile's ADC
  noise by default, or set by ``snr_db`` against the pulses: SNR =
  20 log10(A / rms) with A the median, over the session's release spikes, of
  the peak electrode voltage averaged over the four channels (= I_peak R_ex / 4,
  the film's fractions summing to 1). Drawn per frame of :data:`FRAME`
  samples from a generator seeded by (seed, frame).
* **mains hum** at the profile's 50/60 Hz and the harmonics given (relative
  amplitudes, e.g. ``{3: 0.3, 5: 0.1}``: mains pick-up is rich in odd
  harmonics), nearly common-mode: one phase per harmonic, per-channel gains
  spread by ``spread``, small per-channel phase offsets.
* **baseline drift**: a DC offset per channel plus a slow wander (a few
  random sines below ``cutoff`` Hz, ``amplitude`` V rms).
* **ADC quantisation and clipping**: the profile's ``bits`` over its
  ``range``; a value outside the range reads as the rail.
* **dropped samples**: bursts at ``rate`` per second, of geometric length
  with mean ``length`` samples, either filled (``hold``: the last good value,
  ``zero``: 0 V) or left out (``gap``: a stream's index jumps over them, as a
  serial link's would). Order: signal + drift + hum + noise, then the ADC,
  then the drops.
"""

from __future__ import annotations

import math
from typing import Callable, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

#: Noise and drop patterns are drawn per frame of this many samples.
FRAME = 8192
#: A drop burst is at most this many times its mean length.
MAX_BURST = 10
#: The drift is evaluated every this many samples and interpolated.
DRIFT_STEP = 128
_NOISE, _HUM, _DRIFT, _DROP = 0x0015E, 0x0B22, 0x0D21F, 0x0D20F


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class NoiseSpec(_Strict):
    rms: float | None = Field(None, ge=0, allow_inf_nan=False, description="V rms per channel")
    snr_db: float | None = Field(None, ge=-40, le=200, allow_inf_nan=False,
                                 description="set the noise by the pulses' SNR instead (dB)")

    @model_validator(mode="after")
    def _one(self) -> "NoiseSpec":
        if self.rms is not None and self.snr_db is not None:
            raise ValueError("give rms or snr_db, not both")
        return self


class HumSpec(_Strict):
    amplitude: float = Field(1.0e-5, ge=0, allow_inf_nan=False, description="fundamental amplitude (V)")
    frequency: Literal[50, 60] | None = Field(None, description="Hz; default: the profile's mains")
    harmonics: dict[int, float] = Field(default_factory=lambda: {3: 0.3, 5: 0.1},
                                        description="harmonic number -> amplitude relative to the fundamental")
    spread: float = Field(0.1, ge=0, le=1, allow_inf_nan=False, description="per-channel gain spread")

    @model_validator(mode="after")
    def _harm(self) -> "HumSpec":
        for h, a in self.harmonics.items():
            if not 2 <= h <= 50:
                raise ValueError(f"harmonic {h}: numbers 2..50")
            if not (math.isfinite(a) and a >= 0):
                raise ValueError(f"harmonic {h}: relative amplitude must be >= 0")
        return self


class DriftSpec(_Strict):
    amplitude: float = Field(1.0e-3, ge=0, allow_inf_nan=False, description="slow wander (V rms)")
    cutoff: float = Field(0.2, gt=0, le=10, allow_inf_nan=False, description="wander below this (Hz)")
    offset: float = Field(5.0e-3, ge=0, allow_inf_nan=False, description="typical DC offset per channel (V)")


class DropSpec(_Strict):
    rate: float = Field(0.0, ge=0, le=1000, allow_inf_nan=False, description="bursts per second")
    length: float = Field(10.0, ge=1, le=100000, allow_inf_nan=False, description="mean burst length (samples)")
    fill: Literal["hold", "zero", "gap"] = Field("hold", description="what a dropped sample reads as")


class AdcSpec(_Strict):
    quantize: bool = Field(True, description="round to the profile's ADC resolution")
    clip: bool = Field(True, description="saturate at the profile's ADC range")


class Artefacts(_Strict):
    noise: NoiseSpec = Field(default_factory=NoiseSpec)
    hum: HumSpec = Field(default_factory=HumSpec)
    drift: DriftSpec = Field(default_factory=DriftSpec)
    drops: DropSpec = Field(default_factory=DropSpec)
    adc: AdcSpec = Field(default_factory=AdcSpec)

    @classmethod
    def none(cls) -> "Artefacts":
        """A perfect front end: the clean signal."""
        return cls(noise=NoiseSpec(rms=0.0), hum=HumSpec(amplitude=0.0), drift=DriftSpec(amplitude=0.0, offset=0.0),
                   drops=DropSpec(rate=0.0), adc=AdcSpec(quantize=False, clip=False))


class ArtefactRenderer:
    """Applies :class:`Artefacts` to clean samples by absolute sample index."""

    def __init__(self, profile, spec: Artefacts, seed: int, ref_amplitude: float | None = None):
        self.spec = spec
        self.rate = float(profile.adc.rate)
        self.seed = int(seed)
        n = spec.noise
        if n.snr_db is not None and ref_amplitude and ref_amplitude > 0:
            self.sigma = float(ref_amplitude) / 10.0 ** (n.snr_db / 20.0)
        elif n.rms is not None:
            self.sigma = float(n.rms)
        else:
            self.sigma = float(profile.adc.noise)
        # hum: harmonic h -> (amplitude, phase); channel gains and phase offsets
        rng = np.random.default_rng([self.seed, _HUM])
        f = spec.hum.frequency or profile.mains
        self.mains = float(f)
        harm = [(1, 1.0)] + sorted(spec.hum.harmonics.items())
        self.hum = [(h, spec.hum.amplitude * rel, rng.uniform(0, 2 * np.pi)) for h, rel in harm
                    if spec.hum.amplitude * rel > 0]
        self.hum_gain = np.clip(1.0 + spec.hum.spread * rng.standard_normal(4), 0.0, None)
        self.hum_phase = 0.05 * rng.standard_normal(4)
        # drift: per channel, 3 sines below the cutoff, scaled to the rms asked for
        rng = np.random.default_rng([self.seed, _DRIFT])
        d = spec.drift
        self.offset = d.offset * rng.uniform(0.3, 1.5, 4) * rng.choice([-1.0, 1.0], 4)
        self.drift_f = d.cutoff * rng.uniform(0.1, 1.0, (3, 4))
        w = rng.uniform(0.3, 1.0, (3, 4))
        self.drift_a = d.amplitude * w * math.sqrt(2.0) / np.sqrt((w ** 2).sum(axis=0))
        self.drift_p = rng.uniform(0, 2 * np.pi, (3, 4))
        lo, hi = profile.adc.range
        self.lo, self.hi, self.bits = float(lo), float(hi), int(profile.adc.bits)
        self.lsb = (self.hi - self.lo) / 2.0 ** self.bits
        self._frames: dict[tuple[str, int], np.ndarray] = {}

    # ----------------------------------------------------------- randomness
    def _frame(self, what: str, f: int) -> np.ndarray:
        key = (what, f)
        got = self._frames.get(key)
        if got is None:
            if what == "noise":
                # float32 draws: half the cost, and far finer than any ADC resolves
                got = np.random.default_rng([self.seed, _NOISE, f]).standard_normal((FRAME, 4), dtype=np.float32)
            else:
                got = self._drop_frame(f)
            if len(self._frames) > 16:  # a stream only looks back a frame or two
                self._frames.pop(next(iter(self._frames)))
            self._frames[key] = got
        return got

    def noise(self, i0: int, i1: int) -> np.ndarray:
        """Unit white noise for samples [i0, i1), (n, 4)."""
        out = np.empty((i1 - i0, 4), dtype=np.float32)
        pos = i0
        while pos < i1:
            f, off = divmod(pos, FRAME)
            take = min(FRAME - off, i1 - pos)
            out[pos - i0 : pos - i0 + take] = self._frame("noise", f)[off : off + take]
            pos += take
        return out

    def _drop_frame(self, f: int) -> np.ndarray:
        """Bursts starting in frame f: (m, 2) [start, stop) absolute indices."""
        d = self.spec.drops
        if d.rate <= 0:
            return np.zeros((0, 2), dtype=np.int64)
        rng = np.random.default_rng([self.seed, _DROP, f])
        m = rng.poisson(d.rate * FRAME / self.rate)
        starts = np.sort(rng.integers(0, FRAME, m)) + f * FRAME
        p = 1.0 / d.length
        lengths = np.minimum(rng.geometric(p, m), int(math.ceil(MAX_BURST * d.length)))
        return np.column_stack([starts, starts + lengths]).astype(np.int64)

    def drops(self, i0: int, i1: int) -> np.ndarray:
        """Merged drop bursts overlapping [i0, i1): (m, 2) [start, stop), separated by >= 1 sample."""
        if self.spec.drops.rate <= 0:
            return np.zeros((0, 2), dtype=np.int64)
        reach = int(math.ceil(MAX_BURST * self.spec.drops.length)) + 1
        # merging needs every burst that may touch the ones overlapping us: look one reach further back
        f0 = max(0, (i0 - 2 * reach)) // FRAME
        f1 = (i1 - 1) // FRAME
        b = np.concatenate([self._frame("drop", f) for f in range(f0, f1 + 1)]) if f1 >= f0 else np.zeros((0, 2))
        if not b.size:
            return np.zeros((0, 2), dtype=np.int64)
        b = b[np.argsort(b[:, 0], kind="stable")]
        merged = [list(b[0])]
        for s, e in b[1:]:
            if s <= merged[-1][1]:  # overlapping or adjacent: one burst
                merged[-1][1] = max(merged[-1][1], e)
            else:
                merged.append([s, e])
        m = np.array(merged, dtype=np.int64)
        # a burst merged from frames before f0 could start earlier; those are beyond reach of i0
        return m[(m[:, 1] > i0) & (m[:, 0] < i1)]

    # --------------------------------------------------------------- render
    def analog(self, i0: int, i1: int, clean: np.ndarray) -> np.ndarray:
        """Clean signal + offset + drift + hum + white noise (before the ADC)."""
        out = clean + self.offset
        if self.spec.drift.amplitude > 0:
            # sub-Hz: evaluated every DRIFT_STEP samples (on absolute multiples) and
            # interpolated; the interpolation error is ~1e-6 of the drift
            j0, j1 = i0 // DRIFT_STEP, (i1 - 1) // DRIFT_STEP + 2
            tc = np.arange(j0, j1, dtype=np.float64) * (DRIFT_STEP / self.rate)
            coarse = np.zeros((tc.size, 4))
            for j in range(3):
                coarse += self.drift_a[j] * np.sin(2 * np.pi * self.drift_f[j] * tc[:, None] + self.drift_p[j])
            idx = np.arange(i0, i1, dtype=np.float64)
            xc = np.arange(j0, j1, dtype=np.float64) * DRIFT_STEP
            for c in range(4):
                out[:, c] += np.interp(idx, xc, coarse[:, c])
        if self.hum:
            # one complex exponential per block, harmonics by multiplication;
            # each channel's sin(h w t + phase) is a mix of cos and sin (a (2, 4) matrix)
            z = np.exp(1j * (2 * np.pi * self.mains / self.rate) * np.arange(i0, i1, dtype=np.float64))
            zp = z
            want = {h: (a, ph) for h, a, ph in self.hum}
            for h in range(1, max(want) + 1):
                if h > 1:
                    zp = zp * z
                if h in want:
                    a, ph = want[h]
                    phi = ph + h * self.hum_phase  # (4,)
                    m = np.stack([np.sin(phi), np.cos(phi)]) * (a * self.hum_gain)
                    # (elementwise, not a matmul: BLAS could round differently per block size)
                    out += zp.real[:, None] * m[0] + zp.imag[:, None] * m[1]
        if self.sigma > 0:
            out += self.sigma * self.noise(i0, i1)
        return out

    def adc(self, v: np.ndarray) -> np.ndarray:
        a = self.spec.adc
        if a.quantize:
            code = np.floor((v - self.lo) / self.lsb + 0.5)
            if a.clip:
                code = np.clip(code, 0, 2 ** self.bits - 1)
            return self.lo + code * self.lsb
        if a.clip:
            return np.clip(v, self.lo, self.hi)
        return v

    def apply(self, i0: int, i1: int, clean: np.ndarray,
              value_at: Callable[[int], np.ndarray]) -> tuple[np.ndarray, np.ndarray | None]:
        """Samples [i0, i1) with every artefact; the dropped-sample mask (None if none).

        ``value_at(j)`` gives the finished (ADC'd) sample j, for a ``hold``
        whose last good sample lies before this block.
        """
        out = self.adc(self.analog(i0, i1, clean))
        bursts = self.drops(i0, i1)
        if not bursts.size:
            return out, None
        mask = np.zeros(i1 - i0, dtype=bool)
        fill = self.spec.drops.fill
        for s, e in bursts:
            a, b = max(s, i0) - i0, min(e, i1) - i0
            mask[a:b] = True
            if fill == "zero":
                out[a:b] = 0.0
            elif fill == "hold":
                out[a:b] = out[s - 1 - i0] if s - 1 >= i0 else value_at(int(s) - 1)
        return out, mask
