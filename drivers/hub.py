"""The prosip hub protocol: one microcontroller reads all six IMUs and streams them in COBS frames.

The byte layout is specified in docs/HUB_PROTOCOL.md (the firmware author's reference); this module is
its Python reference: `encode_frame` (used by tests and prosip-hub-sim) and `HubProtocol`, the decoder
that never raises on bad bytes, counts what it rejects and resynchronises at the next 0x00 delimiter.
"""

from __future__ import annotations

import math
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from cobs import cobs

from prosip.drivers.base import Protocol, ProtocolStats, StreamDevice
from prosip.drivers.transports import SerialTransport, UsbBulkTransport
from prosip.skeleton import NUM_SENSORS
from prosip.types import AccFrame, Sample

PROTOCOL_VERSION = 1
MSG_IMU_FRAME = 0x01
MSG_TEXT = 0x7F  # UTF-8 log line from the firmware (ignored by the decoder, kept in `last_text`)

FORMAT_F32 = 0
FORMAT_I16 = 1
FLAG_GYRO = 0x01

MAX_SLOTS = 8
DELIMITER = b"\x00"

#: int16 scalings (value = raw / scale): quaternion Q14, acceleration 1/256 m/s², gyro 1/512 rad/s.
QUAT_SCALE = 16384.0
ACC_SCALE = 256.0
GYRO_SCALE = 512.0

#: Plausibility limits: a record outside them is rejected (and counted), the rest of the frame kept.
QUAT_NORM_TOLERANCE = 0.1  # | |q| - 1 | above this is not a unit quaternion
ACC_LIMIT = 160.0  # m/s² per axis (≈ 16 g, the largest common accelerometer range)
GYRO_LIMIT = 70.0  # rad/s per axis (≈ 4000 °/s)

_I16_SCALES = (QUAT_SCALE,) * 4 + (ACC_SCALE,) * 3 + (GYRO_SCALE,) * 3
_HEADER = struct.Struct("<BBHIBBBB")  # version, type, seq, t_us, slot_count, valid_mask, format, flags
_CRC = struct.Struct("<I")
_MAX_FRAME = _HEADER.size + MAX_SLOTS * 40 + _CRC.size
#: Longest COBS-encoded frame (one overhead byte per 254) — longer runs without a delimiter are garbage.
MAX_ENCODED = _MAX_FRAME + _MAX_FRAME // 254 + 2


def _record_struct(fmt: int, gyro: bool) -> struct.Struct:
    n = 10 if gyro else 7
    return struct.Struct("<" + ("f" if fmt == FORMAT_F32 else "h") * n)


@dataclass(frozen=True)
class HubReading:
    """One slot of one hub frame (what the firmware measured), used by the encoder."""

    quat: Sequence[float]  # w, x, y, z: R_IS, sensor -> the sensor's world frame
    acc: Sequence[float]  # specific force in the sensor frame, m/s² (+9.81 up when still)
    gyro: Sequence[float] | None = None  # rad/s, sensor frame


def crc32(data: bytes) -> int:
    """CRC-32/ISO-HDLC (zlib): poly 0x04C11DB7 reflected, init and xorout 0xFFFFFFFF; b"123456789" -> 0xCBF43926."""
    return zlib.crc32(data) & 0xFFFFFFFF


def _quantise(values: np.ndarray, scale: float) -> np.ndarray:
    return np.clip(np.round(values * scale), -32768, 32767).astype(np.int64)


def encode_payload(
    seq: int,
    t_us: int,
    readings: Sequence[HubReading | None],
    fmt: int = FORMAT_F32,
    gyro: bool = False,
    version: int = PROTOCOL_VERSION,
) -> bytes:
    """The unencoded frame (header + records + CRC); `None` readings are sent as zeros with their valid bit clear."""
    if not 1 <= len(readings) <= MAX_SLOTS:
        raise ValueError(f"a hub frame carries 1..{MAX_SLOTS} slots, got {len(readings)}")
    if fmt not in (FORMAT_F32, FORMAT_I16):
        raise ValueError(f"unknown sample format {fmt}")
    record = _record_struct(fmt, gyro)
    mask = 0
    body = bytearray()
    for slot, r in enumerate(readings):
        if r is None:
            values = np.zeros(record.size // (4 if fmt == FORMAT_F32 else 2))
        else:
            mask |= 1 << slot
            parts = [np.asarray(r.quat, float), np.asarray(r.acc, float)]
            if gyro:
                parts.append(np.zeros(3) if r.gyro is None else np.asarray(r.gyro, float))
            values = np.concatenate(parts)
        if fmt == FORMAT_I16:
            scales = [QUAT_SCALE] * 4 + [ACC_SCALE] * 3 + ([GYRO_SCALE] * 3 if gyro else [])
            body += record.pack(*(int(v) for v in (_quantise(values, np.array(scales)))))
        else:
            body += record.pack(*(float(v) for v in values))
    flags = FLAG_GYRO if gyro else 0
    head = _HEADER.pack(version, MSG_IMU_FRAME, seq & 0xFFFF, t_us & 0xFFFFFFFF, len(readings), mask, fmt, flags)
    frame = head + bytes(body)
    return frame + _CRC.pack(crc32(frame))


def encode_message(payload: bytes) -> bytes:
    """COBS-encode one payload and delimit it: 0x00 | COBS(payload) | 0x00 (the leading 0x00 is optional)."""
    return DELIMITER + cobs.encode(payload) + DELIMITER


def encode_frame(
    seq: int,
    t_us: int,
    readings: Sequence[HubReading | None],
    fmt: int = FORMAT_F32,
    gyro: bool = False,
) -> bytes:
    """Bytes of one IMU frame on the wire, exactly as the firmware sends them."""
    return encode_message(encode_payload(seq, t_us, readings, fmt, gyro))


def encode_text(text: str) -> bytes:
    """A firmware log line (message type 0x7F)."""
    head = bytes([PROTOCOL_VERSION, MSG_TEXT])
    frame = head + text.encode("utf-8")
    return encode_message(frame + _CRC.pack(crc32(frame)))


@dataclass
class HubStats(ProtocolStats):
    """ProtocolStats plus what only a sequenced, timestamped hub can tell."""

    dropped_frames: int = 0  # gaps in the sequence number
    clock_resets: int = 0  # device timestamp went backwards (hub rebooted)
    unknown_messages: int = 0
    text_messages: int = 0


class HubProtocol(Protocol):
    """Decoder for the hub byte stream. Samples are "hub:<slot>" with site = slot (canonical order)."""

    name = "hub"

    def __init__(self, sensor_prefix: str = "hub") -> None:
        super().__init__()
        self.stats = HubStats()
        self.sensor_prefix = sensor_prefix
        self._sensor_ids = [f"{sensor_prefix}:{slot}" for slot in range(MAX_SLOTS)]
        self.last_text = ""
        self._buffer = bytearray()
        self._last_seq: int | None = None
        self._last_t_us: int | None = None
        self._device_us = 0  # unwrapped device time, microseconds
        self._last_host: float | None = None  # host arrival of the last frame (bridges hub reboots)

    def feed(self, data: bytes, host_time: float) -> list[Sample]:
        self._buffer += data
        samples: list[Sample] = []
        while True:
            end = self._buffer.find(0)
            if end < 0:
                if len(self._buffer) > MAX_ENCODED:  # no delimiter for too long: garbage, drop it
                    self.stats.framing_errors += 1
                    self.stats.bytes_skipped += len(self._buffer)
                    self._buffer.clear()
                return samples
            chunk = bytes(self._buffer[:end])
            del self._buffer[: end + 1]
            if chunk:
                samples.extend(self._frame(chunk, host_time))

    # --- one delimited chunk -----------------------------------------------------------------------
    def _reject(self, chunk: bytes, counter: str) -> list[Sample]:
        setattr(self.stats, counter, getattr(self.stats, counter) + 1)
        self.stats.bytes_skipped += len(chunk) + 1
        return []

    def _frame(self, chunk: bytes, host_time: float) -> list[Sample]:
        if len(chunk) > MAX_ENCODED:
            return self._reject(chunk, "framing_errors")
        try:
            frame = cobs.decode(chunk)
        except cobs.DecodeError:
            return self._reject(chunk, "framing_errors")
        if len(frame) < 2 + _CRC.size:
            return self._reject(chunk, "framing_errors")
        body, (crc,) = frame[: -_CRC.size], _CRC.unpack(frame[-_CRC.size :])
        if crc32(body) != crc:
            return self._reject(chunk, "checksum_errors")
        version, msg_type = body[0], body[1]
        if version != PROTOCOL_VERSION:
            return self._reject(chunk, "framing_errors")
        if msg_type == MSG_TEXT:
            self.stats.text_messages += 1
            self.last_text = body[2:].decode("utf-8", errors="replace")
            return []
        if msg_type != MSG_IMU_FRAME:
            self.stats.unknown_messages += 1
            return []
        return self._imu_frame(body, chunk, host_time)

    def _imu_frame(self, body: bytes, chunk: bytes, host_time: float) -> list[Sample]:
        if len(body) < _HEADER.size:
            return self._reject(chunk, "framing_errors")
        _, _, seq, t_us, slots, mask, fmt, flags = _HEADER.unpack_from(body)
        if fmt not in (FORMAT_F32, FORMAT_I16) or not 1 <= slots <= MAX_SLOTS or flags & ~FLAG_GYRO:
            return self._reject(chunk, "framing_errors")
        has_gyro = bool(flags & FLAG_GYRO)
        record = _record_struct(fmt, has_gyro)
        if len(body) != _HEADER.size + slots * record.size:
            return self._reject(chunk, "framing_errors")
        self.stats.frames += 1
        device_time = self._unwrap(seq, t_us, host_time)
        # one record at a time on Python floats: for six records that is a fraction of what the same checks
        # cost as numpy calls on small arrays (this runs in the reader thread for every frame)
        n = len(record.format) - 1
        values = struct.unpack_from(f"<{slots * n}{'f' if fmt == FORMAT_F32 else 'h'}", body, _HEADER.size)
        scales = _I16_SCALES if fmt == FORMAT_I16 else None
        samples = []
        for slot in range(slots):
            if not mask & (1 << slot):
                continue
            v = values[slot * n : (slot + 1) * n]
            if scales is not None:
                v = tuple(x / scale for x, scale in zip(v, scales, strict=False))
            w, x, y, z = v[0], v[1], v[2], v[3]
            norm = math.sqrt(w * w + x * x + y * y + z * z) if all(map(math.isfinite, v)) else math.nan
            if not (abs(norm - 1.0) <= QUAT_NORM_TOLERANCE and max(abs(v[4]), abs(v[5]), abs(v[6])) <= ACC_LIMIT
                    and (not has_gyro or max(abs(v[7]), abs(v[8]), abs(v[9])) <= GYRO_LIMIT)):
                self.stats.rejected_values += 1
                continue
            samples.append(
                Sample(
                    sensor_id=self._sensor_ids[slot],
                    site=slot if slot < NUM_SENSORS else None,
                    device_time=device_time,
                    host_time=host_time,
                    quat=np.array((w / norm, x / norm, y / norm, z / norm)),
                    acc=np.array(v[4:7]),
                    acc_frame=AccFrame.SENSOR,
                    acc_includes_gravity=True,
                    gyro=np.array(v[7:10]) if has_gyro else None,
                )
            )
        return samples

    def _unwrap(self, seq: int, t_us: int, host_time: float | None = None) -> float:
        """Unwrapped device seconds from the u32 µs clock; counts sequence gaps and clock resets.

        A clock that goes backwards is a hub that restarted: the time it was away (host clock between the
        last frame before and the first after) is added, so the stream's time keeps wall-clock continuity
        across the reboot instead of carrying on as if the outage never happened (docs/PROTOCOL.md).
        """
        if self._last_seq is not None:
            gap = (seq - self._last_seq - 1) & 0xFFFF
            if gap < 0x8000:  # a large "gap" is a repeat or reorder, not 60000 lost frames
                self.stats.dropped_frames += gap
        self._last_seq = seq
        if self._last_t_us is not None:
            delta = (t_us - self._last_t_us) & 0xFFFFFFFF
            if delta >= 0x80000000:  # went backwards: the hub restarted; bridge the outage on the host clock
                self.stats.clock_resets += 1
                away = 0.0
                if host_time is not None and self._last_host is not None:
                    away = max(host_time - self._last_host, 0.0)
                delta = max(1, round(away * 1e6))
            self._device_us += delta
        else:
            self._device_us = t_us
        self._last_t_us = t_us
        self._last_host = host_time
        return self._device_us * 1e-6

    def status_extra(self) -> dict[str, Any]:
        """The firmware's last text message (its version line at power-up) for the device status."""
        return {"last_text": self.last_text}


def open_hub_serial(address: str, **options: Any) -> StreamDevice:
    """ "hub:/dev/ttyUSB0@921600" or a bare serial path. Options: baudrate, exclusive, read_size."""
    return StreamDevice(SerialTransport(address, **options), HubProtocol(), name=f"hub:{address}")


def open_hub_usb(address: str, **options: Any) -> StreamDevice:
    """ "hub-usb:VID:PID[,serial]" (hex ids). Options: backend (a pyusb backend), interface, read_size."""
    return StreamDevice(UsbBulkTransport(address, **options), HubProtocol(), name=f"hub-usb:{address}")
