"""Training on your own data (issue 17, part 2): labels that belong to their recording, bad labels
refused with file, line and column, what is held out (people, recordings, time, nothing), the true
counts, "joint" as both right, the labels sidecar and ``convert``, ``--help`` defaults; and, with
torch, repeatable training and leave-one-person-out cross-validation. Tiny sessions and 1-epoch
models, so that the whole file stays within seconds (torch's import is most of it)."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
import pytest

from bioai2d.classify import split
from bioai2d.classify.dataset import from_recordings, read_labels
from bioai2d.classify.episodes import EpisodeConfig
from bioai2d.classify.evaluate import confusion, scores
from bioai2d.classify.labels import EMOTIONS, GESTURES, JOINT, joint_index
from bioai2d.cli import build_parser, main
from bioai2d.errors import InputError, UserError

#: Three people, one recording each: 5 labels of 3 s (their own scenario seed, so they differ).
LABELS = [("stroke", "positive"), ("knock", "negative"), ("tickle", "neutral"), ("pat", "positive"),
          ("press", "negative")]


def scenario(seed: int, labels=LABELS, duration=3.0) -> str:
    steps = ["  - rest: 1.0"]
    for g, e in labels:
        steps += [f"  - {{gesture: {g}, emotion: {e}, duration: {duration}}}", "  - rest: 2.5"]
    return (f"version: 1\nname: s{seed}\nseed: {seed}\nparticipants: {{count: 1, seed: {100 + seed}}}\n"
            "session:\n" + "\n".join(steps) + "\n")


def spans(duration=3.0, n=len(LABELS)):
    """The scenario's label spans (1 s of rest first, 2.5 s between)."""
    return [(1.0 + k * (duration + 2.5), 1.0 + k * (duration + 2.5) + duration) for k in range(n)]


def labels_text(person: str | None, rows=None) -> str:
    rows = rows or [(t0, t1, g, e) for (t0, t1), (g, e) in zip(spans(), LABELS)]
    head = "t_start,t_end,gesture,emotion" + (",participant" if person is not None else "")
    return head + "\n" + "".join(f"{t0},{t1},{g},{e}" + (f",{person}" if person is not None else "") + "\n"
                                 for t0, t1, g, e in rows)


@pytest.fixture(scope="module")
def people(tmp_path_factory):
    """{name: (recording.mcap, labels.csv)} for anna, bob and cleo."""
    d = tmp_path_factory.mktemp("people")
    out = {}
    for k, name in enumerate(("anna", "bob", "cleo"), 1):
        sc = d / f"{name}.yaml"
        sc.write_text(scenario(k))
        rec = d / f"{name}_s1.mcap"
        assert main(["simulate", "--scenario", str(sc), "--out", str(rec)]) == 0
        lab = d / f"{name}_s1_labels.csv"
        lab.write_text(labels_text(name))
        out[name] = (rec, lab)
    return out


@pytest.fixture(scope="module")
def windows(people):
    return from_recordings([people[n] for n in ("anna", "bob", "cleo")], EpisodeConfig())


# ----------------------------------------------------------------- --labels belongs to its --recording


def test_labels_pair_with_the_recording_before_them():
    a = build_parser().parse_args(["eval", "--recording", "a.csv", "--recording", "b.csv", "--labels", "b.l.csv",
                                   "--recording", "c.csv"])
    assert a.recordings == [("a.csv", None), ("b.csv", "b.l.csv"), ("c.csv", None)]


@pytest.mark.parametrize("argv, msg", [
    (["--labels", "x.csv", "--recording", "a.csv"], "give it after the --recording it labels"),
    (["--recording", "a.csv", "--labels", "x.csv", "--labels", "y.csv"], "already has --labels x.csv"),
])
def test_labels_without_their_own_recording_are_refused(argv, msg, capsys):
    with pytest.raises(SystemExit) as e:
        build_parser().parse_args(["train", "--out", "m.onnx", *argv])
    assert e.value.code == 2 and msg in capsys.readouterr().err


def test_a_recording_without_labels_is_an_error_naming_it(people, tmp_path, capsys):
    """Positional pairing used to hand b's labels to a; now a has none, and says so."""
    from bioai2d.recording import write_recording
    from bioai2d.recording.interchange import load_native

    bare = tmp_path / "bare.mcap"  # anna's samples without her gesture annotations
    b = load_native(people["anna"][0])
    write_recording(bare, b.samples, b.rate)
    rec_b, lab_b = people["bob"]
    assert main(["eval", "--recording", str(bare), "--recording", str(rec_b), "--labels", str(lab_b)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{bare}: no labels for this recording")


# ----------------------------------------------------------------- bad labels


BAD = [
    # (rows after the header, their line below the header, what the message names; the file has a
    # comment line first, so lines 2, 3 are the file's 3, 4)
    ("1,4,hug,positive,anna\n", 2, "gesture 'hug' is not one of touch"),
    ("1,4,stroke,happy,anna\n", 2, "emotion 'happy' is not one of positive"),
    ("1,4,stroke,positive,anna\n4,2,knock,negative,anna\n", 3, "t_end 2 is not after t_start 4"),
    ("1,4,stroke,positive,anna\n3.5,7,knock,negative,anna\n", 3, "t_start 3.5 overlaps the span of line 3"),
    ("1,4,stroke,positive,anna\n30,90,knock,negative,anna\n", 3, "t_end 90 is past the recording's end"),
    ("1,4,stroke,positive,anna\n6.5,9.5,knock,negative,\n", 3, "participant is blank"),
    ("1,4,stroke,positive,anna\n4.2,9.5,knock,negative,bob\n", 3, "participant changes from 'anna' to 'bob'"),
    ("1,4,stroke,positive,anna\nsoon,9.5,knock,negative,anna\n", 3, "t_start 'soon' is not a number"),
    ("-1,4,stroke,positive,anna\n", 2, "t_start -1 is before the recording starts"),
]


@pytest.mark.parametrize("rows, line, msg", BAD)
def test_bad_labels_are_one_line_naming_file_line_and_column(people, tmp_path, capsys, rows, line, msg):
    lab = tmp_path / "bad.csv"
    lab.write_text("# a comment line, so that line numbers are the file's\nt_start,t_end,gesture,emotion,participant\n"
                   + rows)
    line += 1  # the comment
    assert main(["eval", "--recording", str(people["anna"][0]), "--labels", str(lab)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"{lab}:{line}: ") and msg in err[0], err


def test_bad_labels_train_nothing(people, tmp_path, capsys):
    lab = tmp_path / "bad.csv"
    lab.write_text("t_start,t_end,gesture,emotion\n1,4,hug,positive\n")
    out = tmp_path / "m.onnx"
    assert main(["train", "--out", str(out), "--recording", str(people["anna"][0]), "--labels", str(lab)]) == 2
    err = capsys.readouterr().err
    # without torch the command stops before it reads anything; with it, at the labels
    assert "pip install torch" in err or f"{lab}:2: gesture 'hug'" in err
    assert not out.exists() and not out.with_suffix(".json").exists()


def test_labels_keep_their_file_lines_through_comments_and_sorting(tmp_path):
    p = tmp_path / "l.csv"
    p.write_text("# c\nt_start,t_end,gesture,emotion\n\n20,24,knock,negative\n# c\n1,5,stroke,positive\n")
    rows = read_labels(p)
    assert [(r["t_start"], r["line"]) for r in rows] == [(1.0, 6), (20.0, 4)]
    p.write_text("t_start,t_end,gesture\n0,1,stroke\n")
    with pytest.raises(InputError, match=r"l.csv:1: labels header lacks emotion"):
        read_labels(p)


# ----------------------------------------------------------------- what is held out


def test_subsets_count_their_own_people(windows):
    assert windows.participants == ["anna", "bob", "cleo"]
    tr, te, h = split.split(windows, split.parse(["cleo"]))
    assert h.by == "people" and tr.participants == ["anna", "bob"] and te.participants == ["cleo"]
    assert len(tr) + len(te) == len(windows)
    # group numbers follow the compacted names
    assert set(np.array(te.participants)[te.group]) == {"cleo"}


def test_default_holdout_is_the_last_recordings_people(windows, people):
    assert split.default_holdout(windows) == split.Holdout("people", ("cleo",))
    one = from_recordings([people["anna"], (people["anna"][0], None)][:1], EpisodeConfig())
    assert split.default_holdout(one).by == "time"  # one person, one recording


def test_one_person_holds_out_a_recording_by_its_stem(people, tmp_path):
    """Two sessions of one person: --holdout STEM keeps the second out (participant column given)."""
    rec, lab = people["anna"]
    second = tmp_path / "anna_s2.mcap"
    second.write_bytes(rec.read_bytes())
    ws = from_recordings([(rec, lab), (second, lab)], EpisodeConfig())
    assert ws.participants == ["anna"] and ws.recordings == ["anna_s1", "anna_s2"]
    assert split.default_holdout(ws) == split.Holdout("people", ("anna_s2",))
    tr, te, _ = split.split(ws, split.parse(["anna_s2"]))
    assert len(tr) == len(te) == len(ws) // 2 and tr.recordings == ["anna_s1"] and te.recordings == ["anna_s2"]
    with pytest.raises(UserError, match="nothing is left to train on"):
        split.split(ws, split.parse(["anna"]))
    with pytest.raises(UserError, match="no such participant or recording.*anna_s1, anna_s2"):
        split.split(ws, split.parse(["anna_s3"]))


def test_holdout_by_time_takes_the_end_of_every_span_and_shares_no_sample(windows):
    tr, te, h = split.split(windows, split.parse(["time"], 0.3))
    assert h.by == "time" and len(te) > 0 and len(tr) > len(te)
    for sp in np.unique(windows.span):
        a, b = tr.start[tr.span == sp], te.start[te.span == sp]
        if len(a) and len(b):  # every training window of the span ends before its first held-out one starts
            assert tr.end[tr.span == sp].max() <= b.min()
    assert set(te.span.tolist()) == set(windows.span.tolist())  # each span gives its tail
    for sp in np.unique(windows.span):  # about 30 % of each
        n, k = int((windows.span == sp).sum()), int((te.span == sp).sum())
        assert k == int(np.ceil(0.3 * n))
    assert len(tr) + len(te) < len(windows)  # the windows across the cut belong to neither


def test_holdout_none_trains_on_everything(windows):
    tr, te, h = split.split(windows, split.parse(["none"]))
    assert len(tr) == len(windows) and len(te) == 0 and "nothing held out" in h.describe()
    with pytest.raises(UserError, match="cannot be combined"):
        split.parse(["none", "bob"])


# ----------------------------------------------------------------- "joint" means both right


def _probs(cells: dict[tuple[str, str], float]) -> np.ndarray:
    p = np.full(len(JOINT), 1e-3)
    for (g, e), v in cells.items():
        p[joint_index(g, e)] = v
    return p / p.sum()


def test_joint_is_right_only_when_gesture_and_emotion_both_are():
    # the 24-way argmax (stroke/positive) is not the pair of the marginal verdicts (knock, positive)
    p = _probs({("stroke", "positive"): 0.30, ("knock", "neutral"): 0.25, ("knock", "negative"): 0.25})
    assert JOINT[int(p.argmax())] == "stroke/positive"
    g, e = np.array([GESTURES.index("knock")]), np.array([EMOTIONS.index("positive")])
    s = scores(p[None], g, e)
    assert (s.gesture, s.emotion, s.joint) == (1.0, 1.0, 1.0)
    cm = confusion(p[None], g, e)
    assert cm[joint_index("knock", "positive"), joint_index("knock", "positive")] == 1
    s = scores(p[None], np.array([GESTURES.index("stroke")]), e)
    assert (s.gesture, s.emotion, s.joint) == (0.0, 1.0, 0.0)  # the argmax label, but the gesture verdict is wrong


def test_the_stages_joint_field_is_its_two_verdicts():
    from types import SimpleNamespace

    from bioai2d_plugins.classifier import Classifier

    from bioai2d.stage import StageContext

    stage = Classifier(Classifier.Params(), StageContext(node="classifier"))
    stage.prepare()
    p = _probs({("stroke", "positive"): 0.30, ("knock", "neutral"): 0.25, ("knock", "negative"): 0.25})
    (_, gm), (_, em) = stage._messages(SimpleNamespace(end=100, rate=10000.0, episode=7), p, 3)
    assert (gm.label, em.label) == ("knock", "positive")
    assert gm.joint == em.joint == "knock/positive" and gm.joint_prob == pytest.approx(p[joint_index("knock", "positive")])


# ----------------------------------------------------------------- the labels sidecar and convert


def test_a_labels_sidecar_converts_and_trains_like_given_labels(people, tmp_path, capsys):
    """REC.labels.csv in the labels format is gestures to `convert` (it used to refuse it as the
    interchange's text labels) and the training's sidecar when no --labels is given."""
    from bioai2d.recording.interchange import load_native, save_csv

    b = load_native(people["bob"][0])
    b.annotations = []
    csv_rec = tmp_path / "bob.csv"
    save_csv(csv_rec, b)
    (tmp_path / "bob.labels.csv").write_text(labels_text(None))
    given = from_recordings([(csv_rec, tmp_path / "bob.labels.csv")], EpisodeConfig())
    side = from_recordings([(csv_rec, None)], EpisodeConfig())
    mcap = tmp_path / "bob.mcap"
    assert main(["convert", str(csv_rec), str(mcap)]) == 0
    native = from_recordings([(mcap, None)], EpisodeConfig())
    for ws in (side, native):
        assert ws.participants == ["bob"] and len(ws) == len(given) > 10
        np.testing.assert_array_equal(ws.gesture, given.gesture)
        np.testing.assert_array_equal(ws.start, given.start)
    # both a gestures sidecar and a labels one: which is meant is not for convert to guess
    (tmp_path / "bob.gestures.csv").write_text(labels_text("bob"))
    assert main(["convert", str(csv_rec), str(tmp_path / "again.mcap")]) == 2
    assert "holds gesture labels, and so does bob.gestures.csv" in capsys.readouterr().err
    # the interchange's own text labels still are text labels
    (tmp_path / "bob.gestures.csv").unlink()
    (tmp_path / "bob.labels.csv").write_text("t_start,t_end,text\n1,2,hello\n")
    assert main(["convert", str(csv_rec), str(tmp_path / "text.mcap")]) == 0
    assert [a.fields["text"] for a in load_native(tmp_path / "text.mcap").annotations if a.kind == "label"] == ["hello"]


def test_help_shows_the_defaults(capsys):
    for cmd, expect in (("train", ["--epochs EPOCHS", "(default: 14)", "(default: 0)", "(default: 0.25)"]),
                        ("eval", ["(default: 1)", "(default: 10)", "--cv"])):
        with pytest.raises(SystemExit):
            main([cmd, "--help"])
        text = " ".join(capsys.readouterr().out.split())
        assert all(e in text for e in expect), (cmd, text)


# ----------------------------------------------------------------- with torch: training


torch_only = pytest.mark.skipif(
    any(__import__("importlib.util").util.find_spec(m) is None for m in ("torch", "onnx")),
    reason="torch and onnx are only for training (pip install torch==2.13.0 onnx)")


def _model_meta(path: Path) -> dict:
    from bioai2d.classify.model import load_model

    return load_model(path).meta


@torch_only
def test_the_same_seed_gives_the_same_model_file(people, tmp_path, monkeypatch, capsys):
    """Twice in one process, torch's global generator moved on in between: before the fix the
    network was built before the seed was set, from wherever the generator stood."""
    import torch

    rec, lab = people["anna"]
    out = tmp_path / "m.onnx"
    argv = ["train", "--out", str(out), "--recording", str(rec), "--labels", str(lab), "--holdout", "time",
            "--epochs", "1", "--threads", "1", "--seed", "3"]
    monkeypatch.setattr(sys, "argv", ["bioai2d", *argv])
    assert main(argv) == 0
    first = out.read_bytes()
    torch.rand(1000)
    assert main(argv) == 0
    assert out.read_bytes() == first
    meta = json.loads(out.with_suffix(".json").read_text())
    assert "seconds" in meta["training"] and "seconds" not in _model_meta(out)["training"]
    assert main([*argv[:-1], "4"]) == 0
    assert out.read_bytes() != first  # and the seed is what decides it


@torch_only
def test_training_reports_the_true_numbers_of_people(people, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    args = [a for n in ("anna", "bob", "cleo") for a in ("--recording", str(people[n][0]), "--labels", str(people[n][1]))]
    assert main(["train", "--out", str(out), *args, "--holdout", "bob", "--epochs", "1", "--threads", "1"]) == 0
    err = capsys.readouterr().err
    assert "held out: bob" in err and "training windows (2 people)" in err and "held out (1 person)" in err
    t = _model_meta(out)["training"]
    assert (t["train_participants"], t["heldout_participants"]) == (2, 1)
    assert t["holdout"] == {"by": "people", "names": ["bob"], "fraction": 0.25}
    assert t["train_windows"] + t["heldout_windows"] == sum(
        len(from_recordings([people[n]], EpisodeConfig())) for n in ("anna", "bob", "cleo"))


@torch_only
def test_one_person_trains_on_everything_with_holdout_none(people, tmp_path, capsys):
    rec, lab = people["cleo"]
    out = tmp_path / "me.onnx"
    assert main(["train", "--out", str(out), "--recording", str(rec), "--labels", str(lab), "--holdout", "none",
                 "--epochs", "1", "--threads", "1"]) == 0
    t = _model_meta(out)["training"]
    assert t["heldout_windows"] == 0 and t["heldout_window_accuracy"] is None
    assert t["train_windows"] == len(from_recordings([(rec, lab)], EpisodeConfig()))


@torch_only
def test_leave_one_person_out(people, tmp_path, capsys):
    args = [a for n in ("anna", "bob", "cleo") for a in ("--recording", str(people[n][0]), "--labels", str(people[n][1]))]
    res = tmp_path / "cv.json"
    assert main(["eval", "--cv", *args, "--png", str(tmp_path / "png"), "--json", str(res), "--epochs", "1",
                 "--threads", "1"]) == 0
    text = capsys.readouterr().out
    assert "leave-one-person-out cross-validation: 3 people" in text and "mean ± sd" in text
    r = json.loads(res.read_text())
    per = {n: from_recordings([people[n]], EpisodeConfig()) for n in ("anna", "bob", "cleo")}
    assert [f["person"] for f in r["folds"]] == ["anna", "bob", "cleo"]
    for f in r["folds"]:  # each fold trained on the other two and scored every window of its person
        assert f["train_windows"] == sum(len(w) for n, w in per.items() if n != f["person"])
        assert f["window"]["n"] == len(per[f["person"]]) and f["trial"]["n"] == len(LABELS)
    joint = [f["trial"]["joint"] for f in r["folds"]]
    assert r["summary"]["trial"]["joint"]["mean"] == pytest.approx(np.mean(joint))
    assert r["summary"]["trial"]["joint"]["sd"] == pytest.approx(np.std(joint, ddof=1))
    cm = np.array(r["confusion_joint"])
    assert cm.sum() == sum(f["context"]["n"] for f in r["folds"])
    assert (tmp_path / "png" / "cv_joint.png").read_bytes()[:4] == b"\x89PNG"
    # one person cannot be left out of their own training
    assert main(["eval", "--cv", "--recording", str(people["anna"][0]), "--labels", str(people["anna"][1])]) == 2
    assert "at least 2 people" in capsys.readouterr().err


# ----------------------------------------------------------------- --init: fine-tuning


@torch_only
def test_an_exported_models_weights_load_back_into_its_network():
    """The exporter folds every batch norm into its convolution: loaded back, the
    network computes the packaged model's very function (eval mode)."""
    from bioai2d.classify import train as T
    from bioai2d.classify.model import default_model_path, load_model

    m = load_model(default_model_path())
    shape = tuple(m.meta["input_shape"][-3:])
    net = T.build("resnet", shape, seed=5)
    X = np.random.default_rng(0).random((6, *shape)).astype(np.float32)
    ref = np.concatenate([m.predict(X[i:i + 1]) for i in range(len(X))])
    assert np.abs(T.predict(net, X) - ref).max() > 1e-2  # a fresh network is another function
    T.load_onnx_weights(net, default_model_path(), shape)
    assert np.abs(T.predict(net, X) - ref).max() < 1e-5
    with pytest.raises(UserError, match="not this network|shape"):
        T.load_onnx_weights(T.build("tcn", (2, 2000)), default_model_path(), (2, 2000))
    # fine-tuning keeps the batch norms' statistics (a few people's batches would
    # replace the loaded model's with theirs): at a vanishing learning rate the
    # function stays the model's; training them as usual would not
    y = np.arange(len(X)) % 24
    T.fit(net, X, y, epochs=1, batch=3, lr=1e-12, threads=1, freeze_bn=True)
    assert np.abs(T.predict(net, X) - ref).max() < 1e-4
    T.fit(net, X, y, epochs=1, batch=3, lr=1e-12, threads=1)
    assert np.abs(T.predict(net, X) - ref).max() > 1e-3


@torch_only
def test_fine_tuning_starts_from_the_packaged_model_with_its_settings(people, tmp_path, capsys):
    from bioai2d.classify.model import default_model_path, load_model

    rec, lab = people["anna"]
    out = tmp_path / "mine.onnx"
    assert main(["train", "--init", "--out", str(out), "--recording", str(rec), "--labels", str(lab),
                 "--holdout", "time", "--epochs", "1", "--threads", "1", "--variant", "cwt"]) == 0
    assert "fine-tuning" in capsys.readouterr().err
    base, mine = load_model(default_model_path()), load_model(out)
    assert mine.features == base.features and mine.episodes == base.episodes  # not --variant cwt
    t = mine.meta["training"]
    assert t["init"]["model"] == "default.onnx" and t["lr"] == 1e-3
    assert main(["train", "--init", str(rec), "--out", str(out), "--recording", str(rec), "--labels", str(lab)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(rec) in err[0]  # not a model: one line naming the file
