"""An enrolment session: a pure state machine, its record, and the files it is kept in.

:class:`Enrolment` is the protocol's flow (Supp. Fig. 24b) with no asyncio and no
I/O: ``step`` is what to do now, ``feed(result)`` says what came of it and gives
the next step. The adapter (:mod:`bioai2d.collect_cmd`) does the waiting, the
asking and the writing:

* :class:`Ask`: show ``text``, feed back the line typed (``None``: the input ended);
* :class:`Wait`: let ``seconds`` of the stream pass (the video, the rest), feed ``None``;
* :class:`Perform`: count ``countdown`` s down ("3, 2, 1, go"), then the gesture for
  ``seconds``; feed ``(t_start, t_end)``, the gesture's span on the recording's time axis;
* :class:`Commit`: the record now holds ``trial``: persist it and feed ``True``, or feed
  ``False`` if the recording does not hold the trial whole (it is then taken out and redone);
* :class:`End`: ``done`` (every trial kept or skipped) or ``quit``.

Per trial: the hint with its gestures (Enter starts it, ``s`` skips it, ``q`` quits);
the video; the SAM ratings (``sam: after_video``); each gesture; the SAM ratings
(``sam: after_trial``); keep it or redo it (``r``); the rest. A trial is the unit that is
kept: one left unfinished (quit, Ctrl-C, a crash) is recorded but unlabelled, and is
done again on ``--resume``.

:class:`SessionRecord` is everything kept: the protocol, the participant's trial plan,
the recordings (one per sitting) and each kept or skipped trial; ``ID.session.json``
(:class:`SessionStore`, written atomically after each trial) is the truth, and each
recording's ``REC.labels.csv`` is derived from it.
"""

from __future__ import annotations

import contextlib
import csv
import io
import json
import os
import re
from dataclasses import dataclass, field
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Generator, Iterator

from ..atomic import replaced_atomically
from ..errors import UserError
from ..recording import EXTENSION
from .protocol import Protocol, TrialPlan, plan

FORMAT = "bioai2d-enrolment"
VERSION = 1
#: A participant id names files (ID.mcap, ID.2.mcap, ID.labels.csv): letters, digits and ``_``, so
#: that no other participant's files can start with ``ID.`` or ``ID-`` (the recorder's own ``REC-1.mcap``).
PARTICIPANT_ID = re.compile(r"^[A-Za-z0-9_]{1,64}$")
#: The SAM scales (Supp. Fig. 34), 1-9, with the meaning of their ends.
SAM = (("valence", "1 unhappy … 5 neutral … 9 happy"), ("arousal", "1 calm … 5 … 9 excited"))
#: The labels CSV's columns: the classifier's (docs/classifier.md), then what enrolment adds.
LABEL_COLUMNS = ("t_start", "t_end", "gesture", "emotion", "participant", "trial", "video", "valence", "arousal")


# ---------------------------------------------------------------------- steps


@dataclass(frozen=True)
class Ask:
    key: str  # start, valence, arousal, keep
    text: str
    trial: TrialPlan
    error: str = ""  # why the previous answer was not taken


@dataclass(frozen=True)
class Wait:
    phase: str  # video, rest
    text: str
    seconds: float
    trial: TrialPlan


@dataclass(frozen=True)
class Perform:
    gesture: str
    emotion: str
    seconds: float
    countdown: int
    trial: TrialPlan
    k: int  # the trial's k-th gesture (0-based)

    @property
    def text(self) -> str:
        return f"{self.gesture}, feeling {self.emotion}"


@dataclass(frozen=True)
class Commit:
    trial: "TrialRecord"


@dataclass(frozen=True)
class End:
    reason: str  # done, quit


Step = Ask | Wait | Perform | Commit | End


# --------------------------------------------------------------------- record


@dataclass
class TrialRecord:
    number: int
    status: str  # done, skipped
    recording: str = ""  # the file name of the recording its spans are on
    spans: list[tuple[float, float, str]] = field(default_factory=list)  # (t_start, t_end, gesture)
    valence: int | None = None
    arousal: int | None = None

    def to_json(self) -> dict[str, Any]:
        return {"number": self.number, "status": self.status, "recording": self.recording,
                "spans": [list(s) for s in self.spans], "valence": self.valence, "arousal": self.arousal}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "TrialRecord":
        return cls(int(d["number"]), str(d["status"]), str(d.get("recording", "")),
                   [(float(a), float(b), str(g)) for a, b, g in d.get("spans", [])],
                   d.get("valence"), d.get("arousal"))


@dataclass
class SessionRecord:
    participant: str
    protocol: Protocol
    protocol_file: str
    plan: list[TrialPlan]
    recordings: list[str] = field(default_factory=list)  # file names, one per sitting, in order
    trials: dict[int, TrialRecord] = field(default_factory=dict)  # by trial number
    created: str = ""

    @classmethod
    def new(cls, participant: str, protocol: Protocol, protocol_file: str) -> "SessionRecord":
        return cls(participant, protocol, protocol_file, plan(protocol, participant),
                   created=datetime.now(timezone.utc).isoformat(timespec="seconds"))

    def pending(self) -> list[TrialPlan]:
        """The trials neither kept nor skipped, in the participant's order."""
        return [t for t in self.plan if t.number not in self.trials]

    def labels(self, recording: str) -> list[dict[str, Any]]:
        """The labels rows of one recording (its kept trials' gestures), in time order."""
        by_number = {t.number: t for t in self.plan}
        rows = []
        for tr in self.trials.values():
            if tr.status != "done" or tr.recording != recording:
                continue
            t = by_number[tr.number]
            rows += [{"t_start": a, "t_end": b, "gesture": g, "emotion": t.emotion, "participant": self.participant,
                      "trial": tr.number, "video": t.video, "valence": tr.valence, "arousal": tr.arousal}
                     for a, b, g in tr.spans]
        return sorted(rows, key=lambda r: r["t_start"])

    def labels_csv(self, recording: str) -> str:
        out = io.StringIO()
        out.write(f"# bioai2d collect: participant {self.participant}, protocol {self.protocol.name or '-'}, "
                  f"recording {recording}\n")
        w = csv.DictWriter(out, LABEL_COLUMNS, lineterminator="\n")
        w.writeheader()
        for r in self.labels(recording):
            # repr: the times exactly as computed from the sample indices
            w.writerow({k: repr(v) if isinstance(v, float) else ("" if v is None else v) for k, v in r.items()})
        return out.getvalue()

    def to_json(self) -> dict[str, Any]:
        return {"format": FORMAT, "version": VERSION, "participant": self.participant, "created": self.created,
                "protocol_file": self.protocol_file, "protocol": self.protocol.model_dump(mode="json"),
                "plan": [t.to_json() for t in self.plan], "recordings": list(self.recordings),
                "trials": [self.trials[n].to_json() for n in sorted(self.trials)]}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> "SessionRecord":
        if d.get("format") != FORMAT or d.get("version") != VERSION:
            raise ValueError(f"not a {FORMAT} file of version {VERSION}")
        trials = [TrialRecord.from_json(t) for t in d["trials"]]
        return cls(str(d["participant"]), Protocol.model_validate(d["protocol"]), str(d.get("protocol_file", "")),
                   [TrialPlan.from_json(t) for t in d["plan"]], list(d["recordings"]),
                   {t.number: t for t in trials}, str(d.get("created", "")))


# -------------------------------------------------------------------- machine


class Enrolment:
    """The flow of the pending trials of ``record`` (see the module docstring).

    ``recording``: the file name of this sitting's recording, where the spans fed in lie.
    """

    def __init__(self, record: SessionRecord, recording: str):
        self.record = record
        self.recording = recording
        self._flow = self._run()
        self.step: Step = next(self._flow)

    def feed(self, result: Any = None) -> Step:
        if isinstance(self.step, End):
            return self.step
        self.step = self._flow.send(result)
        return self.step

    # The flow as one generator: it reads as the protocol does, and stays pure.
    def _run(self) -> Generator[Step, Any, None]:
        p = self.record.protocol
        pending = self.record.pending()
        for i, trial in enumerate(pending):
            while True:  # until the trial is kept or skipped (a redo comes round again)
                total = len(self.record.plan)
                hint = (f"Trial {trial.number}/{total}: {trial.video} ({trial.emotion}), "
                        f"then {', '.join(trial.gestures)}. Enter to start, s to skip, q to quit")
                answer = yield from self._choose(Ask("start", hint, trial), {"": "start", "s": "skip", "q": "quit"})
                if answer == "quit":
                    break
                if answer == "skip":
                    tr = TrialRecord(trial.number, "skipped")
                    self.record.trials[trial.number] = tr
                    yield Commit(tr)
                    break
                if p.video > 0:
                    yield Wait("video", f"Play {trial.video} and let yourself feel {trial.emotion}", p.video, trial)
                sam = (yield from self._sam(trial)) if p.sam == "after_video" else {}
                if sam is None:
                    answer = "quit"
                    break
                spans = []
                for k, g in enumerate(trial.gestures):
                    t0, t1 = yield Perform(g, trial.emotion, p.gesture_duration, p.countdown, trial, k)
                    spans.append((float(t0), float(t1), g))
                if p.sam == "after_trial":
                    sam = yield from self._sam(trial)
                    if sam is None:
                        answer = "quit"
                        break
                answer = yield from self._choose(Ask("keep", "Keep this trial? Enter keeps it, r redoes it, "
                                                             "q quits (without it)", trial),
                                                 {"": "keep", "r": "redo", "q": "quit"})
                if answer == "quit":
                    break
                if answer == "redo":
                    continue
                tr = TrialRecord(trial.number, "done", self.recording, spans, sam.get("valence"), sam.get("arousal"))
                self.record.trials[trial.number] = tr
                if not (yield Commit(tr)):
                    del self.record.trials[trial.number]  # the recording lost part of it: do it again
                    continue
                if p.rest > 0 and i + 1 < len(pending):
                    yield Wait("rest", "Rest", p.rest, trial)
                break
            if answer == "quit":
                yield End("quit")
                return
        yield End("done")

    def _choose(self, ask: Ask, choices: dict[str, str]) -> Generator[Step, Any, str]:
        """Ask until the answer is one of ``choices`` (case and spaces ignored); the input ending is quit."""
        while True:
            line = yield ask
            if line is None:
                return "quit"
            key = line.strip().lower()
            if key in choices:
                return choices[key]
            shown = ", ".join(repr(k) if k else "Enter" for k in choices)
            ask = Ask(ask.key, ask.text, ask.trial, f"{line.strip()!r} is not one of {shown}")

    def _sam(self, trial: TrialPlan) -> Generator[Step, Any, dict[str, int] | None]:
        """The SAM ratings, 1-9 each; None if the participant quits."""
        out: dict[str, int] = {}
        for scale, ends in SAM:
            ask = Ask(scale, f"SAM {scale} ({ends})", trial)
            while True:
                line = yield ask
                if line is None or line.strip().lower() == "q":
                    return None
                s = line.strip()
                if s.isdigit() and 1 <= int(s) <= 9:
                    out[scale] = int(s)
                    break
                ask = Ask(scale, ask.text, trial, f"{s!r}: answer a whole number from 1 to 9 (q quits)")
        return out


# ---------------------------------------------------------------------- files


class SessionStore:
    """A participant's files in the output folder: ``ID.session.json`` (the record), one
    recording per sitting (``ID.mcap``, then ``ID.2.mcap``, ...) and each one's
    ``REC.labels.csv``. Nothing here is ever replaced except by a newer version of itself."""

    def __init__(self, folder: Path, participant: str):
        self.folder = Path(folder)
        self.participant = participant
        self.path = self.folder / f"{participant}.session.json"

    def exists(self) -> bool:
        """Whether this participant has a session (or a recording or labels of one) here already."""
        me = self.participant
        return self.path.exists() or (self.folder / f"{me}.labels.csv").exists() or any(
            any(self.folder.glob(pattern)) for pattern in (f"{me}{EXTENSION}", f"{me}.*", f"{me}-*"))

    @contextlib.contextmanager
    def locked(self) -> Iterator[None]:
        """Hold the participant's lock: two collects for one participant never interleave."""
        import fcntl

        lock = self.folder / f".{self.participant}.lock"
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                raise UserError.at(self.path, 0, "another bioai2d collect is running for this participant") from None
            yield
        finally:
            os.close(fd)

    def load(self) -> SessionRecord:
        try:
            data = json.loads(self.path.read_text(encoding="utf-8"))
            return SessionRecord.from_json(data)
        except FileNotFoundError:
            raise UserError.at(self.path, 0, "no session to resume (start one without --resume)") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise UserError.at(self.path, 0, f"cannot read: {exc}") from None
        except (ValueError, KeyError, TypeError) as exc:
            raise UserError.at(self.path, 0, f"not a readable enrolment session: {exc}") from None

    def next_recording(self) -> Path:
        """This sitting's recording: the first free ``ID.mcap``, ``ID.2.mcap``, ``ID.3.mcap``, ..."""
        k = 1
        while True:
            p = self.folder / (f"{self.participant}{EXTENSION}" if k == 1 else f"{self.participant}.{k}{EXTENSION}")
            # a recorder continuing after a failure writes STEM-1.mcap: keep clear of those too
            if not p.exists() and not any(self.folder.glob(f"{p.stem}-*{EXTENSION}")):
                return p
            k += 1

    def labels_path(self, recording: str) -> Path:
        return self.folder / f"{Path(recording).stem}.labels.csv"

    def save(self, record: SessionRecord) -> list[Path]:
        """Write the record, then every recording's labels (from the record, so a crash between
        the two is repaired by the next save). Returns the labels files."""
        text = json.dumps(record.to_json(), indent=1) + "\n"
        written = []
        try:
            with replaced_atomically(self.path) as tmp:
                tmp.write_text(text, encoding="utf-8")
            for rec in record.recordings:
                if record.labels(rec):
                    path = self.labels_path(rec)
                    with replaced_atomically(path) as tmp:
                        tmp.write_text(record.labels_csv(rec), encoding="utf-8")
                    written.append(path)
        except OSError as exc:
            raise UserError.at(getattr(exc, "filename", None) or self.path, 0,
                               f"cannot write: {exc.strerror or exc}") from None
        return written

