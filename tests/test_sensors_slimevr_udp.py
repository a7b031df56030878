"""SlimeVR Wi-Fi trackers over UDP: the documented vectors, the server's behaviour on a real loopback
socket (handshake, keep-alive, ordering, reboots, stale trackers, bad packets), and six simulated trackers."""

from __future__ import annotations

import collections
import logging
import math
import re
import socket
import struct
import time
from pathlib import Path

import numpy as np
import pytest

from prosip.drivers import slimevr_udp as udp
from prosip.drivers.base import open_device
from prosip.errors import DeviceError
from prosip.rotations import quat_to_matrix
from prosip.tools import slimevr_sim as sim
from prosip.types import AccFrame

DOC = Path(__file__).resolve().parents[1] / "docs" / "SENSORS.md"
MAC = "02:5e:10:00:00:10"


def doc_hex(name: str) -> bytes:
    match = re.search(rf"```hex {re.escape(name)}\n(.*?)```", DOC.read_text(), re.S)
    assert match, f"vector {name} missing from {DOC}"
    return bytes.fromhex(match.group(1))


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def collect(device, seconds: float) -> list:
    out: list = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        out += device.read(0.05)
    return out


class RawTracker:
    """A hand-driven tracker socket: send exact bytes, read what the server sent back."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(1.0)

    def send(self, data: bytes) -> None:
        self.sock.sendto(data, ("127.0.0.1", self.port))

    def recv(self) -> bytes:
        return self.sock.recvfrom(2048)[0]

    def recv_kind(self, kind: int, timeout: float = 2.0) -> bytes:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            data = self.recv()
            if len(data) >= 4 and struct.unpack_from(">i", data)[0] == kind:
                return data
        raise AssertionError(f"no packet of type {kind} from the server")

    def close(self) -> None:
        self.sock.close()


def wait_for(predicate, timeout: float = 3.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError("condition not met in time")


# --- the documented bytes ---------------------------------------------------------------------------
def test_documented_tracker_packets_decode() -> None:
    kind, number, [(k, payload)] = udp.split_datagram(doc_hex("slimevr-udp-handshake"))
    assert (kind, number, k) == (udp.HANDSHAKE, 0, udp.HANDSHAKE)
    assert udp.decode_handshake(payload) == udp.Handshake(board=9, imu=4, mcu=2, firmware_build=17, firmware="0.5.3",
                                                          mac=MAC)
    _, number, [(_, payload)] = udp.split_datagram(doc_hex("slimevr-udp-rotation"))
    sensor, data_type, quat, accuracy = udp.decode_rotation_data(payload)
    assert (number, sensor, data_type, accuracy) == (42, 0, udp.DATA_NORMAL, 0)
    np.testing.assert_array_equal(quat, [1, 0, 0, 0])  # w-first
    _, number, [(_, payload)] = udp.split_datagram(doc_hex("slimevr-udp-accel"))
    sensor, acc = udp.decode_accel(payload)
    assert number == 8 and sensor == 0 and acc == pytest.approx([0, 0, 9.80665], abs=1e-5)
    _, number, [(_, payload)] = udp.split_datagram(doc_hex("slimevr-udp-compact"))
    sensor, quat, acc = udp.decode_rotation_and_acceleration(payload)
    assert number == 7 and quat == pytest.approx([32767 / 32768, 0, 0, 0]) and acc == pytest.approx([0, 0, 1255 / 128])
    kind, number, inner = udp.split_datagram(doc_hex("slimevr-udp-bundle"))
    assert (kind, number, [k for k, _ in inner]) == (udp.BUNDLE, 10, [udp.ROTATION_DATA, udp.ACCEL])
    sensor, _, quat, accuracy = udp.decode_rotation_data(inner[0][1])
    assert sensor == 1 and accuracy == 3 and quat == pytest.approx([math.sqrt(0.5), math.sqrt(0.5), 0, 0], abs=1e-7)
    assert udp.decode_accel(inner[1][1])[0] == 1
    assert udp.decode_accel(inner[1][1])[1] == pytest.approx([0.5, -0.25, 1.0])
    _, number, [(_, payload)] = udp.split_datagram(doc_hex("slimevr-udp-sensor-info"))
    assert number == 5 and udp.decode_sensor_info(payload) == (0, 1, 4)
    _, number, [(kind, payload)] = udp.split_datagram(doc_hex("slimevr-udp-legacy-rotation"))
    assert (kind, number) == (udp.ROTATION, 11)
    np.testing.assert_array_equal(udp.decode_legacy_rotation(payload), [1, 0, 0, 0])
    assert udp.split_datagram(doc_hex("slimevr-udp-heartbeat")) == (udp.HEARTBEAT, 12, [(udp.HEARTBEAT, b"")])


def test_server_and_simulator_encoders_match_the_documented_bytes() -> None:
    assert doc_hex("slimevr-udp-server-handshake") == udp.HANDSHAKE_REPLY
    assert udp.server_packet(udp.SERVER_HEARTBEAT, 1) == doc_hex("slimevr-udp-server-heartbeat")
    assert udp.server_packet(udp.PING_PONG, 2, struct.pack(">i", 0x12345678)) == doc_hex("slimevr-udp-server-ping")
    assert udp.server_packet(udp.SENSOR_INFO, 3, bytes([0, 1])) == doc_hex("slimevr-udp-server-sensor-ack")
    mac = bytes.fromhex(MAC.replace(":", ""))
    assert sim.handshake(9, 4, 2, 17, "0.5.3", mac) == doc_hex("slimevr-udp-handshake")
    identity = np.array([1.0, 0, 0, 0])
    assert sim.packet(17, 42, sim.rotation_payload(0, identity, 0)) == doc_hex("slimevr-udp-rotation")
    assert sim.packet(4, 8, sim.accel_payload(np.array([0, 0, 9.80665]), 0)) == doc_hex("slimevr-udp-accel")
    compact = sim.compact_payload(0, np.array([32767 / 32768, 0, 0, 0]), np.array([0, 0, 1255 / 128]))
    assert sim.packet(23, 7, compact) == doc_hex("slimevr-udp-compact")
    q = np.array([math.sqrt(0.5), math.sqrt(0.5), 0, 0])
    inner = [(17, sim.rotation_payload(1, q, 3)), (4, sim.accel_payload(np.array([0.5, -0.25, 1.0]), 1))]
    assert sim.bundle(10, inner) == doc_hex("slimevr-udp-bundle")


def test_malformed_datagrams_raise_only_malformed_packet() -> None:
    for data in (b"", b"\x00\x00\x00\x11", doc_hex("slimevr-udp-rotation")[:20]):
        with pytest.raises(udp.MalformedPacket):
            _, _, [(kind, payload)] = udp.split_datagram(data)
            udp.decode_rotation_data(payload)
    bad_bundle = bytearray(doc_hex("slimevr-udp-bundle"))
    bad_bundle[13] = 0xFF  # first inner length runs past the end
    with pytest.raises(udp.MalformedPacket):
        udp.split_datagram(bytes(bad_bundle))
    with pytest.raises(udp.MalformedPacket):
        udp.decode_handshake(struct.pack(">7i", 9, 4, 2, 0, 0, 0, 1) + b"\x09abc")  # string too short


def test_gravity_is_restored_from_the_quaternion() -> None:
    rng = np.random.default_rng(3)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        linear = rng.normal(size=3)
        f = udp.restore_gravity(q, linear)
        # in the tracker's z-up world: specific force = linear acceleration + g up
        np.testing.assert_allclose(quat_to_matrix(q) @ f, quat_to_matrix(q) @ linear + [0, 0, udp.GRAVITY], atol=1e-9)


# --- specs ------------------------------------------------------------------------------------------
@pytest.mark.parametrize(("address", "expected"), [
    ("", ("127.0.0.1", 6969, None)),
    ("7000", ("127.0.0.1", 7000, None)),
    ("0.0.0.0:6969", ("0.0.0.0", 6969, None)),
    ("[::1]:7001", ("::1", 7001, None)),
    ("192.168.1.5", ("192.168.1.5", 6969, None)),
    ("02:5E:10:00:00:10", ("127.0.0.1", 6969, MAC)),
    ("025e10000010", ("127.0.0.1", 6969, MAC)),
    ("7000:02-5e-10-00-00-10", ("127.0.0.1", 7000, MAC)),
    ("0.0.0.0:7000:02:5e:10:00:00:10/1", ("0.0.0.0", 7000, MAC + "/1")),
    ("02:5e:10:00:00:10/0", ("127.0.0.1", 6969, MAC)),
])  # fmt: skip
def test_address_forms(address: str, expected: tuple) -> None:
    assert udp.parse_address(address) == expected


@pytest.mark.parametrize("address", ["99999", "a:b:c", "7000:02:5e:10:00:00:10/300", "host:"])
def test_bad_addresses_are_one_line_errors(address: str) -> None:
    with pytest.raises(DeviceError) as err:
        udp.parse_address(address)
    assert "slimevr-udp:" in str(err.value) and "\n" not in str(err.value)


def test_non_loopback_needs_the_remote_opt_in() -> None:
    with pytest.raises(DeviceError, match="needs --allow-remote"):
        open_device("slimevr-udp:0.0.0.0:6969")
    assert open_device("slimevr-udp:0.0.0.0:6969", allow_remote=True).host == "0.0.0.0"  # built, not bound
    with pytest.raises(DeviceError, match="a site needs one tracker"):
        open_device("slimevr-udp:7000", site="head")
    with pytest.raises(DeviceError, match="unknown option"):
        open_device("slimevr-udp", colour="red")
    with pytest.raises(DeviceError, match="not a tracker MAC"):
        open_device("slimevr-udp", trackers={"head": "head"})


# --- the server on a real socket ----------------------------------------------------------------------
def test_handshake_keepalive_ordering_and_bad_packets_over_loopback() -> None:
    port = free_udp_port()
    device = open_device(f"slimevr-udp:{port}", trackers={MAC: "head"}, heartbeat_interval=0.1, ping_interval=0.1)
    device.open()
    tracker, stranger = RawTracker(port), RawTracker(port)
    try:
        tracker.send(doc_hex("slimevr-udp-handshake"))
        assert tracker.recv() == doc_hex("slimevr-udp-server-handshake")
        tracker.send(doc_hex("slimevr-udp-sensor-info"))
        assert tracker.recv_kind(udp.SENSOR_INFO)[12:] == bytes([0, 1])  # acknowledged
        tracker.send(doc_hex("slimevr-udp-accel"))  # #8
        tracker.send(doc_hex("slimevr-udp-rotation"))  # #42
        tracker.send(doc_hex("slimevr-udp-rotation"))  # #42 again: duplicate
        tracker.send(doc_hex("slimevr-udp-compact"))  # #7: late, dropped
        tracker.send(b"\x00\x00\x00\x11\x00")  # malformed
        tracker.send(udp.server_packet(77, 50, b"??"))  # unknown type
        tracker.send(udp.server_packet(12, 51, struct.pack(">2f", 4.1, 0.9)))  # battery: ignored
        stranger.send(doc_hex("slimevr-udp-rotation"))  # no handshake from this address
        ping = tracker.recv_kind(udp.PING_PONG)
        tracker.send(ping)  # echo, as the firmware does
        assert tracker.recv_kind(udp.SERVER_HEARTBEAT)[:4] == b"\x00\x00\x00\x01"
        wait_for(lambda: device.status()["ignored"] == 1 and device.status()["trackers"][MAC]["ping_ms"] is not None)
        (sample,) = device.read(0.5)
        status = device.status()
    finally:
        tracker.close()
        stranger.close()
        device.close()
    assert sample.sensor_id == f"slimevr-udp:{MAC}" and sample.site == 4
    np.testing.assert_allclose(sample.quat, [1, 0, 0, 0])
    # linear (0, 0, 9.80665) + gravity restored for an upright tracker
    assert sample.acc == pytest.approx([0, 0, 9.80665 + udp.GRAVITY], abs=1e-4)
    assert sample.acc_frame is AccFrame.SENSOR and sample.acc_includes_gravity
    assert sample.device_time == sample.host_time
    info = status["trackers"][MAC]
    assert (info["site"], info["board"], info["imu"]) == ("head", "SlimeVR (9)", "BNO085 (4)")
    assert info["firmware"] == "0.5.3" and info["duplicates"] == 1 and info["out_of_order"] == 1
    assert info["lost"] == (8 - 5 - 1) + (42 - 8 - 1) + (50 - 42 - 1)  # sensor info #5, #8, #42, #50
    assert info["sensors"]["0"] == {"status": "ok", "imu": "BNO085 (4)", "acceleration": True, "samples": 1}
    assert status["malformed"] == 1 and status["unknown_types"] == 1 and status["unknown_senders"] == 1
    assert 0 <= info["ping_ms"] < 1000


def test_reboot_and_reconnect_are_told_apart(caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    device = open_device(f"slimevr-udp:{port}")
    device.open()
    caplog.set_level(logging.INFO, logger="prosip.drivers.slimevr_udp")
    tracker = RawTracker(port)
    rotation = doc_hex("slimevr-udp-rotation")[12:]
    try:
        for number in (1, 2, 3):
            if number == 1:
                tracker.send(doc_hex("slimevr-udp-handshake"))
                tracker.recv()
            tracker.send(udp.server_packet(udp.ROTATION_DATA, 100 + number, rotation))
        tracker.send(doc_hex("slimevr-udp-handshake"))  # Wi-Fi dropped: numbers continue
        tracker.recv()
        tracker.send(udp.server_packet(udp.ROTATION_DATA, 104, rotation))
        tracker.close()
        tracker = RawTracker(port)  # rebooted: a new source port, numbers from 1
        tracker.send(doc_hex("slimevr-udp-handshake"))
        assert tracker.recv() == udp.HANDSHAKE_REPLY
        for number in (1, 2):
            tracker.send(udp.server_packet(udp.ROTATION_DATA, number, rotation))
        wait_for(lambda: len(device.read(0.05)) == 0 and device.status()["trackers"][MAC]["reboots"] == 1)
        info = device.status()["trackers"][MAC]
    finally:
        tracker.close()
        device.close()
    assert info["handshakes"] == 3 and info["reconnects"] == 1 and info["reboots"] == 1
    assert info["duplicates"] == info["out_of_order"] == 0
    assert any("rebooted" in r.message and "recalibrate" in r.message for r in caplog.records)


def test_a_quiet_tracker_is_stale_with_its_site_named(caplog: pytest.LogCaptureFixture) -> None:
    port = free_udp_port()
    device = open_device(f"slimevr-udp:{port}:{MAC}", site="right_lower_leg", stale_after=0.2,
                         heartbeat_interval=0.05)
    assert device.status()["name"] == f"slimevr-udp:{port}:{MAC}"
    device.open()
    caplog.set_level(logging.INFO, logger="prosip.drivers.slimevr_udp")
    tracker = RawTracker(port)
    try:
        assert "right_lower_leg" in device.status()["waiting_for"]
        tracker.send(doc_hex("slimevr-udp-handshake"))
        tracker.recv()
        tracker.send(doc_hex("slimevr-udp-rotation"))
        assert [s.site for s in collect(device, 0.1)] == [3]
        wait_for(lambda: device.status()["trackers"][MAC]["stale"])
        info = device.status()["trackers"][MAC]
        assert info["site"] == "right_lower_leg" and info["quiet_s"] >= 0.2
        assert any("(right_lower_leg)" in r.message and "stale" in r.message for r in caplog.records)
        tracker.send(udp.server_packet(udp.ROTATION_DATA, 43, doc_hex("slimevr-udp-rotation")[12:]))
        wait_for(lambda: not device.status()["trackers"][MAC]["stale"])
    finally:
        tracker.close()
        device.close()


def test_site_devices_share_one_port_and_a_tracker_is_taken_once() -> None:
    port = free_udp_port()
    trackers = sim.TrackerSim(port, count=2, rate_hz=50, still_seconds=10)
    macs = [t.mac_text for t in trackers.trackers]
    left = open_device(f"slimevr-udp:{port}:{macs[0]}", site="left_forearm")
    right = open_device(f"slimevr-udp:{port}:{macs[1].upper()}", site=1)
    twice = open_device(f"slimevr-udp:{port}:{macs[1]}", site=1)
    left.open()
    right.open()
    try:
        with pytest.raises(DeviceError, match="already taken"):
            twice.open()
        trackers.start()
        got_left, got_right = collect(left, 0.8), collect(right, 0.2)
    finally:
        trackers.stop()
        left.close()
        right.close()
    assert got_left and {s.sensor_id for s in got_left} == {f"slimevr-udp:{macs[0]}"}
    assert {s.site for s in got_left} == {0}
    assert got_right and {s.sensor_id for s in got_right} == {f"slimevr-udp:{macs[1]}"}
    assert not udp._SERVERS  # the last close released the socket
    free = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    free.bind(("127.0.0.1", port))  # and the port is free again
    free.close()


def test_six_simulated_trackers_with_loss_reordering_and_a_reboot() -> None:
    port = free_udp_port()
    device = open_device(f"slimevr-udp:{port}")
    device.open()
    # still for longer than the deadline below: the last samples must still be the T-pose's
    trackers = sim.TrackerSim(port, rate_hz=100, still_seconds=60, loss=0.03, reorder=0.03, duplicate=0.02,
                              reboot={2: 1.0}, seed=5)
    wanted = {f"slimevr-udp:{t.mac_text}" for t in trackers.trackers}
    rebooted = trackers.trackers[2].mac_text
    trackers.start()
    try:
        # until every tracker has delivered > 100 samples (~1 s at 100 Hz, minus loss and the reboot) and the
        # server has seen the reboot: a slow or busy host delivers them later, not fewer
        samples: list = []
        counts: collections.Counter = collections.Counter()
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline:
            new = collect(device, 0.25)
            samples += new
            counts.update(s.sensor_id for s in new)
            status = device.status()
            if all(counts[k] > 100 for k in wanted) and status["trackers"].get(rebooted, {}).get("reboots"):
                break
        status = device.status()
    finally:
        trackers.stop()
        device.close()
    by_sensor = collections.defaultdict(list)
    for s in samples:
        by_sensor[s.sensor_id].append(s)
    assert set(by_sensor) == {f"slimevr-udp:{t.mac_text}" for t in trackers.trackers}
    for t in trackers.trackers:
        got = by_sensor[f"slimevr-udp:{t.mac_text}"]
        assert len(got) > 100, (t.style, len(got))  # > 1 s at 100 Hz, minus loss and a reboot
        assert all(b.device_time > a.device_time for a, b in zip(got, got[1:], strict=False))
        # still: the restored specific force is gravity, up in the tracker's world frame
        last = got[-1]
        np.testing.assert_allclose(quat_to_matrix(last.quat) @ last.acc, [0, 0, udp.GRAVITY], atol=0.1)
        info = status["trackers"][t.mac_text]
        assert info["reboots"] == (1 if t.index == 2 else 0)
        assert info["out_of_order"] + info["duplicates"] > 0 and info["lost"] > 0
        assert info["sensors"]["0"]["acceleration"]
    assert status["malformed"] == status["unknown_types"] == status["rejected_values"] == 0
    assert status["ignored"] > 0  # the battery packets


def test_list_devices_hears_announcing_trackers(monkeypatch: pytest.MonkeyPatch, capsys) -> None:
    import hid
    from serial.tools import list_ports

    from prosip.daemon.main import main

    port = free_udp_port()
    trackers = sim.TrackerSim(port, count=3, rate_hz=50)  # nobody answers: they keep announcing
    trackers.start()
    try:
        rows = udp.discover_trackers("127.0.0.1", port, seconds=0.6)
        monkeypatch.setattr(list_ports, "comports", lambda: [])
        monkeypatch.setattr(hid, "enumerate", lambda *a, **k: [])
        assert main(["--list-devices", "--listen", "0.5", "--device", f"slimevr-udp:{port}"]) == 0
    finally:
        trackers.stop()
    assert [r["mac"] for r in rows] == [t.mac_text for t in trackers.trackers]
    assert rows[0]["board"] == "SlimeVR (9)" and rows[1]["imu"] == "BMI160 (8)" and rows[2]["imu"] == "ICM42688 (10)"
    assert rows[0]["firmware"] == "0.5.3" and rows[0]["spec"] == f"slimevr-udp:{port}:{trackers.trackers[0].mac_text}"
    out = capsys.readouterr().out
    assert f"UDP 127.0.0.1:{port}" in out and trackers.trackers[2].mac_text in out and "firmware 0.5.3" in out
    assert "needs --allow-remote" in udp.list_trackers(["slimevr-udp:0.0.0.0:6969"], 0.1)
