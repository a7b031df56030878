"""Six simulated SlimeVR Wi-Fi trackers (real UDP on 127.0.0.1) -> prosipd -> poses; prosip-calibrate with them."""

from __future__ import annotations

import os
import re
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


def reboots_of(status: dict, mac: str) -> int:
    """The tracker's reboot count in a prosipd status (0 before the tracker is known)."""
    for device in status.get("devices", []):
        info = (device.get("device") or {}).get("trackers", {}).get(mac)
        if info:
            return int(info.get("reboots", 0))
    return 0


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
    rebooted = sim.truth.trackers[3].mac_text
    poses, statuses = [], []
    after_reboot: int | None = None  # how many poses had arrived when a status first showed the reboot
    try:
        deadline = time.monotonic() + 90.0  # generous: a slow or busy host gets there later, not elsewhere
        while time.monotonic() < deadline and proc.poll() is None:
            if sub.poll(100):
                topic, body = sub.recv_multipart()
                (poses if topic == b"pose" else statuses).append(msgpack.unpackb(body))
                if statuses and sim.proc is None:
                    sim.start()  # the daemon is up: the trackers power on, find it, stand in a T-pose
                if topic == b"status" and after_reboot is None and reboots_of(statuses[-1], rebooted) >= 1:
                    after_reboot = len(poses)  # the rebooted tracker found the daemon again
            # past the reboot (at 3 s of simulator time), with 120 poses since the rebooted tracker came back
            if after_reboot is not None and len(poses) - after_reboot >= 120:
                break
        assert proc.poll() is None, proc.stderr.read().decode()
    finally:
        sim.stop()
        stderr = stop_daemon(proc)
        sub.close(0)
        ctx.term()
    log = stderr.decode()
    assert proc.returncode == 0, log[-3000:]
    assert after_reboot is not None and len(poses) - after_reboot >= 120, \
        f"{len(poses)} poses, reboot seen after {after_reboot}; stderr: {log[-3000:]}"
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert all(np.all(np.isfinite(p["pose"])) and np.all(np.isfinite(p["joints"])) for p in poses)
    # The trackers connect one by one: count stale sites from the first pose with all six fresh (before it, a
    # slow start-up alone would fill the window with stale frames). What is left is loss, reordering, the
    # reboot's gap and late samples, each a small part of the stream.
    stale = np.array([p["stale"] for p in poses])
    connected = int(np.argmax(~stale.any(axis=1)))
    assert not stale[connected].any(), "no pose ever had all six sites fresh"
    assert len(poses) - connected >= 120
    assert np.all(stale[connected:].mean(axis=0) < 0.5), stale[connected:].mean(axis=0)
    status = statuses[-1]
    assert status["calibration"]["state"] == "calibrated" and status["calibration"]["method"] == "per_sensor_heading"
    assert status["assembler"]["unmapped"] == 0
    (device,) = status["devices"]
    info = device["device"]["trackers"]
    assert {v["site"] for v in info.values()} == set(SENSOR_SITES)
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

    def calibrate(*argv: str) -> tuple[int, str]:
        """prosip-calibrate's exit code and stderr, run again (at most 3 runs) only when a busy host left a
        sensor's capture incomplete ("no data from the ... sensor (85 of 120 frames)"): some fresh frames,
        fewer than the capture checks want. A sensor that sent nothing (0 of N) or any other error stands."""
        for _ in range(3):
            code = calibrate_main([*devices, "--out", str(out), "--non-interactive", *argv])
            err = capsys.readouterr().err
            partial = re.search(r"no data from the \S+ \(slot \d\) sensor \(([1-9]\d*) of \d+ frames\)", err)
            if not partial:
                break
        return code, err

    out = tmp_path / "cal.json"
    sim.start()
    try:
        code, err = calibrate("--seconds", "2")
        assert code == 2 and not out.exists()
        assert "left_forearm" in err and "--sensor-axis left_forearm=" in err and len(err.strip().splitlines()) == 1
        code, err = calibrate("--method", "gravity_heading")
        assert code == 2 and "cannot be calibrated with gravity_heading" in err and not out.exists()
        forward = trackers.trackers[0].r_bs.T @ np.array([0.0, 0.0, 1.0])  # that tracker's forward axis
        axis = ",".join(f"{v:.6f}" for v in forward)
        code, err = calibrate("--seconds", "2", "--sensor-axis", f"left_forearm={axis}")
        assert code == 0, err
    finally:
        sim.stop()
    cal = Calibration.load(out)
    assert cal.method == "per_sensor_heading"
    assert cal.sensor_ids == [f"slimevr-udp:{t.mac_text}" for t in trackers.trackers]
    for t in trackers.trackers:
        assert np.degrees(geodesic_angle(cal.r_sb[t.site], t.r_bs.T)) < 1.0, t.site
        assert np.degrees(geodesic_angle(cal.r_mi[t.site], world_to_model(t.heading).T)) < 1.0, t.site
