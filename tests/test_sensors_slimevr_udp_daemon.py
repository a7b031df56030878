"""Six simulated SlimeVR Wi-Fi trackers (real UDP on 127.0.0.1) -> prosipd -> poses; prosip-calibrate with them."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time

import msgpack
import numpy as np
import pytest
import zmq
from sensors_support import stop_daemon

from prosip.calibration.cli import main as calibrate_main
from prosip.calibration.tpose import Calibration
from prosip.rotations import geodesic_angle
from prosip.skeleton import SENSOR_SITES
from prosip.tools.slimevr_sim import simulator, world_to_model


def free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SimProcess:
    """The tracker simulator in its own process (separate boards: no GIL shared with the code under test);
    `truth` is the same simulator built from the same command line, never started."""

    def __init__(self, *argv: str) -> None:
        self.argv = list(argv)
        self.truth, _ = simulator(self.argv)
        self.proc: subprocess.Popen | None = None
        self.started = 0.0

    def start(self) -> None:
        self.proc = subprocess.Popen([sys.executable, "-m", "prosip.tools.slimevr_sim", *self.argv],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        self.started = time.monotonic()

    def elapsed(self) -> float:
        return time.monotonic() - self.started if self.started else 0.0

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


@pytest.mark.slow
def test_six_simulated_trackers_stream_poses_through_prosipd(tmp_path, tiny_model_path) -> None:
    port = free_port(socket.SOCK_DGRAM)
    endpoint = f"tcp://127.0.0.1:{free_port(socket.SOCK_STREAM)}"
    sim = SimProcess("--port", str(port), "--still", "2", "--loss", "0.02", "--reorder", "0.02", "--duplicate",
                     "0.01", "--reboot", "3:3", "--seed", "1", "--handshake-interval", "0.05")
    config = tmp_path / "trackers.toml"
    config.write_text("[calibration]\ncapture_seconds = 0.5\n[publisher]\nstatus_interval = 0.2\n"
                      "[assembler]\nlate_tolerance_ms = 100\n" + sim.truth.sites_toml())
    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    proc = subprocess.Popen(
        [sys.executable, "-m", "prosip.daemon.main", "--config", str(config), "--device", f"slimevr-udp:{port}",
         "--model", str(tiny_model_path), "--endpoint", endpoint, "--log-level", "info"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )  # fmt: skip
    poses, statuses = [], []
    try:
        deadline = time.monotonic() + 25.0
        while time.monotonic() < deadline and proc.poll() is None:
            if sub.poll(100):
                topic, body = sub.recv_multipart()
                (poses if topic == b"pose" else statuses).append(msgpack.unpackb(body))
                if statuses and sim.proc is None:
                    sim.start()  # the daemon is up: the trackers power on, find it, stand in a T-pose
            # enough poses, and well past the reboot (at 3 s) with the rebooted tracker streaming again
            if sim.elapsed() > 5.5 and len(poses) >= 120:
                break
        assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        sim.stop()
        stderr = stop_daemon(proc)
        sub.close(0)
        ctx.term()
    log = stderr.decode()
    assert proc.returncode == 0, log[-3000:]
    assert len(poses) >= 120, f"{len(poses)} poses; stderr: {log[-3000:]}"
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(np.all(np.isfinite(p["pose"])) and np.all(np.isfinite(p["joints"])) for p in poses)
    stale = np.array([p["stale"] for p in poses])
    assert np.all(stale.mean(axis=0) < 0.5), stale.mean(axis=0)
    status = statuses[-1]
    assert status["calibration"]["state"] == "calibrated" and status["calibration"]["method"] == "per_sensor_heading"
    assert status["assembler"]["unmapped"] == 0
    (device,) = status["devices"]
    info = device["device"]["trackers"]
    assert {v["site"] for v in info.values()} == set(SENSOR_SITES)
    rebooted = sim.truth.trackers[3].mac_text
    assert info[rebooted]["reboots"] == 1 and sum(v["reboots"] for v in info.values()) == 1
    assert sum(v["lost"] for v in info.values()) > 0 and device["device"]["malformed"] == 0
    assert all(s["samples"] > 100 for s in status["sensors"])
    assert "rebooted" in log and "right_lower_leg" in log


def test_prosip_calibrate_solves_every_tracker_heading(tmp_path, capsys) -> None:
    port = free_port(socket.SOCK_DGRAM)
    # the left forearm tracker is worn face up: its +z gives no heading in a T-pose
    sim = SimProcess("--port", str(port), "--still", "60", "--seed", "2", "--face-up", "0", "--handshake-interval",
                     "0.05", "--tracker-timeout", "1.0")  # > the server's 0.5 s heartbeat
    trackers = sim.truth
    devices = [a for t in trackers.trackers
               for a in ("--device", f"{SENSOR_SITES[t.site]}=slimevr-udp:{port}:{t.mac_text}")]
    sim.start()
    try:
        out = tmp_path / "cal.json"
        code = calibrate_main([*devices, "--out", str(out), "--non-interactive", "--seconds", "2"])
        err = capsys.readouterr().err
        assert code == 2 and not out.exists()
        assert "left_forearm" in err and "--sensor-axis left_forearm=" in err and len(err.strip().splitlines()) == 1
        code = calibrate_main([*devices, "--out", str(out), "--non-interactive", "--method", "gravity_heading"])
        err = capsys.readouterr().err
        assert code == 2 and "cannot be calibrated with gravity_heading" in err and not out.exists()
        forward = trackers.trackers[0].r_bs.T @ np.array([0.0, 0.0, 1.0])  # that tracker's forward axis
        axis = ",".join(f"{v:.6f}" for v in forward)
        code = calibrate_main([*devices, "--out", str(out), "--non-interactive", "--seconds", "2",
                               "--sensor-axis", f"left_forearm={axis}"])
        assert code == 0, capsys.readouterr().err
    finally:
        sim.stop()
    cal = Calibration.load(out)
    assert cal.method == "per_sensor_heading"
    assert cal.sensor_ids == [f"slimevr-udp:{t.mac_text}" for t in trackers.trackers]
    for t in trackers.trackers:
        assert np.degrees(geodesic_angle(cal.r_sb[t.site], t.r_bs.T)) < 1.0, t.site
        assert np.degrees(geodesic_angle(cal.r_mi[t.site], world_to_model(t.heading).T)) < 1.0, t.site
