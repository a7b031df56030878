"""WitMotion WT901-family serial IMUs (WT901, WT901C, JY901, HWT905): 11-byte 0x55 frames.

Frame: 0x55, type (0x50…0x5A, 0x5F), four int16 LE, SUM = low byte of bytes 0…9. The stream has no
sensor id, so there is one port (one device spec) per sensor. Commands are `FF AA REG DATAL DATAH`;
configuration is unlock → write → save. Facts: ../shared/notes/protocols.md §1.

Frames and sign conventions (stated for the calibration stage):
* Orientation: the module's own world frame, z up (gravity), yaw relative to power-on in 6-axis mode
  or to magnetic north in 9-axis mode. Euler angles are Roll(X), Pitch(Y), Yaw(Z) applied in the order
  yaw, pitch, roll (R = Rz·Ry·Rx); the quaternion packet is read as Q0..Q3 = w, x, y, z (unverified).
* Acceleration: specific force in the sensor frame, gravity included (a still, level sensor reads
  +1 g on z) -> AccFrame.SENSOR, acc_includes_gravity=True.
* Scaling: acceleration raw/32768 · 16 g and rate of turn raw/32768 · 2000 °/s, always — the datasheet's
  conversion and the vendor SDK's (WitStandardProtocol `wit_protocol_resolver.py` scales by 16 and 2000
  whatever ACCRANGE/GYRORANGE say: the module reports in its full-scale units). The former options
  `acc_range_g` / `gyro_range_dps`, which scaled by the configured range instead, disagreed with the vendor
  and are refused unless they name the fixed scale (16, 2000).
* Device clock: only the optional 0x50 chip-time packet (RSW bit 0); without it samples are stamped
  with their host arrival time, samples that arrive in one read back-dated by the sample period.
"""

from __future__ import annotations

import calendar
import logging
import math
import struct
import time
from collections import deque
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from prosip.drivers.base import Protocol, Transport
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
from prosip.errors import DeviceError
from prosip.types import AccFrame, Sample

log = logging.getLogger(__name__)

HEADER = 0x55
FRAME_LENGTH = 11
TIME, ACC, GYRO, ANGLE, MAG, QUATERNION, REGISTER_REPLY = 0x50, 0x51, 0x52, 0x53, 0x54, 0x59, 0x5F
_VALID_TYPES = frozenset(range(0x50, 0x5C)) | {REGISTER_REPLY}

# Registers (WT901 datasheet register table).
REG_SAVE, REG_RSW, REG_RRATE, REG_BAUD, REG_GYRORANGE, REG_ACCRANGE, REG_READ, REG_KEY = (
    0x00, 0x02, 0x03, 0x04, 0x20, 0x21, 0x27, 0x69,
)  # fmt: skip
UNLOCK_KEY = 0xB588
RSW_BITS = {"time": 0, "acc": 1, "gyro": 2, "angle": 3, "mag": 4, "quaternion": 9}
RATE_CODES = {0.2: 0x01, 0.5: 0x02, 1: 0x03, 2: 0x04, 5: 0x05, 10: 0x06, 20: 0x07, 50: 0x08, 100: 0x09,
              125: 0x0A, 200: 0x0B}  # fmt: skip
BAUD_CODES = {4800: 0x01, 9600: 0x02, 19200: 0x03, 38400: 0x04, 57600: 0x05, 115200: 0x06, 230400: 0x07,
              460800: 0x08, 921600: 0x09}  # fmt: skip
#: Probe order for baud detection: the two factory defaults first.
PROBE_BAUDS = (115200, 9600, 230400, 460800, 921600, 57600, 38400, 19200, 4800)
ACC_FULL_SCALE_G = 16  # the output's scale whatever ACCRANGE is set to (datasheet, vendor SDK)
GYRO_FULL_SCALE_DPS = 2000  # likewise for GYRORANGE


def checksum(frame_head: bytes) -> int:
    """SUM byte: low byte of the sum of bytes 0…9, header and type included."""
    return sum(frame_head) & 0xFF


def build_frame(packet_type: int, values: tuple[int, int, int, int]) -> bytes:
    """An 11-byte output frame (used by tests and simulators)."""
    head = bytes([HEADER, packet_type]) + struct.pack("<4h", *values)
    return head + bytes([checksum(head)])


def command(register: int, value: int) -> bytes:
    """Host -> sensor write: FF AA REG DATAL DATAH (no checksum)."""
    return bytes([0xFF, 0xAA, register & 0xFF, value & 0xFF, (value >> 8) & 0xFF])


UNLOCK = command(REG_KEY, UNLOCK_KEY)
SAVE = command(REG_SAVE, 0x0000)


def rsw_value(outputs: tuple[str, ...] | list[str]) -> int:
    unknown = [o for o in outputs if o not in RSW_BITS]
    if unknown:
        raise DeviceError(f"witmotion: unknown output(s) {unknown} (known: {', '.join(RSW_BITS)})")
    return sum(1 << RSW_BITS[o] for o in outputs)


class WitMotionProtocol(Protocol):
    """Sliding-window parser of the 0x55 stream; one Sample per orientation packet.

    A Sample is emitted when an orientation packet arrives (the quaternion packet once one has been
    seen, else the angle packet), combined with the latest acceleration and gyro packets of the cycle.
    """

    name = "witmotion"
    world_frame = "WitMotion module frame, z up; yaw relative (6-axis) or magnetic (9-axis)"
    acc_frame = AccFrame.SENSOR
    acc_includes_gravity = True

    def __init__(
        self,
        sensor_id: str = "witmotion",
        site: int | None = None,
        acc_range_g: int = 16,
        gyro_range_dps: int = 2000,
        orientation: str = "auto",
    ) -> None:
        super().__init__()
        if acc_range_g != ACC_FULL_SCALE_G:
            raise DeviceError(f"witmotion {sensor_id}: acc_range_g={acc_range_g} is not supported: the module's "
                              f"acceleration output is always scaled to ±{ACC_FULL_SCALE_G} g (datasheet, vendor SDK), "
                              "whatever its range register says; leave the option out")
        if gyro_range_dps != GYRO_FULL_SCALE_DPS:
            raise DeviceError(f"witmotion {sensor_id}: gyro_range_dps={gyro_range_dps} is not supported: the "
                              f"module's rate-of-turn output is always scaled to ±{GYRO_FULL_SCALE_DPS} °/s "
                              "(datasheet, vendor SDK); leave the option out")
        if orientation not in ("auto", "quaternion", "angle"):
            raise DeviceError(f"witmotion {sensor_id}: orientation must be auto, quaternion or angle")
        self.sensor_id = sensor_id
        self.site = site
        self.acc_scale = acc_range_g * STANDARD_GRAVITY / 32768.0
        self.gyro_scale = math.radians(gyro_range_dps) / 32768.0
        self.orientation = orientation
        self._buffer = bytearray()
        self._acc: np.ndarray | None = None
        self._gyro: np.ndarray | None = None
        self._seen_quaternion = orientation == "quaternion"
        self._chip_time: float | None = None
        self._last_device_time = -math.inf
        self._last_arrival: float | None = None
        #: seconds between samples, estimated from arrivals; back-dates samples that arrive in one read
        self.sample_period = 0.01
        self.temperature: float | None = None
        self.register_replies: deque[tuple[int, ...]] = deque(maxlen=16)

    def feed(self, data: bytes, host_time: float) -> list[Sample]:
        buf = self._buffer
        buf.extend(data)
        samples: list[Sample] = []
        i = 0
        n = len(buf)
        while n - i >= 2:
            if buf[i] != HEADER or buf[i + 1] not in _VALID_TYPES:
                i += 1
                self.stats.bytes_skipped += 1
                continue
            if n - i < FRAME_LENGTH:
                break
            frame = bytes(buf[i : i + FRAME_LENGTH])
            if checksum(frame[:10]) != frame[10]:
                self.stats.checksum_errors += 1
                self.stats.bytes_skipped += 1
                i += 1  # 0x55 occurs inside payloads: slide by one and rescan
                continue
            i += FRAME_LENGTH
            sample = self._decode(frame, host_time)
            if sample is not None:
                samples.append(sample)
        if n - i == 1 and buf[i] != HEADER:
            i = n  # a lone trailing byte that is not 0x55 can never start a frame
            self.stats.bytes_skipped += 1
        del buf[:i]
        if samples and self._chip_time is None:
            samples = self._stamp_by_arrival(samples, host_time)
        return samples

    def _stamp_by_arrival(self, samples: list[Sample], host_time: float) -> list[Sample]:
        """No device clock: the newest sample of a read is stamped with its arrival, the earlier ones of
        the same read are back-dated by the (estimated) sample period, as a batched USB read delivers
        several cycles at once (protocol notes §8.3)."""
        n = len(samples)
        if self._last_arrival is not None and host_time > self._last_arrival:
            interval = (host_time - self._last_arrival) / n
            self.sample_period += 0.05 * (min(max(interval, 1 / 250), 5.0) - self.sample_period)
        self._last_arrival = host_time
        out = []
        for k, sample in enumerate(samples):
            t = max(host_time - (n - 1 - k) * self.sample_period, self._last_device_time + 1e-6)
            self._last_device_time = t
            out.append(replace(sample, device_time=t))
        return out

    def _decode(self, frame: bytes, host_time: float) -> Sample | None:
        self.stats.frames += 1
        kind = frame[1]
        values = struct.unpack_from("<4h", frame, 2)
        if kind == ACC:
            self._acc = np.array(values[:3], dtype=np.float64) * self.acc_scale
            self.temperature = values[3] / 100.0
        elif kind == GYRO:
            self._gyro = np.array(values[:3], dtype=np.float64) * self.gyro_scale
        elif kind == TIME:
            self._chip_time = self._decode_time(frame[2:10])
        elif kind == REGISTER_REPLY:
            self.register_replies.append(tuple(v & 0xFFFF for v in values))
        elif kind == QUATERNION and self.orientation != "angle":
            self._seen_quaternion = True
            quat = np.array(values, dtype=np.float64) / 32768.0
            return self._sample(quat, host_time)
        elif kind == ANGLE and not self._seen_quaternion:
            roll, pitch, yaw = (math.radians(v * 180.0 / 32768.0) for v in values[:3])
            if abs(pitch) > math.radians(90.5):  # datasheet range of Pitch(Y) is ±90°
                self.stats.rejected_values += 1
                return None
            return self._sample(zyx_euler_to_quat(yaw, pitch, roll), host_time)
        return None

    def _decode_time(self, payload: bytes) -> float | None:
        yy, mo, dd, hh, mi, ss = payload[:6]
        (ms,) = struct.unpack_from("<H", payload, 6)
        try:
            seconds = calendar.timegm((2000 + yy, mo, dd, hh, mi, ss, 0, 0, 0))
        except (ValueError, OverflowError):
            self.stats.rejected_values += 1
            return None
        if not (1 <= mo <= 12 and 1 <= dd <= 31 and hh < 24 and mi < 60 and ss < 60 and ms < 1000):
            self.stats.rejected_values += 1
            return None
        return seconds + ms / 1000.0

    def _sample(self, quat: np.ndarray, host_time: float) -> Sample | None:
        if self._acc is None:
            return None  # orientation before any acceleration packet: nothing complete yet
        if implausible(quat, self._acc, self._gyro) is not None:
            self.stats.rejected_values += 1
            return None
        quat = quat / np.linalg.norm(quat)
        device_time = host_time  # replaced in feed() when there is no chip clock
        if self._chip_time is not None:
            device_time = max(self._chip_time, self._last_device_time + 1e-6)  # ms resolution, or set back
            self._last_device_time = device_time
        return Sample(
            sensor_id=self.sensor_id,
            site=self.site,
            device_time=device_time,
            host_time=host_time,
            quat=quat,
            acc=self._acc.copy(),
            acc_frame=self.acc_frame,
            acc_includes_gravity=self.acc_includes_gravity,
            gyro=None if self._gyro is None else self._gyro.copy(),
        )


def switch_baud(transport: Transport, baud: int, sensor_id: str) -> None:
    """Reopen a serial transport at a new baud rate (after the device was told to change)."""
    if not hasattr(transport, "baudrate"):
        raise DeviceError(f"witmotion {sensor_id}: transport {transport.address!r} has no baud rate to change")
    transport.close()
    transport.baudrate = baud
    transport.open()


class WitMotionConfigurator:
    """The start-up exchange: unlock → write registers → save, then read back to verify.

    WitMotion sends no acknowledgement for writes, so the configuration is checked by reading register
    RSW back (`FF AA 27 02 00` -> a 0x5F frame with RSW, RRATE, BAUD, …). A device that never answers
    the read (older firmware) is logged as unverified rather than refused.
    """

    def __init__(
        self,
        outputs: tuple[str, ...] = ("acc", "gyro", "angle", "quaternion"),
        rate_hz: float | None = 100,
        baud: int | None = None,
        save: bool = True,
        command_gap: float = 0.1,
        verify_timeout: float = 1.0,
    ) -> None:
        if rate_hz is not None and rate_hz not in RATE_CODES:
            raise DeviceError(f"witmotion: rate {rate_hz} Hz not one of {sorted(RATE_CODES)}")
        if baud is not None and baud not in BAUD_CODES:
            raise DeviceError(f"witmotion: baud {baud} not one of {sorted(BAUD_CODES)}")
        self.rsw = rsw_value(outputs)
        self.rate_code = None if rate_hz is None else RATE_CODES[rate_hz]
        self.baud = baud
        self.save = save
        self.command_gap = command_gap
        self.verify_timeout = verify_timeout
        self.verified: bool | None = None

    def commands(self) -> list[bytes]:
        cmds = [UNLOCK, command(REG_RSW, self.rsw)]
        if self.rate_code is not None:
            cmds.append(command(REG_RRATE, self.rate_code))
        if self.baud is not None:
            cmds.append(command(REG_BAUD, BAUD_CODES[self.baud]))
        if self.save:
            cmds.append(SAVE)
        return cmds

    def run(self, transport: Transport, protocol: WitMotionProtocol) -> None:
        for cmd in self.commands():
            transport.write(cmd)
            time.sleep(self.command_gap)  # the official SDK waits ~100 ms between steps
        if self.baud is not None:
            switch_baud(transport, self.baud, protocol.sensor_id)
        self.verified = self._verify(transport, protocol)

    def _verify(self, transport: Transport, protocol: WitMotionProtocol) -> bool:
        protocol.register_replies.clear()
        transport.write(command(REG_READ, REG_RSW))
        deadline = time.monotonic() + self.verify_timeout
        while time.monotonic() < deadline:
            data = transport.read(0.05)
            if data:
                protocol.feed(data, time.monotonic())
            if protocol.register_replies:
                rsw, rrate = protocol.register_replies[-1][:2]
                if rsw != self.rsw or (self.rate_code is not None and rrate != self.rate_code):
                    raise DeviceError(
                        f"witmotion {protocol.sensor_id}: configuration not accepted "
                        f"(RSW reads 0x{rsw:04X}, wanted 0x{self.rsw:04X}; RRATE reads 0x{rrate:02X})"
                    )
                return True
        log.warning("witmotion %s: no reply to the register read; configuration unverified", protocol.sensor_id)
        return False


@dataclass
class WitMotionDevice(SensorStreamDevice):
    """A WitMotion port: optional configuration at open, then the 0x55 stream."""

    configurator: WitMotionConfigurator | None = None
    #: `@auto`: find the baud rate at every open (not when the spec is parsed), so that a port that is not
    #: plugged in yet, or held by another program, goes through the reader's wait and retry like any other.
    auto_baud: bool = False

    def open(self) -> None:
        if self.auto_baud:
            self.transport.baudrate = detect_baud(self.transport.port_name)
        super().open()
        if self.configurator is not None:
            assert isinstance(self.protocol, WitMotionProtocol)
            try:
                self.configurator.run(self.transport, self.protocol)
            except Exception:
                self.close()
                raise


def count_frames(data: bytes) -> int:
    """How many valid 0x55 frames a byte sample holds (baud probing, discovery)."""
    probe = WitMotionProtocol(orientation="auto")
    probe.feed(data, 0.0)
    return probe.stats.frames


def detect_baud(
    path: str,
    candidates: tuple[int, ...] = PROBE_BAUDS,
    listen_seconds: float = 0.4,
    min_frames: int = 3,
) -> int:
    """Find the baud rate a WitMotion port talks at: listen at each rate for valid checksummed frames.

    The device cannot report its baud; at the wrong rate the bytes never pass the checksum.
    Needs an output rate of at least a few Hz (default 10 Hz is fine; 0.2 Hz is not).
    """
    for baud in candidates:
        transport = serial_transport(path, baud)
        transport.open()
        try:
            data = bytearray()
            deadline = time.monotonic() + listen_seconds
            while time.monotonic() < deadline:
                data += transport.read(0.05)
        finally:
            transport.close()
        if count_frames(bytes(data)) >= min_frames:
            log.info("witmotion %s: detected %d baud", path, baud)
            return baud
    raise DeviceError(f"witmotion {path}: no valid frames at any of {', '.join(map(str, candidates))} baud")


def open_witmotion(address: str, **options: Any) -> WitMotionDevice:
    """Spec `witmotion:/dev/ttyUSB3@115200` (or `@auto` to detect the baud; default 9600).

    Options: site, sensor_id, orientation (auto|quaternion|
    angle), configure (False), outputs, rate_hz (100), set_baud (new baud written to the device),
    save (True), command_gap (0.1 s).
    """
    path, baud = split_serial_address(address, 9600)
    what = f"witmotion:{address}"
    site = resolve_site(options.pop("site", None), what)
    sensor_id = str(options.pop("sensor_id", None) or path)
    protocol = WitMotionProtocol(
        sensor_id=sensor_id,
        site=site,
        acc_range_g=int(options.pop("acc_range_g", 16)),
        gyro_range_dps=int(options.pop("gyro_range_dps", 2000)),
        orientation=str(options.pop("orientation", "auto")),
    )
    configurator = None
    if options.pop("configure", False):
        configurator = WitMotionConfigurator(
            outputs=tuple(options.pop("outputs", ("acc", "gyro", "angle", "quaternion"))),
            rate_hz=options.pop("rate_hz", 100),
            baud=options.pop("set_baud", None),
            save=bool(options.pop("save", True)),
            command_gap=float(options.pop("command_gap", 0.1)),
        )
    reject_unknown_options(what, options)
    if configurator is not None and configurator.rate_code is not None:
        rates = {code: hz for hz, code in RATE_CODES.items()}
        protocol.sample_period = 1.0 / rates[configurator.rate_code]
    return WitMotionDevice(
        transport=serial_transport(path, 9600 if baud == "auto" else int(baud)),  # auto: detected at open
        protocol=protocol,
        name=f"witmotion:{path}",
        configurator=configurator,
        auto_baud=baud == "auto",
    )
