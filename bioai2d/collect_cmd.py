"""``bioai2d collect CONFIG --participant ID --out DIR``: enrolment, a guided labelled session.

The scene runs as ``bioai2d record`` runs it (its sinks, the dashboard included, plus a
recorder on the source's samples, every published topic and the status messages), while
:class:`~bioai2d.enrol.session.Enrolment` (pure) leads the participant through the
protocol and this module does its waiting, asking and writing:

* the terminal shows each prompt, reads the answers from stdin (a line each), and the
  same prompts go out as ``status`` events of kind ``prompt`` (the dashboard shows them,
  the recording keeps them);
* every duration is stream time, counted in the source's samples (``Runtime.clock_index``),
  so a gesture's label is exact in the recording's own time axis whatever the wall clock
  does, and a simulator running faster than real time runs the session faster too;
* a source that can play a participant (the ``simulator``: ``perform(gesture, emotion,
  participant, start, end)``) is told each gesture at the start of its countdown, so the
  simulated pad does what the prompt asks, exactly over the labelled span;
* a trial is kept (``ID.session.json`` and ``REC.labels.csv`` rewritten atomically) once
  the recorder has written its last sample, so a SIGKILL after that cannot lose a labelled
  sample; Ctrl-C (or SIGTERM) stops at once, closes the recording and keeps every trial
  kept so far; ``--resume`` then goes on at the next trial, in a new recording.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import os
import signal
import sys
import threading
from pathlib import Path

from .config import GraphConfig, load_config
from .enrol.protocol import DEFAULT_PROTOCOL, load_protocol
from .enrol.session import (PARTICIPANT_ID, Ask, Commit, End, Enrolment, Perform, SessionRecord, SessionStore,
                            TrialRecord, Wait)
from .errors import Problem, UserError
from .record_cmd import NODE, for_recording
from .stage import Source

HELP = "enrolment: lead a participant through the seed's gesture/emotion protocol, recording labelled sessions"

#: Wall time between two looks at the stream clock (s).
TICK = 0.02
#: Stream time past a trial's last sample before it is kept: the recorder seals a chunk per
#: 0.1 s of samples and writes it before taking more, so by then the trial is on disk.
COMMIT_MARGIN = 0.25
#: Terminal countdowns show the seconds left every this many seconds (the dashboard every second).
TERMINAL_EVERY = 5


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("config", help="the scene: its source is the pad (serial) or, for a dry run, the simulator")
    p.add_argument("--participant", required=True, metavar="ID", help="letters, digits and _ (it names the files)")
    p.add_argument("--out", required=True, metavar="DIR", help="the folder of the participants' sessions")
    p.add_argument("--protocol", default=None, metavar="P",
                   help=f"protocol YAML, or a packaged one by name (default: {DEFAULT_PROTOCOL}, Supp. Fig. 24b; "
                        "on --resume: the session's own)")
    p.add_argument("--resume", action="store_true", help="continue the participant's session at its next trial")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NODE.PARAM=VALUE",
                   help="override a node's param (YAML-typed value); may repeat")


def run(args: argparse.Namespace) -> int:
    pid = args.participant
    if not PARTICIPANT_ID.match(pid):
        raise UserError(Problem("--participant", 0, f"{pid!r}: use 1-64 letters, digits and _ (it names the files)"))
    out = Path(args.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError.at(out, 0, f"cannot create the folder: {exc.strerror or exc}") from None
    store = SessionStore(out, pid)
    with store.locked():
        if args.resume:
            record = store.load()
            if args.protocol is not None:
                proto, file = load_protocol(args.protocol)
                if proto != record.protocol:
                    raise UserError.at(file, 0, f"is not the protocol of the session being resumed "
                                                f"({record.protocol_file}): resume without --protocol")
        else:
            if store.exists():
                raise UserError.at(out, 0, f"participant {pid} has a session here already (nothing is overwritten): "
                                           f"continue it with --resume, or choose another --participant or --out")
            proto, file = load_protocol(args.protocol or DEFAULT_PROTOCOL)
            record = SessionRecord.new(pid, proto, file)
        if not record.pending():
            print(f"{pid}: every trial of the session is kept or skipped already ({store.path}); nothing to do")
            return 0
        config = load_config(args.config, args.overrides)
        rec_path = store.next_recording()
        # a fresh file for each sitting: the recorder refuses to replace anything
        graph = for_recording(config, rec_path, None, "error", status=True)
        resume = f"bioai2d collect {args.config} --participant {pid} --out {args.out} --resume"
        return asyncio.run(Collect(graph, record, store, rec_path, resume).run())


def loop_time() -> float:
    return asyncio.get_running_loop().time()


class _Stopped(Exception):
    """The session ends before its flow does: ``code`` is the exit code."""

    def __init__(self, code: int, why: str):
        super().__init__(why)
        self.code = code


class _Lines:
    """stdin's lines, read by a daemon thread (``os.read``: a thread blocked in it never holds
    up the interpreter's exit, as one in ``sys.stdin.readline`` can), handed to the loop."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.queue: asyncio.Queue[str | None] = asyncio.Queue()
        self._loop = loop
        threading.Thread(target=self._read, name="bioai2d-collect-stdin", daemon=True).start()

    def _read(self) -> None:
        buf = b""
        while True:
            try:
                chunk = os.read(0, 4096)
            except OSError:
                chunk = b""
            if not chunk:
                if buf:
                    self._put(buf.decode("utf-8", "replace"))
                self._put(None)
                return
            buf += chunk
            while b"\n" in buf:
                line, buf = buf.split(b"\n", 1)
                self._put(line.decode("utf-8", "replace").rstrip("\r"))

    def _put(self, line: str | None) -> None:
        try:
            self._loop.call_soon_threadsafe(self.queue.put_nowait, line)
        except RuntimeError:  # the loop has closed: nobody is asking any more
            pass


class Collect:
    """The adapter: runs the scene, drives an :class:`Enrolment` over it (module docstring)."""

    def __init__(self, graph: GraphConfig, record: SessionRecord, store: SessionStore, rec_path: Path,
                 resume_hint: str):
        self.graph, self.record, self.store, self.rec_path = graph, record, store, rec_path
        self._rec_abs = rec_path.resolve()  # as the recorder names its file
        self.resume_hint = resume_hint
        self.recorder = next(n for n in graph.order if n.startswith(NODE))
        self.source = next(s.name for s in graph.nodes.values() if issubclass(s.cls, Source))
        self.cursor = 0  # where the next timed step starts (stream index): timed steps follow on exactly
        self.tty = sys.stdout.isatty()

    # ------------------------------------------------------------------ run

    async def run(self) -> int:
        from .runtime import Runtime

        self.rt = rt = Runtime(self.graph)
        rt.build()
        loop = asyncio.get_running_loop()
        self.interrupted = asyncio.Event()
        signals = {"count": 0}

        def on_signal() -> None:
            signals["count"] += 1
            if signals["count"] > 1:
                os._exit(130)  # a second Ctrl-C: the recording is crash-safe, the record written per trial
            self.interrupted.set()

        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, on_signal)
        self.lines = _Lines(loop)
        await rt.start()
        self.done = asyncio.create_task(rt.wait())
        try:
            code = await self._session()
        except _Stopped as stop:
            print(f"\n{stop}", flush=True)
            code = stop.code
        finally:
            await rt.stop()
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        if self.done.done() and not self.done.cancelled() and self.done.exception():
            raise self.done.exception()  # type: ignore[misc]
        self.done.cancel()
        return code

    async def _session(self) -> int:
        rec, total = self.record, len(self.record.plan)
        self._say(f"collect {rec.participant}: protocol {rec.protocol.name or rec.protocol_file}, "
                  f"{len(rec.pending())} of {total} trials to go; recording into {self.rec_path}")
        await self._until(lambda: self._writer() is not None, waiting=f"the first samples from {self.source!r}")
        self.rate = self.rt.clock_rate
        rec.recordings.append(self.rec_path.name)
        self.store.save(rec)  # the session exists on disk from its first sample: --resume finds it
        machine = Enrolment(rec, self.rec_path.name)
        step = machine.step
        while not isinstance(step, End):
            if isinstance(step, Ask):
                step = machine.feed(await self._ask(step))
            elif isinstance(step, Wait):
                await self._wait(step)
                step = machine.feed(None)
            elif isinstance(step, Perform):
                step = machine.feed(await self._perform(step))
            else:
                step = machine.feed(await self._commit(step))
        self._prompt("end", "")
        kept = sum(t.status == "done" for t in rec.trials.values())
        skipped = sum(t.status == "skipped" for t in rec.trials.values())
        self._say(f"{rec.participant}: {kept} trial(s) kept, {skipped} skipped, {len(rec.pending())} to go")
        labelled = [self.store.folder / r for r in rec.recordings if rec.labels(r)]
        if labelled:
            self._say("train on them: bioai2d train --out MODEL.onnx "
                      + " ".join(f"--recording {p}" for p in labelled) + "   (each REC.labels.csv is found beside it)")
        if step.reason == "quit" and rec.pending():
            self._say(f"paused; continue with: {self.resume_hint}")
        return 0

    # ---------------------------------------------------------------- clock

    def _writer(self):
        return getattr(self.rt.nodes[self.recorder].stage, "writer", None)

    def _now(self) -> int:
        return self.rt.clock_index

    async def _until(self, ready, waiting: str = "") -> None:
        """Until ``ready()``; a signal or the scene ending stops the session."""
        waited = 0.0
        while not ready():
            if self.interrupted.is_set():
                raise _Stopped(130, f"interrupted: the trial in progress is not kept; everything recorded is in "
                                    f"{self.rec_path}, every kept trial in {self.store.path}.\n"
                                    f"continue with: {self.resume_hint}")
            if self.done.done():
                raise _Stopped(1, f"the scene stopped (its source {self.source!r} ended or failed: see the log) "
                                  f"before the session did; continue with: {self.resume_hint}")
            await asyncio.sleep(TICK)
            waited += TICK
            if waiting and 3.0 <= waited < 3.0 + TICK:
                self._say(f"waiting for {waiting}...")

    def _left(self, end: int) -> int:
        """Whole seconds of stream left until sample ``end``, rounded up."""
        return max(0, math.ceil((end - self._now()) / self.rate))

    async def _count(self, start: int, seconds: float, phase: str, text: str, trial, **extra) -> int:
        """Let ``seconds`` of stream pass from ``start``, showing the seconds left; returns the end index."""
        end = start + int(round(seconds * self.rate))
        while True:
            shown = self._left(end)
            self._prompt(phase, text, trial, remaining=shown, **extra)
            if shown and shown < seconds and shown % TERMINAL_EVERY == 0:
                self._out(f" {shown}")
            if shown == 0:
                return end
            await self._until(lambda: self._left(end) != shown)

    # ---------------------------------------------------------------- steps

    async def _ask(self, step: Ask) -> str | None:
        if step.error:
            self._say(f"  ! {step.error}")
        self._out(f"  {step.text}: ")
        get = asyncio.ensure_future(self.lines.queue.get())
        try:
            while not get.done():
                # again every second while it waits: a dashboard opened (or reloaded) meanwhile shows it too
                self._prompt("ask", step.text, step.trial, key=step.key, error=step.error)
                again = loop_time() + 1.0
                await self._until(lambda: get.done() or loop_time() >= again)
        finally:
            get.cancel()
        line = get.result()
        if not self.tty:
            self._out(("(end of input)" if line is None else line) + "\n")  # the transcript shows the answer
        self.cursor = self._now()  # the wall clock ran on while the question waited
        return line

    async def _wait(self, step: Wait) -> None:
        start = max(self.cursor, self._now())
        self._out(f"  {step.text} ({step.seconds:g} s):")
        self.cursor = await self._count(start, step.seconds, step.phase, step.text, step.trial)
        self._out(" done\n")

    async def _perform(self, step: Perform) -> tuple[float, float]:
        start = max(self.cursor, self._now())
        go = start + int(round(step.countdown * self.rate))
        end = go + int(round(step.seconds * self.rate))
        play = getattr(self.rt.nodes[self.source].stage, "perform", None)
        if callable(play):  # the simulator plays the participant, over exactly the labelled span
            play(step.gesture, step.emotion, self.record.participant, go, end)
        info = {"gesture": step.gesture, "emotion": step.emotion, "k": step.k + 1, "of": len(step.trial.gestures)}
        self._out(f"  {step.text}:")
        for n in range(step.countdown, 0, -1):
            at = go - int(round(n * self.rate))
            await self._until(lambda: self._now() >= at)
            self._prompt("ready", f"{step.text}: {n}", step.trial, remaining=n, **info)
            self._out(f" {n},")
        await self._until(lambda: self._now() >= go)
        self._out(" go")
        self.cursor = await self._count(go, step.seconds, "gesture", f"{step.text}: go", step.trial, **info)
        self._out(" stop\n")
        return go / self.rate, end / self.rate

    async def _commit(self, step: Commit) -> bool:
        tr: TrialRecord = step.trial
        if tr.spans:
            first = int(round(tr.spans[0][0] * self.rate))
            last = int(round(tr.spans[-1][1] * self.rate)) + int(round(COMMIT_MARGIN * self.rate))

            def written() -> bool:
                w = self._writer()
                return w is None or w.path != self._rec_abs or (w.next_index or 0) >= last

            await self._until(written)
            w = self._writer()
            if w is None or w.path != self._rec_abs:
                raise _Stopped(1, f"the recording of {self.rec_path} stopped or moved to another file "
                                  f"(see the log): trial {tr.number} is not kept.\ncontinue with: {self.resume_hint}")
            if w.first_index is None or w.first_index > first:
                self._say(f"  the recording does not hold trial {tr.number} whole: do it again")
                return False
        labels = self.store.save(self.record)
        what = "skipped" if tr.status == "skipped" else f"kept ({', '.join(map(str, labels))})"
        self._say(f"  trial {tr.number} {what}")
        return True

    # ----------------------------------------------------------------- show

    def _out(self, text: str) -> None:
        sys.stdout.write(text)
        sys.stdout.flush()

    def _say(self, text: str) -> None:
        self._out(text + "\n")

    def _prompt(self, phase: str, text: str, trial=None, **extra) -> None:
        """The prompt as a status event: the dashboard shows it, the recording keeps it."""
        detail = {"phase": phase, "text": text, "participant": self.record.participant, **extra}
        if trial is not None:
            detail.update(trial=trial.number, trials=len(self.record.plan), emotion=trial.emotion, video=trial.video)
        self.rt.report("collect", "prompt", **detail)
