"""``bioai2d bench``: the helpers compute what they say, and the sub-benchmarks run end to end.

Nothing here asserts a speed (figures come from running the command); these
check that the tables and PNGs are produced and that what is counted is right.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from bioai2d import bench
from bioai2d.bench.common import bar_png, table
from bioai2d.bench.pareto import match, pareto_marks
from bioai2d.png import read_png


def test_pareto_marks_the_undominated_rows():
    cost = [1.0, 2.0, 3.0, 2.0, 5.0, float("nan")]
    err = [0.5, 0.2, 0.3, 0.2, 0.1, 0.0]
    # row 2 is beaten by row 1 on both; rows 1 and 3 tie (neither dominates the other)
    assert pareto_marks(cost, err) == ["*", "*", "", "*", "*", ""]


def test_match_counts_one_to_one_within_tolerance():
    truth = np.array([100, 200, 300, 400])
    got = np.array([98, 103, 205, 390, 800])  # 103 is a second hit near 100: a false positive
    f1, p, r = match(truth, got, tol=5)
    assert (p, r) == (2 / 5, 2 / 4) and abs(f1 - 2 * p * r / (p + r)) < 1e-12


def test_targets_table_says_met_or_missed():
    out = bench.check_targets({"touchpad x real time (process, touched)": 250.0,
                               "peak RSS (largest live run)": 180.0})
    lines = out.splitlines()
    assert any("touchpad" in ln and "MISSED" in ln and "0.5" in ln for ln in lines)
    assert any("RSS" in ln and "met" in ln for ln in lines)


def test_table_and_bar_png(tmp_path):
    t = table("title", ["a", "b"], [["x", 1.23456], ["yy", float("nan")]])
    assert t.splitlines()[0] == "title" and "1.235" in t and "-" in t.splitlines()[-1]
    img = read_png(bar_png(tmp_path / "b.png", "bars", ["one", "two"], [1.0, 3.0], "x", target=2.0))
    assert img.ndim == 3 and img.shape[2] == 3 and img.shape[0] > 30
    assert (np.all(img == (220, 30, 30), axis=2)).any()  # the target line is drawn


def test_bench_scenes_runs_and_writes_its_figure(tmp_path, capsys):
    png = tmp_path / "scenes.png"
    assert bench.main(["scenes", "--scenes", "touchpad", "--duration", "3", "--repeats", "1",
                       "--no-command", "--png", str(png)]) == 0
    out = capsys.readouterr().out
    for what in ("touched", "idle", "gate off", "prune+gate off", "floor", "per-stage", "us per pulse"):
        assert what in out
    assert read_png(png).shape[2] == 3


def test_bench_latency_delivers_every_touch_to_a_real_client(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    from bioai2d.bench.live import bench_latency

    res = bench_latency("touchpad", (10.0,), seconds=3.0, png=str(tmp_path / "lat.png"))
    r = res[10.0]
    assert r["expected"] > 10
    assert r["events"] == r["expected"]  # each touch the stages emit reached the websocket client
    assert r["p50_ms"] > 0 and r["p99_ms"] >= r["p50_ms"]
    assert os.path.exists(tmp_path / "lat.png")


def test_proc_readers_on_this_process():
    from bioai2d.bench.live import _proc_cpu, _proc_hwm

    assert _proc_cpu(os.getpid()) > 0
    assert 10 < _proc_hwm(os.getpid()) < 10_000


def test_wake_up_floor_worker_runs_and_is_measured():
    from bioai2d.bench.live import _proc_state, measure_floor

    # (alive through the measurement, or it raises; CPU is counted in 10 ms ticks,
    # so half a second of a loop at a few % may read 0)
    rss = {}
    for work in ("none", "bandpass"):
        r = measure_floor(0.01, work, seconds=0.5, warmup=0.3)
        assert r["cpu_pct"] >= 0
        rss[work] = r["rss_mb"]
    assert rss["bandpass"] > 30 and rss["none"] > 10  # (the bandpass worker has numpy and scipy.signal loaded)
    assert _proc_state(os.getpid()) in ("R", "S")


def test_cpu_measurement_refuses_a_process_that_died(tmp_path):
    import subprocess
    import sys

    import pytest

    from bioai2d.bench.live import _measure_pid
    from bioai2d.errors import Bioai2dError

    p = subprocess.Popen([sys.executable, "-c", "pass"])  # exits at once, not reaped until wait()
    try:
        with pytest.raises(Bioai2dError, match="exited"):
            _measure_pid(p.pid, lambda: None, seconds=0.3, warmup=0.3)
    finally:
        p.wait()


def test_cpu_of_the_real_daemon_with_a_real_client(tmp_path):
    """`bench cpu`'s one run: `bioai2d run`'s code path in a subprocess, a websocket client subscribed."""
    from bioai2d.bench.common import recordings, scene_path
    from bioai2d.bench.live import measure_cpu
    from bioai2d.recording import write_recording

    r = recordings(3.0)["idle"]
    rec = tmp_path / "idle.mcap"
    write_recording(rec, r.samples, r.rate)
    got = measure_cpu(scene_path("touchpad"), rec, ["touch"], seconds=0.5, warmup=0.5)
    assert got["cpu_pct"] > 0 and got["rss_mb"] > 50


def test_bench_help_and_the_trains_section_alone(capsys):
    """`bench -h` reaches bench's own parser (argparse's REMAINDER drops a first
    word that looks like an option), and `pareto --sections trains` runs that
    section by itself: both methods at every rate, and the overlap table."""
    from bioai2d.cli import main

    with pytest.raises(SystemExit) as ex:
        main(["bench", "-h"])
    assert ex.value.code == 0
    assert "pareto" in capsys.readouterr().out
    assert main(["bench", "pareto", "--sections", "trains"]) == 0
    out = capsys.readouterr().out
    assert "detector on dense trains" in out and "detector on two fingers out of step" in out
    assert "strokes on a calibrated pad" not in out and "detector: threshold" not in out
    rows = [ln.split() for ln in out.splitlines() if ln.startswith(("dog 1 ms alt ", "gauss 3 ms alt "))]
    assert {(r[-8], r[-7]) for r in rows} >= {(str(rate), m) for rate in (10, 200) for m in ("peaks", "train")}
