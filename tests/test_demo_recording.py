"""Demo recording: determinism, physics it is built from, file format, and the
whole first signal path (bandpass -> spikes -> locator) against its truth."""

from __future__ import annotations

import functools
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bioai2d.dsp.ratio import RatioMap
from bioai2d.messages import SampleBlock
from bioai2d.sensor.demo_recording import generate
from bioai2d.sensor.film import get_film
from bioai2d.stage import StageContext
from bioai2d_plugins.bandpass import Bandpass
from bioai2d_plugins.locator import Locator
from bioai2d_plugins.spikes import SpikeDetector

from pulse_match import filter_lag, match

ROOT = Path(__file__).resolve().parents[1]




@functools.lru_cache(maxsize=1)
def _demo():
    return generate()


def test_deterministic_and_seeded():
    a, b, c = _demo(), generate(seed=0), generate(seed=1)
    assert np.array_equal(a.samples, b.samples) and np.array_equal(a.truth_t, b.truth_t)
    assert not np.array_equal(a.samples, c.samples)


def test_shape_rate_and_script():
    rec = _demo()
    assert rec.samples.shape == (200000, 4) and rec.rate == 10000.0 and rec.duration == 20.0
    assert np.all(np.isfinite(rec.samples))
    kinds = [s.kind for s in rec.segments]
    assert kinds.count("stroke") >= 1 and kinds.count("press") >= 4
    # central region, within the pad
    assert np.all((rec.truth_x >= 30) & (rec.truth_x <= 70) & (rec.truth_y >= 30) & (rec.truth_y <= 70))
    ti = rec.truth_index
    assert np.all(np.diff(ti) >= int(0.015 * rec.rate))  # hairs' dead time
    for s in rec.segments:  # each touch fires at roughly its scripted rate (10-40 /s)
        k = np.sum((rec.truth_t >= s.t_start) & (rec.truth_t <= s.t_end))
        assert 10 <= s.rate <= 40
        assert 0.5 * s.rate * (s.t_end - s.t_start) <= k <= 1.5 * s.rate * (s.t_end - s.t_start)
    assert rec.truth_t[0] > 0.5  # leaves the detector its noise warm-up


def test_pulses_are_split_by_the_film_model():
    clean = generate(noise=0, hum=0, hum_harmonic=0, drift=0, offset=0)
    rec = _demo()
    assert np.array_equal(clean.truth_t, rec.truth_t)
    v = clean.samples[clean.truth_index]  # peak electrode voltages
    s = v.sum(axis=1)
    # the peak sum is force * 0.5 V/N: 0.1 .. 1 V across 1 MOhm
    assert np.allclose(np.abs(s), clean.truth_force * 0.5, rtol=1e-9)
    assert np.all((np.abs(s) > 0.1) & (np.abs(s) < 1.0))
    assert {1.0, -1.0} == set(np.sign(s))  # both polarities
    shares = v / s[:, None]
    assert np.allclose(shares, get_film().split(clean.truth_x, clean.truth_y), atol=1e-9)


def test_noise_hum_drift_offset_present():
    rec = _demo()
    quiet = rec.samples[: int(0.5 * rec.rate)]
    assert np.all(np.abs(quiet.mean(axis=0)) > 0.05)  # DC offset
    spec = np.abs(np.fft.rfft(quiet - quiet.mean(axis=0), axis=0))
    f = np.fft.rfftfreq(quiet.shape[0], 1 / rec.rate)
    for hz in (50, 150):
        assert np.all(spec[np.argmin(np.abs(f - hz))] > 10 * np.median(spec, axis=0))
    hp = np.diff(quiet, axis=0) / np.sqrt(2)  # white noise dominates differences
    assert np.allclose(hp.std(axis=0), 1e-3, rtol=0.2)


def test_generation_is_fast():
    t0 = time.perf_counter()
    generate(seed=3)
    assert time.perf_counter() - t0 < 3.0


def test_write_interchange_csv_and_truth(tmp_path):
    rec = generate(duration=3.0, seed=4)
    assert rec.truth_t.size > 10
    csv, truth = rec.write(tmp_path / "sub" / "demo.csv")
    assert truth == tmp_path / "sub" / "demo.truth.csv"
    lines = csv.read_text().splitlines()
    comments = [ln for ln in lines if ln.startswith("#")]
    body = [ln for ln in lines if not ln.startswith("#")]
    assert comments and body[0] == "t,v1,v2,v3,v4"
    data = np.genfromtxt(csv, delimiter=",", comments="#", skip_header=len(comments) + 1)
    assert data.shape == (rec.samples.shape[0], 5)
    dt = np.diff(data[:, 0])
    assert np.allclose(dt, 1 / rec.rate, rtol=0, atol=1e-3 / rec.rate)  # uniform
    assert np.allclose(data[:, 1:], rec.samples, rtol=1e-6, atol=1e-9)
    tl = truth.read_text().splitlines()
    assert tl[0] == "t,x,y,force"
    tr = np.loadtxt(truth, delimiter=",", skiprows=1, ndmin=2)
    assert tr.shape == (rec.truth_t.size, 4)
    assert np.allclose(tr[:, 0], rec.truth_t, atol=1e-6)
    assert np.allclose(tr[:, 1], rec.truth_x, atol=1e-4) and np.allclose(tr[:, 3], rec.truth_force, atol=1e-5)


def test_script_writes_the_files(tmp_path):
    out = tmp_path / "d" / "x.csv"
    r = subprocess.run(
        [sys.executable, str(ROOT / "scripts" / "make_demo_recording.py"), "--out", str(out),
         "--duration", "1.5", "--seed", "2"],
        capture_output=True, text=True, timeout=60,
    )
    assert r.returncode == 0, r.stderr
    assert out.exists() and (tmp_path / "d" / "x.truth.csv").exists()
    data = np.genfromtxt(out, delimiter=",", comments="#", skip_header=5)
    assert np.allclose(data[:, 1:], generate(duration=1.5, seed=2).samples, rtol=1e-6, atol=1e-9)


# ------------------------------------------------------- the whole signal path
@functools.lru_cache(maxsize=1)
def _touches():
    rec = _demo()
    ctx = StageContext(node="x")
    bp = Bandpass(Bandpass.Params(), ctx)
    det = SpikeDetector(SpikeDetector.Params(), ctx)
    loc = Locator(Locator.Params(method="ratio"), ctx)  # (this test is about the ratio map)
    touches = []
    blk = 512
    for i in range(0, rec.samples.shape[0], blk):
        for _, f in bp.process("samples", SampleBlock(index=i, rate=rec.rate, data=rec.samples[i : i + blk])):
            for _, s in det.process("samples", f):
                touches += [t for _, t in loc.process("spike", s)]
    for _, s in det.flush():
        touches += [t for _, t in loc.process("spike", s)]
    return rec, touches


def test_locator_on_the_demo_touches():
    """Touch error on the demo's central touches, and why it is what it is.

    The centre-line ratio map is exact only on the centre lines; elsewhere
    the per-axis inversion ignores the isolines' bending (Supp. Fig. 14). For the demo's touches (all in [30, 70]^2 mm)
    that known distortion, computed from the film model, is the bound on the
    error, up to the measurement noise. After removing the predicted
    distortion what is left must be noise of the size the locator reports.
    """
    rec, touches = _touches()
    film = get_film()
    amap = RatioMap.from_film(film)
    lag = filter_lag(rec)
    got = np.array([t.index for t in touches])
    pairs, recall, precision = match(rec.truth_index + lag, got, int(1.5e-3 * rec.rate))
    assert recall >= 0.98 and precision >= 0.98
    k = np.array([p[0] for p in pairs])
    j = np.array([p[1] for p in pairs])
    tx, ty = rec.truth_x[k], rec.truth_y[k]
    ex = np.array([touches[i].x for i in j])
    ey = np.array([touches[i].y for i in j])
    sig = np.array([touches[i].sigma for i in j])
    err = np.hypot(ex - tx, ey - ty)
    # what the ratio map does to a noise-free pulse at the true point
    px, py = amap.to_mm(*film.ratios(tx, ty))
    distortion = np.hypot(px - tx, py - ty)
    resid = np.hypot(ex - px, ey - py)
    g = np.linspace(30, 70, 41)
    X, Y = np.meshgrid(g, g)
    mx, my = amap.to_mm(*film.ratios(X, Y))
    bound = np.hypot(mx - X, my - Y).max()  # worst distortion over the central square
    rmse = np.sqrt(np.mean(err**2))
    print(f"demo locator: {err.size} touches, RMSE {rmse:.2f} mm (max {err.max():.2f}), "
          f"predicted-distortion RMSE {np.sqrt(np.mean(distortion**2)):.2f} mm, bound {bound:.1f} mm, "
          f"noise residual RMSE {np.sqrt(np.mean(resid**2)):.2f} mm, median sigma {np.median(sig):.2f} mm")
    assert np.all(err <= distortion + 5 * sig)  # known distortion + noise, per touch
    assert rmse < bound
    # the residual is the noise the locator reports (sigma is the RMS per axis,
    # from each pulse's matched-filter amplitude noise; it varies with the SNR,
    # so compare RMS with RMS)
    assert np.sqrt(np.mean(resid**2)) / np.sqrt(2) < 1.15 * np.sqrt(np.mean(sig**2))
    assert np.median(resid) < 2.0
    # presses: the median of a touch's estimates is close to the predicted point
    for s in rec.segments:
        if s.kind != "press":
            continue
        m = (rec.truth_t[k] >= s.t_start) & (rec.truth_t[k] <= s.t_end)
        pxs, pys = amap.to_mm(*film.ratios(*s.start))
        assert np.hypot(np.median(ex[m]) - pxs, np.median(ey[m]) - pys) < 2.0
    for t in touches:
        assert all(np.isfinite([t.x, t.y, t.force, t.sigma, t.snr])) and t.flags == ()
