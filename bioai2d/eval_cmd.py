"""``bioai2d eval``: classifier models on held-out participants -> the analogue of Supp. Table 4.

    bioai2d eval [MODEL.onnx | DIR]... [--png DIR] [--threads N]
                 [--test-participants N] [--test-population SEED] [--duration S]   # simulated people
                 [--recording REC [--labels L.csv]]...                              # or your recordings
    bioai2d eval --cv --recording REC [--labels L.csv]... [--png DIR] [training flags]  # leave one person out

For each model (default: the packaged one; a directory means every ``*.onnx``
in it): Supp. Table 4's columns (gesture, emotion, joint accuracy) at the
headline level (the stage's verdict on each episode with the context of the
same ongoing gesture), then at every level (window, episode, in context per
window and per episode, 2 s and 5 s stretches of a trial, the whole trial:
bioai2d.classify.evaluate), the median run time per window of the features
and of the inference on ``--threads`` (default 1) onnxruntime threads, and the
file size; then the accuracy/run-time trade-off, sorted by run time, and the
accuracy against the context length. ``--png DIR`` writes each model's
confusion matrices: the 24 joint labels (Supp. Fig. 28), the 8 gestures and
the 3 emotions (Supp. Fig. 27c, d), at the headline level.

:func:`evaluate_paths` does the work and returns the reports;
``bioai2d.classify.evaluate.rows(reports)`` turns them into plain data.

``--cv`` (bioai2d.classify.crossval; needs torch) measures a training recipe
(``bioai2d train``'s flags) on your own recordings instead of a model: each
person held out in turn, a network trained on the others, the mean and spread
over the people per unit, and the 24-label confusion over all folds.

Needs no torch otherwise: the models run in onnxruntime, as in the daemon. The
held-out people must not be among the model's training people: with the
simulator's defaults they come from another population seed than ``bioai2d
train``'s (and the command refuses the training population).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from .errors import UserError
from .train_cmd import recording_pairs

HELP = "evaluate classifier models on held-out participants: accuracy table, confusion PNGs, run time per window"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from .train_cmd import DefaultsFormatter, add_recipe_arguments, add_recording_arguments

    p.formatter_class = DefaultsFormatter
    p.add_argument("models", nargs="*", metavar="MODEL", help="ONNX model files or directories (default: the packaged model)")
    p.add_argument("--png", metavar="DIR", help="write confusion-matrix PNGs here")
    p.add_argument("--threads", type=int, default=1,
                   help="onnxruntime intra-op threads (run time is per window on these); with --cv, torch's")
    p.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    p.add_argument("--markdown", action="store_true", help="print the table as Markdown only")
    g = p.add_argument_group("data")
    add_recording_arguments(g)
    g.add_argument("--test-participants", type=int, default=10, metavar="N", help="simulated held-out participants")
    g.add_argument("--test-population", type=int, default=2, metavar="SEED", help="their population seed (not the training one)")
    g.add_argument("--pad", metavar="P:K", default=None,
                   help="the held-out participants all on pad K of population P of bioai2d.sensor.pads")
    g.add_argument("--pads", type=int, default=0, metavar="N",
                   help="N held-out participants each on a pad of their own, drawn from the ranges of "
                        "bioai2d.sensor.pads (gain x0.2-5, pulse width x0.5-2, noise x0.3-3, hum, film, hairs): "
                        "what to expect on a pad the model never saw (replaces --test-participants)")
    g.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds of each label per participant")
    g.add_argument("--cache", default=".bioai2d-cache", metavar="DIR", help="where windows are cached ('' = nowhere)")
    g.add_argument("--workers", type=int, default=2, help="processes simulating participants")
    cv = p.add_argument_group("leave-one-person-out cross-validation (needs torch)")
    cv.add_argument("--cv", action="store_true",
                    help="train on all people of the --recording data but one, score that one, for each in turn "
                         "(no MODEL: the recipe is the flags below)")
    add_recipe_arguments(cv)


def _model_paths(args) -> list[Path]:
    from .classify.model import default_model_path

    if not args.models:
        return [default_model_path()]
    out: list[Path] = []
    for m in args.models:
        p = Path(m)
        if p.is_dir():
            found = sorted(p.glob("*.onnx"))
            if not found:
                raise UserError(f"{p}: no *.onnx models in this directory")
            out.extend(found)
        else:
            out.append(p)
    return out


def evaluate_paths(paths: list[Path], threads: int = 1, test_participants: int = 10, test_population: int = 2,
                   duration: float = 10.0, cache: str | Path | None = ".bioai2d-cache", workers: int = 1,
                   recordings: list[tuple[Path, Path | None]] | None = None, log=lambda s: None,
                   pads: bool = False, pad: tuple[int, int] | None = None):
    """Evaluate model files on held-out people (simulated, or ``recordings``: (recording, labels) pairs):
    a list of :class:`bioai2d.classify.evaluate.Report`, one per model, in the order given."""
    from .classify import dataset
    from .classify.evaluate import evaluate
    from .classify.model import load_model

    if threads < 1:
        raise UserError("--threads: need at least 1")
    models = [load_model(p, threads=threads) for p in paths]
    data: dict = {}

    def windows_for(m):
        key = (json.dumps(m.episodes.to_dict(), sort_keys=True), m.rate)
        if key not in data:
            if recordings:
                data[key] = dataset.from_recordings(recordings, m.episodes)
            else:
                train_pop = m.meta.get("training", {}).get("population")
                if train_pop is not None and int(train_pop) == test_population:
                    raise UserError(f"--test-population {test_population} is the population {m.path.name} was trained on")
                spec = dataset.SimSpec(test_population, test_participants, duration, pads=pads, pad=pad)
                data[key] = dataset.simulated(spec, m.episodes, Path(cache) if cache else None, workers, log)
        return data[key]

    reports = []
    for m in models:
        ws = windows_for(m)
        if len(ws) and ws.rate != m.rate:
            raise UserError(f"{m.path.name}: trained at {m.rate:g} Hz, the recordings are at {ws.rate:g} Hz")
        log(f"evaluating {m.path.name} on {len(ws)} windows of {len(ws.participants)} held-out participants")
        reports.append(evaluate(m, ws))
    return reports


def confusion_pngs(d: Path, name: str, cm) -> list[Path]:
    """The 24-label, gesture and emotion confusion PNGs of ``cm`` (headline level) in ``d``."""
    from .classify.evaluate import HEADLINE, marginal_confusions
    from .classify.labels import EMOTIONS, GESTURES, JOINT
    from .classify.png import confusion_png

    d.mkdir(parents=True, exist_ok=True)
    cg, ce = marginal_confusions(cm)
    sub = f"{HEADLINE} level, rows true, columns predicted, % of row"
    return [confusion_png(d / f"{name}_joint.png", cm, list(JOINT), f"{name}: 24 labels ({sub})"),
            confusion_png(d / f"{name}_gesture.png", cg, list(GESTURES), f"{name}: gestures"),
            confusion_png(d / f"{name}_emotion.png", ce, list(EMOTIONS), f"{name}: emotions")]


def run_cv(args: argparse.Namespace, log) -> int:
    """``eval --cv``: leave one person out over the --recording data (bioai2d.classify.crossval)."""
    from .classify import crossval, dataset
    from .classify.episodes import EpisodeConfig
    from .classify.train import require_torch
    from .train_cmd import feature_config

    if args.models:
        raise UserError("--cv trains its own models (with the training flags): give no MODEL")
    if not args.recordings:
        raise UserError("--cv needs your labelled recordings: --recording REC [--labels CSV] ...")
    if args.threads < 1:
        raise UserError("--threads: need at least 1")
    require_torch()
    config = EpisodeConfig(force=args.force)
    ws = dataset.from_recordings(recording_pairs(args), config)
    if args.init is not None:
        raise UserError("--init fine-tunes one model (bioai2d train); --cv trains each fold afresh")
    lr = 3e-3 if args.lr is None else args.lr
    recipe = crossval.Recipe(args.model, feature_config(args), args.epochs, args.batch, lr, args.seed, args.threads)
    res = crossval.cross_validate(ws, recipe, config.window_s, log)
    n = len(res.folds)
    print(f"leave-one-person-out cross-validation: {n} people, each held out in turn, {args.model} trained on "
          f"the other {n - 1} ({args.epochs} epochs, seed {args.seed}); gesture / emotion / joint (both right), %:\n")
    print(crossval.table(res))
    print("\nmean ± sd over the held-out people, per unit:\n")
    print(crossval.summary_table(res))
    if args.png:
        for path in confusion_pngs(Path(args.png), "cv", res.confusion):
            log(f"wrote {path}")
    if args.json:
        Path(args.json).write_text(json.dumps(crossval.rows(res), indent=2) + "\n", encoding="utf-8")
    return 0


def run(args: argparse.Namespace) -> int:
    from .classify.evaluate import (
        HEADLINE,
        per_gesture_table,
        rows,
        seed_table,
        sweep_table,
        table,
        tradeoff,
    )

    def log(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    if args.cv:
        return run_cv(args, log)
    recordings = recording_pairs(args) or None
    if args.pads < 0:
        raise UserError("--pads: need 0 (the default pad) or more")
    from .train_cmd import simulated_pad

    pad = simulated_pad(args)
    if (args.pads or pad) and recordings:
        raise UserError("--pads and --pad draw simulated pads; they do not go with --recording")
    reports = evaluate_paths(_model_paths(args), args.threads, args.pads or args.test_participants,
                             args.test_population, args.duration, args.cache, args.workers, recordings, log,
                             pads=bool(args.pads), pad=pad)
    for r in reports:
        if args.png:
            confusion_pngs(Path(args.png), r.name, r.confusion)
    n = reports[0].extra.get("participants") if reports else 0
    th = f"{args.threads} thread{'s' if args.threads > 1 else ''}"
    if not args.markdown:
        print(f"Supp. Table 4 analogue ({n} held-out participant{'' if n == 1 else 's'}; {HEADLINE}: each episode's verdict with the "
              f"context of the same ongoing gesture):\n")
        print(seed_table(reports))
        print("\nevery level (gesture / emotion / joint, %):\n")
    print(table(reports))
    if not args.markdown:
        print(f"\naccuracy against run time (features + inference per window, {th}):")
        print(tradeoff(reports))
        print("\nper-episode accuracy in context against the context length (gesture / emotion / joint, %):\n")
        print(sweep_table(reports))
        print(f"\nemotion accuracy per gesture, {HEADLINE} level (%, episodes):\n")
        print(per_gesture_table(reports))
    if args.json:
        out = [dict(row, confusion_joint=r.confusion.tolist()) for row, r in zip(rows(reports), reports)]
        Path(args.json).write_text(json.dumps(out, indent=2) + "\n", encoding="utf-8")
    return 0
