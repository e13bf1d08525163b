"""The replay source: blocks, loops, start offset, hot-swap state, pacing."""

from __future__ import annotations

import asyncio
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

import bioai2d_plugins.replay as replay_mod
from bioai2d.csvio import write_csv
from bioai2d.errors import InputError, UserError
from bioai2d.messages import SampleBlock
from bioai2d.stage import StageContext
from bioai2d_plugins.replay import READERS, ReplaySource, read_recording

RATE = 1000.0


def recording(folder: Path, n: int = 1000, name: str = "rec.csv", rate: float = RATE) -> np.ndarray:
    """A recording whose every value is distinct, so any loss/duplication/reorder shows."""
    data = np.arange(n * 4, dtype=np.float64).reshape(n, 4) * 1e-3
    write_csv(folder / name, data, rate)
    return data


def make(folder: Path, **params) -> ReplaySource:
    params.setdefault("path", "rec.csv")
    ctx = StageContext(node="source", config_dir=folder)
    return ReplaySource(ReplaySource.Params(**params), ctx)


class Collect:
    """An ``emit`` that keeps the blocks; optionally stops the run after ``limit`` blocks."""

    class Enough(Exception):
        pass

    def __init__(self, limit: int | None = None):
        self.blocks: list[SampleBlock] = []
        self.limit = limit

    async def __call__(self, port: str, msg: SampleBlock) -> None:
        assert port == "samples"
        if self.limit is not None and len(self.blocks) >= self.limit:
            raise Collect.Enough
        self.blocks.append(msg)

    def data(self) -> np.ndarray:
        return np.concatenate([b.data for b in self.blocks])


def check_stream(blocks: list[SampleBlock], first_index: int, size: int, last_may_be_short: bool = True) -> None:
    assert blocks, "no blocks"
    index = first_index
    for k, b in enumerate(blocks):
        assert isinstance(b, SampleBlock)
        assert b.index == index, f"block {k} starts at {b.index}, expected {index}"
        assert b.rate == RATE
        assert b.data.dtype == np.float64 and b.data.ndim == 2 and b.data.shape[1] == 4
        assert b.data.flags.c_contiguous
        if k < len(blocks) - 1 or not last_may_be_short:
            assert b.n == size
        else:
            assert 1 <= b.n <= size
        index = b.end


async def run_all(src: ReplaySource, limit: int | None = None) -> Collect:
    out = Collect(limit)
    try:
        await src.run(out)
    except Collect.Enough:
        pass
    return out


# ------------------------------------------------------------------ blocks


@pytest.mark.parametrize("size", [1, 7, 100, 333, 999, 1000, 1001, 5000])
async def test_concatenation_equals_file_for_any_block_size(tmp_path: Path, size: int) -> None:
    data = recording(tmp_path)
    src = make(tmp_path, speed=0, block_samples=size)
    src.prepare()
    out = await run_all(src)
    check_stream(out.blocks, 0, size)
    assert np.array_equal(out.data(), data)
    assert src.state() == {"index": 1000, "offset": 1000}


@settings(max_examples=40, deadline=None)
@given(size=st.integers(1, 300), start=st.integers(0, 299), n=st.integers(1, 300))
def test_any_block_size_and_start(tmp_path_factory: pytest.TempPathFactory, size: int, start: int, n: int) -> None:
    folder = tmp_path_factory.mktemp("rec")
    data = recording(folder, n=max(n, 2))
    start = min(start, data.shape[0] - 1)
    src = make(folder, speed=0, block_samples=size, start=start / RATE)
    src.prepare()
    out = asyncio.run(run_all(src))
    check_stream(out.blocks, start, size)
    assert np.array_equal(out.data(), data[start:])


async def test_block_in_seconds(tmp_path: Path) -> None:
    recording(tmp_path, n=100)
    src = make(tmp_path, speed=0, block=0.025)
    src.prepare()
    assert src.block_samples == 25
    out = await run_all(src)
    assert [b.n for b in out.blocks] == [25, 25, 25, 25]
    assert make(tmp_path, block=0.025, block_samples=3).block_samples == 3  # overrides


async def test_blocks_are_read_only(tmp_path: Path) -> None:
    data = recording(tmp_path, n=50)
    src = make(tmp_path, speed=0, block_samples=20, loop=True)
    src.prepare()
    out = await run_all(src, limit=5)
    for b in out.blocks:
        with pytest.raises(ValueError):
            b.data[0, 0] = 99.0
    assert np.array_equal(out.blocks[0].data, data[:20])


# -------------------------------------------------------------------- loop


async def test_loop_continues_the_index(tmp_path: Path) -> None:
    data = recording(tmp_path, n=100)
    src = make(tmp_path, speed=0, block_samples=30, loop=True)
    src.prepare()
    out = await run_all(src, limit=20)  # 600 samples: six passes over the file
    check_stream(out.blocks, 0, 30, last_may_be_short=False)
    assert out.blocks[-1].end == 600
    assert np.array_equal(out.data(), np.tile(data, (6, 1)))


async def test_loop_with_block_longer_than_the_file(tmp_path: Path) -> None:
    data = recording(tmp_path, n=10)
    src = make(tmp_path, speed=0, block_samples=25, loop=True, start=0.004)
    src.prepare()
    out = await run_all(src, limit=4)
    check_stream(out.blocks, 4, 25, last_may_be_short=False)
    assert np.array_equal(out.data(), np.tile(data[4:], (17, 1))[:100])


# -------------------------------------------------------------------- start


async def test_start_offset(tmp_path: Path) -> None:
    data = recording(tmp_path)
    src = make(tmp_path, speed=0, block_samples=100, start=0.25)
    src.prepare()
    out = await run_all(src)
    # The index is the file row, so events keep the recording's time.
    assert out.blocks[0].index == 250 and out.blocks[0].t == 0.25
    check_stream(out.blocks, 250, 100)
    assert np.array_equal(out.data(), data[250:])


async def test_loop_returns_to_start_offset(tmp_path: Path) -> None:
    data = recording(tmp_path, n=100)
    src = make(tmp_path, speed=0, block_samples=40, loop=True, start=0.06)
    src.prepare()
    out = await run_all(src, limit=4)
    check_stream(out.blocks, 60, 40, last_may_be_short=False)
    assert np.array_equal(out.data(), np.tile(data[60:], (4, 1)))


def test_start_past_the_end_is_refused(tmp_path: Path) -> None:
    recording(tmp_path, n=100)
    with pytest.raises(UserError, match=r"start=0\.1 s is at or past the end"):
        make(tmp_path, start=0.1).prepare()


# ---------------------------------------------------------------- hot-swap


async def swap_mid_stream(tmp_path: Path, old_params: dict, new_params: dict, after: int,
                          restore_first: bool, limit: int | None = None
                          ) -> tuple[list[SampleBlock], list[SampleBlock]]:
    """Run ``old`` until ``after`` blocks were accepted, hold the next one at a gate
    (like the runtime during a hot-swap), take its state, cancel it, and let a
    successor finish."""
    old = make(tmp_path, **old_params)
    old.prepare()
    accepted: list[SampleBlock] = []
    at_gate = asyncio.Event()

    async def gated_emit(port: str, msg: SampleBlock) -> None:
        if len(accepted) >= after:
            at_gate.set()
            await asyncio.Event().wait()  # the gate never opens for the old stage
        accepted.append(msg)

    task = asyncio.create_task(old.run(gated_emit))
    await asyncio.wait_for(at_gate.wait(), 5)
    state = old.state()
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task

    new = make(tmp_path, **new_params)
    if restore_first:
        new.restore(state)
        new.prepare()
    else:
        new.prepare()
        new.restore(state)
    out = await run_all(new, limit=limit)
    return accepted, out.blocks


@pytest.mark.parametrize("restore_first", [True, False])
async def test_state_restore_has_no_loss_or_duplication(tmp_path: Path, restore_first: bool) -> None:
    data = recording(tmp_path)
    before, after = await swap_mid_stream(
        tmp_path, dict(speed=0, block_samples=64), dict(speed=0, block_samples=100), after=5,
        restore_first=restore_first)
    assert before[-1].end == 320 and after[0].index == 320
    both = before + after
    index = 0
    for b in both:
        assert b.index == index
        index = b.end
    assert np.array_equal(np.concatenate([b.data for b in both]), data)


async def test_state_restore_across_a_loop(tmp_path: Path) -> None:
    data = recording(tmp_path, n=100)
    before, after = await swap_mid_stream(
        tmp_path, dict(speed=0, block_samples=30, loop=True), dict(speed=0, block_samples=50, loop=True),
        after=4, restore_first=False, limit=4)
    assert before[-1].end == 120  # the old stage was already in its second pass
    both = before + after
    index = 0
    for b in both:
        assert b.index == index
        index = b.end
    assert index == 320
    assert np.array_equal(np.concatenate([b.data for b in both]), np.tile(data, (4, 1))[:320])


async def test_state_restore_in_loop_mode(tmp_path: Path) -> None:
    data = recording(tmp_path, n=100)
    old = make(tmp_path, speed=0, block_samples=30, loop=True)
    old.prepare()
    first = await run_all(old, limit=4)  # 120 samples: into the second pass
    state = old.state()
    assert state == {"index": 120, "offset": 20}
    new = make(tmp_path, speed=0, block_samples=50, loop=True)
    new.restore(state)
    new.prepare()
    second = await run_all(new, limit=4)
    both = first.blocks + second.blocks
    index = 0
    for b in both:
        assert b.index == index
        index = b.end
    assert index == 320
    assert np.array_equal(np.concatenate([b.data for b in both]), np.tile(data, (4, 1))[:320])


# ------------------------------------------------------------------ pacing


class SleepLog:
    """Replaces the replay's sleep: records each requested delay, then really sleeps 0."""

    def __init__(self) -> None:
        self.delays: list[float] = []

    async def __call__(self, delay: float) -> None:
        self.delays.append(delay)
        await asyncio.sleep(0)


async def test_speed_zero_never_sleeps_but_yields(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recording(tmp_path, n=1000)
    sleeps = SleepLog()
    monkeypatch.setattr(replay_mod, "_sleep", sleeps)
    ticks = 0
    done = False

    async def other_task() -> None:
        nonlocal ticks
        while not done:
            ticks += 1
            await asyncio.sleep(0)

    seen: list[int] = []

    async def emit(port: str, msg: SampleBlock) -> None:
        seen.append(ticks)  # emit itself does not yield

    src = make(tmp_path, speed=0, block_samples=10)
    src.prepare()
    other = asyncio.create_task(other_task())
    await src.run(emit)
    done = True
    await other
    assert len(seen) == 100
    assert sleeps.delays == [0] * 100  # one yield per block, never a real sleep
    assert all(b > a for a, b in zip(seen, seen[1:])), "the other task did not run between blocks"


class FakeClock:
    """A deterministic loop clock: sleeping advances it; a consumer may cost time too."""

    def __init__(self) -> None:
        self.now = 100.0
        self.sleeps: list[float] = []

    def time(self) -> float:
        return self.now

    async def sleep(self, delay: float) -> None:
        self.sleeps.append(delay)
        self.now += max(delay, 0.0)
        await asyncio.sleep(0)


def fake_clock(monkeypatch: pytest.MonkeyPatch) -> FakeClock:
    clock = FakeClock()
    monkeypatch.setattr(replay_mod, "_clock", clock.time)
    monkeypatch.setattr(replay_mod, "_sleep", clock.sleep)
    return clock


@pytest.mark.parametrize("speed", [1.0, 4.0, 0.5])
async def test_pacing_follows_an_absolute_schedule(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   speed: float) -> None:
    recording(tmp_path, n=1000)  # 1 s
    clock = fake_clock(monkeypatch)
    block_wall = 0.01 / speed
    cost = 0.3 * block_wall  # each emit takes this long (a consumer doing work)
    stamps: list[float] = []

    async def emit(port: str, msg: SampleBlock) -> None:
        stamps.append(clock.now)
        clock.now += cost

    src = make(tmp_path, speed=speed, block_samples=10)
    src.prepare()
    t0 = clock.now
    await src.run(emit)
    assert len(stamps) == 100
    # Block k is emitted exactly when its last sample is due, not later by the
    # accumulated consumer cost (accumulated sleeps would end at 1.3 s / speed).
    for k, t in enumerate(stamps):
        assert t == pytest.approx(t0 + (k + 1) * block_wall, abs=1e-9)
    assert clock.now == pytest.approx(t0 + 1.0 / speed + cost, abs=1e-9)


async def test_slow_consumer_is_caught_up_without_sleeping(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recording(tmp_path, n=200)
    clock = fake_clock(monkeypatch)

    async def emit(port: str, msg: SampleBlock) -> None:
        clock.now += 0.015  # slower than the 10 ms the block lasts

    src = make(tmp_path, speed=1, block_samples=10)
    src.prepare()
    await src.run(emit)
    assert len(clock.sleeps) == 1  # only before the first block
    assert clock.sleeps[0] == pytest.approx(0.01)


async def test_long_stall_rebases_the_schedule(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    recording(tmp_path, n=100)
    clock = fake_clock(monkeypatch)
    stamps: list[float] = []

    async def emit(port: str, msg: SampleBlock) -> None:
        stamps.append(clock.now)
        if msg.index == 20:
            clock.now += 5.0  # the consumer stalled for 5 s

    src = make(tmp_path, speed=1, block_samples=10)
    src.prepare()
    await src.run(emit)
    # After the stall the next block goes at once, then pacing resumes at 10 ms.
    assert stamps[3] == pytest.approx(stamps[2] + 5.0)
    assert np.diff(stamps[3:]) == pytest.approx([0.01] * 6)


async def test_real_time_takes_at_least_the_duration(tmp_path: Path) -> None:
    recording(tmp_path, n=200)  # 0.2 s
    loop = asyncio.get_running_loop()
    speed = 2.0
    stamps: list[tuple[float, int]] = []

    async def emit(port: str, msg: SampleBlock) -> None:
        stamps.append((loop.time(), msg.end))

    src = make(tmp_path, speed=speed, block=0.02)
    src.prepare()
    t0 = loop.time()
    await src.run(emit)
    assert len(stamps) == 10
    for t, end in stamps:  # no block before its last sample is due
        assert t >= t0 + end / (RATE * speed)
    assert loop.time() - t0 >= 0.2 / speed


# ---------------------------------------------------------- params, files


@pytest.mark.parametrize("field,value", [
    ("speed", -1.0), ("speed", float("inf")), ("speed", float("nan")), ("block", 0.0), ("block", -0.01),
    ("block_samples", 0), ("start", -1.0), ("loop", "sometimes"), ("path", ""),
])
def test_bad_params_are_refused(field: str, value: object) -> None:
    with pytest.raises(ValidationError) as err:
        ReplaySource.Params(**{"path": "rec.csv", field: value})
    assert err.value.errors()[0]["loc"] == (field,)
    assert field in str(err.value)


def test_unknown_and_missing_params() -> None:
    with pytest.raises(ValidationError, match="sped"):
        ReplaySource.Params(path="rec.csv", sped=2)
    with pytest.raises(ValidationError, match="path"):
        ReplaySource.Params()


def test_missing_recording_is_reported_at_prepare(tmp_path: Path) -> None:
    src = make(tmp_path, path="sub/none.csv")
    with pytest.raises(InputError) as err:
        src.prepare()
    assert str(err.value) == f"{tmp_path / 'sub' / 'none.csv'}: no such file"


def test_malformed_recording_is_reported_at_prepare(tmp_path: Path) -> None:
    (tmp_path / "rec.csv").write_text("t,v1,v2,v3,v4\n0,1,2,3,4\n0.001,1,2,3\n")
    with pytest.raises(InputError, match=r"rec\.csv:3: row has 4 field"):
        make(tmp_path).prepare()


@pytest.mark.parametrize("name", ["rec.wav", "rec", "rec.csv.gz"])
def test_unsupported_extension(tmp_path: Path, name: str) -> None:
    (tmp_path / name).write_text("t,v1,v2,v3,v4\n0,1,2,3,4\n0.001,1,2,3,4\n")
    with pytest.raises(InputError) as err:
        make(tmp_path, path=name).prepare()
    msg = str(err.value)
    assert msg.startswith(str(tmp_path / name) + ": unsupported recording format")
    assert "supported: .csv, .mcap" in msg


def test_reader_is_chosen_by_extension(tmp_path: Path) -> None:
    data = recording(tmp_path, name="REC.CSV")
    assert np.array_equal(read_recording(tmp_path / "REC.CSV").data, data)
    assert set(READERS) == {".csv", ".mcap"}


def test_unchanged_file_is_not_read_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    data = recording(tmp_path, n=100)
    calls: list[Path] = []
    real = READERS[".csv"]

    def counting(path: Path):
        calls.append(path)
        return real(path)

    monkeypatch.setitem(READERS, ".csv", counting)
    make(tmp_path).prepare()
    make(tmp_path, block_samples=7).prepare()  # e.g. a hot-swapped successor
    assert len(calls) == 1
    recording(tmp_path, n=120)  # the file changed: read again
    src = make(tmp_path, speed=0, block_samples=50)
    src.prepare()
    assert len(calls) == 2
    out = asyncio.run(run_all(src))
    assert out.data().shape == (120, 4) and np.array_equal(out.data()[:100], data)
