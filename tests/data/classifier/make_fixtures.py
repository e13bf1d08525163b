"""Writes the bad model files tests/test_classifier_stage.py loads (needs the onnx package).

    python tests/data/classifier/make_fixtures.py

* ``no_metadata.onnx``: a valid ONNX graph of the right shapes without bioai2d metadata;
* ``wrong_shape.onnx``: valid metadata (the default features: [batch, 1, 40, 64]) on a
  graph whose input is [batch, 1, 10, 10].
"""

import json
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from bioai2d.classify.episodes import EpisodeConfig
from bioai2d.classify.features import FeatureConfig
from bioai2d.classify.labels import EMOTIONS, GESTURES
from bioai2d.classify.model import FORMAT, META_KEY

HERE = Path(__file__).parent


def graph(shape):
    w = numpy_helper.from_array(np.zeros((1, 24), np.float32), "w")
    nodes = [helper.make_node("GlobalAveragePool", ["input"], ["pooled"]),
             helper.make_node("Flatten", ["pooled"], ["flat"], axis=1),
             helper.make_node("MatMul", ["flat", "w"], ["logits"]),
             helper.make_node("Softmax", ["logits"], ["probs"], axis=1)]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("input", TensorProto.FLOAT, ["batch", *shape])],
                          [helper.make_tensor_value_info("probs", TensorProto.FLOAT, ["batch", 24])], [w])
    m = helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)])
    m.ir_version = 8
    return m


def meta():
    fc = FeatureConfig()
    return {"format": FORMAT, "version": 1, "model": "fixture", "labels": {"gestures": list(GESTURES), "emotions": list(EMOTIONS)},
            "features": fc.to_dict(), "episodes": EpisodeConfig().to_dict(), "rate": 10000.0, "factor": 5,
            "window": 2000, "input_shape": list(fc.input_shape(2000))}


onnx.save(graph((1, 40, 64)), HERE / "no_metadata.onnx")
m = graph((1, 10, 10))
e = m.metadata_props.add()
e.key, e.value = META_KEY, json.dumps(meta())
onnx.save(m, HERE / "wrong_shape.onnx")
