"""The classifier's inputs: the four images of Supp. Fig. 23a, and the waveform of the baselines.

Images (one channel, ``(1, H, scales... )``), top to bottom:

* ``cwt_freq*``: a strip of ``strip`` rows painted with the spike frequency of
  the window (spikes per second over its 1 s: "calculated every 1 s and
  rendered at the top part of the image");
* ``*force``: a strip painted, column by column, with the largest force of
  the touches in that column (0 where there was none: "the amplitude of the
  force");
* ``timing`` (an option on any image variant, off in the seed's four): two
  strips with the timing of the episode the window is in: the pause before
  it (from the previous episode's last spike to this one's first window;
  capped at ``PAUSE_CAP`` s) and how far into the episode the window starts.
  A 1 s window cannot see how long a press was held (it splits into an onset
  and a release episode, and the pause before the release is the hold) nor
  how fast someone slaps; these are the seed's "duration and speed" cues,
  known online from the spike stream alone;
* the scalogram: |CWT| of the decimated channel sum on ``scales`` log-spaced
  frequencies from ``fmax`` (top) to ``fmin``, ``cols`` columns per window
  (:class:`~bioai2d.classify.cwt.MorletBank`).

Every variant has the same height (an absent strip is zeros), so one network
shape serves all four and the comparison is about the information only.

Values are log-compressed and scaled to about [0, 1]: pulse amplitudes span
two decades between a light touch and a slap (and the amplitude is what tells
a gentle from a rough hand), so a linear scale would leave the light gestures
at zero. ``amp_ref`` is the ADC's noise level (10 uV): below it there is
nothing to see.

Waveform (the baselines of Supp. Table 4: "waveform with voltage and charge
information"): two channels at the decimated rate, the signed-log voltage and
the signed-log charge (the running integral of the pulse current, V / R_ex).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from ..errors import ConfigError
from .cwt import bank
from .episodes import Window

VARIANTS = ("cwt", "cwt_freq", "cwt_force", "cwt_freq_force")
#: The pause before an episode is capped at this (s): longer is "a new start" (and the first episode).
PAUSE_CAP = 10.0
KINDS = ("image", "waveform")
SCALES = ("adc", "window")
#: scale "window": decades below the window's largest value that the image shows
SCALE_DECADES = 3.0


@dataclass(frozen=True)
class FeatureConfig:
    kind: str = "image"
    variant: str = "cwt_freq_force"
    scales: int = 32
    cols: int = 64
    fmin: float = 50.0
    fmax: float = 600.0
    cycles: float = 5.0
    oversample: float = 2.0
    strip: int = 4
    amp_ref: float = 1e-5  # V
    force_ref: float = 1e-4  # N (the locator's force is a placeholder gain of the pulse sum)
    r_ex: float = 1e6  # ohm: voltage -> current for the charge channel
    timing: bool = False  # the two timing strips (pause before the episode, time into it)
    # the scalogram's reference: "adc", the ADC's noise (amp_ref; the image
    # shifts with the pad's gain), or "window", the window's own largest
    # coefficient (SCALE_DECADES below it shown): the same image on a pad of
    # any gain, the pulses' size left to the force strip
    scale: str = "adc"

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ConfigError(f"features: kind must be one of {', '.join(KINDS)}, got {self.kind!r}")
        if self.variant not in VARIANTS:
            raise ConfigError(f"features: variant must be one of {', '.join(VARIANTS)}, got {self.variant!r}")
        if not (1 <= self.scales <= 256 and 1 <= self.cols <= 1024 and 0 <= self.strip <= 32):
            raise ConfigError("features: scales in 1..256, cols in 1..1024, strip in 0..32")
        if not (0 < self.fmin < self.fmax and self.cycles > 0 and self.amp_ref > 0 and self.force_ref > 0):
            raise ConfigError("features: need 0 < fmin < fmax, cycles > 0, amp_ref > 0, force_ref > 0")
        if self.scale not in SCALES:
            raise ConfigError(f"features: scale must be one of {', '.join(SCALES)}, got {self.scale!r}")

    @property
    def freq(self) -> bool:
        return "freq" in self.variant

    @property
    def force(self) -> bool:
        return "force" in self.variant

    def height(self) -> int:
        return self.scales + (4 if self.timing else 2) * self.strip

    def input_shape(self, n: int) -> tuple[int, ...]:
        """The model's input shape (without the batch) for windows of ``n`` decimated samples."""
        return (1, self.height(), self.cols) if self.kind == "image" else (2, n)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "FeatureConfig":
        names = {f.name for f in fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ConfigError(f"features: unknown keys {sorted(unknown)}")
        return cls(**d)


def _slog(x: np.ndarray, ref: float) -> np.ndarray:
    return np.sign(x) * np.log10(1.0 + np.abs(x) / ref)


class Featurizer:
    """Window -> model input (float32), for one :class:`FeatureConfig` and window geometry."""

    def __init__(self, config: FeatureConfig, n: int, dec_rate: float, window_s: float):
        self.config = config
        self.n = int(n)
        self.dec_rate = float(dec_rate)
        self.window_s = float(window_s)
        c = config
        self.bank = bank(self.n, self.dec_rate, c.fmin, c.fmax, c.scales, c.cols, c.cycles, c.oversample) \
            if c.kind == "image" else None
        self.shape = c.input_shape(self.n)

    def __call__(self, w: Window) -> np.ndarray:
        return self.features(w.signal, w.spikes, w.touches, w.start, w.end, w.episode, w.prev_last)

    def features(self, signal: np.ndarray, spikes: np.ndarray, touches: np.ndarray, start: int, end: int,
                 episode: int | None = None, prev_last: int = -1) -> np.ndarray:
        """``episode``: the episode's first window start; ``prev_last``: the previous episode's
        last spike (-1: none); both sample indices, used by the timing strips only."""
        c = self.config
        x = np.asarray(signal, dtype=np.float64)
        if x.size != self.n:
            raise ConfigError(f"features: window has {x.size} samples, the model wants {self.n}")
        if c.kind == "waveform":
            ref = c.amp_ref if c.scale == "adc" else _window_ref(np.abs(x))
            v = _slog(x, ref) / 3.0
            # charge (C) in units of amp_ref / r_ex over 1 ms: a mV pulse of 1 ms is ~1
            q = np.cumsum(x) / self.dec_rate
            qn = _slog(q, ref * 1e-3) / 3.0
            return np.stack([v, qn]).astype(np.float32)
        img = np.zeros(self.shape, dtype=np.float32)
        S = c.strip
        if c.freq and S:
            rate = len(spikes) / self.window_s
            img[0, :S, :] = math.log10(1.0 + rate) / 2.0
        if c.force and S and len(touches):
            t = np.asarray(touches, dtype=np.float64).reshape(-1, 2)
            col = np.clip(((t[:, 0] - start) * c.cols) // max(end - start, 1), 0, c.cols - 1).astype(int)
            strip = np.zeros(c.cols)
            np.maximum.at(strip, col, np.abs(t[:, 1]))
            img[0, S:2 * S, :] = (np.log10(1.0 + strip / c.force_ref) / 3.0)[None, :]
        top = 2 * S
        if c.timing and S:
            per_s = (end - start) / self.window_s  # samples per second of the window's indices
            ep = start if episode is None else int(episode)
            pause = PAUSE_CAP if prev_last < 0 else min(PAUSE_CAP, max(0.0, (ep - prev_last) / per_s))
            into = max(0.0, (start - ep) / per_s)
            img[0, top:top + S, :] = math.log10(1.0 + pause)
            img[0, top + S:top + 2 * S, :] = math.log10(1.0 + into) / 1.5
            top += 2 * S
        w = self.bank.image(x)
        ref = c.amp_ref if c.scale == "adc" else _window_ref(w)
        img[0, top:, :] = np.log10(1.0 + w / ref) / 3.0
        return img


def _window_ref(a: np.ndarray) -> float:
    """scale "window": SCALE_DECADES below the largest of ``a`` (>= 0), never 0 (a silent window)."""
    m = float(a.max()) if a.size else 0.0
    return max(m * 10.0 ** -SCALE_DECADES, 1e-30) if math.isfinite(m) else 1.0
