"""Samples -> Frames on a fixed 60 Hz grid (one stage: alignment; no calibration here).

Every sensor reports at its own rate and phase; the model wants six readings per 1/60 s tick. For
each tick time T the assembler takes, per slot, the two samples around T and interpolates (slerp for
the orientation, lerp for the acceleration). A slot with no sample at or after T when the tick has to
go out is *held*: its last value is repeated and the slot is flagged stale (we hold, we never
extrapolate); so is a slot whose samples around T are more than `max_gap` (0.1 s) apart — a sensor
that was silent is not interpolated across its gap. A sample within 1 ms of T is taken as on T.
A tick goes out as soon as every slot has a sample at or after T, or when the newest sample of any
slot is `late_tolerance` past T (that slot is late: the others moved on).

The grid runs on the capture clock — the device clock (single device: `clock="device"`, fully
deterministic for a given sample sequence, so a replay assembles identical frames) or, for several
devices with their own crystals, the host clock estimated per sensor by
`prosip.drivers.clock.ClockAligner` (`clock="aligned"`). Emission is driven by sample times only,
never by the wall clock, so replays at any speed produce the same frames.

Counters: `late` (a sample arrived for a tick already sent), `dropped` (out of order or duplicate
timestamps, discarded), `rejected` (NaN/Inf or a quaternion far from unit norm, or a device/host time
that is non-finite or beyond ±1e10 s — `prosip.drivers.base.MAX_ABS_TIME` — discarded),
`unmapped` (a sensor no slot is configured for), `stale_frames`, and `resyncs` (the capture clock
jumped by more than `resync_after`, the grid was re-anchored).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from prosip.drivers.base import time_problem
from prosip.rotations import slerp
from prosip.skeleton import FPS, NUM_SENSORS, SENSOR_SITES
from prosip.types import AccFrame, Frame, Sample

_SNAP = 1e-3  # s: a sample this close to a tick is taken as on it (µs clock rounding, small jitter)
_HISTORY = 16  # samples kept per slot: enough to bracket a tick for sensors up to ~16x the grid rate
#: s of silence after which another sensor may take over a site (a tracker swapped, a device replugged);
#: before that, a second sensor's samples for the site are a configuration error and are refused.
TAKEOVER_AFTER = 2.0
#: Ticks one sample may complete at most, beyond what the resync window allows (a guard: emission is
#: bounded by the time the sample covers, and never loops when the grid cannot advance).
_EMIT_SLACK = 4
_IDENTITY_QUATS = np.tile([1.0, 0.0, 0.0, 0.0], (NUM_SENSORS, 1))  # (6, 4): the quaternion of a slot never seen


@dataclass
class SiteMapping:
    """Which slot a sample goes to: per device a fixed site, or per sensor id, else the sample's own site.

    `device_sites[d]` maps every sample of device d to one slot (a one-sensor device given as
    `--device head=witmotion:/dev/ttyUSB3`); `sensor_sites` maps sensor ids ("hub:3") to slots and
    overrides what a device reports; otherwise `Sample.site` is used.
    """

    device_sites: dict[int, int]
    sensor_sites: dict[str, int]

    @classmethod
    def default(cls) -> SiteMapping:
        return cls(device_sites={}, sensor_sites={})

    def slot(self, device: int, sample: Sample) -> int:
        if device in self.device_sites:
            return self.device_sites[device]
        if sample.sensor_id in self.sensor_sites:
            return self.sensor_sites[sample.sensor_id]
        if sample.site is not None and 0 <= sample.site < NUM_SENSORS:
            return int(sample.site)
        return -1


def _plausible(sample: Sample) -> bool:
    """Finite values and a quaternion within 10 % of unit norm (drivers check more; this is the last line)."""
    w, x, y, z = np.asarray(sample.quat, dtype=np.float64).tolist()  # one call, then float arithmetic
    ax, ay, az = np.asarray(sample.acc, dtype=np.float64).tolist()
    return 0.81 < w * w + x * x + y * y + z * z < 1.21 and math.isfinite(ax + ay + az)


class _SlotHistory:
    """The last few samples of one slot, preallocated."""

    __slots__ = ("t", "quat", "acc", "arrival", "flags", "count", "head", "acc_world", "acc_gravity", "last_t",
                 "source", "last_arrival")

    def __init__(self) -> None:
        self.t = [-math.inf] * _HISTORY  # a list: value_at reads single entries, where floats beat numpy scalars
        self.quat = np.zeros((_HISTORY, 4))
        self.quat[:, 0] = 1.0
        self.acc = np.zeros((_HISTORY, 3))
        self.arrival = np.zeros(_HISTORY)
        self.flags = [0] * _HISTORY  # SampleFlag bits of each kept sample
        self.count = 0
        self.head = -1  # index of the newest sample
        self.acc_world = False
        self.acc_gravity = True
        self.last_t = -math.inf  # time of the newest sample (a float: read for every slot on every sample)
        self.source: tuple[int, str] | None = None  # (device index, sensor id) feeding the slot
        self.last_arrival = -math.inf  # host time of the newest sample (kept across clear: identity, not data)

    @property
    def sensor_id(self) -> str | None:
        """The sensor feeding the slot (None: never seen)."""
        return None if self.source is None else self.source[1]

    def clear(self) -> None:
        self.t[:] = [-math.inf] * _HISTORY
        self.count = 0
        self.head = -1
        self.last_t = -math.inf

    def push(self, t: float, sample: Sample) -> None:
        self.head = (self.head + 1) % _HISTORY
        self.t[self.head] = self.last_t = float(t)
        self.quat[self.head] = sample.quat
        self.acc[self.head] = sample.acc
        self.arrival[self.head] = sample.host_time
        self.flags[self.head] = int(sample.flags)
        self.last_arrival = float(sample.host_time)
        self.count = min(self.count + 1, _HISTORY)
        self.acc_world = sample.acc_frame == AccFrame.WORLD or sample.acc_frame == "world"
        self.acc_gravity = bool(sample.acc_includes_gravity)

    def value_at(self, t: float, quat_out: np.ndarray, acc_out: np.ndarray,
                 max_gap: float) -> tuple[bool, float, int]:
        """Write the value at time t; return (fresh, arrival, the SampleFlag bits of the samples it comes from).

        Not fresh = held: no sample at/after t, or the samples around t are more than `max_gap` apart
        (the sensor was silent; interpolating across the gap would invent motion).
        """
        newest = self.head
        if self.t[newest] < t - _SNAP:  # nothing at or after t: hold the last value
            quat_out[:] = self.quat[newest]
            acc_out[:] = self.acc[newest]
            return False, float(self.arrival[newest]), self.flags[newest]
        after = newest
        for k in range(1, self.count):
            i = (newest - k) % _HISTORY
            if self.t[i] <= t + _SNAP:
                t0, t1 = self.t[i], self.t[after]
                if t1 - t <= _SNAP:  # a sample on the tick (up to rounding): no interpolation needed
                    quat_out[:] = self.quat[after]
                    acc_out[:] = self.acc[after]
                    flags = self.flags[after]
                elif t - t0 <= _SNAP:
                    quat_out[:] = self.quat[i]
                    acc_out[:] = self.acc[i]
                    flags = self.flags[i]
                elif t1 - t0 > max_gap:
                    quat_out[:] = self.quat[i]
                    acc_out[:] = self.acc[i]
                    return False, float(self.arrival[i]), self.flags[i]
                else:
                    w = (t - t0) / (t1 - t0)
                    quat_out[:] = slerp(self.quat[i], self.quat[after], w)
                    acc_out[:] = self.acc[i] + w * (self.acc[after] - self.acc[i])
                    flags = self.flags[i] | self.flags[after]
                return True, float(self.arrival[after]), flags
            after = i
        # every kept sample is after t (the slot started after this tick): use the earliest one
        quat_out[:] = self.quat[after]
        acc_out[:] = self.acc[after]
        return True, float(self.arrival[after]), self.flags[after]


class FrameAssembler:
    """Feed Samples with `add`, collect the Frames that became complete (returned by `add`)."""

    def __init__(self, mapping: SiteMapping | None = None, fps: float = FPS, late_tolerance: float = 0.05,
                 resync_after: float = 1.0, clock: str = "device", max_gap: float = 0.1) -> None:
        if clock not in ("device", "aligned"):
            raise ValueError(f"clock must be 'device' or 'aligned', got {clock!r}")
        self.mapping = mapping or SiteMapping.default()
        self.fps = float(fps)
        self.period = 1.0 / self.fps
        self.late_tolerance = float(late_tolerance)
        self.resync_after = float(resync_after)
        self.max_gap = float(max_gap)  # longest sample gap still interpolated (s); longer: held + stale
        self.clock = clock
        self._aligner = None
        if clock == "aligned":
            from prosip.drivers.clock import ClockAligner

            self._aligner = ClockAligner()
        self._slots = [_SlotHistory() for _ in range(NUM_SENSORS)]
        self._slot_cache: dict[tuple[int, str], int] = {}
        self._t0: float | None = None  # capture time of grid tick 0 (after the latest resync)
        self._tick = 0  # next tick to emit, counted from _t0
        self._index_base = 0  # Frame.index of _t0's tick (index keeps counting across resyncs)
        self._newest = -math.inf  # newest sample time over all slots
        self.frames = 0
        self.samples = np.zeros(NUM_SENSORS, dtype=np.int64)
        self.late = np.zeros(NUM_SENSORS, dtype=np.int64)
        self.dropped = np.zeros(NUM_SENSORS, dtype=np.int64)
        self.stale_frames = np.zeros(NUM_SENSORS, dtype=np.int64)
        self.rejected = np.zeros(NUM_SENSORS, dtype=np.int64)
        self.conflicts = np.zeros(NUM_SENSORS, dtype=np.int64)  # samples refused: the site has another sensor
        self._rivals: list[tuple[int, str] | None] = [None] * NUM_SENSORS  # the latest refused source per slot
        self.unmapped = 0
        self.resyncs = 0
        self._interval = [math.nan] * NUM_SENSORS  # smoothed sample interval per slot (rate display)

    # --- input ---------------------------------------------------------------------------------
    def slot_of(self, device: int, sample: Sample) -> int:
        """The slot (0..5) a sample of `device` fills, or -1 when nothing maps it; cached per sensor."""
        key = (device, sample.sensor_id)
        slot = self._slot_cache.get(key)
        if slot is None:
            slot = self.mapping.slot(device, sample)
            self._slot_cache[key] = slot
        return slot

    def _capture_time(self, sample: Sample) -> float:
        if self._aligner is not None:
            return self._aligner.capture_time(sample)
        return float(sample.device_time)

    def add(self, sample: Sample, device: int = 0) -> list[Frame]:
        """Take one sample; return the frames (0, 1 or a few) that it completed."""
        slot = self.slot_of(device, sample)
        if slot < 0:
            self.unmapped += 1
            return []
        if not _plausible(sample) or time_problem(sample) is not None:
            self.rejected[slot] += 1  # NaN/Inf, a quaternion far from unit norm, an absurd time: never used
            return []
        hist = self._slots[slot]
        source = (device, sample.sensor_id)
        if hist.source != source:
            if hist.source is not None and sample.host_time - hist.last_arrival < TAKEOVER_AFTER:
                self.conflicts[slot] += 1  # two sensors for one site would interleave two bodies' motions
                self._rivals[slot] = source
                return []
            hist.source = source
        t = self._capture_time(sample)
        if not math.isfinite(t):
            self.dropped[slot] += 1
            return []
        if self._t0 is None:
            self._anchor(t)
        elif abs(t - self._next_time()) > self.resync_after + self.late_tolerance and (
            t > self._newest or t < hist.last_t - self.resync_after
        ):
            self._resync(t)
        if hist.count and t <= hist.last_t:
            self.dropped[slot] += 1  # duplicate or out-of-order timestamp
            return []
        if self._tick > 0 and t < self._time_of(self._tick - 1):
            self.late[slot] += 1  # its tick is gone; it still serves as the value to hold
        if hist.count:
            dt = t - hist.last_t
            prev = self._interval[slot]
            self._interval[slot] = dt if math.isnan(prev) else 0.9 * prev + 0.1 * dt
        hist.push(t, sample)
        self.samples[slot] += 1
        if t > self._newest:
            self._newest = t
        return self._emit_ready()

    # --- grid ----------------------------------------------------------------------------------
    def _anchor(self, t: float) -> None:
        self._t0 = t
        self._tick = 0

    def _resync(self, t: float) -> None:
        """The capture clock jumped: forget the histories and restart the grid at t."""
        self.resyncs += 1
        self._index_base += self._tick
        for hist in self._slots:
            hist.clear()
        self._newest = -math.inf
        self._anchor(t)

    def _time_of(self, tick: int) -> float:
        assert self._t0 is not None
        return self._t0 + tick * self.period

    def _next_time(self) -> float:
        return self._time_of(self._tick)

    def _emit_limit(self) -> int:
        """Most ticks one call may emit: the span up to the newest sample plus tolerance, at most one resync
        window; so a loop over ticks always ends, whatever the sample times."""
        span = min(self._newest + self.late_tolerance - self._next_time(), self.resync_after + self.late_tolerance)
        return int(max(span, 0.0) * self.fps) + _EMIT_SLACK

    def _emit_ready(self) -> list[Frame]:
        t = self._next_time()
        if self._newest < t + self.late_tolerance and any(h.last_t < t - _SNAP for h in self._slots):
            return []  # the next tick waits for a slot (most samples end here: the loop's first test, cheaper)
        frames: list[Frame] = []
        limit = self._emit_limit()
        while len(frames) < limit:
            t = self._next_time()
            if self._tick and t <= self._time_of(self._tick - 1):
                break  # the grid cannot advance at this magnitude of time (guarded by time_problem too)
            seen = [h for h in self._slots if h.count]
            if not seen:
                break
            ready_time = t - _SNAP
            all_ready = len(seen) == NUM_SENSORS and all(h.last_t >= ready_time for h in self._slots)
            if not all_ready and self._newest < t + self.late_tolerance:
                break
            frames.append(self._make_frame(t))
            self._tick += 1
        return frames

    def _make_frame(self, t: float) -> Frame:
        quat = _IDENTITY_QUATS.copy()  # a slot never seen: identity, zero, stale
        acc = np.zeros((NUM_SENSORS, 3))
        acc_world = np.zeros(NUM_SENSORS, dtype=bool)
        acc_gravity = np.ones(NUM_SENSORS, dtype=bool)
        stale = acc_gravity.copy()
        flags = np.zeros(NUM_SENSORS, dtype=np.int64)
        arrival = -math.inf
        for slot, hist in enumerate(self._slots):
            if not hist.count:
                continue
            fresh, arr, flags[slot] = hist.value_at(t, quat[slot], acc[slot], self.max_gap)
            stale[slot] = not fresh
            acc_world[slot] = hist.acc_world
            acc_gravity[slot] = hist.acc_gravity
            arrival = max(arrival, arr)
        self.stale_frames += stale
        self.frames += 1
        return Frame(index=self._index_base + self._tick, time=t, quat=quat, acc=acc, acc_world=acc_world,
                     acc_gravity=acc_gravity, stale=stale, arrival=arrival, flags=flags, epoch=self.resyncs)

    # --- reporting -----------------------------------------------------------------------------
    def sensor_ids(self) -> list[str | None]:
        """The sensor id currently feeding each slot (None: never seen)."""
        return [h.sensor_id for h in self._slots]

    def conflict(self, slot: int) -> tuple[tuple[int, str], tuple[int, str]] | None:
        """((device, sensor id) kept, (device, sensor id) refused) when a second sensor fed the slot."""
        rival, kept = self._rivals[slot], self._slots[slot].source
        return None if rival is None or kept is None else (kept, rival)

    def status(self) -> dict[str, Any]:
        sensors = []
        for slot, hist in enumerate(self._slots):
            interval = self._interval[slot]
            sensors.append({
                "slot": slot,
                "site": SENSOR_SITES[slot],
                "sensor_id": hist.sensor_id,
                "rate_hz": None if math.isnan(interval) or interval <= 0 else round(1.0 / interval, 2),
                "samples": int(self.samples[slot]),
                "late": int(self.late[slot]),
                "dropped": int(self.dropped[slot]),
                "stale_frames": int(self.stale_frames[slot]),
                "rejected": int(self.rejected[slot]),
                "conflicts": int(self.conflicts[slot]),
            })
        return {"frames": self.frames, "unmapped": self.unmapped, "resyncs": self.resyncs,
                "clock": self.clock, "sensors": sensors}
