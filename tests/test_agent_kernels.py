"""The agent's pure kernels: topology, vocabulary, reply validation, Bayes fusion, call policy, prompt."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bioai2d.agent import fusion, prompt, topology as T, vocabulary as V
from bioai2d.agent.context import Profile, SceneContext, load_context_file
from bioai2d.agent.cue import Cue, GESTURES
from bioai2d.agent.policy import Debouncer, EpisodeTracker, RateLimiter, ReplyCache, backoff_delays
from bioai2d.agent.reply import ReplyError, parse_reply_text, validate_reply
from bioai2d.agent.wire import chat_request, completion_content
from bioai2d.errors import ConfigError

from agent_stages import verdicts
from fake_llm import SEED_REPLY

REPO = Path(__file__).resolve().parent.parent

# Supp. Note 8's scene.
SEED_CONTEXT = SceneContext(
    scenario="One evening, the man comes home from work.",
    owner=Profile(traits=("lively", "cheerful", "loves life")),
)
SEED_CUE = Cue("stroke", "negative")

# ------------------------------------------------------------------ topology


def test_topology_covers_the_seed_names_and_three_coarse_emotions():
    named_in_note_8 = {"happy", "relieved", "excited", "content", "calm", "tired", "stressed", "sad",
                       "frustrated", "anxious", "guilty", "angry", "depressed", "disappointed", "irritated", "drained"}
    assert named_in_note_8 <= set(T.NAMES)
    for c in T.COARSE:
        assert len(T.children(c)) >= 8
    # valence agrees with the coarse class: positive above neutral above negative, on average
    means = [np.mean([T.BY_NAME[n].valence for n in T.children(c)]) for c in T.COARSE]
    assert means[0] > means[1] > means[2]
    assert T.normalise_name(" Feeling-Blue ") == "feeling_blue"


# ---------------------------------------------------------------- vocabulary


def test_vocabulary_has_more_than_820_distinct_valid_ids():
    vocab = V.vocabulary()
    ids = [a.id for a in vocab]
    assert len(ids) == len(set(ids)) == V.SIZE > 820
    for a in vocab:
        assert V.parse(a.id) == a  # every id round-trips and is feasible
    # generated, not listed: the size is the product of the components minus the infeasible
    full = len(V.MOTIONS) * len(V.INTENSITIES) * len(V.SOUNDS) * len(V.APPROACHES)
    infeasible = sum(1 for m in V.MOTIONS for i in V.INTENSITIES for s in V.SOUNDS for a in V.APPROACHES
                     if V.feasible(m, i, s, a))
    assert V.SIZE == full - infeasible


def test_vocabulary_refuses_unknown_and_infeasible_actions():
    with pytest.raises(V.ActionError, match="unknown motion"):
        V.parse("moonwalk.gentle.silent.stay")
    with pytest.raises(V.ActionError, match="contact"):
        V.make("nuzzle", "gentle", "silent", "retreat")
    with pytest.raises(V.ActionError, match="still pose"):
        V.make("sit", "vigorous", "silent", "stay")
    with pytest.raises(V.ActionError):
        V.parse("sit.gentle")


def test_docs_state_the_vocabulary_size_and_every_component():
    doc = (REPO / "docs" / "agent.md").read_text()
    assert f"{V.SIZE} actions" in doc
    for comps in V.COMPONENTS.values():
        for name in comps:
            assert f"`{name}`" in doc, name
    for name in T.NAMES:
        assert f"`{name}`" in doc, name


# --------------------------------------------------------------------- reply


def test_seed_reply_validates_and_renormalises_small_drift():
    r = validate_reply(SEED_REPLY)
    assert r.top() == ("tired", 0.45) and r.drift == 0
    drifted = json.loads(json.dumps(SEED_REPLY))
    drifted["sub_emotions"][0]["p"] = 0.46  # sums to 1.01
    r = validate_reply(drifted)
    assert sum(r.probs().values()) == pytest.approx(1.0, abs=1e-12)
    assert r.drift == pytest.approx(0.01)


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda d: d["sub_emotions"][0].update(p=0.9), "sum to 1.45"),
        (lambda d: [s.update(p=s["p"] * 100) for s in d["sub_emotions"]], "not in \\[0, 1\\]"),
        (lambda d: d["sub_emotions"][0].update(name="hangry"), "unknown sub-emotion"),
        (lambda d: d["sub_emotions"].append({"name": "Tired", "p": 0.0}), "listed twice"),
        (lambda d: d["action"].update(motion="fly"), "unknown motion"),
        (lambda d: d["action"].update(approach="retreat"), "contact"),
        (lambda d: d.pop("action"), "action: Field required"),
        (lambda d: d.update(sub_emotions=[]), "at least 1"),
    ],
)
def test_invalid_replies_are_rejected_with_the_reason(mutate, message):
    d = json.loads(json.dumps(SEED_REPLY))
    mutate(d)
    with pytest.raises(ReplyError, match=message):
        validate_reply(d)


def test_reply_text_parsing():
    assert parse_reply_text("```json\n" + json.dumps(SEED_REPLY) + "\n```").top()[0] == "tired"
    for bad, msg in [("", "empty"), ("{nope", "not JSON"), ("[1, 2]", "list")]:
        with pytest.raises(ReplyError, match=msg):
            parse_reply_text(bad)
    long = dict(SEED_REPLY, utterance="woof " * 100, extra_field="ignored")
    r = parse_reply_text(json.dumps(long))
    assert len(r.utterance) <= 160 and r.utterance.endswith("…")


@given(st.lists(st.floats(0.01, 1.0), min_size=1, max_size=6), st.floats(-0.05, 0.05))
@settings(max_examples=60, deadline=None)
def test_probabilities_always_sum_to_one_after_validation(raw, drift):
    names = T.NAMES[: len(raw)]
    ps = np.array(raw) / sum(raw) * (1 + drift)
    data = {"sub_emotions": [{"name": n, "p": float(min(p, 1.0))} for n, p in zip(names, ps)],
            "action": SEED_REPLY["action"]}
    total = sum(min(p, 1.0) for p in ps)
    if abs(total - 1) <= 0.02:
        assert sum(validate_reply(data).probs().values()) == pytest.approx(1.0)
    else:
        with pytest.raises(ReplyError, match="sum to"):
            validate_reply(data)


# -------------------------------------------------------------------- fusion


def _stats(p: np.ndarray) -> tuple[float, float, dict[str, float]]:
    return fusion.entropy_bits(p), float(p.max()), T.coarse_mass(p)


def test_rules_reproduce_the_seed_finding_quantitatively():
    """Supp. Note 8: context alone spreads the probability, the cue alone fixes the
    valence, both together concentrate it on one nuanced mood."""
    h_ctx, top_ctx, m_ctx = _stats(fusion.posterior(SEED_CONTEXT, None))
    h_cue, top_cue, m_cue = _stats(fusion.posterior(None, SEED_CUE))
    h_both, top_both, m_both = _stats(fusion.posterior(SEED_CONTEXT, SEED_CUE))
    h_max = np.log2(len(T.NAMES))

    # context alone: no valence is settled (none holds 2/3), with the seed's
    # bias towards positive for a cheerful owner; close to maximal entropy
    assert max(m_ctx.values()) < 0.67 and m_ctx["positive"] > m_ctx["negative"]
    assert m_ctx["negative"] > 0.1 and m_ctx["neutral"] > 0.1
    assert h_ctx > 0.85 * h_max
    # the cue alone fixes the valence...
    assert m_cue["negative"] > 0.9
    # ...but not the nuanced mood: spread over the negative sub-emotions
    assert top_cue < 0.2 and h_cue > 3.0
    # both: still negative, and concentrated on one nuanced mood
    assert m_both["negative"] > 0.9
    assert top_both > 1.8 * top_cue and top_both > 1.5 * top_ctx
    assert h_both < h_cue - 0.25 and h_both < h_ctx - 0.5
    assert T.NAMES[int(np.argmax(fusion.posterior(SEED_CONTEXT, SEED_CUE)))] in ("tired", "frustrated", "drained")


def test_no_context_and_no_cue_is_uniform_and_soft_probs_are_used():
    p = fusion.posterior(None, None)
    assert np.allclose(p, 1 / len(T.NAMES))
    sure = fusion.posterior(None, Cue("pat", "positive", emotion_probs=(("positive", 1.0),)))
    unsure = fusion.posterior(None, Cue("pat", "positive", emotion_probs=(("positive", 0.5), ("negative", 0.5))))
    assert T.coarse_mass(sure)["positive"] > T.coarse_mass(unsure)["positive"] + 0.3


def test_gesture_informs_arousal():
    slap = fusion.posterior(None, Cue("slap", "negative"))
    stroke = fusion.posterior(None, Cue("stroke", "negative"))
    assert slap @ T.AROUSAL > stroke @ T.AROUSAL + 0.5
    assert T.NAMES[int(np.argmax(slap))] in ("angry", "stressed")


def test_same_tickle_different_context_gives_different_action():
    """Supp. Fig. 32: the same gesture in two contexts, two different responses."""
    party = SceneContext(scenario="A birthday party at the weekend.", robot=Profile(traits=("playful", "energetic", "puppy")))
    hospital = SceneContext(scenario="Back from the hospital, waiting for the doctor's call.",
                            robot=Profile(traits=("calm", "old", "gentle")))
    a = fusion.rules_reply(party, Cue("tickle", "positive"))
    b = fusion.rules_reply(hospital, Cue("tickle", "neutral"))
    assert a.action.spec().id != b.action.spec().id
    assert a.action.intensity == "vigorous" and b.action.intensity == "gentle"


def test_rules_reply_is_valid_and_deterministic():
    for g in GESTURES:
        for e in ("positive", "neutral", "negative"):
            r1 = fusion.rules_reply(SEED_CONTEXT, Cue(g, e))
            r2 = fusion.rules_reply(SEED_CONTEXT, Cue(g, e))
            assert r1 == r2
            assert V.parse(r1.action.spec().id)
            assert sum(r1.probs().values()) == pytest.approx(1.0)


# -------------------------------------------------------------------- policy


def test_episode_tracker_pairs_once_per_episode_and_on_emotion_change():
    tr = EpisodeTracker()
    g, e = verdicts("stroke", "negative", 1)
    assert tr.offer("gesture", g) is None
    cue = tr.offer("emotion", e)
    assert cue is not None and cue.key == ("stroke", "negative") and cue.reason == "episode" and cue.start == 1000
    g2, e2 = verdicts("stroke", "negative", 1, window=1)  # a later window, same emotion: nothing new
    assert tr.offer("gesture", g2) is None and tr.offer("emotion", e2) is None
    g3, e3 = verdicts("stroke", "neutral", 1, window=2)  # the emotion changed within the episode
    assert tr.offer("gesture", g3) is None
    cue = tr.offer("emotion", e3)
    assert cue is not None and cue.reason == "emotion_changed" and cue.emotion == "neutral"
    # each later verdict that leaves the emotion as answered is a repeat (3 of them)
    assert tr.counters == {"verdicts": 6, "episodes": 1, "emotion_changed": 1, "repeats": 3, "unpaired": 0}


def test_episode_tracker_drops_episodes_missing_a_half():
    tr = EpisodeTracker(max_open=2)
    for k in range(5):
        tr.offer("gesture", verdicts("pat", "positive", k)[0])  # emotions never come
    assert tr.counters["unpaired"] == 3 and len(tr.open) == 2


def test_cache_rate_limiter_debouncer_backoff():
    c: ReplyCache[str] = ReplyCache(size=2, ttl_s=10)
    c.put("a", "A", 0)
    c.put("b", "B", 0)
    assert c.get("a", 1) == "A"
    c.put("c", "C", 1)  # evicts the least recently used: b
    assert c.get("b", 1) is None and c.get("a", 11.5) is None and c.get("c", 5) == "C"

    rl = RateLimiter(per_minute=2, per_session=3)
    assert [rl.admit(t) for t in (0, 1, 2)] == [None, None, "rate_limited"]
    assert rl.admit(60.5) is None  # the first call left the window
    assert rl.admit(200) == "budget_exhausted" and rl.remaining == 0
    assert rl.denied == {"rate_limited": 1, "budget_exhausted": 1}

    d: Debouncer[int] = Debouncer(0.5)
    d.push(1, 0.0)
    d.push(2, 0.3)  # supersedes 1 and restarts the quiet period
    assert d.take(0.6) is None and d.due_in(0.6) == pytest.approx(0.2)
    assert d.take(0.8) == 2 and d.superseded == 1 and d.due_in(1) is None

    assert backoff_delays(4, 0.5, 3.0) == [0.5, 1.0, 2.0, 3.0]


# -------------------------------------------------------------------- prompt


def test_prompt_follows_supp_note_8():
    msgs = prompt.build_messages(SEED_CONTEXT, SEED_CUE)
    user = msgs[-1]["content"]
    i, j, k = (user.index(s) for s in ("[CONTEXTUAL INFORMATION]", "[AFFECTIVE TACTILE INPUT]", "[USER QUERY]"))
    assert i < j < k
    assert "lively, cheerful and loves life" in user and "comes home from work" in user
    assert re.search(r"strokes the dog and the owner's mood is negative", user)
    assert "play as the dog to further analyze the owner's mood" in user
    for name in T.NAMES:
        assert name in user
    empty = prompt.build_messages(None, None)[-1]["content"]
    assert "[CONTEXTUAL INFORMATION] None." in empty and "[AFFECTIVE TACTILE INPUT] None." in empty
    size = prompt.prompt_size(msgs)
    assert size["tokens_est"] < 1500  # component lists, not 1600 action ids


def test_request_body_and_completion_parsing():
    body = chat_request("m", prompt.build_messages(SEED_CONTEXT, SEED_CUE))
    schema = body["response_format"]["json_schema"]["schema"]
    assert body["response_format"]["type"] == "json_schema"
    assert schema["properties"]["action"]["properties"]["motion"]["enum"] == list(V.MOTIONS)
    assert "response_format" not in chat_request("m", [], output="none")
    content, usage = completion_content(json.dumps({"choices": [{"message": {"content": "{}"}}], "usage": {"prompt_tokens": 3}}))
    assert content == "{}" and usage["prompt_tokens"] == 3
    for bad, msg in [(b"<html>", "not JSON"), (b'{"choices": []}', "no choices"),
                     (b'{"error": {"message": "overloaded"}}', "overloaded"),
                     (b'{"choices": [{"message": {"refusal": "no"}}]}', "refused")]:
        with pytest.raises(ReplyError, match=msg):
            completion_content(bad)


# ------------------------------------------------------------------- context


def test_context_file_errors_are_located(tmp_path):
    f = tmp_path / "ctx.yaml"
    f.write_text("scenario: at home\nowner:\n  name: Ann\n  trait: [shy]\nrelationshp: friends\n")
    with pytest.raises(ConfigError) as ei:
        load_context_file(f)
    text = str(ei.value)
    assert f"{f}:4: owner.trait: Extra inputs are not permitted" in text
    assert f"{f}:5: relationshp: Extra inputs are not permitted" in text
    with pytest.raises(ConfigError, match="no such context file"):
        load_context_file(tmp_path / "missing.yaml")
    ok = load_context_file(REPO / "configs" / "contexts" / "home_from_work.yaml")
    assert "cheerful" in ok.owner.traits and ok.digest() == ok.model_copy().digest()
    assert ok.digest() != ok.merged(SceneContext(scenario="x"), {"scenario"}).digest()
