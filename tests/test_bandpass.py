"""Bandpass kernel and stage: design, start-up, repair, block-split invariance, hot-swap."""

from __future__ import annotations

import numpy as np
import pydantic
import pytest
import scipy.signal as sig
from hypothesis import given, settings, strategies as st

from bioai2d.dsp.bandpass import BandpassFilter, design_bandpass
from bioai2d.errors import ConfigError, InputError
from bioai2d.messages import SampleBlock
from bioai2d.stage import StageContext
from bioai2d_plugins.bandpass import Bandpass

RATE = 10000.0


def _signal(n: int, seed: int = 0, nan_lead: bool = False) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / RATE
    x = rng.normal(0, 1e-3, (n, 4)) + np.array([0.3, -1.2, 2.5, 0.05])  # volts of DC offset
    x += 5e-3 * np.sin(2 * np.pi * 200 * t)[:, None]
    if nan_lead:
        x[:7, 1] = np.nan  # a channel that starts late
        x[n // 3, 2] = np.inf
        x[n // 2 : n // 2 + 3, 0] = np.nan
    return x


def _run_split(x: np.ndarray, sizes: list[int]) -> np.ndarray:
    f = BandpassFilter(RATE)
    out, i = [], 0
    for s in sizes:
        if i >= len(x):
            break
        out.append(f.process(x[i : i + s]))
        i += s
    if i < len(x):
        out.append(f.process(x[i:]))
    return np.concatenate(out)


def test_design_order_means_prototype_order():
    for order in (1, 2, 4, 6):
        sos = design_bandpass(RATE, 50, 600, order)
        assert sos.shape == (order, 6)  # order sections ...
        z, p, k = sig.sos2zpk(sos)
        assert len(p) == 2 * order  # ... 2*order poles
    w, h = sig.sosfreqz(design_bandpass(RATE), worN=[0.5, 50, np.sqrt(50 * 600), 600, 4000], fs=RATE)
    g = np.abs(h)
    assert g[2] == pytest.approx(1.0, abs=0.01)  # passband
    assert g[1] == pytest.approx(2**-0.5, abs=0.01) and g[3] == pytest.approx(2**-0.5, abs=0.01)  # -3 dB edges
    assert g[0] < 1e-6 and g[4] < 1e-3  # DC and far stopband


@pytest.mark.parametrize(
    "kw, field",
    [
        (dict(high=5000.0), "high"),
        (dict(high=6000.0), "high"),
        (dict(low=700.0), "low"),
        (dict(low=-1.0), "low"),
        (dict(order=0), "order"),
        (dict(order=2.5), "order"),
    ],
)
def test_design_errors_name_the_field(kw, field):
    args = dict(rate=RATE, low=50.0, high=600.0, order=4) | kw
    with pytest.raises(ConfigError, match=field):
        design_bandpass(**args)


def test_params_validation_names_the_field():
    P = Bandpass.Params
    assert P().low == 50.0 and P().high == 600.0 and P().order == 4
    for kw, field in [
        (dict(low=700.0), "high"),  # high must exceed low
        (dict(high=float("inf")), "high"),
        (dict(order=0), "order"),
        (dict(low=0), "low"),
        (dict(cutoff=3), "cutoff"),  # extra keys are errors
    ]:
        with pytest.raises(pydantic.ValidationError) as ei:
            P(**kw)
        assert field in {str(loc) for e in ei.value.errors() for loc in e["loc"]}


def test_nyquist_checked_when_rate_known():
    stage = Bandpass(Bandpass.Params(high=3000.0), StageContext(node="filter"))
    with pytest.raises(ConfigError, match="high"):
        list(stage.process("samples", SampleBlock(index=0, rate=4000.0, data=np.zeros((10, 4)))))


def test_matches_scipy_reference_with_steady_state_start():
    x = _signal(5000)
    sos = design_bandpass(RATE)
    zi = sig.sosfilt_zi(sos)[:, :, None] * x[0][None, None, :]
    ref, _ = sig.sosfilt(sos, x, axis=0, zi=zi)
    assert np.array_equal(BandpassFilter(RATE).process(x), ref)


def test_dc_offset_does_not_ring():
    x = np.full((20000, 4), [1.5, -3.0, 0.2, 7.0])
    y = BandpassFilter(RATE).process(x)
    assert np.max(np.abs(y)) < 1e-9
    # while a zero-state start would ring at volts level for tens of ms
    ring, _ = sig.sosfilt(design_bandpass(RATE), x, axis=0, zi=np.zeros((4, 2, 4)))
    assert np.max(np.abs(ring)) > 0.1


def test_removes_drift_keeps_band():
    t = np.arange(40000) / RATE
    drift = 0.5 * np.sin(2 * np.pi * 0.2 * t)
    tone = 0.01 * np.sin(2 * np.pi * 180 * t)
    y = BandpassFilter(RATE).process((drift + tone)[:, None])[:, 0]
    settled = y[10000:]
    assert np.std(settled) == pytest.approx(0.01 / np.sqrt(2), rel=0.02)  # tone kept, 0.5 V drift gone


@settings(max_examples=100, deadline=None)
@given(
    sizes=st.lists(st.integers(min_value=1, max_value=3000), min_size=1, max_size=60),
    nan_lead=st.booleans(),
)
def test_bit_identical_for_any_split(sizes, nan_lead):
    x = _signal(3000, seed=1, nan_lead=nan_lead)
    whole = BandpassFilter(RATE).process(x)
    assert _run_split(x, sizes).tobytes() == whole.tobytes()


def test_one_sample_blocks_bit_identical():
    x = _signal(1500, seed=2, nan_lead=True)
    whole = BandpassFilter(RATE).process(x)
    assert _run_split(x, [1] * len(x)).tobytes() == whole.tobytes()


@settings(max_examples=60, deadline=None)
@given(sizes=st.lists(st.integers(min_value=1, max_value=2000), min_size=1, max_size=40))
def test_plugin_split_invariant(sizes):
    x = _signal(2000, seed=3)
    whole = Bandpass(Bandpass.Params(), StageContext(node="f"))
    (port, ref), = whole.process("samples", SampleBlock(index=100, rate=RATE, data=x))
    assert port == "filtered" and ref.index == 100
    stage = Bandpass(Bandpass.Params(), StageContext(node="f"))
    outs, i = [], 0
    for s in sizes + [len(x)]:
        if i >= len(x):
            break
        (_, blk), = stage.process("samples", SampleBlock(index=100 + i, rate=RATE, data=x[i : i + s]))
        assert blk.index == 100 + i and blk.rate == RATE
        outs.append(blk.data)
        i += s
    assert np.concatenate(outs).tobytes() == ref.data.tobytes()


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1e300, -1e7])
def test_bad_input_never_gives_non_finite(bad):
    x = _signal(4000, seed=4)
    x[1000:1200] = bad
    x[0, 3] = bad
    f = BandpassFilter(RATE)
    y = np.concatenate([f.process(x[:1100]), f.process(x[1100:])])
    assert np.all(np.isfinite(y))
    assert f.state.repaired == 801
    # the repaired stretch holds the input, so the output is no bigger than the signal's
    assert np.max(np.abs(y)) < 0.05


def test_all_nan_stream_outputs_zero():
    f = BandpassFilter(RATE)
    y = f.process(np.full((100, 4), np.nan))
    assert np.array_equal(y, np.zeros((100, 4)))


def test_channel_count_is_fixed():
    f = BandpassFilter(RATE)
    f.process(np.zeros((5, 4)))
    with pytest.raises(InputError):
        f.process(np.zeros((5, 3)))


def test_hot_swap_continues_bit_identically():
    x = _signal(6000, seed=5)
    ref = Bandpass(Bandpass.Params(), StageContext(node="f"))
    (_, whole), = ref.process("samples", SampleBlock(index=0, rate=RATE, data=x))

    a = Bandpass(Bandpass.Params(), StageContext(node="f"))
    (_, y1), = a.process("samples", SampleBlock(index=0, rate=RATE, data=x[:2500]))
    snap = a.state()
    # the snapshot is private: the old stage running on does not change it
    a.process("samples", SampleBlock(index=2500, rate=RATE, data=x[2500:]))
    b = Bandpass(Bandpass.Params(), StageContext(node="f"))
    b.restore(snap)
    (_, y2), = b.process("samples", SampleBlock(index=2500, rate=RATE, data=x[2500:]))
    assert np.concatenate([y1.data, y2.data]).tobytes() == whole.data.tobytes()


def test_hot_swap_with_new_params_does_not_ring():
    x = np.full((8000, 4), [0.8, -0.4, 1.1, 0.3])
    a = Bandpass(Bandpass.Params(), StageContext(node="f"))
    a.process("samples", SampleBlock(index=0, rate=RATE, data=x[:4000]))
    b = Bandpass(Bandpass.Params(low=20.0, high=1000.0, order=3), StageContext(node="f"))
    b.restore(a.state())
    (_, y), = b.process("samples", SampleBlock(index=4000, rate=RATE, data=x[4000:]))
    assert np.max(np.abs(y.data)) < 1e-9


@settings(max_examples=40, deadline=None)
@given(n=st.integers(1, 700), channels=st.integers(1, 5), order=st.integers(1, 8), seed=st.integers(0, 99))
def test_direct_kernel_equals_public_sosfilt(n, channels, order, seed):
    # sosfilt_blocks calls scipy's compiled loop directly (the public function's
    # checks cost more than the filtering at small blocks): the same numbers.
    from bioai2d.dsp.bandpass import sosfilt_blocks

    rng = np.random.default_rng(seed)
    sos = design_bandpass(RATE, 50.0, 600.0, order)
    x = rng.normal(0, 1.0, (n, channels)) + rng.normal(0, 3.0, channels)
    zi = rng.normal(0, 1.0, (order, 2, channels))
    zi_before = zi.copy()
    y, z = sosfilt_blocks(sos, x, zi)
    y_ref, z_ref = sig.sosfilt(sos, x, axis=0, zi=zi)
    assert y.shape == x.shape and z.shape == zi.shape
    assert np.asarray(y).tobytes() == np.asarray(y_ref).tobytes()
    assert np.ascontiguousarray(z).tobytes() == np.ascontiguousarray(z_ref).tobytes()
    assert np.array_equal(zi, zi_before)  # the caller's state is not modified in place


def test_without_the_private_kernel_the_public_function_gives_the_same(monkeypatch):
    import bioai2d.dsp.bandpass as bp

    x = _signal(4000, seed=5, nan_lead=True)
    fast = _run_split(x, [333] * 13)
    monkeypatch.setattr(bp, "_KERNEL", False)  # as if scipy had moved it
    assert _run_split(x, [333] * 13).tobytes() == fast.tobytes()


# ------------------------------------------------------------------ mains notch
def _gain_db(f: BandpassFilter, hz: float) -> float:
    t = np.arange(40000) / RATE
    y = f.process(np.sin(2 * np.pi * hz * t)[:, None])[20000:, 0]  # past the notch's own settling
    return 20 * np.log10(np.sqrt(2) * y.std())


def test_a_notch_removes_the_mains_and_keeps_the_band():
    plain, notched = BandpassFilter(RATE), BandpassFilter(RATE, notch=(50.0, 150.0))
    assert notched.sos.shape[0] == plain.sos.shape[0] + 2
    assert _gain_db(notched, 50.0) < _gain_db(plain, 50.0) - 30
    assert _gain_db(notched, 150.0) < _gain_db(plain, 150.0) - 30
    for hz in (100.0, 250.0, 400.0):
        assert abs(_gain_db(notched, hz) - _gain_db(plain, hz)) < 0.5


@settings(max_examples=30, deadline=None)
@given(sizes=st.lists(st.integers(min_value=1, max_value=3000), min_size=1, max_size=40))
def test_a_notched_filter_is_bit_identical_for_any_split(sizes):
    x = _signal(3000, seed=3, nan_lead=True)
    whole = BandpassFilter(RATE, notch=(60.0,)).process(x)
    f = BandpassFilter(RATE, notch=(60.0,))
    out, i = [], 0
    for s in sizes:
        out.append(f.process(x[i: i + s]))
        i += s
    out.append(f.process(x[i:]))
    assert np.concatenate(out).tobytes() == whole.tobytes()


def test_bad_notches_are_refused_with_a_message():
    with pytest.raises(ConfigError, match="notch must lie"):
        design_bandpass(RATE, notch=(6000.0,))
    with pytest.raises(ConfigError, match="notch_q"):
        design_bandpass(RATE, notch=(50.0,), notch_q=0.0)
    with pytest.raises(pydantic.ValidationError, match="notch_q"):
        Bandpass.Params(notch_hz=(50.0,), notch_q=-1.0)
    with pytest.raises(pydantic.ValidationError, match="notch_hz"):
        Bandpass.Params(notch_hz=tuple(float(f) for f in range(50, 500, 50)))  # more than 8


def test_hot_swap_to_a_notch_is_a_new_design_and_does_not_ring():
    x = np.full((8000, 4), [0.8, -0.4, 1.1, 0.3])
    a = Bandpass(Bandpass.Params(), StageContext(node="f"))
    a.process("samples", SampleBlock(index=0, rate=RATE, data=x[:4000]))
    b = Bandpass(Bandpass.Params(notch_hz=(50.0,)), StageContext(node="f"))
    b.restore(a.state())
    (_, y), = b.process("samples", SampleBlock(index=4000, rate=RATE, data=x[4000:]))
    assert np.max(np.abs(y.data)) < 1e-9
