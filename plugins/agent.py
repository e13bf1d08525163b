"""``agent``: the affective agent. Gesture + emotion verdicts in context -> the owner's mood and the robot's action.

Shape (an :class:`~bioai2d.stage.AsyncTransform`): ``process()`` is
synchronous and does no I/O. It pairs the two verdicts of an episode into a
cue and applies the call policy (:mod:`bioai2d.agent.policy`), then either
answers at once - the embedded ``rules`` backend, a cached answer, or the
rules fallback while the remote backend is down - or puts the cue in a
one-slot, latest-wins request slot. ``run()``, the stage's async side, serves
that slot: debounce, rate and budget limits, the remote call with its own
timeout and retries, fallback to ``rules`` with a ``status`` event. So the
signal path never waits on the LLM, and nothing queues without bound: one
request in flight, at most one waiting.

Mood and action events carry the cue's sample index (``t`` is when the
classifier decided), not the time the answer arrived; ``latency`` in the mood
event is the wall-clock delay. With the ``rules`` backend every answer is made
inside ``process()``, so replays reproduce the events exactly.

Status events (topic ``status``, ``node: agent``): ``agent_backend`` (which
backend answers and why; at start and whenever that changes),
``agent_fallback`` (a remote call failed; reason, attempts),
``agent_limit`` (the rate or session budget started refusing calls). Each
carries the counters. See ``docs/agent.md``.
"""

from __future__ import annotations

import asyncio
import time
from typing import Any, ClassVar

from pydantic import Field, ValidationError, model_validator

from bioai2d.agent import backend as backends
from bioai2d.agent.backend import Backend, BackendEnv, BackendError, Request
from bioai2d.agent.context import SceneContext, load_context_file
from bioai2d.agent.cue import Cue
from bioai2d.agent.fusion import summary
from bioai2d.agent.policy import Debouncer, EpisodeTracker, RateLimiter, ReplyCache
from bioai2d.agent.reply import AgentReply
from bioai2d.errors import PluginError
from bioai2d.messages import Action, Emotion, Gesture, Message, Mood
from bioai2d.stage import AsyncTransform, Emitted, EmitFn, StageContext, StageParams

RULES = "rules"


class CallPolicy(StageParams):
    debounce_s: float = Field(0.25, ge=0, le=60, allow_inf_nan=False,
                              description="coalesce cues closer than this (wall time); the newest is asked")
    max_per_minute: int = Field(20, ge=0, le=10000, description="remote calls in any 60 s; beyond, rules answer")
    max_per_session: int = Field(1000, ge=0, le=10_000_000, description="remote calls in this daemon's life (survives hot-swaps)")
    cache_size: int = Field(256, ge=0, le=100000, description="answers kept per (context, gesture, emotion); 0 = no cache")
    cache_ttl_s: float | None = Field(None, gt=0, allow_inf_nan=False, description="forget cached answers after this long; null = never")


class AffectiveAgent(AsyncTransform):
    description: ClassVar[str] = "the owner's mood (sub-emotions) and the robot dog's action, from the tactile cue in context"
    inputs: ClassVar[dict[str, type[Message]]] = {"gesture": Gesture, "emotion": Emotion}
    outputs: ClassVar[dict[str, type[Message]]] = {"mood": Mood, "action": Action}

    class Params(StageParams):
        backend: str = Field(RULES, description="agent backend (entry point in bioai2d.agent_backends): rules, openai, ...")
        backends: dict[str, dict[str, Any]] = Field(
            default_factory=dict, description="params per backend name, e.g. {openai: {model: ..., timeout_s: 10}}"
        )
        context: SceneContext | None = Field(None, description="scenario, owner, robot, relationship, notes")
        context_file: str | None = Field(None, description="YAML file with the context (relative to the config); `context` overrides its keys")
        policy: CallPolicy = Field(default_factory=CallPolicy)

        @model_validator(mode="after")
        def _backend_params(self) -> "AffectiveAgent.Params":
            # Validate every named backend's params now, so a typo in
            # backends.openai.timout_s is a FILE:LINE error at load, not at run.
            errors: list[dict[str, Any]] = []
            for name in dict.fromkeys([self.backend, RULES, *self.backends]):
                try:
                    cls = backends.load(name)
                except PluginError as exc:
                    loc = ("backend",) if name == self.backend else ("backends", name)
                    errors.append({"type": "value_error", "loc": loc, "input": name, "ctx": {"error": str(exc)}})
                    continue
                try:
                    cls.Params.model_validate(self.backends.get(name) or {})
                except ValidationError as exc:
                    for er in exc.errors():
                        e = {"type": er["type"], "loc": ("backends", name, *er["loc"]), "input": er["input"]}
                        if er.get("ctx"):
                            e["ctx"] = er["ctx"]
                        errors.append(e)
            if errors:
                raise ValidationError.from_exception_data("AffectiveAgent.Params", errors)  # type: ignore[arg-type]
            return self

    def __init__(self, params: StageParams, ctx: StageContext):
        super().__init__(params, ctx)
        p = self.params
        env = BackendEnv(ctx.config_dir, ctx.log, ctx.report)
        self.backend = self._make_backend(p.backend, env)
        # The fallback: always there, answers in microseconds, never fails.
        self.rules = self.backend if p.backend == RULES else self._make_backend(RULES, env)
        self.context: SceneContext | None = p.context
        self.digest = ""
        self.tracker = EpisodeTracker()
        self.cache: ReplyCache[AgentReply] = ReplyCache(p.policy.cache_size, p.policy.cache_ttl_s)
        self.limiter = RateLimiter(p.policy.max_per_minute, p.policy.max_per_session)
        self.slot: Debouncer[tuple[Cue, float]] = Debouncer(p.policy.debounce_s)
        self.inflight: tuple[Cue, float] | None = None
        self.wake = asyncio.Event()
        self.closing = False
        # Why the remote backend cannot answer ("" = it can), as a short word
        # for events and a message for people. `disabled`: only a config
        # change fixes it (no key, key refused); otherwise it is re-probed.
        self.down = ""
        self.down_message = ""
        self.disabled = False
        self.probed_at: float | None = None
        self.reported: tuple[str, str] | None = None
        self.logged = ""  # the last problem written to the log (each is logged once)
        self.limit_state = ""
        self.counters = {"cues": 0, "answers": 0, "requests": 0, "cached": 0, "fallbacks": 0,
                         "rate_limited": 0, "budget_exhausted": 0, "superseded": 0}
        #: Monotonic wall clock (seconds) for the policy; tests may replace it.
        self.clock = time.monotonic

    def _make_backend(self, name: str, env: BackendEnv) -> Backend:
        cls = backends.load(name)
        return cls(cls.Params.model_validate(self.params.backends.get(name) or {}), env)

    # ------------------------------------------------------------ lifecycle

    def prepare(self) -> None:
        p = self.params
        context = p.context
        if p.context_file:
            base = load_context_file(self.ctx.resolve(p.context_file))
            context = base if p.context is None else base.merged(p.context, set(p.context.model_fields_set))
        self.context = context
        self.digest = context.digest() if context is not None else "none"
        if not self.backend.local:
            try:
                self.backend.prepare()
            except BackendError as exc:
                # A clear warning now (on the console as the daemon starts), a
                # status event once it runs; never a failed start.
                self.ctx.log.warning("agent: backend %r unusable: %s; the rules backend answers instead", p.backend, exc)
                self.down, self.down_message, self.disabled = exc.reason, str(exc), True
                self.logged = str(exc)

    def flush(self) -> Emitted:
        self.closing = True
        self.wake.set()
        return ()

    # ------------------------------------------------------------- process

    def process(self, port: str, msg: Message) -> Emitted:
        assert isinstance(msg, (Gesture, Emotion))
        cue = self.tracker.offer(port, msg)
        if cue is None:
            return ()
        self.counters["cues"] += 1
        now = self.clock()
        if self.backend.local:
            # Answered within this call: no wait to report (latency 0), so that a
            # replay reproduces the events exactly, this field included.
            return self._answer_local(self.backend, cue, None)
        hit = self.cache.get(self._key(cue), now)
        if hit is not None:
            self.counters["cached"] += 1
            return self._publish(cue, hit, self.backend.name, now, cached=True)
        if self.disabled or (self.down and not self._reprobe_due(now)):
            return self._answer_local(self.rules, cue, now, fallback=self.down)
        if self.slot.pending is not None:
            self.counters["superseded"] += 1
        self.slot.push((cue, now), now)
        self.wake.set()
        return ()

    # ----------------------------------------------------------- async side

    async def run(self, emit: EmitFn) -> None:
        if self.backend.local:
            # Only work restored from a predecessor can be waiting here.
            while (item := self.slot.take(float("inf"))) is not None:
                for port, m in self._answer_local(self.backend, item[0], item[1]):
                    await emit(port, m)
            return
        if self.probed_at is None:
            await self._probe()
        while True:
            item = await self._next()
            if item is None:
                return
            self.inflight = item
            try:
                out = await self._serve(*item)
            except asyncio.CancelledError:
                self.slot.push_back(item)  # a restarted run (hot-swap of a kept instance) asks again
                raise
            finally:
                self.inflight = None
            for port, m in out:
                await emit(port, m)

    async def _next(self) -> tuple[Cue, float] | None:
        while True:
            now = self.clock()
            # At end of stream the debounce is moot: nothing newer will come.
            item = self.slot.take(float("inf") if self.closing else now)
            if item is not None:
                return item
            if self.closing:
                return None
            due = self.slot.due_in(now)
            self.wake.clear()
            try:
                await asyncio.wait_for(self.wake.wait(), due)
            except TimeoutError:
                pass

    async def _probe(self) -> None:
        self.probed_at = self.clock()
        if not self.disabled:
            try:
                await self.backend.start()
                self.down, self.down_message = "", ""
            except BackendError as exc:
                self.down, self.down_message = exc.reason, str(exc)
        self._health()

    def _health(self) -> None:
        """Report which backend answers: once at start, then whenever that changes."""
        now = (self.down, self.down_message)
        if now == self.reported:
            return
        self.reported = now
        if self.down and self.down_message != self.logged:
            self.logged = self.down_message
            self.ctx.log.warning("agent: %s; the rules backend answers", self.down_message)
        self.ctx.report(
            "agent_backend", active=RULES if self.down else self.backend.name, configured=self.backend.name,
            reason=self.down, message=self.down_message, **self.backend.describe(), counters=dict(self.counters),
        )

    async def _serve(self, cue: Cue, t_cue: float) -> list[tuple[str, Message]]:
        now = self.clock()
        hit = self.cache.peek(self._key(cue), now)
        if hit is not None:  # answered while this one waited
            self.counters["cached"] += 1
            return self._publish(cue, hit, self.backend.name, t_cue, cached=True)
        if self.down and not self.disabled and self._reprobe_due(now):
            await self._probe()
        if self.down:
            return self._answer_local(self.rules, cue, t_cue, fallback=self.down)
        why = self.limiter.admit(now)
        if why:
            self.counters[why] += 1
            if why != self.limit_state:
                self.ctx.report("agent_limit", reason=why, per_minute=self.limiter.per_minute,
                                per_session=self.limiter.per_session, counters=dict(self.counters))
            self.limit_state = why
            return self._answer_local(self.rules, cue, t_cue, fallback=why)
        self.limit_state = ""
        self.counters["requests"] += 1
        try:
            reply = await self.backend.answer(Request(self.context, cue))
        except BackendError as exc:
            self.counters["fallbacks"] += 1
            self.ctx.report("agent_fallback", reason=exc.reason, attempts=exc.attempts, error=str(exc)[:300],
                            budget_left=self.limiter.remaining, counters=dict(self.counters))
            if exc.reason in ("unreachable", "api_key_refused"):
                self.down, self.down_message = exc.reason, str(exc)
                self.disabled = exc.reason == "api_key_refused"
                self.probed_at = self.clock()
                self._health()
            return self._answer_local(self.rules, cue, t_cue, fallback=exc.reason)
        self.cache.put(self._key(cue), reply, self.clock())
        return self._publish(cue, reply, self.backend.name, t_cue)

    # -------------------------------------------------------------- helpers

    def _key(self, cue: Cue) -> tuple[str, str, str]:
        return (self.digest, *cue.key)

    def _reprobe_due(self, now: float) -> bool:
        if self.probed_at is None:
            return True
        reprobe = getattr(self.backend.params, "reprobe_s", 30.0)
        return now - self.probed_at >= reprobe

    def _answer_local(self, backend: Backend, cue: Cue, t_cue: float | None,
                      fallback: str = "") -> list[tuple[str, Message]]:
        if fallback:
            self.counters["fallbacks"] += 1
        reply = backend.answer_now(Request(self.context, cue))
        return self._publish(cue, reply, backend.name, t_cue, fallback=fallback)

    def _publish(self, cue: Cue, reply: AgentReply, backend: str, t_cue: float | None, cached: bool = False,
                 fallback: str = "") -> list[tuple[str, Message]]:
        self.counters["answers"] += 1
        probs = reply.probs()
        label = next(iter(probs))
        s = summary(probs)
        coarse = max(("positive", "neutral", "negative"), key=lambda c: s[f"p_{c}"])
        spec = reply.action.spec()
        latency = 0.0 if t_cue is None else max(0.0, self.clock() - t_cue)
        mood = Mood(
            cue.index, cue.rate, start=cue.start, label=label, coarse=coarse,
            probs=tuple(probs.items()), valence=s["valence"], arousal=s["arousal"], gesture=cue.gesture,
            emotion=cue.emotion, backend=backend, rationale=reply.rationale, cached=cached, fallback=fallback,
            latency=latency,
        )
        action = Action(
            cue.index, cue.rate, start=cue.start, id=spec.id, motion=spec.motion, intensity=spec.intensity,
            sound=spec.sound, approach=spec.approach, utterance=reply.utterance, mood=label, backend=backend,
        )
        return [("mood", mood), ("action", action)]

    # ------------------------------------------------------- state, metrics

    def state(self) -> Any:
        pending = [x for x in (self.inflight, self.slot.pending.item if self.slot.pending else None) if x is not None]
        return {
            "tracker": self.tracker.state(),
            "cache": list(self.cache.items.items()),
            "limiter": (list(self.limiter.times), self.limiter.used),
            "counters": dict(self.counters),
            "pending": pending[-1:],  # latest wins, as in the slot
        }

    def restore(self, state: Any) -> None:
        if not state:
            return
        self.tracker.restore(state["tracker"])
        for key, (t, reply) in state["cache"]:
            self.cache.items[key] = (t, reply)  # keys carry the context digest: a new context misses
        times, used = state["limiter"]
        self.limiter.times.extend(times)
        self.limiter.used = used
        self.counters.update(state["counters"])
        for item in state["pending"]:
            self.slot.push(item, float("-inf"))

    def metrics(self) -> dict[str, float]:
        out: dict[str, float] = {k: float(v) for k, v in self.counters.items()}
        out["budget_left"] = float(self.limiter.remaining)
        out["backend_down"] = 1.0 if self.down else 0.0
        return out
