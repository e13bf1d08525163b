"""Sensor profiles: the packaged default, located validation errors, and the config's `sensor:` key
reaching every stage as ctx.profile (also across a hot reload)."""

from __future__ import annotations

import asyncio
import textwrap
from pathlib import Path

import pytest

from bioai2d import registry
from bioai2d.config import load_config
from bioai2d.errors import ConfigError
from bioai2d.messages import SampleBlock
from bioai2d.runtime import Runtime
from bioai2d.runtime.process import for_processing
from bioai2d.sensor.profile import DEFAULT_PROFILE_PATH, SensorProfile, default_profile, load_profile
from bioai2d.stage import StageContext, StageParams, Transform


def write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def line_of(path: Path, needle: str) -> int:
    return next(i for i, line in enumerate(path.read_text().splitlines(), 1) if needle in line)


def test_packaged_default_is_the_model_defaults():
    d = default_profile()
    assert d.model_dump(exclude={"description"}) == SensorProfile().model_dump(exclude={"description"})
    assert DEFAULT_PROFILE_PATH.is_file()
    # the seed's numbers
    assert (d.pad.width, d.pad.height) == (100.0, 100.0)
    assert d.electrode_positions().tolist() == [[100, 100], [100, 0], [0, 0], [0, 100]]
    assert d.film.sheet_resistance >= 100 * d.adc.r_ex and d.adc.r_ex == 1e6
    assert d.adc.rate >= 2 * d.band[1]
    assert StageContext(node="x").profile is d


def test_omitted_electrodes_sit_at_the_corners_of_that_pad(tmp_path):
    p = load_profile(write(tmp_path, "p.yaml", """\
        pad: {width: 80, height: 50}
        electrodes:
          E1: [75, 45]
        """))
    assert p.electrode_positions().tolist() == [[75, 45], [80, 0], [0, 0], [0, 50]]


@pytest.mark.parametrize("body, needle, field, words", [
    ("film:\n  sheet_resistance: -1.0e8\n", "sheet_resistance", "film.sheet_resistance", "greater than 0"),
    ("adc:\n  r_ex: 0\n", "r_ex", "adc.r_ex", "greater than 0"),
    ("electrodes:\n  E2: [120.0, 0.0]\n", "E2", "electrodes.E2", "off the 100 x 100 mm pad"),
    ("adc:\n  rate: 1000\n", "rate", "adc.rate", "below twice the band's upper edge"),
    ("band: [50, 6000]\n", "band", "band", "adc.rate 10000 Hz is below twice the band's upper edge"),
    ("band: [700, 600]\n", "band", "band", "low < high"),
    ("mains: 55\n", "mains", "mains", "50"),
    ("hairs:\n  pich: 2.0\n", "pich", "hairs.pich", "Extra inputs"),
    ("adc:\n  range: [1.0, -1.0]\n", "range", "adc.range", "low < high"),
    ("film:\n  nonuniformity: {model: edge, edge_width: 80}\n", "nonuniformity", "film.nonuniformity.edge_width",
     "more than half"),
])
def test_impossible_values_are_refused_naming_the_field_and_line(tmp_path, body, needle, field, words):
    path = write(tmp_path, "bad.yaml", "version: 1\nname: bad\n" + body)
    with pytest.raises(ConfigError) as info:
        load_profile(path)
    msgs = [str(p) for p in info.value.problems]
    # the first problem is the one asked for (a low rate also leaves the pulses unresolved)
    assert msgs[0].startswith(f"{path}:{line_of(path, needle)}: {field}:") and words in msgs[0], msgs


def test_every_problem_is_reported_at_once(tmp_path):
    path = write(tmp_path, "bad.yaml", """\
        film:
          sheet_resistance: -5
        hairs:
          pitch: 0
        """)
    with pytest.raises(ConfigError) as info:
        load_profile(path)
    lines = sorted(p.line for p in info.value.problems)
    assert lines == [2, 4]


def test_thickness_map_file_is_read_and_its_errors_located(tmp_path):
    grid = write(tmp_path, "map.csv", "# rim thicker\n2,2,2\n2,1,2\n2,2,2\n")
    p = load_profile(write(tmp_path, "p.yaml", "film:\n  nonuniformity: {model: grid, path: map.csv}\n"))
    nu = p.film.nonuniformity
    assert nu.path is None and nu.values == ((2, 2, 2), (2, 1, 2), (2, 2, 2))  # now self-contained
    bad = write(tmp_path, "bad.csv", "1,1\n1,x\n")
    with pytest.raises(ConfigError) as info:
        load_profile(write(tmp_path, "q.yaml", "film:\n  nonuniformity: {model: grid, path: bad.csv}\n"))
    assert str(info.value).startswith(f"{bad}:2:")
    q = write(tmp_path, "r.yaml", "film:\n  nonuniformity:\n    model: grid\n    path: nowhere.csv\n")
    with pytest.raises(ConfigError) as info:
        load_profile(q)
    assert str(info.value).startswith(f"{q}:4: film.nonuniformity.path: no such file")
    assert grid.exists()


# ------------------------------------------------------------ through a config


class ProfileProbe(Transform):
    """Passes samples through; remembers the profile its ctx gave it."""

    inputs = {"samples": SampleBlock}
    outputs = {"out": SampleBlock}
    seen: list = []

    class Params(StageParams):
        pass

    def __init__(self, params, ctx):
        super().__init__(params, ctx)
        ProfileProbe.seen.append(ctx.profile)

    def process(self, port, msg):
        yield "out", msg


registry.register("t_profile_probe", ProfileProbe)

SCENE = """\
{sensor}
nodes:
  source: {{plugin: t_ramp, params: {{blocks: 3, n: 4, pause: {pause}}}}}
  probe: {{plugin: t_profile_probe, inputs: {{samples: source.samples}}}}
  sink: {{plugin: t_collect, inputs: {{events: probe.out}}}}
runtime: {{watch: false}}
"""


def test_config_sensor_inline_errors_point_into_the_config(tmp_path):
    cfg = write(tmp_path, "c.yaml", SCENE.format(
        sensor="sensor:\n  pad: {width: 100, height: 100}\n  electrodes:\n    E3: [-5, 0]", pause=0))
    with pytest.raises(ConfigError) as info:
        load_config(cfg)
    assert [str(p) for p in info.value.problems] == [
        f"{cfg}:4: electrodes.E3: (-5, 0) mm is off the 100 x 100 mm pad"]


def test_config_sensor_path_is_relative_to_the_config_and_missing_one_is_located(tmp_path):
    (tmp_path / "pads").mkdir()
    write(tmp_path, "pads/small.yaml", "name: small\npad: {width: 60, height: 60}\n")
    cfg = write(tmp_path, "c.yaml", SCENE.format(sensor="sensor: pads/small.yaml", pause=0))
    g = load_config(cfg)
    assert g.profile.name == "small" and g.profile.electrode_positions()[0].tolist() == [60, 60]
    # process keeps the scene's profile
    assert for_processing(load_config(write(tmp_path, "t.yaml", """\
        sensor: pads/small.yaml
        nodes:
          source: {plugin: replay, params: {path: x.csv}}
          spikes: {plugin: spike_detector, inputs: {samples: source.samples}}
          out: {plugin: jsonl, inputs: {events: spikes.spike}, params: {path: o.jsonl}}
        """)), tmp_path / "r.csv", tmp_path / "o.jsonl").profile.name == "small"
    bad = write(tmp_path, "d.yaml", SCENE.format(sensor="sensor: pads/none.yaml", pause=0))
    with pytest.raises(ConfigError) as info:
        load_config(bad)
    assert str(info.value).startswith(f"{bad}:1: sensor: no such profile file")


async def test_stages_see_the_profile_and_a_new_one_on_reload(tmp_path):
    ProfileProbe.seen.clear()
    cfg = write(tmp_path, "c.yaml", SCENE.format(sensor="sensor: {name: a}", pause=0.05))
    rt = Runtime(load_config(cfg))
    await rt.start()
    try:
        assert [p.name for p in ProfileProbe.seen] == ["a"]
        sink = rt.nodes["sink"].stage
        assert sink.ctx.profile.name == "a"
        write(tmp_path, "c.yaml", SCENE.format(sensor="sensor: {name: b, pad: {width: 90}}", pause=0.05))
        assert await rt.reload(load_config(cfg))
        # the transform was rebuilt with the new pad; the sink kept running and sees it too
        assert [p.name for p in ProfileProbe.seen] == ["a", "b"]
        assert rt.nodes["sink"].stage is sink and sink.ctx.profile.pad.width == 90
        await asyncio.wait_for(rt.wait(), 10)
    finally:
        await rt.stop()
    # no sensor key: the packaged default
    ProfileProbe.seen.clear()
    rt = Runtime(load_config(write(tmp_path, "e.yaml", SCENE.format(sensor="", pause=0))))
    rt.build()
    assert ProfileProbe.seen == [default_profile()]


def test_a_packaged_profile_by_name_and_the_dense_pad(tmp_path):
    dense = load_profile("dense")
    assert dense.name == "dense" and dense.hairs.recovery == 0.003
    assert dense.band == default_profile().band  # the rest is the default pad
    # a scenario next to no such file names the packaged one
    from bioai2d.sensor.scenario import load_scenario

    sc = load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "dense.yaml")
    assert sc.profile == "dense"
    with pytest.raises(ConfigError, match="nosuchpad"):
        load_profile(tmp_path / "nosuchpad")
