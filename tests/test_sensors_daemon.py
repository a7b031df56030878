"""Six WitMotion sensors on six real ptys stream poses through prosipd to a ZeroMQ subscriber."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq
from sensors_support import WitMotionSim, stop_daemon

from prosip.drivers import witmotion
from prosip.rotations import matrix_to_quat, quat_to_matrix, rot_x, rot_z
from prosip.skeleton import SENSOR_SITES

GRAVITY = np.array([0.0, 0.0, 9.80665])  # specific force of a still sensor in its z-up world frame


class BodySensorSim(WitMotionSim):
    """A WitMotion strapped to a body: still T-pose for `still_seconds`, then a slow sway.

    Orientation and acceleration are consistent (acc = R_ISᵀ · g up), as a real still sensor's are;
    each sensor has its own mounting, and its z axis lies horizontal (the pelvis heading axis).
    """

    def __init__(self, mounting_deg: float, still_seconds: float = 2.0) -> None:
        super().__init__(baud=115200, rate_hz=100, rsw=0x0206)  # acc, gyro, quaternion
        self.q0 = matrix_to_quat(rot_z(math.radians(mounting_deg)) @ rot_x(math.radians(90)))
        self.still_ticks = int(still_seconds * self.rate_hz)

    def tick(self) -> None:
        if self.line_baud() != self.device_baud:
            return  # the port is not open at 115200 yet: the body "waits" (time starts when read)
        super().tick()

    def output_frames(self, k: int) -> bytes:
        # Scalar maths only: six of these run at 100 Hz in the test process next to the daemon.
        sway = 0.0 if k < self.still_ticks else 0.4 * math.sin(2 * math.pi * 0.5 * (k - self.still_ticks) / 100)
        cz, sz = math.cos(sway / 2), math.sin(sway / 2)
        w0, x0, y0, z0 = self.q0
        w, x, y, z = cz * w0 - sz * z0, cz * x0 - sz * y0, cz * y0 + sz * x0, cz * z0 + sz * w0  # qz ⊗ q0
        # R_ISᵀ · (0, 0, g) = g · (third row of R_IS)
        acc = 9.80665 * np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
        raw_acc = np.round(acc / (16 * 9.80665) * 32768).astype(int)
        raw_q = np.clip(np.round(np.array([w, x, y, z]) * 32768), -32768, 32767).astype(int)
        return (
            witmotion.build_frame(witmotion.ACC, (*raw_acc, 2500))
            + witmotion.build_frame(witmotion.GYRO, (0, 0, 0, 0))
            + witmotion.build_frame(witmotion.QUATERNION, tuple(raw_q))
        )


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_six_witmotion_ptys_stream_poses_through_prosipd(tmp_path, tiny_model_path) -> None:
    sims = [BodySensorSim(mounting_deg=20.0 * i) for i in range(6)]
    for sim in sims:
        sim.__enter__()
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    config = tmp_path / "six.toml"
    # late_tolerance: six simulators share this (2-core, busy) test machine with the daemon
    lines = ["[calibration]", "capture_seconds = 0.5", "[publisher]", "status_interval = 0.2",
             "[assembler]", "late_tolerance_ms = 100"]  # fmt: skip
    for site, sim in zip(SENSOR_SITES, sims, strict=True):
        lines += ["[[devices]]", f'spec = "witmotion:{sim.path}@115200"', f'site = "{site}"']
    config.write_text("\n".join(lines) + "\n")
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    proc = subprocess.Popen(
        [sys.executable, "-m", "prosip.daemon.main", "--config", str(config), "--model", str(tiny_model_path),
         "--endpoint", endpoint, "--log-level", "warning"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    poses, statuses = [], []
    try:
        deadline = time.monotonic() + 25.0
        while time.monotonic() < deadline and len(poses) < 60:
            if proc.poll() is not None:
                break
            if sub.poll(200):
                topic, body = sub.recv_multipart()
                (poses if topic == b"pose" else statuses).append(msgpack.unpackb(body))
        assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        stderr = stop_daemon(proc)
        sub.close(0)
        ctx.term()
        for sim in sims:
            sim.stop()
    assert proc.returncode == 0, stderr.decode()
    assert len(poses) >= 60, f"{len(poses)} poses; stderr: {stderr.decode()[-2000:]}"
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # no gaps
    assert all(np.all(np.isfinite(p["pose"])) and np.all(np.isfinite(p["joints"])) for p in poses)
    # Every sensor contributes fresh data to most poses. (On an idle machine none is stale; a heavily
    # loaded CI box delays some samples past their tick, which the assembler then holds and flags.)
    stale = np.array([p["stale"] for p in poses])
    assert np.all(stale.mean(axis=0) < 0.5), stale.mean(axis=0)
    status = statuses[-1]
    # Timestamps from the drivers are strictly increasing per sensor (nothing dropped as out of order);
    # a loaded test machine may still deliver the odd sample after its tick (late -> held, stale).
    assert all(s["dropped"] == 0 for s in status["sensors"]), status["sensors"]
    assert sum(s["late"] for s in status["sensors"]) <= 0.25 * sum(s["samples"] for s in status["sensors"])
    assert len(status["devices"]) == 6
    for dev in status["devices"]:
        assert dev["connected"] and dev["samples"] > 100
        assert dev["device"]["checksum_errors"] == 0 and dev["device"]["rejected_values"] == 0
    assert status["calibration"]["state"] == "calibrated"
    assert status["assembler"]["clock"] == "aligned" and status["assembler"]["unmapped"] == 0


def test_body_sensor_sim_is_physically_consistent() -> None:
    """The daemon test relies on consistent sim data (T-pose calibration): acc = R_ISᵀ·g up."""
    sim = BodySensorSim(mounting_deg=35.0)
    try:
        proto = witmotion.WitMotionProtocol()
        samples = proto.feed(sim.output_frames(500), 0.0)
        (s,) = samples
        r = quat_to_matrix(s.quat)
        assert np.allclose(r @ s.acc, GRAVITY, atol=0.01)
        (still,) = witmotion.WitMotionProtocol().feed(sim.output_frames(0), 0.0)
        assert np.allclose(quat_to_matrix(still.quat), rot_z(math.radians(35)) @ rot_x(math.radians(90)), atol=1e-4)
    finally:
        sim.stop()


@pytest.mark.slow
def test_a_one_sensor_device_on_a_site_the_mock_delivers_is_named_and_refused(tmp_path, tiny_model_path) -> None:
    """A whole-body device plus a WitMotion given for its head: one error line names the site and both
    sensors, the first sensor keeps the site, and the status counts the refused samples."""
    sim = BodySensorSim(mounting_deg=0.0)
    sim.__enter__()
    endpoint = f"tcp://127.0.0.1:{_free_port()}"
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"status")
    sub.connect(endpoint)
    proc = subprocess.Popen(
        [sys.executable, "-m", "prosip.daemon.main", "--device", "mock", "--device",
         f"head=witmotion:{sim.path}@115200", "--model", str(tiny_model_path), "--endpoint", endpoint,
         "--log-level", "warning"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    head = None
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and proc.poll() is None:
            if sub.poll(200):
                status = msgpack.unpackb(sub.recv_multipart()[1])
                head = next(s for s in status["sensors"] if s["site"] == "head")
                if head["conflicts"] > 20:
                    break
    finally:
        stderr = stop_daemon(proc)
        sub.close(0)
        ctx.term()
        sim.stop()
    text = stderr.decode()
    lines = [line for line in text.splitlines() if "gets samples from two sensors" in line]
    # once per refused sensor: a second line only if a stall on a loaded machine let the other take over
    assert 1 <= len(lines) <= 2, text[-2000:]
    assert all("site head" in line and "witmotion" in line and "mock" in line for line in lines), lines
    assert head is not None and head["conflicts"] > 20, head
