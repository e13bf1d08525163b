"""Average several trained classifiers into one model file (``bioai2d train --ensemble``).

Networks trained from different seeds make partly independent mistakes, so the
mean of their probabilities is more accurate than any one of them; for the
pad's small ResNets inference is well under a millisecond, so a few members
still fit the run-time budget. The members must share everything the stage
derives from the metadata (features, episodes, detector, sample rate, window,
labels, input shape): then the ensemble is just another model file - one
ONNX graph, ``probs = Mean(member probs)``, loaded, checked and hot-swapped
like any other (:func:`bioai2d.classify.model.load_model`).

Needs the ``onnx`` package (the ``train`` extra) to write the graph; running
the result needs only onnxruntime.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ..atomic import replaced_atomically
from ..errors import UserError
from .model import META_KEY, ModelError, load_model

#: The metadata fields every member must agree on (what the stage and features derive from).
SHARED = ("format", "version", "labels", "features", "episodes", "rate", "factor", "window",
          "input_shape", "detector")


def merged_metadata(metas: list[tuple[Path, dict[str, Any]]]) -> dict[str, Any]:
    """The ensemble's metadata: the members' shared fields, and each member's own record."""
    (p0, m0), rest = metas[0], metas[1:]
    for p, m in rest:
        for k in SHARED:
            if m.get(k) != m0.get(k):
                raise UserError(f"{p}: its '{k}' differs from {p0}'s ({m.get(k)!r} vs {m0.get(k)!r}); "
                                f"ensemble members must share features, episodes, detector and shapes")
    archs = sorted({m.get("model", "?") for _, m in metas})
    meta = {k: m0[k] for k in SHARED if k in m0}
    meta.update({
        "model": f"ensemble of {len(metas)} {'+'.join(archs)}",
        "params": sum(int(m.get("params") or 0) for _, m in metas),
        "members": [{"file": p.name, "model": m.get("model"), "params": m.get("params"),
                     "training": m.get("training")} for p, m in metas],
    })
    # what the members were trained on, as one model's "training" says it (the stage and
    # the README's "trained on simulated data" read it); the details stay per member
    trainings = [m.get("training") or {} for _, m in metas]
    kinds = sorted({str(t.get("data", "?")) for t in trainings})
    meta["training"] = {
        "data": kinds[0] if len(kinds) == 1 else "mixed",
        "ensemble_of": len(metas),
        "seeds": [t.get("seed") for t in trainings],
        "train_participants": [t.get("train_participants") for t in trainings],
        "population": [t.get("population") for t in trainings],
    }
    return meta


def ensemble(paths: list[Path], out: Path) -> dict[str, Any]:
    """Write the mean of the models at ``paths`` to ``out``; returns its metadata."""
    if len(paths) < 2:
        raise UserError("--ensemble needs at least two model files")
    try:
        import onnx
        from onnx import compose, helper
    except ImportError:
        raise UserError("writing an ensemble needs the onnx package: pip install 'bioai2d[train]'") from None
    members = [load_model(p) for p in paths]  # each checked as the stage would check it
    meta = merged_metadata([(m.path, m.meta) for m in members])
    graphs, nodes, inputs = [], [], None
    opset = None
    for k, m in enumerate(members):
        proto = onnx.load(str(m.path))
        ops = {o.domain: o.version for o in proto.opset_import}
        opset = ops if opset is None else {d: max(v, opset.get(d, 0)) for d, v in {**opset, **ops}.items()}
        g = compose.add_prefix_graph(proto.graph, f"m{k}_")
        if inputs is None:
            inputs = [helper.make_tensor_value_info(m.input_name, onnx.TensorProto.FLOAT,
                                                    ["batch", *m.input_shape])]
        nodes.append(helper.make_node("Identity", [m.input_name], [g.input[0].name], name=f"m{k}_feed"))
        graphs.append(g)
    body = [n for g in graphs for n in g.node]
    inits = [t for g in graphs for t in g.initializer]
    mean = helper.make_node("Mean", [g.output[0].name for g in graphs], ["probs"], name="ensemble_mean")
    output = helper.make_tensor_value_info("probs", onnx.TensorProto.FLOAT, ["batch", len(members[0].joint_labels)])
    graph = helper.make_graph(nodes + body + [mean], "bioai2d_ensemble", inputs, [output], initializer=inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid(d, v) for d, v in opset.items()],
                              producer_name="bioai2d train --ensemble")
    model.ir_version = max(onnx.load(str(m.path), load_external_data=False).ir_version for m in members)
    entry = model.metadata_props.add()
    entry.key, entry.value = META_KEY, json.dumps(meta, sort_keys=True)
    onnx.checker.check_model(model)
    out.parent.mkdir(parents=True, exist_ok=True)
    with replaced_atomically(out) as tmp:
        onnx.save(model, str(tmp))
        try:
            load_model(tmp)
        except ModelError as exc:  # our own graph failing its check is a bug, not a user mistake
            raise RuntimeError(f"the merged ensemble does not load: {exc}") from exc
    out.with_suffix(".json").write_text(json.dumps(meta, indent=2, sort_keys=True) + "\n", encoding="utf-8")
    return meta
