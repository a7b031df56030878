"""SlimeVR nRF receiver: record vectors, packed quaternions, tracker → site mapping, a fake hidapi device."""

from __future__ import annotations

import collections
import math

import numpy as np
import pytest
from sensors_support import truth_quat

from prosip.drivers import slimevr
from prosip.drivers.base import open_device
from prosip.errors import DeviceError
from prosip.rotations import quat_to_matrix
from prosip.types import AccFrame

TYPE1 = bytes.fromhex("01 00 00 00 00 00 00 00 FF 7F 00 00 00 00 E7 04")
TYPE2 = bytes.fromhex("02 00 64 9B 7E 00 02 10 80 00 00 00 00 E7 04 3C")
TYPE255 = bytes.fromhex("FF 01 66 55 44 33 22 11 00 00 00 00 00 00 00 00")
TEST_REPORT = TYPE1 + TYPE255 * 3


def test_note_records_decode() -> None:
    proto = slimevr.SlimeVrHidProtocol()
    (sample,) = proto.feed(TEST_REPORT, 1.0)
    assert sample.sensor_id == "slimevr:0" and sample.site is None
    assert np.allclose(sample.quat, [1, 0, 0, 0], atol=1e-6)
    assert sample.acc == pytest.approx([0, 0, 1255 / 128])
    assert sample.acc_frame is AccFrame.SENSOR and not sample.acc_includes_gravity  # linear acceleration
    assert proto.addresses == {1: "112233445566"}
    (sample,) = proto.feed(TYPE2 + TYPE255 * 3, 2.0)
    assert np.allclose(sample.quat, [1, 0, 0, 0], atol=1e-6)
    assert proto.battery[0] == 100 and proto.rssi[0] == -60
    assert proto.stats.frames == 8


def test_packed_quaternion_vector_and_round_trip() -> None:
    assert np.allclose(slimevr.decode_packed_quaternion(0x80100300), [math.sqrt(0.5), math.sqrt(0.5), 0, 0], atol=1e-6)
    assert np.allclose(slimevr.decode_packed_quaternion(0x80100200), [1, 0, 0, 0], atol=1e-6)
    for k in range(0, 400, 7):
        q = truth_quat(k)
        decoded = slimevr.decode_packed_quaternion(slimevr.encode_packed_quaternion(q))
        angle = 2 * math.acos(min(1.0, abs(float(decoded @ q))))
        assert angle < math.radians(0.5)  # 10/11-bit quantisation


def test_tracker_map_by_id_and_by_address() -> None:
    proto = slimevr.SlimeVrHidProtocol("0=left_forearm, 112233445566=head")
    report = (
        TYPE255 + slimevr.full_record(0, [1, 0, 0, 0], [0, 0, 0]) + slimevr.full_record(1, truth_quat(3), [1, 2, 3])
    )
    report += slimevr.full_record(2, [1, 0, 0, 0], [0, 0, 0])
    samples = {s.sensor_id: s for s in proto.feed(report, 0.0)}
    assert samples["slimevr:0"].site == 0
    assert samples["slimevr:1"].site == 4  # registered address 112233445566 -> head
    assert "slimevr:2" not in samples  # not mapped by id and not registered: waits for its registration
    (unmapped,) = slimevr.SlimeVrHidProtocol("0=head").feed(slimevr.full_record(2, [1, 0, 0, 0], [0, 0, 0]), 0.0)
    assert unmapped.site is None  # id-only mappings: the daemon may still map it by sensor id
    assert np.allclose(quat_to_matrix(samples["slimevr:1"].quat), quat_to_matrix(truth_quat(3)), atol=1e-4)
    assert samples["slimevr:1"].acc == pytest.approx([1, 2, 3], abs=1 / 128)
    for bad in ("0:head", "300=head", "0=elbow", 5):
        with pytest.raises(DeviceError):
            slimevr.parse_tracker_map(bad, "test")


def test_bad_reports_and_values_are_counted() -> None:
    proto = slimevr.SlimeVrHidProtocol()
    assert proto.feed(b"\x01\x02\x03", 0.0) == []
    assert proto.stats.framing_errors == 1
    zero_quat = bytes([1, 0]) + bytes(14)
    unknown = bytes([0x42, 0]) + bytes(14)
    assert proto.feed(zero_quat + unknown + TYPE255 * 2, 0.0) == []
    assert proto.stats.rejected_values == 1 and proto.stats.framing_errors == 2
    # type 4 (quaternion + magnetometer) reuses the tracker's last acceleration
    mag = slimevr.full_record(0, [1, 0, 0, 0], [0.3, 0.1, 0.2], record_type=slimevr.FULL_MAG)
    assert proto.feed(mag + TYPE255 * 3, 0.0) == []  # no acceleration known yet
    proto.feed(TYPE1 + TYPE255 * 3, 0.0)
    (s,) = proto.feed(mag + TYPE255 * 3, 0.0)
    assert s.acc == pytest.approx([0, 0, 1255 / 128])


class FakeHidDevice:
    """The subset of hidapi's `hid.device` the transport uses, fed from a queue of reports."""

    def __init__(self, reports: list[bytes]) -> None:
        self.queue = collections.deque(reports)
        self.opened_with = None
        self.closed = False
        self.read_calls = 0

    def open(self, vid: int, pid: int, serial: str | None = None) -> None:
        if (vid, pid) != (0x1209, 0x7690):
            raise OSError("open failed")
        self.opened_with = (vid, pid, serial)

    def open_path(self, path: bytes) -> None:
        self.opened_with = path

    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]:
        self.read_calls += 1
        if self.closed:
            raise OSError("read error")
        if not self.queue:
            return []
        return list(self.queue.popleft()[:max_length])

    def write(self, data: bytes) -> int:
        return len(data)

    def close(self) -> None:
        self.closed = True


def test_hid_driver_end_to_end_with_fake_hidapi_device() -> None:
    reports = []
    for k in range(50):  # six trackers, four records per report, registrations in the spare slots
        ids = [(k * 4 + j) % 6 for j in range(4)]
        reports.append(b"".join(slimevr.full_record(t, truth_quat(k, phase=t), [0.1 * t, 0, 0]) for t in ids))
    reports.insert(0, b"".join(slimevr.registration_record(t, 0xA0B0C0D0E000 + t) for t in range(4)))
    fake = FakeHidDevice(reports)
    sites = {"0": "left_forearm", "1": "right_forearm", "2": "left_lower_leg", "3": "right_lower_leg",
             "4": "head", "a0b0c0d0e005": "pelvis"}  # fmt: skip
    device = open_device("slimevr-hid:1209:7690", trackers=sites, device=fake)
    with device:
        samples = []
        for _ in range(10):
            samples += device.read(0.01)
    assert fake.opened_with == (0x1209, 0x7690, None)
    # Every motion record of the 50 reports, drained in few reads — except tracker 5's: it is mapped by
    # address and never registered, so its data wait (as the SlimeVR server's do).
    records_of_5 = sum(((k * 4 + j) % 6) == 5 for k in range(50) for j in range(4))
    assert len(samples) == 200 - records_of_5
    by_tracker = collections.defaultdict(list)
    for s in samples:
        by_tracker[int(s.sensor_id.split(":")[1])].append(s)
    assert sorted(by_tracker) == list(range(5))
    for tracker, items in by_tracker.items():
        assert all(s.site == tracker for s in items)
        assert all(s.acc[0] == pytest.approx(0.1 * tracker, abs=1 / 128) for s in items)
        assert np.all(np.diff([s.device_time for s in items]) > 0)
    status = device.status()
    assert status["frames"] == 51 * 4 and status["trackers"]["0"]["address"] == "a0b0c0d0e000"
    assert fake.closed


def test_hid_trackers_are_calibrated_each_with_its_own_heading() -> None:
    """Six-axis trackers share no heading: `auto` solves one per tracker, a shared-frame method is refused."""
    from prosip.calibration.tpose import CalibrationError, resolve_method

    device = open_device("slimevr-hid:1209:7690", device=FakeHidDevice([]))
    assert device.independent_headings
    assert resolve_method("auto", [device.name]) == "per_sensor_heading"
    with pytest.raises(CalibrationError):
        resolve_method("gravity_heading", [device.name])


def test_hid_open_failure_is_one_line() -> None:
    with pytest.raises(DeviceError, match="cannot open") as info:
        open_device("slimevr-hid:1209:7692", device=FakeHidDevice([])).open()
    assert "\n" not in str(info.value)
