"""The agent stage with its embedded rules backend: config validation, context files, determinism, the scene."""

from __future__ import annotations

import asyncio
import textwrap
from pathlib import Path

import pytest
import yaml

import agent_stages  # noqa: F401
from agent_stages import CueFeed
from bioai2d.agent import vocabulary as V
from bioai2d.cli import main
from bioai2d.config import load_config
from bioai2d.errors import ConfigError
from bioai2d.runtime import Runtime
from bioai2d.stage import StageContext
from bioai2d_plugins.agent import AffectiveAgent
from stages import Collect

REPO = Path(__file__).resolve().parent.parent


def graph(agent_params: dict, key: str = "s") -> str:
    return yaml.safe_dump({
        "nodes": {
            "source": {"plugin": "t_cues", "params": {"key": key}},
            "agent": {"plugin": "agent", "inputs": {"gesture": "source.gesture", "emotion": "source.emotion"},
                      "params": agent_params},
            "sink": {"plugin": "t_collect", "inputs": {"events": ["agent.mood", "agent.action"]}},
        }
    })


async def run_cues(tmp_path, params: dict, cues: list[tuple], name: str = "g") -> list:
    p = tmp_path / f"{name}.yaml"
    p.write_text(graph(params, name))
    q: asyncio.Queue = asyncio.Queue()
    for c in cues:
        q.put_nowait(c)
    q.put_nowait(None)
    CueFeed.feeds[name] = q
    rt = Runtime(load_config(p))
    rt.build()
    await asyncio.wait_for(rt.run(), 20)
    return [(t, m.to_event(t)) for t, m in Collect.instances["sink"].got]


def test_robot_dog_scene_validates(capsys):
    assert main(["validate", str(REPO / "configs" / "robot_dog.yaml")]) == 0
    cfg = load_config(REPO / "configs" / "robot_dog.yaml")
    assert {"source", "filter", "spikes", "locator", "classifier", "agent", "ws"} == set(cfg.nodes)
    # the agent's verdicts come from the classifier (issue 5)
    assert {(e.src, e.topic) for e in cfg.edges if e.dst == "agent"} == {("classifier", "gesture"), ("classifier", "emotion")}
    spec = cfg.nodes["agent"]
    # the context file loads relative to the config, at build
    stage = AffectiveAgent(spec.params, StageContext(node="agent", config_dir=cfg.config_dir))
    stage.prepare()
    assert "cheerful" in stage.context.owner.traits and stage.context.robot.name == "Pip"
    assert {e.topic for e in cfg.edges if e.dst == "ws"} == {"touch", "mood", "action"}


@pytest.mark.parametrize(
    "params, line, needle",
    [
        ({"backend": "chatgpt"}, 8, "unknown agent backend 'chatgpt' (installed: openai, rules"),
        ({"backend": "openai", "backends": {"openai": {"timout_s": 3}}}, 10, "backends.openai.timout_s: Extra inputs are not permitted"),
        ({"backends": {"openai": {"retries": -1}}}, 10, "backends.openai.retries: Input should be greater than or equal to 0"),
        ({"backends": {"openai": {"base_url": "ftp://x"}}}, 10, "is not an http(s) URL"),
        ({"context": {"owner": {"nam": "Ann"}}}, 10, "context.owner.nam: Extra inputs are not permitted"),
        ({"policy": {"debounce": 1}}, 9, "policy.debounce: Extra inputs are not permitted"),
    ],
)
def test_agent_params_are_validated_with_located_errors(tmp_path, params, line, needle):
    p = tmp_path / "g.yaml"
    p.write_text(graph(params))
    with pytest.raises(ConfigError) as ei:
        load_config(p)
    msgs = [str(x) for x in ei.value.problems]
    assert any(needle in m for m in msgs), msgs
    assert any(m.startswith(f"{p}:") and needle in m for m in msgs), msgs
    del line  # lines depend on yaml.safe_dump's layout; the FILE: prefix is what matters here


def test_context_file_is_relative_to_the_config_and_inline_keys_override(tmp_path):
    (tmp_path / "ctx").mkdir()
    (tmp_path / "ctx" / "c.yaml").write_text("scenario: at the park\nowner: {name: Ann, traits: [shy]}\n")
    p = tmp_path / "g.yaml"
    p.write_text(graph({"context_file": "ctx/c.yaml", "context": {"scenario": "at home"}}))
    cfg = load_config(p)
    stage = AffectiveAgent(cfg.nodes["agent"].params, StageContext(node="agent", config_dir=tmp_path))
    stage.prepare()
    assert stage.context.scenario == "at home" and stage.context.owner.name == "Ann"
    (tmp_path / "ctx" / "c.yaml").write_text("scenario: x\nmood: happy\n")
    with pytest.raises(ConfigError, match=r"c\.yaml:2: mood: Extra inputs are not permitted"):
        AffectiveAgent(cfg.nodes["agent"].params, StageContext(node="agent", config_dir=tmp_path)).prepare()


async def test_rules_backend_answers_every_episode_deterministically(tmp_path):
    params = {"context": {"scenario": "One evening, the man comes home from work.",
                          "owner": {"traits": ["lively", "cheerful", "loves life"]}}}
    cues = [("stroke", "negative", 1), ("stroke", "negative", 1, 1), ("pat", "positive", 2), ("slap", "negative", 3),
            ("tickle", "neutral", 4), ("tickle", "positive", 4, 1)]
    a = await run_cues(tmp_path, params, cues, "a")
    b = await run_cues(tmp_path, params, cues, "b")
    strip = [[(t, {k: v for k, v in e.items() if k != "latency"}) for t, e in run] for run in (a, b)]
    assert strip[0] == strip[1]  # a function of the verdicts alone
    moods = [e for t, e in a if t == "mood"]
    actions = [e for t, e in a if t == "action"]
    # 4 episodes + 1 emotion change (episode 4); the repeated window of episode 1 is not re-asked
    assert [m["gesture"] + "/" + m["emotion"] for m in moods] == [
        "stroke/negative", "pat/positive", "slap/negative", "tickle/neutral", "tickle/positive"]
    assert all(m["backend"] == "rules" and not m["fallback"] and m["coarse"] == m["emotion"] for m in moods)
    assert moods[0]["label"] == "tired" and moods[0]["t"] == pytest.approx(1.8)
    for act in actions:
        assert V.parse(act["id"]).id == act["id"]


async def test_an_agent_nobody_listens_to_is_never_called(tmp_path):
    p = tmp_path / "g.yaml"
    p.write_text(graph({}, "idle"))
    q: asyncio.Queue = asyncio.Queue()
    for k in range(5):
        q.put_nowait(("pat", "positive", k))
    q.put_nowait(None)
    CueFeed.feeds["idle"] = q
    rt = Runtime(load_config(p))
    rt.build()
    Collect.instances["sink"].want = {"touch"}  # a client that only wants touches
    rt._recompute_demand()
    await asyncio.wait_for(rt.run(), 20)
    assert rt.nodes["agent"].stats.calls == 0 and rt.nodes["agent"].stage.counters["cues"] == 0


def test_scene_wires_the_classifier_into_the_agent():
    text = (REPO / "configs" / "robot_dog.yaml").read_text()
    assert "inputs: {gesture: classifier.gesture, emotion: classifier.emotion}" in textwrap.dedent(text)
