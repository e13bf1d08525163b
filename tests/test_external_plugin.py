"""A stage from outside the package, found through the entry-point group, runs in a graph."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap

import numpy as np

from bioai2d.csvio import write_csv

STAGE = '''
from bioai2d.messages import SampleBlock
from bioai2d.stage import StageParams, Transform


class Invert(Transform):
    """Multiplies every sample by -gain (a third-party stage)."""

    inputs = {"samples": SampleBlock}
    outputs = {"inverted": SampleBlock}

    class Params(StageParams):
        gain: float = 1.0

    def process(self, port, msg):
        yield "inverted", SampleBlock(msg.index, msg.rate, data=-self.params.gain * msg.data)
'''


def _install_fake_distribution(root):
    """A real distribution on sys.path: a package plus a dist-info with entry_points.txt."""
    (root / "ext_invert_pkg").mkdir(parents=True)
    (root / "ext_invert_pkg" / "__init__.py").write_text(STAGE)
    info = root / "ext_invert_pkg-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: ext-invert-pkg\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[bioai2d.plugins]\next_invert = ext_invert_pkg:Invert\n")


def _bioai2d(args, env, cwd):
    return subprocess.run(
        [sys.executable, "-m", "bioai2d.cli", *args], env=env, cwd=cwd, capture_output=True, text=True, timeout=60
    )


def test_third_party_stage_is_discovered_and_runs(tmp_path):
    site = tmp_path / "site"
    _install_fake_distribution(site)
    env = dict(os.environ, PYTHONPATH=str(site) + os.pathsep + os.environ.get("PYTHONPATH", ""))

    listed = _bioai2d(["plugins", "--json"], env, tmp_path)
    assert listed.returncode == 0, listed.stderr
    ext = next(p for p in json.loads(listed.stdout) if p["name"] == "ext_invert")
    assert ext["inputs"] == {"samples": "SampleBlock"} and ext["outputs"] == {"inverted": "SampleBlock"}
    assert "gain" in ext["params"]["properties"]

    rng = np.random.default_rng(1)
    data = rng.normal(size=(200, 4))
    write_csv(tmp_path / "rec.csv", data, rate=1000.0)
    (tmp_path / "scene.yaml").write_text(textwrap.dedent("""\
        nodes:
          source: {plugin: replay, params: {path: rec.csv}}
          ext: {plugin: ext_invert, inputs: {samples: source.samples}, params: {gain: 2.0}}
          ws: {plugin: websocket, inputs: {events: ext.inverted}, params: {port: 0}}
        """))
    run = _bioai2d(["process", "scene.yaml", "--input", "rec.csv", "--out", "ev.jsonl", "--block", "0.05"], env, tmp_path)
    assert run.returncode == 0, run.stderr
    events = [json.loads(line) for line in (tmp_path / "ev.jsonl").read_text().splitlines()]
    assert {e["topic"] for e in events} == {"inverted"}
    out = np.concatenate([np.array(e["data"]) for e in events])
    np.testing.assert_allclose(out, -2.0 * data, rtol=0, atol=1e-12)

    # Without the distribution on the path the same config names an unknown plugin.
    bad = _bioai2d(["validate", "scene.yaml"], dict(os.environ), tmp_path)
    assert bad.returncode == 2 and "scene.yaml:3: unknown plugin 'ext_invert'" in bad.stderr
