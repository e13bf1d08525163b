"""``simulator``: the pad, simulated, as a stream of :class:`SampleBlock` (no hardware needed).

A thin adapter over :class:`bioai2d.sensor.simulator.Simulation`: a scenario
file (``scenarios/``) played on the scene's sensor profile (the config's
``sensor:``, i.e. ``ctx.profile``, unless ``profile`` names another), so the
simulated pad is the one the locator is calibrated for.

Time is the sample index: block k holds samples [k B, (k + 1) B) of the
session, and every sample is a pure function of its index, so the stream is
the same for any ``block`` and ``speed`` and equals what ``bioai2d simulate``
writes for the same scenario and seed. With ``loop`` the scenario runs again
and again, each pass a fresh take (seeded by (seed, pass)); the index keeps
counting and the noise runs on. The next pass is prepared in a worker
thread while the current one plays, so the event loop never waits on it.

Pacing as the replay's: at ``speed > 0`` a block is emitted when its last
sample would have arrived (absolute schedule, no drift); at 0 as fast as the
graph takes it. Dropped samples with ``fill: gap`` leave the index jumping
(``gap_before``), as a serial link's would. Hot-swap: ``state()`` is the next
sample not yet delivered.

Playing a participant: :meth:`SimulatorSource.perform` adds a gesture on cue
(``bioai2d collect`` calls it for each prompt when the scene's source is the
simulator, so an enrolment runs end to end without a person). The gesture is
compiled in a worker thread; the stream waits for it only if it reaches the
gesture's first sample before that is done.
"""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from pydantic import Field

from bioai2d.errors import ConfigError, Problem
from bioai2d.messages import Message, SampleBlock
from bioai2d.sensor.artefacts import Artefacts
from bioai2d.sensor.profile import load_profile
from bioai2d.sensor.scenario import check_against, load_scenario
from bioai2d.sensor.simulator import Session, Simulation
from bioai2d.stage import EmitFn, Source, StageContext, StageParams

# Indirections so that tests can observe pacing without the wall clock.
_sleep = asyncio.sleep


def _clock() -> float:
    return asyncio.get_running_loop().time()


class SimulatorSource(Source):
    description: ClassVar[str] = "simulated pad: a scenario of gestures on the sensor profile, as sample blocks"
    outputs: ClassVar[dict[str, type[Message]]] = {"samples": SampleBlock}

    #: If the schedule falls this far behind (s), it is re-based instead of bursting.
    MAX_LAG: ClassVar[float] = 1.0

    class Params(StageParams):
        scenario: str = Field(min_length=1, description="scenario YAML, relative to the config's folder")
        profile: str | None = Field(None, description="sensor profile YAML (default: the config's sensor)")
        seed: int | None = Field(None, ge=0, description="default: the scenario's seed")
        speed: float = Field(1.0, ge=0, allow_inf_nan=False,
                             description="1 = real time, N = N times faster, 0 = as fast as possible")
        block: float = Field(0.01, gt=0, le=60, allow_inf_nan=False, description="block length in seconds")
        block_samples: int | None = Field(None, ge=1, le=10_000_000, description="block length in samples (overrides block)")
        loop: bool = Field(False, description="run the scenario again and again (a fresh take each pass)")
        duration: float | None = Field(None, gt=0, allow_inf_nan=False, description="stop after this many seconds")
        artefacts: Artefacts | None = Field(None, description="override the scenario's noise and artefacts")

    params: Params

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        self.sim: Simulation | None = None
        self._index = 0  # next sample to deliver
        self._gap = 0  # dropped samples not yet announced (fill: gap)
        self._block = 1
        self._end: int | None = None
        self._next: asyncio.Future | None = None
        self._rendered = 0  # samples rendered so far: a cue can only start after them
        self._cues: list[tuple[int, asyncio.Future]] = []  # (start, future Session) not yet playing

    # ----------------------------------------------------------------- setup

    def prepare(self) -> None:
        p = self.params
        path = self.ctx.resolve(p.scenario)
        profile = load_profile(self.ctx.resolve(p.profile)) if p.profile else self.ctx.profile
        scenario = load_scenario(path, (profile.pad.width, profile.pad.height))
        check_against(scenario, (profile.pad.width, profile.pad.height), str(path))
        self.sim = Simulation(profile, scenario, p.seed, p.artefacts, loop=p.loop)
        if self.sim.pass_length <= 0:
            raise ConfigError(Problem(str(path), 0, f"{self.ctx.node}: the scenario is empty"))
        rate = self.sim.rate
        self._block = p.block_samples if p.block_samples is not None else max(1, int(round(p.block * rate)))
        end = None if p.loop else self.sim.pass_length
        if p.duration is not None:
            cap = int(round(p.duration * rate))
            end = cap if end is None else min(end, cap)
        self._end = end

    @property
    def rate(self) -> float:
        self._ensure()
        assert self.sim is not None
        return self.sim.rate

    def _ensure(self) -> None:
        if self.sim is None:
            self.prepare()

    # -------------------------------------------------------------- hot-swap

    def state(self) -> dict[str, int]:
        return {"index": self._index, "gap": self._gap}

    def restore(self, state: Any) -> None:
        if isinstance(state, dict) and "index" in state:
            self._index = int(state["index"])
            self._gap = int(state.get("gap", 0))

    # ----------------------------------------------------- playing a person

    def perform(self, gesture: str, emotion: str, participant: str, start: int, end: int) -> int:
        """Play ``gesture`` with ``emotion`` as ``participant`` over stream samples [start, end);
        returns the start actually used (not before the next sample to render: what is rendered
        stays as it was). Call it from the event loop, while the source runs."""
        self._ensure()
        sim = self.sim
        assert sim is not None
        start = max(int(start), self._rendered)
        if end > start:
            fut = asyncio.ensure_future(asyncio.to_thread(sim.performance, gesture, emotion, participant,
                                                          start, int(end)))
            self._cues.append((start, fut))
        return start

    async def _cued(self, i1: int) -> None:
        """Install every cued gesture that starts before sample ``i1`` (waiting for its compile)."""
        due = [c for c in self._cues if c[0] < i1]
        if not due:
            return
        self._cues = [c for c in self._cues if c[0] >= i1]
        assert self.sim is not None
        for start, fut in due:
            try:
                self.sim.perform(start, await fut)
            except Exception as exc:  # a bad cue is the caller's mistake: the stream goes on without it
                self.ctx.log.error("%s: cannot perform the cued gesture at sample %d: %s", self.ctx.node, start, exc)

    # ------------------------------------------------------------------- run

    async def _ready(self, k: int) -> None:
        """Make sure pass k is compiled, in a worker thread (and start on pass k + 1)."""
        sim = self.sim
        assert sim is not None
        if not sim.loop:
            return
        if not sim.prepared(k):
            sim.adopt(k, await asyncio.to_thread(Session, sim.profile, sim.scenario, sim.seed, k))
        if self._next is None or self._next.done():
            if self._next is not None and self._next.done() and not self._next.cancelled() \
                    and self._next.exception() is None:
                kk, sess = self._next.result()
                if not sim.prepared(kk):
                    sim.adopt(kk, sess)
            if not sim.prepared(k + 1):
                self._next = asyncio.ensure_future(asyncio.to_thread(
                    lambda: (k + 1, Session(sim.profile, sim.scenario, sim.seed, k + 1))))

    async def run(self, emit: EmitFn) -> None:
        self._ensure()
        sim = self.sim
        assert sim is not None
        rate, speed = sim.rate, self.params.speed
        per_s = rate * speed
        t_start, base = _clock(), self._index
        N = sim.pass_length
        try:
            while self._end is None or self._index < self._end:
                i0 = self._index
                i1 = i0 + self._block if self._end is None else min(i0 + self._block, self._end)
                await self._ready(i0 // N)
                if (i1 - 1) // N != i0 // N:
                    await self._ready((i1 - 1) // N)
                if speed > 0:
                    due = t_start + (i1 - base) / per_s
                    now = _clock()
                    if now - due > self.MAX_LAG:
                        self.ctx.log.warning("%s: %.3g s behind schedule; re-basing", self.ctx.node, now - due)
                        t_start, base = now, i1
                    while (wait := due - _clock()) > 0:
                        await _sleep(wait)
                else:
                    await _sleep(0)
                if self._cues:
                    await self._cued(i1)
                data, mask = sim.render(i0, i1)
                self._rendered = i1
                if mask is None or sim.artefacts.spec.drops.fill != "gap":
                    await emit("samples", SampleBlock(index=i0, rate=rate, data=data, gap_before=self._gap))
                    self._index, self._gap = i1, 0
                else:
                    await self._emit_with_gaps(emit, i0, data, mask)
        finally:
            if self._next is not None and not self._next.done():
                self._next.cancel()
            for _, fut in self._cues:
                fut.cancel()

    async def _emit_with_gaps(self, emit: EmitFn, i0: int, data: np.ndarray, mask: np.ndarray) -> None:
        """The block's runs of good samples, each announcing the dropped ones before it.

        ``(_index, _gap)`` always say where a successor resumes and how many
        dropped samples before that point are still unannounced (it re-renders,
        and so re-finds, every drop after it).
        """
        d = np.diff(np.concatenate(([1], mask.astype(np.int8), [1])))
        starts, stops = np.flatnonzero(d == -1), np.flatnonzero(d == 1)  # runs of good samples
        pos = 0
        for a, b in zip(starts, stops):
            gap = self._gap + int(a - pos)
            await emit("samples", SampleBlock(index=i0 + int(a), rate=self.sim.rate, data=data[a:b],
                                              gap_before=gap))
            self._index, self._gap = i0 + int(b), 0
            pos = int(b)
        # trailing drops are announced by the next block
        self._index, self._gap = i0 + mask.size, self._gap + int(mask.size - pos)
