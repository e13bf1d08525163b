"""Leave-one-person-out cross-validation (``bioai2d eval --cv``; needs torch).

A user with a few people's labelled recordings has no second population to measure on: so each
person is held out in turn, a network is trained on all the others with the same recipe, and it
is scored on the held-out person at every level of :mod:`bioai2d.classify.evaluate` (episode in
context, episode, window, 2 s and 5 s stretches, trial). The figure to expect on a new person is
the mean over the folds, each person weighing the same, and the spread between them (sample
standard deviation, min and max) says how much it depends on who that is. The 24-label confusion
matrix sums the folds' verdicts at the headline level.

Features do not depend on the training, so every window is featurized once.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

from ..errors import UserError
from .dataset import WindowSet
from .evaluate import HEADLINE, LEVELS, Scores, confusion, featurize, level_scores, triple
from .features import FeatureConfig


@dataclass(frozen=True)
class Recipe:
    """How each fold's network is trained (the flags of ``bioai2d train``)."""

    arch: str
    features: FeatureConfig
    epochs: int = 14
    batch: int = 64
    lr: float = 3e-3
    seed: int = 0
    threads: int = 2


@dataclass
class Fold:
    person: str
    train_windows: int
    levels: dict[str, Scores]


@dataclass
class CvResult:
    folds: list[Fold]
    confusion: np.ndarray  # (24, 24) at the headline level, summed over the folds


def cross_validate(ws: WindowSet, recipe: Recipe, window_s: float,
                   log: Callable[[str], None] = lambda s: None) -> CvResult:
    from . import train as T

    if len(ws.participants) < 2:
        raise UserError(f"--cv holds out each person in turn: it needs recordings of at least 2 people "
                        f"(found {len(ws.participants)}: {', '.join(ws.participants)})")
    X, _ = featurize(ws, recipe.features, window_s)
    folds, cm = [], 0
    for g, person in enumerate(ws.participants):
        test = ws.group == g
        log(f"fold {g + 1}/{len(ws.participants)}: {person} held out ({int(test.sum())} windows), "
            f"training on {int((~test).sum())} windows of {len(ws.participants) - 1} others")
        net, _ = T.train_net(recipe.arch, X[~test], ws.joint[~test], epochs=recipe.epochs, batch=recipe.batch,
                             lr=recipe.lr, seed=recipe.seed, threads=recipe.threads, log=log)
        held = ws.subset(test)
        levels, data = level_scores(held, T.predict(net, X[test]))
        cm = cm + confusion(*data[HEADLINE])
        folds.append(Fold(person, int((~test).sum()), levels))
    return CvResult(folds, np.asarray(cm))


def spread(values: list[float]) -> dict[str, float]:
    """Mean, sample standard deviation (0 for one value), min and max."""
    v = np.asarray(values, dtype=np.float64)
    return {"mean": float(v.mean()), "sd": float(v.std(ddof=1)) if len(v) > 1 else 0.0,
            "min": float(v.min()), "max": float(v.max())}


def summary(res: CvResult) -> dict[str, dict[str, dict[str, float]]]:
    """level -> gesture / emotion / joint -> spread over the folds (accuracies in [0, 1])."""
    return {lvl: {k: spread([getattr(f.levels[lvl], k) for f in res.folds]) for k in ("gesture", "emotion", "joint")}
            for lvl in LEVELS}


def rows(res: CvResult) -> dict[str, Any]:
    """The result as plain data (``--json``)."""
    return {"headline": HEADLINE, "summary": summary(res),
            "folds": [{"person": f.person, "train_windows": f.train_windows,
                       **{lvl: vars(f.levels[lvl]) for lvl in LEVELS}} for f in res.folds],
            "confusion_joint": res.confusion.tolist()}


def table(res: CvResult, levels: tuple[str, ...] = (HEADLINE, "episode", "trial")) -> str:
    """One row per held-out person: gesture / emotion / joint in % (and the count of units)."""
    out = ["| held out | " + " | ".join(f"{lvl}{' (headline)' if lvl == HEADLINE else ''}" for lvl in levels) + " |",
           "|" + "---|" * (len(levels) + 1)]
    for f in res.folds:
        out.append(f"| {f.person} | " + " | ".join(f"{triple(f.levels[lvl], 1)} ({f.levels[lvl].n})" for lvl in levels)
                   + " |")
    return "\n".join(out)


def summary_table(res: CvResult) -> str:
    """Per level (unit): the mean ± sd over the held-out people, and the joint's min-max, in %."""
    s = summary(res)
    out = ["| unit | gesture | emotion | joint (both right) | joint min-max |", "|---|---|---|---|---|"]
    for lvl in LEVELS:
        cells = [f"{100 * s[lvl][k]['mean']:.1f} ± {100 * s[lvl][k]['sd']:.1f}" for k in ("gesture", "emotion", "joint")]
        out.append(f"| {lvl}{' (headline)' if lvl == HEADLINE else ''} | " + " | ".join(cells)
                   + f" | {100 * s[lvl]['joint']['min']:.1f}-{100 * s[lvl]['joint']['max']:.1f} |")
    return "\n".join(out)
