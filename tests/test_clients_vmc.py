"""prosip-vmc: VMC packets received and decoded on loopback by a python-osc server."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import numpy as np
import pytest
from clients_support import REST_OFFSETS, FakeDaemon, pose_message, wave_pose
from pythonosc.dispatcher import Dispatcher
from pythonosc.osc_server import ThreadingOSCUDPServer

from prosip.clients.posestream import decode_pose
from prosip.clients.vmc import UNITY_BONES, VmcSender, main, parse_target, to_unity_position, to_unity_quaternion
from prosip.rotations import quat_to_matrix, rot_z


class Receiver:
    """A VMC receiver on a free loopback port that records every (address, args) it decodes."""

    def __init__(self) -> None:
        self.messages: list[tuple[str, tuple]] = []
        dispatcher = Dispatcher()
        dispatcher.set_default_handler(lambda address, *args: self.messages.append((address, args)))
        self.server = ThreadingOSCUDPServer(("127.0.0.1", 0), dispatcher)
        self.port = self.server.server_address[1]
        self._thread = threading.Thread(target=self.server.serve_forever, daemon=True)

    def __enter__(self) -> Receiver:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.shutdown()
        self.server.server_close()

    def wait(self, address: str, count: int, timeout: float = 10.0) -> list[tuple]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            found = [args for a, args in list(self.messages) if a == address]
            if len(found) >= count:
                return found
            time.sleep(0.02)
        raise AssertionError(f"only {len(found)} {address} messages arrived")


def unity_quat_to_matrix(xyzw) -> np.ndarray:
    x, y, z, w = xyzw
    return quat_to_matrix(np.array([w, x, y, z]))


def test_unity_conversion_keeps_the_motion():
    # Left arm raised by +z in M: in Unity axes the left arm points along -x and must then point up.
    lift = rot_z(0.8)
    left_arm_m = np.array([1.0, 0.0, 0.0])
    raised_m = lift @ left_arm_m
    r_unity = unity_quat_to_matrix(to_unity_quaternion(lift))
    raised_unity = r_unity @ to_unity_position(left_arm_m)
    np.testing.assert_allclose(raised_unity, to_unity_position(raised_m), atol=1e-12)
    assert raised_unity[0] < 0 and raised_unity[1] > 0.7
    rng = np.random.default_rng(0)
    for _ in range(20):  # S R S for random rotations and vectors
        q = rng.normal(size=4)
        rot = quat_to_matrix(q / np.linalg.norm(q))
        v = rng.normal(size=3)
        np.testing.assert_allclose(unity_quat_to_matrix(to_unity_quaternion(rot)) @ to_unity_position(v),
                                   to_unity_position(rot @ v), atol=1e-12)


def test_vmc_bundle_names_and_values():
    local = wave_pose(0.4)
    frame = decode_pose(pose_message(3, 0.05, local, stale=[False, False, True, False, False, False]))
    with Receiver() as receiver:
        sender = VmcSender("127.0.0.1", receiver.port)
        sender.send(frame)
        bones = receiver.wait("/VMC/Ext/Bone/Pos", len(UNITY_BONES))
        ok = receiver.wait("/VMC/Ext/OK", 1)
        stamps = receiver.wait("/VMC/Ext/T", 1)
        root = receiver.wait("/VMC/Ext/Root/Pos", 1)
    by_name = {args[0]: np.array(args[1:], dtype=np.float64) for args in bones}
    assert set(by_name) == set(UNITY_BONES.values())
    assert {"Hips", "LeftUpperArm", "RightLowerLeg", "Head", "UpperChest"} <= set(by_name)
    smpl_index = {name: i for i, name in enumerate(UNITY_BONES)}
    for smpl, unity in UNITY_BONES.items():
        values = by_name[unity]
        assert values.shape == (7,)
        expected_rot = np.diag([-1.0, 1, 1]) @ local[smpl_index[smpl]] @ np.diag([-1.0, 1, 1])
        np.testing.assert_allclose(unity_quat_to_matrix(values[3:]), expected_rot, atol=1e-5)
    # bone positions: the rest offsets (x flipped); Hips stands at the skeleton's pelvis height
    np.testing.assert_allclose(by_name["LeftLowerArm"][:3], REST_OFFSETS[18] * [-1, 1, 1], atol=1e-5)
    assert by_name["LeftLowerArm"][0] < 0, "the left elbow lies on Unity's -x side"
    np.testing.assert_allclose(by_name["Hips"][:3], [0.0, 0.93, 0.0], atol=1e-5)
    assert ok[0] == (1, 3, 0, 0), "loaded, calibrated, normal mode, tracking lost (a stale sensor)"
    assert isinstance(stamps[0][0], float)
    assert root[0][0] == "root" and np.allclose(root[0][1:], [0, 0, 0, 0, 0, 0, 1], atol=1e-6)


def test_vmc_datagrams_fit_an_ethernet_mtu():
    """Every datagram on the wire is under 1,400 bytes; together they carry the whole frame, in order."""
    import socket

    from pythonosc.osc_bundle import OscBundle

    from prosip.clients.vmc import MAX_DATAGRAM_BYTES

    frame = decode_pose(pose_message(3, 0.05, wave_pose(0.4)))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:
        raw.bind(("127.0.0.1", 0))
        raw.settimeout(5.0)
        sender = VmcSender("127.0.0.1", raw.getsockname()[1])
        sender.send(frame)
        sender.send(frame)
        datagrams = []
        raw.settimeout(0.5)
        while True:
            try:
                datagrams.append(raw.recv(65536))
            except TimeoutError:
                break
    assert MAX_DATAGRAM_BYTES <= 1400
    assert len(datagrams) >= 4 and len(datagrams) % 2 == 0, "each frame goes out as several bundles"
    assert max(len(d) for d in datagrams) <= MAX_DATAGRAM_BYTES
    per_frame = len(datagrams) // 2
    addresses = []
    for dgram in datagrams[:per_frame]:
        assert OscBundle.dgram_is_bundle(dgram)
        bundle = OscBundle(dgram)
        addresses += [(m.address, m.params[0]) for m in bundle]
    expected = [("/VMC/Ext/Root/Pos", "root")] + [("/VMC/Ext/Bone/Pos", b) for b in UNITY_BONES.values()]
    assert addresses[: len(expected)] == expected
    assert [a for a, _ in addresses[len(expected):]] == ["/VMC/Ext/OK", "/VMC/Ext/T"]


def test_prosip_vmc_relays_the_daemon_stream():
    with Receiver() as receiver, FakeDaemon() as daemon:
        assert main(["--endpoint", daemon.endpoint, "--target", f"127.0.0.1:{receiver.port}",
                     "--frames", "30", "--idle-timeout", "10"]) == 0
        heads = receiver.wait("/VMC/Ext/Bone/Pos", 30 * len(UNITY_BONES))
        oks = receiver.wait("/VMC/Ext/OK", 30)
    assert all(args == (1, 3, 0, 1) for args in oks)
    head_quats = np.array([args[4:] for args in heads if args[0] == "Head"])
    assert len(head_quats) == 30 and np.ptp(head_quats, axis=0).max() > 1e-3, "the head turns"


@pytest.mark.parametrize(("target", "problem"), [("nohost", "HOST:PORT"), ("h:x", "not a number"),
                                                 ("h:70000", "out of range")])
def test_bad_target_is_a_one_line_error(target, problem):
    with pytest.raises(Exception, match=problem):
        parse_target(target)
    result = subprocess.run([sys.executable, "-m", "prosip.clients.vmc", "--target", target],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2 and problem in result.stderr and result.stderr.count("\n") == 1
