"""A perceptual colour map and panel layout for the bench's error maps (PNG I/O: bioai2d.png)."""

from __future__ import annotations

import numpy as np



# viridis, sampled at 9 points (its published anchors), interpolated linearly
_VIRIDIS = np.array([
    [68, 1, 84], [71, 44, 122], [59, 81, 139], [44, 113, 142], [33, 144, 141],
    [39, 173, 129], [92, 200, 99], [170, 220, 50], [253, 231, 37]], dtype=float)


def colormap(v: np.ndarray, lo: float, hi: float) -> np.ndarray:
    """Values -> (..., 3) uint8 viridis between ``lo`` and ``hi`` (NaN: grey)."""
    v = np.asarray(v, dtype=float)
    u = np.clip((v - lo) / (hi - lo if hi > lo else 1.0), 0.0, 1.0) * (len(_VIRIDIS) - 1)
    u = np.where(np.isfinite(u), u, 0.0)
    i = np.minimum(np.floor(u).astype(int), len(_VIRIDIS) - 2)
    t = (u - i)[..., None]
    rgb = _VIRIDIS[i] * (1 - t) + _VIRIDIS[i + 1] * t
    rgb = np.where(np.isfinite(v)[..., None], rgb, 128.0)
    return rgb.round().astype(np.uint8)


def panels(maps: list[np.ndarray], lo: float, hi: float, scale: int = 6, gap: int = 6,
           bar: bool = True) -> np.ndarray:
    """Side-by-side heat maps (``maps[k][i, j]`` at x_i, y_j; y up), one shared
    scale, each pixel enlarged ``scale`` times, with a colour bar on the right."""
    tiles = []
    for m in maps:
        img = colormap(np.asarray(m).T[::-1], lo, hi)  # rows = y from the top
        tiles.append(np.repeat(np.repeat(img, scale, axis=0), scale, axis=1))
    h = max(t.shape[0] for t in tiles)
    white = lambda w: np.full((h, w, 3), 255, np.uint8)  # noqa: E731
    parts = [white(gap)]
    for t in tiles:
        parts += [t, white(gap)]
    if bar:
        ramp = colormap(np.linspace(hi, lo, h)[:, None].repeat(3 * scale, axis=1), lo, hi)
        parts += [ramp, white(gap)]
    body = np.concatenate(parts, axis=1)
    return np.concatenate([np.full((gap, body.shape[1], 3), 255, np.uint8), body,
                           np.full((gap, body.shape[1], 3), 255, np.uint8)], axis=0)
