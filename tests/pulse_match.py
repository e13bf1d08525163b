"""Shared by the detector and demo-recording tests: matching detected pulses to the truth,
and feeding a detector in pieces."""

from __future__ import annotations

import numpy as np

from bioai2d.dsp.bandpass import BandpassFilter
from bioai2d.sensor.demo_recording import ricker


def filter_lag(rec) -> int:
    """Where the bandpassed pulse peaks relative to the raw pulse's peak (samples)."""
    offs = np.arange(-200, 400)
    raw = ricker(offs / rec.rate, 0.6e-3)
    y = BandpassFilter(rec.rate).process(raw[:, None])[:, 0]
    return int(offs[np.argmax(np.abs(y))] - offs[np.argmax(np.abs(raw))])


def match(truth_idx: np.ndarray, got_idx: np.ndarray, tol: int):
    """Greedy one-to-one matching in time order; returns (pairs, recall, precision)."""
    pairs, used = [], set()
    for k, t in enumerate(truth_idx):
        j = int(np.searchsorted(got_idx, t - tol))
        while j < got_idx.size and got_idx[j] <= t + tol:
            if j not in used:
                used.add(j)
                pairs.append((k, j))
                break
            j += 1
    return pairs, len(pairs) / max(1, truth_idx.size), len(pairs) / max(1, got_idx.size)


def step_in_pieces(det, start, chunk, sizes):
    """``det.step`` over ``chunk`` (first sample at ``start``) in pieces of the next sizes of the iterator ``sizes``."""
    out, j = [], 0
    while j < len(chunk):
        k = next(sizes)
        out += det.step(start + j, chunk[j : j + k])
        j += k
    return out
