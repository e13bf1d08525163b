"""Leaky integrate-and-fire encoding (Supp. Note 2): the pad's current -> neuromorphic spikes.

The seed couples the triboelectric current to "a simplified leaky
integrate-and-fire neuron": the current charges a capacitor (the membrane)
through which it also leaks; when the potential reaches a threshold the
neuron spikes and resets (Supp. Fig. 5d-e). Per neuron::

    C_m du/dt = -C_m u / tau_m + I(t),   spike and u <- u_reset when u >= theta,

then ``refractory`` samples during which u stays at ``u_reset``. With the
input held over each sample (its value at that sample) the update is exact:
``u[n] = a u[n-1] + b I[n]``, ``a = exp(-dt / tau_m)``, ``b = (1 - a) tau_m / C_m``.
A neuron reaches threshold only when the charge it integrates within about
``tau_m`` exceeds ``C_m theta``: weak or slow currents leak away, a strong
pulse fires a burst (a rate code of its size).

Spikes are found segment by segment with a first-order ``lfilter`` from the
carried state, so the result (spike indices and the state after a block) is
bit-identical for any split of the stream into blocks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.signal import lfilter

from ..errors import ConfigError


@dataclass(frozen=True)
class LifConfig:
    rate: float  # Hz
    tau_m: float = 5.0e-3  # s
    c_m: float = 1.0e-12  # F
    threshold: float = 0.5  # V
    u_reset: float = 0.0  # V
    refractory: int = 10  # samples

    def __post_init__(self) -> None:
        for name in ("rate", "tau_m", "c_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ConfigError(f"lif: {name} must be positive, got {v!r}")
        if not (math.isfinite(self.threshold) and math.isfinite(self.u_reset) and self.u_reset < self.threshold):
            raise ConfigError(f"lif: u_reset ({self.u_reset}) must be below threshold ({self.threshold})")
        if self.refractory < 0:
            raise ConfigError("lif: refractory must be >= 0 samples")

    @property
    def a(self) -> float:
        return math.exp(-1.0 / (self.rate * self.tau_m))

    @property
    def b(self) -> float:
        return (1.0 - self.a) * self.tau_m / self.c_m  # V per A held for one sample


@dataclass
class LifState:
    u: np.ndarray  # membrane potential per neuron (V)
    refr: np.ndarray  # refractory samples left per neuron

    @classmethod
    def rest(cls, neurons: int, cfg: LifConfig) -> "LifState":
        return cls(np.full(neurons, cfg.u_reset, dtype=float), np.zeros(neurons, dtype=np.int64))

    def copy(self) -> "LifState":
        return LifState(self.u.copy(), self.refr.copy())


def lif_step(cfg: LifConfig, state: LifState, current: np.ndarray) -> list[tuple[int, int]]:
    """Advance ``state`` over ``current`` ((n, neurons) A); the spikes as (sample offset, neuron),
    in time order."""
    current = np.asarray(current, dtype=float)
    n, m = current.shape
    a, b, theta = cfg.a, cfg.b, cfg.threshold
    if n and not np.any(state.refr):
        # Most blocks fire nothing: one filter call over all neurons settles them
        # (the same recurrence, column by column, as the per-neuron path below).
        y, _ = lfilter([b], [1.0, -a], current, axis=0, zi=(a * state.u)[None, :])
        if not np.any(y >= theta):
            state.u = y[-1].copy()
            return []
    spikes: list[tuple[int, int]] = []
    for j in range(m):
        x = current[:, j]
        u, r, pos = float(state.u[j]), int(state.refr[j]), 0
        while pos < n:
            if r > 0:  # held at reset, input ignored
                skip = min(r, n - pos)
                pos, r, u = pos + skip, r - skip, cfg.u_reset
                continue
            y, _ = lfilter([b], [1.0, -a], x[pos:], zi=[a * u])
            hit = np.flatnonzero(y >= theta)
            if not hit.size:
                u = float(y[-1])
                break
            h = int(hit[0])
            spikes.append((pos + h, j))
            u, r, pos = cfg.u_reset, cfg.refractory, pos + h + 1
        state.u[j], state.refr[j] = u, r
    spikes.sort()
    return spikes


def lif_gap(cfg: LifConfig, state: LifState, missing: int) -> None:
    """``missing`` samples with no input (a serial gap): the membrane only leaks."""
    if missing <= 0:
        return
    held = np.minimum(state.refr, missing)
    state.refr = state.refr - held
    # at u_reset while refractory, then leaking towards rest (0 V) for the rest of the gap
    start = np.where(held > 0, cfg.u_reset, state.u)
    state.u = start * cfg.a ** (missing - held)
