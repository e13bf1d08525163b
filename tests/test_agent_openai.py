"""The agent stage in a running graph against a real chat-completions server on loopback.

Each test starts :class:`fake_llm.FakeLLM` (asyncio HTTP server on 127.0.0.1)
and a graph ``t_cues -> agent -> t_collect``; the test feeds classifier
verdicts and waits (bounded) for the agent's events. Nothing passes or fails
on timing: slowness is scripted on the server and counted on our side.
"""

from __future__ import annotations

import asyncio
import logging
import socket
from typing import Any

import pytest
import yaml

import agent_stages  # noqa: F401  (registers t_cues)
from agent_stages import CueFeed
from bioai2d.config import load_config
from bioai2d.runtime import Runtime
from fake_llm import SEED_REPLY, FakeLLM
from stages import Collect

KEY_ENV = "BIOAI2D_TEST_LLM_KEY"
CONTEXT = {
    "scenario": "One evening, the man comes home from work.",
    "owner": {"name": "David", "traits": ["lively", "cheerful", "loves life"]},
    "robot": {"name": "Pip", "traits": ["loyal"]},
    "relationship": "best friends",
}


class Graph:
    def __init__(self, rt: Runtime, task: asyncio.Task, feed: asyncio.Queue, sink: Collect):
        self.rt, self.task, self.feed, self.sink = rt, task, feed, sink

    @property
    def agent(self):
        return self.rt.nodes["agent"].stage

    def moods(self) -> list[Any]:
        return [m for t, m in self.sink.got if t == "mood"]

    def actions(self) -> list[Any]:
        return [m for t, m in self.sink.got if t == "action"]

    def status(self, kind: str) -> list[Any]:
        return [s for s in self.sink.status if s.kind == kind]

    async def cue(self, gesture: str, emotion: str, episode: int, wait: bool = True) -> Any:
        """Feed one episode's verdicts; with ``wait``, until its mood is out (bounded)."""
        before = len(self.moods())
        self.feed.put_nowait((gesture, emotion, episode))
        if wait:
            await until(lambda: len(self.moods()) > before)
            return self.moods()[-1]
        return None

    async def finish(self) -> None:
        self.feed.put_nowait(None)
        await asyncio.wait_for(self.task, 20)


async def until(cond, timeout: float = 10.0) -> None:
    async def poll():
        while not cond():
            await asyncio.sleep(0.005)

    await asyncio.wait_for(poll(), timeout)


async def start(tmp_path, openai: dict[str, Any] | None = None, policy: dict[str, Any] | None = None,
                backend: str = "openai", context: dict | None = CONTEXT, name: str = "g",
                runtime: dict[str, Any] | None = None) -> Graph:
    params: dict[str, Any] = {"backend": backend, "policy": {"debounce_s": 0.0, **(policy or {})},
                              "backends": {"openai": {"api_key_env": KEY_ENV, "timeout_s": 2, "retries": 2,
                                                      "backoff_s": 0.01, **(openai or {})}}}
    if context is not None:
        params["context"] = context
    doc = {
        "nodes": {
            "source": {"plugin": "t_cues", "params": {"key": name}},
            "agent": {"plugin": "agent", "inputs": {"gesture": "source.gesture", "emotion": "source.emotion"},
                      "params": params},
            "sink": {"plugin": "t_collect", "inputs": {"events": ["agent.mood", "agent.action"]}},
        },
        "runtime": {"backoff_initial": 0.01, "backoff_max": 0.02, **(runtime or {})},
    }
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(doc))
    feed: asyncio.Queue = asyncio.Queue()
    CueFeed.feeds[name] = feed
    rt = Runtime(load_config(path))
    rt.build()
    task = asyncio.create_task(rt.run())
    return Graph(rt, task, feed, Collect.instances["sink"])


@pytest.fixture
async def llm(monkeypatch):
    monkeypatch.setenv(KEY_ENV, "sk-test-123")
    server = await FakeLLM().start()
    yield server
    await server.close()


# ---------------------------------------------------------------- good path


async def test_good_reply_is_published_as_mood_and_action(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url, "model": "test-model"})
    mood = await g.cue("stroke", "negative", 1)
    await g.finish()
    assert mood.backend == "openai" and mood.label == "tired" and mood.coarse == "negative" and not mood.fallback
    assert dict(mood.probs) == {s["name"]: s["p"] for s in SEED_REPLY["sub_emotions"]}
    assert mood.index == 1800 and mood.start == 1000  # the cue's sample time, not the answer's
    assert -1 < mood.valence < 0
    act = g.actions()[-1]
    assert act.id == "nuzzle.gentle.soft_whine.approach" and act.utterance == SEED_REPLY["utterance"]
    assert len(llm.requests) == 1 and llm.probes == 1
    req = llm.requests[0]
    assert req["headers"]["authorization"] == "Bearer sk-test-123"
    body = req["body"]
    assert body["model"] == "test-model" and body["response_format"]["type"] == "json_schema"
    user = body["messages"][-1]["content"]
    assert user.index("[CONTEXTUAL INFORMATION]") < user.index("[AFFECTIVE TACTILE INPUT]") < user.index("[USER QUERY]")
    assert "David strokes the dog and the owner's mood is negative" in user
    assert [s.detail["active"] for s in g.status("agent_backend")] == ["openai"]


async def test_chunked_response_body(tmp_path, llm):
    llm.default = ("chunked", SEED_REPLY)
    g = await start(tmp_path, {"base_url": llm.base_url})
    mood = await g.cue("pat", "positive", 1)
    await g.finish()
    assert mood.backend == "openai" and mood.label == "tired"


# ------------------------------------------------------------ failure modes


async def test_slow_replies_time_out_are_retried_then_rules_answer(tmp_path, llm):
    llm.default = ("slow", 3.0)
    g = await start(tmp_path, {"base_url": llm.base_url, "timeout_s": 0.2, "retries": 1, "backoff_s": 0.05})
    mood = await g.cue("stroke", "negative", 1)
    stats = dict(g.agent.backend.stats)
    await g.finish()
    assert len(llm.requests) == 2  # the first attempt and one retry
    assert stats["timeouts"] == 2 and stats["last_delays"] == [0.05]
    assert mood.backend == "rules" and mood.fallback == "timeout"
    assert g.actions()[-1].backend == "rules"
    (fb,) = g.status("agent_fallback")
    assert fb.detail["reason"] == "timeout" and fb.detail["attempts"] == 2
    assert fb.detail["counters"]["fallbacks"] == 1


async def test_http_500_is_retried_with_exponential_backoff(tmp_path, llm):
    llm.script.extend([("status", 500), ("status", 503)])
    g = await start(tmp_path, {"base_url": llm.base_url, "retries": 2, "backoff_s": 0.01})
    mood = await g.cue("stroke", "negative", 1)
    stats = dict(g.agent.backend.stats)
    await g.finish()
    assert len(llm.requests) == 3 and stats["http_errors"] == 2 and stats["last_delays"] == [0.01, 0.02]
    assert mood.backend == "openai" and not g.status("agent_fallback")


async def test_http_500_every_time_falls_back_with_a_status_event(tmp_path, llm):
    llm.default = ("status", 500)
    g = await start(tmp_path, {"base_url": llm.base_url, "retries": 2})
    mood = await g.cue("slap", "negative", 1)
    await g.finish()
    assert len(llm.requests) == 3
    assert mood.backend == "rules" and mood.fallback == "http_500"
    assert g.status("agent_fallback")[0].detail["reason"] == "http_500"


async def test_401_is_not_retried_and_disables_the_backend(tmp_path, llm):
    llm.default = ("status", 401)
    g = await start(tmp_path, {"base_url": llm.base_url, "retries": 3})
    m1 = await g.cue("pat", "positive", 1)
    m2 = await g.cue("stroke", "negative", 2)
    await g.finish()
    assert len(llm.requests) == 1  # once refused, never asked again this session
    assert m1.fallback == "api_key_refused" and m2.fallback == "api_key_refused"
    assert g.status("agent_backend")[-1].detail["active"] == "rules"


async def test_malformed_json_is_retried_with_the_error_shown_to_the_model(tmp_path, llm):
    llm.script.append(("content", '{"sub_emotions": [{"name": "tired", "p": 0.5}'))
    g = await start(tmp_path, {"base_url": llm.base_url})
    mood = await g.cue("stroke", "negative", 1)
    await g.finish()
    assert len(llm.requests) == 2 and mood.backend == "openai"
    second = llm.requests[1]["body"]["messages"]
    assert second[-2]["role"] == "assistant" and second[-2]["content"].startswith('{"sub_emotions"')
    assert second[-1]["role"] == "user" and "not JSON" in second[-1]["content"]


async def test_malformed_every_time_falls_back_to_rules(tmp_path, llm):
    llm.default = ("body", b"<html>502 bad gateway</html>")
    g = await start(tmp_path, {"base_url": llm.base_url, "retries": 1})
    mood = await g.cue("knock", "neutral", 1)
    await g.finish()
    assert len(llm.requests) == 2 and mood.backend == "rules" and mood.fallback == "malformed"
    assert g.agent.backend.stats["malformed"] == 2
    assert g.status("agent_fallback")[0].detail["reason"] == "malformed"


async def test_probabilities_that_do_not_sum_to_one(tmp_path, llm):
    bad = {**SEED_REPLY, "sub_emotions": [{"name": "tired", "p": 0.8}, {"name": "sad", "p": 0.5}]}  # 1.3
    drift = {**SEED_REPLY, "sub_emotions": [{"name": "tired", "p": 0.455}, {"name": "sad", "p": 0.555}]}  # 1.01
    llm.script.extend([("ok", bad), ("ok", drift)])
    g = await start(tmp_path, {"base_url": llm.base_url})
    mood = await g.cue("stroke", "negative", 1)
    await g.finish()
    assert len(llm.requests) == 2  # 1.3 rejected and asked again; 1.01 accepted
    assert "sum to 1.3" in llm.requests[1]["body"]["messages"][-1]["content"]
    assert mood.backend == "openai" and sum(p for _, p in mood.probs) == pytest.approx(1.0)
    assert dict(mood.probs)["sad"] == pytest.approx(0.555 / 1.01)
    assert g.agent.backend.stats["renormalised"] == 1


async def test_missing_api_key_warns_and_rules_take_over(tmp_path, llm, monkeypatch, caplog):
    monkeypatch.delenv(KEY_ENV)
    with caplog.at_level(logging.WARNING):
        g = await start(tmp_path, {"base_url": llm.base_url})
    mood = await g.cue("stroke", "negative", 1)
    await g.finish()
    assert llm.requests == [] and llm.probes == 0  # never even tried
    assert mood.backend == "rules" and mood.fallback == "no_api_key"
    assert any("no API key" in r.getMessage() and KEY_ENV in r.getMessage() for r in caplog.records)
    (st,) = g.status("agent_backend")
    assert st.detail["active"] == "rules" and st.detail["reason"] == "no_api_key"
    assert "sk-" not in str(st.detail)


async def test_api_key_from_a_file(tmp_path, llm, monkeypatch):
    monkeypatch.delenv(KEY_ENV)
    (tmp_path / "key.txt").write_text("\nsk-from-file\n")
    g = await start(tmp_path, {"base_url": llm.base_url, "api_key_file": "key.txt"})
    mood = await g.cue("pat", "positive", 1)
    await g.finish()
    assert mood.backend == "openai" and llm.requests[0]["headers"]["authorization"] == "Bearer sk-from-file"


async def test_unreachable_endpoint_warns_and_rules_take_over(tmp_path, monkeypatch):
    monkeypatch.setenv(KEY_ENV, "sk-test")
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    g = await start(tmp_path, {"base_url": f"http://127.0.0.1:{port}/v1", "probe_timeout_s": 1})
    moods = [await g.cue("stroke", "negative", k) for k in (1, 2)]
    await g.finish()
    assert [m.backend for m in moods] == ["rules", "rules"] and moods[0].fallback == "unreachable"
    (st,) = g.status("agent_backend")
    assert st.detail["reason"] == "unreachable" and str(port) in st.detail["message"]
    assert not g.rt.snapshot()["agent"]["errors"]  # a warning, not a crash


# ------------------------------------------------------------------ policy


async def test_a_repeated_cue_is_answered_from_the_cache(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url})
    first = await g.cue("stroke", "negative", 1)
    again = await g.cue("stroke", "negative", 2)
    other = await g.cue("pat", "positive", 3)
    await g.finish()
    assert len(llm.requests) == 2  # stroke/negative once, pat/positive once
    assert not first.cached and again.cached and not other.cached
    assert again.probs == first.probs and again.start == 2000 and again.backend == "openai"
    assert g.agent.counters["cached"] == 1


async def test_later_windows_of_an_episode_ask_again_only_when_the_emotion_changes(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url})
    await g.cue("stroke", "negative", 1)
    g.feed.put_nowait(("stroke", "negative", 1, 1))  # a later window, same emotion: nothing
    await g.cue("stroke", "neutral", 1)  # emotion changed within the episode: asked
    await g.finish()
    assert len(llm.requests) == 2 and len(g.moods()) == 2
    assert g.agent.tracker.counters["emotion_changed"] == 1


async def test_debounce_coalesces_a_burst_into_one_request_for_the_latest(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url}, policy={"debounce_s": 0.5})
    for k, (ges, emo) in enumerate([("pat", "positive"), ("tickle", "positive"), ("slap", "negative")]):
        await g.cue(ges, emo, k + 1, wait=False)
    await until(lambda: len(g.moods()) == 1)
    await g.finish()
    assert len(llm.requests) == 1 and len(g.moods()) == 1
    assert g.moods()[0].gesture == "slap"
    assert "slaps the dog" in llm.requests[0]["body"]["messages"][-1]["content"]
    assert g.agent.counters["superseded"] == 2


async def test_rate_limit_and_budget_hand_over_to_rules_counted_on_status(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url}, policy={"max_per_minute": 2, "max_per_session": 3})
    cues = [("pat", "positive"), ("stroke", "negative"), ("slap", "negative"), ("tickle", "positive")]
    moods = [await g.cue(ges, emo, k + 1) for k, (ges, emo) in enumerate(cues)]
    await g.finish()
    assert len(llm.requests) == 2
    assert [m.backend for m in moods] == ["openai", "openai", "rules", "rules"]
    assert [m.fallback for m in moods][2:] == ["rate_limited", "rate_limited"]
    (lim,) = g.status("agent_limit")  # reported once, when it started refusing
    assert lim.detail["reason"] == "rate_limited" and lim.detail["counters"]["rate_limited"] == 1
    m = g.agent.metrics()
    assert m["rate_limited"] == 2 and m["requests"] == 2 and m["budget_left"] == 1


async def test_session_budget(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url}, policy={"max_per_session": 1})
    a = await g.cue("pat", "positive", 1)
    b = await g.cue("slap", "negative", 2)
    await g.finish()
    assert len(llm.requests) == 1 and a.backend == "openai" and b.fallback == "budget_exhausted"


async def test_the_signal_path_never_waits_on_the_llm(tmp_path, llm):
    """While a request hangs on the server, every verdict is still consumed at once."""
    llm.script.append(("slow", 30))  # the first request hangs
    g = await start(tmp_path, {"base_url": llm.base_url, "timeout_s": 30}, runtime={"drain_timeout": 0.2})
    await g.cue("stroke", "negative", 1, wait=False)
    await until(lambda: len(llm.requests) == 1)
    for k in range(2, 42):
        g.feed.put_nowait(("pat" if k % 2 else "slap", "positive" if k % 2 else "negative", k))
    await until(lambda: g.rt.nodes["agent"].stats.calls == 2 * 41)
    # all 82 verdicts were processed while the first request is still in flight...
    assert len(llm.requests) == 1 and g.moods() == []
    # ...and nothing queued up: one request in flight, one (the latest) waiting
    assert g.agent.inflight is not None and g.agent.slot.pending is not None
    assert g.agent.slot.pending.item[0].gesture == "pat" and g.agent.counters["superseded"] == 39  # k = 41: pat
    g.feed.put_nowait(None)
    await g.rt.stop()  # the hung request is cancelled after the drain timeout
    g.task.cancel()


async def test_hot_swap_hands_over_cache_and_budget(tmp_path, llm):
    g = await start(tmp_path, {"base_url": llm.base_url}, policy={"max_per_session": 5})
    await g.cue("stroke", "negative", 1)
    old = g.agent
    # new policy params: a fresh agent instance, restored from the old one's state
    doc = yaml.safe_load((tmp_path / "g.yaml").read_text())
    doc["nodes"]["agent"]["params"]["policy"]["max_per_minute"] = 10
    (tmp_path / "g2.yaml").write_text(yaml.safe_dump(doc))
    assert await g.rt.reload(load_config(tmp_path / "g2.yaml"))
    assert g.agent is not old and g.agent.params.policy.max_per_minute == 10
    again = await g.cue("stroke", "negative", 2)
    await g.finish()
    assert again.cached and len(llm.requests) == 1
    assert g.agent.limiter.remaining == 4 and g.agent.counters["cues"] == 2
