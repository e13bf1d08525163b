"""A tiny PNG writer (stdlib zlib + struct) and a perceptual colour map, for bench figures.

matplotlib is not a dependency of the daemon and not installed; a heat map
needs no more than an RGB array, a colour map and the PNG container (signature,
IHDR, one zlib-compressed IDAT of filtered scanlines, IEND, each chunk with
its CRC), so the bench writes its figures itself and stays dependency-free.
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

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


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_png(path: str | Path, rgb: np.ndarray) -> Path:
    """Write an ``(h, w, 3)`` uint8 image as an 8-bit RGB PNG."""
    a = np.ascontiguousarray(np.asarray(rgb, dtype=np.uint8))
    if a.ndim != 3 or a.shape[2] != 3:
        raise ValueError(f"write_png: need (h, w, 3) uint8, got {a.shape}")
    h, w, _ = a.shape
    raw = b"".join(b"\x00" + a[r].tobytes() for r in range(h))  # filter type 0 per scanline
    png = (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
           + _chunk(b"IDAT", zlib.compress(raw, 9)) + _chunk(b"IEND", b""))
    path = Path(path)
    path.write_bytes(png)
    return path


def read_png(path: str | Path) -> np.ndarray:
    """Read back what :func:`write_png` writes (8-bit RGB, filter 0): for tests."""
    data = Path(path).read_bytes()
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise ValueError("not a PNG")
    pos, idat, w, h = 8, b"", 0, 0
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        if zlib.crc32(kind + body) & 0xFFFFFFFF != crc:
            raise ValueError(f"bad CRC in {kind!r}")
        if kind == b"IHDR":
            w, h = struct.unpack(">II", body[:8])
        elif kind == b"IDAT":
            idat += body
        pos += 12 + n
    raw = zlib.decompress(idat)
    rows = np.frombuffer(raw, dtype=np.uint8).reshape(h, 1 + 3 * w)
    return rows[:, 1:].reshape(h, w, 3).copy()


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
