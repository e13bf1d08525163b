"""The Morlet continuous wavelet transform as an FFT filter bank, pooled to an image.

scipy.signal.cwt is gone (scipy 1.15). docs/classifier.md has the measured
comparison with PyWavelets and fCWT; in short, the classifier needs the CWT's
*magnitude* on a coarse time grid (64 columns a second), and that can be had
far cheaper than a full-resolution transform:

* One real FFT of the window. Each scale is an analytic Morlet, a Gaussian in
  frequency at ``f_c`` with standard deviation ``f_c / cycles`` (``cycles``
  sets the time/frequency trade-off; 5 by default). Gain 2 at the centre, so
  a sinusoid of amplitude A at ``f_c`` gives |W| = A.
* The product with each Gaussian is non-zero only within +-4 sigma of
  ``f_c``; its inverse transform is the scale's complex envelope, shifted to
  baseband (|W| does not change under a shift in frequency). Taking only
  those L bins, the inverse FFT has L points instead of N: the envelope is
  sampled at L per window, L = the smallest power-of-two multiple of the
  image width that holds the band. Scales with the same L go in one batched
  inverse FFT.
* Each column of the image is the maximum of |W| over its span (a pulse is a
  few ms: a mean would dilute how hard it was).

The window is transformed as one period (circular); a pulse at one edge of a
window leaks into the other edge by the wavelet's tail only (~3 % at 50 Hz).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from ..errors import ConfigError


def centre_frequencies(fmin: float, fmax: float, n: int) -> np.ndarray:
    """Log-spaced, highest first (the image's top row is the highest frequency, like a scalogram)."""
    if not (0 < fmin < fmax) or n < 1:
        raise ConfigError(f"cwt: need 0 < fmin < fmax and at least one scale, got {fmin}, {fmax}, {n}")
    return np.geomspace(fmax, fmin, n) if n > 1 else np.array([np.sqrt(fmin * fmax)])


@dataclass(frozen=True)
class _Group:
    rows: np.ndarray  # which scales (rows of the image)
    bins: np.ndarray  # (rows, L) rfft bin numbers (may be out of range: zero there)
    gain: np.ndarray  # (rows, L) the Gaussians on those bins
    L: int


class MorletBank:
    """``image(x)``: |CWT| of a window of ``n`` samples at ``rate`` Hz, ``(scales, cols)``."""

    def __init__(self, n: int, rate: float, fmin: float = 50.0, fmax: float = 600.0, scales: int = 32,
                 cols: int = 64, cycles: float = 5.0, oversample: float = 2.0):
        if fmax >= rate / 2:
            raise ConfigError(f"cwt: fmax {fmax:g} Hz must be below the Nyquist frequency {rate / 2:g} Hz")
        if n < cols or cols < 1:
            raise ConfigError(f"cwt: a window of {n} samples cannot make {cols} columns")
        self.n, self.rate, self.cols = int(n), float(rate), int(cols)
        self.freqs = centre_frequencies(fmin, fmax, scales)
        self.cycles = float(cycles)
        self.oversample = float(oversample)
        df = self.rate / self.n
        nb = self.n // 2 + 1
        sigma = self.freqs / self.cycles
        # L per scale: the band's +-4 sigma in bins, rounded up to cols * 2^k, at most the full length
        need = np.ceil(self.oversample * 8 * sigma / df).astype(int)
        Ls = []
        for m in need:
            L = self.cols
            while L < m and L < self.n:
                L *= 2
            Ls.append(L)
        self.groups: list[_Group] = []
        for L in sorted(set(Ls)):
            rows = np.flatnonzero(np.array(Ls) == L)
            kc = np.round(self.freqs[rows] / df).astype(int)
            bins = kc[:, None] - L // 2 + np.arange(L)[None, :]
            f = bins * df
            gain = 2.0 * np.exp(-0.5 * ((f - self.freqs[rows, None]) / sigma[rows, None]) ** 2)
            gain[(bins < 0) | (bins >= nb)] = 0.0
            # the ifft's 1/L normalisation is for L points; the band came from n: rescale
            # (folded into the gain here rather than applied to every envelope)
            self.groups.append(_Group(rows, np.clip(bins, 0, nb - 1), gain * (L / self.n), L))

    def image(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape[-1] != self.n:
            raise ConfigError(f"cwt: window must have {self.n} samples, got {x.shape[-1]}")
        X = np.fft.rfft(x)
        out = np.empty((self.freqs.size, self.cols))
        for g in self.groups:
            mag = np.abs(np.fft.ifft(X[g.bins] * g.gain, axis=-1))
            out[g.rows] = _column_max(mag.reshape(g.rows.size, self.cols, g.L // self.cols))
        return out


def _column_max(a: np.ndarray) -> np.ndarray:
    """``a.max(axis=-1)``, the same values: for a short last axis numpy's reduction costs
    more per element than halving it with whole-array maxima (measured: 2x at 4-16)."""
    k = a.shape[-1]
    if k > 16 or k & (k - 1):
        return a.max(axis=-1)
    while k > 1:
        k //= 2
        a = np.maximum(a[..., :k], a[..., k:])
    return a[..., 0]


@lru_cache(maxsize=32)
def bank(n: int, rate: float, fmin: float, fmax: float, scales: int, cols: int, cycles: float,
         oversample: float = 2.0) -> MorletBank:
    """A shared, immutable bank per geometry (built in ~1 ms; used for every window)."""
    return MorletBank(n, rate, fmin, fmax, scales, cols, cycles, oversample)


def reference_cwt(x: np.ndarray, rate: float, freqs: np.ndarray, cycles: float, cols: int, pad: int = 4) -> np.ndarray:
    """The same transform at full time resolution, zero-padded (not circular): the yardstick
    against which docs/classifier.md measures the fast bank, PyWavelets and fCWT."""
    x = np.asarray(x, dtype=np.float64)
    n = x.size
    N = n * pad
    X = np.fft.fft(x, N)
    f = np.fft.fftfreq(N, 1.0 / rate)
    sigma = freqs / cycles
    H = 2.0 * np.exp(-0.5 * ((f[None, :] - freqs[:, None]) / sigma[:, None]) ** 2) * (f[None, :] > 0)
    W = np.abs(np.fft.ifft(X[None, :] * H, axis=-1))[:, :n]
    # column c spans [c n / cols, (c + 1) n / cols), as in the bank
    edges = np.ceil(np.arange(cols) * n / cols).astype(int)
    return np.maximum.reduceat(W, edges, axis=-1)
