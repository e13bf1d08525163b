"""``bioai2d collect``: the enrolment session's state machine, its protocol file, the simulator
playing a participant on cue, and the command end to end (a subprocess on the stock dry-run
scene, the simulator faster than real time, the prompts answered by a scripted stdin):
labels the classifier's reader takes, redo and skip, nothing overwritten, Ctrl-C and SIGKILL
keeping what was recorded, ``--resume`` going on at the next trial."""

from __future__ import annotations

import asyncio
import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import yaml

from bioai2d.classify.dataset import check_spans, labels_for, read_labels
from bioai2d.cli import main
from bioai2d.enrol.protocol import Protocol, load_protocol, plan
from bioai2d.enrol.session import Ask, Commit, End, Enrolment, Perform, SessionRecord, Wait
from bioai2d.recording import open_recording
from bioai2d.sensor.gestures import EMOTIONS, GESTURES
from bioai2d.stage import StageContext
from bioai2d_plugins.simulator import SimulatorSource
from test_dashboard_e2e import CHROMIUM_ARGS, chromium, until  # noqa: F401  (chromium: the browser fixture)

REPO = Path(__file__).resolve().parent.parent
BIN = [sys.executable, "-m", "bioai2d.cli"]
SCENE = REPO / "configs" / "collect_sim.yaml"
# Three trials of two 1.5 s gestures: the whole session is ~25 s of stream, ~1.5 s at speed 20.
TINY = """\
version: 1
name: tiny
seed: 5
trials_per_emotion: 1
gestures_per_trial: 2
gesture_duration: 1.5
countdown: 1
rest: 0.5
video: 0.5
sam: after_video
"""


# ----------------------------------------------------------------- the machine


def drive(machine: Enrolment, answers: list, clock: list[float] | None = None, commit_ok=lambda tr: True):
    """Run the machine as the adapter would, answering its questions from ``answers``;
    returns the steps it took. Performed spans follow on from ``clock`` (s)."""
    clock = clock if clock is not None else [0.0]
    steps = []
    step = machine.step
    while not isinstance(step, End):
        steps.append(step)
        if isinstance(step, Ask):
            step = machine.feed(answers.pop(0) if answers else None)
        elif isinstance(step, Wait):
            clock[0] += step.seconds
            step = machine.feed(None)
        elif isinstance(step, Perform):
            t0 = clock[0] + step.countdown
            clock[0] = t0 + step.seconds
            step = machine.feed((t0, clock[0]))
        else:
            assert isinstance(step, Commit)
            step = machine.feed(commit_ok(step.trial))
    steps.append(step)
    return steps


def tiny() -> Protocol:
    return Protocol.model_validate(yaml.safe_load(TINY))


def test_the_seed_protocol_is_supp_fig_24b_and_its_plan_covers_every_gesture_per_emotion():
    proto, file = load_protocol("seed")
    assert Path(file).name == "seed.yaml"
    assert (proto.trials_per_emotion, proto.gestures_per_trial, proto.gesture_duration, proto.rest, proto.video,
            proto.sam) == (3, 3, 20, 30, 120, "after_video")
    trials = plan(proto, "anna")
    assert plan(proto, "anna") == trials and plan(proto, "bob") != trials  # per participant, repeatable
    assert len(trials) == 9 and [t.number for t in trials] == list(range(1, 10))
    for emotion in EMOTIONS:
        mine = [t for t in trials if t.emotion == emotion]
        assert len(mine) == 3 and all(len(set(t.gestures)) == 3 for t in mine)
        assert set(g for t in mine for g in t.gestures) == set(GESTURES)
    # the seed numbers its videos 1-3 positive, 4-6 neutral, 7-9 negative
    assert sorted(t.video for t in trials if t.emotion == "neutral") == ["video 4", "video 5", "video 6"]


def test_a_session_goes_trial_by_trial_with_skip_redo_and_sam_answers_checked():
    rec = SessionRecord.new("anna", tiny(), "tiny.yaml")
    m = Enrolment(rec, "anna.mcap")
    answers = ["", "0", "ten", "7", "3",  # trial 1: start; valence refused twice, then 7; arousal 3
               "r",                       # ... redo it
               "", "6", "2", "",          # trial 1 again: kept
               "x", "s",                  # trial 2: a bad choice, then skipped
               "", "4", "8", ""]          # trial 3: kept
    steps = drive(m, answers)
    assert steps[-1] == End("done") and not rec.pending()
    errors = [s.error for s in steps if isinstance(s, Ask) and s.error]
    assert errors == ["'0': answer a whole number from 1 to 9 (q quits)",
                      "'ten': answer a whole number from 1 to 9 (q quits)", "'x' is not one of Enter, 's', 'q'"]
    kinds = [type(s).__name__ for s in steps]
    # hint, video, SAM x2, gestures, keep?, then the rest after a kept trial (none after the last)
    assert kinds[:8] == ["Ask", "Wait", "Ask", "Ask", "Ask", "Ask", "Perform", "Perform"]
    t1, t2, t3 = (rec.trials[t.number] for t in rec.plan)
    assert (t1.status, t1.valence, t1.arousal, t2.status, t3.status) == ("done", 6, 2, "skipped", "done")
    assert [g for _, _, g in t1.spans] == list(rec.plan[0].gestures)
    assert sum(isinstance(s, Wait) and s.phase == "rest" for s in steps) == 1  # after trial 1 only


def test_a_trial_the_recording_does_not_hold_is_done_again():
    rec = SessionRecord.new("anna", tiny().model_copy(update={"trials_per_emotion": 1}), "tiny.yaml")
    refused = []

    def ok(tr):
        refused.append(tr.number)
        return len(refused) > 1  # the first commit is refused

    steps = drive(Enrolment(rec, "anna.mcap"), ["", "5", "5", "", "", "5", "5", "", "q"], commit_ok=ok)
    assert refused[:2] == [rec.plan[0].number] * 2 and rec.trials[rec.plan[0].number].status == "done"
    assert steps[-1] == End("quit") and len(rec.pending()) == 2


def test_quitting_mid_trial_keeps_nothing_of_it_and_resume_starts_at_the_next_trial(tmp_path):
    rec = SessionRecord.new("anna", tiny(), "tiny.yaml")
    drive(Enrolment(rec, "anna.mcap"), ["", "5", "5", "", "", "5", "q"])  # trial 2 quit at arousal
    assert list(rec.trials) == [rec.plan[0].number]
    again = SessionRecord.from_json(json.loads(json.dumps(rec.to_json())))
    assert again.to_json() == rec.to_json()
    m = Enrolment(again, "anna.2.mcap")
    assert isinstance(m.step, Ask) and m.step.key == "start" and m.step.trial == rec.plan[1]
    # the input ending is quitting too
    assert drive(m, [])[-1] == End("quit")


def test_the_labels_csv_is_what_the_classifier_reads_with_the_sam_columns_added(tmp_path):
    rec = SessionRecord.new("anna", tiny(), "tiny.yaml")
    rec.recordings = ["anna.mcap", "anna.2.mcap"]
    drive(Enrolment(rec, "anna.mcap"), ["", "7", "3", "", "", "2", "8", "", "q"])
    p = tmp_path / "anna.labels.csv"
    p.write_text(rec.labels_csv("anna.mcap"))
    rows = read_labels(p)  # the training's own reader: extra columns are ignored
    assert [r["gesture"] for r in rows] == [*rec.plan[0].gestures, *rec.plan[1].gestures]
    assert {r["participant"] for r in rows} == {"anna"}
    lines = p.read_text().splitlines()
    assert lines[0].startswith("#") and lines[1] == "t_start,t_end,gesture,emotion,participant,trial,video,valence,arousal"
    assert lines[2].endswith(f",anna,{rec.plan[0].number},{rec.plan[0].video},7,3")
    assert rec.labels("anna.2.mcap") == []


@pytest.mark.parametrize("text, line, needle", [
    ("version: 1\ngesture_duration: -2\n", 2, "gesture_duration: Input should be greater than 0"),
    ("version: 1\nsam: sometimes\n", 2, "sam: Input should be 'after_video', 'after_trial' or 'none'"),
    ("version: 1\ntrials_per_emotion: 2\nvideos:\n  positive: [a, b]\n  neutral: [c]\n  negative: [d, e]\n",
     5, "videos.neutral: 1 video(s) for trials_per_emotion: 2"),
    ("version: 1\nrest: 30\nrset: 4\n", 3, "rset: Extra inputs are not permitted"),
    ("version: 1\nrest: 30: 4\n", 2, "invalid YAML"),
])
def test_a_bad_protocol_is_one_line_naming_the_file_line_and_field(tmp_path, capsys, text, line, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    code = main(["collect", str(SCENE), "--participant", "anna", "--out", str(tmp_path / "out"), "--protocol", str(p)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"{p}:{line}: ") and needle in err[0], err
    assert not list((tmp_path / "out").glob("anna*"))  # nothing started


def test_a_bad_participant_id_is_refused(tmp_path, capsys):
    code = main(["collect", str(SCENE), "--participant", "../x", "--out", str(tmp_path)])
    assert code == 2 and "--participant: '../x': use 1-64 letters, digits and _" in capsys.readouterr().err


# ------------------------------------------------- the simulator on cue


async def test_the_simulator_performs_a_cued_gesture_over_exactly_its_span(tmp_path):
    def source():
        p = SimulatorSource.Params(scenario=str(REPO / "scenarios" / "idle.yaml"), speed=0, duration=3.0)
        return SimulatorSource(p, StageContext(node="source"))

    async def play(src, cue=None):
        blocks = []

        async def emit(port, msg):
            blocks.append(msg.data)
            if cue is not None and len(blocks) == 5:  # cued while it runs, ahead of the stream
                assert src.perform(*cue) == cue[3]

        await src.run(emit)
        return np.concatenate(blocks)

    idle = await play(source())
    a, b = 10_000, 25_000  # 1.0-2.5 s at 10 kHz
    touched = await play(source(), ("pat", "negative", "P01", a, b))
    diff = np.abs(touched - idle).max(axis=1) > 0
    # the noise is the stream's own: only the gesture's pulses were added, and only in its span
    # (plus the last contact's release tail)
    assert not diff[:a].any() and diff[a:b].sum() > 1000 and not diff[b + 6000:].any()
    # a cue for samples already rendered starts at the next one instead
    src = source()
    await play(src)
    assert src.perform("pat", "neutral", "P01", 0, 100) == src._rendered


# --------------------------------------------------------------- end to end


class Proc:
    """``bioai2d collect`` in a subprocess, stdin a pipe we write answers to, stdout watched."""

    def __init__(self, tmp: Path, *extra: str, protocol: Path | None = None):
        args = [*BIN, "--log-level", "WARNING", "collect", str(SCENE), "--participant", "P01", "--out", str(tmp / "out"),
                "--set", "source.speed=20", "--set", "ws.port=0", *extra]
        if protocol is not None:
            args += ["--protocol", str(protocol)]
        self.p = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  cwd=tmp)
        self.out = b""
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        while chunk := self.p.stdout.read1(4096):
            self.out += chunk

    @property
    def text(self) -> str:
        return self.out.decode()

    def answer(self, *lines: str) -> None:
        self.p.stdin.write("".join(ln + "\n" for ln in lines).encode())
        self.p.stdin.flush()

    def wait_for(self, needle: str, count: int = 1, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while self.text.count(needle) < count:
            assert self.p.poll() is None or self.text.count(needle) >= count, (self.text, self.p.stderr.read())
            assert time.monotonic() < end, f"no {needle!r} in time:\n{self.text}"
            time.sleep(0.02)

    def finish(self, timeout: float = 60.0) -> tuple[int, str, str]:
        self.p.stdin.close()
        code = self.p.wait(timeout)
        self._t.join(5)
        return code, self.text, self.p.stderr.read().decode()


@pytest.fixture
def protocol(tmp_path) -> Path:
    p = tmp_path / "tiny.yaml"
    p.write_text(TINY)
    return p


def labelled(out: Path, recording: str) -> tuple[list[dict], list[float]]:
    """The labels of a recording as training reads them, checked against the recording itself;
    each row with the touches the scene's locator saw in its span, and the touches outside any."""
    rec_path = out / recording
    rows, src = labels_for(rec_path, None)
    rec = open_recording(rec_path)
    n, rate = rec.data.shape[0], rec.rate
    touches = [e.t for e in rec.events if e.topic == "touch"]
    rec.close()
    check_spans(rows, src, duration=n / rate, gap_s=1.0)
    inside = set()
    for r in rows:
        mine = [t for t in touches if r["t_start"] <= t <= r["t_end"] + 0.3]  # (a release tail)
        r["touches"] = len(mine)
        inside.update(mine)
    return rows, [t for t in touches if t not in inside]


def test_an_enrolment_end_to_end_with_the_simulator_playing_the_participant(tmp_path, protocol):
    pr = Proc(tmp_path, protocol=protocol)
    pr.answer("", "7", "3", "r",              # trial 1 recorded, then redone
              "", "6", "2", "",               # trial 1 again, kept
              "s",                            # trial 2 skipped
              "", "12", "4", "8", "")         # trial 3: a valence out of range, then kept
    code, out, err = pr.finish()
    assert code == 0, (out, err)
    assert "Traceback" not in err
    assert "trial 2 skipped" in out and "'12': answer a whole number from 1 to 9" in out
    assert "P01: 2 trial(s) kept, 1 skipped, 0 to go" in out
    assert f"train on them: bioai2d train --out MODEL.onnx --recording {tmp_path / 'out' / 'P01.mcap'}" in out
    assert out.count(": 1, go stop") == 6  # 2 gestures x 3 performed trials (one redone)
    session = json.loads((tmp_path / "out" / "P01.session.json").read_text())
    plan_ = session["plan"]
    rows, stray = labelled(tmp_path / "out", "P01.mcap")
    kept = [plan_[0], plan_[2]]
    assert [r["gesture"] for r in rows] == [g for t in kept for g in t["gestures"]]
    assert [r["emotion"] for r in rows] == [t["emotion"] for t in kept for _ in t["gestures"]]
    assert all(abs(r["t_end"] - r["t_start"] - 1.5) < 1e-9 for r in rows)
    # the redone take is recorded but not labelled: the kept trial 1 starts after it
    assert rows[0]["t_start"] > 1.5 * 2 + 1 * 2
    # the simulated participant touched the pad when told to: in the labelled spans, or in the
    # take that was redone (before them), never elsewhere
    assert sum(r["touches"] > 0 for r in rows) >= 3 and all(t < rows[0]["t_start"] for t in stray)
    raw = (tmp_path / "out" / "P01.labels.csv").read_text().splitlines()
    assert raw[1].endswith(",trial,video,valence,arousal") and raw[2].endswith(",6,2")
    # the prompts are in the recording as status events (the dashboard's)
    rec = open_recording(tmp_path / "out" / "P01.mcap")
    phases = Counter(e.data["phase"] for e in rec.events if e.topic == "status" and e.data.get("kind") == "prompt")
    rec.close()
    assert {"ask", "video", "ready", "gesture", "rest", "end"} <= set(phases)

    # never overwritten: the same participant again is refused, every file left as it was
    before = {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()}
    r = subprocess.run([*BIN, "collect", str(SCENE), "--participant", "P01", "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 2 and "participant P01 has a session here already" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in (tmp_path / "out").iterdir()} == before
    # and a complete session resumed has nothing to do
    r = subprocess.run([*BIN, "collect", str(SCENE), "--participant", "P01", "--out", str(tmp_path / "out"),
                        "--resume"], capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert r.returncode == 0 and "nothing to do" in r.stdout


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGKILL], ids=["SIGINT", "SIGKILL"])
def test_an_interrupted_session_keeps_what_was_recorded_and_resumes_at_the_next_trial(tmp_path, protocol, sig):
    out = tmp_path / "out"
    pr = Proc(tmp_path, protocol=protocol)
    pr.answer("", "5", "5", "", "")           # trial 1, kept
    pr.wait_for("trial 1 kept")
    pr.answer("", "4", "4")                   # trial 2 under way ...
    pr.wait_for(": 1, go", count=3)           # ... its first gesture being performed
    pr.p.send_signal(sig)
    code, text, err = pr.finish()
    assert "Traceback" not in err
    if sig == signal.SIGINT:
        assert code == 130 and "interrupted: the trial in progress is not kept" in text
        assert "--resume" in text
    else:
        assert code == -signal.SIGKILL
    rec = open_recording(out / "P01.mcap")  # readable, complete or up to its last whole chunk
    assert (rec.damage is None) == (sig == signal.SIGINT) and rec.data.shape[0] / rec.rate > 6
    rec.close()
    first, stray = labelled(out, "P01.mcap")
    assert all(t > first[-1]["t_end"] for t in stray)  # the unfinished trial 2's touches only
    session = json.loads((out / "P01.session.json").read_text())
    plan_ = session["plan"]
    assert [r["gesture"] for r in first] == plan_[0]["gestures"]  # trial 2 was not finished: not labelled
    labels_before = (out / "P01.labels.csv").read_bytes()

    pr = Proc(tmp_path, "--resume")           # the session's own protocol: no --protocol needed
    pr.answer("", "3", "3", "", "", "7", "7", "", "")
    code, text, err = pr.finish()
    assert code == 0, (text, err)
    assert "2 of 3 trials to go" in text and "P01: 3 trial(s) kept, 0 skipped, 0 to go" in text
    assert (out / "P01.labels.csv").read_bytes() == labels_before  # the first sitting's labels stay
    second, stray = labelled(out, "P01.2.mcap")  # a new recording for the new sitting
    assert not stray and sum(r["touches"] > 0 for r in second) >= 2
    assert [r["gesture"] for r in second] == plan_[1]["gestures"] + plan_[2]["gestures"]
    assert json.loads((out / "P01.session.json").read_text())["recordings"] == ["P01.mcap", "P01.2.mcap"]


async def test_the_dashboard_shows_the_prompts(chromium, tmp_path, protocol):
    """The prompts reach the page (status events of kind prompt), a question even when the page
    opens while it waits, and the gesture's "go" with the seconds left."""
    from playwright.async_api import async_playwright

    port_file = tmp_path / "ws.port"
    pr = Proc(tmp_path, "--set", f"ws.port_file={port_file}", "--set", "source.speed=1", protocol=protocol)
    try:
        async with async_playwright() as pw:
            ctx = await pw.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=str(chromium), args=CHROMIUM_ARGS, headless=True)
            page = ctx.pages[0] if ctx.pages else await ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            pr.wait_for("Enter to start")  # the question is out before the page is there
            await page.goto(f"http://127.0.0.1:{int(port_file.read_text())}/dashboard/")
            text = await until(page, "() => dash.prompt && dash.prompt.key === 'start' && "
                                     "document.getElementById('prompt-text').textContent", "the first question")
            assert text.startswith("Trial 1/3: video ") and "Enter to start" in text
            assert await page.is_visible("#panel-prompt")
            pr.answer("", "5", "5")
            await until(page, "() => document.getElementById('panel-prompt').classList.contains('go') && "
                              "/feeling .*: go/.test(document.getElementById('prompt-text').textContent) && "
                              "/^[12] s$/.test(document.getElementById('prompt-left').textContent)",
                        "a gesture's go with its seconds left")
            assert not errors, errors
            await ctx.close()
    finally:
        pr.p.send_signal(signal.SIGINT)
        pr.finish()
