"""The pad simulator: a scenario on a sensor profile -> four electrode voltages + ground truth.

Pipeline (pure numpy/scipy, no asyncio; see the modules for the physics):

1. :func:`bioai2d.sensor.scenario.timeline`: the session's spans, with labels;
2. :func:`bioai2d.sensor.gestures.generate`: each gesture's contact episodes;
3. :meth:`bioai2d.sensor.hairs.HairArray.fire`: which hairs fire, when, how much;
4. :class:`bioai2d.sensor.tribo.HairEvents`: each event's current (eq. 11-17);
5. :func:`bioai2d.sensor.film.film_for_profile`: its split over the electrodes
   through R_ex (Supp. Note 3): ``V_k = I f_k(x, y) R_ex``;
6. :class:`bioai2d.sensor.artefacts.ArtefactRenderer`: noise, hum, drift, ADC, drops.

Steps 1-3 run once per pass of the scenario (:class:`Session`); rendering is
a pure function of the absolute sample index, so :meth:`Simulation.render`
gives the same samples for any split of the stream (the ``simulator`` source
relies on it) and :func:`simulate` writes exactly what the stream plays.

Ground truth (:class:`SimulationResult`): every pulse (time, hair position,
force, phase, charge, peak current) and every gesture (span, label, emotion,
participant), as plain arrays and dicts: ``pulse_rows()``/``gesture_rows()``
are the annotation tracks a recording stores (the native writer's ``pulse``
and ``gesture`` kinds; the CSV sidecars ``REC.truth.csv``/``REC.gestures.csv``).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterator

import numpy as np

from .artefacts import ArtefactRenderer, Artefacts
from .film import film_for_profile
from .gestures import generate
from .hairs import HairArray
from .scenario import GestureStep, PersonSpec, Scenario, Span, timeline
from .tribo import HairEvents, Tribo, _smooth


def _smooth_end(u):
    return _smooth(u)[0]

#: Samples rendered per chunk when a whole recording is made.
CHUNK = 1 << 16


@dataclass
class PulseTable:
    """Ground-truth pulses as parallel arrays, in time order.

    ``phase``: ``release`` (a hair slipping off and snapping back: the spike)
    or ``engage`` (a landing finger compressing a hair fast enough for its
    lobe to reach the signal band). ``t`` the peak of |I|, ``x, y`` the hair
    (mm), ``force`` the contact's peak force while on that hair (N),
    ``charge`` the charge moved (C), ``current`` the signed peak (A),
    ``gesture`` the index into the gestures (-1: none), ``contact`` the finger.
    """

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    force: np.ndarray
    phase: np.ndarray
    charge: np.ndarray
    current: np.ndarray
    gesture: np.ndarray
    contact: np.ndarray

    def __len__(self) -> int:
        return int(self.t.size)

    def select(self, mask) -> "PulseTable":
        return PulseTable(**{k: v[mask] for k, v in vars(self).items()})

    def shifted(self, dt: float, dg: int = 0) -> "PulseTable":
        d = dict(vars(self))
        d["t"] = self.t + dt
        d["gesture"] = np.where(self.gesture >= 0, self.gesture + dg, -1)
        return PulseTable(**d)

    @classmethod
    def concat(cls, parts: list["PulseTable"]) -> "PulseTable":
        return cls(**{k: np.concatenate([getattr(p, k) for p in parts]) for k in vars(parts[0])})


class Session:
    """One realisation (pass) of a scenario: its events, rendered by sample index from 0."""

    def __init__(self, profile, scenario: Scenario, seed: int, pass_index: int = 0):
        self.profile = profile
        self.scenario = scenario
        self.rate = float(profile.adc.rate)
        self.seed = int(seed)
        self.pass_index = int(pass_index)
        spans, people = timeline(scenario)
        self.spans = spans
        self.duration = spans[-1].t_end if spans else 0.0
        self.n = int(round(self.duration * self.rate))
        self.hairs = HairArray(profile)
        self.tribo = Tribo.from_profile(profile)
        self.r_ex = float(profile.adc.r_ex)
        by_id = {p.id: p for p in people}
        pad = (float(profile.pad.width), float(profile.pad.height))
        self.gestures: list[dict[str, Any]] = []
        state: dict = {}
        parts = []
        for k, span in enumerate(spans):
            if span.gesture is None:
                continue
            gi = len(self.gestures)
            rng = np.random.default_rng([self.seed, self.pass_index, 0x6E57, k])
            tr = generate(span.gesture, span.emotion, by_id[span.participant], span.t_start, span.t_end, rng,
                          region=span.region, pad=pad, fingers=span.fingers, gesture_index=gi)
            row = {"t_start": span.t_start, "t_end": span.t_end, "gesture": span.gesture,
                   "emotion": span.emotion, "participant": span.participant, "fingers": tr.fingers,
                   "actions": len(tr.actions)}
            if span.trial is not None:
                row["trial"] = span.trial
            row.update({f"mean_{q}": v for q, v in tr.summary().items() if q in ("force", "speed", "rate", "contact", "duration")})
            self.gestures.append(row)
            # recovery carries over between a session's gestures (same pad)
            parts.append(self.hairs.fire(tr.episodes, state))
        ev = HairEvents.concat(parts)
        order = np.argsort(ev.t_out, kind="stable")
        self.events = ev.take(order)
        film = film_for_profile(profile)
        self.frac = film.split(self.events.x, self.events.y) if len(self.events) else np.zeros((0, 4))
        self._segments()
        self.pulses = self._truth()

    # --------------------------------------------------------------- truth
    def _truth(self) -> PulseTable:
        ev, tr = self.events, self.tribo
        n = len(ev)
        t_rel, i_rel = ev.release_peaks(tr)
        c0 = tr.c_air(tr.air_gap)
        # charge at release: the contact area the hair had reached when the finger left
        g = _smooth_end((ev.t_out - ev.g0) / ev.t_grow)
        q_rel = ev.charge_scale * (tr.q_sc(c0) - tr.q_sc(c0 + tr.c_con(ev.area * g)))
        # A landing's engagement is a pulse of its own when it is short enough to
        # reach the band (a sliding finger's is the first lobe of its release spike).
        fast = np.flatnonzero(ev.landing & (ev.t_app + ev.t_grow <= 1.0 / self.profile.band[0]))
        t_eng, i_eng = ev.engage_peaks(tr, fast)
        q_eng = ev.charge_scale[fast] * (tr.q_sc(tr.c_air(tr.d0)) - tr.q_sc(c0 + tr.c_con(ev.area[fast])))
        phase = np.array(["release"] * n + ["engage"] * fast.size, dtype=object)
        t = np.concatenate([t_rel, t_eng])
        idx = np.concatenate([np.arange(n), fast])
        table = PulseTable(t=t, x=ev.x[idx], y=ev.y[idx], force=ev.force[idx], phase=phase,
                           charge=np.concatenate([q_rel, q_eng]), current=np.concatenate([i_rel, i_eng]),
                           gesture=ev.gesture[idx], contact=ev.contact[idx])
        return table.select(np.argsort(t, kind="stable"))

    def release_reference(self) -> float | None:
        """The SNR reference: median peak electrode voltage over the four channels (V)."""
        rel = self.pulses.current[self.pulses.phase == "release"]
        return float(np.median(np.abs(rel)) * self.r_ex / 4.0) if rel.size else None

    # -------------------------------------------------------------- render
    def _segments(self) -> None:
        """Sample ranges [start, end) to evaluate each event on: its windows, overlaps merged."""
        r = self.rate
        m = len(self.events)
        win = [(np.ceil(a * r).astype(np.int64), np.floor(b * r).astype(np.int64) + 1)
               for a, b in self.events.windows()]
        w0 = np.stack([a for a, _ in win], axis=1)  # (m, 3)
        w1 = np.stack([b for _, b in win], axis=1)
        o = np.argsort(w0, axis=1, kind="stable")
        w0, w1 = np.take_along_axis(w0, o, 1), np.take_along_axis(w1, o, 1)
        starts, ends, who = [], [], []
        cs, ce = w0[:, 0].copy(), w1[:, 0].copy()
        for j in (1, 2):
            join = w0[:, j] <= ce
            ce = np.where(join, np.maximum(ce, w1[:, j]), ce)
            done = ~join
            starts.append(cs[done])
            ends.append(ce[done])
            who.append(np.flatnonzero(done))
            cs = np.where(done, w0[:, j], cs)
            ce = np.where(done, w1[:, j], ce)
        starts.append(cs)
        ends.append(ce)
        who.append(np.arange(m))
        starts, ends, who = np.concatenate(starts), np.concatenate(ends), np.concatenate(who)
        keep = ends > starts
        order = np.argsort(starts[keep], kind="stable")
        self.seg_start = starts[keep][order]
        self.seg_end = ends[keep][order]
        self.seg_event = who[keep][order]
        self.seg_max = int((self.seg_end - self.seg_start).max()) if self.seg_start.size else 0

    def render(self, i0: int, i1: int) -> np.ndarray:
        """The clean electrode voltages for samples [i0, i1) of this pass, (n, 4)."""
        out = np.zeros((i1 - i0, 4))
        if not self.seg_start.size or i1 <= i0:
            return out
        lo = int(np.searchsorted(self.seg_start, i0 - self.seg_max, side="left"))
        hi = int(np.searchsorted(self.seg_start, i1, side="left"))
        for s in range(lo, hi):
            a, b = max(int(self.seg_start[s]), i0), min(int(self.seg_end[s]), i1)
            if a >= b:
                continue
            k = int(self.seg_event[s])
            cur = self.events.current(k, np.arange(a, b) / self.rate, self.tribo)
            out[a - i0 : b - i0] += cur[:, None] * (self.frac[k] * self.r_ex)
        return out


class Simulation:
    """A scenario on a profile, as an endless (``loop``) or finite stream of samples.

    Pass k (a fresh realisation of the scenario, seeded by (seed, k)) covers
    samples [k N, (k + 1) N). Artefacts are drawn by absolute index, so they
    run on across passes. ``artefacts`` overrides the scenario's.
    """

    def __init__(self, profile, scenario: Scenario, seed: int | None = None,
                 artefacts: Artefacts | None = None, loop: bool = False):
        self.profile = profile
        self.scenario = scenario
        self.seed = scenario.seed if seed is None else int(seed)
        self.loop = loop
        self.rate = float(profile.adc.rate)
        self._sessions: dict[int, Session] = {}
        self._performed: list[tuple[int, int, Session]] = []  # (start, stop, session): gestures on cue
        first = self.session(0)
        self.pass_length = first.n
        self.artefacts = ArtefactRenderer(profile, artefacts or scenario.artefacts, self.seed,
                                          first.release_reference())

    @property
    def n(self) -> int | None:
        """Samples in the stream (None: endless)."""
        return None if self.loop else self.pass_length

    def session(self, k: int) -> Session:
        s = self._sessions.get(k)
        if s is None:
            s = Session(self.profile, self.scenario, self.seed, k)
            self._sessions[k] = s
            for old in [j for j in self._sessions if j < k - 1]:  # a stream only moves forward
                del self._sessions[old]
        return s

    def prepared(self, k: int) -> bool:
        return k in self._sessions

    def adopt(self, k: int, session: Session) -> None:
        """Install pass k compiled elsewhere (a worker thread: :class:`Session` is pure)."""
        self._sessions[k] = session
        for old in [j for j in self._sessions if j < k - 1]:
            del self._sessions[old]

    def clean(self, i0: int, i1: int) -> np.ndarray:
        """Pulses only (no artefacts), samples [i0, i1) of the stream."""
        out = np.zeros((i1 - i0, 4))
        N = self.pass_length
        if N <= 0:
            return out
        pos = i0
        while pos < i1:
            k, off = divmod(pos, N)
            take = min(N - off, i1 - pos)
            if self.loop or k == 0:
                out[pos - i0 : pos - i0 + take] = self.session(k).render(off, off + take)
            pos += take
        self._performed = [p for p in self._performed if p[1] > i0]  # a stream only moves forward
        for start, stop, sess in self._performed:
            a, b = max(start, i0), min(stop, i1)
            if a < b:
                out[a - i0 : b - i0] += sess.render(a - start, b - start)
        return out

    # ------------------------------------------------------- gestures on cue
    def performance(self, gesture: str, emotion: str, participant: str, start: int, end: int) -> Session:
        """One gesture over samples [start, end) as a session of its own (pure: compile it in
        any thread, then :meth:`perform` it): how ``bioai2d collect``'s prompts are played by
        a simulated participant. The person is the scenario's of that id (its drawn factors), or
        one of average factors; the draw is seeded by (seed, start), so a take repeats."""
        people = self.scenario.participants
        if participant not in {p.id for p in self.scenario.people()}:
            people = people.model_copy(update={"people": [*people.people, PersonSpec(id=participant)]})
        step = GestureStep(gesture=gesture, emotion=emotion, duration=(end - start) / self.rate,
                           participant=participant)
        sc = Scenario(seed=self.seed, region=self.scenario.region, participants=people, session=[step])
        return Session(self.profile, sc, self.seed, start)

    def perform(self, start: int, session: Session) -> None:
        """Add ``session``'s pulses to the stream from sample ``start`` on (over whatever the
        scenario plays there; the noise is the stream's, drawn once). Samples already rendered
        are not changed: give a ``start`` ahead of the stream."""
        # the release tail of a last contact may outlast the gesture's span
        stop = start + max(session.n, int(session.seg_end.max()) if session.seg_end.size else 0)
        self._performed.append((int(start), stop, session))

    def render(self, i0: int, i1: int) -> tuple[np.ndarray, np.ndarray | None]:
        """Samples [i0, i1) as the ADC delivers them, and the dropped-sample mask (or None)."""
        clean = self.clean(i0, i1)
        return self.artefacts.apply(i0, i1, clean, self._value_at)

    def _value_at(self, j: int) -> np.ndarray:
        v, _ = self.render(j, j + 1)
        return v[0]


@dataclass
class SimulationResult:
    """A simulated recording and its ground truth (see the module docstring).

    ``samples`` (n, 4) volts at ``rate`` Hz, row 0 at t = 0; ``dropped``:
    [start, stop) sample spans that the ADC lost (filled as the scenario says).
    """

    samples: np.ndarray
    rate: float
    pulses: PulseTable
    gestures: list[dict[str, Any]]
    dropped: np.ndarray
    profile: Any
    scenario: Scenario
    seed: int
    info: dict[str, Any] = field(default_factory=dict)

    @property
    def duration(self) -> float:
        return self.samples.shape[0] / self.rate

    def pulse_rows(self) -> list[dict[str, Any]]:
        """One mapping per true pulse: ``t, x, y, force`` first (s, mm, mm, N), then
        ``phase, charge, current, gesture, contact`` (``kind`` is the annotation's own name)."""
        p = self.pulses
        return [{"t": float(p.t[i]), "x": float(p.x[i]), "y": float(p.y[i]), "force": float(p.force[i]),
                 "phase": str(p.phase[i]), "charge": float(p.charge[i]), "current": float(p.current[i]),
                 "gesture": int(p.gesture[i]), "contact": int(p.contact[i])} for i in range(len(p))]

    def gesture_rows(self) -> list[dict[str, Any]]:
        """One mapping per gesture: ``t_start, t_end, gesture, emotion, participant`` first."""
        return [dict(g) for g in self.gestures]

    def drop_rows(self) -> list[dict[str, Any]]:
        return [{"t_start": float(s / self.rate), "t_end": float(e / self.rate), "samples": int(e - s)}
                for s, e in self.dropped]

    def comments(self) -> list[str]:
        sc = self.scenario
        return [f"bioai2d simulate: scenario {sc.name or '(unnamed)'}, seed {self.seed}, profile {self.profile.name}",
                f"rate={self.rate:g} Hz, samples={self.samples.shape[0]}, pulses={len(self.pulses)}, "
                f"gestures={len(self.gestures)}, dropped samples={int((self.dropped[:, 1] - self.dropped[:, 0]).sum()) if self.dropped.size else 0}"]

    def write_csv(self, path: str | Path) -> list[Path]:
        """DESIGN.md's CSV interchange plus sidecars: ``REC.truth.csv`` (pulses),
        ``REC.gestures.csv``, ``REC.annotations.jsonl`` (dropped spans, if any); the
        profile rides in a ``# bioai2d-profile: {json}`` comment. Returns the files written."""
        from ..csvio import write_csv
        from ..errors import UserError

        path = Path(path)
        profile_json = json.dumps(self.profile.to_dict(), sort_keys=True, separators=(",", ":"))
        written = [write_csv(path, self.samples, self.rate, 0.0,
                             [*self.comments(), "bioai2d-profile: " + profile_json])]
        stem = path.with_name(path.stem)
        rows = self.pulse_rows()
        cols = ["t", "x", "y", "force", "phase", "charge", "current", "gesture", "contact"]
        written.append(_write_table(Path(f"{stem}.truth.csv"), cols, rows))
        grows = self.gesture_rows()
        gcols = ["t_start", "t_end", "gesture", "emotion", "participant"]
        gcols += [k for k in dict.fromkeys(k for g in grows for k in g) if k not in gcols]
        written.append(_write_table(Path(f"{stem}.gestures.csv"), gcols, grows))
        if self.dropped.size:
            p = Path(f"{stem}.annotations.jsonl")
            try:
                p.write_text("".join(json.dumps({"kind": "drop", **r}, separators=(",", ":")) + "\n"
                                     for r in self.drop_rows()), encoding="utf-8")
            except OSError as exc:
                raise UserError.at(p, 0, f"cannot write: {exc.strerror or exc}") from None
            written.append(p)
        return written


def _cell(v: Any) -> str:
    if isinstance(v, float):
        return repr(v)  # bit-exact round trip
    return "" if v is None else str(v)


def _write_table(path: Path, cols: list[str], rows: list[dict[str, Any]]) -> Path:
    from ..errors import UserError

    text = ",".join(cols) + "\n" + "".join(",".join(_cell(r.get(c)) for c in cols) + "\n" for r in rows)
    try:
        path.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise UserError.at(path, 0, f"cannot write: {exc.strerror or exc}") from None
    return path


def simulate(profile, scenario: Scenario, seed: int | None = None, artefacts: Artefacts | None = None,
             duration: float | None = None) -> SimulationResult:
    """Render a whole scenario (one pass) with its ground truth.

    ``duration`` (s) cuts the recording short (truth included). The samples
    are exactly what a ``simulator`` source with the same profile, scenario
    and seed streams.
    """
    import time

    t0 = time.perf_counter()
    sim = Simulation(profile, scenario, seed, artefacts)
    n = sim.pass_length if duration is None else min(sim.pass_length, int(round(duration * sim.rate)))
    t1 = time.perf_counter()
    samples = np.empty((n, 4))
    masks = []
    for i0 in range(0, n, CHUNK):
        i1 = min(n, i0 + CHUNK)
        samples[i0:i1], mask = sim.render(i0, i1)
        if mask is not None:
            masks.append((i0, mask))
    dropped = _spans(masks)
    t2 = time.perf_counter()
    s = sim.session(0)
    end = n / sim.rate
    pulses = s.pulses.select(s.pulses.t < end)
    gestures = [g for g in s.gestures if g["t_start"] < end]
    for g in gestures:
        g["t_end"] = min(g["t_end"], end)
    return SimulationResult(samples, sim.rate, pulses, gestures, dropped, profile, scenario, sim.seed,
                            info={"compile_s": t1 - t0, "render_s": t2 - t1, "events": len(s.events)})


def _spans(masks: list[tuple[int, np.ndarray]]) -> np.ndarray:
    out = []
    for i0, m in masks:
        d = np.diff(np.concatenate(([0], m.astype(np.int8), [0])))
        out.extend(zip(np.flatnonzero(d == 1) + i0, np.flatnonzero(d == -1) + i0))
    # a span cut by a chunk boundary continues in the next chunk: join them
    joined: list[list[int]] = []
    for s, e in out:
        if joined and joined[-1][1] == s:
            joined[-1][1] = int(e)
        else:
            joined.append([int(s), int(e)])
    return np.array(joined, dtype=np.int64).reshape(-1, 2)


def iter_blocks(sim: Simulation, n: int, block: int) -> Iterator[tuple[int, np.ndarray, np.ndarray | None]]:
    """(index, samples, dropped mask) blocks of ``sim`` up to sample ``n``."""
    for i0 in range(0, n, block):
        i1 = min(n, i0 + block)
        data, mask = sim.render(i0, i1)
        yield i0, data, mask
