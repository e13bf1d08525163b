"""Synthetic pulse trains for the detector's tests and bench: a pad other than the simulator's.

The simulator (:mod:`bioai2d.sensor.simulator`) renders the tribo pulses of
its own hair model, which fire at most ~18 times a second. A detector tuned
on it alone can fail on a pad whose pulses differ, so the dense-train tests
and ``bench pareto``'s detector section score it on trains rendered here
instead: a regular train (with jitter) of one pulse shape at a given rate,
either one polarity or alternating from hair to hair, with log-normal
amplitudes and a random split over the four electrodes per pulse, and
optionally a second contact whose pulses follow each first-contact pulse
after ``overlap_ms`` with a split of its own (two fingers out of step), and
optionally ``warm_s`` of sparse pulses (8 a second) of the same shape first:
a pad touched before, whose pulse shape a detector has had the chance to
learn (scoring counts the train after them only).

Conventions (the ones the issue's targets are stated in):

* ``width_ms`` is the pulse's full width at half maximum, of its envelope
  (|pulse|): a Gaussian of sigma s has FWHM 2.355 s; the derivative of a
  Gaussian (``dog``) 3.86 s; the Ricker (``ricker``) 2.42 s;
* ``snr`` is the median pulse peak on the channels' sum after the band-pass,
  over the band-passed noise's sigma on the sum (the detector's own view).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError

#: FWHM of |pulse| over its sigma, per family.
FWHM_PER_SIGMA = {"gauss": 2.3548, "dog": 3.8624, "ricker": 2.4201}
#: The pulses' amplitude scale on the sum (V), about the pad's mV.
SCALE = 1e-2


@dataclass(frozen=True)
class PulseTrain:
    """A rendered train: ``samples`` (n, 4) after the band-pass (or raw), the
    truth per pulse: ``t`` (s, the raw pulse's centre), ``amplitude`` (signed,
    relative), ``split`` (k, 4) the electrode fractions, ``contact`` (0 or 1)."""

    rate: float
    samples: np.ndarray
    t: np.ndarray
    amplitude: np.ndarray
    split: np.ndarray
    contact: np.ndarray
    start: float = 0.0  # s: where the train proper starts (after the warm-up pulses)


def unit_pulse(family: str, u: np.ndarray) -> np.ndarray:
    """The family's pulse at u = time / sigma (the detector's bank shapes), peak |value| 1."""
    from ..dsp.trains import raw_pulse

    _check_family(family)
    y = raw_pulse(family, u)
    return y / np.exp(-0.5) if family == "dog" else y  # -u e^(-u^2/2) peaks at e^(-1/2)


def _check_family(family: str) -> None:
    if family not in FWHM_PER_SIGMA:
        raise ConfigError(f"pulse train: unknown family {family!r} (gauss, dog or ricker)")


def render_train(rate_hz: float, width_ms: float, family: str = "dog", alternate: bool = True,
                 snr: float = 100.0, seconds: float = 3.0, seed: int = 0, overlap_ms: float | None = None,
                 fs: float = 10000.0, band: tuple[float, float] | None = (50.0, 600.0), order: int = 4,
                 lead_s: float = 0.3, jitter: float = 0.15, amp_sd: float = 0.3, warm_s: float = 0.0) -> PulseTrain:
    """A train of ``rate_hz`` pulses a second (see the module docstring)."""
    _check_family(family)
    if not (rate_hz > 0 and width_ms > 0 and snr > 0 and seconds > lead_s + 0.2):
        raise ConfigError("pulse train: rate, width and snr must be positive, seconds > lead + 0.2 s")
    rng = np.random.default_rng(seed)
    seconds = seconds + warm_s
    n = int(round(seconds * fs))
    period = 1.0 / rate_hz
    start = lead_s + warm_s
    t = start + np.arange(int((seconds - start - 0.2) / period)) * period
    t = np.sort(t + rng.uniform(-jitter, jitter, t.size) * period)
    if warm_s > 0:
        t = np.r_[lead_s + np.arange(0.0, warm_s - 0.06, 0.125), t]
    amp = np.exp(rng.normal(0.0, amp_sd, t.size))
    if alternate:
        amp = amp * np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0)
    split = rng.dirichlet([4.0, 4.0, 4.0, 4.0], t.size)
    contact = np.zeros(t.size, dtype=np.int64)
    if overlap_ms is not None:
        t2 = t + overlap_ms * 1e-3
        amp2 = np.exp(rng.normal(0.0, amp_sd, t.size)) * np.sign(amp)
        split2 = rng.dirichlet([4.0, 4.0, 4.0, 4.0], t.size)
        t = np.r_[t, t2]
        amp = np.r_[amp, amp2]
        split = np.r_[split, split2]
        contact = np.r_[contact, np.ones(t2.size, dtype=np.int64)]
        order_ = np.argsort(t, kind="stable")
        t, amp, split, contact = t[order_], amp[order_], split[order_], contact[order_]
    samples = _render(fs, n, t, amp, split, family, width_ms, snr, band, order, rng)
    return PulseTrain(fs, samples, t, amp, split, contact, start if warm_s > 0 else 0.0)


def _render(fs: float, n: int, t: np.ndarray, amp: np.ndarray, split: np.ndarray, family: str, width_ms: float,
            snr: float, band, order: int, rng: np.random.Generator) -> np.ndarray:
    """The pulses (centres ``t`` s, signed ``amp``, electrode ``split``) plus white
    noise, band-passed, the noise scaled to ``snr`` (module docstring), in V."""
    from ..dsp.bandpass import BandpassFilter

    sigma = width_ms / FWHM_PER_SIGMA[family] * 1e-3 * fs
    half = int(10 * sigma) + 10
    clean = np.zeros((n, 4))
    for ti, a, w in zip(t, amp, split):
        c = ti * fs
        k0 = int(c) - half
        lo, hi = max(0, k0), min(n, k0 + 2 * half)
        if hi <= lo:
            continue
        y = unit_pulse(family, (np.arange(lo, hi) - c) / sigma) * a
        clean[lo:hi] += np.outer(y, w)
    noise = rng.normal(0.0, 1.0, (n, 4))
    if band is not None:
        clean = BandpassFilter(fs, band[0], band[1], order).process(clean)
        noise = BandpassFilter(fs, band[0], band[1], order).process(noise)
    s = clean.sum(axis=1)
    pk = [np.abs(s[max(0, int(ti * fs) - 40): int(ti * fs) + 80]).max() / max(abs(a), 1e-12) for ti, a in zip(t, amp)]
    noise *= float(np.median(pk)) / snr / float(noise.sum(axis=1).std())
    return SCALE * (clean + noise)


@dataclass(frozen=True)
class Strokes:
    """Fingers stroking across a pad: ``samples`` and, per pulse, its centre ``t``
    (s), ``finger``, true position ``x``, ``y`` (mm), ``stroke`` (which stroke)."""

    rate: float
    samples: np.ndarray
    t: np.ndarray
    finger: np.ndarray
    x: np.ndarray
    y: np.ndarray
    stroke: np.ndarray


def render_strokes(film, speed: float, fingers: int = 1, spacing: float = 20.0, strokes: int = 8,
                   pitch: float = 2.0, width_ms: float = 1.0, family: str = "dog", snr: float = 100.0,
                   seed: int = 0, fs: float = 10000.0, band: tuple[float, float] | None = (50.0, 600.0),
                   order: int = 4, gap_s: float = 0.3) -> Strokes:
    """``strokes`` straight strokes at ``speed`` mm/s across ``film``'s pad, one or two
    fingers ``spacing`` mm apart (side by side, across the motion), each finger's
    hairs firing once per ``pitch`` mm at their own jittered times (so two fingers'
    pulses fall out of step), alternating polarity from hair to hair; the channel
    split of each pulse is the film's at the finger's position."""
    rng = np.random.default_rng(seed)
    W, H = film.width, film.height
    ts, fs_, xs, ys, ks, sg = [], [], [], [], [], []  # sg: the polarity alternates from hair to hair
    t0 = 0.3
    for k in range(strokes):
        ang = rng.uniform(0, 2 * np.pi)
        d = np.array([np.cos(ang), np.sin(ang)])
        nrm = np.array([-d[1], d[0]])
        length = 50.0
        c = np.array([W / 2, H / 2]) + rng.uniform(-10, 10, 2)
        dur = length / speed
        for f in range(fingers):
            off = (f - (fingers - 1) / 2) * spacing * nrm
            p0 = c - d * length / 2 + off
            n = int(length / pitch)
            phase = rng.uniform(0, 1)
            for j in range(n):
                u = (j + phase) / n
                t = t0 + u * dur + rng.uniform(-0.15, 0.15) * pitch / speed
                x, y = p0 + d * length * u
                ts.append(t), fs_.append(f), xs.append(x), ys.append(y), ks.append(k), sg.append(1.0 - 2.0 * (j % 2))
        t0 += dur + gap_s
    t = np.asarray(ts)
    order_ = np.argsort(t, kind="stable")
    t, fin, x, y, st, sign = (np.asarray(a)[order_] for a in (ts, fs_, xs, ys, ks, sg))
    x, y = np.clip(x, 1.0, W - 1.0), np.clip(y, 1.0, H - 1.0)
    split = film.split(x, y)
    amp = np.exp(rng.normal(0.0, 0.3, t.size)) * sign
    n = int(round((t0 + 0.2) * fs))
    samples = _render(fs, n, t, amp, split, family, width_ms, snr, band, order, rng)
    return Strokes(fs, samples, t, fin, x, y, st)


def score_events(train: PulseTrain, events, tol_ms: float = 1.5) -> dict[str, float]:
    """Recall, precision, amplitude RMS error (relative, after one gain) and
    split RMS error of a detector's ``events`` (SpikeEvent: peak index, fitted
    amplitudes) against the truth, matched one to one in time order after
    removing the median lag (an event is reported at the filtered pulse's peak,
    not its raw centre)."""
    index = np.array([e.index for e in events], dtype=float)
    fit_sum = np.array([sum(e.fit) for e in events])
    fit_split = np.array([np.asarray(e.fit) / sum(e.fit) for e in events]).reshape(-1, 4)
    keep = train.t >= train.start
    truth = train.t[keep] * train.rate
    amplitude, splits = train.amplitude[keep], train.split[keep]
    late = index >= train.start * train.rate - tol_ms * 1e-3 * train.rate
    got, fit_sum, fit_split = index[late], fit_sum[late], fit_split[late]
    out = {"recall": 0.0, "precision": 0.0, "amp_rms": float("nan"), "split_rms": float("nan"), "events": int(got.size)}
    if got.size == 0 or truth.size == 0:
        return out
    order_ = np.argsort(got, kind="stable")
    got, fit_sum, fit_split = got[order_], fit_sum[order_], fit_split[order_]
    lag = float(np.median([got[np.abs(got - x).argmin()] - x for x in truth]))
    tol = tol_ms * 1e-3 * train.rate
    used = np.zeros(got.size, bool)
    pairs = []
    for i, x in enumerate(truth + lag):
        j = int(np.searchsorted(got, x - tol))
        best = -1
        while j < got.size and got[j] <= x + tol:
            if not used[j] and (best < 0 or abs(got[j] - x) < abs(got[best] - x)):
                best = j
            j += 1
        if best >= 0:
            used[best] = True
            pairs.append((i, best))
    out["recall"] = len(pairs) / truth.size
    out["precision"] = len(pairs) / got.size
    if pairs:
        ti, gj = np.array(pairs).T
        ratio = fit_sum[gj] / amplitude[ti]
        gain = float(np.median(ratio))
        out["amp_rms"] = float(np.sqrt(np.mean((ratio / gain - 1.0) ** 2)))
        out["split_rms"] = float(np.sqrt(np.mean((fit_split[gj] - splits[ti]) ** 2)))
    return out
