"""What the drivers say about their input, replayed as bytes through ptys or the driver API (gpsd style):
wrong baud, wrong protocol, garbage, foreign HID reports, an Xsens StatusWord with clipping, an MTi
configured for outputs the driver cannot use, a hub reboot, bad baud rates."""

from __future__ import annotations

import os
import re
import struct
import time

import numpy as np
import pytest
from sensors_support import PtyDevice, WitMotionSim, XsensSim, collect
from test_sensors_slimevr import FakeHidDevice

from prosip.daemon.assembler import FrameAssembler
from prosip.drivers import hub, slimevr, xsens
from prosip.drivers.base import DeviceRefused, open_device
from prosip.errors import DeviceError
from prosip.tools.hub_sim import mock_frames
from prosip.types import SampleFlag


class BytesSim(PtyDevice):
    """A pty that streams a fixed byte sequence over and over, at `chunk` bytes per tick."""

    def __init__(self, data: bytes, chunk: int = 200, rate_hz: float = 100.0) -> None:
        super().__init__()
        self.data, self.chunk, self.rate_hz, self.pos = data, chunk, rate_hz, 0

    def tick(self) -> None:
        piece = self.data[self.pos : self.pos + self.chunk]
        self.pos = (self.pos + self.chunk) % len(self.data)
        self.write(piece or self.data[: self.chunk])


def first_diagnosis(device, limit: float = 3.0) -> tuple[str | None, float]:
    """Read like the reader thread does; (the first diagnosis, seconds after the first bytes arrived)."""
    first_bytes = None
    deadline = time.monotonic() + limit
    while time.monotonic() < deadline:
        device.read(0.05)
        if first_bytes is None and device.watch.since is not None:
            first_bytes = device.watch.since
        message = device.diagnose(time.monotonic())
        if message:
            return message, time.monotonic() - (first_bytes or time.monotonic())
    return None, limit


def test_witmotion_at_the_wrong_baud_is_named_with_the_fix_within_2_s() -> None:
    with WitMotionSim(baud=115200) as sim:
        device = open_device(f"witmotion:{sim.path}")  # the 9600 default; the sensor talks at 115200
        with device:
            message, after = first_diagnosis(device)
    assert message is not None and after <= 2.0, (message, after)
    assert "not one valid witmotion frame" in message and "at 9600 baud" in message
    assert f"witmotion:{sim.path}@115200" in message  # the spec that would fix it
    assert "\n" not in message
    assert device.status()["problem"] == message


def test_hub_stream_given_as_witmotion_is_recognised() -> None:
    frames = b"".join(mock_frames(seed=1, max_frames=200))
    with BytesSim(frames) as sim:
        device = open_device(f"witmotion:{sim.path}@115200")
        with device:
            message, after = first_diagnosis(device)
    assert message is not None and after <= 2.0, (message, after)
    assert "the bytes are hub frames" in message and f"give the device as {sim.path}@115200" in message


def test_garbage_bytes_are_described_and_the_line_repeats_slowly() -> None:
    rng = np.random.default_rng(3)
    garbage = bytes(rng.integers(0, 256, 20_000, dtype=np.uint8)).replace(b"\x55", b"\x56").replace(b"\x00", b"\x01")
    with BytesSim(garbage) as sim:
        device = open_device(f"xsens:{sim.path}", configure=False)
        with device:
            message, after = first_diagnosis(device)
            assert message is not None and after <= 2.0, (message, after)
            assert "not one valid xsens frame" in message and "match no known protocol" in message
            shown = re.search(r"the bytes \(([0-9a-f ]+) …\)", message)  # what the bytes look like
            assert shown and bytes.fromhex(shown.group(1)) in garbage + garbage
            again, _ = first_diagnosis(device, limit=0.5)
    assert again is None  # told once; repeated only every `repeat` (30 s) while it lasts


def test_a_valid_frame_clears_the_diagnosis() -> None:
    with WitMotionSim(baud=115200) as sim:
        device = open_device(f"witmotion:{sim.path}@115200")
        with device:
            assert collect(device, 1.0, min_samples=10)
            assert device.diagnose(time.monotonic() + 5) is None and device.watch.since is None


# --- foreign HID devices -----------------------------------------------------------------------------------
def dualshock4_reports(count: int, seed: int = 0) -> list[bytes]:
    """USB input reports 0x01 of a DualShock 4 lying on a table (protocols.md §5.2 layout)."""
    rng = np.random.default_rng(seed)
    reports = []
    for k in range(count):
        r = bytearray(64)
        r[0] = 0x01
        r[1:5] = bytes(int(v) for v in rng.integers(0x7C, 0x84, 4))  # sticks near centre
        r[5] = 0x08  # d-pad released
        r[7] = (k << 2) & 0xFC  # report counter
        struct.pack_into("<HB", r, 10, (k * 1250) & 0xFFFF, 0x1A)  # timestamp, temperature
        gyro = rng.integers(-6, 7, 3)
        acc = np.array([0, 8192, 0]) + rng.integers(-40, 41, 3)
        struct.pack_into("<3h3h", r, 13, *(int(v) for v in gyro), *(int(v) for v in acc))
        r[30] = 0x1B  # battery + cable
        r[35] = r[39] = 0x80  # no finger on the touch pad
        reports.append(bytes(r))
    return reports


def test_foreign_hid_ids_are_refused_in_one_line() -> None:
    with pytest.raises(DeviceRefused, match=r"054c:05c4 .*is not a SlimeVR receiver") as info:
        open_device("slimevr-hid:054c:05c4", device=FakeHidDevice([]))
    assert "\n" not in str(info.value)


def test_dualshock4_reports_through_a_hidraw_path_are_refused() -> None:
    fake = FakeHidDevice(dualshock4_reports(40))
    device = open_device("slimevr-hid:/dev/hidraw7", device=fake)
    device.open()
    with pytest.raises(DeviceRefused, match=r"slimevr-hid:/dev/hidraw7: report 1 is not a SlimeVR receiver report"):
        for _ in range(10):
            device.read(0.01)
    assert device.protocol.addresses == {}  # not one "tracker registration" taken from the game pad


def test_real_receiver_reports_pass_probation() -> None:
    reports = [b"".join(slimevr.registration_record(t, 0xA0B0C0D0E000 + t) for t in range(4))]
    reports += [b"".join(slimevr.full_record(t, [1, 0, 0, 0], [0, 0, 0]) for t in range(4)) for _ in range(20)]
    device = open_device("slimevr-hid:/dev/hidraw7", device=FakeHidDevice(reports))
    with device:
        samples = collect(device, 0.3)
    assert device.accepted and len(samples) == 80  # nothing held back during probation is lost


# --- Xsens -----------------------------------------------------------------------------------------------
class ShakenXsens(XsensSim):
    """An MTi during a hard shake: samples 40..59 clip the accelerometer, 60..69 the filter is not valid."""

    def mtdata2(self, k: int) -> bytes:
        message = super().mtdata2(k)
        status = 0x3
        if 40 <= k < 60:
            status |= 1 << 9 | 1 << 19  # accelerometer y clipping + clipping indication
        if 60 <= k < 70:
            status &= ~0x2  # filter not valid
        old = xsens.mtdata2_item(xsens.STATUS_WORD, struct.pack(">I", 0x3))
        payload = xsens.XbusFramer(xsens.ProtocolStats()).feed(message)[0].data
        return xsens.build_message(xsens.MTDATA2, payload.replace(old, xsens.mtdata2_item(
            xsens.STATUS_WORD, struct.pack(">I", status))))


def test_status_word_clipping_and_invalid_filter_become_sample_flags() -> None:
    with ShakenXsens() as sim:
        device = open_device(f"xsens:{sim.path}")
        with device:
            samples = collect(device, 3.0, min_samples=90)
            status = device.status()
    assert len(samples) >= 80
    flags = np.array([s.flags for s in samples])
    first = sim.k - len(samples)  # a few may have been sent before the driver listened; align by count
    assert flags.any() and set(np.unique(flags)) <= {0, SampleFlag.CLIPPED, SampleFlag.FILTER_INVALID}
    assert (flags == SampleFlag.CLIPPED).sum() == 20 and (flags == SampleFlag.FILTER_INVALID).sum() == 10, first
    assert status["clipped"] == 20 and status["filter_invalid"] == 10


@pytest.mark.parametrize(("items", "named"), [
    ([(xsens.EULER_ANGLES, 100), (xsens.ACCELERATION, 100)], "EulerAngles 0x2030"),
    ([(xsens.ROTATION_MATRIX, 100), (xsens.ACCELERATION, 100)], "RotationMatrix 0x2020"),
    ([(xsens.QUATERNION, 100)], "not Acceleration 0x4020"),
])  # fmt: skip
def test_unusable_mti_output_configuration_gets_one_clear_line(items, named) -> None:
    class OtherOutputs(XsensSim):
        def mtdata2(self, k: int) -> bytes:
            payload = xsens.mtdata2_item(xsens.PACKET_COUNTER, struct.pack(">H", k))
            for xdi, _ in items:
                count = {xsens.EULER_ANGLES: 3, xsens.ROTATION_MATRIX: 9, xsens.ACCELERATION: 3}.get(xdi, 4)
                values = [1.0, 0.0, 0.0, 0.0] if xdi == xsens.QUATERNION else [0.1] * count
                payload += xsens.mtdata2_item(xdi, xsens.encode_values(values, 0))
            return xsens.build_message(xsens.MTDATA2, payload)

    with OtherOutputs() as sim:
        device = open_device(f"xsens:{sim.path}", configure=False)  # configured in MT Manager by the user
        messages = []
        with device:
            deadline = time.monotonic() + 1.5
            while time.monotonic() < deadline:
                assert device.read(0.05) == []
                message = device.diagnose(time.monotonic())
                if message:
                    messages.append(message)
    assert len(messages) == 1, messages
    assert named in messages[0] and "drop configure=false" in messages[0] and "\n" not in messages[0]


# --- outages ---------------------------------------------------------------------------------------------
def test_hub_reboot_keeps_wall_clock_time() -> None:
    """A hub that restarts (t_us back near 0) 3.8 s after its last frame: the stream's time moves on 3.8 s."""
    proto = hub.HubProtocol()
    readings = [hub.HubReading([1, 0, 0, 0], [0, 0, 9.81])] * 6
    times = []
    for k in range(60):  # 1 s at 60 Hz, t_us starting well into the hub's uptime
        for s in proto.feed(hub.encode_frame(k, 50_000_000 + round(k * 1e6 / 60), readings), 100.0 + k / 60):
            times.append(s.device_time)
    last = times[-1]
    after = []
    for k in range(60):  # rebooted: counters from 0, first frame 3.8 s after the last one on the host clock
        got = proto.feed(hub.encode_frame(k, round(k * 1e6 / 60), readings), 100.0 + 59 / 60 + 3.8 + k / 60)
        after.extend(s.device_time for s in got)
    assert proto.stats.clock_resets == 1
    assert after[0] - last == pytest.approx(3.8, abs=1e-3)
    assert np.all(np.diff(np.unique(after)) > 0) and len(np.unique(after)) == 60
    # through the assembler: the grid is re-anchored after the outage and the frame time jumps with it
    assembler = FrameAssembler()
    proto2 = hub.HubProtocol()
    frame_times = []
    for k in range(120):
        t_us = 50_000_000 + round(k * 1e6 / 60) if k < 60 else round((k - 60) * 1e6 / 60)
        host = 100.0 + k / 60 + (3.8 if k >= 60 else 0.0)
        for s in proto2.feed(hub.encode_frame(k, t_us, readings), host):
            frame_times.extend(f.time for f in assembler.add(s))
    gaps = np.diff(frame_times)
    assert assembler.resyncs == 1 and gaps.max() == pytest.approx(3.8 + 1 / 60, abs=0.02)


@pytest.mark.parametrize("spec", ["/dev/ttyUSB0@99999999999", "witmotion:/dev/ttyUSB0@99999999999",
                                  "xsens:/dev/ttyUSB0@20", "bno08x:/dev/ttyUSB0@13000000"])
def test_baud_rates_are_validated_up_front(spec: str) -> None:
    with pytest.raises(DeviceError, match="baud rate .* out of range") as info:
        open_device(spec)
    assert "\n" not in str(info.value)


def test_missing_device_path_is_known_before_opening(tmp_path) -> None:
    from prosip.daemon.reader import missing_path

    path = tmp_path / "ttyUSB9"
    device = open_device(f"witmotion:{path}@115200")
    assert missing_path(device) == str(path)
    master, slave = os.openpty()
    try:
        path.symlink_to(os.ttyname(slave))
        assert missing_path(device) is None
    finally:
        os.close(master)
        os.close(slave)
