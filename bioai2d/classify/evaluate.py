"""Accuracy, confusion matrices and run time: the ``eval`` command's work (no torch: ONNX only).

Accuracy is reported at several levels (units of what is classified), on
participants held out of training:

* ``window``: each 1 s window on its own;
* ``episode``: the stage's verdict at the end of an episode from that episode's
  windows alone (bioai2d.classify.labels.VerdictAccumulator);
* ``context`` (the headline): the stage's verdict at the end of each episode
  with the context of the same ongoing gesture (the windows of the earlier
  episodes of that gesture in the last ``context_s`` = 10 s;
  bioai2d.classify.labels.ContextAccumulator), replayed causally over each
  held-out person's whole session, so a new gesture or emotion starts with
  little context and the previous trial can mislead it, as live;
* ``context_window``: the same verdict after every window (what the stage emits);
* ``seg2s``, ``seg5s``: consecutive 2 s and 5 s stretches of one labelled
  trial, their windows combined: the seed's unit, an image spanning several
  seconds of one 20 s action (Supp. Fig. 23a: the spike frequency "calculated
  every 1 s" is painted along the image), whose length the seed does not give;
* ``trial``: all the windows of one labelled gesture span (10 s of one
  gesture with one emotion; the seed's protocol has 20 s, Supp. Fig. 24b).

Run time per window is measured on one thread: features (CWT or waveform
scaling) and inference separately, median over the held-out windows.
:func:`rows` gives a list of reports as plain data (``bioai2d bench`` may use it).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .dataset import WindowSet
from .features import FeatureConfig, Featurizer
from .labels import (
    CONTEXT_GAP_S,
    CONTEXT_S,
    EMOTIONS,
    GESTURES,
    JOINT,
    combine,
    in_context,
    marginals,
    predicted_joint,
)

#: The levels, in the table's order; HEADLINE is the one the targets are judged on.
LEVELS = ("window", "episode", "context_window", "context", "seg2s", "seg5s", "trial")
HEADLINE = "context"
#: The context lengths eval sweeps (s; 0 = the episode alone).
CONTEXT_SWEEP = (0.0, 2.0, 5.0, 10.0, 20.0)


def featurize(ws: WindowSet, fc: FeatureConfig, window_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Features of every window, and the per-window time (s) it took."""
    fz = Featurizer(fc, ws.signal.shape[1], ws.rate / ws.factor, window_s)
    X = np.empty((len(ws), *fz.shape), np.float32)
    dt = np.empty(len(ws))
    for i in range(len(ws)):
        t0 = time.perf_counter()
        X[i] = fz.features(ws.signal[i], ws.window_spikes(i), ws.window_touches(i), int(ws.start[i]), int(ws.end[i]),
                           int(ws.episode[i]), int(ws.prev_last[i]))
        dt[i] = time.perf_counter() - t0
    return X, dt


@dataclass
class Scores:
    gesture: float
    emotion: float
    joint: float
    n: int


def triple(s: Scores, digits: int = 2) -> str:
    """``gesture / emotion / joint`` in %, as the tables print them."""
    return f"{100 * s.gesture:.{digits}f} / {100 * s.emotion:.{digits}f} / {100 * s.joint:.{digits}f}"


def scores(joint_probs: np.ndarray, g_true: np.ndarray, e_true: np.ndarray) -> Scores:
    """Accuracy of the gesture verdicts, the emotion verdicts and of both at once ("joint": the
    gesture and the emotion right), each verdict its marginal's most probable label."""
    pg, pe = marginals(joint_probs)
    g_ok, e_ok = pg.argmax(-1) == g_true, pe.argmax(-1) == e_true
    if not len(g_true):
        return Scores(float("nan"), float("nan"), float("nan"), 0)
    return Scores(float(g_ok.mean()), float(e_ok.mean()), float((g_ok & e_ok).mean()), int(len(g_true)))


def confusion(probs: np.ndarray, g_true: np.ndarray, e_true: np.ndarray) -> np.ndarray:
    """(24, 24) counts, rows the true joint label, columns the verdicts' (gesture, emotion) pair."""
    cm = np.zeros((len(JOINT), len(JOINT)), np.int64)
    np.add.at(cm, (g_true * len(EMOTIONS) + e_true, predicted_joint(probs)), 1)
    return cm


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
    levels: dict[str, Scores]
    feat_ms: float
    infer_ms: float
    size_kb: float
    confusion: np.ndarray = field(repr=False, default=None)  # (24, 24) at the HEADLINE level, rows = truth
    sweep: dict[float, Scores] = field(default_factory=dict)  # context_s -> per-episode verdict in context
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def window(self) -> Scores:
        return self.levels["window"]

    @property
    def episode(self) -> Scores:
        return self.levels["episode"]

    @property
    def trial(self) -> Scores:
        return self.levels["trial"]

    @property
    def headline(self) -> Scores:
        return self.levels[HEADLINE]


def keys(ws: WindowSet) -> tuple[np.ndarray, np.ndarray]:
    """Episode and trial keys unique over the whole set (participants' episodes may share a start index)."""
    ep = ws.group.astype(np.int64) * (1 << 40) + ws.episode
    _, ep_key = np.unique(np.stack([ep, ws.span]), axis=1, return_inverse=True)
    return ep_key.ravel(), ws.span


def segment_keys(ws: WindowSet, seconds: float) -> np.ndarray:
    """Consecutive ``seconds``-long stretches of each trial (by window start, from its first window)."""
    first = np.full(int(ws.span.max()) + 1 if len(ws) else 0, np.iinfo(np.int64).max)
    np.minimum.at(first, ws.span, ws.start)
    seg = (ws.start - first[ws.span]) // max(1, int(round(seconds * ws.rate)))
    _, k = np.unique(np.stack([ws.span, seg]), axis=1, return_inverse=True)
    return k.ravel()


def context_verdicts(ws: WindowSet, P: np.ndarray, context_s: float = CONTEXT_S,
                     gap_s: float = CONTEXT_GAP_S) -> tuple[np.ndarray, np.ndarray]:
    """The stage's verdict after every window, with context (per window: probs, evidence count),
    replayed over each participant's windows in index order."""
    out = np.empty(P.shape, np.float64)
    count = np.zeros(len(ws), np.int64)
    for g in np.unique(ws.group):
        idx = np.flatnonzero(ws.group == g)
        idx = idx[np.lexsort((ws.k[idx], ws.start[idx]))]
        out[idx], count[idx] = in_context(ws.episode[idx], ws.start[idx], ws.end[idx], P[idx],
                                          int(round(context_s * ws.rate)), int(round(gap_s * ws.rate)))
    return out, count


def last_of_episode(ws: WindowSet, ep_key: np.ndarray) -> np.ndarray:
    """Index of each episode's last window (the stage's final verdict on it), in episode-key order."""
    order = np.lexsort((ws.start, ep_key))
    last = np.flatnonzero(np.r_[np.diff(ep_key[order]) != 0, True])
    return order[last]


def level_scores(ws: WindowSet, P: np.ndarray, context_s: float = CONTEXT_S,
                 gap_s: float = CONTEXT_GAP_S) -> tuple[dict[str, Scores], dict[str, tuple]]:
    """Scores at every level of :data:`LEVELS`, and each level's (probs, gesture, emotion)."""
    ep_key, tr_key = keys(ws)
    C, _ = context_verdicts(ws, P, context_s, gap_s)
    last = last_of_episode(ws, ep_key)
    data = {
        "window": (P, ws.gesture, ws.emotion),
        "episode": grouped(ws, P, ep_key),
        "context_window": (C, ws.gesture, ws.emotion),
        "context": (C[last], ws.gesture[last], ws.emotion[last]),
        "seg2s": grouped(ws, P, segment_keys(ws, 2.0)),
        "seg5s": grouped(ws, P, segment_keys(ws, 5.0)),
        "trial": grouped(ws, P, tr_key),
    }
    return {k: scores(*data[k]) for k in LEVELS}, data


def evaluate(model, ws: WindowSet, name: str = "", sweep: tuple[float, ...] = CONTEXT_SWEEP) -> Report:
    """``model``: a loaded :class:`~bioai2d.classify.model.ClassifierModel`."""
    fc = model.features
    X, feat_dt = featurize(ws, fc, model.episodes.window_s)
    P = np.empty((len(ws), len(JOINT)), np.float32)
    inf_dt = np.empty(len(ws))
    for i in range(len(ws)):  # one at a time, as the stage does
        t0 = time.perf_counter()
        P[i] = model.predict(X[i:i + 1])[0]
        inf_dt[i] = time.perf_counter() - t0
    levels, data = level_scores(ws, P)
    cm = confusion(*data[HEADLINE])
    ep_key, _ = keys(ws)
    last = last_of_episode(ws, ep_key)
    sw = {c: scores(context_verdicts(ws, P, c)[0][last], ws.gesture[last], ws.emotion[last]) for c in sweep}
    feats = fc.variant + ("+timing" if fc.timing else "") if fc.kind == "image" else "waveform (voltage, charge)"
    if fc.kind == "image":
        feats += f" {fc.scales}x{fc.cols}"
    return Report(name or model.path.stem, model.meta.get("model", "?"), feats, levels,
                  float(np.median(feat_dt) * 1e3), float(np.median(inf_dt) * 1e3),
                  model.path.stat().st_size / 1024, cm, sw,
                  extra={"scales": fc.scales if fc.kind == "image" else None,
                         "cols": fc.cols if fc.kind == "image" else None,
                         "params": model.meta.get("params"), "windows": len(ws),
                         "participants": len(ws.participants)})


def rows(reports: list[Report]) -> list[dict[str, Any]]:
    """The reports as plain data (one dict per model): accuracies per level in [0, 1] with their
    counts, the headline level, run time per window (ms), size, and the context sweep."""
    return [{"name": r.name, "model": r.model, "features": r.features, "feature_ms": r.feat_ms,
             "inference_ms": r.infer_ms, "total_ms": r.feat_ms + r.infer_ms, "size_kb": r.size_kb,
             "headline": HEADLINE, **{lvl: vars(r.levels[lvl]) for lvl in LEVELS},
             "context_sweep": {f"{c:g}": vars(s) for c, s in r.sweep.items()}, **r.extra} for r in reports]


def table(reports: list[Report]) -> str:
    """The analogue of Supp. Table 4 at every level (gesture / emotion / joint accuracy in %)."""
    head = ("| name | model | features | " + " | ".join(f"{lvl}{' (headline)' if lvl == HEADLINE else ''}"
                                                   for lvl in LEVELS)
            + " | features ms | inference ms | total ms | size KB |")
    out = [head, "|" + "---|" * (len(LEVELS) + 7)]

    for r in reports:
        out.append(f"| {r.name} | {r.model} | {r.features} | " + " | ".join(triple(r.levels[lvl]) for lvl in LEVELS)
                   + f" | {r.feat_ms:.3f} | {r.infer_ms:.3f} | {r.feat_ms + r.infer_ms:.3f} | {r.size_kb:.0f} |")
    return "\n".join(out)


def seed_table(reports: list[Report]) -> str:
    """Supp. Table 4's own layout, at the headline level."""
    out = ["| method | action recognition | affection recognition | total recognition |", "|---|---|---|---|"]
    for r in reports:
        s = r.headline
        out.append(f"| {r.name}: {r.model} ({r.features}) | {100 * s.gesture:.2f} % | {100 * s.emotion:.2f} % | "
                   f"{100 * s.joint:.2f} % |")
    return "\n".join(out)


def tradeoff(reports: list[Report]) -> str:
    """Accuracy against run time, sorted by run time."""
    out = []
    for r in sorted(reports, key=lambda r: r.feat_ms + r.infer_ms):
        out.append(f"  {r.feat_ms + r.infer_ms:7.3f} ms  joint error {100 * (1 - r.headline.joint):6.2f} % "
                   f"({HEADLINE}), {100 * (1 - r.episode.joint):6.2f} % (episode), "
                   f"{100 * (1 - r.window.joint):6.2f} % (window)  {r.size_kb:5.0f} KB  {r.name}")
    return "\n".join(out)


def sweep_table(reports: list[Report]) -> str:
    """Per-episode accuracy in context against the context length (0 = the episode alone)."""
    cs = sorted({c for r in reports for c in r.sweep})
    out = ["| name | " + " | ".join(f"context {c:g} s" for c in cs) + " |", "|" + "---|" * (len(cs) + 1)]
    for r in reports:
        out.append(f"| {r.name} | " + " | ".join(
            triple(r.sweep[c], 1) if c in r.sweep else "" for c in cs) + " |")
    return "\n".join(out)


def per_gesture_table(reports: list[Report]) -> str:
    """Emotion accuracy per true gesture at the headline level (where the emotion errors are)."""
    out = ["| name | " + " | ".join(GESTURES) + " |", "|" + "---|" * (len(GESTURES) + 1)]
    for r in reports:
        c4 = r.confusion.reshape(len(GESTURES), len(EMOTIONS), len(GESTURES), len(EMOTIONS))
        cells = []
        for g in range(len(GESTURES)):
            n = int(c4[g].sum())
            ok = sum(int(c4[g, e, :, e].sum()) for e in range(len(EMOTIONS)))
            cells.append(f"{100 * ok / n:.0f} ({n})" if n else "")
        out.append(f"| {r.name} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def marginal_confusions(cm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    G, E = len(GESTURES), len(EMOTIONS)
    c4 = cm.reshape(G, E, G, E)
    return c4.sum(axis=(1, 3)), c4.sum(axis=(0, 2))
