"""The dashboard's server side: static files over real HTTP on loopback, and the scope kernel and stage.

The browser end to end is tests/test_dashboard_e2e.py.
"""

from __future__ import annotations

import asyncio
import http.client
import json
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from websockets.asyncio.client import connect
from websockets.exceptions import InvalidStatus

from bioai2d.dsp.scope import ScopeState, scope_flush, scope_layout, scope_step
from bioai2d.errors import InputError
from bioai2d.messages import SampleBlock, Scope as ScopeMsg, encode_event
from bioai2d.stage import StageContext
from bioai2d_plugins.scope import Scope
from bioai2d_plugins.websocket import DASHBOARD_DIR, WebsocketSink

TIMEOUT = 10.0  # bound on any single wait, never a pass/fail threshold


# ------------------------------------------------------------------ HTTP


@pytest.fixture
async def sink(tmp_path):
    made: list[WebsocketSink] = []

    async def make(**params: Any) -> WebsocketSink:
        params.setdefault("port", 0)
        ctx = StageContext(node="ws", config_dir=tmp_path, topics=["touch", "scope"])
        s = WebsocketSink(WebsocketSink.Params(**params), ctx)
        s.prepare()
        await s.start()
        made.append(s)
        return s

    yield make
    for s in made:
        await asyncio.wait_for(s.stop(), 30)


def _get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=TIMEOUT)
    try:
        conn.request("GET", path, headers=headers or {})  # the path goes out exactly as given
        r = conn.getresponse()
        return r.status, {k.lower(): v for k, v in r.getheaders()}, r.read()
    finally:
        conn.close()


async def get(port: int, path: str, headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    return await asyncio.to_thread(_get, port, path, headers)


async def test_dashboard_files_are_served_with_their_content_types(sink):
    s = await sink(dashboard=True)
    port = s.address[1]
    for name, ctype in (("index.html", "text/html"), ("app.js", "text/javascript"), ("style.css", "text/css")):
        status, headers, body = await get(port, "/dashboard/" + name)
        assert status == 200, name
        assert headers["content-type"].startswith(ctype)
        assert body == (DASHBOARD_DIR / name).read_bytes()
        assert int(headers["content-length"]) == len(body)
        assert headers["x-content-type-options"] == "nosniff"
        assert "default-src 'self'" in headers["content-security-policy"]
    status, headers, body = await get(port, "/dashboard/?x=1")
    assert status == 200 and body == (DASHBOARD_DIR / "index.html").read_bytes()
    for path in ("/", "/dashboard"):
        status, headers, _ = await get(port, path)
        assert status == 302 and headers["location"] == "/dashboard/"
    assert s.stats()["http_served"] == 4


async def test_config_json_describes_the_pad_and_never_the_token(sink):
    s = await sink(dashboard=True, token="a-secret-token-of-some-length")
    status, headers, body = await get(s.address[1], "/dashboard/config.json")
    assert status == 200 and headers["content-type"] == "application/json"
    conf = json.loads(body)
    assert conf["auth"] is True and conf["protocol"] == 1
    assert conf["pad"] == {"width": 100.0, "height": 100.0}
    assert conf["electrodes"] == [[100.0, 100.0], [100.0, 0.0], [0.0, 0.0], [0.0, 100.0]]
    assert b"a-secret-token" not in body
    # ... nor does any static file hold it (the page asks for the token instead).
    for name in ("index.html", "app.js"):
        assert b"a-secret-token" not in (await get(s.address[1], "/dashboard/" + name))[2]


@pytest.mark.parametrize("path", [
    "/dashboard/nope.html",
    "/dashboard/../pyproject.toml",
    "/dashboard/../../../../etc/passwd",
    "/dashboard/%2e%2e/%2e%2e/pyproject.toml",
    "/dashboard/..%2f..%2fpyproject.toml",
    "/dashboard//etc/passwd",
    "/etc/passwd",
    "/dashboard/index.html/..",
    "/dashboard/./index.html",
    "/DASHBOARD/index.html",
])
async def test_anything_but_the_listed_files_is_404(sink, path):
    s = await sink(dashboard=True)
    status, _, body = await get(s.address[1], path)
    assert status == 404, path
    assert b"root:" not in body and b"[project]" not in body


async def test_dashboard_is_off_by_default(sink):
    assert WebsocketSink.Params().dashboard is False
    s = await sink()
    status, _, body = await get(s.address[1], "/dashboard/index.html")
    assert status != 200 and b"<html" not in body  # websockets' own "426 Upgrade Required"
    assert s.stats()["http_served"] == 0


async def test_websocket_clients_are_unchanged_with_the_dashboard_on(sink):
    """The same port still speaks the protocol; a foreign page's origin and a missing token are still refused."""
    s = await sink(dashboard=True, token="0123456789abcdef-token", allowed_origins=["http://127.0.0.1:*"])
    port = s.address[1]
    url = f"ws://127.0.0.1:{port}/dashboard/"
    # The page's own origin, authenticating the browser way (first message).
    async with connect(url, origin=f"http://127.0.0.1:{port}") as ws:
        assert json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))["op"] == "auth_required"
        await ws.send(json.dumps({"op": "auth", "token": "0123456789abcdef-token"}))
        hello = json.loads(await asyncio.wait_for(ws.recv(), TIMEOUT))
        assert hello["op"] == "hello" and "scope" in hello["topics"]
    with pytest.raises(InvalidStatus) as exc:
        async with connect(url, origin="http://evil.example"):
            pass
    assert exc.value.response.status_code == 403
    # A static GET from anywhere is fine: the files hold no secret.
    assert (await get(port, "/dashboard/", {"Origin": "http://evil.example"}))[0] == 200


async def test_a_missing_dashboard_folder_is_one_clear_error(tmp_path, monkeypatch):
    import bioai2d_plugins.websocket as wsmod
    from bioai2d.errors import UserError

    monkeypatch.setattr(wsmod, "DASHBOARD_DIR", tmp_path / "nowhere")
    s = WebsocketSink(WebsocketSink.Params(port=0, dashboard=True), StageContext(node="ws", config_dir=tmp_path))
    with pytest.raises(UserError, match="ws: dashboard: cannot read"):
        s.prepare()


# ------------------------------------------------------------ scope kernel


def envelope(index: int, data: np.ndarray, bounds: list[int], bin_len: int = 7, frame_bins: int = 5):
    """Run the kernel over ``data`` cut at ``bounds``; return the frames (flushed)."""
    stt = ScopeState(bin_len, frame_bins)
    out = []
    edges = [0, *bounds, len(data)]
    for a, b in zip(edges[:-1], edges[1:]):
        out += scope_step(stt, index + a, data[a:b])
    return out + scope_flush(stt)


def as_tuples(frames):
    return [(f.first, f.lo.tobytes(), f.hi.tobytes()) for f in frames]


@st.composite
def streams(draw):
    n = draw(st.integers(1, 400))
    index = draw(st.integers(0, 50))
    seed = draw(st.integers(0, 2**31))
    rng = np.random.default_rng(seed)
    data = rng.normal(0, 1e-3, (n, 4))
    # Some non-finite samples, as a broken front end would send.
    bad = draw(st.lists(st.integers(0, n - 1), max_size=8))
    for k in bad:
        data[k, k % 4] = [np.nan, np.inf, -np.inf][k % 3]
    cuts = sorted(set(draw(st.lists(st.integers(1, max(n - 1, 1)), max_size=12))) - {n})
    return index, data, cuts


@settings(max_examples=150, deadline=None)
@given(streams())
def test_scope_frames_do_not_depend_on_the_block_split(s):
    index, data, cuts = s
    whole = envelope(index, data, [])
    split = envelope(index, data, cuts)
    one_by_one = envelope(index, data, list(range(1, len(data))))
    assert as_tuples(whole) == as_tuples(split) == as_tuples(one_by_one)
    for f in whole:
        assert np.isfinite(f.lo).all() and np.isfinite(f.hi).all()
        assert (f.lo <= f.hi).all()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 30), st.integers(1, 300), st.integers(0, 2**31))
def test_scope_bins_are_the_min_and_max_of_their_samples(index, n, seed):
    data = np.random.default_rng(seed).normal(0, 1, (n, 4))
    L, B = 7, 5
    frames = envelope(index, data, [])
    got = {}
    for f in frames:
        assert f.bins <= B and f.first // B == (f.first + f.bins - 1) // B  # never crosses a frame
        for k in range(f.bins):
            got[f.first + k] = (f.lo[k], f.hi[k])
    idx = index + np.arange(n)
    assert sorted(got) == sorted(set(idx // L))  # every bin once, in order
    for b, (lo, hi) in got.items():
        rows = data[idx // L == b]
        np.testing.assert_array_equal(lo, rows.min(axis=0))
        np.testing.assert_array_equal(hi, rows.max(axis=0))


def test_a_gap_ends_the_bin_and_the_frame():
    stt = ScopeState(10, 4)
    a = scope_step(stt, 0, np.ones((25, 1)))  # bins 0, 1 complete, bin 2 open
    assert a == []
    b = scope_step(stt, 100, 2 * np.ones((5, 1)))  # gap: bins 0-2 end as a frame; bin 10 opens
    assert [(f.first, f.bins) for f in b] == [(0, 3)]
    c = scope_flush(stt)
    assert [(f.first, f.bins, f.hi[0, 0]) for f in c] == [(10, 1, 2.0)]
    with pytest.raises(InputError, match="back in time"):
        scope_step(stt, 50, np.ones((1, 1)))


def test_all_nan_bins_read_zero_and_the_layout_hits_the_rate():
    stt = ScopeState(4, 2)
    frames = scope_step(stt, 0, np.full((8, 2), np.nan))
    assert len(frames) == 1 and (frames[0].lo == 0).all() and (frames[0].hi == 0).all()
    assert scope_layout(10000.0, 150.0, 0.1) == (67, 15)  # 149 points/s, a frame every 0.1005 s
    assert scope_layout(1000.0, 5000.0, 0.1) == (1, 100)


def test_scope_stage_emits_compact_frames_at_the_display_rate():
    stage = Scope(Scope.Params(), StageContext(node="scope"))
    rate = 10000.0
    rng = np.random.default_rng(1)
    frames = []
    for k in range(100):  # 1 s in 10 ms blocks
        blk = SampleBlock(k * 100, rate, data=rng.normal(0, 1e-5, (100, 4)))
        frames += list(stage.process("samples", blk))
    frames += list(stage.flush())
    msgs = [m for _, m in frames]
    assert all(isinstance(m, ScopeMsg) for m in msgs)
    assert 9 <= len(msgs) <= 11  # ~10 events a second
    assert sum(m.lo.shape[0] for m in msgs) == -(-10000 // 67)  # every bin of the second, once
    ev = json.loads(encode_event(msgs[0]))
    assert ev["topic"] == "scope" and ev["n"] == 15 and len(ev["lo"]) == 4 and len(ev["lo"][0]) == 15
    assert ev["dt"] == pytest.approx(0.0067) and ev["unit"] == 1e-7
    assert all(isinstance(v, int) for row in ev["hi"] for v in row)
    assert max(len(encode_event(m)) for m in msgs) < 1200  # a few hundred bytes a frame
    # Hot-swap: a successor picks up the open bin.
    nxt = Scope(Scope.Params(), StageContext(node="scope"))
    nxt.restore(stage.state())
    assert nxt.state()[1].next_index == stage.state()[1].next_index
