"""Replay a session recording as a live device ("replay:FILE").

Samples come out in file order with their recorded device times; host times are re-based to when the
replay started. Pacing follows the recorded host-time gaps divided by `speed`; `speed=0` (or "fast")
delivers one arrival (all samples that shared a host time) per read without sleeping, on a virtual
clock that keeps the recorded gaps, so replaying a file twice gives identical input to the pipeline.

Hostile or damaged files: a sample whose device or host time is non-finite or beyond ±1e10 s is skipped
and counted (`rejected_samples`: it would stall a real-time replay forever, or wedge the 60 Hz grid); a
recorded host-time jump of more than `MAX_HOST_GAP` forward or `MAX_HOST_BACKSTEP` backward (a clock
reset, a crafted value) is replayed as one nominal 1/60 s step and counted (`time_jumps`). Damaged
bytes the reader skipped are reported in `status()` (`skipped_regions`, `skipped_bytes`) and logged.
"""

from __future__ import annotations

import logging
import time
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from prosip.drivers.base import Device, EndOfStream, time_problem
from prosip.errors import ProsipError
from prosip.recording import SkippedRegion, TornTail, damage_summary, iter_records
from prosip.types import Sample

log = logging.getLogger("prosip.drivers.replay")

#: A recorded host-time gap longer than this (s) is replayed as one nominal frame step.
MAX_HOST_GAP = 10.0
#: A recorded host time this much (s) before the previous one is a clock reset: one nominal step too.
MAX_HOST_BACKSTEP = 1.0
_NOMINAL_STEP = 1.0 / 60.0


def parse_speed(speed: float | str) -> float:
    """1.0 real time, 2 twice as fast, 0 / "fast" / "max" as fast as possible."""
    if isinstance(speed, str):
        text = speed.strip().lower()
        if text in ("fast", "max", "0"):
            return 0.0
        try:
            speed = float(text.rstrip("x"))
        except ValueError:
            raise ProsipError(f"replay speed {speed!r}: expected a number or 'fast'") from None
    if speed < 0 or speed != speed or speed == float("inf"):
        raise ProsipError(f"replay speed {speed}: must be a finite number >= 0 (0 = as fast as possible)")
    return float(speed)


class ReplayDevice(Device):
    """Yields the Samples of a recording; raises EndOfStream at the end unless `loop`."""

    def __init__(self, path: str | Path, speed: float | str = 1.0, loop: bool = False) -> None:
        self.path = Path(path)
        self.speed = parse_speed(speed)
        self.loop = loop
        self.name = f"replay:{self.path}"
        self.metadata: dict[str, Any] = {}
        self.calibration: dict[str, Any] | None = None  # the last calibration seen in the stream so far
        #: Every calibration record met and not yet taken, with the number of samples delivered before it: the
        #: daemon applies each at that point of the stream (and takes it off the left of this thread-safe deque),
        #: so a T-pose re-captured during the session replays as it ran.
        self.calibration_marks: deque[tuple[int, dict[str, Any]]] = deque()
        self.events: list[dict[str, Any]] = []
        self.torn: TornTail | None = None
        self.skipped: list[SkippedRegion] = []  # damaged regions skipped (first pass only)
        self.rejected_samples = 0
        self.first_rejection: str | None = None
        self.time_jumps = 0
        self.samples_delivered = 0
        self.passes = 0
        self._records: Iterator[tuple[str, Any]] | None = None
        self._pending: Sample | None = None
        self._first_host: float | None = None
        self._prev_host: float | None = None
        self._prev_elapsed = 0.0
        self._shift = 0.0  # removed from re-based host times by replaying absurd jumps as one step
        self._t0 = 0.0
        self._offset = 0.0  # added to re-based host times for each further pass of a looped replay
        self._last_rebased = 0.0

    def open(self) -> None:
        self._start_pass()
        self._t0 = time.monotonic()
        self._offset = 0.0
        self.passes = 1

    def _start_pass(self) -> None:
        self._records = iter_records(self.path)
        kind, meta = next(self._records)
        assert kind == "metadata"
        self.metadata = meta
        self._pending = None
        self._first_host = None
        self._prev_host = None
        self._shift = 0.0

    def _next_sample(self) -> Sample | None:
        """The next Sample of the file (None at its end), collecting calibrations and events on the way."""
        if self._pending is not None:
            sample, self._pending = self._pending, None
            return sample
        for kind, item in self._records:
            if kind == "sample":
                problem = time_problem(item)
                if problem is None:
                    return item
                self.rejected_samples += 1
                if self.first_rejection is None:
                    self.first_rejection = f"{item.sensor_id}: {problem}"
                    log.warning("%s: skipping samples with unusable times (first: %s)", self.name, self.first_rejection)
                continue
            if kind == "calibration":
                self.calibration = item
                self.calibration_marks.append((self.samples_delivered, item))
            elif kind == "event":
                self.events.append(item)
            elif kind == "skipped":
                if self.passes <= 1:
                    self.skipped.append(item)
                    log.warning("%s: skipped %d damaged bytes at offset %d (%s)", self.name, item.length,
                                item.offset, item.problem)
            elif kind == "torn_tail":
                self.torn = item
        return None

    def _rebased(self, sample: Sample) -> float:
        host = sample.host_time
        if self._first_host is None:
            self._first_host = host
        elif host != self._prev_host:
            step = (host - self._prev_host) if self._prev_host is not None else 0.0
            if step > MAX_HOST_GAP or step < -MAX_HOST_BACKSTEP:  # replay an absurd jump as one nominal step
                self.time_jumps += 1
                self._shift += step - _NOMINAL_STEP
        self._prev_host = host
        return self._offset + (host - self._first_host) - self._shift

    def _emit(self, sample: Sample, elapsed: float) -> Sample:
        """Virtual elapsed recording time -> host time on this machine's clock."""
        scale = 1.0 / self.speed if self.speed > 0 else 1.0
        self._last_rebased = elapsed
        self.samples_delivered += 1
        return Sample(
            sensor_id=sample.sensor_id, site=sample.site, device_time=sample.device_time,
            host_time=self._t0 + elapsed * scale, quat=sample.quat, acc=sample.acc,
            acc_frame=sample.acc_frame, acc_includes_gravity=sample.acc_includes_gravity, gyro=sample.gyro,
            flags=getattr(sample, "flags", 0),
        )  # fmt: skip

    def _peek(self) -> Sample | None:
        sample = self._next_sample()
        if sample is None and self.loop and self.samples_delivered:
            # next pass continues one nominal frame after the last sample, keeping host time increasing
            self._offset = self._last_rebased + 1.0 / 60.0
            self._start_pass()
            self.passes += 1
            sample = self._next_sample()
        return sample

    def read(self, timeout: float) -> list[Sample]:
        if self._records is None:
            self.open()
        first = self._peek()
        if first is None:
            damage = self.damage()
            raise EndOfStream(f"{self.name}: end of recording after {self.samples_delivered} samples"
                              + (f"; {damage}" if damage else ""))
        elapsed = self._rebased(first)
        if self.speed > 0:
            wait = self._t0 + elapsed / self.speed - time.monotonic()
            if wait > timeout:
                self._pending = first
                time.sleep(max(timeout, 0.0))
                return []
            if wait > 0:
                time.sleep(wait)
        out = [self._emit(first, elapsed)]
        # everything that arrived at the same recorded instant, plus (in real time) whatever is now due
        while True:
            nxt = self._next_sample()
            if nxt is None:
                break
            when = self._rebased(nxt)
            due = when <= elapsed if self.speed == 0 else self._t0 + when / self.speed <= time.monotonic()
            if not due:
                self._pending = nxt
                break
            out.append(self._emit(nxt, when))
        return out

    def close(self) -> None:
        if self._records is not None:
            self._records.close()
        self._records = None

    def damage(self) -> str | None:
        """One line on what was skipped (damaged bytes, unusable samples, time jumps); None when nothing."""
        size = self.path.stat().st_size if self.path.is_file() else 0
        parts = [p for p in (damage_summary(self.skipped, self.torn, size),) if p]
        if self.rejected_samples:
            parts.append(f"{self.rejected_samples} sample(s) with unusable times skipped ({self.first_rejection})")
        if self.time_jumps:
            parts.append(f"{self.time_jumps} recorded host-time jump(s) replayed as one frame step")
        return "; ".join(parts) or None

    def status(self) -> dict[str, Any]:
        return {
            "name": self.name, "samples": self.samples_delivered, "passes": self.passes,
            "speed": self.speed or "fast", "torn_tail": self.torn is not None,
            "skipped_regions": len(self.skipped),
            "skipped_bytes": sum(r.length for r in self.skipped) + (self.torn.dropped_bytes if self.torn else 0),
            "rejected_samples": self.rejected_samples, "time_jumps": self.time_jumps,
        }  # fmt: skip


def open_replay(
    path: str, speed: float | str = 1.0, loop: bool = False, fast: bool = False
) -> ReplayDevice:
    """Factory for "replay:FILE" (`fast=True` means speed 0); any other option is an error.

    Fails early with InputFileError when the file is not a readable recording.
    """
    device = ReplayDevice(path, speed=0.0 if fast else speed, loop=loop)
    records = iter_records(device.path)
    next(records)  # validate the header now, not at the first read
    records.close()
    return device
