"""``bioai2d calibrate``: touches at known points (and forces) -> the locator's calibration file.

    bioai2d calibrate CONFIG --recording REC --points POINTS.csv --out CAL [--set NODE.PARAM=V ...]

``REC`` is a recording of the pad being touched at known positions, ``POINTS.csv``
says where and when (DESIGN.md: header ``t_start,t_end,x,y``, times in seconds
on the recording's own time axis, i.e. its ``t`` column, positions in mm; ``#``
comments allowed; an optional ``force`` column, N, also calibrates the force
curve). The scene ``CONFIG`` says how spikes are found: its own filter and
detector stages (everything upstream of the node that emits spikes, the
source replaced by the recording) run over ``REC``, with its sensor profile as
the nominal model the calibration corrects (not the recording's header: a
real pad's film is what is being measured).

Each point's spikes give a mean split of the pulse over the four electrodes
(SNR-weighted, outliers dropped: :func:`bioai2d.locate.calibration.point_fractions`);
the residuals to the model are fitted by a smooth correction and written to
``CAL`` (JSON). Use it with ``--set locator.calibration=CAL`` (or
``calibration:`` in the locator's params). The command prints, per point
count, the position error at the calibration points by 5-fold
cross-validation, with the model alone and calibrated.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from pathlib import Path

import numpy as np

from .errors import ConfigError, InputError, Problem, UserError

HELP = "calibrate the locator from touches at known points: a recording + a points file -> CAL"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="scene config whose filter and spike detector find the pulses")
    p.add_argument("--recording", required=True, metavar="REC", help="recording of the calibration touches")
    p.add_argument("--points", required=True, metavar="POINTS.csv", help="t_start,t_end,x,y[,force] per touch")
    p.add_argument("--out", required=True, metavar="CAL", help="calibration file to write (JSON)")
    p.add_argument("--block", type=float, default=0.1, help="processing block in seconds (results do not depend on it)")
    p.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE",
        help="override a node's param (YAML-typed value); may repeat",
    )


# ------------------------------------------------------------------ points file


def read_points(path: str | Path) -> list[dict[str, float]]:
    """DESIGN.md's calibration points file; InputError at FILE:LINE."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise InputError.at(path, 0, "no such points file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError.at(path, 0, f"cannot read points file: {exc}") from None
    rows: list[dict[str, float]] = []
    header: list[str] | None = None
    for no, line in enumerate(text.splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        cells = [c.strip().strip('"').lower() for c in next(csv.reader([s]))]
        if header is None:
            if cells[:4] != ["t_start", "t_end", "x", "y"]:
                raise InputError.at(path, no, "header must start with t_start,t_end,x,y")
            header = cells
            continue
        if len(cells) != len(header):
            raise InputError.at(path, no, f"{len(cells)} values for {len(header)} columns")
        try:
            vals = {k: float(v) for k, v in zip(header, cells) if k in ("t_start", "t_end", "x", "y", "force")}
        except ValueError:
            raise InputError.at(path, no, f"not numbers: {s[:60]!r}") from None
        if not all(math.isfinite(v) for v in vals.values()):
            raise InputError.at(path, no, "values must be finite")
        if not vals["t_end"] > vals["t_start"]:
            raise InputError.at(path, no, "t_end must be after t_start")
        vals["line"] = no
        rows.append(vals)
    if header is None:
        raise InputError.at(path, 0, "no header (t_start,t_end,x,y)")
    if not rows:
        raise InputError.at(path, 0, "no points")
    return rows


# ------------------------------------------------------------------ spikes


def spikes_of(config, recording, block_s: float = 0.1) -> list:
    """Run the scene's stages upstream of (and including) its spike-emitting node
    over the recording's samples, in order, synchronously; return the spikes."""
    from .messages import SampleBlock, Spike
    from .recording import stretches
    from .stage import Source, StageContext

    file = str(config.path)
    spike_nodes = [n for n in config.order if any(t is Spike for t in config.nodes[n].cls.outputs.values())]
    if not spike_nodes:
        raise ConfigError(Problem(file, 0, "calibrate: the config has no stage that emits spikes"))
    target = spike_nodes[0]
    need, todo = {target}, [target]
    while todo:
        for e in config.in_edges(todo.pop()):
            if e.src not in need:
                need.add(e.src)
                todo.append(e.src)
    sources = [n for n in need if issubclass(config.nodes[n].cls, Source)]
    if len(sources) != 1:
        raise ConfigError(Problem(file, 0, f"calibrate: need exactly one source upstream of {target!r}, "
                                           f"found {len(sources)}"))
    source = sources[0]
    order = [n for n in config.order if n in need and n != source]
    stages = {}
    for n in order:
        spec = config.nodes[n]
        st = spec.cls(spec.params, StageContext(node=n, config_dir=config.config_dir, profile=config.profile))
        st.prepare()
        stages[n] = st
    got: list = []

    def push(src: str, port: str, msg) -> None:
        if src == target and isinstance(msg, Spike):
            got.append(msg)
        for e in config.out_edges(src):
            if e.src_port == port and e.dst in stages:
                for p2, m2 in stages[e.dst].process(e.dst_port, msg):
                    push(e.dst, p2, m2)

    data = np.asarray(recording.data, dtype=np.float64)
    if data.ndim != 2 or data.shape[1] != 4:
        raise InputError.at(recording.path, 0, f"calibrate: need 4 channels, got shape {data.shape}")
    rate = float(recording.rate)
    step = max(1, int(round(block_s * rate)))
    ports = {e.src_port for e in config.out_edges(source) if e.dst in stages}
    # as a replay plays it: a block never spans a gap, and its index jumps over the missing
    # samples, so a spike's t0 + index / rate is on the points file's time axis
    for index, start, stop, missing in stretches(data.shape[0], getattr(recording, "gaps", ()) or ()):
        for i in range(start, stop, step):
            blk = SampleBlock(index=index + i - start, rate=rate, data=data[i:min(stop, i + step)],
                              gap_before=missing if i == start else 0)
            for port in ports:
                push(source, port, blk)
    for n in order:
        for p2, m2 in stages[n].flush():
            push(n, p2, m2)
    return got


# ------------------------------------------------------------------ main


def run(args: argparse.Namespace) -> int:
    from .config import load_config
    from .locate.calibration import Calibration, base_spec, point_fractions
    from .locate.force import fit_curve, profile_curve
    from .locate.model import model_for_profile
    from .recording import read_recording
    from .sensor.profile import default_profile

    config = load_config(args.config, args.overrides)
    profile = config.profile or default_profile()
    rec = read_recording(args.recording)
    points = read_points(args.points)
    spikes = spikes_of(config, rec, args.block)
    if not spikes:
        raise UserError.at(args.recording, 0, "calibrate: no spikes found in the recording")
    t0 = float(getattr(rec, "t0", 0.0))
    t = np.array([t0 + s.index / s.rate for s in spikes])
    A = np.array([s.amplitudes for s in spikes], dtype=float)
    noise = np.array([s.channel_noise if len(s.channel_noise) == 4 else (s.noise / 2,) * 4 for s in spikes])
    misfit = np.array([s.misfit for s in spikes])
    xs, ys, fr, se, npul = [], [], [], [], []
    f_amp, f_force = [], []
    skipped = []
    # rows at the same position are one point (several touches there, or one row per pulse)
    groups: dict[tuple[float, float], list[dict[str, float]]] = {}
    for p in points:
        groups.setdefault((round(p["x"], 6), round(p["y"], 6)), []).append(p)
    clean = misfit <= 3.0  # overlapping pulses (two contacts in one window) have a mixed split
    for (x, y), rows in groups.items():
        sel = np.zeros(t.size, dtype=bool)
        for p in rows:
            win = (t >= p["t_start"]) & (t <= p["t_end"]) & clean
            sel |= win
            if "force" in p and win.any():
                f_amp += np.abs(A[win].sum(axis=1)).tolist()
                f_force += [p["force"]] * int(win.sum())
        if not sel.any():
            skipped += [p["line"] for p in rows]
            continue
        m, s, k = point_fractions(A[sel], noise[sel])
        if k == 0 or not np.all(np.isfinite(m)):
            skipped += [p["line"] for p in rows]
            continue
        xs.append(x)
        ys.append(y)
        fr.append(m)
        se.append(s)
        npul.append(k)
    if len(xs) < 4:
        raise UserError.at(args.points, 0, f"calibrate: only {len(xs)} points have pulses; need at least 4")
    cal = Calibration(base_spec(profile), np.array(xs), np.array(ys), np.array(fr), np.array(se), np.array(npul))
    base = model_for_profile(profile)
    cal.model(base)  # chooses the smoothing
    info = {"recording": str(args.recording), "points_file": str(args.points), "config": str(args.config),
            "spikes": len(spikes), "points": len(xs), "pulses": int(sum(npul)), "skipped_lines": skipped}
    if f_force:
        curve, finfo = fit_curve(profile_curve(profile), f_amp, f_force)
        cal.force = curve
        info["force"] = finfo
    cv = _cross_validate(cal, base)
    info["cv"] = cv
    cal.info = info
    out = cal.save(args.out)
    print(f"calibrate: {len(spikes)} spikes, {len(xs)} points ({int(sum(npul))} pulses; "
          f"{len(skipped)} rows without pulses), smoothing {cal.smoothing:g}", file=sys.stderr)
    if skipped:
        print(f"  no pulses for the rows on lines {', '.join(map(str, skipped[:10]))}"
              f"{' ...' if len(skipped) > 10 else ''}", file=sys.stderr)
    print(f"  position error at the points (ml, 5-fold cross-validation): model alone {cv['model_rmse']:.2f} mm "
          f"RMS, calibrated {cv['calibrated_rmse']:.2f} mm RMS", file=sys.stderr)
    if "force" in info:
        fi = info["force"]
        print(f"  force curve from {fi['pulses']} pulses: amplitude x{fi['amp_scale']:.3g}, "
              f"force x{fi['force_scale']:.3g}; "
              f"median |log error| {fi['base_median_abs_log_error']:.2f} -> {fi['median_abs_log_error']:.2f}",
              file=sys.stderr)
    print(f"wrote {out}", file=sys.stderr)
    return 0


def _cross_validate(cal, base, folds: int = 5) -> dict[str, float]:
    """Locate each point's mean split with a calibration fitted without it (k-fold)."""
    from .locate.calibration import corrected_model
    from .locate.methods import TouchLocator

    m = cal.x.size
    pts = np.column_stack([cal.x, cal.y])
    idx = np.arange(m)
    err_cal = np.full(m, np.nan)
    if m >= 2 * folds:
        for k in range(folds):
            test = idx[k::folds]
            train = np.setdiff1d(idx, test)
            mdl = corrected_model(base, pts[train], cal.fractions[train], cal.sigma[train], cal.smoothing or 0.0)
            r = TouchLocator(mdl, "ml", table=64).locate(cal.fractions[test], cal.sigma[test, None])
            err_cal[test] = np.hypot(r.x - cal.x[test], r.y - cal.y[test])
    r0 = TouchLocator(base, "ml", table=64).locate(cal.fractions, cal.sigma[:, None])
    err0 = np.hypot(r0.x - cal.x, r0.y - cal.y)
    return {"model_rmse": float(np.sqrt(np.mean(err0 ** 2))),
            "calibrated_rmse": float(np.sqrt(np.nanmean(err_cal ** 2))) if np.isfinite(err_cal).any() else math.nan}
