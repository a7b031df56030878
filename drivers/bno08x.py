"""BNO080/BNO085 in UART-RVC mode (PS1 = 0, PS0 = 1): unsolicited 19-byte frames at 100 Hz, 115200 8N1.

Frame: AA AA | index u8 | yaw, pitch, roll int16 LE (0.01°) | acc x, y, z int16 LE (mg) | 3 reserved |
checksum = low byte of sum(bytes 2…17). At power-up the chip prints ASCII lines ("%Hillcrest Labs …"),
which are skipped and kept for the status. Facts: ../shared/notes/protocols.md §3 (datasheet 1000-3927).

Frames and sign conventions:
* Orientation: RVC world frame, z up (gravity), yaw relative to the heading at reset (no magnetometer
  in RVC mode). Rotations apply yaw, pitch, roll: R = Rz(yaw)·Ry(pitch)·Rx(roll).
* Acceleration: specific force including gravity (the datasheet example reads |a| ≈ 1.05 g), sensor
  frame (unverified: check by tilting) -> AccFrame.SENSOR, acc_includes_gravity=True.
* Device clock: the index byte, +1 per report at 100 Hz, unwrapped (with gap detection from host time).
"""

from __future__ import annotations

import math
import struct
from collections import deque
from typing import Any

import numpy as np

from prosip.drivers.base import Protocol
from prosip.drivers.clock import DeviceClock
from prosip.drivers.sensor_common import (
    STANDARD_GRAVITY,
    SensorStreamDevice,
    implausible,
    reject_unknown_options,
    resolve_site,
    serial_transport,
    split_serial_address,
    zyx_euler_to_quat,
)
from prosip.types import AccFrame, Sample

FRAME_LENGTH = 19
HEADER = b"\xaa\xaa"
REPORT_PERIOD = 0.01  # s: RVC output is fixed at 100 Hz
MG_TO_MS2 = STANDARD_GRAVITY / 1000.0
MAX_ACC_MG = 16000  # the BNO08x accelerometer saturates at ±8 g; beyond 16 g the value is corrupt


def checksum(frame: bytes) -> int:
    """Low byte of the sum of bytes 2…17 (the header is excluded)."""
    return sum(frame[2:18]) & 0xFF


def build_frame(index: int, yaw_cdeg: int, pitch_cdeg: int, roll_cdeg: int, acc_mg: tuple[int, int, int]) -> bytes:
    """A 19-byte RVC frame (tests, simulators)."""
    body = bytes([index & 0xFF]) + struct.pack("<3h3h", yaw_cdeg, pitch_cdeg, roll_cdeg, *acc_mg) + b"\x00" * 3
    frame = HEADER + body
    return frame + bytes([checksum(frame)])


class Bno08xRvcProtocol(Protocol):
    name = "bno08x"
    world_frame = "BNO08x RVC frame, z up; yaw relative to the heading at reset"
    acc_frame = AccFrame.SENSOR
    acc_includes_gravity = True

    def __init__(self, sensor_id: str = "bno08x", site: int | None = None) -> None:
        super().__init__()
        self.sensor_id = sensor_id
        self.site = site
        self._buffer = bytearray()
        self._clock = DeviceClock(bits=8, tick_seconds=REPORT_PERIOD)
        self._last_index: int | None = None
        self.dropped_reports = 0
        self.startup_text: deque[str] = deque(maxlen=8)
        self._text = bytearray()

    def feed(self, data: bytes, host_time: float) -> list[Sample]:
        buf = self._buffer
        buf.extend(data)
        samples: list[Sample] = []
        i, n = 0, len(buf)
        while n - i >= 2:
            if buf[i] != 0xAA or buf[i + 1] != 0xAA:
                self._skip(buf[i])
                i += 1
                continue
            if n - i < FRAME_LENGTH:
                break
            frame = bytes(buf[i : i + FRAME_LENGTH])
            if checksum(frame) != frame[18]:
                self.stats.checksum_errors += 1
                self._skip(buf[i])
                i += 1
                continue
            i += FRAME_LENGTH
            sample = self._decode(frame, host_time)
            if sample is not None:
                samples.append(sample)
        if n - i == 1 and buf[i] != 0xAA:
            self._skip(buf[i])
            i = n
        del buf[:i]
        return samples

    def _skip(self, byte: int) -> None:
        """Discard one byte; printable start-up text is collected line by line for the status."""
        self.stats.bytes_skipped += 1
        if byte in (0x0A, 0x0D):
            if self._text:
                self.startup_text.append(self._text.decode("ascii", "replace"))
                self._text.clear()
        elif 0x20 <= byte < 0x7F and len(self._text) < 120:
            self._text.append(byte)
        else:
            self._text.clear()

    def _decode(self, frame: bytes, host_time: float) -> Sample | None:
        self.stats.frames += 1
        index = frame[2]
        yaw, pitch, roll, ax, ay, az = struct.unpack_from("<3h3h", frame, 3)
        if abs(yaw) > 18000 or abs(pitch) > 9000 or abs(roll) > 18000 or max(abs(ax), abs(ay), abs(az)) > MAX_ACC_MG:
            self.stats.rejected_values += 1
            return None
        if self._last_index is not None:
            self.dropped_reports += (index - self._last_index - 1) % 256
        self._last_index = index
        quat = zyx_euler_to_quat(math.radians(yaw / 100), math.radians(pitch / 100), math.radians(roll / 100))
        acc = np.array([ax, ay, az], dtype=np.float64) * MG_TO_MS2
        if implausible(quat, acc) is not None:
            self.stats.rejected_values += 1
            return None
        return Sample(
            sensor_id=self.sensor_id,
            site=self.site,
            device_time=self._clock.seconds(index, host_time),
            host_time=host_time,
            quat=quat,
            acc=acc,
            acc_frame=self.acc_frame,
            acc_includes_gravity=self.acc_includes_gravity,
        )

    def status_extra(self) -> dict[str, Any]:
        info: dict[str, Any] = {"dropped_reports": self.dropped_reports}
        if self.startup_text:
            info["startup_text"] = list(self.startup_text)
        return info


def open_bno08x(address: str, **options: Any) -> SensorStreamDevice:
    """Spec `bno08x:/dev/ttyUSB0` (115200 baud unless `@baud` is given). Options: site, sensor_id."""
    path, baud = split_serial_address(address, 115200)
    what = f"bno08x:{address}"
    if baud == "auto":
        baud = 115200  # RVC mode has one fixed rate
    site = resolve_site(options.pop("site", None), what)
    sensor_id = str(options.pop("sensor_id", None) or path)
    reject_unknown_options(what, options)
    protocol = Bno08xRvcProtocol(sensor_id=sensor_id, site=site)
    return SensorStreamDevice(transport=serial_transport(path, int(baud)), protocol=protocol, name=f"bno08x:{path}")
