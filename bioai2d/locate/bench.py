"""``bioai2d bench locate``: every locator method against the Cramér–Rao bound.

Simulated touches at the amplitude level, the issue's definition of SNR: a
touch at (x, y) gives ``a_k = A f_k(x, y) + n_k`` with ``f`` the film's split
(the simulator's own :meth:`~bioai2d.sensor.film.Film.split`), ``A = 1`` and
``n_k ~ N(0, sigma^2)``, ``SNR = A / sigma`` (the sum of the four amplitudes over
the per-channel noise). Positions: the centres of a ``grid x grid`` tiling of
the pad, ``trials`` pulses each, so every position has its own RMSE to set
against its own bound. Figures per method (and isoline table resolution):

* RMSE (radial, mm) and p95 error over the whole pad and over the interior
  [10, 90]^2 (where the scenes' gestures are; the rim is where the film
  resolves worst: flat ratios, Neumann edges);
* RMSE / CRLB: against the bound's RMS over the same positions (radial, the
  pulse size unknown); ``worst`` = the largest per-position ratio in the interior;
* effective pixels S / delta^2 (Supp. Table 1's figure of merit, S = W H,
  delta = the RMSE); the seed's pad: 3858;
* µs per spike: the stage's one-pulse path (plain Python), best of 3 runs.

Then a non-uniform film (the coffee-ring profile) located with the nominal
uniform model alone and with an empirical calibration (a 9 x 9 grid of
calibration touches, 8 pulses each at SNR 300, fitted by
:mod:`bioai2d.locate.calibration`); the bound is the true film's. Then
several pulses combined by the tracker: a held press (n pulses at one spot)
and strokes (one pulse per hair crossed), against the single-pulse bound.
Finally an end-to-end check through the simulator, bandpass and detector:
matched-filter versus peak-sample amplitudes.

Numbers vary by a few % between runs of different seeds (per-position RMSEs
from ``trials`` pulses have a relative standard error of ~1/sqrt(2 trials)).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..sensor.film import film_for_profile
from .calibration import Calibration, base_spec, point_fractions
from .methods import TouchLocator
from .model import model_for_film

PAD_AREA = 100.0 * 100.0


def _positions(W: float, H: float, grid: int):
    gx = (np.arange(grid) + 0.5) * W / grid
    gy = (np.arange(grid) + 0.5) * H / grid
    X, Y = np.meshgrid(gx, gy, indexing="ij")
    return X.ravel(), Y.ravel()


def _us_per_spike(loc: TouchLocator, a: np.ndarray, sigma: float, n: int = 600) -> float:
    rows = [tuple(r) for r in a[:n].tolist()]
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for r in rows:
            loc.locate_one(r, sigma)
        best = min(best, (time.perf_counter() - t0) / len(rows))
    return best * 1e6


def per_spike_speed(model, film, snrs, rng, n: int = 600, passes: int = 9) -> list[dict[str, float]]:
    """us per spike on the stage's one-pulse path for ratio, isoline, ml and bayes,
    timed interleaved on the same pulses (best of ``passes``), so that their
    ratios come from one run whatever else the machine is doing."""
    X, Y = _positions(model.width, model.height, 12)
    names = ("ratio", "isoline", "ml", "bayes")
    locs = {m: TouchLocator(model, m, table=128) for m in names}
    rows = []
    for snr in snrs:
        a = film.split(np.repeat(X, 5), np.repeat(Y, 5)) + rng.normal(0, 1 / snr, (X.size * 5, 4))
        pulses = [tuple(r) for r in a[rng.permutation(a.shape[0])[:n]].tolist()]
        best = dict.fromkeys(names, math.inf)
        for m in names:  # warm the caches (the isoline cells, the posterior tables)
            for r in pulses[:50]:
                locs[m].locate_one(r, 1 / snr)
        for _ in range(passes):
            for m in names:
                t0 = time.perf_counter()
                for r in pulses:
                    locs[m].locate_one(r, 1 / snr)
                best[m] = min(best[m], (time.perf_counter() - t0) / len(pulses) * 1e6)
        rows.append({"snr": snr, **best, "ml/isoline": best["ml"] / best["isoline"]})
    return rows


def evaluate(loc: TouchLocator, truth_film, crlb_model, snr: float, grid: int, trials: int,
             rng: np.random.Generator, timing: bool = True) -> dict[str, Any]:
    """One method at one SNR: the figures described in the module docstring."""
    W, H = truth_film.width, truth_film.height
    X, Y = _positions(W, H, grid)
    x = np.repeat(X, trials)
    y = np.repeat(Y, trials)
    sigma = 1.0 / snr
    a = truth_film.split(x, y) + rng.normal(0.0, sigma, (x.size, 4))
    t0 = time.perf_counter()
    res = loc.locate(a, sigma)
    batch_us = (time.perf_counter() - t0) / x.size * 1e6
    ok = res.ok
    err2 = np.where(ok, (res.x - x) ** 2 + (res.y - y) ** 2, np.nan)
    e2 = err2.reshape(-1, trials)
    c = crlb_model.crlb(X, Y, snr)
    crlb2 = c[:, 0, 0] + c[:, 1, 1]  # radial
    inner = (X >= 10) & (X <= 90) & (Y >= 10) & (Y <= 90)
    pos_rmse = np.sqrt(np.nanmean(e2, axis=1))

    def region(mask):
        e = e2[mask].ravel()
        e = e[np.isfinite(e)]
        rmse = math.sqrt(float(np.mean(e))) if e.size else math.inf
        bound = math.sqrt(float(np.mean(crlb2[mask])))
        return rmse, rmse / bound, float(np.percentile(np.sqrt(e), 95)) if e.size else math.inf, bound

    pad = region(np.ones(X.size, bool))
    inn = region(inner)
    ratio_pos = pos_rmse / np.sqrt(crlb2)
    # the yardstick for `worst`: an efficient, unbiased estimator (errors drawn
    # from N(0, CRLB) at each position, the same trials) shows this worst
    # per-position ratio from sampling alone
    Lc = np.linalg.cholesky(c + 1e-18 * np.eye(2))
    ref = np.einsum("pab,ptb->pta", Lc, np.random.default_rng(12345).normal(size=(X.size, trials, 2)))
    ref_pos = np.sqrt(np.mean(np.sum(ref * ref, axis=-1), axis=1) / crlb2)
    out = {
        "rmse": pad[0], "rmse_crlb": pad[1], "p95": pad[2], "crlb": pad[3], "pixels": PAD_AREA / pad[0] ** 2,
        "rmse_in": inn[0], "rmse_crlb_in": inn[1], "p95_in": inn[2], "crlb_in": inn[3],
        "pixels_in": PAD_AREA / inn[0] ** 2, "worst_in": float(np.nanmax(ratio_pos[inner])),
        "within_1p1_in": float(np.mean(ratio_pos[inner] <= 1.1)),
        "worst_ref_in": float(np.max(ref_pos[inner])), "within_1p1_ref_in": float(np.mean(ref_pos[inner] <= 1.1)),
        "dropped": float(1.0 - ok.mean()), "batch_us": batch_us,
        "pos_rmse": pos_rmse.reshape(grid, grid), "pos_crlb": np.sqrt(crlb2).reshape(grid, grid),
    }
    if timing:
        out["us"] = _us_per_spike(loc, a, sigma)
    return out


ROW = ("{method:<13s}{table:>6s}{snr:>6.0f} | {rmse:7.2f}{rmse_crlb:7.2f}{p95:7.2f}{pixels:8.0f} | "
       "{rmse_in:7.2f}{rmse_crlb_in:7.2f}{worst_in:7.2f}{worst_ref_in:6.2f}{p95_in:7.2f}{pixels_in:8.0f} |{us:8.1f}")
HEAD = (f"{'method':<13s}{'table':>6s}{'SNR':>6s} | {'RMSE':>7s}{'/CRLB':>7s}{'p95':>7s}{'pixels':>8s} | "
        f"{'RMSE':>7s}{'/CRLB':>7s}{'worst':>7s}{'(ref)':>6s}{'p95':>7s}{'pixels':>8s} |{'us/spk':>8s}")
HEAD0 = f"{'':<25s} | {'whole pad (mm)':<29s} | {'interior [10,90]^2 (mm)':<42s} |"


def _print_row(method: str, table: str, snr: float, r: dict[str, Any]) -> None:
    print(ROW.format(method=method, table=table, snr=snr, **{k: r.get(k, math.nan) for k in
                                                              ("rmse", "rmse_crlb", "p95", "pixels", "rmse_in",
                                                               "rmse_crlb_in", "worst_in", "worst_ref_in", "p95_in",
                                                               "pixels_in", "us")}))


def synthetic_calibration(truth_film, base_profile, grid: int = 9, pulses: int = 8, snr: float = 300.0,
                          margin: float = 3.0, seed: int = 1) -> Calibration:
    """What ``bioai2d calibrate`` measures at a grid of known points, simulated at the
    amplitude level: ``pulses`` pulses of SNR ``snr`` per point."""
    rng = np.random.default_rng(seed)
    g = np.linspace(margin, truth_film.width - margin, grid)
    X, Y = np.meshgrid(g, g, indexing="ij")
    X, Y = X.ravel(), Y.ravel()
    fr, se, n = [], [], []
    for x, y in zip(X, Y):
        a = truth_film.split(x, y)[None] + rng.normal(0.0, 1.0 / snr, (pulses, 4))
        m, s, k = point_fractions(a, 1.0 / snr)
        fr.append(m)
        se.append(s)
        n.append(k)
    return Calibration(base_spec(base_profile), X, Y, np.array(fr), np.array(se), np.array(n))


def _combined(model, film, snr: float, rng, n_pulses=(1, 4, 8, 16, 32), grid: int = 10, trials: int = 20,
              method: str = "ml", stack: bool = False):
    """Held presses: n pulses at one point through the tracker, its final position
    (``stack``: the tracker locates the held press's summed amplitudes)."""
    from .tracker import Tracker, TrackerConfig

    loc = TouchLocator(model, method)
    X, Y = _positions(film.width, film.height, grid)
    inner = (X >= 10) & (X <= 90) & (Y >= 10) & (Y <= 90)
    c = model.crlb(X, Y, snr)
    crlb2 = c[:, 0, 0] + c[:, 1, 1]
    rate = 10000.0
    out = {}
    for n in n_pulses:
        err2 = np.zeros((X.size, trials))
        for p, (x0, y0) in enumerate(zip(X, Y)):
            a = film.split(np.full(n * trials, x0), np.full(n * trials, y0)) + rng.normal(0, 1 / snr, (n * trials, 4))
            r = loc.locate(a, 1 / snr)
            for t in range(trials):
                tr = Tracker(TrackerConfig(min_hits=1, gap=10.0), locator=loc if stack else None)
                last = None
                for k in range(n):
                    i = t * n + k
                    ups, _ = tr.update(k * 400, rate, float(r.x[i]), float(r.y[i]),
                                       (float(r.vxx[i]), float(r.vxy[i]), float(r.vyy[i])), a[i], (1 / snr,) * 4)
                    if ups:
                        last = ups[-1]
                err2[p, t] = (last.x - x0) ** 2 + (last.y - y0) ** 2
        rm = math.sqrt(float(err2.mean()))
        rm_in = math.sqrt(float(err2[inner].mean()))
        out[n] = {"rmse": rm, "rmse_crlb1": rm / math.sqrt(float(crlb2.mean())), "pixels": PAD_AREA / rm ** 2,
                  "rmse_in": rm_in, "rmse_crlb1_in": rm_in / math.sqrt(float(crlb2[inner].mean())),
                  "pixels_in": PAD_AREA / rm_in ** 2}
    return out


def _strokes(model, film, snr: float, rng, speeds=(10.0, 20.0, 50.0, 100.0, 200.0), pitch: float = 2.0,
             accel=(500.0, 3000.0), method: str = "ml", stack: bool = False):
    """Strokes across the interior (one pulse per hair crossed): the tracker's
    position at each pulse (after the first 5) against the truth, and the
    single-pulse bound along the path."""
    from .tracker import Tracker, TrackerConfig

    loc = TouchLocator(model, method)
    rate = 10000.0
    lines = [((15.0, y), (85.0, y)) for y in (20.0, 35.0, 50.0, 65.0, 80.0)]
    lines += [((x, 15.0), (x, 85.0)) for x in (20.0, 35.0, 50.0, 65.0, 80.0)]
    out = {}
    for q in accel:
        for v in speeds:
            e2, b2, single = [], [], []
            for rep in range(4):
                for (x0, y0), (x1, y1) in lines:
                    L = math.hypot(x1 - x0, y1 - y0)
                    n = int(L / pitch)
                    u = np.arange(n) * pitch / L
                    xs, ys = x0 + u * (x1 - x0), y0 + u * (y1 - y0)
                    a = film.split(xs, ys) + rng.normal(0, 1 / snr, (n, 4))
                    r = loc.locate(a, 1 / snr)
                    c = model.crlb(xs, ys, snr)
                    tr = Tracker(TrackerConfig(accel=q, min_hits=1, gap=10.0), locator=loc if stack else None)
                    dt = pitch / v
                    for k in range(n):
                        ups, _ = tr.update(int(round(k * dt * rate)), rate, float(r.x[k]), float(r.y[k]),
                                           (float(r.vxx[k]), float(r.vxy[k]), float(r.vyy[k])), a[k], (1 / snr,) * 4)
                        if k >= 5 and ups:
                            t = ups[-1]
                            e2.append((t.x - xs[k]) ** 2 + (t.y - ys[k]) ** 2)
                            b2.append(c[k, 0, 0] + c[k, 1, 1])
                            single.append((r.x[k] - xs[k]) ** 2 + (r.y[k] - ys[k]) ** 2)
            rm = math.sqrt(float(np.mean(e2)))
            out[(q, v)] = {"rmse": rm, "rmse_crlb1": rm / math.sqrt(float(np.mean(b2))),
                           "single": math.sqrt(float(np.mean(single))), "pixels": PAD_AREA / rm ** 2}
    return out


def _circles(model, film, snr: float, rng, speeds=(10.0, 50.0, 100.0, 200.0), radius: float = 25.0,
             pitch: float = 2.0, method: str = "ml"):
    """Circular strokes about the centre (they turn all the time: the test of a
    smooth-motion model's lag), scored like :func:`_strokes`."""
    from .tracker import Tracker, TrackerConfig

    loc = TouchLocator(model, method)
    rate = 10000.0
    out = {}
    for v in speeds:
        e2, b2, single = [], [], []
        for rep in range(6):
            n = int(2 * math.pi * radius / pitch)
            u = np.arange(n) / n * 2 * math.pi + rep
            xs, ys = 50.0 + radius * np.cos(u), 50.0 + radius * np.sin(u)
            r = loc.locate(film.split(xs, ys) + rng.normal(0, 1 / snr, (n, 4)), 1 / snr)
            c = model.crlb(xs, ys, snr)
            tr = Tracker(TrackerConfig(min_hits=1, gap=10.0))
            dt = pitch / v
            for k in range(n):
                ups, _ = tr.update(int(round(k * dt * rate)), rate, float(r.x[k]), float(r.y[k]),
                                   (float(r.vxx[k]), float(r.vxy[k]), float(r.vyy[k])))
                if k >= 5 and ups:
                    t = ups[-1]
                    e2.append((t.x - xs[k]) ** 2 + (t.y - ys[k]) ** 2)
                    b2.append(c[k, 0, 0] + c[k, 1, 1])
                    single.append((r.x[k] - xs[k]) ** 2 + (r.y[k] - ys[k]) ** 2)
        rm = math.sqrt(float(np.mean(e2)))
        out[v] = {"rmse": rm, "rmse_crlb1": rm / math.sqrt(float(np.mean(b2))),
                  "single": math.sqrt(float(np.mean(single)))}
    return out


def finger_pulses(loc: TouchLocator, film, paths, speed: float, snr: float, pitch: float, rng, rate: float):
    """Fingers moving at ``speed`` along ``paths`` (callables u -> (x, y)), one pulse per
    ``pitch`` mm each at a random phase, the hairs firing at jittered times around the
    crossing of their cell: the pulses ``(index, finger, x, y)`` in time order, and
    ``loc``'s estimates of them (amplitudes with noise at ``snr``)."""
    pulses = []
    for f, path in enumerate(paths):
        length = math.hypot(*np.subtract(path(1.0), path(0.0)))
        n = int(length / pitch)
        t0 = rng.uniform(0, pitch / speed)
        for k in range(n):
            t = t0 + k / n * length / speed + rng.uniform(-0.2, 0.2) * pitch / speed
            pulses.append((int(round(t * rate)), f, *path(k / n)))
    pulses.sort()
    xy = np.array([(x, y) for _, _, x, y in pulses])
    return pulses, loc.locate(film.split(xy[:, 0], xy[:, 1]) + rng.normal(0, 1 / snr, (len(pulses), 4)), 1 / snr)


def _crossings(model, film, snr: float, seeds: int = 20, speed: float = 80.0, pitch: float = 2.0) -> int:
    """Two fingers crossing in an X (one pulse per 2 mm hair each, random phases):
    in how many of ``seeds`` runs do they swap ids (away from the crossing point)?"""
    from .tracker import Tracker, TrackerConfig

    loc = TouchLocator(model, "ml")
    rate = 10000.0
    paths = [lambda u: (15 + 70 * u, 20 + 60 * u), lambda u: (15 + 70 * u, 80 - 60 * u)]
    swaps = 0
    for seed in range(seeds):
        pulses, r = finger_pulses(loc, film, paths, speed, snr, pitch, np.random.default_rng(seed), rate)
        tr = Tracker(TrackerConfig())
        ids: dict[int, set[int]] = {0: set(), 1: set()}
        for k, (i, f, x, y) in enumerate(pulses):
            cov = (float(r.vxx[k]), float(r.vxy[k]), float(r.vyy[k]))
            ups, _ = tr.update(i, rate, float(r.x[k]), float(r.y[k]), cov)
            live = [u for u in ups if not u.ended]
            if live and math.hypot(x - 50, y - 50) > 6:
                ids[f].add(live[-1].id)
        swaps += len(ids[0]) != 1 or len(ids[1]) != 1 or ids[0] == ids[1]
    return swaps


def _end_to_end(duration: float = 12.0, seed: int = 5) -> dict[str, Any]:
    """Simulator -> bandpass -> detector -> ml: matched-filter vs peak amplitudes."""
    from ..dsp.bandpass import BandpassFilter
    from ..dsp.spikes import DetectorConfig, SpikeDetector
    from ..sensor.profile import default_profile
    from ..sensor.scenario import scenario_from_data
    from ..sensor.simulator import simulate

    class _Lines:
        def line(self, loc):
            return 0

    sc = scenario_from_data({"version": 1, "seed": seed, "region": [10, 10, 90, 90], "session": [
        {"rest": 0.5}, {"gesture": "stroke", "emotion": "neutral", "duration": duration / 2},
        {"gesture": "tickle", "emotion": "neutral", "duration": duration / 4},
        {"gesture": "push", "emotion": "neutral", "duration": duration / 4}]}, file="<bench>", lines=_Lines())
    prof = default_profile()
    rec = simulate(prof, sc)
    film = film_for_profile(prof)
    loc = TouchLocator(model_for_film(film), "ml")
    y = BandpassFilter(rec.rate, *prof.band, 4).process(rec.samples)
    det = SpikeDetector(DetectorConfig.from_ms(rec.rate, floor=2e-5))
    ev = []
    for i in range(0, y.shape[0], 1000):
        ev += det.step(i, y[i:i + 1000])
    ev += det.flush()
    tt = np.rint(rec.pulses.t * rec.rate).astype(int)
    frac = film.split(rec.pulses.x, rec.pulses.y)
    rows = {"fit": [], "peak": []}
    fe = {"fit": [], "peak": []}
    snrs = []
    for e in ev:
        d = np.abs(tt - e.index)
        k = int(np.argmin(d))
        near = np.partition(d, 1)[1] if d.size > 1 else 10 ** 9
        if d[k] > 20 or near < 100 or e.misfit > 3:  # one isolated pulse, matched to its truth
            continue
        snrs.append(e.pulse_snr)
        for kind, amps, noise in (("fit", e.fit, e.fit_noise), ("peak", e.amplitudes, e.channel_noise)):
            a = np.asarray(amps)
            est = loc.locate_one(a, noise)
            fe[kind].append(a / a.sum() - frac[k])
            if est.ok:
                rows[kind].append((est.x - rec.pulses.x[k]) ** 2 + (est.y - rec.pulses.y[k]) ** 2)
    out = {"pulses": int(len(rec.pulses)), "spikes": len(ev), "used": len(snrs),
           "pulse_snr_median": float(np.median(snrs)) if snrs else math.nan}
    for kind in rows:
        out[f"{kind}_rmse"] = math.sqrt(float(np.mean(rows[kind]))) if rows[kind] else math.nan
        out[f"{kind}_fraction_rms"] = float(np.sqrt(np.mean(np.square(fe[kind])))) if fe[kind] else math.nan
    return out


def bench_locate(snrs=(30.0, 100.0, 300.0, 1000.0, 3000.0), tables=(32, 64, 128, 256), grid: int = 12,
                 trials: int = 200, png: str | Path | None = "locate_error.png", seed: int = 0,
                 sections: str = "speed,uniform,nonuniform,combined,e2e") -> dict[str, Any]:
    from ..sensor.profile import default_profile, load_profile, DEFAULT_PROFILE_PATH

    rng = np.random.default_rng(seed)
    want = set(sections.split(","))
    prof = default_profile()
    film = film_for_profile(prof)
    model = model_for_film(film)
    results: dict[str, Any] = {}
    methods: list[tuple[str, str, TouchLocator]] = [
        ("ratio", "-", TouchLocator(model, "ratio")),
        ("ratio_approx", "-", TouchLocator(model, "ratio_approx", film=film)),
        ("ratio3", "-", TouchLocator(model, "ratio3")),
    ]
    methods += [("isoline", str(t), TouchLocator(model, "isoline", table=t)) for t in tables]
    methods += [("ml", "128", TouchLocator(model, "ml", table=128)),
                ("bayes", "128", TouchLocator(model, "bayes", table=128))]
    maps = {}
    if "speed" in want:
        rows = per_spike_speed(model, film, [v for v in snrs if v >= 300] or list(snrs), rng)
        results["speed"] = rows
        print("per-spike speed, one-pulse path (us, best of 9 interleaved passes over 600 pulses):")
        print("    SNR   ratio  isoline       ml    bayes  ml/isoline")
        for r in rows:
            print(f"  {r['snr']:5.0f}  {r['ratio']:6.1f}  {r['isoline']:7.1f}  {r['ml']:7.1f}  {r['bayes']:7.1f}"
                  f"  {r['ml/isoline']:9.1f}x")
    if "uniform" in want:
        print(f"bench locate: uniform film ({prof.name} profile), {grid}x{grid} positions x {trials} pulses, "
              "SNR = sum of amplitudes / per-channel sigma")
        print(HEAD0)
        print(HEAD)
        for snr in snrs:
            for name, table, loc in methods:
                r = evaluate(loc, film, model, snr, grid, trials, rng)
                results[("uniform", name, table, snr)] = r
                _print_row(name, table, snr, r)
                if snr == 300.0 and name in ("ml", "isoline", "bayes") and (table in ("128", "-") or name not in maps):
                    maps[name] = r
            print()
        ml = [results[("uniform", "ml", "128", s)] for s in snrs if s >= 300]
        by = [results[("uniform", "bayes", "128", s)] for s in snrs if s >= 300]
        # isoline at 128 (the stage's default table) if benched, else the finest table asked for
        iso_t = "128" if ("uniform", "isoline", "128", snrs[0]) in results else max(
            (t for (_, n, t, _) in results if n == "isoline"), key=int, default="128")
        iso = [results[("uniform", "isoline", iso_t, s)] for s in snrs if s >= 300]
        if ml:
            print("targets (uniform, interior; SNR >= 300):")
            for s, m_, b_, i_ in zip([s for s in snrs if s >= 300], ml, by, iso):
                print(f"  SNR {s:5.0f}: ml RMSE/CRLB {m_['rmse_crlb_in']:.3f} (worst position {m_['worst_in']:.2f}, "
                      f"{100 * m_['within_1p1_in']:.0f}% of positions within 1.1x); bayes {b_['rmse_crlb_in']:.3f} "
                      f"(worst {b_['worst_in']:.2f}, {100 * b_['within_1p1_in']:.0f}% within); an efficient "
                      f"estimator's sampling: worst {m_['worst_ref_in']:.2f}, {100 * m_['within_1p1_ref_in']:.0f}% "
                      f"within")
                print(f"  {'':11s}isoline/{iso_t} {i_['rmse_crlb_in']:.3f} (worst {i_['worst_in']:.2f}); per spike "
                      f"(us): isoline {i_['us']:.1f}, ml {m_['us']:.1f} ({m_['us'] / i_['us']:.1f}x), bayes "
                      f"{b_['us']:.1f} ({b_['us'] / i_['us']:.1f}x); batched: ml/isoline "
                      f"{m_['batch_us'] / i_['batch_us']:.1f}x, bayes/isoline {b_['batch_us'] / i_['batch_us']:.1f}x")
        print()
    if "nonuniform" in want:
        ring = load_profile(Path(DEFAULT_PROFILE_PATH).parent / "coffee_ring.yaml")
        true_film = film_for_profile(ring)
        true_model = model_for_film(true_film)
        cal = synthetic_calibration(true_film, prof)
        t0 = time.perf_counter()
        cal_model = cal.model(model)
        fit_s = time.perf_counter() - t0
        print(f"bench locate: non-uniform film (coffee_ring: rim x3, marangoni 0.25) - the nominal uniform model "
              f"alone vs an empirical calibration ({cal.x.size} points, 8 pulses each at SNR 300; fit "
              f"{fit_s * 1e3:.0f} ms, smoothing {cal.smoothing:g}); CRLB of the true film")
        print(HEAD0)
        print(HEAD.replace("table", " film"))
        for snr in [s for s in snrs if s in (100.0, 300.0, 1000.0)] or list(snrs):
            # the locator's model: the nominal film alone, calibrated, or (the reference) the true film
            for label, mdl in (("alone", model), ("calib", cal_model), ("truth", true_model)):
                for name in ("ratio", "ratio3", "isoline", "ml", "bayes"):
                    if name == "bayes" and label == "alone":
                        continue
                    loc = TouchLocator(mdl, name, table=128)
                    r = evaluate(loc, true_film, true_model, snr, grid, max(trials // 2, 20), rng, timing=False)
                    results[("nonuniform", label, name, snr)] = r
                    _print_row(f"{name}", label, snr, r)
                    if snr == 300.0 and name == "bayes" and label == "calib":
                        maps["bayes_cal"] = r
            print()
    if "combined" in want:
        print("bench locate: several pulses combined by the tracker (uniform film, SNR 300; CRLB1 = the "
              "single-pulse bound at the same positions; pixels = 1e4 mm^2 / RMSE^2)")
        for meth, stack in (("ml", False), ("bayes", False), ("bayes", True)):
            comb = _combined(model, film, 300.0, rng, method=meth, stack=stack,
                             n_pulses=(1, 4, 8, 16, 32, 64) if stack else (1, 4, 8, 16, 32))
            results[("held", meth, stack)] = comb
            label = f"{meth} touches" + (", stacked" if stack else ", IMM   ")
            print(f"  held press, {label}: {'n':>4s} {'RMSE':>7s} {'/CRLB1':>7s} {'pixels':>8s} | interior "
                  f"{'RMSE':>7s} {'/CRLB1':>7s} {'pixels':>8s}")
            for n, r in comb.items():
                print(f"  {'':37s}{n:4d} {r['rmse']:7.2f} {r['rmse_crlb1']:7.2f} {r['pixels']:8.0f} |          "
                      f"{r['rmse_in']:7.2f} {r['rmse_crlb1_in']:7.2f} {r['pixels_in']:8.0f}")
        for meth in ("ml", "bayes"):
            st = _strokes(model, film, 300.0, rng, method=meth)
            results[("strokes", meth)] = st
            print(f"  straight strokes in [15,85]^2 ({meth} touches, a pulse per 2 mm hair): {'accel':>6s} {'speed':>6s} "
                  f"{'RMSE':>7s} {'/CRLB1':>7s} {'single':>7s} {'pixels':>8s}")
            for (q, v), r in st.items():
                print(f"  {'':61s}{q:6.0f} {v:6.0f} {r['rmse']:7.2f} {r['rmse_crlb1']:7.2f} {r['single']:7.2f} "
                      f"{r['pixels']:8.0f}")
        ci = _circles(model, film, 300.0, rng)
        results["circles"] = ci
        print(f"  circles of radius 25 mm about the centre (ml touches): {'speed':>6s} {'RMSE':>7s} {'/CRLB1':>7s} "
              f"{'single':>7s}   (centripetal accel v^2/25)")
        for v, r in ci.items():
            print(f"  {'':55s}{v:6.0f} {r['rmse']:7.2f} {r['rmse_crlb1']:7.2f} {r['single']:7.2f}")
        for snr_c in (300.0, 1000.0):
            sw = _crossings(model, film, snr_c)
            results[("crossing", snr_c)] = sw
            print(f"  two fingers crossing in an X at 80 mm/s, SNR {snr_c:.0f}: ids swapped in {sw} of 20 runs")
        print()
    if "e2e" in want:
        e = _end_to_end()
        results["e2e"] = e
        print("bench locate: end to end (simulator -> bandpass -> detector -> ml), isolated pulses only")
        print(f"  {e['pulses']} true pulses, {e['spikes']} spikes, {e['used']} isolated and matched; median pulse "
              f"SNR {e['pulse_snr_median']:.0f}")
        print(f"  amplitudes from the matched filter: fraction error RMS {e['fit_fraction_rms']:.5f}, position RMSE "
              f"{e['fit_rmse']:.2f} mm")
        print(f"  amplitudes from the peak sample:    fraction error RMS {e['peak_fraction_rms']:.5f}, position RMSE "
              f"{e['peak_rmse']:.2f} mm")
        print()
    if png and maps:
        from ..png import write_png
        from .png import panels

        order = [k for k in ("ml", "bayes", "isoline", "bayes_cal") if k in maps]
        imgs = [maps[order[0]]["pos_crlb"]] + [maps[k]["pos_rmse"] for k in order]
        hi = float(np.nanpercentile(np.concatenate([m.ravel() for m in imgs]), 95))
        path = write_png(png, panels(imgs, 0.0, hi, scale=max(1, 240 // grid)))
        print(f"wrote {path}: per-position radial error at SNR 300, left to right: the CRLB, "
              + ", ".join({"ml": "ml RMSE", "bayes": "bayes RMSE", "isoline": "isoline/128 RMSE",
                           "bayes_cal": "bayes RMSE on the coffee-ring film, calibrated"}[k] for k in order)
              + f"; colour scale 0 (purple) .. {hi:.1f} mm (yellow), y up, x right")
        results["png"] = str(path)
    return results
