"""Device clocks: unwrap hardware counters, then map each device's clock onto the host clock.

Each IMU stamps its samples with a free-running counter (Xsens SampleTimeFine, BNO08x index byte, …).
Counters wrap, and every device's crystal runs a little fast or slow (MTi ±10 ppm typical, i.e. up to
~36 ms per hour between two devices). To put six sensors on one 60 Hz grid we (1) unwrap each counter
into monotonically increasing device seconds and (2) fit, per device, host ≈ offset + (1 + skew)·device
on the *lower envelope* of arrival times (USB/OS latency only ever delays an arrival, so the earliest
arrivals carry the clock relation). The fitted mapping gives every sample a jitter-free capture time on
the shared host clock, which removes the drift *between* devices as well.
Sources: ../shared/notes/protocols.md §8.1 (unwrapping as the kernel does for DS4/DualSense).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from prosip.types import Sample


class CounterUnwrapper:
    """Turns a counter that wraps at 2**bits into an ever-increasing tick count.

    With `tick_seconds` and host arrival times it also counts whole wraps that happened during a gap
    (an 8-bit index at 100 Hz wraps every 2.56 s, so a 3 s dropout would otherwise lose 2.56 s).
    A counter that jumps backwards (device reset) starts a new epoch instead of jumping ~2**bits ahead.
    """

    def __init__(self, bits: int, tick_seconds: float | None = None) -> None:
        self.modulus = 1 << bits
        self.tick_seconds = tick_seconds
        self.discontinuities = 0  # resets / backwards jumps seen
        self._last_raw: int | None = None
        self._last_host: float | None = None
        self._count = 0

    def update(self, raw: int, host_time: float | None = None) -> int:
        raw = int(raw) % self.modulus
        if self._last_raw is None:
            self._last_raw, self._last_host, self._count = raw, host_time, raw
            return self._count
        delta = (raw - self._last_raw) % self.modulus
        if host_time is not None and self._last_host is not None and self.tick_seconds:
            expected = max(host_time - self._last_host, 0.0) / self.tick_seconds
            if expected > self.modulus / 2:
                # The gap may span whole wraps: pick the count of wraps closest to the elapsed host time.
                delta += self.modulus * max(0, round((expected - delta) / self.modulus))
            elif delta > expected + self.modulus / 4 and delta > self.modulus / 2:
                # Far more ticks than the host clock allows: the counter went backwards (reset/replay).
                self.discontinuities += 1
                delta = max(1, round(expected))
        self._count += delta
        self._last_raw, self._last_host = raw, host_time
        return self._count


class DeviceClock:
    """A wrapping hardware counter with a known tick, read as device seconds."""

    def __init__(self, bits: int, tick_seconds: float) -> None:
        self.tick_seconds = tick_seconds
        self._unwrap = CounterUnwrapper(bits, tick_seconds)

    @property
    def discontinuities(self) -> int:
        return self._unwrap.discontinuities

    def seconds(self, raw: int, host_time: float | None = None) -> float:
        return self._unwrap.update(raw, host_time) * self.tick_seconds


@dataclass(frozen=True)
class ClockFit:
    """host ≈ host_ref + offset + (1 + skew) · (device − device_ref)."""

    device_ref: float
    host_ref: float
    offset: float
    skew: float

    def to_host(self, device_time: float) -> float:
        d = device_time - self.device_ref
        return self.host_ref + self.offset + d + self.skew * d


class DriftEstimator:
    """Offset and rate of one device clock relative to the host clock, from arrival times.

    Arrivals are grouped into buckets of `bucket_seconds` of device time; the earliest arrival (the
    smallest host − device) of each bucket is a lower-envelope point. A least-squares line through the
    last `window_buckets` points gives offset and skew; until two buckets exist only the offset is known.
    """

    def __init__(self, bucket_seconds: float = 1.0, window_buckets: int = 120, max_skew: float = 1e-3) -> None:
        self.bucket_seconds = bucket_seconds
        self.max_skew = max_skew  # |skew| above this is not a crystal (1000 ppm): refuse to follow it
        #: Skew is only estimated over a few seconds of buckets; shorter spans give jitter, not drift.
        self.min_buckets_for_skew = 5
        self._points: deque[tuple[float, float]] = deque(maxlen=window_buckets)
        self._bucket: int | None = None
        self._bucket_min: tuple[float, float] | None = None  # (device, host − device)
        self._device_ref: float | None = None
        self._host_ref = 0.0
        self._last_device = -math.inf
        self.fit: ClockFit | None = None
        self.resets = 0

    def reset(self) -> None:
        self._points.clear()
        self._bucket = None
        self._bucket_min = None
        self._device_ref = None
        self.fit = None
        self._last_device = -math.inf

    def observe(self, device_time: float, host_time: float) -> None:
        if self._device_ref is not None and device_time < self._last_device - self.bucket_seconds:
            self.resets += 1  # the device clock restarted: the old relation is void
            self.reset()
        if self._device_ref is None:
            self._device_ref, self._host_ref = device_time, host_time
        self._last_device = max(self._last_device, device_time)
        d = device_time - self._device_ref
        residual = (host_time - self._host_ref) - d
        bucket = math.floor(d / self.bucket_seconds)
        if bucket != self._bucket:
            if self._bucket_min is not None:
                self._points.append(self._bucket_min)
            self._bucket, self._bucket_min = bucket, (d, residual)
            self._refit()
        elif residual < self._bucket_min[1]:
            self._bucket_min = (d, residual)
            fit = self.fit
            if fit is not None and residual - fit.skew * d < fit.offset:
                self.fit = replace(fit, offset=residual - fit.skew * d)

    def _refit(self) -> None:
        assert self._device_ref is not None and self._bucket_min is not None
        closed = list(self._points)
        skew = 0.0
        if len(closed) >= self.min_buckets_for_skew:
            # Skew from closed buckets only: the open bucket's minimum is not final yet.
            d = np.array([p[0] for p in closed])
            r = np.array([p[1] for p in closed])
            d_centred = d - d.mean()
            var = float(np.sum(d_centred**2))
            if var > 0:
                skew = float(np.sum(d_centred * (r - r.mean())) / var)
            skew = float(np.clip(skew, -self.max_skew, self.max_skew))
        points = [*closed, self._bucket_min]
        # Lower envelope: rest the line on the lowest point so corrected times never run late.
        offset = min(r - skew * d for d, r in points)
        self.fit = ClockFit(self._device_ref, self._host_ref, offset, skew)

    @property
    def skew_ppm(self) -> float:
        return 0.0 if self.fit is None else self.fit.skew * 1e6

    def to_host(self, device_time: float) -> float:
        if self.fit is None:
            raise ValueError("DriftEstimator.to_host called before any observation")
        return self.fit.to_host(device_time)


class ClockAligner:
    """One DriftEstimator per sensor id: puts every device's samples on the shared host clock.

    `align(sample)` returns the sample with `host_time` replaced by its estimated capture time on the
    host clock (never later than its arrival), so samples from different devices compare directly.
    Samples whose device clock *is* the host clock (no device counter) pass through unchanged.
    """

    def __init__(self, bucket_seconds: float = 1.0, window_buckets: int = 120) -> None:
        self._bucket_seconds = bucket_seconds
        self._window = window_buckets
        self.estimators: dict[str, DriftEstimator] = {}
        self._last: dict[str, float] = {}
        self._last_device: dict[str, float] = {}

    def estimator(self, sensor_id: str) -> DriftEstimator:
        if sensor_id not in self.estimators:
            self.estimators[sensor_id] = DriftEstimator(self._bucket_seconds, self._window)
        return self.estimators[sensor_id]

    def capture_time(self, sample: Sample) -> float:
        """Estimated capture instant on the host clock: never after arrival, strictly increasing per sensor."""
        est = self.estimator(sample.sensor_id)
        est.observe(sample.device_time, sample.host_time)
        t = min(est.to_host(sample.device_time), sample.host_time)
        last = self._last.get(sample.sensor_id)
        if last is not None and t <= last and sample.device_time > self._last_device[sample.sensor_id]:
            t = last + 1e-6  # a later device time must not collapse onto the previous capture time
        self._last[sample.sensor_id] = t
        self._last_device[sample.sensor_id] = sample.device_time
        return t

    def align(self, sample: Sample) -> Sample:
        if sample.device_time == sample.host_time:
            return sample
        return replace(sample, host_time=self.capture_time(sample))

    def skew_ppm(self) -> dict[str, float]:
        return {sid: est.skew_ppm for sid, est in self.estimators.items()}

    def relative_drift_ppm(self, sensor_a: str, sensor_b: str) -> float:
        """How much faster device a's clock runs than device b's, in ppm (estimated)."""
        return self.estimators[sensor_b].skew_ppm - self.estimators[sensor_a].skew_ppm
