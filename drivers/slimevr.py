"""SlimeVR nRF receiver (USB HID 1209:7690): several trackers through one HID device.

Each 64-byte input report (no report ID) holds four 16-byte records `type | tracker id | 14 bytes`
(little-endian fields). Records used here: type 1 (Q15 quaternion x, y, z, w + Q7 acceleration),
type 2 and 7 (packed exponential-map quaternion + Q7 acceleration), type 4 (Q15 quaternion +
magnetometer, no acceleration), type 255 (registration: the tracker's 48-bit address). Slots without
fresh data repeat registrations; the receiver keeps only the latest record per tracker.
Facts: ../shared/notes/protocols.md §4.2 (SlimeVR/SlimeVR-Tracker-nRF-Receiver `src/hid.c`, decoding in
SlimeVR-Server `HIDCommon.kt`); record layout also in SlimeVR/SlimeVR-Tracker-nRF `connection.c`.

Frames and sign conventions:
* Orientation: the tracker's fusion frame, z up (gravity), heading arbitrary without magnetometer; the
  raw tracker quaternion is kept (the SlimeVR server's extra −90° about x, AXES_OFFSET, is NOT applied).
* Acceleration: the tracker firmware sends *linear* acceleration — gravity removed with its own
  quaternion (`a_to_lin_a` in SlimeVR-Tracker-nRF `src/sensor/sensor.c`) — in the tracker's device
  frame, m/s² -> AccFrame.SENSOR, acc_includes_gravity=False.
* Device clock: none in the HID records; samples are stamped with their host arrival time.

Foreign devices are refused, not parsed: hidapi opens any HID device, and the reports of a game pad
(a DualShock 4's 64-byte report 0x01) pass for a few "tracker" records. The spec's VID:PID must be the
receiver's or a tracker's (a hidraw path is looked up in hid.enumerate()), and the first
`PROBATION_REPORTS` reports must all be well-formed SlimeVR reports (64 bytes, known record types,
plausible quaternions, zero padding in registrations); otherwise the device is refused with one line
naming it (`DeviceRefused`: the daemon stops with that error). `any_device=true` skips the id check.
"""

from __future__ import annotations

import math
import struct
import time
from typing import Any

import numpy as np

from prosip.drivers.base import DeviceRefused, Protocol
from prosip.drivers.diagnosis import describe_bytes
from prosip.drivers.sensor_common import (
    SensorStreamDevice,
    implausible,
    reject_unknown_options,
    resolve_site,
)
from prosip.errors import DeviceError
from prosip.types import AccFrame, Sample

RECEIVER_VID, RECEIVER_PID, TRACKER_PID = 0x1209, 0x7690, 0x7692
KNOWN_IDS = ((RECEIVER_VID, RECEIVER_PID), (RECEIVER_VID, TRACKER_PID))
#: Reports that must all be well-formed before a device's data is taken as SlimeVR data.
PROBATION_REPORTS = 8
REPORT_SIZE = 64
RECORD_SIZE = 16
INFO, FULL, PACKED, STATUS, FULL_MAG, RUNTIME, BUTTON, BUTTON_PACKED, REGISTER = 0, 1, 2, 3, 4, 5, 6, 7, 255
KNOWN_TYPES = frozenset({INFO, FULL, PACKED, STATUS, FULL_MAG, RUNTIME, BUTTON, BUTTON_PACKED, REGISTER})
Q15 = 1.0 / 32768.0
Q7 = 1.0 / 128.0  # m/s² per LSB


def decode_packed_quaternion(q_buf: int) -> np.ndarray:
    """u32 -> (w, x, y, z): 10/11/11-bit components in [0, 1] -> v = 2u − 1 -> exponential map."""
    u = np.array([(q_buf & 0x3FF) / 1024.0, ((q_buf >> 10) & 0x7FF) / 2048.0, ((q_buf >> 21) & 0x7FF) / 2048.0])
    v = 2.0 * u - 1.0
    norm = float(np.linalg.norm(v))
    if norm < 1e-9:
        return np.array([1.0, 0.0, 0.0, 0.0])
    angle = (math.pi / 2) * norm
    return np.concatenate([[math.cos(angle)], math.sin(angle) * v / norm])


def encode_packed_quaternion(quat: np.ndarray) -> int:
    """(w, x, y, z) -> u32, as the tracker firmware packs it (tests, simulators)."""
    q = np.asarray(quat, dtype=np.float64)
    q = q / np.linalg.norm(q)
    if q[0] < 0:
        q = -q
    sin_half = float(np.linalg.norm(q[1:]))
    v = np.zeros(3) if sin_half < 1e-12 else q[1:] / sin_half * (2 / math.pi) * math.atan2(sin_half, q[0])
    u = (v + 1.0) / 2.0
    bits = [min(int(u[0] * 1024), 1023), min(int(u[1] * 2048), 2047), min(int(u[2] * 2048), 2047)]
    return bits[0] | (bits[1] << 10) | (bits[2] << 21)


def full_record(tracker_id: int, quat_wxyz: np.ndarray, acc: np.ndarray, record_type: int = FULL) -> bytes:
    """A type-1 (or type-4 with acc as magnetometer) record (tests, simulators)."""
    w, x, y, z = (max(-32768, min(32767, round(c * 32768))) for c in quat_wxyz)
    a = [max(-32768, min(32767, round(c * 128))) for c in acc]
    return struct.pack("<BB4h3h", record_type, tracker_id, x, y, z, w, *a)


def registration_record(tracker_id: int, address: int) -> bytes:
    return struct.pack("<BB", REGISTER, tracker_id) + address.to_bytes(6, "little") + bytes(8)


def parse_tracker_map(trackers: Any, what: str) -> dict[str, int]:
    """{"0": "left_forearm", "aabbccddeeff": "head"} or "0=left_forearm,1=right_forearm" -> key -> slot.

    Keys are receiver tracker ids (decimal) or 12-hex-digit tracker addresses (stable across re-pairing).
    """
    if trackers is None:
        return {}
    if isinstance(trackers, str):
        pairs = []
        for item in filter(None, (p.strip() for p in trackers.split(","))):
            key, sep, site = item.partition("=")
            if not sep:
                raise DeviceError(f"{what}: tracker mapping {item!r} is not ID=SITE")
            pairs.append((key, site))
    elif isinstance(trackers, dict):
        pairs = list(trackers.items())
    else:
        raise DeviceError(f"{what}: trackers must be a mapping or 'ID=SITE,…', got {type(trackers).__name__}")
    out: dict[str, int] = {}
    for key, site in pairs:
        key = str(key).strip().lower()
        if not (key.isdigit() and int(key) < 256) and not (
            len(key) == 12 and all(c in "0123456789abcdef" for c in key)
        ):
            raise DeviceError(f"{what}: tracker key {key!r} is neither an id 0..255 nor a 12-hex-digit address")
        slot = resolve_site(site, what)
        assert slot is not None
        out[key if len(key) == 12 else str(int(key))] = slot  # ids as "0".."255", addresses as 12 hex digits
    return out


class SlimeVrHidProtocol(Protocol):
    """64-byte receiver reports -> one Sample per motion record, tagged `slimevr:<tracker id>`."""

    name = "slimevr-hid"
    world_frame = "tracker fusion frame, z up; heading arbitrary (no magnetometer) — raw, no AXES_OFFSET"
    acc_frame = AccFrame.SENSOR
    acc_includes_gravity = False

    def __init__(self, trackers: Any = None, prefix: str = "slimevr") -> None:
        super().__init__()
        self.trackers = parse_tracker_map(trackers, self.name)
        self._address_keys = any(len(key) == 12 for key in self.trackers)
        self.prefix = prefix
        self.addresses: dict[int, str] = {}  # tracker id -> 12-hex-digit address (from registrations)
        self.battery: dict[int, int] = {}
        self.rssi: dict[int, int] = {}
        self._last_acc: dict[int, np.ndarray] = {}
        self._last_time: dict[int, float] = {}

    def site_of(self, tracker_id: int) -> int | None:
        address = self.addresses.get(tracker_id)
        if address is not None and address in self.trackers:
            return self.trackers[address]
        return self.trackers.get(str(tracker_id))

    def _awaiting_registration(self, tracker_id: int) -> bool:
        """With address-keyed sites, a tracker's data waits for its registration record (as the SlimeVR
        server does): a sample sent before it would go to no site, and the assembler remembers that."""
        return self._address_keys and tracker_id not in self.addresses and str(tracker_id) not in self.trackers

    def feed(self, data: bytes, host_time: float) -> list[Sample]:
        report = bytes(data)
        if len(report) == REPORT_SIZE + 1 and report[0] == 0:
            report = report[1:]  # some hidapi backends prepend a zero report ID
        if not report or len(report) % RECORD_SIZE:
            self.stats.framing_errors += 1
            self.stats.bytes_skipped += len(report)
            return []
        samples = []
        for offset in range(0, len(report), RECORD_SIZE):
            sample = self._record(report[offset : offset + RECORD_SIZE], host_time)
            if sample is not None:
                samples.append(sample)
        return samples

    def _record(self, rec: bytes, host_time: float) -> Sample | None:
        kind, tracker = rec[0], rec[1]
        if kind not in KNOWN_TYPES:
            self.stats.framing_errors += 1
            return None
        self.stats.frames += 1
        quat = acc = None
        if kind == REGISTER:
            self.addresses[tracker] = int.from_bytes(rec[2:8], "little").to_bytes(6, "big").hex()
        elif kind in (FULL, FULL_MAG):
            x, y, z, w = struct.unpack_from("<4h", rec, 2)
            quat = np.array([w, x, y, z], dtype=np.float64) * Q15
            if kind == FULL:
                acc = np.array(struct.unpack_from("<3h", rec, 10), dtype=np.float64) * Q7
            else:
                acc = self._last_acc.get(tracker)  # type 4 carries the magnetometer instead
        elif kind in (PACKED, BUTTON_PACKED):
            (q_buf,) = struct.unpack_from("<I", rec, 5)
            quat = decode_packed_quaternion(q_buf)
            acc = np.array(struct.unpack_from("<3h", rec, 9), dtype=np.float64) * Q7
            if kind == PACKED:
                self.battery[tracker] = rec[2] & 0x7F
            self.rssi[tracker] = -rec[15]
        if quat is None or acc is None:
            return None
        if self._awaiting_registration(tracker):
            return None
        if implausible(quat, acc) is not None:
            self.stats.rejected_values += 1
            return None
        self._last_acc[tracker] = acc
        # No device clock: arrival time, kept strictly increasing per tracker (4 records share a report).
        t = max(host_time, self._last_time.get(tracker, -math.inf) + 1e-6)
        self._last_time[tracker] = t
        return Sample(
            sensor_id=f"{self.prefix}:{tracker}",
            site=self.site_of(tracker),
            device_time=t,
            host_time=host_time,
            quat=quat / np.linalg.norm(quat),
            acc=acc,
            acc_frame=self.acc_frame,
            acc_includes_gravity=self.acc_includes_gravity,
        )

    def status_extra(self) -> dict[str, Any]:
        return {
            "trackers": {
                str(tid): {"address": addr, "battery": self.battery.get(tid), "rssi": self.rssi.get(tid)}
                for tid, addr in sorted(self.addresses.items())
            }
        }


def hid_ids_for_path(path: str) -> tuple[int, int] | None:
    """(VID, PID) of a hidraw path from hidapi's enumeration, None when hidapi cannot tell."""
    try:
        import hid

        for entry in hid.enumerate():
            entry_path = entry.get("path", b"")
            entry_path = entry_path.decode(errors="replace") if isinstance(entry_path, bytes) else str(entry_path)
            if entry_path == path:
                return int(entry.get("vendor_id", 0)), int(entry.get("product_id", 0))
    except Exception:  # noqa: BLE001 - no hidapi or no backend: the report check still applies
        return None
    return None


def refuse_ids(what: str, vid: int, pid: int) -> None:
    if (vid, pid) not in KNOWN_IDS:
        from prosip.drivers.discovery import guess_protocol

        _, note = guess_protocol(vid, pid)
        known = " or ".join(f"{v:04x}:{p:04x}" for v, p in KNOWN_IDS)
        raise DeviceRefused(f"{what}: HID device {vid:04x}:{pid:04x}{f' ({note})' if note else ''} is not a SlimeVR "
                            f"receiver or tracker ({known}); refusing it (any_device=true reads it anyway)")


class SlimeVrHidDevice(SensorStreamDevice):
    """The HID stream device with the foreign-device checks (ids at open, report format on probation)."""

    #: Each tracker's 6-axis fusion has its own arbitrary heading (no shared magnetometer reference), as for
    #: the UDP trackers: calibration `auto` solves one per tracker (per_sensor_heading), shared-frame methods
    #: are refused.
    independent_headings = True

    def __init__(self, *args: Any, any_device: bool = False, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.any_device = any_device
        self.accepted = False
        self._probation = 0
        self._held: list[Sample] = []

    def open(self) -> None:
        transport = self.transport
        path = getattr(transport, "path", None)
        if path and not self.any_device:
            ids = hid_ids_for_path(path)
            if ids is not None:
                refuse_ids(self.name, *ids)
        super().open()

    def read(self, timeout: float) -> list[Sample]:
        if self.accepted:
            return super().read(timeout)
        samples: list[Sample] = []
        data = self.transport.read(timeout)
        while data:
            probe = SlimeVrHidProtocol()  # checked on a scratch parser: a foreign report leaves no trace
            probe.feed(data, 0.0)
            if probe.stats.framing_errors or probe.stats.rejected_values or not self._registrations_padded(data):
                raise DeviceRefused(f"{self.name}: report {self._probation + 1} is not a SlimeVR receiver report "
                                    f"({len(data)} bytes: {describe_bytes(bytes(data), 16)}); refusing this device")
            self._held.extend(self.protocol.feed(data, time.monotonic()))
            self._probation += 1
            if self._probation >= PROBATION_REPORTS:
                self.accepted = True
                samples, self._held = self._held, []
                return samples + super().read(0.0)
            data = self.transport.read(0.0)
        return samples

    @staticmethod
    def _registrations_padded(data: bytes) -> bool:
        report = bytes(data)
        if len(report) == REPORT_SIZE + 1 and report[0] == 0:
            report = report[1:]
        return all(report[k + 8 : k + RECORD_SIZE] == bytes(RECORD_SIZE - 8) for k in range(0, len(report), RECORD_SIZE)
                   if report[k] == REGISTER)


def open_slimevr_hid(address: str, **options: Any) -> SensorStreamDevice:
    """Spec `slimevr-hid:1209:7690` (VID:PID[,serial] in hex, or a /dev/hidrawN path; empty = 1209:7690).

    Options: any_device (read a device whose VID:PID is not SlimeVR's),
    trackers ({id-or-address: site} or "0=left_forearm,1=right_forearm,…"; unmapped trackers
    keep site None and can be mapped by sensor id "slimevr:<id>"), prefix (sensor-id prefix; default
    "slimevr", or "slimevr-<serial>" when the spec names a serial), device (an injected hidapi device).
    """
    from prosip.drivers.transports import HidTransport

    address = address.strip() or f"{RECEIVER_VID:04x}:{RECEIVER_PID:04x}"
    what = f"slimevr-hid:{address}"
    trackers = parse_tracker_map(options.pop("trackers", None), what)  # validate before opening
    serial = address.partition(",")[2].strip()
    # Two receivers give tracker ids 0.. each: a serial number in the spec keeps the sensor ids apart.
    prefix = str(options.pop("prefix", None) or (f"slimevr-{serial}" if serial else "slimevr"))
    hid_device = options.pop("device", None)
    any_device = bool(options.pop("any_device", False))
    reject_unknown_options(what, options)
    transport = HidTransport(address, device=hid_device, report_size=REPORT_SIZE)
    if transport.path is None and not any_device:
        refuse_ids(what, transport.vid, transport.pid)
    return SlimeVrHidDevice(transport=transport, protocol=SlimeVrHidProtocol(trackers, prefix), name=what,
                            any_device=any_device)
