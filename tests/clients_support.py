"""Test support for the client tests: a real ZeroMQ PUB socket speaking the daemon's pose schema.

Until (and besides) the real daemon, the client tests need a pose source whose motion is known
exactly; this one publishes a seeded, smooth motion (arms waving, knees bending, the body turning a
little) with joint positions from forward kinematics on an SMPL-like rest skeleton.
"""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zmq

from prosip.features import local_to_global
from prosip.rotations import matrix_to_axis_angle, rot_x, rot_y, rot_z
from prosip.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

#: Approximate SMPL neutral rest offsets (child joint minus parent joint, metres, M axes).
REST_OFFSETS = np.array([
    [0.0, 0.0, 0.0], [0.06, -0.09, -0.01], [-0.06, -0.09, -0.01], [0.0, 0.11, -0.03],
    [0.04, -0.38, 0.0], [-0.04, -0.38, 0.0], [0.0, 0.14, 0.01], [-0.01, -0.40, -0.04],
    [0.01, -0.40, -0.04], [0.0, 0.06, 0.0], [0.02, -0.06, 0.12], [-0.02, -0.06, 0.12],
    [0.0, 0.21, -0.03], [0.08, 0.12, -0.02], [-0.08, 0.12, -0.02], [0.0, 0.09, 0.05],
    [0.12, 0.04, -0.01], [-0.12, 0.04, -0.01], [0.26, -0.01, -0.02], [-0.26, -0.01, -0.02],
    [0.25, 0.01, 0.0], [-0.25, 0.01, 0.0], [0.08, -0.01, -0.01], [-0.08, -0.01, -0.01],
])  # fmt: skip

J = {name: i for i, name in enumerate(JOINT_NAMES)}


def forward_kinematics(local_rot: np.ndarray, offsets: np.ndarray = REST_OFFSETS) -> np.ndarray:
    """Root-relative joint positions (24, 3) in M axes, root rotation included."""
    glob = local_to_global(local_rot)
    joints = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        joints[j] = joints[PARENTS[j]] + glob[PARENTS[j]] @ offsets[j]
    return joints


def wave_pose(t: float, amplitude: float = 1.0) -> np.ndarray:
    """Local rotations (24, 3, 3) of a smooth test motion at time t (s); t = 0 is exactly the T-pose."""
    local = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
    s = amplitude * np.sin(2 * np.pi * 0.5 * t)
    local[J["left_shoulder"]] = rot_z(0.7 * s)  # +z rotation lifts the left arm (+x) towards +y
    local[J["right_shoulder"]] = rot_z(0.5 * s)
    local[J["left_elbow"]] = rot_y(-0.6 * abs(s))
    local[J["left_knee"]] = rot_x(0.5 * abs(s))  # +x rotation swings the shank backwards
    local[J["left_hip"]] = rot_x(-0.4 * abs(s))
    local[J["spine2"]] = rot_x(0.1 * s)
    local[J["head"]] = rot_y(0.3 * s)
    local[0] = rot_y(0.25 * s)
    return local


def pose_message(seq: int, t: float, local_rot: np.ndarray, stale=(False,) * 6, latency_ms: float = 4.5,
                 trans: np.ndarray | None = None) -> dict:
    """A pose payload exactly as the daemon publishes it (schema version 1)."""
    msg = {
        "v": 1,
        "seq": seq,
        "t": t,
        "pose": matrix_to_axis_angle(local_rot).ravel().tolist(),
        "joints": forward_kinematics(local_rot).ravel().tolist(),
        "stale": [bool(s) for s in stale],
        "latency_ms": latency_ms,
    }
    if trans is not None:
        msg["trans"] = [float(x) for x in trans]
    return msg


class FakeDaemon:
    """Publishes `wave_pose` at `fps` on a real PUB socket in a thread, plus a status once a second."""

    def __init__(self, endpoint: str = "tcp://127.0.0.1:*", fps: float = 60.0, stale_slot: int | None = None,
                 amplitude: float = 1.0, frozen_at: float | None = None, curve_secret_file=None) -> None:
        self._ctx = zmq.Context()
        self._sock = self._ctx.socket(zmq.PUB)
        self._sock.setsockopt(zmq.LINGER, 0)
        if curve_secret_file is not None:  # encrypted like prosipd --curve-secret-key (any client key)
            from zmq.auth import load_certificate

            public, secret = load_certificate(str(curve_secret_file))
            self._sock.curve_secretkey = secret
            self._sock.curve_publickey = public
            self._sock.curve_server = True
        self._sock.bind(endpoint)
        self.endpoint = self._sock.getsockopt(zmq.LAST_ENDPOINT).decode()
        self.fps = fps
        self.stale_slot = stale_slot
        self.amplitude = amplitude
        self.frozen_at = frozen_at  # publish the pose of this time in every frame (a still body)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> FakeDaemon:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self._sock.close()
        self._ctx.term()

    def _run(self) -> None:
        start = time.monotonic()
        last_status = -1.0
        seq = 0
        while not self._stop.is_set():
            t = seq / self.fps
            stale = [i == self.stale_slot for i in range(6)]
            pose = wave_pose(t if self.frozen_at is None else self.frozen_at, self.amplitude)
            payload = pose_message(seq, t, pose, stale=stale)
            self._sock.send_multipart([b"pose", msgpack.packb(payload)])
            self.sent += 1
            now = time.monotonic()
            if now - last_status >= 1.0:
                status = {"sensors": [{"site": i, "rate_hz": 0.0 if i == self.stale_slot else 60.0, "drops": 0}
                                      for i in range(6)], "model": "test-wave", "calibration": "identity"}
                self._sock.send_multipart([b"status", msgpack.packb(status)])
                last_status = now
            seq += 1
            delay = start + seq / self.fps - time.monotonic()
            if delay > 0:
                self._stop.wait(delay)


def free_tcp_endpoint() -> str:
    """A loopback TCP endpoint nobody listens on right now."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{sock.getsockname()[1]}"


class RealDaemon:
    """`prosipd --device mock` (or `prosip-replay FILE --loop`) with the given model, on a free loopback port."""

    def __init__(self, model: Path, *extra: str, device: str = "mock", replay: Path | None = None) -> None:
        self.endpoint = free_tcp_endpoint()
        common = ["--model", str(model), "--endpoint", self.endpoint, "--log-level", "warning", *extra]
        if replay is None:
            entry, args = "main", ["--device", device]
        else:  # prosip-replay FILE --loop: the recording plays again and again
            entry, args = "replay_main", [str(replay), "--loop"]
        self.command = [sys.executable, "-c", f"from prosip.daemon.main import {entry}; raise SystemExit({entry}())",
                        *args, *common]
        self.proc: subprocess.Popen | None = None
        self._log = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (lives as long as the daemon; not a pipe,
        # which would stall the daemon once full)

    def __enter__(self) -> RealDaemon:
        self.proc = subprocess.Popen(self.command, stdout=subprocess.DEVNULL, stderr=self._log, text=True)
        return self

    def log(self) -> str:
        self._log.seek(0)
        return self._log.read()

    def stop(self) -> str:
        """SIGTERM (the daemon's clean stop: recording flushed) and return its log."""
        assert self.proc is not None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        return self.log()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def write_toy_smpl(path: Path) -> np.ndarray:
    """A tiny SMPL-format .npz: a 4 cm box of 8 vertices around each rest joint, skinned to that joint.

    Returns the rest joints (24, 3). The J_regressor averages each box, so SMPL's joint regression
    gives back exactly the rest joints of REST_OFFSETS (the fake daemon's skeleton).
    """
    rest = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        rest[j] = rest[PARENTS[j]] + REST_OFFSETS[j]
    rest += [0.0, 0.93, 0.0]
    corners = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], dtype=float) * 0.02
    vertices = (rest[:, None, :] + corners[None]).reshape(-1, 3)
    box_faces = np.array([[0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
                          [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3]])
    faces = np.concatenate([box_faces + 8 * j for j in range(NUM_JOINTS)])
    weights = np.repeat(np.eye(NUM_JOINTS), 8, axis=0)
    regressor = weights.T / 8.0
    kintree = np.array([[2**32 - 1, *PARENTS[1:]], list(range(NUM_JOINTS))], dtype=np.int64)
    np.savez(path, v_template=vertices, shapedirs=np.zeros((len(vertices), 3, 10)), J_regressor=regressor,
             weights=weights, f=faces, kintree_table=kintree)
    return rest
