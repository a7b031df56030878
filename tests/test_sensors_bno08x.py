"""BNO08x UART-RVC: the datasheet frame, start-up text, resync, every split, index clock, and a pty."""

from __future__ import annotations

import numpy as np
import pytest
from sensors_support import BnoSim, collect

from prosip.drivers import bno08x
from prosip.drivers.base import open_device
from prosip.rotations import euler_to_matrix, quat_to_matrix
from prosip.types import AccFrame

DOC_FRAME = bytes.fromhex("AA AA DE 01 00 92 FF 25 08 8D FE EC FF D1 03 00 00 00 E7")
STARTUP = b"%Hillcrest Labs 10003608\r\n%SW Ver 3.2.x\r\n"


def test_datasheet_frame() -> None:
    proto = bno08x.Bno08xRvcProtocol(sensor_id="bno")
    (sample,) = proto.feed(DOC_FRAME, 3.0)
    # yaw 0.01°, pitch −1.10°, roll 20.85°, applied yaw → pitch → roll
    expected = euler_to_matrix(np.radians([0.01, -1.10, 20.85]), "ZYX")
    assert np.allclose(quat_to_matrix(sample.quat), expected, atol=1e-12)
    assert sample.acc == pytest.approx([-3.638, -0.196, 9.581], abs=1e-3)
    assert sample.acc_frame is AccFrame.SENSOR and sample.acc_includes_gravity
    assert bno08x.checksum(DOC_FRAME) == 0xE7
    assert bno08x.build_frame(222, 1, -110, 2085, (-371, -20, 977)) == DOC_FRAME


def test_startup_text_is_skipped_and_kept() -> None:
    proto = bno08x.Bno08xRvcProtocol()
    samples = proto.feed(STARTUP + DOC_FRAME, 0.0)
    assert len(samples) == 1
    assert list(proto.startup_text) == ["%Hillcrest Labs 10003608", "%SW Ver 3.2.x"]
    assert proto.stats.bytes_skipped == len(STARTUP) and proto.stats.checksum_errors == 0


def test_resync_after_false_header_and_every_split() -> None:
    second = bno08x.build_frame(223, 100, 0, 0, (0, 0, 1000))
    stream = STARTUP + b"\xaa\xaa\x01\x02" + DOC_FRAME + b"\xaa" + second
    whole = bno08x.Bno08xRvcProtocol()
    expected = whole.feed(stream, 0.0)
    assert len(expected) == 2 and whole.stats.checksum_errors >= 1
    for cut in range(len(stream) + 1):
        proto = bno08x.Bno08xRvcProtocol()
        got = proto.feed(stream[:cut], 0.0) + proto.feed(stream[cut:], 0.0)
        assert [s.quat.tolist() for s in got] == [s.quat.tolist() for s in expected], cut
        assert proto.stats == whole.stats, cut


def test_corrupt_and_absurd_frames_are_counted() -> None:
    corrupt = bytearray(DOC_FRAME)
    corrupt[5] ^= 0x10
    proto = bno08x.Bno08xRvcProtocol()
    assert proto.feed(bytes(corrupt), 0.0) == []
    assert proto.stats.checksum_errors == 1
    assert proto.feed(bno08x.build_frame(1, 20000, 0, 0, (0, 0, 1000)), 0.0) == []  # yaw 200°
    assert proto.feed(bno08x.build_frame(2, 0, 0, 0, (0, 0, 30000)), 0.0) == []  # 30 g
    assert proto.stats.rejected_values == 2


def test_index_byte_clock_unwraps_and_counts_drops() -> None:
    proto = bno08x.Bno08xRvcProtocol()
    times = []
    indices = [250, 251, 252, 253, 254, 255, 0, 1, 3, 4]  # wraps; index 2 is missing
    for n, index in enumerate(indices):
        host = n * 0.01 + (0.01 if n >= 8 else 0.0)
        (s,) = proto.feed(bno08x.build_frame(index, 0, 0, 0, (0, 0, 1000)), host)
        times.append(s.device_time)
    assert np.allclose(np.diff(times), [0.01] * 7 + [0.02, 0.01], atol=1e-6)
    assert proto.dropped_reports == 1
    # a 3 s gap (more than one 2.56 s wrap of the index) is recovered from the host clock
    (s,) = proto.feed(bno08x.build_frame((4 + 300) & 0xFF, 0, 0, 0, (0, 0, 1000)), 0.1 + 3.0)
    assert s.device_time - times[-1] == pytest.approx(3.0)


def test_pty_end_to_end() -> None:
    with BnoSim() as sim:
        device = open_device(f"bno08x:{sim.path}", site="right_lower_leg")
        with device:
            samples = collect(device, 1.5, min_samples=30)
        assert len(samples) >= 30 and all(s.site == 3 for s in samples)
        assert np.allclose(np.diff([s.device_time for s in samples]), 0.01, atol=1e-6)
        for s in samples:
            assert s.acc == pytest.approx([-3.638, -0.196, 9.581], abs=1e-3)
        status = device.status()
        assert status["checksum_errors"] == 0 and status["dropped_reports"] == 0
        assert status.get("startup_text", ["%Hillcrest Labs 10003608"])[0] == "%Hillcrest Labs 10003608"
