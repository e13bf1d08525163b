"""A synthetic demo recording with known touches, built from the film model.

Nothing here is hand-typed sample data: a scripted session of touches (presses
at known positions in the pad's central region and a couple of strokes) is
turned into pulse trains (hairs firing), each pulse's current is split over
the four electrodes by :class:`bioai2d.sensor.film.Film`, and the electronics'
imperfections are added on top:

* white noise (``noise`` V rms per channel, independent),
* 50 Hz mains hum with its 3rd harmonic (nearly common-mode: similar
  amplitude and phase on all channels, as pick-up on the leads is),
* a slow baseline drift (sub-Hz) and a DC offset per channel.

Pulse model: a Ricker ("Mexican hat", second derivative of a Gaussian) current
pulse of width ``pulse_sigma`` (0.6 ms by default: a few ms in all). It has no
net charge and no first moment, so it does not excite the bandpass's 50 Hz
edge much (short ringing tail), and ~90 % of its energy lies in the seed's
50-600 Hz band; its central lobe is its one peak, so "the pulse's peak time"
is well defined. The peak current is ``force * volts_per_newton / r_ex``, so
the sum of the four electrode voltages at the peak is ``force *
volts_per_newton`` (0.1-1 V for the scripted forces, 0.3-1.5 N +-30 %).

Pulse timing: each touch fires a train at ``rate`` pulses/s (10-40/s, the
hairs' firing rate) as a renewal process with a dead time (a hair, like a
C-LTMR, does not refire at once): interval = dead time + Gamma(2) with the
remaining mean. Pulse peaks are put on the sample grid, so the truth times are
exact sample times. Each pulse fires at a point jittered around the finger's
position (the finger covers several hairs); the truth file records that exact
point.

Files: :meth:`DemoRecording.write` writes DESIGN.md's CSV interchange format
(``#`` comment lines, header ``t,v1,v2,v3,v4``, one row per sample) and a
sidecar ``<stem>.truth.csv`` with header ``t,x,y,force``: one row per pulse,
at its true peak time (s), position (mm) and force (N).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ConfigError
from .film import Film, get_film


@dataclass(frozen=True)
class Segment:
    """One scripted touch: a press (start == end) or a stroke (start -> end)."""

    kind: str  # "press" | "stroke"
    t_start: float  # s
    t_end: float  # s
    start: tuple[float, float]  # mm
    end: tuple[float, float]  # mm
    force: float  # N (mean per pulse)
    rate: float  # pulses/s

    def position(self, t):
        u = np.clip((np.asarray(t) - self.t_start) / max(self.t_end - self.t_start, 1e-12), 0, 1)
        return (
            self.start[0] + u * (self.end[0] - self.start[0]),
            self.start[1] + u * (self.end[1] - self.start[1]),
        )


# The session's script, in "touch units": (kind, duration s, start, end, force N, rate /s).
# Positions are in units of the pad (0..1), so the script fits any pad size, and
# all lie in the central region [0.35, 0.65]^2.
_SCRIPT = (
    ("press", 1.5, (0.50, 0.50), (0.50, 0.50), 0.8, 25.0),
    ("press", 1.5, (0.38, 0.38), (0.38, 0.38), 0.5, 15.0),
    ("press", 1.5, (0.62, 0.38), (0.62, 0.38), 1.2, 35.0),
    ("press", 1.5, (0.62, 0.62), (0.62, 0.62), 0.4, 12.0),
    ("press", 1.5, (0.38, 0.62), (0.38, 0.62), 1.5, 40.0),
    ("stroke", 2.0, (0.35, 0.50), (0.65, 0.50), 0.7, 30.0),
    ("press", 1.5, (0.45, 0.56), (0.45, 0.56), 0.3, 10.0),
    ("stroke", 2.0, (0.50, 0.35), (0.50, 0.65), 0.9, 30.0),
    ("press", 1.5, (0.56, 0.44), (0.56, 0.44), 1.0, 20.0),
)


@dataclass
class DemoRecording:
    """Samples ``(n, 4)`` in volts at ``rate`` Hz, and the ground truth per pulse."""

    samples: np.ndarray
    rate: float
    truth_t: np.ndarray  # s, true peak time of each pulse
    truth_x: np.ndarray  # mm
    truth_y: np.ndarray  # mm
    truth_force: np.ndarray  # N
    segments: list[Segment] = field(default_factory=list)
    seed: int = 0
    width: float = 100.0
    height: float = 100.0

    @property
    def truth_index(self) -> np.ndarray:
        """True peak sample index of each pulse."""
        return np.rint(self.truth_t * self.rate).astype(np.int64)

    @property
    def duration(self) -> float:
        return self.samples.shape[0] / self.rate

    def truth_path(self, path: str | Path) -> Path:
        p = Path(path)
        return p.with_name(p.stem + ".truth.csv")

    def write(self, path: str | Path) -> tuple[Path, Path]:
        """Write ``path`` (CSV interchange) and ``<stem>.truth.csv``; return both paths."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        n = self.samples.shape[0]
        # enough decimals that t rounds to within 1e-3 of a sample period, so the
        # file parses back as a uniform rate (10 kHz -> 7 decimals, exact)
        dec = max(6, math.ceil(math.log10(500.0 * self.rate)))
        t = np.arange(n) / self.rate
        header = "\n".join(
            [
                "# bioai2d demo recording (synthetic: film model + pulse model)",
                f"# rate={self.rate:g} Hz, samples={n}, duration={self.duration:g} s, seed={self.seed}",
                f"# pad={self.width:g}x{self.height:g} mm, pulses={self.truth_t.size}, "
                f"truth={self.truth_path(path).name}",
                "# generated by bioai2d.sensor.demo_recording (scripts/make_demo_recording.py)",
                "t,v1,v2,v3,v4",
            ]
        )
        fmt = f"%.{dec}f,%.7g,%.7g,%.7g,%.7g"
        np.savetxt(path, np.column_stack([t, self.samples]), fmt=fmt, header=header, comments="")
        tp = self.truth_path(path)
        np.savetxt(
            tp,
            np.column_stack([self.truth_t, self.truth_x, self.truth_y, self.truth_force]),
            fmt=f"%.{dec}f,%.4f,%.4f,%.5f",
            header="t,x,y,force",
            comments="",
        )
        return path, tp


def ricker(t: np.ndarray, sigma: float) -> np.ndarray:
    """Unit-peak Mexican-hat pulse centred at t = 0."""
    u = (np.asarray(t) / sigma) ** 2
    return (1.0 - u) * np.exp(-0.5 * u)


def _script(duration: float, width: float, height: float, start: float, gap: float) -> list[Segment]:
    segs: list[Segment] = []
    t = start
    i = 0
    while True:
        kind, dur, a, b, force, rate = _SCRIPT[i % len(_SCRIPT)]
        if t + dur > duration - 0.05:
            break
        p0 = (a[0] * width, a[1] * height)
        p1 = (b[0] * width, b[1] * height)
        segs.append(Segment(kind, t, t + dur, p0, p1, force, rate))
        t += dur + gap
        i += 1
    return segs


def generate(
    duration: float = 20.0,
    rate: float = 10000.0,
    seed: int = 0,
    *,
    film: Film | None = None,
    noise: float = 1e-3,
    hum: float = 2e-3,
    hum_harmonic: float = 0.6e-3,
    mains: float = 50.0,
    drift: float = 20e-3,
    offset: float = 0.3,
    pulse_sigma: float = 0.6e-3,
    volts_per_newton: float = 0.5,
    dead_time: float = 0.015,
    jitter: float = 1.0,
    start: float = 0.6,
    gap: float = 0.5,
) -> DemoRecording:
    """Generate the scripted demo session (deterministic for a ``seed``).

    ``start`` leaves the detector its noise warm-up before the first touch;
    ``gap`` is the quiet time between touches. The recording has 4 channels.
    """
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError(f"demo recording: duration must be positive, got {duration!r}")
    if not (math.isfinite(rate) and rate >= 2000):
        raise ConfigError(f"demo recording: rate must be >= 2000 Hz (the pulses need it), got {rate!r}")
    film = film if film is not None else get_film()
    W, H = film.width, film.height
    rng = np.random.default_rng(seed)
    n = int(round(duration * rate))
    tt = np.arange(n) / rate

    # --- pulse trains ------------------------------------------------------
    segs = _script(duration, W, H, start, gap)
    idx_l, x_l, y_l, f_l = [], [], [], []
    dead = int(round(dead_time * rate))
    for seg in segs:
        mean_int = 1.0 / seg.rate
        k0 = int(math.ceil(seg.t_start * rate))
        k1 = int(math.floor(seg.t_end * rate))
        m = int(2 + 2 * (seg.t_end - seg.t_start) * seg.rate)
        # renewal process: dead time + Gamma(2) with the remaining mean
        ints = dead + np.rint(rng.gamma(2.0, (mean_int - dead_time) / 2.0, m) * rate).astype(np.int64)
        first = k0 + int(np.rint(rng.uniform(0, mean_int) * rate))
        ks = first + np.concatenate(([0], np.cumsum(ints[:-1])))
        ks = ks[ks <= k1]
        px, py = seg.position(ks / rate)
        px = np.clip(px + rng.normal(0, jitter, ks.size), 0.3 * W, 0.7 * W)
        py = np.clip(py + rng.normal(0, jitter, ks.size), 0.3 * H, 0.7 * H)
        force = seg.force * np.clip(rng.normal(1.0, 0.1, ks.size), 0.7, 1.3)
        idx_l.append(ks)
        x_l.append(px)
        y_l.append(py)
        f_l.append(force)
    cat = (lambda parts, dt: np.concatenate(parts) if parts else np.zeros(0, dt))
    kk = cat(idx_l, np.int64)
    px, py, pf = cat(x_l, float), cat(y_l, float), cat(f_l, float)
    sign = np.where(rng.random(kk.size) < 0.5, 1.0, -1.0)  # contact vs release polarity

    samples = np.zeros((n, 4))
    if kk.size:
        # the pulse's current (A): peak sum voltage = force * volts_per_newton
        current = sign * pf * volts_per_newton / film.r_ex
        volts = film.voltages(px, py, current)  # (m, 4) peak electrode voltages
        half = int(math.ceil(6 * pulse_sigma * rate))
        offs = np.arange(-half, half + 1)
        shape = ricker(offs / rate, pulse_sigma)  # pulses on the sample grid
        rows = kk[:, None] + offs[None, :]
        keep = (rows >= 0) & (rows < n)
        for ch in range(4):
            contrib = volts[:, ch : ch + 1] * shape[None, :]
            samples[:, ch] += np.bincount(rows[keep], weights=contrib[keep], minlength=n)

    # --- electronics -------------------------------------------------------
    samples += rng.normal(0.0, noise, (n, 4))
    ph0 = rng.uniform(0, 2 * np.pi)
    for ch in range(4):
        a1 = hum * rng.uniform(0.8, 1.2)
        a3 = hum_harmonic * rng.uniform(0.8, 1.2)
        ph = ph0 + rng.normal(0, 0.2)
        samples[:, ch] += a1 * np.sin(2 * np.pi * mains * tt + ph)
        samples[:, ch] += a3 * np.sin(2 * np.pi * 3 * mains * tt + 3 * ph + rng.normal(0, 0.3))
        f1, f2 = rng.uniform(0.05, 0.3, 2)
        samples[:, ch] += drift * (
            0.7 * np.sin(2 * np.pi * f1 * tt + rng.uniform(0, 2 * np.pi))
            + 0.3 * np.sin(2 * np.pi * f2 * tt + rng.uniform(0, 2 * np.pi))
        )
        samples[:, ch] += offset * rng.uniform(0.3, 1.5)

    return DemoRecording(
        samples=samples,
        rate=float(rate),
        truth_t=kk / rate,
        truth_x=px,
        truth_y=py,
        truth_force=pf,
        segments=segs,
        seed=seed,
        width=W,
        height=H,
    )
