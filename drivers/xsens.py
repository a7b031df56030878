"""Xsens MTi over serial: the Xbus low-level protocol and MTData2 measurement messages.

Message: FA | BID | MID | LEN | DATA | CS, LEN = 0xFF selects a 2-byte big-endian extended length;
the checksum makes the sum of every byte after the preamble ≡ 0 (mod 256). A command MID m is
acknowledged with m + 1; MID 0x42 carries an error code. At open the driver sends GoToConfig →
SetOutputConfiguration → GoToMeasurement and checks every acknowledgement. MTData2 payloads are
(XDI u16, SIZE u8, DATA) items parsed by SIZE, so unknown items are skipped; the XDI precision bits
select float32, fixed 12.20, fixed 16.32 or float64. Facts: ../shared/notes/protocols.md §2 (MT0101P,
MT0605P).

Frames and sign conventions:
* Orientation: the MTi local frame L, requested as ENU (x east, y north, z up); NED/NWU outputs are
  rotated to ENU on reading. Quaternion q0..q3 = w, x, y, z.
* Acceleration (default): XDI 0x4020, sensor frame, gravity included (+9.8 on z lying flat) ->
  AccFrame.SENSOR, acc_includes_gravity=True. With `free_acceleration=True`: XDI 0x4030, gravity
  removed, in frame L -> AccFrame.WORLD, acc_includes_gravity=False.
* Device clock: SampleTimeFine (u32, 10 kHz on MTi, wraps at 2**32), else PacketCounter (u16) · period.
* Quality: the StatusWord (XDI 0xE020, requested with every message) goes into `Sample.flags`: bit 1
  clear (orientation filter not valid) -> SampleFlag.FILTER_INVALID, any accelerometer/gyroscope clipping
  bit (8-13) or the clipping indication (19) -> SampleFlag.CLIPPED.
* A device streaming outputs the driver cannot use (Euler angles, a rotation matrix, a quaternion with no
  acceleration) is named in one warning (`diagnosis`), not left silent.
"""

from __future__ import annotations

import logging
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from prosip.drivers.base import Protocol, ProtocolStats, Transport
from prosip.drivers.clock import DeviceClock
from prosip.drivers.sensor_common import (
    SensorStreamDevice,
    implausible,
    reject_unknown_options,
    resolve_site,
    serial_transport,
    split_serial_address,
)
from prosip.errors import DeviceError
from prosip.rotations import matrix_to_quat, quat_multiply
from prosip.types import AccFrame, Sample, SampleFlag

log = logging.getLogger(__name__)

PREAMBLE = 0xFA
MASTER_BID = 0xFF
MAX_DATA_LENGTH = 2048  # the Xbus extended length tops out at 2048 data bytes

# Message ids (host -> device; the acknowledgement is MID + 1).
GO_TO_CONFIG, GO_TO_MEASUREMENT, SET_OUTPUT_CONFIGURATION = 0x30, 0x10, 0xC0
REQ_DID, REQ_PRODUCT_CODE, RESET, BAUDRATE, RESET_ORIENTATION = 0x00, 0x1C, 0x40, 0x18, 0xA4
MTDATA2, ERROR, WAKEUP = 0x36, 0x42, 0x3E

ERROR_NAMES = {
    0x03: "invalid period",
    0x04: "invalid message",
    0x1E: "timer overflow",
    0x20: "invalid baud rate",
    0x21: "invalid parameter",
    0x28: "device error",
    0x30: "timer overflow",
}

# Data identifiers (type part, XDI & 0xFFF0).
PACKET_COUNTER, SAMPLE_TIME_FINE, QUATERNION = 0x1020, 0x1060, 0x2010
ACCELERATION, FREE_ACCELERATION, RATE_OF_TURN, STATUS_WORD = 0x4020, 0x4030, 0x8020, 0xE020
ROTATION_MATRIX, EULER_ANGLES = 0x2020, 0x2030
STATUS_FILTER_VALID = 1 << 1
STATUS_CLIPPING = 0b111111 << 8 | 1 << 19  # accelerometer x/y/z, gyroscope x/y/z clipping; clipping indication
#: Output items by name, for the line that says what an MTi sends that the driver cannot use.
ITEM_NAMES = {QUATERNION: "Quaternion", ROTATION_MATRIX: "RotationMatrix", EULER_ANGLES: "EulerAngles",
              ACCELERATION: "Acceleration", FREE_ACCELERATION: "FreeAcceleration", RATE_OF_TURN: "RateOfTurn",
              STATUS_WORD: "StatusWord", PACKET_COUNTER: "PacketCounter", SAMPLE_TIME_FINE: "SampleTimeFine"}
#: Measurement messages without a usable sample before the output configuration is named as the problem.
UNUSABLE_AFTER = 10


def status_flags(status: int) -> int:
    """StatusWord -> SampleFlag bits."""
    flags = 0
    if not status & STATUS_FILTER_VALID:
        flags |= SampleFlag.FILTER_INVALID
    if status & STATUS_CLIPPING:
        flags |= SampleFlag.CLIPPED
    return flags
EVERY_MESSAGE = 0xFFFF  # output rate meaning "with every message"
SAMPLE_TIME_FINE_HZ = 10_000.0

PRECISIONS = {"float32": 0, "fp1220": 1, "fp1632": 2, "float64": 3}
_BYTES_PER_VALUE = {0: 4, 1: 4, 2: 6, 3: 8}
COORDINATES = {0x0: "ENU", 0x4: "NED", 0x8: "NWU"}
# Rotation taking vectors from the named local frame to ENU.
_TO_ENU = {
    0x4: np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]),  # NED -> ENU
    0x8: np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]),  # NWU -> ENU
}
_TO_ENU_QUAT = {k: matrix_to_quat(m) for k, m in _TO_ENU.items()}


def build_message(mid: int, data: bytes = b"", bid: int = MASTER_BID) -> bytes:
    """One Xbus message with the right (standard or extended, big-endian) length and checksum."""
    if len(data) > MAX_DATA_LENGTH:
        raise ValueError(f"Xbus message data of {len(data)} bytes exceeds {MAX_DATA_LENGTH}")
    if len(data) < 0xFF:
        body = bytes([bid, mid, len(data)]) + data
    else:
        body = bytes([bid, mid, 0xFF]) + struct.pack(">H", len(data)) + data
    return bytes([PREAMBLE]) + body + bytes([(-sum(body)) & 0xFF])


@dataclass(frozen=True)
class XbusMessage:
    bid: int
    mid: int
    data: bytes


class XbusFramer:
    """Byte stream -> Xbus messages; resynchronises on the preamble after any bad frame."""

    def __init__(self, stats: ProtocolStats, bid: int = MASTER_BID) -> None:
        self.stats = stats
        self.bid = bid
        self._buffer = bytearray()

    def feed(self, data: bytes) -> list[XbusMessage]:
        buf = self._buffer
        buf.extend(data)
        messages: list[XbusMessage] = []
        i, n = 0, len(buf)
        while i < n:
            if buf[i] != PREAMBLE:
                i += 1
                self.stats.bytes_skipped += 1
                continue
            if n - i < 4:
                break
            if buf[i + 1] != self.bid:
                self.stats.framing_errors += 1
                self.stats.bytes_skipped += 1
                i += 1
                continue
            length, header = buf[i + 3], 4
            if length == 0xFF:
                if n - i < 6:
                    break
                length, header = (buf[i + 4] << 8) | buf[i + 5], 6
                if length > MAX_DATA_LENGTH:
                    self.stats.framing_errors += 1
                    self.stats.bytes_skipped += 1
                    i += 1
                    continue
            total = header + length + 1
            if n - i < total:
                # Still incomplete. If a complete, checksummed message starts later in the buffer, this
                # preamble was garbage claiming a long length: skip to it now instead of stalling the stream.
                j = self._next_complete(buf, i + 1, n)
                if j is None:
                    break
                self.stats.framing_errors += 1
                self.stats.bytes_skipped += j - i
                i = j
                continue
            if sum(buf[i + 1 : i + total]) & 0xFF:
                self.stats.checksum_errors += 1
                self.stats.bytes_skipped += 1
                i += 1
                continue
            messages.append(XbusMessage(buf[i + 1], buf[i + 2], bytes(buf[i + header : i + header + length])))
            i += total
        del buf[:i]
        return messages

    def _next_complete(self, buf: bytearray, start: int, n: int) -> int | None:
        """Offset of the first complete message with a valid checksum at or after start, if any."""
        j = buf.find(PREAMBLE, start, n)
        while j >= 0 and n - j >= 5:
            if buf[j + 1] == self.bid:
                length, header = buf[j + 3], 4
                if length == 0xFF and n - j >= 6:
                    length, header = (buf[j + 4] << 8) | buf[j + 5], 6
                total = header + length + 1
                if (
                    (buf[j + 3] != 0xFF or n - j >= 6)
                    and length <= MAX_DATA_LENGTH
                    and n - j >= total
                    and not sum(buf[j + 1 : j + total]) & 0xFF
                ):
                    return j
            j = buf.find(PREAMBLE, j + 1, n)
        return None


def decode_values(data: bytes, precision: int, count: int) -> list[float] | None:
    """`count` numbers in the XDI precision format, or None when SIZE does not fit that format."""
    width = _BYTES_PER_VALUE[precision]
    if len(data) != width * count:
        return None
    if precision == 0:
        return list(struct.unpack(f">{count}f", data))
    if precision == 3:
        return list(struct.unpack(f">{count}d", data))
    if precision == 1:
        return [v / (1 << 20) for v in struct.unpack(f">{count}i", data)]
    out = []
    for k in range(count):  # 16.32: unsigned 32-bit fraction first, then the signed 16-bit integer part
        frac, integer = struct.unpack_from(">Ih", data, 6 * k)
        out.append(integer + frac / 2**32)
    return out


def encode_values(values: list[float], precision: int) -> bytes:
    """Inverse of decode_values (tests and simulators)."""
    if precision == 0:
        return struct.pack(f">{len(values)}f", *values)
    if precision == 3:
        return struct.pack(f">{len(values)}d", *values)
    if precision == 1:
        return struct.pack(f">{len(values)}i", *(round(v * (1 << 20)) for v in values))
    out = b""
    for v in values:
        fixed = round(v * 2**32)
        out += struct.pack(">Ih", fixed & 0xFFFFFFFF, fixed >> 32)
    return out


def mtdata2_item(xdi: int, data: bytes) -> bytes:
    return struct.pack(">HB", xdi, len(data)) + data


def output_configuration(rate_hz: int, free_acceleration: bool, precision: int) -> list[tuple[int, int]]:
    """(XDI, rate) pairs for SetOutputConfiguration: counters with every message, the rest at rate_hz."""
    acc = FREE_ACCELERATION if free_acceleration else ACCELERATION
    return [
        (PACKET_COUNTER, EVERY_MESSAGE),
        (SAMPLE_TIME_FINE, EVERY_MESSAGE),
        (QUATERNION | precision, rate_hz),  # coordinate bits 0 = ENU
        (acc | precision, rate_hz),
        (RATE_OF_TURN | precision, rate_hz),
        (STATUS_WORD, EVERY_MESSAGE),
    ]


def encode_output_configuration(config: list[tuple[int, int]]) -> bytes:
    return b"".join(struct.pack(">HH", xdi, rate) for xdi, rate in config)


def decode_output_configuration(data: bytes) -> list[tuple[int, int]]:
    return [struct.unpack_from(">HH", data, k) for k in range(0, len(data) - len(data) % 4, 4)]


class XsensProtocol(Protocol):
    """MTData2 -> Samples; the start-up exchange configures the outputs and checks the acknowledgements."""

    name = "xsens"
    world_frame = "ENU (x east, y north, z up); heading from the magnetometer or relative (VRU)"

    def __init__(
        self,
        sensor_id: str = "xsens",
        site: int | None = None,
        rate_hz: int = 100,
        free_acceleration: bool = False,
        precision: str = "float32",
        configure: bool = True,
        ack_timeout: float = 1.0,
        retries: int = 3,
    ) -> None:
        super().__init__()
        if precision not in PRECISIONS:
            raise DeviceError(f"xsens {sensor_id}: precision {precision!r} not one of {', '.join(PRECISIONS)}")
        if not 1 <= rate_hz <= 2000:
            raise DeviceError(f"xsens {sensor_id}: rate_hz {rate_hz} out of range 1..2000")
        self.sensor_id = sensor_id
        self.site = site
        self.rate_hz = rate_hz
        self.free_acceleration = free_acceleration
        self.acc_frame = AccFrame.WORLD if free_acceleration else AccFrame.SENSOR
        self.acc_includes_gravity = not free_acceleration
        self.precision = PRECISIONS[precision]
        self.configure = configure
        self.ack_timeout = ack_timeout
        self.retries = retries
        self.framer = XbusFramer(self.stats)
        self._sample_clock = DeviceClock(bits=32, tick_seconds=1.0 / SAMPLE_TIME_FINE_HZ)
        self._counter_clock = DeviceClock(bits=16, tick_seconds=1.0 / rate_hz)
        self._last_counter: int | None = None
        self.missed_samples = 0
        self.device_errors: list[str] = []
        self.accepted_configuration: list[tuple[int, int]] = []
        self._last_device_time = -np.inf
        self.flagged = {"filter_invalid": 0, "clipped": 0}  # samples the StatusWord marked
        self.unusable_messages = 0  # measurement messages in a row without quaternion + acceleration
        self._unusable_items: set[int] = set()
        self._unusable_told = False

    # --- start-up exchange -----------------------------------------------------------------------
    def start(self, transport: Transport) -> None:
        if not self.configure:
            return
        self.request(transport, GO_TO_CONFIG, retries=self.retries)
        wanted = output_configuration(self.rate_hz, self.free_acceleration, self.precision)
        reply = self.request(transport, SET_OUTPUT_CONFIGURATION, encode_output_configuration(wanted))
        self.accepted_configuration = decode_output_configuration(reply.data) if reply.data else wanted
        accepted = {xdi & 0xFFF0 for xdi, _ in self.accepted_configuration}
        missing = [f"0x{xdi:04X}" for xdi, _ in wanted if xdi & 0xFFF0 not in accepted]
        essential = {QUATERNION, FREE_ACCELERATION if self.free_acceleration else ACCELERATION}
        if essential - accepted:
            raise DeviceError(f"xsens {self.sensor_id}: device refused the output configuration ({', '.join(missing)})")
        if missing:
            log.warning("xsens %s: device dropped outputs %s", self.sensor_id, ", ".join(missing))
        self.request(transport, GO_TO_MEASUREMENT)

    def request(self, transport: Transport, mid: int, data: bytes = b"", retries: int = 1) -> XbusMessage:
        """Send one command and wait for its acknowledgement (MID + 1); a 0x42 error raises DeviceError."""
        for _attempt in range(max(1, retries)):
            transport.write(build_message(mid, data))
            deadline = time.monotonic() + self.ack_timeout
            while time.monotonic() < deadline:
                chunk = transport.read(min(0.05, max(deadline - time.monotonic(), 0.0)))
                for message in self.framer.feed(chunk) if chunk else []:
                    if message.mid == ((mid + 1) & 0xFF):
                        return message
                    if message.mid == ERROR:
                        code = message.data[0] if message.data else -1
                        name = ERROR_NAMES.get(code, "unknown error")
                        raise DeviceError(
                            f"xsens {self.sensor_id}: command 0x{mid:02X} answered with error 0x{code:02X} ({name})"
                        )
                    # Anything else (MTData2 still streaming before GoToConfig takes effect) is dropped.
        raise DeviceError(
            f"xsens {self.sensor_id}: no acknowledgement to command 0x{mid:02X} within {self.ack_timeout:g} s"
            f" ({max(1, retries)} attempt(s)); check port, baud rate and that the device is an MTi"
        )

    # --- measurement ------------------------------------------------------------------------------
    def feed(self, data: bytes, host_time: float) -> list[Sample]:
        samples: list[Sample] = []
        for message in self.framer.feed(data):
            if message.mid == MTDATA2:
                sample = self.decode_mtdata2(message.data, host_time)
                if sample is not None:
                    samples.append(sample)
            elif message.mid == ERROR:
                code = message.data[0] if message.data else -1
                self.device_errors.append(f"0x{code:02X} {ERROR_NAMES.get(code, 'unknown error')}")
                del self.device_errors[:-10]
        return samples

    def decode_mtdata2(self, payload: bytes, host_time: float) -> Sample | None:
        self.stats.frames += 1
        quat = acc = gyro = None
        counter = sample_time = status = None
        kinds: set[int] = set()
        pos, end = 0, len(payload)
        while pos < end:
            if end - pos < 3:
                self.stats.framing_errors += 1
                return None
            xdi, size = struct.unpack_from(">HB", payload, pos)
            data = payload[pos + 3 : pos + 3 + size]
            pos += 3 + size
            if len(data) != size:
                self.stats.framing_errors += 1
                return None
            kind, precision, coords = xdi & 0xFFF0, xdi & 0x0003, xdi & 0x000C
            kinds.add(kind)
            if kind == PACKET_COUNTER and size == 2:
                (counter,) = struct.unpack(">H", data)
            elif kind == SAMPLE_TIME_FINE and size == 4:
                (sample_time,) = struct.unpack(">I", data)
            elif kind == STATUS_WORD and size == 4:
                (status,) = struct.unpack(">I", data)
            elif kind == QUATERNION:
                values = self._values(data, precision, 4)
                if values is not None:
                    quat = np.array(values)
                    if coords in _TO_ENU_QUAT:
                        quat = quat_multiply(_TO_ENU_QUAT[coords], quat)
            elif kind == (FREE_ACCELERATION if self.free_acceleration else ACCELERATION):
                values = self._values(data, precision, 3)
                if values is not None:
                    acc = np.array(values)
                    if self.free_acceleration and coords in _TO_ENU:
                        acc = _TO_ENU[coords] @ acc
            elif kind == RATE_OF_TURN:
                values = self._values(data, precision, 3)
                if values is not None:
                    gyro = np.array(values)
            # Any other item (temperature, …) is skipped by its SIZE.
        if quat is None or acc is None:  # counters-only messages when rates differ are normal; a run of them is not
            self.unusable_messages += 1
            self._unusable_items |= kinds
            return None
        self.unusable_messages = 0
        self._unusable_items.clear()
        if implausible(quat, acc, gyro, quat_tolerance=0.01) is not None:
            self.stats.rejected_values += 1
            return None
        flags = status_flags(status) if status is not None else 0
        if flags & SampleFlag.FILTER_INVALID:
            self.flagged["filter_invalid"] += 1
        if flags & SampleFlag.CLIPPED:
            self.flagged["clipped"] += 1
        return Sample(
            sensor_id=self.sensor_id,
            site=self.site,
            device_time=self._device_time(counter, sample_time, host_time),
            host_time=host_time,
            quat=quat / np.linalg.norm(quat),
            acc=acc,
            acc_frame=self.acc_frame,
            acc_includes_gravity=self.acc_includes_gravity,
            gyro=gyro,
            flags=flags,
        )

    def diagnosis(self) -> str | None:
        """One line, once, when the MTi keeps sending measurements the driver cannot turn into samples."""
        if self._unusable_told or self.unusable_messages < UNUSABLE_AFTER:
            return None
        self._unusable_told = True
        sent = sorted(self._unusable_items)
        names = ", ".join(f"{ITEM_NAMES.get(k, 'item')} 0x{k:04X}" for k in sent) or "no data items"
        acc = FREE_ACCELERATION if self.free_acceleration else ACCELERATION
        lacking = [f"{ITEM_NAMES[k]} 0x{k:04X}" for k in (QUATERNION, acc) if k not in self._unusable_items]
        fix = ("let prosipd configure it (drop configure=false)" if not self.configure
               else "check the output configuration in MT Manager")
        return (f"xsens {self.sensor_id}: {self.unusable_messages} measurement messages without a usable sample: the "
                f"MTi sends {names} but not {' and '.join(lacking)}, which the driver needs; {fix}")

    def _values(self, data: bytes, precision: int, count: int) -> list[float] | None:
        values = decode_values(data, precision, count)
        if values is None:  # SIZE disagrees with the precision bits: trust SIZE, drop the item
            self.stats.framing_errors += 1
        return values

    def _device_time(self, counter: int | None, sample_time: int | None, host_time: float) -> float:
        if counter is not None:
            if self._last_counter is not None:
                self.missed_samples += (counter - self._last_counter - 1) % 65536
            self._last_counter = counter
        if sample_time is not None:
            t = self._sample_clock.seconds(sample_time, host_time)
        elif counter is not None:
            t = self._counter_clock.seconds(counter, host_time)
        else:
            t = host_time
        if t <= self._last_device_time:
            t = self._last_device_time + 1e-6
        self._last_device_time = t
        return t

    def status_extra(self) -> dict[str, Any]:
        info: dict[str, Any] = {"missed_samples": self.missed_samples, **self.flagged,
                                "unusable_messages": self.unusable_messages}
        if self.device_errors:
            info["device_errors"] = list(self.device_errors)
        return info


def open_xsens(address: str, **options: Any) -> SensorStreamDevice:
    """Spec `xsens:/dev/ttyUSB0` (115200 baud unless `@baud`). Options: site, sensor_id, rate_hz (100),
    free_acceleration (False), precision (float32|fp1220|fp1632|float64), configure (True),
    ack_timeout (1 s)."""
    path, baud = split_serial_address(address, 115200)
    what = f"xsens:{address}"
    if baud == "auto":
        raise DeviceError(f"{what}: baud detection is not supported for Xsens; give @baud (default 115200)")
    site = resolve_site(options.pop("site", None), what)
    protocol = XsensProtocol(
        sensor_id=str(options.pop("sensor_id", None) or path),
        site=site,
        rate_hz=int(options.pop("rate_hz", 100)),
        free_acceleration=bool(options.pop("free_acceleration", False)),
        precision=str(options.pop("precision", "float32")),
        configure=bool(options.pop("configure", True)),
        ack_timeout=float(options.pop("ack_timeout", 1.0)),
    )
    reject_unknown_options(what, options)
    return SensorStreamDevice(transport=serial_transport(path, int(baud)), protocol=protocol, name=f"xsens:{path}")
