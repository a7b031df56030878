"""WitMotion WT901: the protocol-note vectors, constructed frames, resync, every split, and a real pty."""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from sensors_support import WitMotionSim, collect, truth_acc, truth_quat

from prosip.drivers import witmotion
from prosip.drivers.base import open_device
from prosip.errors import DeviceError
from prosip.types import AccFrame

ANGLE_VECTOR = bytes.fromhex("55 53 9C 82 28 FF E6 24 00 00 F7")
ACC_VECTOR = bytes.fromhex("55 51 00 00 00 00 00 08 00 00 AE")
QUAT_VECTOR = bytes.fromhex("55 59 FF 7F 00 00 00 00 00 00 2C")
RESYNC_VECTOR = bytes.fromhex("12 55 55 51 00 00 00 00 00 08 00 00 AE")


def test_note_vectors_decode() -> None:
    proto = witmotion.WitMotionProtocol(sensor_id="imu")
    assert proto.feed(ACC_VECTOR, 1.0) == []  # acceleration alone completes no sample
    assert np.allclose(proto._acc, [0, 0, 9.80665], atol=1e-6)  # 2048/32768 · 16 g = 1 g
    (sample,) = proto.feed(ANGLE_VECTOR, 2.0)
    # roll −176.33°, pitch −1.19°, yaw 51.89°, applied yaw → pitch → roll
    from prosip.rotations import euler_to_matrix, quat_to_matrix

    yaw, pitch, roll = (raw * 180 / 32768 for raw in (9446, -216, -32100))
    assert (yaw, pitch, roll) == pytest.approx((51.89, -1.19, -176.33), abs=0.01)
    expected = euler_to_matrix(np.radians([yaw, pitch, roll]), "ZYX")
    assert np.allclose(quat_to_matrix(sample.quat), expected, atol=1e-9)
    assert sample.acc_frame is AccFrame.SENSOR and sample.acc_includes_gravity
    assert sample.acc[2] == pytest.approx(9.80665)
    (sample,) = proto.feed(QUAT_VECTOR, 3.0)  # the quaternion packet takes over as orientation
    assert np.allclose(sample.quat, [1, 0, 0, 0], atol=1e-6)
    assert proto.feed(ANGLE_VECTOR, 4.0) == []  # …and the angle packet no longer emits
    assert proto.stats.frames == 4 and proto.stats.checksum_errors == 0


def test_resync_vector_skips_garbage_and_false_header() -> None:
    proto = witmotion.WitMotionProtocol()
    proto.feed(RESYNC_VECTOR, 0.0)
    assert proto.stats.frames == 1
    assert proto.stats.checksum_errors == 1  # the false header at offset 1
    assert proto.stats.bytes_skipped == 2
    assert np.allclose(proto._acc, [0, 0, 9.80665], atol=1e-6)


def test_checksum_covers_header_and_type() -> None:
    assert witmotion.build_frame(witmotion.ACC, (0, 0, 2048, 0)) == ACC_VECTOR
    corrupt = bytearray(ACC_VECTOR)
    corrupt[10] ^= 0x01
    proto = witmotion.WitMotionProtocol()
    proto.feed(bytes(corrupt), 0.0)
    assert proto.stats.frames == 0 and proto.stats.checksum_errors == 1


def test_scaling_is_the_vendor_sdk_full_scale() -> None:
    """a = raw/32768 · 16 g and w = raw/32768 · 2000 °/s (datasheet, WitStandardProtocol's resolver)."""
    proto = witmotion.WitMotionProtocol()
    stream = witmotion.build_frame(witmotion.ACC, (16384, -8192, 32767, 0))
    stream += witmotion.build_frame(witmotion.GYRO, (16384, 0, -32768, 0))
    stream += witmotion.build_frame(witmotion.QUATERNION, (32767, 0, 0, 0))
    (sample,) = proto.feed(stream, 0.0)
    g = 9.80665
    assert np.allclose(sample.acc, np.array([0.5, -0.25, 32767 / 32768]) * 16 * g, atol=1e-6)
    assert np.allclose(sample.gyro, np.radians([1000, 0, -2000]), atol=1e-6)


@pytest.mark.parametrize("option", [{"acc_range_g": 2}, {"acc_range_g": 8}, {"gyro_range_dps": 250}])
def test_range_options_that_disagree_with_the_vendor_scale_are_refused(option: dict) -> None:
    with pytest.raises(DeviceError, match="always scaled") as info:
        open_device("witmotion:/dev/ttyUSB3", **option)
    assert "\n" not in str(info.value)
    open_device("witmotion:/dev/ttyUSB3", acc_range_g=16, gyro_range_dps=2000)  # the fixed scale is accepted


def test_every_split_point_gives_the_same_samples() -> None:
    stream = b"\x00\xff" + ACC_VECTOR + ANGLE_VECTOR + b"\x55\x55\x51" + ACC_VECTOR + QUAT_VECTOR + ANGLE_VECTOR
    whole = witmotion.WitMotionProtocol()
    expected = whole.feed(stream, 0.0)
    assert len(expected) == 2
    for cut in range(len(stream) + 1):
        for cut2 in (cut, min(len(stream), cut + 5)):
            proto = witmotion.WitMotionProtocol()
            got = proto.feed(stream[:cut], 0.0) + proto.feed(stream[cut:cut2], 0.0) + proto.feed(stream[cut2:], 0.0)
            assert [s.quat.tolist() for s in got] == [s.quat.tolist() for s in expected], cut
            assert proto.stats == whole.stats, cut
    # byte by byte
    proto = witmotion.WitMotionProtocol()
    got = [s for b in stream for s in proto.feed(bytes([b]), 0.0)]
    assert len(got) == 2 and proto.stats == whole.stats


def test_random_garbage_never_raises_and_is_counted() -> None:
    rng = np.random.default_rng(0)
    proto = witmotion.WitMotionProtocol()
    garbage = bytes(rng.integers(0, 256, 5000, dtype=np.uint8))
    for i in range(0, len(garbage), 37):
        proto.feed(garbage[i : i + 37], 0.0)
    stats = proto.stats
    assert stats.bytes_skipped > 4000
    # A frame after garbage is still found.
    proto.feed(ACC_VECTOR + QUAT_VECTOR, 1.0)
    assert np.allclose(proto._acc, [0, 0, 9.80665], atol=1e-6)


def test_absurd_values_are_rejected_and_counted() -> None:
    proto = witmotion.WitMotionProtocol()
    bad_quat = ACC_VECTOR + witmotion.build_frame(witmotion.QUATERNION, (16000, 0, 0, 0))  # norm 0.49
    assert proto.feed(bad_quat, 0.0) == []
    bad_pitch = witmotion.build_frame(witmotion.ANGLE, (0, 30000, 0, 0))  # pitch 165° > ±90°
    fresh = witmotion.WitMotionProtocol()
    assert fresh.feed(ACC_VECTOR + bad_pitch, 0.0) == []
    assert proto.stats.rejected_values == 1 and fresh.stats.rejected_values == 1


def test_chip_time_packet_is_the_device_clock() -> None:
    proto = witmotion.WitMotionProtocol()

    def time_frame(ms: int) -> bytes:  # 2024-12-13 09:10:01.ms
        head = bytes([0x55, witmotion.TIME, 24, 12, 13, 9, 10, 1]) + struct.pack("<H", ms)
        return head + bytes([witmotion.checksum(head)])

    (s0,) = proto.feed(time_frame(250) + ACC_VECTOR + QUAT_VECTOR, 100.0)
    (s1,) = proto.feed(time_frame(260) + ACC_VECTOR + QUAT_VECTOR, 100.5)
    assert s1.device_time - s0.device_time == pytest.approx(0.010)
    assert s0.host_time == 100.0


def test_commands_match_the_derived_bytes() -> None:
    assert bytes.fromhex("FF AA 69 88 B5") == witmotion.UNLOCK
    assert witmotion.command(witmotion.REG_RRATE, witmotion.RATE_CODES[100]) == bytes.fromhex("FF AA 03 09 00")
    assert witmotion.command(witmotion.REG_BAUD, witmotion.BAUD_CODES[115200]) == bytes.fromhex("FF AA 04 06 00")
    rsw = witmotion.rsw_value(("acc", "gyro", "angle", "quaternion"))
    assert witmotion.command(witmotion.REG_RSW, rsw) == bytes.fromhex("FF AA 02 0E 02")
    assert bytes.fromhex("FF AA 00 00 00") == witmotion.SAVE


def _assert_matches_truth(samples, phase: float = 0.0) -> None:
    """Each sample equals the simulator's truth for some sample index k, with k never decreasing."""
    ks = np.arange(0, 2000)
    truths = np.stack([truth_quat(k, phase) for k in ks])
    last_k = -1
    for s in samples:
        err = 2 * np.arccos(np.clip(np.abs(truths @ s.quat), 0, 1))
        k = int(np.argmin(err))
        assert err[k] < 2e-3, err[k]
        assert k >= last_k
        last_k = k
        assert np.allclose(s.acc, truth_acc(k), atol=16 * 9.80665 / 32768 + 1e-9)


def test_pty_stream_end_to_end() -> None:
    with WitMotionSim(baud=115200) as sim:
        device = open_device(f"witmotion:{sim.path}@115200", site="head")
        with device:
            samples = collect(device, 1.5, min_samples=20)
        assert len(samples) >= 20
        assert all(s.site == 4 and s.sensor_id == sim.path for s in samples)
        _assert_matches_truth(samples)
        assert device.protocol.stats.checksum_errors == 0
        assert np.all(np.diff([s.device_time for s in samples]) > 0)


def test_pty_startup_configuration_unlock_write_save_verified() -> None:
    with WitMotionSim(baud=115200, rate_hz=10, rsw=0x001E) as sim:  # factory state: 10 Hz, no quaternion
        device = witmotion.open_witmotion(
            f"{sim.path}@115200", configure=True, rate_hz=100, outputs=("acc", "gyro", "quaternion"), command_gap=0.01
        )
        with device:
            assert device.configurator.verified is True
            samples = collect(device, 1.5, min_samples=30)
        cmds = sim.commands
        assert cmds[0] == witmotion.UNLOCK
        assert bytes.fromhex("FF AA 02 06 02") in cmds  # acc + gyro + quaternion
        assert bytes.fromhex("FF AA 03 09 00") in cmds  # 100 Hz
        assert cmds.index(witmotion.SAVE) > cmds.index(bytes.fromhex("FF AA 03 09 00"))
        assert cmds[-1] == bytes.fromhex("FF AA 27 02 00")  # read-back of RSW
        assert sim.saved[witmotion.REG_RSW] == 0x0206 and sim.rate_hz == 100
        assert len(samples) >= 30  # 100 Hz after the change (10 Hz would give ~15)
        _assert_matches_truth(samples)


def test_pty_baud_change_is_saved_and_the_port_reopened() -> None:
    with WitMotionSim(baud=9600, rate_hz=10, rsw=0x001E) as sim:  # a bare board at factory settings
        device = witmotion.open_witmotion(f"{sim.path}@9600", configure=True, set_baud=115200, command_gap=0.01)
        with device:
            assert sim.device_baud == 115200 and sim.line_baud() == 115200
            assert device.configurator.verified is True
            samples = collect(device, 1.0, min_samples=20)
        assert bytes.fromhex("FF AA 04 06 00") in sim.commands
        assert len(samples) >= 20
        _assert_matches_truth(samples)


def test_pty_configuration_without_save_is_detected() -> None:
    with WitMotionSim(baud=115200, rate_hz=10, rsw=0x001E) as sim:
        device = witmotion.open_witmotion(f"{sim.path}@115200", configure=True, save=False, command_gap=0.01)
        with pytest.raises(DeviceError, match="configuration not accepted"):
            device.open()
        assert device._open is False


def test_pty_baud_detection_finds_the_device_rate() -> None:
    with WitMotionSim(baud=230400, rate_hz=20) as sim:
        device = open_device(f"witmotion:{sim.path}@auto")
        with device:  # detected at open, not when the spec is parsed
            assert device.transport.baudrate == 230400
            samples = collect(device, 1.0, min_samples=5)
        assert len(samples) >= 5
        _assert_matches_truth(samples)


def test_auto_baud_on_a_port_not_plugged_in_yet_is_waited_for() -> None:
    """`@auto` used to open the port while the spec was parsed, so a missing port stopped the daemon at start."""
    from prosip.daemon.reader import missing_path

    device = open_device("witmotion:/dev/ttyNOT-PLUGGED-IN@auto")
    assert missing_path(device) == "/dev/ttyNOT-PLUGGED-IN"  # what the reader waits for (hot-plug)
    with pytest.raises(DeviceError, match="cannot open"):
        device.open()


def test_pty_baud_detection_fails_with_one_line() -> None:
    with WitMotionSim(baud=921600) as sim, pytest.raises(DeviceError, match="no valid frames") as info:
        witmotion.detect_baud(sim.path, candidates=(9600, 115200), listen_seconds=0.2)
    assert "\n" not in str(info.value)


def test_spec_errors_are_one_line() -> None:
    for spec, match in [
        ("witmotion:/dev/ttyUSB0@fast", "baud rate"),
        ("witmotion:/dev/ttyUSB0@115200", "unknown option"),
    ]:
        with pytest.raises(DeviceError, match=match):
            open_device(spec, bogus=1) if "unknown" in match else open_device(spec)
    with pytest.raises(DeviceError, match="unknown body site"):
        open_device("witmotion:/dev/ttyUSB0", site="elbow")
    with pytest.raises(DeviceError, match="cannot open"):
        open_device("witmotion:/dev/does-not-exist@9600").open()


def test_euler_helper_matches_rotations_module() -> None:
    from prosip.drivers.sensor_common import zyx_euler_to_quat
    from prosip.rotations import euler_to_matrix, quat_to_matrix

    rng = np.random.default_rng(3)
    for yaw, pitch, roll in rng.uniform(-math.pi / 2, math.pi / 2, size=(20, 3)):
        q = zyx_euler_to_quat(yaw, pitch, roll)
        assert np.allclose(quat_to_matrix(q), euler_to_matrix([yaw, pitch, roll], "ZYX"), atol=1e-12)
