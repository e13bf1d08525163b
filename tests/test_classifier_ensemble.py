"""``bioai2d train --ensemble``: several trained models averaged into one model file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from bioai2d.classify.model import META_KEY, default_model_path, load_model
from bioai2d.cli import main

onnx = pytest.importorskip("onnx", reason="the onnx package (test and train extras) writes ensembles")
from onnx import numpy_helper  # noqa: E402


def _variant(tmp_path, name, scale=None, meta_change=None):
    """The shipped model with its last layer's weights scaled (another member), or its metadata changed."""
    m = onnx.load(str(default_model_path()))
    if scale is not None:
        # the largest 2-D initializer feeding the logits: scaling it changes the probabilities
        w = max((t for t in m.graph.initializer if len(t.dims) == 2), key=lambda t: t.dims[0] * t.dims[1])
        a = numpy_helper.to_array(w) * scale
        w.CopyFrom(numpy_helper.from_array(a.astype(np.float32), w.name))
    if meta_change is not None:
        entry = next(e for e in m.metadata_props if e.key == META_KEY)
        meta = json.loads(entry.value)
        meta_change(meta)
        entry.value = json.dumps(meta)
    path = tmp_path / name
    onnx.save(m, str(path))
    return path


def test_the_ensemble_is_the_mean_of_its_members(tmp_path, capsys):
    a = default_model_path()
    b = _variant(tmp_path, "b.onnx", scale=1.7)
    c = _variant(tmp_path, "c.onnx", scale=0.4)
    out = tmp_path / "ens.onnx"
    assert main(["train", "--ensemble", str(a), str(b), str(c), "--out", str(out)]) == 0
    assert "ensemble of 3" in capsys.readouterr().err
    ens, members = load_model(out), [load_model(p) for p in (a, b, c)]
    X = np.random.default_rng(0).uniform(0.0, 0.3, (16, *ens.input_shape)).astype(np.float32)
    P = [m.predict(X) for m in members]
    assert np.abs(P[0] - P[1]).max() > 1e-3  # the members really differ
    np.testing.assert_allclose(ens.predict(X), np.mean(P, axis=0), atol=1e-6)
    assert len(ens.meta["members"]) == 3 and ens.features == members[0].features
    assert ens.meta["training"]["data"] == "simulated" and ens.meta["training"]["ensemble_of"] == 3
    assert json.loads(out.with_suffix(".json").read_text())["model"].startswith("ensemble of 3")


def test_members_that_disagree_on_their_features_are_refused(tmp_path, capsys):
    b = _variant(tmp_path, "b.onnx", meta_change=lambda m: m["episodes"].update(gap_s=2.0))
    out = tmp_path / "ens.onnx"
    assert main(["train", "--ensemble", str(default_model_path()), str(b), "--out", str(out)]) != 0
    err = capsys.readouterr().err
    assert "b.onnx: its 'episodes' differs" in err and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("members, msg", [
    (1, "needs at least two model files"),
    (0, "nowhere.onnx: classifier model: no such file"),
])
def test_ensemble_needs_two_loadable_models(tmp_path, capsys, members, msg):
    models = [str(default_model_path())] if members else [str(tmp_path / "nowhere.onnx"), str(default_model_path())]
    assert main(["train", "--ensemble", *models, "--out", str(tmp_path / "x.onnx")]) != 0
    assert msg in capsys.readouterr().err
    assert not (tmp_path / "x.onnx").exists()
