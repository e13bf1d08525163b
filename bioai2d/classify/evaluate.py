"""Accuracy, confusion matrices and run time: the ``eval`` command's work (no torch: ONNX only).

Accuracy is reported at three levels, on participants held out of training:

* ``window``: each 1 s window on its own (the seed's images);
* ``episode``: the stage's final verdict on an episode (the windows' evidence
  combined, bioai2d.classify.labels.VerdictAccumulator): what the agent
  ends up acting on;
* ``trial``: all the windows of one labelled gesture span (the protocol's 10-20 s
  of one gesture with one emotion), combined the same way.

Run time per window is measured on one thread: features (CWT or waveform
scaling) and inference separately, median over the held-out windows.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .dataset import WindowSet
from .features import Featurizer, FeatureConfig
from .labels import EMOTIONS, GESTURES, JOINT, combine, marginals


def featurize(ws: WindowSet, fc: FeatureConfig, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Features of every window, and the per-window time (s) it took."""
    fz = Featurizer(fc, ws.signal.shape[1], ws.rate / ws.factor, window_s)
    X = np.empty((len(ws), *fz.shape), np.float32)
    dt = np.empty(len(ws))
    for i in range(len(ws)):
        t0 = time.perf_counter()
        X[i] = fz.features(ws.signal[i], ws.window_spikes(i), ws.window_touches(i), int(ws.start[i]), int(ws.end[i]))
        dt[i] = time.perf_counter() - t0
    return X, dt


@dataclass
class Scores:
    gesture: float
    emotion: float
    joint: float
    n: int


def scores(joint_probs: np.ndarray, g_true: np.ndarray, e_true: np.ndarray) -> Scores:
    pg, pe = marginals(joint_probs)
    j_pred = joint_probs.argmax(-1)
    return Scores(float((pg.argmax(-1) == g_true).mean()), float((pe.argmax(-1) == e_true).mean()),
                  float((j_pred == g_true * len(EMOTIONS) + e_true).mean()), int(len(g_true)))


def grouped(ws: WindowSet, P: np.ndarray, key: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Combined verdicts per group of windows (episodes or trials): (probs, gesture, emotion)."""
    order = np.lexsort((ws.start, key))
    k_sorted = key[order]
    cuts = np.flatnonzero(np.diff(k_sorted)) + 1
    probs, g, e = [], [], []
    for idx in np.split(order, cuts):
        probs.append(combine(P[idx]))
        g.append(ws.gesture[idx[0]])
        e.append(ws.emotion[idx[0]])
    return np.array(probs), np.array(g), np.array(e)


@dataclass
class Report:
    name: str
    model: str
    features: str
    window: Scores
    episode: Scores
    trial: Scores
    feat_ms: float
    infer_ms: float
    size_kb: float
    confusion: np.ndarray = field(repr=False, default=None)  # (24, 24) episode level, rows = truth
    extra: dict[str, Any] = field(default_factory=dict)


def keys(ws: WindowSet) -> tuple[np.ndarray, np.ndarray]:
    """Episode and trial keys unique over the whole set (participants' episodes may share a start index)."""
    ep = ws.group.astype(np.int64) * (1 << 40) + ws.episode
    _, ep_key = np.unique(np.stack([ep, ws.span]), axis=1, return_inverse=True)
    return ep_key.ravel(), ws.span


def evaluate(model, ws: WindowSet, name: str = "") -> Report:
    """``model``: a loaded :class:`~bioai2d.classify.model.ClassifierModel`."""
    fc = model.features
    X, feat_dt = featurize(ws, fc, model.episodes.window_s)
    P = np.empty((len(ws), len(JOINT)), np.float32)
    inf_dt = np.empty(len(ws))
    for i in range(len(ws)):  # one at a time, as the stage does
        t0 = time.perf_counter()
        P[i] = model.predict(X[i:i + 1])[0]
        inf_dt[i] = time.perf_counter() - t0
    ep_key, tr_key = keys(ws)
    w = scores(P, ws.gesture, ws.emotion)
    Pe, ge, ee = grouped(ws, P, ep_key)
    Pt, gt, et = grouped(ws, P, tr_key)
    cm = np.zeros((len(JOINT), len(JOINT)), np.int64)
    np.add.at(cm, (ge * len(EMOTIONS) + ee, Pe.argmax(-1)), 1)
    feats = fc.variant if fc.kind == "image" else "waveform (voltage, charge)"
    if fc.kind == "image":
        feats += f" {fc.scales}x{fc.cols}"
    return Report(name or model.path.stem, model.meta.get("model", "?"), feats, w, scores(Pe, ge, ee), scores(Pt, gt, et),
                  float(np.median(feat_dt) * 1e3), float(np.median(inf_dt) * 1e3),
                  model.path.stat().st_size / 1024, cm)


def table(reports: list[Report]) -> str:
    """The analogue of Supp. Table 4 (per level: gesture / emotion / joint accuracy in %)."""
    head = ("| name | model | features | window: gesture / emotion / joint | episode: gesture / emotion / joint | "
            "trial: gesture / emotion / joint | features ms | inference ms | total ms | size KB |")
    rows = [head, "|" + "---|" * 11]

    def f(s: Scores) -> str:
        return f"{100 * s.gesture:.2f} / {100 * s.emotion:.2f} / {100 * s.joint:.2f}"

    for r in reports:
        rows.append(f"| {r.name} | {r.model} | {r.features} | {f(r.window)} | {f(r.episode)} | {f(r.trial)} | "
                    f"{r.feat_ms:.3f} | {r.infer_ms:.3f} | {r.feat_ms + r.infer_ms:.3f} | {r.size_kb:.0f} |")
    return "\n".join(rows)


def marginal_confusions(cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    G, E = len(GESTURES), len(EMOTIONS)
    c4 = cm.reshape(G, E, G, E)
    return c4.sum(axis=(1, 3)), c4.sum(axis=(0, 2))
