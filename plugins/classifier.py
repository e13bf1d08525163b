"""``classifier``: gesture and emotion verdicts from the touch episodes (ONNX, off the event loop).

A thin adapter over the kernels of :mod:`bioai2d.classify`:

* :class:`~bioai2d.classify.frontend.EpisodeFrontEnd` finds the spikes and
  touches in the bandpassed samples (the ``spike_detector`` and ``locator``
  kernels, with the settings the model was trained with) and cuts episodes
  out of them (start at a spike, end after a quiet gap) into 1 s windows of
  the decimated channel sum, with the window's spikes and touches. It does
  so from the one ordered sample stream, not from the graph's spike and
  touch edges, so that the verdicts are a function of the sample indices
  alone, whatever the block size (frontend.py says why);
* :class:`~bioai2d.classify.features.Featurizer` turns a window into the
  model's input (a CWT image with the spike frequency and the force painted in,
  or a waveform: whatever the model file says);
* onnxruntime runs the model (``threads`` intra-op threads);
* :class:`~bioai2d.classify.labels.ContextAccumulator` combines the windows
  of an episode so far with those of the earlier episodes of the same ongoing
  gesture in the last ``context_s`` seconds (a pat, slap or press is many
  short episodes; one of them says little about the emotion behind it).

Every window of an episode yields one ``gesture`` and one ``emotion`` verdict
on the episode so far, in its context (same ``start``: the agent pairs them,
and asks again only if a later window changes the emotion), with the marginal
probabilities, the joint label (``stroke/positive``: the pair of the two verdicts, so it never
contradicts them) with its probability in the 24-way output, and
the number of windows of evidence behind it (``windows``).

Input: ``samples``, the bandpassed blocks (``filter.filtered``). The model
file (``model``; default: the one shipped in the package, trained on
simulated data) is loaded and checked in ``prepare()``: a missing, non-ONNX or
wrongly shaped file fails the load with a clear message, and a reload to such
a file fails and keeps the running model. Features and inference (~1-2 ms a
window) run in a worker thread, never on the event loop; the per-block
bookkeeping (the front end's detector, the decimator, the episode windows:
~10-30 us a block) runs on the loop, and a block hands work to the thread
only when it finishes a window (two a second while someone touches the pad),
not on every block: a hand-off costs more than a quiet block's work. Its only
outputs are ``gesture`` and ``emotion``, so the runtime's demand pruning runs
it only while something consumes them.
"""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from bioai2d.classify.episodes import EpisodeConfig, EpisodeEnd, Window
from bioai2d.classify.features import Featurizer
from bioai2d.classify.frontend import EpisodeFrontEnd, FrontEndState
from bioai2d.classify.labels import (
    CONTEXT_GAP_S,
    CONTEXT_S,
    ContextAccumulator,
    marginals,
)
from bioai2d.classify.model import (
    ClassifierModel,
    ModelError,
    default_model_path,
    load_model,
)
from bioai2d.dsp.ratio import RatioMap
from bioai2d.errors import ConfigError, InputError, Problem
from bioai2d.messages import Emotion, Gesture, Message, SampleBlock
from bioai2d.sensor.film import film_for_profile
from bioai2d.stage import Emitted, StageContext, StageParams, Transform


@dataclass(frozen=True)
class ClassifierHandover:
    """What a classifier hands its successor: the segmentation and the evidence so far."""

    rate: float
    episodes: EpisodeConfig
    state: FrontEndState
    acc: dict | None  # ContextAccumulator.state()
    labels: int
    counters: dict[str, float]


class Classifier(Transform):
    description: ClassVar[str] = "gesture (8) and emotion (3) of each touch episode: CWT features + ONNX model"
    inputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}
    outputs: ClassVar[dict[str, type[Message]]] = {"gesture": Gesture, "emotion": Emotion}
    # Not offloaded as a whole: process() returns a coroutine that runs the
    # features and the model in a worker thread when a block finishes a window.
    offload: ClassVar[bool] = False

    class Params(StageParams):
        model: str | None = Field(None, description="ONNX model file (relative to the config); default: the packaged model, trained on simulated data")
        threads: int = Field(1, ge=1, le=64, description="onnxruntime intra-op CPU threads")
        calibration: str | None = Field(
            None, description="a model whose force is in newtons (trained with --force profile) reads it on this "
                              "calibration's force curve (bioai2d calibrate with a force column); default: the "
                              "scene profile's")
        gap_s: float | None = Field(None, gt=0, le=60, allow_inf_nan=False, description="quiet time that ends an episode (s); default: the model's")
        lag_s: float | None = Field(None, gt=0, le=10, allow_inf_nan=False, description="decide about a sample this long after it (s; > the detector's refractory time); default: the model's")
        context_s: float = Field(CONTEXT_S, ge=0, le=600, allow_inf_nan=False, description="also use the earlier episodes of the same gesture from this many seconds back (0 = each episode alone)")
        context_gap_s: float = Field(CONTEXT_GAP_S, gt=0, le=600, allow_inf_nan=False, description="this long from one episode's last window to the next episode's first starts the context afresh (s)")

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self.model: ClassifierModel | None = None
        self.seg: EpisodeFrontEnd | None = None
        self.featurizer: Featurizer | None = None
        self.acc: ContextAccumulator | None = None
        self._force_curve = None  # the calibration's, for a newton-force model
        self.counters: dict[str, float] = {"windows": 0, "episodes": 0, "verdicts": 0, "late": 0, "spikes": 0,
                                           "feature_s": 0.0, "inference_s": 0.0}

    # ------------------------------------------------------------ lifecycle
    def prepare(self) -> None:
        p = self.params
        path = self.ctx.resolve(p.model) if p.model else default_model_path()
        # Raises ModelError (a UserError) for a missing / non-ONNX / wrongly shaped file:
        # at load that stops the daemon with the message, at a reload it keeps the old graph.
        self.model = load_model(path, threads=p.threads)
        rate = getattr(getattr(self.ctx.profile, "adc", None), "rate", None)
        if rate is not None and abs(float(rate) - self.model.rate) > 1e-9 * self.model.rate:
            # caught here rather than at the first block: a model for another rate cannot work at all
            raise ModelError.at(path, 0, f"classifier model: trained on {self.model.rate:g} Hz windows, but the "
                                         f"scene's sensor samples at {float(rate):g} Hz; train one for it "
                                         f"(bioai2d train, docs/classifier.md)")
        if p.calibration is not None:
            from bioai2d.locate.calibration import Calibration, calibration_file

            cal_path = calibration_file(self.ctx, p.calibration)
            cal = Calibration.load(cal_path)
            cal.check_profile(self.ctx.profile, str(cal_path))
            if cal.force is None:
                raise ConfigError(Problem(str(cal_path), 0, f"{self.ctx.node}: this calibration has no force curve "
                                                            "(bioai2d calibrate with a force column makes one)"))
            self._force_curve = cal.force
        ep = self.model.episodes
        over = {k: v for k, v in (("gap_s", p.gap_s), ("lag_s", p.lag_s)) if v is not None}
        self.episodes = EpisodeConfig(**{**ep.to_dict(), **over}) if over else ep

    def _start(self, rate: float) -> None:
        m = self.model
        assert m is not None
        if abs(rate - m.rate) > 1e-9 * m.rate:
            raise InputError(f"{self.ctx.node}: the model {m.path.name} was trained on {m.rate:g} Hz windows; "
                             f"the samples come at {rate:g} Hz")
        detector = m.meta.get("detector") or {}
        curve = None
        if self.episodes.force == "profile":  # newtons, as the model was trained: the calibration's, else the profile's
            from bioai2d.locate.force import profile_curve

            curve = self._force_curve or profile_curve(self.ctx.profile)
        self.seg = EpisodeFrontEnd(rate, self.episodes, detector, RatioMap.from_film(film_for_profile(self.ctx.profile)),
                                   force_curve=curve)
        sg = self.seg.segmenter
        if sg.window // sg.factor != m.window:
            raise InputError(f"{self.ctx.node}: windows of {sg.window // sg.factor} samples, "
                             f"the model wants {m.window}")
        self.featurizer = Featurizer(m.features, m.window, rate / sg.factor, self.episodes.window_s)
        p = self.params
        self.acc = ContextAccumulator(len(m.joint_labels), len(m.gestures), int(round(p.context_s * rate)),
                                      int(round(p.context_gap_s * rate)))

    # ------------------------------------------------------------ messages
    def process(self, port: str, msg: Message) -> Emitted:
        if not isinstance(msg, SampleBlock):
            raise InputError(f"{self.ctx.node}: expected a SampleBlock on {port!r}, got {type(msg).__name__}")
        if msg.data.ndim != 2 or msg.data.shape[1] != 4:
            raise InputError(f"{self.ctx.node}: the classifier needs the 4 electrode channels, got {msg.data.shape}")
        if self.seg is None:
            self._start(float(msg.rate))
        elif msg.rate != self.seg.rate:
            raise InputError(f"{self.ctx.node}: sample rate changed from {self.seg.rate:g} to {msg.rate:g} Hz")
        return self._dispatch(self.seg.step(msg.index, msg.data))

    def flush(self) -> Emitted:
        return self._dispatch(self.seg.flush()) if self.seg is not None else []

    def _dispatch(self, items: list) -> Emitted:
        """No window: the (empty) result at once, on the loop. Windows: a coroutine the runtime
        awaits, which classifies them in a worker thread (the node takes its next block only
        after it, so the verdicts keep their order)."""
        if not items:
            return []
        if not any(isinstance(it, Window) for it in items):
            return self._verdicts(items)
        return self._in_thread(items)

    async def _in_thread(self, items: list) -> Emitted:
        return await asyncio.to_thread(self._verdicts, items)

    def _verdicts(self, items: list) -> list[tuple[str, Message]]:
        out: list[tuple[str, Message]] = []
        m, fz, seg = self.model, self.featurizer, self.seg
        for it in items:
            if isinstance(it, EpisodeEnd):
                self.counters["episodes"] += 1
                continue
            assert isinstance(it, Window)
            t0 = time.perf_counter()
            x = fz(it)
            t1 = time.perf_counter()
            joint = m.predict(x[None])[0]
            self.counters["feature_s"] += t1 - t0
            self.counters["inference_s"] += time.perf_counter() - t1
            self.counters["windows"] += 1
            p, n = self.acc.add(it.episode, it.start, it.end, joint)
            out.extend(self._messages(it, p, n))
        self.counters["late"] = seg.segmenter.state.late if seg is not None else 0
        return out

    def _messages(self, w: Window, p: np.ndarray, n: int) -> list[tuple[str, Message]]:
        m = self.model
        pg, pe = marginals(p, len(m.gestures), len(m.emotions))
        # the joint label is the pair of the two verdicts (not the 24-way argmax, which can name
        # another emotion than the emotion event itself), its probability that pair's
        g, e = int(pg.argmax()), int(pe.argmax())
        j = g * len(m.emotions) + e
        joint, jp = m.joint_labels[j], float(p[j])
        common = dict(index=w.end, rate=w.rate, start=w.episode, joint=joint, joint_prob=jp, windows=n)
        gm = Gesture(label=m.gestures[g], probs=tuple(zip(m.gestures, map(float, pg))), **common)
        em = Emotion(label=m.emotions[e], probs=tuple(zip(m.emotions, map(float, pe))), **common)
        self.counters["verdicts"] += 1
        return [("gesture", gm), ("emotion", em)]

    def metrics(self) -> dict[str, float]:
        c = self.counters
        n = max(c["windows"], 1)
        return {"windows": c["windows"], "episodes": c["episodes"], "late_spikes": c["late"],
                "spikes": self.seg.spikes if self.seg is not None else 0,
                "feature_ms": 1e3 * c["feature_s"] / n, "inference_ms": 1e3 * c["inference_s"] / n}

    # ------------------------------------------------------------ hot-swap
    def state(self) -> Any:
        if self.seg is None:
            return None
        return ClassifierHandover(self.seg.rate, self.episodes, self.seg.state.copy(),
                                  self.acc.state() if self.acc is not None else None,
                                  len(self.model.joint_labels), dict(self.counters))

    def restore(self, state: Any) -> None:
        """Continue the predecessor's segmentation if the episode settings are the same (the
        open episode goes on; the evidence so far is kept if the new model has the same labels);
        otherwise start afresh at the next block."""
        if not isinstance(state, ClassifierHandover):
            return
        self.counters.update({k: v for k, v in state.counters.items() if k in self.counters})
        if state.episodes != self.episodes:
            return
        self._start(state.rate)
        self.seg.adopt(state.state)
        if state.acc is not None and state.labels == len(self.model.joint_labels):
            self.acc.restore(state.acc)
