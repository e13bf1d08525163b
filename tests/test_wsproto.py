"""The I/O-free websocket protocol core: no event loop, no sockets."""

from __future__ import annotations

import json

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bioai2d import PROTOCOL_VERSION, wsproto

WIRED = ["touch", "spike"]


def new_sub() -> wsproto.Subscription:
    return wsproto.Subscription(WIRED)


def send(sub: wsproto.Subscription, obj) -> wsproto.Outcome:
    return wsproto.handle_message(sub, obj if isinstance(obj, (str, bytes)) else json.dumps(obj))


def only(outcome: wsproto.Outcome) -> dict:
    assert len(outcome.replies) == 1
    reply = outcome.replies[0]
    # Every reply survives the one encoding and comes back identical.
    assert json.loads(wsproto.encode(reply)) == reply
    return reply


def test_hello_lists_wired_topics_and_status():
    h = wsproto.hello(WIRED)
    assert h == {"op": "hello", "protocol": PROTOCOL_VERSION, "topics": sorted(WIRED + ["status"])}


def test_status_is_always_available():
    assert wsproto.Subscription([]).available == {"status"}
    assert wsproto.hello([])["topics"] == ["status"]


def test_subscribe_then_unsubscribe():
    sub = new_sub()
    out = send(sub, {"op": "subscribe", "topics": ["touch"]})
    assert out.changed
    assert only(out) == {"op": "subscribed", "topics": ["touch"]}
    assert sub.wants("touch") and not sub.wants("spike")

    out = send(sub, {"op": "subscribe", "topics": ["status", "touch"]})
    assert out.changed
    assert only(out)["topics"] == ["status", "touch"]

    out = send(sub, {"op": "subscribe", "topics": ["touch"]})
    assert not out.changed  # already had it
    assert only(out)["topics"] == ["status", "touch"]

    out = send(sub, {"op": "unsubscribe", "topics": ["touch"]})
    assert out.changed
    assert only(out) == {"op": "subscribed", "topics": ["status"]}
    assert not sub.wants("touch")

    out = send(sub, {"op": "unsubscribe", "topics": ["spike"]})  # not subscribed: no-op
    assert not out.changed
    assert only(out)["topics"] == ["status"]


def test_star_means_every_available_topic():
    sub = new_sub()
    out = send(sub, {"op": "subscribe", "topics": "*"})
    assert out.changed
    assert only(out)["topics"] == ["spike", "status", "touch"]
    out = send(sub, {"op": "unsubscribe", "topics": "*"})
    assert out.changed
    assert only(out)["topics"] == []


def test_empty_topic_list_is_a_query():
    sub = new_sub()
    send(sub, {"op": "subscribe", "topics": ["spike"]})
    out = send(sub, {"op": "subscribe", "topics": []})
    assert not out.changed
    assert only(out) == {"op": "subscribed", "topics": ["spike"]}


def test_id_is_echoed():
    sub = new_sub()
    assert only(send(sub, {"op": "subscribe", "topics": ["touch"], "id": 7}))["id"] == 7
    assert only(send(sub, {"op": "nope", "id": "abc"}))["id"] == "abc"


def assert_error(outcome: wsproto.Outcome, *words: str) -> dict:
    reply = only(outcome)
    assert reply["op"] == "error"
    assert not outcome.changed
    for w in words:
        assert w in reply["error"], reply["error"]
    return reply


@pytest.mark.parametrize(
    "text, words",
    [
        ("not json", ["invalid JSON"]),
        ("", ["invalid JSON"]),
        ('{"op": "subscribe", "topics": ["touch"]', ["invalid JSON"]),
        ("NaN", ["invalid JSON"]),
        ('{"op":"subscribe","topics":["touch"],"x":1e999}', ["invalid JSON"]),
        ("[" * 100_000, ["invalid JSON"]),
        ("[1, 2]", ["JSON object", "array"]),
        ('"subscribe"', ["JSON object", "string"]),
        ("42", ["JSON object", "number"]),
        ("null", ["JSON object", "null"]),
        ('{"topics": ["touch"]}', ['missing "op"']),
        ('{"op": "subscrbe", "topics": ["touch"]}', ["unknown op", '"subscrbe"', "subscribe", "unsubscribe"]),
        ('{"op": 3, "topics": ["touch"]}', ['"op" must be a string']),
        ('{"op": "subscribe"}', ['needs "topics"']),
        ('{"op": "subscribe", "topics": "touch"}', ['"topics" must be a list']),
        ('{"op": "subscribe", "topics": {"touch": 1}}', ['"topics" must be a list']),
        ('{"op": "subscribe", "topics": ["touch", 3]}', ["only topic names"]),
    ],
)
def test_bad_requests_get_an_error_and_change_nothing(text, words):
    sub = new_sub()
    send(sub, {"op": "subscribe", "topics": ["spike"]})
    assert_error(wsproto.handle_message(sub, text), *words)
    assert sub.topics == {"spike"}


def test_binary_frames_are_refused():
    assert_error(wsproto.handle_message(new_sub(), b'{"op":"subscribe","topics":["touch"]}'), "binary")


def test_unknown_topic_rejects_the_whole_request_and_names_it():
    sub = new_sub()
    req = {"op": "subscribe", "topics": ["touch", "gesture"]}
    reply = assert_error(send(sub, req), '"gesture"', "touch")  # names the bad one, lists the good
    assert reply["unknown"] == ["gesture"]
    assert reply["available"] == ["spike", "status", "touch"]
    assert reply["request"] == req
    assert sub.topics == set()  # touch was not subscribed either

    reply = assert_error(send(sub, {"op": "unsubscribe", "topics": ["mood", "agent"]}), '"agent"', '"mood"')
    assert reply["unknown"] == ["agent", "mood"]


def test_long_requests_are_not_echoed_in_full():
    sub = new_sub()
    big = "x" * 100_000
    reply = assert_error(send(sub, {"op": "subscribe", "topics": [big]}), "unknown topic")
    assert len(wsproto.encode(reply)) < 5_000
    reply = assert_error(wsproto.handle_message(sub, big), "invalid JSON")
    assert len(wsproto.encode(reply)) < 5_000


def test_unknown_fields_are_ignored():
    out = send(new_sub(), {"op": "subscribe", "topics": ["touch"], "future": {"a": 1}})
    assert only(out)["topics"] == ["touch"]


# ------------------------------------------------------------------ property

json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats(allow_nan=False, allow_infinity=False) | st.text(),
    lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
    max_leaves=12,
)
requests = st.fixed_dictionaries(
    {},
    optional={
        "op": st.sampled_from(["subscribe", "unsubscribe", "hello", ""]) | json_values,
        "topics": st.just("*")
        | st.lists(st.sampled_from(["touch", "spike", "status", "mood", "*", ""]) | json_values, max_size=5)
        | json_values,
        "id": json_values,
    },
)
texts = (
    st.text()
    | json_values.map(json.dumps)
    | requests.map(json.dumps)
    # Mangle valid requests: truncate them, splice in junk.
    | st.tuples(requests.map(json.dumps), st.integers(0, 200), st.text(max_size=5)).map(
        lambda t: t[0][: t[1]] + t[2] + t[0][t[1] :]
    )
)


def check_well_formed(sub: wsproto.Subscription, before: frozenset[str], outcome: wsproto.Outcome) -> None:
    assert isinstance(outcome.replies, tuple) and len(outcome.replies) == 1
    assert isinstance(outcome.changed, bool)
    reply = outcome.replies[0]
    text = wsproto.encode(reply)  # never raises: no NaN, nothing un-JSON-able
    assert text.isascii()
    back = json.loads(text)
    assert isinstance(back, dict)
    assert back["op"] in ("subscribed", "error")
    if back["op"] == "error":
        assert isinstance(back["error"], str) and back["error"]
        assert not outcome.changed
        assert frozenset(sub.topics) == before
    else:
        assert back["topics"] == sorted(sub.topics)
        assert outcome.changed == (frozenset(sub.topics) != before)
    assert sub.topics <= sub.available


@settings(max_examples=400, deadline=None)
@given(st.lists(texts, min_size=1, max_size=5))
def test_arbitrary_text_never_raises_and_always_gets_a_well_formed_reply(messages):
    sub = new_sub()
    for text in messages:
        before = frozenset(sub.topics)
        check_well_formed(sub, before, wsproto.handle_message(sub, text))


@settings(max_examples=100, deadline=None)
@given(st.binary())
def test_arbitrary_bytes_get_an_error(data):
    sub = new_sub()
    check_well_formed(sub, frozenset(), wsproto.handle_message(sub, data))
