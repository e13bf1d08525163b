"""The dashboard end to end: a real `bioai2d run` of the demo scene, Debian's chromium driven by Playwright.

The scene is configs/demo.yaml with a short deterministic scenario (a stroke in a
band of the pad, looping): the page must show the touches where the simulator's
hairs fired and the classifier's "stroke", and closing panels must change the
daemon's demand. A screenshot is kept in artifacts/ (printed with -s / in the log).

The browser is Debian's chromium (never Playwright's own download): installed
here with apt-get when it is missing and we are root (CI on a fresh machine),
skipped with the reason otherwise.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from websockets.asyncio.client import connect

from bioai2d.sensor.profile import default_profile
from bioai2d.sensor.scenario import load_scenario
from bioai2d.sensor.simulator import Simulation

REPO = Path(__file__).resolve().parent.parent
BIN = [sys.executable, "-m", "bioai2d.cli"]
CHROMIUM = Path("/usr/bin/chromium")
ARTIFACTS = REPO / "artifacts"
CHROMIUM_ARGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
]
TIMEOUT = 45.0  # bound on any single wait (a loaded CI machine), never a pass/fail threshold

SCENARIO = """\
version: 1
name: dashboard_e2e
seed: 11
region: [30, 35, 70, 65]
participants: {count: 1}
session:
  - rest: 0.5
  - {gesture: stroke, emotion: positive, duration: 5}
  - rest: 1.0
"""


def _apt(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
    return subprocess.run(["apt-get", *args], capture_output=True, text=True, env=env, timeout=900)


@pytest.fixture(scope="session")
def chromium() -> Path:
    """Debian's chromium, installed with apt-get if missing (CI runs as root on a fresh machine)."""
    pytest.importorskip("playwright", reason="playwright is not installed (pip install -e '.[test]')")
    if CHROMIUM.exists():
        return CHROMIUM
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        pytest.skip(f"{CHROMIUM} is missing and we are not root: apt-get install chromium to run this test")
    if shutil.which("apt-get") is None:
        pytest.skip(f"{CHROMIUM} is missing and there is no apt-get to install it")
    r = _apt("install", "-y", "--no-install-recommends", "chromium")
    if r.returncode != 0:  # a fresh machine's package lists may be empty or stale
        _apt("update")
        r = _apt("install", "-y", "--no-install-recommends", "chromium")
    if r.returncode != 0 or not CHROMIUM.exists():
        pytest.skip(f"cannot install chromium with apt-get (no package registry?): {r.stderr.strip()[-300:]}")
    return CHROMIUM


class Daemon:
    """`bioai2d run configs/demo.yaml` on a free port, with the test's scenario."""

    def __init__(self, tmp: Path, scenario: Path, *sets: str, env: dict[str, str] | None = None):
        self.port_file = tmp / "ws.port"
        self.log = open(tmp / "daemon.log", "w+")
        self.proc = subprocess.Popen(
            [*BIN, "run", str(REPO / "configs" / "demo.yaml"),
             "--set", f"source.scenario={scenario}", "--set", "ws.port=0",
             "--set", f"ws.port_file={self.port_file}", *sets],
            stdout=self.log, stderr=subprocess.STDOUT, text=True, env=env,
        )

    async def port(self) -> int:
        t0 = time.monotonic()
        while time.monotonic() - t0 < TIMEOUT:
            if self.port_file.exists() and self.port_file.read_text().strip():
                return int(self.port_file.read_text())
            if self.proc.poll() is not None:
                self.log.seek(0)
                raise AssertionError(f"daemon exited: {self.log.read()[-2000:]}")
            await asyncio.sleep(0.05)
        raise AssertionError("daemon did not start listening")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


async def until(page, js: str, what: str, timeout: float = TIMEOUT):
    """Poll a JS expression in the page until it is truthy; return its value."""
    t0 = time.monotonic()
    while time.monotonic() - t0 < timeout:
        v = await page.evaluate(js)
        if v:
            return v
        await asyncio.sleep(0.2)
    state = await page.evaluate("() => ({subscribed: dash.subscribed, byTopic: dash.rx.byTopic, tNow: dash.tNow})")
    raise AssertionError(f"timed out waiting for {what}; page state {state}")


class StatusWatcher:
    """A second, plain websocket client on the `status` topic: the daemon's demand, as it reports it."""

    def __init__(self, port: int):
        self.port = port
        self.demands: list[dict] = []
        self.task: asyncio.Task | None = None
        self.ready = asyncio.Event()

    async def run(self) -> None:
        async with connect(f"ws://127.0.0.1:{self.port}/") as ws:
            await ws.recv()  # hello
            await ws.send(json.dumps({"op": "subscribe", "topics": ["status"]}))
            async for frame in ws:
                m = json.loads(frame)
                if m.get("op") == "subscribed":
                    self.ready.set()
                elif m.get("kind") == "demand":
                    self.demands.append(m)

    def mark(self) -> int:
        return len(self.demands)

    async def idle_becomes(self, pred, what: str, since: int = 0) -> dict:
        """The first demand event from ``since`` on whose idle set passes ``pred``."""
        t0 = time.monotonic()
        while time.monotonic() - t0 < TIMEOUT:
            for m in self.demands[since:]:
                if pred(set(m["idle"])):
                    return m
            await asyncio.sleep(0.05)
        raise AssertionError(f"the daemon never reported {what}; demand events: {self.demands}")


async def test_dashboard_shows_the_simulated_stroke(chromium, tmp_path):
    from playwright.async_api import async_playwright

    scenario = tmp_path / "stroke.yaml"
    scenario.write_text(SCENARIO)
    sim = Simulation(default_profile(), load_scenario(scenario), loop=True)
    pass_s = sim.pass_length / sim.rate

    d = Daemon(tmp_path, scenario)
    watcher = None
    try:
        async with async_playwright() as pw:
            browser_task = asyncio.ensure_future(pw.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=str(chromium), args=CHROMIUM_ARGS, headless=True,
                viewport={"width": 1500, "height": 1050}))
            port = await d.port()
            watcher = StatusWatcher(port)
            watcher.task = asyncio.ensure_future(watcher.run())
            await asyncio.wait_for(watcher.ready.wait(), TIMEOUT)
            ctx = await browser_task
            page = ctx.pages[0] if ctx.pages else await ctx.new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            url = f"http://127.0.0.1:{port}/dashboard/"
            t0 = time.monotonic()
            await page.goto(url)
            await until(page, "() => dash.connected && dash.subscribed.includes('touch')", "the page to subscribe")
            print(f"\ndashboard: page loaded and subscribed in {time.monotonic() - t0:.2f} s")
            sub = set(await page.evaluate("() => dash.subscribed"))
            assert {"touch", "track", "scope", "spike", "gesture", "emotion", "mood", "action", "status"} <= sub
            assert "neuron" not in sub and "swipe" not in sub  # only what the panels show
            # The page's subscriptions woke the stages behind its panels.
            await watcher.idle_becomes(lambda idle: not idle & {"classifier", "agent", "scope", "locator"},
                                       "the page's panels' stages active")

            # A stroke's worth of touches, and the classifier's verdict on it.
            await until(page, "() => dash.touches.length >= 15 && dash.gesture && dash.tracks.size > 0",
                        "touches, a track and a gesture verdict")
            await until(page, "() => dash.scope.length > 100 && dash.stats", "the scope and a stats event")
            touches = await page.evaluate("() => dash.touches.map(t => [t.t, t.x, t.y, t.sigma])")
            errs = []
            for t, x, y, sigma in touches:
                k = int(t // pass_s)
                truth = sim.session(k).pulses
                rel = t - k * pass_s
                j = int(np.argmin(np.abs(truth.t - rel)))
                if abs(truth.t[j] - rel) < 0.003:  # the bandpass delays a peak by ~1 ms
                    errs.append(float(np.hypot(x - truth.x[j], y - truth.y[j])))
            assert len(errs) >= 0.9 * len(touches), (len(errs), len(touches))
            errs_a = np.array(errs)
            print(f"dashboard: {len(touches)} touches, position error median {np.median(errs_a):.2f} mm, "
                  f"max {errs_a.max():.2f} mm")
            assert np.median(errs_a) < 2.0 and np.percentile(errs_a, 90) < 5.0, errs
            # ... drawn on the pad where they are: the page's own pad transform puts them inside the pad.
            assert all(30 - 8 < x < 70 + 8 and 35 - 8 < y < 65 + 8 for _, x, y, _ in touches)

            gesture = await until(page, "() => document.getElementById('gesture-label').textContent === 'stroke'"
                                        " && dash.gesture.label", "the gesture panel to show stroke")
            assert gesture == "stroke"
            top_bar = await page.evaluate("() => document.querySelector('#gesture-bars .bar.top').dataset.label")
            assert top_bar == "stroke"
            await until(page, "() => dash.mood && document.getElementById('utterance').textContent.length > 3",
                        "the agent's mood and utterance")
            await until(page, "() => document.querySelectorAll('#health tbody tr').length >= 8", "the health table")
            rates = await page.evaluate("() => dash.rates")
            ARTIFACTS.mkdir(exist_ok=True)
            shot = ARTIFACTS / "dashboard_e2e.png"
            await page.screenshot(path=str(shot), full_page=True)
            print(f"dashboard: screenshot {shot}; page receives {rates['msgs']:.0f} msg/s, "
                  f"{rates['bytes'] / 1024:.1f} kB/s")

            # Closing panels unsubscribes their topics, and the daemon prunes the stages behind them.
            mark = watcher.mark()
            await page.click("#panel-agent .close")
            await until(page, "() => !dash.subscribed.includes('mood') && !dash.subscribed.includes('action')",
                        "mood and action unsubscribed")
            m = await watcher.idle_becomes(lambda idle: "agent" in idle, "the agent idle", mark)
            assert "classifier" not in m["idle"]  # the gesture panel still wants it
            mark = watcher.mark()
            await page.click("#panel-classifier .close")
            await watcher.idle_becomes(lambda idle: {"agent", "classifier"} <= idle, "the classifier idle", mark)
            mark = watcher.mark()
            await page.click("#panel-scope .close")
            m = await watcher.idle_becomes(lambda idle: {"agent", "classifier", "scope"} <= idle, "the scope idle",
                                           mark)
            assert "locator" not in m["idle"] and "filter" not in m["idle"]  # the pad panel is still open
            # (the daemon's demand event, on another connection, can arrive before the page's own
            # `subscribed` reply: wait for the reply, then the set must be exactly the pad's)
            await until(page, "() => !dash.subscribed.includes('scope')", "scope unsubscribed")
            sub = set(await page.evaluate("() => dash.subscribed"))
            assert sub == {"touch", "track", "status"}
            # Reopening a panel subscribes again.
            mark = watcher.mark()
            await page.click("#reopen button:has-text('classifier')")
            await watcher.idle_becomes(lambda idle: "classifier" not in idle and "agent" in idle,
                                       "the classifier active again", mark)
            assert not [e for e in errors if "favicon" not in e], errors
            await ctx.close()
    finally:
        if watcher is not None and watcher.task is not None:
            watcher.task.cancel()
        d.stop()


async def test_dashboard_authenticates_with_the_token_in_its_url(chromium, tmp_path):
    """With a token the page is still served, and connects only with the right token (first-message auth)."""
    from playwright.async_api import async_playwright

    scenario = tmp_path / "stroke.yaml"
    scenario.write_text(SCENARIO)
    token = "dashboard-e2e-token-0123456789"
    d = Daemon(tmp_path, scenario, "--set", "ws.token_env=BIOAI2D_TEST_WS_TOKEN",
               env={**os.environ, "BIOAI2D_TEST_WS_TOKEN": token})
    try:
        async with async_playwright() as pw:
            browser_task = asyncio.ensure_future(pw.chromium.launch_persistent_context(
                str(tmp_path / "profile"), executable_path=str(chromium), args=CHROMIUM_ARGS, headless=True))
            port = await d.port()
            ctx = await browser_task
            page = ctx.pages[0] if ctx.pages else await ctx.new_page()
            base = f"http://127.0.0.1:{port}/dashboard/"
            # A wrong token: the daemon closes with 1008 and the page asks for the token.
            await page.goto(base + "#token=not-the-token")
            await until(page, "() => !document.getElementById('auth').classList.contains('hidden')"
                              " && !dash.connected", "the token form after a refused token")
            assert "token=" not in page.url  # taken out of the address bar at once
            # The right one, typed into the form.
            await page.fill("#auth-token", token)
            await page.click("#auth button")
            await until(page, "() => dash.connected && dash.auth && dash.subscribed.includes('touch')",
                        "the page to authenticate and subscribe")
            # ... and in the URL of a fresh tab.
            page2 = await ctx.new_page()
            await page2.goto(base + "#token=" + token)
            await until(page2, "() => dash.connected && dash.subscribed.includes('touch')", "the second tab")
            await ctx.close()
    finally:
        d.stop()
