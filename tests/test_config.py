"""Config validation: every mistake is one FILE:LINE: message, exit 2, no traceback."""

from __future__ import annotations

import textwrap

import pytest

from bioai2d.cli import main
from bioai2d.config import load_config
from bioai2d.errors import ConfigError

GOOD = """\
nodes:
  source:
    plugin: t_ramp
    params: {blocks: 3}
  a:
    plugin: t_affine
    inputs: {samples: source.samples}
    params:
      gain: 2.0
  sink:
    plugin: t_collect
    inputs:
      events: [a.out]
"""


def write(tmp_path, text):
    p = tmp_path / "scene.yaml"
    p.write_text(textwrap.dedent(text))
    return p


def validate(path, *extra):
    return main(["validate", str(path), *extra])


def test_good_config_validates(tmp_path, capsys):
    p = write(tmp_path, GOOD)
    assert validate(p) == 0
    cfg = load_config(p)
    assert cfg.order == ["source", "a", "sink"]
    assert cfg.nodes["a"].params.gain == 2.0


@pytest.mark.parametrize(
    "edit, line, needle",
    [
        (("      gain: 2.0", "      gain: 2.0\n      gian: 1.0"), 10, "gian: Extra inputs are not permitted"),
        (("      gain: 2.0", "      gain: lots"), 9, "gain: Input should be a valid number"),
        (("plugin: t_affine", "plugin: nosuch"), 6, "unknown plugin 'nosuch'"),
        (("events: [a.out]", "events: [a.out, ghost.out]"), 13, "dangling edge, no node 'ghost'"),
        (("events: [a.out]", "events: [a.nope]"), 13, "has no output port 'nope'"),
        (("{samples: source.samples}", "{samples: source.samples, extra: source.samples}"), 7, "no input port 'extra'"),
        (("  sink:", "  bad: {plugin: t_spikecount, inputs: {spike: source.samples}}\n  sink:"), 10, "port type mismatch"),
        (("    plugin: t_ramp\n", "    plugin: t_ramp\n    colour: red\n"), 4, "colour: Extra inputs"),
    ],
)
def test_each_mistake_is_located(tmp_path, capsys, edit, line, needle):
    old, new = edit
    assert old in GOOD
    p = write(tmp_path, GOOD.replace(old, new, 1))
    assert validate(p) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert any(e.startswith(f"{p}:{line}: ") and needle in e for e in err), err
    assert not any("Traceback" in e for e in err)


def test_cycle_is_reported(tmp_path, capsys):
    p = write(tmp_path, """\
        nodes:
          source: {plugin: t_ramp}
          a:
            plugin: t_affine
            inputs: {samples: b.out}
          b:
            plugin: t_affine
            inputs: {samples: a.out}
          sink: {plugin: t_collect, inputs: {events: [b.out, source.samples]}}
        """)
    assert validate(p) == 2
    err = capsys.readouterr().err
    assert f"{p}:3: cycle in the graph: a -> b -> a" in err


def test_all_problems_are_listed_not_only_the_first(tmp_path, capsys):
    p = write(tmp_path, GOOD.replace("gain: 2.0", "gain: x").replace("plugin: t_collect", "plugin: nope"))
    assert validate(p) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and {":9:" in err[0] or ":9:" in err[1], ":11:" in err[0] or ":11:" in err[1]} == {True}


def test_yaml_syntax_error_and_missing_file(tmp_path, capsys):
    p = write(tmp_path, "nodes:\n  a: {plugin: x\n  b: 1\n")
    assert validate(p) == 2
    assert f"{p}:3: invalid YAML" in capsys.readouterr().err
    assert validate(tmp_path / "nope.yaml") == 2
    assert "no such config file" in capsys.readouterr().err


def test_duplicate_key(tmp_path, capsys):
    p = write(tmp_path, GOOD.replace("      gain: 2.0", "      gain: 2.0\n      gain: 3.0"))
    assert validate(p) == 2
    assert f"{p}:10: duplicate key 'gain'" in capsys.readouterr().err


def test_set_overrides_go_through_the_same_validation(tmp_path, capsys):
    p = write(tmp_path, GOOD)
    cfg = load_config(p, ["a.gain=7", "source.blocks=5"])
    assert cfg.nodes["a"].params.gain == 7.0 and cfg.nodes["source"].params.blocks == 5
    assert validate(p, "--set", "a.gain=abc") == 2
    assert "'a.gain=abc': gain: Input should be a valid number" in capsys.readouterr().err
    assert validate(p, "--set", "a.gian=1") == 2
    assert "'a.gian=1': gian: Extra inputs" in capsys.readouterr().err
    assert validate(p, "--set", "zz.gain=1") == 2
    assert "no node 'zz'" in capsys.readouterr().err
    with pytest.raises(ConfigError):
        load_config(p, ["nodot=1"])


def test_unconnected_input_and_no_source(tmp_path, capsys):
    p = write(tmp_path, "nodes:\n  a: {plugin: t_affine}\n")
    assert validate(p) == 2
    err = capsys.readouterr().err
    assert f"{p}:2: a: input port 'samples' is not connected" in err
    assert "the graph has no source" in err
