"""Device clocks: counter unwrapping and drift estimation/correction on synthetic clocks."""

from __future__ import annotations

import time

import numpy as np
import pytest

from prosip.drivers.clock import ClockAligner, CounterUnwrapper, DeviceClock, DriftEstimator
from prosip.types import Sample


def test_u16_counter_unwraps() -> None:
    unwrap = CounterUnwrapper(bits=16)
    raw = [65530 + k for k in range(12)]
    assert [unwrap.update(r % 65536) for r in raw] == raw


def test_u8_index_gap_longer_than_a_wrap_uses_host_time() -> None:
    clock = DeviceClock(bits=8, tick_seconds=0.01)
    assert clock.seconds(10, host_time=0.0) == pytest.approx(0.10)
    # 7.00 s later (2.73 wraps of the 8-bit index at 100 Hz): the index reads (10 + 700) mod 256
    assert clock.seconds((10 + 700) % 256, host_time=7.0) == pytest.approx(7.10)
    # without host times only the sub-wrap difference is visible
    blind = CounterUnwrapper(bits=8)
    blind.update(10)
    assert blind.update((10 + 700) % 256) == 10 + 700 % 256


def test_backwards_jump_is_a_discontinuity_not_a_wrap() -> None:
    clock = DeviceClock(bits=16, tick_seconds=0.01)
    t = [clock.seconds(c, h) for c, h in [(1000, 0.0), (1001, 0.01), (1002, 0.02), (3, 0.03), (4, 0.04)]]
    assert clock.discontinuities == 1
    assert np.all(np.diff(t) > 0) and t[-1] - t[0] < 0.1  # no 650 s jump forward


def _synthetic_stream(rng, seconds: float, rate: float, skew_ppm: float, offset: float, epoch: float):
    """Capture instants (true host time), device clock readings and jittery arrivals."""
    capture = np.arange(0.0, seconds, 1.0 / rate) + rng.uniform(0, 1.0 / rate)
    device = epoch + capture * (1.0 + skew_ppm * 1e-6) + rng.normal(0, 2e-6, capture.size)  # 1/f crystal + quantum
    latency = 0.0008 + rng.exponential(0.002, capture.size)
    burst = rng.random(capture.size) < 0.05
    latency[burst] += rng.uniform(0.005, 0.016, burst.sum())  # FTDI latency-timer stalls
    return capture + offset, device, capture + offset + latency


def test_drift_estimator_recovers_skew_and_maps_to_host() -> None:
    rng = np.random.default_rng(1)
    capture, device, arrival = _synthetic_stream(rng, 120.0, 100.0, skew_ppm=80.0, offset=50.0, epoch=4000.0)
    est = DriftEstimator()
    errors = []
    for c, d, a in zip(capture, device, arrival, strict=True):
        est.observe(d, a)
        errors.append(est.to_host(d) - c)
    errors = np.array(errors)
    # host seconds per device second = 1/(1 + 80 ppm) ≈ 1 − 80 ppm
    assert est.skew_ppm == pytest.approx(-80.0, abs=3.0)
    late = errors[capture > capture[0] + 30]
    # Corrected times sit on the lower envelope: ~ the minimum transport latency (0.8 ms), no jitter.
    assert np.all(late > 0.0) and np.all(late < 0.0015)
    assert np.std(late) < 0.0002
    assert np.std(arrival - capture) > 0.002  # what the raw arrivals would have given


def test_aligner_removes_drift_between_two_devices() -> None:
    rng = np.random.default_rng(2)
    seconds = 300.0
    streams = {
        "a": _synthetic_stream(rng, seconds, 100.0, skew_ppm=+40.0, offset=10.0, epoch=0.0),
        "b": _synthetic_stream(rng, seconds, 60.0, skew_ppm=-30.0, offset=10.0, epoch=123456.0),
    }
    aligner = ClockAligner()
    corrected = {}
    for sid, (_capture, device, arrival) in streams.items():
        out = []
        for d, a in zip(device, arrival, strict=True):
            sample = Sample(sid, None, float(d), float(a), np.array([1.0, 0, 0, 0]), np.zeros(3))
            out.append(aligner.align(sample).host_time)
        corrected[sid] = np.array(out)
    assert aligner.relative_drift_ppm("a", "b") == pytest.approx(70.0, abs=4.0)
    # An event at true time T: interpolate each device's corrected timeline at T and compare.
    t_check = np.linspace(100, seconds - 5, 50) + 10.0
    est = {sid: np.interp(t_check, streams[sid][0], corrected[sid]) for sid in streams}
    assert np.max(np.abs(est["a"] - est["b"])) < 0.001  # same instant within 1 ms after 5 minutes
    # the raw device clocks drift apart by 70 ppm · 300 s ≈ 21 ms (on top of their epochs)
    raw = {sid: np.interp(t_check, streams[sid][0], streams[sid][1]) for sid in streams}
    spread = (raw["a"] - raw["b"]) - (raw["a"] - raw["b"])[0]
    assert abs(spread[-1]) > 0.012
    assert all(np.all(corrected[sid] <= streams[sid][2] + 1e-12) for sid in streams)  # never after arrival


def test_device_reset_restarts_the_fit() -> None:
    est = DriftEstimator()
    for k in range(1000):
        est.observe(500.0 + k * 0.01, 10.0 + k * 0.01 + 0.001)
    for k in range(200):
        est.observe(k * 0.01, 20.0 + k * 0.01 + 0.001)  # the device rebooted: its clock starts at 0
    assert est.resets == 1
    assert est.to_host(1.0) == pytest.approx(21.001, abs=1e-6)


def test_host_clocked_samples_pass_through() -> None:
    aligner = ClockAligner()
    sample = Sample("witmotion", None, 5.0, 5.0, np.array([1.0, 0, 0, 0]), np.zeros(3))
    assert aligner.align(sample) is sample


def test_xsens_and_bno08x_device_clocks_feed_the_aligned_assembler() -> None:
    """Two device-clocked sensors on real ptys (MTi SampleTimeFine near its 2**32 wrap, BNO08x index byte;
    unrelated epochs) land on one 60 Hz grid through ClockAligner without drops or late samples."""
    from sensors_support import BnoSim, XsensSim

    from prosip.daemon.assembler import FrameAssembler, SiteMapping
    from prosip.drivers.base import open_device

    with XsensSim() as mti, BnoSim() as bno:
        devices = [open_device(f"xsens:{mti.path}"), open_device(f"bno08x:{bno.path}")]
        assembler = FrameAssembler(SiteMapping({0: 5, 1: 4}, {}), clock="aligned", late_tolerance=0.25)
        frames = []
        for d in devices:
            d.open()
        try:
            deadline = time.monotonic() + 2.0
            while time.monotonic() < deadline:
                for index, d in enumerate(devices):
                    for sample in d.read(0.005):
                        frames += assembler.add(sample, index)
        finally:
            for d in devices:
                d.close()
    status = {s["slot"]: s for s in assembler.status()["sensors"]}
    assert len(frames) >= 60
    for slot in (4, 5):
        assert status[slot]["samples"] >= 100 and status[slot]["dropped"] == 0
        assert status[slot]["rate_hz"] == pytest.approx(100, rel=0.25)  # from the aligned capture times
    fresh = np.array([~f.stale[[4, 5]] for f in frames[10:]])
    assert fresh.mean() > 0.8  # a busy test machine may hold the odd sample past its tick
    assert np.all(np.diff([f.time for f in frames]) == pytest.approx(1 / 60))
