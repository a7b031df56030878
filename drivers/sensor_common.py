"""What the vendor-IMU drivers share: sanity limits, Euler conversion, site names, the stream device.

Sanity limits: a frame can pass its checksum and still be absurd. A protocol rejects (and counts in
`ProtocolStats.rejected_values`) any sample with a non-finite value, a quaternion whose norm is far
from 1, or an acceleration / rate of turn beyond what any body-worn IMU measures. Limits are generous:
they catch corrupted or misconfigured streams, not fast motion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from prosip.drivers.base import StreamDevice, Transport
from prosip.errors import DeviceError
from prosip.skeleton import NUM_SENSORS, site_index
from prosip.types import Sample

STANDARD_GRAVITY = 9.80665  # m/s² per g
MAX_ACC = 32 * STANDARD_GRAVITY  # m/s²; consumer IMUs saturate at ±16 g
MAX_GYRO = 70.0  # rad/s (≈ 4000 °/s, twice the usual ±2000 °/s range)
QUAT_NORM_TOLERANCE = 0.05  # int16 quaternions carry ~3e-5 rounding; 5 % means the value is not a rotation


def implausible(
    quat: np.ndarray,
    acc: np.ndarray,
    gyro: np.ndarray | None = None,
    *,
    max_acc: float = MAX_ACC,
    max_gyro: float = MAX_GYRO,
    quat_tolerance: float = QUAT_NORM_TOLERANCE,
) -> str | None:
    """Why this reading is not a real one, or None when it is plausible."""
    values = [quat, acc] if gyro is None else [quat, acc, gyro]
    if not all(np.all(np.isfinite(v)) for v in values):
        return "non-finite value"
    norm = float(np.linalg.norm(quat))
    if abs(norm - 1.0) > quat_tolerance:
        return f"quaternion norm {norm:.3f}"
    if float(np.max(np.abs(acc))) > max_acc:
        return f"acceleration {float(np.max(np.abs(acc))):.1f} m/s² out of range"
    if gyro is not None and float(np.max(np.abs(gyro))) > max_gyro:
        return f"rate of turn {float(np.max(np.abs(gyro))):.1f} rad/s out of range"
    return None


def zyx_euler_to_quat(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Yaw about z, then pitch about the new y, then roll about the newest x (radians), w-first.

    R = Rz(yaw) · Ry(pitch) · Rx(roll) — the aerospace order both WitMotion and the BNO08x RVC
    mode document ("rotations apply in the order yaw, pitch, roll"); equals
    `prosip.rotations.euler_to_matrix([yaw, pitch, roll], "ZYX")`. Closed form of qz ⊗ qy ⊗ qx
    (scalar maths: this runs for every sample of every sensor).
    """
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    q = np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )
    return q if q[0] >= 0 else -q


def resolve_site(site: int | str | None, what: str) -> int | None:
    """A body site given as slot number or name ("left_forearm", "lleg", …) -> canonical slot."""
    if site is None or site == "":
        return None
    if isinstance(site, int) or (isinstance(site, str) and site.strip().isdigit()):
        slot = int(site)
        if not 0 <= slot < NUM_SENSORS:
            raise DeviceError(f"{what}: site slot {slot} out of range 0..{NUM_SENSORS - 1}")
        return slot
    try:
        return site_index(str(site))
    except ValueError as exc:
        raise DeviceError(f"{what}: {exc}") from None


def split_serial_address(address: str, default_baud: int) -> tuple[str, int | str]:
    """'/dev/ttyUSB3@115200' -> ('/dev/ttyUSB3', 115200); '/dev/ttyUSB3@auto' -> (…, 'auto') for the drivers that
    can detect the rate; otherwise prosip.drivers.transports.parse_serial_address."""
    from prosip.drivers.transports import parse_serial_address

    path, sep, baud = address.rpartition("@")
    if sep and baud.strip().lower() == "auto":
        if not path.strip():
            raise DeviceError(f"serial address {address!r}: no port path")
        return path.strip(), "auto"
    return parse_serial_address(address, default_baud)


def serial_transport(path: str, baud: int) -> Transport:
    """The project's serial transport (pyserial) for one port at one baud rate."""
    from prosip.drivers.transports import SerialTransport

    return SerialTransport(f"{path}@{baud}")


def reject_unknown_options(what: str, options: dict[str, Any]) -> None:
    if options:
        raise DeviceError(f"{what}: unknown option(s) {', '.join(sorted(options))}")


@dataclass
class SensorStreamDevice(StreamDevice):
    """A StreamDevice for the vendor IMUs: drains queued HID reports and reports protocol extras.

    Message-oriented transports (HID) return one report per read; all queued reports are read per call
    so a 1 kHz report stream does not fall behind the daemon loop. Samples carry the device clock in
    `device_time` and the arrival in `host_time`; drift between devices is corrected downstream by
    `prosip.drivers.clock.ClockAligner` (the assembler's aligned clock).
    """

    max_messages_per_read: int = 256

    def read(self, timeout: float) -> list[Sample]:
        data = self.transport.read(timeout)
        if not data:
            return []
        samples = self._feed(data)
        if self.transport.message_oriented:
            for _ in range(self.max_messages_per_read - 1):
                data = self.transport.read(0.0)
                if not data:
                    break
                samples.extend(self._feed(data))
        return samples

    def open(self) -> None:
        try:
            super().open()  # opens the transport, then runs the protocol's start-up exchange
        except Exception:
            self.close()
            raise

    def status(self) -> dict[str, Any]:
        info = super().status()
        world_frame = getattr(self.protocol, "world_frame", None)
        if world_frame:
            info["world_frame"] = world_frame
        return info
