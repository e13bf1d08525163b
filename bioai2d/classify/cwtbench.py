"""Measure the CWT candidates on the classifier's windows: ``python -m bioai2d.classify.cwtbench``.

For each of our FFT filter bank, PyWavelets (``pywt.cwt``, FFT and direct
convolution) and fCWT - those that are installed - the time per 1 s window
(2000 samples at 2 kHz, 32 scales 50-600 Hz, pooled to 64 columns, one
thread) and the error of the pooled magnitude image against the exact
zero-padded Morlet transform (:func:`~bioai2d.classify.cwt.reference_cwt`),
after fitting one gain per row (the libraries normalise their wavelets
differently; the classifier's log scaling makes a per-row gain irrelevant).
The wavelets are matched: Morlet of ``cycles`` = 5 (PyWavelets ``cmorB-1``
with B = 2 (5 / 2 pi)^2; fCWT ``Morlet(sigma)`` with the sigma that fits best).
docs/classifier.md records a run and the choice.
"""

from __future__ import annotations

import sys
import time
import types

import numpy as np

from .cwt import MorletBank, reference_cwt

FS, N, COLS, SCALES, CYCLES = 2000.0, 2000, 64, 32, 5.0


def windows(k: int = 20, seed: int = 0) -> list[np.ndarray]:
    """Pulse trains like the pad's: 8 ms-scale pulses of 0.1-3 mV at 80-500 Hz on 10 uV noise."""
    rng = np.random.default_rng(seed)
    t = np.arange(N) / FS
    out = []
    for _ in range(k):
        x = rng.normal(0, 1e-5, N)
        for t0 in rng.uniform(0.05, 0.95, 8):
            f = rng.uniform(80, 500)
            x += rng.uniform(1e-4, 3e-3) * np.exp(-0.5 * ((t - t0) / 8e-4) ** 2) * np.sin(2 * np.pi * f * (t - t0))
        out.append(x)
    return out


def candidates() -> dict:
    bank = MorletBank(N, FS, scales=SCALES, cols=COLS, cycles=CYCLES)
    edges = np.ceil(np.arange(COLS) * N / COLS).astype(int)

    def pool(W):
        return np.maximum.reduceat(np.abs(W), edges, axis=-1)

    out = {"fft filter bank (bioai2d)": bank.image}
    try:
        import pywt

        wav = f"cmor{2 * (CYCLES / (2 * np.pi)) ** 2:.4f}-1.0"
        scales = pywt.frequency2scale(wav, bank.freqs / FS)
        for method in ("fft", "conv"):
            out[f"PyWavelets {pywt.__version__} ({method})"] = (
                lambda x, m=method: pool(pywt.cwt(x, scales, wav, sampling_period=1 / FS, method=m)[0]))
    except ImportError:
        pass
    try:
        # fcwt's package imports matplotlib for a plotting helper: the transform does not need it
        if "matplotlib" not in sys.modules:
            sys.modules["matplotlib"] = types.ModuleType("matplotlib")
            sys.modules["matplotlib.pyplot"] = types.ModuleType("matplotlib.pyplot")
        from fcwt.fcwt import FCWT, FCWT_LOGSCALES, Morlet, Scales

        for sigma in (0.8,):
            morl = Morlet(sigma)
            sc = Scales(morl, FCWT_LOGSCALES, int(FS), 50, 600, SCALES)
            tf = FCWT(morl, 1, False, True)
            fr = np.zeros(SCALES, dtype="single")
            sc.getFrequencies(fr)
            buf = np.zeros((SCALES, N), dtype="csingle")

            # (its Python objects hold raw pointers to one another: keep the Morlet alive,
            # or the transform reads freed memory and crashes)
            def run(x, tf=tf, sc=sc, buf=buf, fr=fr, morl=morl):
                tf.cwt(x.astype(np.float32), sc, buf)
                return pool(buf if fr[0] > fr[-1] else buf[::-1])

            out[f"fCWT (Morlet {sigma})"] = run
    except Exception as exc:  # ImportError, or its C library (libfftw3f) missing
        print(f"fCWT not measured: {exc}", file=sys.stderr)
    return out


def rel_error(a: np.ndarray, r: np.ndarray) -> float:
    g = (a * r).sum(1, keepdims=True) / np.maximum((a * a).sum(1, keepdims=True), 1e-30)
    return float(np.sqrt(((g * a - r) ** 2).sum() / (r ** 2).sum()))


def main() -> int:
    xs = windows()
    freqs = MorletBank(N, FS, scales=SCALES, cols=COLS, cycles=CYCLES).freqs
    refs = [reference_cwt(x, FS, freqs, CYCLES, COLS) for x in xs]
    print("| transform | ms per window | relative L2 error |\n|---|---|---|")
    for name, fn in candidates().items():
        err = float(np.mean([rel_error(fn(x), r) for x, r in zip(xs, refs)]))
        t0, k = time.perf_counter(), 0
        while time.perf_counter() - t0 < 2.0:
            fn(xs[k % len(xs)])
            k += 1
        print(f"| {name} | {(time.perf_counter() - t0) / k * 1e3:.3f} | {err:.4f} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
