"""A confusion-matrix picture with a 5x7 pixel font (written by bioai2d.png).

matplotlib would be ~40 MB of dependencies for a grid of shaded squares and
a few labels; ``bioai2d eval`` runs with the runtime dependencies only (no
torch, no matplotlib), so it draws its own. The PNG is 8-bit RGB, one IDAT.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..png import write_png

# 5x7 glyphs, one string of 7 rows of 5 bits per character (1 = ink).
_FONT = {
    "a": "00000 00000 01110 00001 01111 10001 01111", "b": "10000 10000 10110 11001 10001 10001 11110",
    "c": "00000 00000 01110 10000 10000 10001 01110", "d": "00001 00001 01101 10011 10001 10001 01111",
    "e": "00000 00000 01110 10001 11111 10000 01110", "f": "00110 01001 01000 11100 01000 01000 01000",
    "g": "00000 01111 10001 10001 01111 00001 01110", "h": "10000 10000 10110 11001 10001 10001 10001",
    "i": "00100 00000 01100 00100 00100 00100 01110", "j": "00010 00000 00110 00010 00010 10010 01100",
    "k": "10000 10000 10010 10100 11000 10100 10010", "l": "01100 00100 00100 00100 00100 00100 01110",
    "m": "00000 00000 11010 10101 10101 10001 10001", "n": "00000 00000 10110 11001 10001 10001 10001",
    "o": "00000 00000 01110 10001 10001 10001 01110", "p": "00000 00000 11110 10001 11110 10000 10000",
    "q": "00000 00000 01101 10011 01111 00001 00001", "r": "00000 00000 10110 11001 10000 10000 10000",
    "s": "00000 00000 01110 10000 01110 00001 11110", "t": "01000 01000 11100 01000 01000 01001 00110",
    "u": "00000 00000 10001 10001 10001 10011 01101", "v": "00000 00000 10001 10001 10001 01010 00100",
    "w": "00000 00000 10001 10001 10101 10101 01010", "x": "00000 00000 10001 01010 00100 01010 10001",
    "y": "00000 00000 10001 10001 01111 00001 01110", "z": "00000 00000 11111 00010 00100 01000 11111",
    "0": "01110 10001 10011 10101 11001 10001 01110", "1": "00100 01100 00100 00100 00100 00100 01110",
    "2": "01110 10001 00001 00010 00100 01000 11111", "3": "11111 00010 00100 00010 00001 10001 01110",
    "4": "00010 00110 01010 10010 11111 00010 00010", "5": "11111 10000 11110 00001 00001 10001 01110",
    "6": "00110 01000 10000 11110 10001 10001 01110", "7": "11111 00001 00010 00100 01000 01000 01000",
    "8": "01110 10001 10001 01110 10001 10001 01110", "9": "01110 10001 10001 01111 00001 00010 01100",
    "/": "00001 00010 00010 00100 01000 01000 10000", ".": "00000 00000 00000 00000 00000 01100 01100",
    "%": "11000 11001 00010 00100 01000 10011 00011", "-": "00000 00000 00000 11111 00000 00000 00000",
    "_": "00000 00000 00000 00000 00000 00000 11111", ":": "00000 01100 01100 00000 01100 01100 00000",
    " ": "00000 00000 00000 00000 00000 00000 00000", "(": "00010 00100 01000 01000 01000 00100 00010",
    ")": "01000 00100 00010 00010 00010 00100 01000",
    ",": "00000 00000 00000 00000 01100 00100 01000",
}
_GLYPHS = {c: np.array([[ch == "1" for ch in row] for row in rows.split()], dtype=bool)
           for c, rows in _FONT.items() if rows}


def text(img: np.ndarray, x: int, y: int, s: str, color=(0, 0, 0), scale: int = 1, vertical: bool = False) -> None:
    """Draw ``s`` with its top-left at (x, y); ``vertical``: bottom to top (rotated 90 degrees)."""
    for k, ch in enumerate(s.lower()):
        g = _GLYPHS.get(ch, _GLYPHS[" "])
        if vertical:
            g = np.rot90(g)
        g = np.kron(g, np.ones((scale, scale), dtype=bool))
        if vertical:
            gy, gx = y - (k + 1) * 6 * scale, x
        else:
            gy, gx = y, x + k * 6 * scale
        hh, ww = g.shape
        y0, x0 = max(gy, 0), max(gx, 0)
        y1, x1 = min(gy + hh, img.shape[0]), min(gx + ww, img.shape[1])
        if y1 > y0 and x1 > x0:
            sub = g[y0 - gy:y1 - gy, x0 - gx:x1 - gx]
            img[y0:y1, x0:x1][sub] = color


def confusion_png(path: str | Path, cm: np.ndarray, labels: list[str], title: str = "", cell: int = 0) -> Path:
    """Rows: true label, columns: predicted; each row shaded by its own fraction (white 0 - blue 1),
    the percentage written in cells of at least 1 %."""
    n = len(labels)
    cell = cell or (22 if n > 10 else 40)
    margin = 6 * max(len(s) for s in labels) + 12
    top = 24 + margin
    W, H = margin + n * cell + 10, top + n * cell + 10
    img = np.full((H, W, 3), 255, np.uint8)
    text(img, 6, 6, title)
    frac = cm / np.maximum(cm.sum(axis=1, keepdims=True), 1)
    for i in range(n):
        text(img, 4, top + i * cell + (cell - 7) // 2, labels[i].rjust(max(len(s) for s in labels)))
        text(img, margin + i * cell + (cell - 7) // 2, top - 4, labels[i], vertical=True)
        for j in range(n):
            f = float(frac[i, j])
            c = (255 - f * (255 - 8), 255 - f * (255 - 48), 255 - f * (255 - 160))
            y, x = top + i * cell, margin + j * cell
            img[y:y + cell - 1, x:x + cell - 1] = np.array(c, np.uint8)
            if f >= 0.01:
                s = f"{round(100 * f)}"
                ink = (255, 255, 255) if f > 0.5 else (0, 0, 0)
                text(img, x + (cell - 6 * len(s)) // 2, y + (cell - 7) // 2, s, ink)
    return write_png(path, img)
