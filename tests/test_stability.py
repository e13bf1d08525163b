"""Numerical stability of the filter -> detector chain under stress (issue 9).

Block-size invariance, float32 input, sample rates 2-50 kHz with the same
band, amplitudes from uV to the ADC rails, volts of DC offset, a simulated
24-hour session (no state drift, no memory growth), long runs of zeros and
of clipping. No timing here: speed is `bioai2d bench`'s business.
"""

from __future__ import annotations

import tracemalloc

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from bioai2d.dsp.bandpass import BandpassFilter
from bioai2d.dsp.spikes import DetectorConfig, SpikeDetector
from bioai2d.sensor.demo_recording import generate, ricker

RATE = 10000.0
SHARES = np.array([0.3, 0.2, 0.3, 0.2])


def chain(x: np.ndarray, rate: float, sizes, cfg: DetectorConfig | None = None, start: int = 0):
    """Bandpass then detector over blocks of the given sizes: (filtered, events, filter, detector)."""
    f = BandpassFilter(rate)
    d = SpikeDetector(cfg or DetectorConfig.from_ms(rate, floor=0.0), x.shape[1])
    ys, ev, i = [], [], 0
    sizes = list(sizes)
    while i < len(x):
        n = sizes.pop(0) if sizes else len(x) - i
        y = f.process(x[i:i + n])
        ys.append(y)
        ev += d.step(start + i, y)
        i += n
    ev += d.flush()
    return np.concatenate(ys), ev, f, d


def pulses(n: int, rate: float, peaks, amp: float, noise: float, seed: int = 0, offset=0.0) -> np.ndarray:
    """Coincident pulses (a 0.6 ms Ricker split over four channels) on white noise."""
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, noise, (n, 4)) + offset
    offs = np.arange(-int(4e-3 * rate), int(4e-3 * rate) + 1)
    shape = ricker(offs / rate, 0.6e-3)
    for p in peaks:
        x[p + offs] += amp * shape[:, None] * SHARES[None, :]
    return x


def key(events):
    return [(e.index, e.amplitudes, e.snr, e.noise, e.fit, e.pulse_snr) for e in events]


def finite(events) -> bool:
    return all(np.all(np.isfinite(np.r_[e.amplitudes, e.fit, e.fit_noise, e.channel_noise,
                                         [e.snr, e.noise, e.pulse_snr, e.misfit]])) for e in events)


_REC = generate(duration=4.0, seed=11)


@settings(max_examples=25, deadline=None)
@given(sizes=st.lists(st.integers(1, 9000), min_size=1, max_size=30))
def test_chain_is_block_size_invariant(sizes):
    # the whole chain, not each stage alone: filtered samples bit-identical and
    # the same events (same indices, same floats) however the stream is cut
    x = _REC.samples
    y0, ev0, _, _ = chain(x, _REC.rate, [len(x)])
    y1, ev1, _, _ = chain(x, _REC.rate, sizes)
    assert y1.tobytes() == y0.tobytes()
    assert key(ev1) == key(ev0) and len(ev0) > 20


def test_float32_input_within_its_rounding():
    # A recording stored as float32 (the MCAP/CSV writers may) is filtered in
    # float64 after the cast, so the only error is the input's rounding: the
    # stated bound is 4 ulp(float32) of the largest |input| (the filter's gain
    # is <= 1 and its impulse response's L1 norm is ~3), and no event moves.
    x = _REC.samples
    x32 = x.astype(np.float32)
    y64, ev64, _, _ = chain(x, _REC.rate, [1000] * 40)
    y32, ev32, _, _ = chain(x32, _REC.rate, [1000] * 40)
    bound = 4 * np.finfo(np.float32).eps * np.abs(x).max()
    assert np.abs(y32 - y64).max() <= bound
    assert [e.index for e in ev32] == [e.index for e in ev64]
    np.testing.assert_allclose([e.fit for e in ev32], [e.fit for e in ev64], rtol=1e-3, atol=bound)


@pytest.mark.parametrize("rate", [2000.0, 5000.0, 10000.0, 20000.0, 50000.0])
def test_sample_rates_2_to_50_khz_same_band(rate):
    f = BandpassFilter(rate)
    from scipy.signal import sosfreqz

    w, h = sosfreqz(f.sos, worN=[50.0, 300.0, 600.0, 20.0, min(1500.0, 0.49 * rate)], fs=rate)
    g = 20 * np.log10(np.abs(h))
    np.testing.assert_allclose(g[:3], [-3.01, 0.0, -3.01], atol=0.1)  # the same band at every rate
    assert g[3] < -15 and g[4] < -10
    n = int(3.0 * rate)
    peaks = (np.arange(1.0, 2.9, 0.1) * rate).astype(int)
    x = pulses(n, rate, peaks, amp=2e-3, noise=1e-5, seed=int(rate), offset=1.5)
    y, ev, _, _ = chain(x, rate, [int(0.05 * rate)] * 100)
    assert np.all(np.isfinite(y)) and finite(ev)
    got = np.array([e.index for e in ev])
    lag = got - peaks if got.size == peaks.size else None
    assert lag is not None, f"{rate:g} Hz: {got.size} events for {peaks.size} pulses"
    assert np.ptp(lag) <= max(2, int(2e-4 * rate))  # one lag for all pulses
    assert abs(lag.mean()) / rate < 1.5e-3  # the bandpassed peak stays within ~1 ms of the true one


@pytest.mark.parametrize("scale", [1e-6, 1e-4, 1e-2, 1.0, 4.0])
def test_amplitudes_from_microvolts_to_the_rails(scale):
    # With no absolute floor the detector is scale-free: the same pulses are
    # found with amplitudes in proportion, from uV pulses on 10 nV noise up to
    # pulses that reach the ADC rails (+-5 V, clipped).
    n = 30000
    peaks = np.arange(5000, 29000, 1200)
    base = pulses(n, RATE, peaks, amp=1.0, noise=5e-3, seed=3)
    x = np.clip(base * scale, -5.0, 5.0)
    y, ev, _, _ = chain(x, RATE, [1000] * 30)
    assert np.all(np.isfinite(y)) and finite(ev)
    assert [e.index - p for e, p in zip(ev, peaks)] == [ev[0].index - peaks[0]] * len(peaks)
    if scale <= 1.0:  # not clipped: amplitudes scale exactly with the input
        _, ev1, _, _ = chain(base, RATE, [1000] * 30)
        np.testing.assert_allclose([e.fit for e in ev], [np.array(e.fit) * scale for e in ev1], rtol=1e-9)


@pytest.mark.parametrize("offset", [-4.5, 0.3, 3.3])
def test_volts_of_dc_offset_change_nothing(offset):
    n = 20000
    peaks = np.arange(4000, 19000, 1500)
    x = pulses(n, RATE, peaks, amp=2e-3, noise=1e-5, seed=4)
    y0, ev0, _, _ = chain(x, RATE, [500] * 40)
    y1, ev1, _, _ = chain(x + offset, RATE, [500] * 40)
    # the filter starts in steady state at each channel's first value: no
    # ringing from the offset; what is left is the offset's float rounding
    assert np.abs(y1 - y0).max() < 1e-12 * max(1.0, abs(offset)) * 1e3
    assert [e.index for e in ev1] == [e.index for e in ev0] == list(peaks + (ev0[0].index - peaks[0]))
    np.testing.assert_allclose([e.fit for e in ev1], [e.fit for e in ev0], rtol=1e-6)


def test_a_day_at_speed_no_state_drift_no_memory_growth():
    # 24 hours at 2 kHz (the lowest rate that carries the band) in 60 s blocks
    # of the same noise: a stable filter forgets its start within ms, so after
    # every block its state must be the same (a periodic input gives a periodic
    # state; any drift, e.g. accumulating round-off, would show). The detector
    # (5 s noise windows so that the day stays fast) sees only noise: nothing
    # is emitted and its state stays bounded; traced memory does not grow.
    rate = 2000.0
    block = int(60 * rate)
    rng = np.random.default_rng(9)
    noise = 2.5 + rng.normal(0, 1e-5, (block, 1))  # one channel: a day of four would take minutes
    f = BandpassFilter(rate)
    d = SpikeDetector(DetectorConfig.from_ms(rate, threshold=8.0, noise_window_ms=5000.0, floor=0.0), 1)
    events = 0
    tracemalloc.start()
    try:
        for k in range(24 * 60):
            y = f.process(noise)
            events += len(d.step(k * block, y))
            if k == 59:
                zi_hour, mem_hour = f.state.zi.copy(), tracemalloc.get_traced_memory()[0]
        mem_day = tracemalloc.get_traced_memory()[0]
    finally:
        tracemalloc.stop()
    assert d.state.next_index == 24 * 3600 * rate
    np.testing.assert_allclose(f.state.zi, zi_hour, rtol=1e-9, atol=1e-18)
    assert np.all(np.isfinite(y)) and np.abs(y).max() < 1e-4
    assert events == 0 and d.state.open is None and len(d.state.history) == d.config.history
    assert mem_day - mem_hour < 256 * 1024, f"traced memory grew by {mem_day - mem_hour} bytes over 23 h"


def test_long_zeros_then_signal_recovers():
    # 30 s of digital silence (a disconnected front end): noise estimate 0, no
    # NaN, no event; then the signal comes back and pulses are found again once
    # the noise windows have refilled.
    n0 = int(30 * RATE)
    peaks = np.arange(int(3 * RATE), int(9 * RATE), 2000)
    tail = pulses(int(10 * RATE), RATE, peaks, amp=2e-3, noise=1e-5, seed=5, offset=0.8)
    x = np.vstack([np.zeros((n0, 4)), tail])
    y, ev, _, d = chain(x, RATE, [10000] * 100, DetectorConfig.from_ms(RATE, floor=0.0))
    assert np.all(np.isfinite(y)) and finite(ev)
    got = np.array([e.index for e in ev]) - n0
    # (the step from 0 to the front end's DC offset when it comes back is a
    # pulse-like event of its own, right at the start: not counted here)
    got = got[got > 0.1 * RATE]
    assert got.size == peaks.size and np.all(np.abs(got - peaks) < 20)


def test_long_clipping_then_signal_recovers():
    # 10 s pinned at the +rail, then 10 s of rail-to-rail square wave (a
    # saturated, oscillating front end), then normal signal: every output is
    # finite, and the pulses after it are found.
    rate = RATE
    n = int(10 * rate)
    t = np.arange(n)
    square = np.where((t // 50) % 2, 5.0, -5.0)[:, None] * np.ones(4)
    peaks = np.arange(int(2 * rate), int(9 * rate), 2000)
    tail = pulses(n, rate, peaks, amp=2e-3, noise=1e-5, seed=6, offset=0.8)
    x = np.vstack([np.full((n, 4), 5.0), square, tail])
    y, ev, _, _ = chain(x, rate, [5000] * 100, DetectorConfig.from_ms(rate, floor=0.0))
    assert np.all(np.isfinite(y)) and finite(ev)
    after = np.array([e.index for e in ev if e.index >= 2 * n]) - 2 * n
    assert after.size == peaks.size and np.all(np.abs(after - peaks) < 20)
