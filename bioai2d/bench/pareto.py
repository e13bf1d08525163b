"""``bioai2d bench pareto``: run time against error for every knob that trades them.

Each table marks with ``*`` the rows no other row beats on both run time and
error (the Pareto front). Sections (``--sections``):

* ``filter``: bandpass order 2-8, float64 and float32 arithmetic: run time
  over the recording in 0.1 s blocks, the output's RMS error relative to the
  same filter in float64, and the spike F1 of the touchpad detector on it
  against the simulator's ground truth (the demo session's pulse times, and the same session with 10x weaker touches);
* ``detector``: the threshold (noise sigmas) and the coincidence test
  (``min_channel_snr``): detector run time and F1 / precision / recall;
* ``locator``: method and table size against RMSE at one SNR, by calling
  :func:`bioai2d.locate.bench.bench_locate` (its own table is printed too);
* ``cwt``: the classifier's CWT filter bank (bioai2d.classify.cwt) at several
  numbers of scales and image widths: ms per 1 s window and relative L2 error
  against the exact transform (bioai2d.classify.cwtbench's reference);
* ``classifier``: models (the packaged one, plus ``--models``): ms per window
  (features + inference, one thread) against held-out accuracy, from
  :func:`bioai2d.eval_cmd.evaluate_paths` on a small simulated held-out set
  (``--participants`` x ``--seconds``; say so when quoting it).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Sequence

import numpy as np

from .common import CONFIGS, best_of, load_average, table

TOL_MS = 2.0  # a detected pulse within this of a true one (after the filter's lag) is a hit


def pareto_marks(cost: Sequence[float], err: Sequence[float]) -> list[str]:
    """'*' for the rows no other row beats on both (lower is better for both)."""
    out = []
    for i, (c, e) in enumerate(zip(cost, err)):
        dominated = any((c2 <= c and e2 <= e) and (c2 < c or e2 < e) for j, (c2, e2) in enumerate(zip(cost, err))
                        if j != i and math.isfinite(c2) and math.isfinite(e2))
        out.append("" if dominated or not (math.isfinite(c) and math.isfinite(e)) else "*")
    return out


def match(truth: np.ndarray, got: np.ndarray, tol: int) -> tuple[float, float, float]:
    """Greedy one-to-one matching in time order: (F1, precision, recall)."""
    used = np.zeros(got.size, bool)
    hits = 0
    for t in truth:
        j = int(np.searchsorted(got, t - tol))
        while j < got.size and got[j] <= t + tol:
            if not used[j]:
                used[j] = True
                hits += 1
                break
            j += 1
    p, r = hits / max(1, got.size), hits / max(1, truth.size)
    return (2 * p * r / (p + r) if p + r else 0.0), p, r


def filter_lag(rate: float, order: int) -> int:
    """Where the bandpassed demo pulse peaks relative to the raw pulse's peak (samples)."""
    from ..dsp.bandpass import BandpassFilter
    from ..sensor.demo_recording import ricker

    offs = np.arange(-200, 400)
    raw = ricker(offs / rate, 0.6e-3)
    y = BandpassFilter(rate, order=order).process(raw[:, None])[:, 0]
    return int(offs[np.argmax(np.abs(y))] - offs[np.argmax(np.abs(raw))])


def touchpad_detector(rate: float, **over):
    """The touchpad scene's detector settings (configs/touchpad.yaml), with ``over`` changed."""
    from ..config import load_config
    from ..dsp.spikes import DetectorConfig

    p = load_config(CONFIGS / "touchpad.yaml").nodes["spikes"].params
    kw = dict(threshold=p.threshold, refractory_ms=p.refractory_ms, noise_window_ms=p.noise_window_ms,
              noise_windows=p.noise_windows, min_channel_snr=p.min_channel_snr, floor=p.floor,
              fit_pre_ms=p.fit_pre_ms, fit_post_ms=p.fit_post_ms)
    kw.update(over)
    return DetectorConfig.from_ms(rate, **kw)


def touchpad_train_detector(rate: float):
    """The touchpad scene's detector settings switched to ``method: train``, as the stage maps them."""
    from bioai2d_plugins.spikes import SpikeDetector as SpikeStage

    from ..config import load_config
    from ..stage import StageContext

    p = load_config(CONFIGS / "touchpad.yaml").nodes["spikes"].params.model_copy(update={"method": "train"})
    return SpikeStage(p, StageContext(node="spikes"))._config(rate)


def detect(y: np.ndarray, cfg, block: int) -> np.ndarray:
    from ..dsp.spikes import SpikeDetector

    d = SpikeDetector(cfg, y.shape[1])
    ev = []
    for i in range(0, y.shape[0], block):
        ev += d.step(i, y[i:i + block])
    ev += d.flush()
    return np.array([e.index for e in ev], dtype=np.int64)


def _filter_blocks(sos: np.ndarray, x: np.ndarray, block: int, dtype) -> np.ndarray:
    from scipy.signal import sosfilt, sosfilt_zi

    sos = sos.astype(dtype)
    x = x.astype(dtype)
    zi = (sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]).astype(dtype)
    out = np.empty_like(x)
    for i in range(0, x.shape[0], block):
        out[i:i + block], zi = sosfilt(sos, x[i:i + block], axis=0, zi=zi)
    return out


def section_filter(rec, weak, repeats: int, block_s: float = 0.1) -> str:
    from ..dsp.bandpass import design_bandpass

    rate, x = rec.rate, rec.samples
    block = int(block_s * rate)
    det = touchpad_detector(rate)
    tol = int(TOL_MS * 1e-3 * rate)
    rows = []
    for order in (2, 3, 4, 6, 8):
        sos = design_bandpass(rate, 50.0, 600.0, order)
        ref = _filter_blocks(sos, x, block, np.float64)
        lag = filter_lag(rate, order)
        for dtype in (np.float64, np.float32):
            t = best_of(lambda: _filter_blocks(sos, x, block, dtype), repeats)
            y = _filter_blocks(sos, x, block, dtype)
            err = float(np.sqrt(np.mean((y.astype(np.float64) - ref) ** 2) / np.mean(ref ** 2)))
            f1 = match(rec.truth_index + lag, detect(y.astype(np.float64), det, block), tol)[0]
            yw = _filter_blocks(sos, weak.samples, block, dtype).astype(np.float64)
            f1w, p, r = match(weak.truth_index + lag, detect(yw, det, block), tol)
            rows.append([f"order {order}", np.dtype(dtype).name, t * 1e3, err, f1, f1w, p, r])
    marks = pareto_marks([r[2] for r in rows], [(1 - r[5]) + r[3] for r in rows])
    return table(f"filter: bandpass 50-600 Hz over {x.shape[0] / rate:g} s x {x.shape[1]} ch in {block_s:g} s blocks; "
                 "error = RMS vs the same order in float64; F1 of the touchpad detector vs ground truth on the "
                 "demo session and on weak touches (10x smaller pulses), precision/recall on the weak ones "
                 "(* = Pareto front of time vs (1 - weak F1 + rel err))",
                 ["filter", "dtype", "ms", "rel RMS err", "F1 demo", "F1 weak", "precision", "recall", "pareto"],
                 [r + [m] for r, m in zip(rows, marks)])


def section_detector(rec, weak, repeats: int, block_s: float = 0.1) -> str:
    from ..dsp.bandpass import BandpassFilter

    rate = rec.rate
    block = int(block_s * rate)
    y = BandpassFilter(rate).process(rec.samples)
    yw = BandpassFilter(rate).process(weak.samples)
    lag = filter_lag(rate, 4)
    tol = int(TOL_MS * 1e-3 * rate)
    rows = []
    for thr in (3.0, 4.0, 5.0, 6.0, 8.0):
        for mcs in (2.0, 3.0, 4.0):
            cfg = touchpad_detector(rate, threshold=thr, min_channel_snr=mcs)
            t = best_of(lambda: detect(y, cfg, block), repeats)
            f1 = match(rec.truth_index + lag, detect(y, cfg, block), tol)[0]
            f1w, p, r = match(weak.truth_index + lag, detect(yw, cfg, block), tol)
            rows.append([thr, mcs, t * 1e3, f1, f1w, p, r])
    marks = pareto_marks([r[2] for r in rows], [1 - r[4] for r in rows])
    return table(f"detector: threshold (sigmas) and min_channel_snr, touchpad settings otherwise, "
                 f"{rec.samples.shape[0] / rate:g} s, {rec.truth_t.size} true pulses, match within {TOL_MS:g} ms "
                 "on the demo session and on weak touches (10x smaller pulses; precision/recall on these) "
                 "(* = Pareto front of time vs 1 - weak F1; shipped: 5 / 3)",
                 ["threshold", "min_ch_snr", "ms", "F1 demo", "F1 weak", "precision", "recall", "pareto"],
                 [r + [m] for r, m in zip(rows, marks)])


def _train_events(method: str, x: np.ndarray, rate: float, block: int) -> tuple[list, float]:
    """The touchpad detector's events (``method`` peaks or train) on ``x``, and the seconds it took."""
    import time

    from ..dsp.spikes import SpikeDetector
    from ..dsp.trains import TrainDetector

    det = (TrainDetector(touchpad_train_detector(rate), 4) if method == "train"
           else SpikeDetector(touchpad_detector(rate), 4))
    t0 = time.perf_counter()
    ev = []
    for i in range(0, x.shape[0], block):
        ev += det.step(i, x[i: i + block])
    ev += det.flush()
    return ev, time.perf_counter() - t0


def _train_row(method: str, train, block: int) -> list[float]:
    from ..sensor.pulsetrain import score_events

    ev, dt = _train_events(method, train.samples, train.rate, block)
    s = score_events(train, ev)
    n = int(np.sum(train.t >= train.start))
    return [s["recall"], s["precision"], s["amp_rms"], s["split_rms"], 1e6 * dt / max(1, train.t.size), n]


def section_trains(seconds: float = 2.0, block_s: float = 0.1, seed: int = 0) -> str:
    """Dense trains of a pad other than the simulator's (bioai2d.sensor.pulsetrain):
    recall, precision, amplitude and split error against the pulse rate and the
    overlap of two fingers, and the cost per pulse, for both detector methods."""
    from ..sensor.pulsetrain import render_train

    block = int(block_s * 10000)
    rows = []
    shapes = (("dog", 1.0, True), ("dog", 3.0, False), ("gauss", 0.3, False), ("gauss", 3.0, True))
    for fam, width, alt in shapes:
        for rate in (10, 30, 60, 100, 150, 200):
            tr = render_train(rate, width, fam, alternate=alt, seconds=seconds, seed=seed, warm_s=1.0)
            for method in ("peaks", "train"):
                rows.append([f"{fam} {width:g} ms {'alt' if alt else 'mono'}", rate, method]
                            + _train_row(method, tr, block))
    tr = render_train(150, 1.0, "dog", alternate=True, seconds=seconds, seed=seed)
    rows.append(["dog 1 ms alt, cold", 150, "train"] + _train_row("train", tr, block))
    rate_table = table(
        f"detector on dense trains: {seconds:g} s after 1 s of sparse pulses of the same shape (the pad touched "
        "before), SNR 100 (band-passed peak on the sum / noise sigma), width = FWHM, match within 1.5 ms; "
        "amp = RMS of the fitted sum over the truth (one gain), split = RMS of the fitted channel shares; "
        "us/pulse = the detector's time over the whole stream per pulse; 'cold' = no sparse pulses first",
        ["pulses", "per s", "method", "recall", "precision", "amp rms", "split rms", "us/pulse", "n"], rows)
    rows = []
    for ov in (0.0, 0.3, 0.5, 1.0, 2.0, 3.0, 5.0):
        tr = render_train(20, 1.0, "dog", alternate=False, seconds=seconds + 1.0, seed=seed, overlap_ms=ov,
                          warm_s=1.0)
        for method in ("peaks", "train"):
            rows.append([ov, method] + _train_row(method, tr, block))
    overlap_table = table(
        "detector on two fingers out of step: DoG 1 ms, 20 pulse pairs/s, the second finger's pulse overlap ms "
        "after the first's with its own split and amplitude (at 0 ms no detector can part them: one shape on "
        "the sum of two splits)",
        ["overlap ms", "method", "recall", "precision", "amp rms", "split rms", "us/pulse", "n"], rows)
    return rate_table + "\n\n" + overlap_table


def _stroke_row(method: str, sk, loc, block: int) -> list[float]:
    """Detector ``method`` -> ml locator -> tracker on rendered strokes: the share of
    the true pulses located within 3 mm (a pulse not detected counts as missed),
    the share of strokes with exactly as many tracks as fingers, us per pulse."""
    from ..locate.methods import OVERLAP, POOR_FIT
    from ..locate.tracker import Tracker, TrackerConfig

    ev, dt = _train_events(method, sk.samples, sk.rate, block)
    idx = np.array([e.index for e in ev], dtype=float)
    truth = sk.t * sk.rate
    if idx.size == 0:
        return [0.0, 0.0, math.nan, sk.t.size]
    lag = float(np.median([idx[np.abs(idx - x).argmin()] - x for x in truth]))
    est = [loc.locate_one(e.fit, e.fit_noise, e.amplitudes, e.misfit) for e in ev]
    tol = 1.5e-3 * sk.rate
    used = np.zeros(idx.size, bool)
    within = 0
    for x0, xt, yt in zip(truth + lag, sk.x, sk.y):
        cand = [j for j in np.flatnonzero(np.abs(idx - x0) <= tol) if not used[j] and est[j].ok]
        if cand:
            j = min(cand, key=lambda j: math.hypot(est[j].x - xt, est[j].y - yt))
            used[j] = True
            within += math.hypot(est[j].x - xt, est[j].y - yt) <= 3.0
    fingers = int(sk.finger.max()) + 1
    right = 0
    strokes = np.unique(sk.stroke)
    for k in strokes:
        t0, t1 = sk.t[sk.stroke == k].min() * sk.rate + lag - tol, sk.t[sk.stroke == k].max() * sk.rate + lag + tol
        tr = Tracker(TrackerConfig())
        ids = set()
        for e, r, i in zip(ev, est, idx):
            # as the tracker stage: touches flagged poor_fit or overlap are not tracked
            if t0 <= i <= t1 and r.ok and not r.flags & (POOR_FIT | OVERLAP):
                ups, _ = tr.update(int(i), sk.rate, r.x, r.y, r.cov)
                ids |= {u.id for u in ups if u.n >= TrackerConfig().min_hits}
        right += len(ids) == fingers
    return [within / truth.size, right / strokes.size, 1e6 * dt / truth.size, truth.size]


def section_strokes(block_s: float = 0.1, seed: int = 0, snr: float = 300.0) -> str:
    """One and two fingers stroking a calibrated pad (the locator's model is the
    film's own), their pulses rendered as in :func:`section_trains`: how many are
    located within 3 mm, and the strokes that come out as one track per finger."""
    from ..locate.methods import TouchLocator
    from ..locate.model import model_for_film
    from ..sensor.film import film_for_profile
    from ..sensor.profile import default_profile
    from ..sensor.pulsetrain import render_strokes

    film = film_for_profile(default_profile())
    loc = TouchLocator(model_for_film(film), "ml")
    block = int(block_s * 10000)
    rows = []
    for fingers, spacing, speeds in ((1, 0.0, (30, 100, 200, 300)), (2, 15.0, (30, 60, 90)), (2, 30.0, (30, 60, 90))):
        for v in speeds:
            sk = render_strokes(film, float(v), fingers, spacing, strokes=10, seed=seed, snr=snr)
            for method in ("peaks", "train"):
                rows.append([fingers, spacing, v, method] + _stroke_row(method, sk, loc, block))
    return table(
        "strokes on a calibrated pad: 10 straight 50 mm strokes per row, one hair per 2 mm per finger "
        f"(DoG 1 ms, alternating polarity, SNR {snr:g}, about the default pad's; two fingers side by side, "
        "their hairs out of step); "
        "within 3 mm = share of the true pulses located within 3 mm (ml); tracks = share of strokes with "
        "exactly one track per finger (tracks of 3+ touches)",
        ["fingers", "spacing mm", "mm/s", "method", "within 3 mm", "tracks right", "us/pulse", "pulses"], rows)


def section_locator(snr: float = 300.0, grid: int = 8, trials: int = 50, seed: int = 0) -> str:
    from ..locate.bench import bench_locate

    res = bench_locate((snr,), (32, 64, 128), grid, trials, None, seed, "uniform")
    rows = [[name, table_, r.get("us", math.nan), r["rmse"], r["rmse_crlb"]]
            for (sec, name, table_, s), r in res.items() if sec == "uniform"]
    marks = pareto_marks([r[2] for r in rows], [r[3] for r in rows])
    return table(f"locator: method and table vs RMSE over the pad at SNR {snr:g} ({grid}x{grid} positions x {trials}; "
                 "bioai2d.locate.bench; * = Pareto front of us/spike vs RMSE)",
                 ["method", "table", "us/spike", "RMSE mm", "RMSE/CRLB", "pareto"],
                 [r + [m] for r, m in zip(rows, marks)])


def section_cwt(seed: int = 0) -> str:
    from ..classify.cwt import MorletBank, reference_cwt
    from ..classify.cwtbench import CYCLES, FS, N, rel_error, windows

    xs = windows(8, seed)
    rows = []
    for scales in (16, 32, 64):
        for cols in (32, 64, 128):
            bank = MorletBank(N, FS, scales=scales, cols=cols, cycles=CYCLES)
            refs = [reference_cwt(x, FS, bank.freqs, CYCLES, cols) for x in xs]
            err = float(np.mean([rel_error(bank.image(x), r) for x, r in zip(xs, refs)]))
            k = 0
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < 0.3:
                bank.image(xs[k % len(xs)])
                k += 1
            rows.append([scales, cols, (time.perf_counter() - t0) / k * 1e3, err])
    return table("cwt: the classifier's filter-bank CWT of a 1 s window (2 kHz) by scales x image columns; "
                 "error = relative L2 vs the exact Morlet transform (bioai2d.classify.cwtbench). Accuracy "
                 "per image size needs a model trained at that size: see the classifier table",
                 ["scales", "cols", "ms/window", "rel L2 err"], rows)


def section_classifier(models: Sequence[str] = (), participants: int = 3, seconds: float = 5.0) -> str:
    from ..classify.evaluate import HEADLINE, rows as report_rows
    from ..classify.model import default_model_path
    from ..eval_cmd import evaluate_paths

    paths = [default_model_path(), *map(Path, models)]
    reports = evaluate_paths(paths, threads=1, test_participants=participants, duration=seconds, workers=1)
    rs = report_rows(reports)
    rows = [[r["name"], r["features"], r["total_ms"], r[HEADLINE]["joint"], r[HEADLINE]["gesture"],
             r[HEADLINE]["emotion"], r["windows"]] for r in rs]
    marks = pareto_marks([r[2] for r in rows], [1 - r[3] for r in rows])
    return table(f"classifier: models vs held-out accuracy ({HEADLINE} level) on a SMALL simulated held-out set "
                 f"({participants} participants x {seconds:g} s per label: indicative only; `bioai2d eval` for "
                 "the full figures); ms per window = features + inference, one thread",
                 ["model", "features", "ms/window", "joint acc", "gesture acc", "emotion acc", "windows", "pareto"],
                 [r + [m] for r, m in zip(rows, marks)])


def bench_pareto(sections: str = "filter,detector,locator,cwt,classifier", duration: float = 60.0,
                 repeats: int = 2, models: Sequence[str] = (), participants: int = 3, seconds: float = 5.0,
                 seed: int = 0) -> dict[str, str]:
    from .common import recordings

    want = [s for s in sections.split(",") if s]
    out: dict[str, str] = {}
    rec = weak = None
    if {"filter", "detector"} & set(want):
        from ..sensor.demo_recording import generate

        rec = recordings(duration, seed)["touched"]
        weak = generate(duration=duration, seed=seed, volts_per_newton=0.05)
    print(f"bench pareto (load average {load_average()})")
    for s in want:
        if s == "filter":
            out[s] = section_filter(rec, weak, repeats)
        elif s == "detector":
            out[s] = "\n\n".join([section_detector(rec, weak, repeats), section_trains(seed=seed),
                                    section_strokes(seed=seed)])
        elif s == "trains":
            out[s] = section_trains(seed=seed)
        elif s == "strokes":
            out[s] = section_strokes(seed=seed)
        elif s == "locator":
            out[s] = section_locator(seed=seed)
        elif s == "cwt":
            out[s] = section_cwt(seed)
        elif s == "classifier":
            out[s] = section_classifier(models, participants, seconds)
        else:
            raise ValueError(f"unknown pareto section {s!r}")
        print("\n" + out[s], flush=True)
    return out
