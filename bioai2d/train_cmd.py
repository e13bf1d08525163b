"""``bioai2d train``: labelled windows -> a trained classifier exported as ONNX (needs torch).

    bioai2d train --out MODEL.onnx [--model resnet|cnn_lstm|tcn] [--variant V] [--scales N] [--cols N]
                  [--train-participants N] [--test-participants N] [--duration S]      # simulated data
                  [--recording REC [--labels L.csv]]... [--holdout NAME|time|none]...  # your recordings
    bioai2d train --suite DIR ...      # every row of the eval table (docs/classifier.md)
    bioai2d train --ensemble A.onnx B.onnx ... --out MODEL.onnx   # average trained models

Data: by default synthetic participants from the simulator (training and
held-out people from different population seeds); with ``--recording``
(repeatable; each with its own ``--labels`` file right after it, else its
``REC.gestures.csv`` or ``REC.labels.csv`` sidecar or its native gesture
annotations) your own labelled recordings, with what ``--holdout`` names kept
out of training for the reported accuracy (bioai2d.classify.split: people or
recording stems, ``time`` for the last part of every labelled span, ``none``).

``--seed`` repeats a run: the same command gives a byte-identical model file
(the run time goes to the ``MODEL.json`` beside it only).

Windows are cached (``--cache``, default ``.bioai2d-cache/``) so that the
suite simulates each population once. torch is imported only when training
starts: without it the command says how to install the CPU build.
"""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path
from typing import Any

from .errors import UserError

HELP = "train a gesture/emotion classifier (simulated or your labelled recordings) and export it as ONNX"

#: The eval table's rows (``--suite``): name -> (model, feature settings).
SUITE: dict[str, tuple[str, dict]] = {
    "cnn_lstm": ("cnn_lstm", {"kind": "waveform"}),
    "tcn": ("tcn", {"kind": "waveform"}),
    "resnet_cwt": ("resnet", {"variant": "cwt"}),
    "resnet_cwt_force": ("resnet", {"variant": "cwt_force"}),
    "resnet_cwt_freq": ("resnet", {"variant": "cwt_freq"}),
    "resnet_cwt_freq_force": ("resnet", {"variant": "cwt_freq_force"}),
    # the run-time trade-off: fewer/more scales, narrower/wider images
    "resnet_cwt_freq_force_s16": ("resnet", {"variant": "cwt_freq_force", "scales": 16}),
    "resnet_cwt_freq_force_s64": ("resnet", {"variant": "cwt_freq_force", "scales": 64}),
    "resnet_cwt_freq_force_c32": ("resnet", {"variant": "cwt_freq_force", "cols": 32}),
    "resnet_cwt_freq_force_c128": ("resnet", {"variant": "cwt_freq_force", "cols": 128}),
    # the timing strips (pause before the episode, time into it): not in the seed
    "resnet_cwt_freq_force_timing": ("resnet", {"variant": "cwt_freq_force", "timing": True}),
}


class DefaultsFormatter(argparse.HelpFormatter):
    """``--help`` with each option's default, where it has one worth saying."""

    def _get_help_string(self, action: argparse.Action) -> str:
        h = action.help or ""
        d = action.default
        if d is None or d is False or d is argparse.SUPPRESS or d == [] or "%(default)" in h or not action.option_strings:
            return h
        return f"{h} (default: %(default)s)" if h else "default: %(default)s"


class _Recording(argparse.Action):
    """``--recording REC``: a new (recording, labels) pair, its labels to come (or None)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, [*getattr(namespace, self.dest), (values, None)])


class _Labels(argparse.Action):
    """``--labels CSV``: the labels of the ``--recording`` just before it, and of no other."""

    def __call__(self, parser, namespace, values, option_string=None):
        pairs = list(getattr(namespace, "recordings"))
        if not pairs:
            parser.error(f"--labels {values}: give it after the --recording it labels")
        rec, lab = pairs[-1]
        if lab is not None:
            parser.error(f"--labels {values}: --recording {rec} already has --labels {lab} "
                         f"(one labels file per recording, right after it)")
        pairs[-1] = (rec, values)
        setattr(namespace, "recordings", pairs)


def add_recording_arguments(g) -> None:
    """``--recording REC [--labels CSV]``, repeated: stored as ``args.recordings``, (REC, CSV or None) pairs."""
    g.add_argument("--recording", dest="recordings", action=_Recording, default=[], metavar="REC",
                   help="a labelled recording (.csv or .mcap); repeat for more")
    g.add_argument("--labels", action=_Labels, metavar="CSV",
                   help="labels of the --recording just before it (t_start,t_end,gesture,emotion[,participant]); "
                        "without it, REC.gestures.csv or REC.labels.csv beside the recording, or a native "
                        "recording's gesture annotations")


def recording_pairs(args) -> list[tuple[Path, Path | None]]:
    return [(Path(r), Path(lab) if lab is not None else None) for r, lab in args.recordings]


def add_recipe_arguments(p) -> None:
    """How a network is trained: shared by ``train`` and ``eval --cv``."""
    p.add_argument("--model", default="resnet", choices=["resnet", "cnn_lstm", "tcn"], help="network")
    p.add_argument("--variant", default="cwt_freq_force", choices=["cwt", "cwt_freq", "cwt_force", "cwt_freq_force"],
                   help="image input (Supp. Fig. 23a)")
    p.add_argument("--scales", type=int, default=32, help="CWT scales (image rows)")
    p.add_argument("--cols", type=int, default=64, help="image columns per window")
    p.add_argument("--force", default="placeholder", choices=["placeholder", "profile"],
                   help="the force strip's force: the pulse sum times a fixed gain (follows the pad's gain), or "
                        "newtons on the force curve of the pad's profile (the same force on any pad)")
    p.add_argument("--scale", default="adc", choices=["adc", "window"],
                   help="the scalogram's reference: the ADC's noise (the image follows the pad's gain) or the "
                        "window's own largest value (the same image on a pad of any gain)")
    p.add_argument("--timing", action="store_true",
                   help="add the timing strips to the image (the pause before the episode, the time into it)")
    p.add_argument("--epochs", type=int, default=14, help="passes over the training windows")
    p.add_argument("--batch", type=int, default=64, help="windows per step")
    p.add_argument("--lr", type=float, default=None,
                   help="peak learning rate (one-cycle; default 3e-3, or 1e-3 with --init)")
    p.add_argument("--init", nargs="?", const="default", default=None, metavar="MODEL",
                   help="fine-tune: start from this trained model's weights (no MODEL: the packaged default), "
                        "with its network, features and episode settings")
    p.add_argument("--seed", type=int, default=0, help="initial weights and sampling: the same seed, the same model file")


def feature_config(args):
    from .classify.features import FeatureConfig

    kind = "image" if args.model == "resnet" else "waveform"
    return FeatureConfig(kind=kind, variant=args.variant, scales=args.scales, cols=args.cols,
                         timing=args.timing and kind == "image", scale=getattr(args, "scale", "adc"),
                         # newtons span 0.01-50 N where the placeholder's volts-times-2 span ~1e-4-0.1
                         force_ref=1e-2 if getattr(args, "force", "placeholder") == "profile" else 1e-4)


def add_data_arguments(p: argparse.ArgumentParser) -> None:
    g = p.add_argument_group("data")
    add_recording_arguments(g)
    g.add_argument("--holdout", action="append", default=[], metavar="NAME",
                   help="kept out of training, to measure the model on: a participant or a recording's file stem "
                        "(repeatable), 'time' (the last part of every labelled span) or 'none' (train on "
                        "everything); default: the last recording's people, else the last recording, else time")
    g.add_argument("--holdout-fraction", type=float, default=0.25, metavar="F",
                   help="with --holdout time: the fraction of each labelled span held out")
    g.add_argument("--train-participants", type=int, default=32, metavar="N", help="simulated training participants")
    g.add_argument("--test-participants", type=int, default=10, metavar="N", help="simulated held-out participants")
    g.add_argument("--duration", type=float, default=10.0, metavar="S", help="seconds of each of the 24 labels per participant")
    g.add_argument("--train-population", type=int, default=1, metavar="SEED", help="population seed of the training people")
    g.add_argument("--test-population", type=int, default=2, metavar="SEED", help="population seed of the held-out people")
    g.add_argument("--pad", metavar="P:K", default=None,
                   help="every simulated participant (training and held out) on one pad: pad K of population "
                        "P of bioai2d.sensor.pads (with --init: a few people of a pad the model never saw)")
    g.add_argument("--pads", action="store_true",
                   help="every simulated participant (training and held out) on a pad of their own, drawn from "
                        "the ranges of bioai2d.sensor.pads: a model for pads it never saw")
    g.add_argument("--cache", default=".bioai2d-cache", metavar="DIR", help="where windows are cached ('' = nowhere)")
    g.add_argument("--workers", type=int, default=2, help="processes simulating participants")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = DefaultsFormatter
    out = p.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", metavar="MODEL.onnx", help="the model file to write")
    out.add_argument("--suite", metavar="DIR", help="train every row of the eval table into DIR")
    add_recipe_arguments(p)
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    p.add_argument("--ensemble", nargs="+", metavar="MODEL",
                   help="train nothing: write --out as the average of these trained models "
                        "(same features; needs the onnx package, not torch)")
    add_data_arguments(p)


def load_data(args, config, log):
    """(train, held-out, what was held out: a dict for the metadata) WindowSets, from recordings or the simulator."""
    from .classify import dataset, split

    if args.recordings:
        if args.pads or args.pad is not None:
            raise UserError("--pads and --pad draw simulated pads; your recordings are of your own pad")
        h = split.parse(args.holdout, args.holdout_fraction)
        train, test, h = split.split(dataset.from_recordings(recording_pairs(args), config), h)
        log(h.describe())
        return train, test, h.to_dict()
    if args.holdout:
        raise UserError("--holdout is for --recording data (the simulated held-out people are --test-population)")
    cache = Path(args.cache) if args.cache else None
    for n, what in ((args.train_participants, "--train-participants"), (args.test_participants, "--test-participants")):
        if n < 1:
            raise UserError(f"{what}: need at least 1")
    if args.train_population == args.test_population:
        raise UserError("--train-population and --test-population must differ (held-out people must be new)")
    pad = simulated_pad(args)
    tr = dataset.simulated(dataset.SimSpec(args.train_population, args.train_participants, args.duration,
                                           pads=args.pads, pad=pad), config, cache, args.workers, log)
    te = dataset.simulated(dataset.SimSpec(args.test_population, args.test_participants, args.duration,
                                           pads=args.pads, pad=pad), config, cache, args.workers, log)
    return tr, te, {"by": "population", "population": args.test_population}


def simulated_pad(args: argparse.Namespace) -> tuple[int, int] | None:
    """``--pad P:K`` as a pair (None without it); it and ``--pads`` exclude each other."""
    from .sensor.pads import parse_pad

    pad = parse_pad(args.pad) if args.pad is not None else None
    if pad is not None and args.pads:
        raise UserError("--pad (one pad for everyone) and --pads (a pad each) exclude each other")
    return pad


def people(ws) -> str:
    n = len(ws.participants)
    return f"{n} {'person' if n == 1 else 'people'}"


def train_one(arch: str, fc, train, test, config, args, out: Path, log, holdout: dict[str, Any] | None = None) -> dict:
    import numpy as np

    from .classify import train as T
    from .classify.dataset import DETECTOR
    from .classify.evaluate import featurize, scores
    from .classify.labels import EMOTIONS, GESTURES
    from .classify.model import FORMAT

    n = train.signal.shape[1]
    shape = fc.input_shape(n)
    log(f"{out.name}: {arch} on {fc.kind} {fc.variant if fc.kind == 'image' else ''}"
        f"{'+timing' if fc.timing else ''} {shape}, "
        f"{len(train)} training windows ({people(train)}), {len(test)} held out ({people(test)})")
    Xtr, _ = featurize(train, fc, config.window_s)
    Xte, _ = featurize(test, fc, config.window_s)
    init = getattr(args, "init_path", None)
    lr = args.lr if args.lr is not None else (1e-3 if init is not None else 3e-3)
    net, hist = T.train_net(arch, Xtr, train.joint, epochs=args.epochs, batch=args.batch, lr=lr, seed=args.seed,
                            threads=args.threads, log=log, X_val=Xte, y_val=test.joint, init=init)
    P = T.predict(net, Xte)
    acc = None
    if len(test):
        s = scores(P, test.gesture, test.emotion)
        acc = {"gesture": s.gesture, "emotion": s.emotion, "joint": s.joint}
        log(f"  held-out windows: gesture {100 * s.gesture:.2f} %, emotion {100 * s.emotion:.2f} %, "
            f"joint (both right) {100 * s.joint:.2f} %")
    meta = {
        "format": FORMAT, "version": 1, "model": arch, "params": T.n_params(net),
        "labels": {"gestures": list(GESTURES), "emotions": list(EMOTIONS)},
        "features": fc.to_dict(), "episodes": config.to_dict(), "rate": train.rate, "factor": train.factor,
        "window": n, "input_shape": list(shape), "detector": DETECTOR,
        "training": {
            "command": "bioai2d train " + " ".join(shlex.quote(a) for a in sys.argv[2:]) if sys.argv[1:2] == ["train"] else "",
            "data": ("simulated" if not args.recordings else "recordings"),
            "population": None if args.recordings else args.train_population,
            "pads": bool(getattr(args, "pads", False)) and not args.recordings,
            "pad": None if args.recordings or args.pad is None else args.pad,
            "heldout_population": None if args.recordings else args.test_population,
            "holdout": holdout,
            "train_windows": len(train), "train_participants": len(train.participants),
            "heldout_windows": len(test), "heldout_participants": len(test.participants),
            "epochs": args.epochs, "seed": args.seed, "lr": lr,
            "init": None if init is None else {"model": Path(init).name,
                                               "training": getattr(args, "init_training", None)},
            "heldout_window_accuracy": acc,
        },
    }
    out.parent.mkdir(parents=True, exist_ok=True)
    # the run time is not in the model file: the same command must give the same bytes
    T.export_onnx(net, shape, out, meta)
    # the ONNX graph must compute what torch computed (the suite's own check; tests do it too)
    from .classify.model import load_model

    m = load_model(out)
    diff = float(np.abs(m.predict(Xte[:256]) - P[:256]).max()) if len(Xte) else 0.0
    meta["training"].update(onnx_max_abs_diff=diff, seconds=round(hist["seconds"], 1))
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    log(f"  wrote {out} ({out.stat().st_size / 1024:.0f} KB; ONNX vs torch max |dp| {diff:.2e}) in {hist['seconds']:.0f} s")
    return meta


def run(args: argparse.Namespace) -> int:
    if args.ensemble:
        if not args.out:
            raise UserError("--ensemble needs --out (the model file to write)")
        from .classify.ensemble import ensemble

        meta = ensemble([Path(x) for x in args.ensemble], Path(args.out))
        print(f"wrote {args.out}: {meta['model']}, {meta['params']} parameters", file=sys.stderr)
        return 0
    from .classify.train import require_torch

    require_torch()  # before any work: a clear message if torch is missing
    from .classify.episodes import EpisodeConfig
    from .classify.features import FeatureConfig

    def log(s: str) -> None:
        print(s, file=sys.stderr, flush=True)

    config = EpisodeConfig(force=args.force)
    fc = None
    if args.init is not None:
        if args.suite:
            raise UserError("--init fine-tunes one model; it does not go with --suite")
        fc, config = _init_model(args, log)
    t0 = time.perf_counter()
    train, test, holdout = load_data(args, config, log)
    log(f"data: {len(train)} training and {len(test)} held-out windows in {time.perf_counter() - t0:.0f} s")
    if args.suite:
        out_dir = Path(args.suite)
        for name, (arch, kw) in SUITE.items():
            fc = FeatureConfig(**{"scales": args.scales, "cols": args.cols, **kw})
            train_one(arch, fc, train, test, config, args, out_dir / f"{name}.onnx", log, holdout)
        return 0
    train_one(args.model, fc or feature_config(args), train, test, config, args, Path(args.out), log, holdout)
    return 0


def _init_model(args: argparse.Namespace, log):
    """--init: the model to start from; its network, features and episodes are the run's."""
    from .classify.dataset import DETECTOR
    from .classify.model import default_model_path, load_model

    path = default_model_path() if args.init == "default" else Path(args.init)
    m = load_model(path)  # a bad file: one line naming it
    if m.meta.get("model") not in ("resnet", "tcn"):
        raise UserError(f"{path}: --init takes a resnet or tcn model, this is {m.meta.get('model')!r}")
    if m.meta.get("detector") != DETECTOR:
        raise UserError(f"{path}: its episodes were cut with other detector settings ({m.meta.get('detector')}); "
                        f"bioai2d train cuts them with {DETECTOR}")
    args.model = m.meta["model"]
    args.init_path = path
    args.init_training = {k: m.meta.get("training", {}).get(k) for k in ("population", "pads", "train_participants")}
    log(f"fine-tuning {path} ({args.model}, {m.features.variant if m.features.kind == 'image' else 'waveform'})")
    return m.features, m.episodes
