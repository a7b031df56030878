"""Xsens MTi (Xbus, MTData2): note vectors, extended length both ways, precisions, and a real pty."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from sensors_support import XsensSim, collect, truth_acc, truth_quat

from prosip.drivers import xsens
from prosip.drivers.base import ProtocolStats, open_device
from prosip.errors import DeviceError
from prosip.types import AccFrame

MTDATA2_VECTOR = bytes.fromhex(
    "FA FF 36 27 10 20 02 00 01 20 10 10 3F 80 00 00 00 00 00 00 00 00 00 00 00 00 00 00 "
    "40 20 0C 00 00 00 00 00 00 00 00 41 1C F5 C3 F1"
)


@pytest.mark.parametrize(
    ("mid", "data", "expected"),
    [
        (xsens.REQ_DID, b"", "FA FF 00 00 01"),
        (xsens.REQ_PRODUCT_CODE, b"", "FA FF 1C 00 E5"),
        (xsens.RESET, b"", "FA FF 40 00 C1"),
        (xsens.BAUDRATE, b"", "FA FF 18 00 E9"),
        (xsens.BAUDRATE, b"\x02", "FA FF 18 01 02 E6"),
        (xsens.RESET_ORIENTATION, b"\x00\x01", "FA FF A4 02 00 01 5A"),
    ],
)
def test_command_vectors(mid: int, data: bytes, expected: str) -> None:
    assert xsens.build_message(mid, data) == bytes.fromhex(expected)


def test_set_output_configuration_vector() -> None:
    config = [(xsens.PACKET_COUNTER, 0xFFFF), (xsens.SAMPLE_TIME_FINE, 0xFFFF), (xsens.QUATERNION, 100)]
    message = xsens.build_message(xsens.SET_OUTPUT_CONFIGURATION, xsens.encode_output_configuration(config))
    assert message == bytes.fromhex("FA FF C0 0C 10 20 FF FF 10 60 FF FF 20 10 00 64 05")
    assert xsens.decode_output_configuration(message[4:-1]) == config


def test_extended_length_both_directions() -> None:
    message = xsens.build_message(xsens.MTDATA2, bytes(300))
    assert message[:6] == bytes.fromhex("FA FF 36 FF 01 2C") and message[-1] == 0x9F and len(message) == 307
    framer = xsens.XbusFramer(ProtocolStats())
    (parsed,) = framer.feed(message)
    assert parsed.mid == xsens.MTDATA2 and parsed.data == bytes(300)
    # 254 bytes still use the one-byte length; 255 switch to the extended form
    assert xsens.build_message(0x36, bytes(254))[3] == 254
    assert xsens.build_message(0x36, bytes(255))[3:6] == b"\xff\x00\xff"
    assert [m.data for m in framer.feed(xsens.build_message(0x36, bytes(255)))] == [bytes(255)]


def test_mtdata2_vector_decodes() -> None:
    proto = xsens.XsensProtocol(sensor_id="mti")
    (sample,) = proto.feed(MTDATA2_VECTOR, 7.0)
    assert np.allclose(sample.quat, [1, 0, 0, 0], atol=1e-6)
    assert sample.acc == pytest.approx([0, 0, 9.81], abs=1e-6)
    assert sample.acc_frame is AccFrame.SENSOR and sample.acc_includes_gravity
    assert sample.host_time == 7.0
    assert proto.stats.frames == 1 and proto.stats.checksum_errors == 0


@pytest.mark.parametrize(
    ("precision", "value", "encoded"),
    [
        (1, 1.5, "00 18 00 00"),
        (1, -0.25, "FF FC 00 00"),
        (2, 1.5, "80 00 00 00 00 01"),
        (2, -0.25, "C0 00 00 00 FF FF"),
    ],
)
def test_fixed_point_vectors(precision: int, value: float, encoded: str) -> None:
    assert xsens.decode_values(bytes.fromhex(encoded), precision, 1) == [value]
    assert xsens.encode_values([value], precision) == bytes.fromhex(encoded)


@pytest.mark.parametrize("precision", ["float32", "fp1220", "fp1632", "float64"])
def test_every_precision_decodes_a_sample(precision: str) -> None:
    code = xsens.PRECISIONS[precision]
    q = truth_quat(5)
    acc = truth_acc(5)
    payload = xsens.mtdata2_item(xsens.PACKET_COUNTER, struct.pack(">H", 9))
    payload += xsens.mtdata2_item(xsens.QUATERNION | code, xsens.encode_values(list(q), code))
    payload += xsens.mtdata2_item(xsens.ACCELERATION | code, xsens.encode_values(list(acc), code))
    payload += xsens.mtdata2_item(xsens.RATE_OF_TURN | code, xsens.encode_values([0.1, -0.2, 0.3], code))
    proto = xsens.XsensProtocol(precision=precision)
    (sample,) = proto.feed(xsens.build_message(xsens.MTDATA2, payload), 0.0)
    tol = {"float32": 1e-6, "fp1220": 2e-6, "fp1632": 1e-9, "float64": 1e-12}[precision]
    assert np.allclose(sample.quat, q, atol=tol * 4)
    assert np.allclose(sample.acc, acc, atol=tol * 10)
    assert np.allclose(sample.gyro, [0.1, -0.2, 0.3], atol=tol)


def test_unknown_items_are_skipped_by_size_and_size_beats_precision_bits() -> None:
    payload = xsens.mtdata2_item(0x0810, struct.pack(">f", 25.0))  # temperature
    payload += xsens.mtdata2_item(0x3013, struct.pack(">I", 101325))  # baro "double" that is 4 bytes (MTi-300)
    payload += xsens.mtdata2_item(0x7777, bytes(13))  # an item no manual lists
    payload += MTDATA2_VECTOR[4:-1]
    proto = xsens.XsensProtocol()
    (sample,) = proto.feed(xsens.build_message(xsens.MTDATA2, payload), 0.0)
    assert sample.acc[2] == pytest.approx(9.81, abs=1e-6)
    assert proto.stats.framing_errors == 0
    # A quaternion whose SIZE disagrees with its precision bits is dropped, not misread.
    bad = xsens.mtdata2_item(xsens.QUATERNION | 3, xsens.encode_values([1, 0, 0, 0], 0))  # says f64, holds f32
    bad += MTDATA2_VECTOR[28:-1]  # the acceleration item
    assert proto.feed(xsens.build_message(xsens.MTDATA2, bad), 0.0) == []
    assert proto.stats.framing_errors == 1


def test_truncated_item_is_a_framing_error() -> None:
    payload = MTDATA2_VECTOR[4:-1] + struct.pack(">HB", 0x8020, 12) + bytes(5)
    proto = xsens.XsensProtocol()
    assert proto.feed(xsens.build_message(xsens.MTDATA2, payload), 0.0) == []
    assert proto.stats.framing_errors == 1


def test_ned_and_nwu_outputs_are_rotated_to_enu() -> None:
    from prosip.rotations import quat_to_matrix

    q_enu = truth_quat(3)
    r_enu = quat_to_matrix(q_enu)
    for coords, to_enu in xsens._TO_ENU.items():
        q_other = xsens.matrix_to_quat(to_enu.T @ r_enu)  # the same attitude expressed in NED / NWU
        payload = xsens.mtdata2_item(xsens.QUATERNION | coords, xsens.encode_values(list(q_other), 0))
        payload += MTDATA2_VECTOR[28:-1]
        (sample,) = xsens.XsensProtocol().feed(xsens.build_message(xsens.MTDATA2, payload), 0.0)
        assert np.allclose(quat_to_matrix(sample.quat), r_enu, atol=1e-6)


def test_free_acceleration_is_world_frame_without_gravity() -> None:
    payload = MTDATA2_VECTOR[4:28] + xsens.mtdata2_item(xsens.FREE_ACCELERATION, xsens.encode_values([0.1, 0, 0], 0))
    proto = xsens.XsensProtocol(free_acceleration=True)
    (sample,) = proto.feed(xsens.build_message(xsens.MTDATA2, payload), 0.0)
    assert sample.acc_frame is AccFrame.WORLD and not sample.acc_includes_gravity
    assert sample.acc == pytest.approx([0.1, 0, 0], abs=1e-7)


def test_resync_and_every_split_point() -> None:
    ack = xsens.build_message(xsens.GO_TO_CONFIG + 1)
    stream = b"\x00\xfa\xfa\x12" + MTDATA2_VECTOR + b"\xfa\xff\x36\x05\x01" + ack + MTDATA2_VECTOR
    whole = xsens.XsensProtocol()
    expected = whole.feed(stream, 0.0)
    assert len(expected) == 2
    assert whole.stats.checksum_errors >= 1 and whole.stats.bytes_skipped > 0
    for cut in range(len(stream) + 1):
        proto = xsens.XsensProtocol()
        got = proto.feed(stream[:cut], 0.0) + proto.feed(stream[cut:], 0.0)
        assert len(got) == 2, cut
        assert proto.stats == whole.stats, cut
    proto = xsens.XsensProtocol()
    assert len([s for b in stream for s in proto.feed(bytes([b]), 0.0)]) == 2


def test_corrupt_checksum_and_absurd_values() -> None:
    corrupt = bytearray(MTDATA2_VECTOR)
    corrupt[20] ^= 0x40
    proto = xsens.XsensProtocol()
    assert proto.feed(bytes(corrupt) + MTDATA2_VECTOR, 0.0) != []
    assert proto.stats.checksum_errors == 1
    for quat, acc in [
        ([float("nan"), 0, 0, 0], [0, 0, 9.8]),
        ([2.0, 0, 0, 0], [0, 0, 9.8]),
        ([1, 0, 0, 0], [0, 0, 1e4]),
    ]:
        payload = xsens.mtdata2_item(xsens.QUATERNION, xsens.encode_values(quat, 0))
        payload += xsens.mtdata2_item(xsens.ACCELERATION, xsens.encode_values(acc, 0))
        assert proto.feed(xsens.build_message(xsens.MTDATA2, payload), 0.0) == []
    assert proto.stats.rejected_values == 3


def test_device_clock_from_sample_time_fine_and_packet_counter() -> None:
    proto = xsens.XsensProtocol(rate_hz=100)
    times, host = [], 0.0
    for k, stf in enumerate([2**32 - 200, 2**32 - 100, 0, 100]):  # wraps at 2**32
        payload = xsens.mtdata2_item(xsens.PACKET_COUNTER, struct.pack(">H", (65534 + k) & 0xFFFF))
        payload += xsens.mtdata2_item(xsens.SAMPLE_TIME_FINE, struct.pack(">I", stf))
        payload += MTDATA2_VECTOR[9:-1]
        (sample,) = proto.feed(xsens.build_message(xsens.MTDATA2, payload), host)
        times.append(sample.device_time)
        host += 0.01
    assert np.allclose(np.diff(times), 0.01, atol=1e-6)
    assert proto.missed_samples == 0


def test_pty_startup_exchange_and_stream() -> None:
    with XsensSim(ignore_first=1) as sim:  # the first GoToConfig goes unanswered: the driver retries
        device = open_device(f"xsens:{sim.path}@115200", site="pelvis", ack_timeout=0.3)
        with device:
            samples = collect(device, 1.5, min_samples=40)
        assert sim.mids[:4] == [xsens.GO_TO_CONFIG, xsens.GO_TO_CONFIG, xsens.SET_OUTPUT_CONFIGURATION,
                                xsens.GO_TO_MEASUREMENT]  # fmt: skip
        kinds = [xdi & 0xFFF0 for xdi, _ in sim.config]
        assert kinds == [xsens.PACKET_COUNTER, xsens.SAMPLE_TIME_FINE, xsens.QUATERNION, xsens.ACCELERATION,
                         xsens.RATE_OF_TURN, xsens.STATUS_WORD]  # fmt: skip
        assert len(samples) >= 40
        assert all(s.site == 5 for s in samples)
        # every decoded sample is the simulator's truth for its packet; StatusWord/Temperature skipped
        ks = np.arange(0, 1000)
        truths = np.stack([truth_quat(k) for k in ks])
        for s in samples:
            k = int(np.argmax(np.abs(truths @ s.quat)))
            assert abs(abs(truths[k] @ s.quat) - 1) < 1e-6
            assert np.allclose(s.acc, truth_acc(k), atol=1e-5)
            assert np.allclose(s.gyro, [0.1, -0.2, 0.3], atol=1e-6)
        dt = np.diff([s.device_time for s in samples])
        assert np.allclose(dt, 0.01, atol=1e-6)  # SampleTimeFine, unwrapped across its 2**32 wrap
        status = device.status()
        assert status["checksum_errors"] == 0 and status["framing_errors"] == 0


def test_pty_free_acceleration_configuration() -> None:
    with XsensSim() as sim:
        device = xsens.open_xsens(sim.path, free_acceleration=True, precision="fp1632")
        with device:
            samples = collect(device, 1.0, min_samples=10)
        assert (xsens.FREE_ACCELERATION | 2) in [xdi for xdi, _ in sim.config]
        assert samples and all(s.acc_frame is AccFrame.WORLD and not s.acc_includes_gravity for s in samples)
        assert all(abs(s.acc[2] - (truth_acc(0)[2] - 9.80665)) < 0.5 for s in samples)


def test_pty_device_error_is_reported_in_one_line() -> None:
    with XsensSim(refuse_config=True) as sim:
        device = xsens.open_xsens(sim.path)
        with pytest.raises(DeviceError, match=r"error 0x21 \(invalid parameter\)") as info:
            device.open()
        assert "\n" not in str(info.value) and device._open is False


def test_pty_silent_device_times_out() -> None:
    with XsensSim(silent=True) as sim:
        device = xsens.open_xsens(sim.path, ack_timeout=0.2)
        with pytest.raises(DeviceError, match="no acknowledgement to command 0x30"):
            device.open()
        assert sim.mids.count(xsens.GO_TO_CONFIG) == 3  # retried


def test_bad_options_are_one_line_errors() -> None:
    with pytest.raises(DeviceError, match="precision"):
        xsens.open_xsens("/dev/ttyUSB0", precision="half")
    with pytest.raises(DeviceError, match="baud detection"):
        xsens.open_xsens("/dev/ttyUSB0@auto")


def test_garbage_claiming_a_long_length_does_not_stall_the_stream() -> None:
    proto = xsens.XsensProtocol()
    fake_header = bytes.fromhex("FA FF 36 FF 07 D0")  # "2000 data bytes follow"
    (sample,) = proto.feed(fake_header + MTDATA2_VECTOR, 0.0)  # the real message comes out at once
    assert sample.acc[2] == pytest.approx(9.81, abs=1e-6)
    assert proto.stats.framing_errors == 1 and proto.stats.bytes_skipped == len(fake_header)
