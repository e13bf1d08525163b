"""A classifier model file: ONNX with its metadata embedded, checked thoroughly when it is loaded.

The file is all a model needs: the ONNX graph (input ``(batch, *shape)``
float32, output ``(batch, 24)`` probabilities over the joint labels) and, in
its ``metadata_props["bioai2d"]``, a JSON object written by ``bioai2d train``:
the labels, the feature and episode settings, the sample rate the windows
were cut at, the input shape, how it was trained. One file, so a hot-swap
swaps both at once and they cannot drift apart.

:func:`load_model` refuses, with a message that says what is wrong, a file
that is missing, is not ONNX, has no bioai2d metadata, or whose input shape
is not the one its features make (or whose output is not the labels); and it
runs the model once on zeros before saying yes. The ``classifier`` stage
calls it from ``prepare()``, so a bad file fails the load - and a hot-swap to
a bad file fails the reload, keeping the old model running.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .episodes import EpisodeConfig
from .features import FeatureConfig
from .labels import EMOTIONS, GESTURES

FORMAT = "bioai2d-classifier"
META_KEY = "bioai2d"


class ModelError(InputError):
    """A classifier model file that cannot be used (missing, not ONNX, wrong shape, ...)."""


def default_model_path() -> Path:
    """The model shipped in the package (trained on simulated data: docs/classifier.md)."""
    return Path(str(resources.files("bioai2d") / "models" / "default.onnx"))


@dataclass
class ClassifierModel:
    path: Path
    session: Any
    meta: dict[str, Any]
    features: FeatureConfig
    episodes: EpisodeConfig
    rate: float
    window: int  # decimated samples per window
    input_name: str
    input_shape: tuple[int, ...]
    gestures: tuple[str, ...]
    emotions: tuple[str, ...]

    @property
    def joint_labels(self) -> tuple[str, ...]:
        return tuple(f"{g}/{e}" for g in self.gestures for e in self.emotions)

    def predict(self, X: np.ndarray) -> np.ndarray:
        """(batch, *input_shape) float32 -> (batch, joint labels) probabilities."""
        X = np.ascontiguousarray(X, dtype=np.float32)
        if X.ndim == len(self.input_shape):
            X = X[None]
        return self.session.run(None, {self.input_name: X})[0]


def _fail(path: Path, msg: str) -> ModelError:
    return ModelError.at(path, 0, f"classifier model: {msg}")


def load_model(path: str | Path, threads: int = 1) -> ClassifierModel:
    path = Path(path)
    if not path.exists():
        raise _fail(path, "no such file")
    if not path.is_file():
        raise _fail(path, "not a file")
    import onnxruntime as ort

    opts = ort.SessionOptions()
    # The stage runs one window at a time in a worker thread: intra-op threads
    # are the only parallelism worth having, and 1 keeps a core for the DSP.
    opts.intra_op_num_threads = int(threads)
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3  # no console noise for a bad file: the error says it
    try:
        sess = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises its own exception types
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise _fail(path, f"not a loadable ONNX model ({first[:200]})") from None
    raw = sess.get_modelmeta().custom_metadata_map.get(META_KEY)
    if raw is None:
        raise _fail(path, f"no '{META_KEY}' metadata: export models with `bioai2d train`")
    try:
        meta = json.loads(raw)
        if meta.get("format") != FORMAT:
            raise ValueError(f"format is {meta.get('format')!r}, not {FORMAT!r}")
        if int(meta.get("version", 0)) != 1:
            raise ValueError(f"version {meta.get('version')!r} is not supported (this bioai2d reads 1)")
        features = FeatureConfig.from_dict(meta["features"])
        episodes = EpisodeConfig(**meta["episodes"])
        rate, window = float(meta["rate"]), int(meta["window"])
        gestures = tuple(meta["labels"]["gestures"])
        emotions = tuple(meta["labels"]["emotions"])
    except Exception as exc:
        raise _fail(path, f"bad '{META_KEY}' metadata: {exc}") from None
    if set(gestures) - set(GESTURES) or set(emotions) - set(EMOTIONS) or not gestures or not emotions:
        raise _fail(path, f"labels {gestures} x {emotions} are not the pad's gestures x emotions")
    inputs, outputs = sess.get_inputs(), sess.get_outputs()
    if len(inputs) != 1 or len(outputs) < 1:
        raise _fail(path, f"needs one input and one output, has {len(inputs)} and {len(outputs)}")
    want = tuple(features.input_shape(window))
    got = tuple(inputs[0].shape[1:])
    if len(inputs[0].shape) != len(want) + 1 or any(not isinstance(g, int) or g != w for g, w in zip(got, want)):
        raise _fail(path, f"wrong input shape {list(inputs[0].shape)}: its features "
                          f"({features.kind} {features.variant}, {window} samples a window) make [batch, "
                          f"{', '.join(map(str, want))}]")
    n_out = len(gestures) * len(emotions)
    oshape = outputs[0].shape
    if len(oshape) != 2 or (isinstance(oshape[1], int) and oshape[1] != n_out):
        raise _fail(path, f"wrong output shape {list(oshape)}: expected [batch, {n_out}] joint probabilities")
    model = ClassifierModel(path, sess, meta, features, episodes, rate, window, inputs[0].name, want,
                            gestures, emotions)
    try:
        p = model.predict(np.zeros((1, *want), np.float32))
    except Exception as exc:
        raise _fail(path, f"does not run on its own input shape ({str(exc).splitlines()[0][:200]})") from None
    if p.shape != (1, n_out) or not np.all(np.isfinite(p)) or abs(float(p.sum()) - 1.0) > 1e-3:
        raise _fail(path, f"output {p.shape} is not {n_out} probabilities summing to 1")
    return model
