"""prosipd / prosip-calibrate as users run them: real processes, a real pty, real ZeroMQ sockets."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
import tty
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq

from prosip.calibration.tpose import Calibration
from prosip.daemon.main import main as prosipd_main
from prosip.drivers.hub import HubReading, encode_frame, encode_text
from prosip.drivers.mock import MockDevice
from prosip.recording import read_recording

POSE_KEYS = {"v", "seq", "t", "pose", "joints", "stale", "latency_ms", "sensor_flags", "skipped"}


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def start_daemon(*args: str, module: str = "prosip.daemon.main") -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", module, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def subscriber(endpoint: str) -> zmq.Socket:
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVHWM, 100_000)
    sub.connect(endpoint)
    return sub


def receive(sub: zmq.Socket, want_poses: int, timeout: float, proc: subprocess.Popen | None = None,
            on_status=None) -> tuple[list[dict], list[dict]]:
    poses, statuses = [], []
    deadline = time.monotonic() + timeout
    while len(poses) < want_poses and time.monotonic() < deadline:
        if sub.poll(100):
            topic, payload = sub.recv_multipart()
            msg = msgpack.unpackb(payload)
            if topic == b"pose":
                poses.append(msg)
            else:
                statuses.append(msg)
                if on_status is not None:
                    on_status(msg)
        elif proc is not None and proc.poll() is not None:
            break
    return poses, statuses


def stop(proc: subprocess.Popen) -> tuple[int, str]:
    proc.send_signal(signal.SIGINT)
    try:
        _, err = proc.communicate(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
    return proc.returncode, err


def check_stream(poses: list[dict]) -> None:
    seqs = [p["seq"] for p in poses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # in order, no gaps
    for p in poses:
        assert set(p) == POSE_KEYS and p["v"] == 2
        assert len(p["pose"]) == 72 and all(isinstance(v, float) for v in p["pose"])
        assert len(p["joints"]) == 72 and len(p["stale"]) == 6 and isinstance(p["latency_ms"], float)
    assert np.all(np.diff([p["t"] for p in poses]) > 0)


def test_prosipd_mock_streams_120_frames(tiny_model_path, tmp_path):
    endpoint = free_endpoint()
    config = tmp_path / "prosipd.toml"
    config.write_text('[calibration]\ncapture_seconds = 1.0\n[publisher]\nstatus_interval = 0.5\n')
    sub = subscriber(endpoint)
    record = tmp_path / "session.prosiprec"
    proc = start_daemon("--device", "mock", "--model", str(tiny_model_path), "--endpoint", endpoint,
                        "--config", str(config), "--record", str(record))
    try:
        t0 = time.monotonic()
        poses, statuses = receive(sub, 120, timeout=30, proc=proc)
        elapsed = time.monotonic() - t0
    finally:
        code, err = stop(proc)
        sub.close(linger=0)
    assert len(poses) >= 120, err
    check_stream(poses)
    assert elapsed < 20  # real time: ~1 s T-pose capture + 2 s of poses, plus start-up
    assert statuses and statuses[-1]["calibration"]["state"] == "calibrated"
    assert code == 0 and "stopping" in err and "Traceback" not in err
    rec = read_recording(record)  # SIGINT flushed and closed the recording cleanly
    assert rec.torn is None and len(rec.samples) >= 6 * 180 and rec.calibration is not None
    assert rec.calibration["sensors"][0]["sensor_id"] == "mock:0"


def test_hub_protocol_over_a_pty_into_the_daemon(tiny_model_path, tmp_path):
    master, slave = os.openpty()
    tty.setraw(slave)
    port = os.ttyname(slave)
    mock = MockDevice(fast=True, analytic=True)
    heading = ",".join(f"{v:.9f}" for v in mock.truth.R_SB[5][:, 2])
    endpoint = free_endpoint()
    sub = subscriber(endpoint)
    config = tmp_path / "prosipd.toml"
    config.write_text("[publisher]\nstatus_interval = 0.2\n")
    # --no-skip: this test is about decoding the hub protocol, not real time. The hub is written at 4x real time,
    # and a busy machine would otherwise (legitimately) skip to the newest window; without skipping every frame
    # must become a pose, so the count below is exact.
    proc = start_daemon("--device", port, "--model", str(tiny_model_path), "--endpoint", endpoint,
                        "--heading-axis", heading, "--config", str(config), "--no-skip")
    started = threading.Event()
    done = threading.Event()

    def write_frames() -> None:
        started.wait(20)
        os.write(master, encode_text("prosip-hub 1.0 board=test"))  # as the firmware says at power-up
        for k in range(600):
            quat, acc, _ = mock.raw_frame(k)
            readings = [HubReading(quat=quat[s], acc=acc[s]) for s in range(6)]
            os.write(master, encode_frame(k & 0xFFFF, round(k * 1e6 / 60), readings))
            time.sleep(1 / 240)  # 4x real time; the grid runs on the hub's clock
        done.set()

    # 600 hub frames: 120 go to the T-pose calibration, the window holds back the last 5.
    want = 600 - 120 - 5

    def hub_frames(batch: list[dict]) -> int:
        return max((s["devices"][0]["device"]["frames"] for s in batch if s["devices"][0].get("device")), default=0)

    writer = threading.Thread(target=write_frames, daemon=True)
    writer.start()
    try:
        poses, statuses = receive(sub, want, timeout=90, proc=proc,
                                  on_status=lambda s: s["devices"][0]["connected"] and started.set())
        deadline = time.monotonic() + 60  # a generous deadline: the condition, not the clock, ends the wait
        while not (len(poses) >= want and hub_frames(statuses) == 600) and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            more, statuses2 = receive(sub, 10**6, timeout=0.5)
            poses += more
            statuses += statuses2
        more, statuses2 = receive(sub, 10**6, timeout=0.5)  # nothing more may arrive: no extra poses
        poses += more
        statuses += statuses2
    finally:
        code, err = stop(proc)
        sub.close(linger=0)
        os.close(master)
        os.close(slave)
    assert done.is_set(), "the writer did not finish writing the 600 hub frames"
    assert hub_frames(statuses) == 600, (hub_frames(statuses), err[-2000:])
    skipped = statuses[-1]["skipped"]
    assert skipped == 0 and all(p["skipped"] == 0 for p in poses), (skipped, err[-2000:])
    assert len(poses) == want, (len(poses), err[-2000:])
    check_stream(poses)
    assert poses[0]["seq"] == 0 and not any(any(p["stale"]) for p in poses)
    hub = statuses[-1]["devices"][0]["device"]
    assert hub["frames"] == 600 and hub["checksum_errors"] == 0
    assert hub["last_text"] == "prosip-hub 1.0 board=test"  # the firmware's line reaches the status
    assert statuses[-1]["sensors"][0]["sensor_id"] == "hub:0"
    assert code == 0, err[-2000:]


def run_cli(capsys, argv: list[str], entry=prosipd_main) -> tuple[int, str]:
    code = entry(argv)
    err = capsys.readouterr().err.strip()
    return code, err


def test_bad_files_give_one_line_naming_the_file(tiny_model_path, tmp_path, capsys):
    base = ["--device", "mock", "--endpoint", free_endpoint()]
    cases = []
    missing = tmp_path / "missing.onnx"
    cases.append((["--model", str(missing)], str(missing), "not found"))
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(tiny_model_path.read_bytes()[:5000])
    cases.append((["--model", str(broken)], str(broken), "not a loadable ONNX model"))
    cfg = tmp_path / "bad.toml"
    cfg.write_text("[publisher]\nendpont = 'tcp://127.0.0.1:5555'\n")
    cases.append((["--model", str(tiny_model_path), "--config", str(cfg)], str(cfg), "unknown key(s) endpont"))
    cfg2 = tmp_path / "syntax.toml"
    cfg2.write_text("[model\n")
    cases.append((["--model", str(tiny_model_path), "--config", str(cfg2)], str(cfg2), "not valid TOML"))
    cfg3 = tmp_path / "layout.toml"
    cfg3.write_text('[model]\ninput_layout = "transpose72"\n')
    cases.append((["--model", str(tiny_model_path), "--config", str(cfg3)], str(tiny_model_path),
                  "input layout 'prosip60' differs"))
    cal = tmp_path / "cal.json"
    cal.write_text('{"format": "prosip-calibration", "version": 1, "method": "held", "sensors": []}')
    cases.append((["--model", str(tiny_model_path), "--calibration", str(cal)], str(cal), "field sensors"))
    cases.append((["--model", str(tiny_model_path), "--endpoint", "tcp://0.0.0.0:5555"], "0.0.0.0",
                  "needs --allow-remote"))
    for extra, name, problem in cases:
        code, err = run_cli(capsys, base + extra)
        assert code == 2, (extra, err)
        assert len(err.splitlines()) == 1 and err.startswith("prosipd: error: "), err
        assert name in err and problem in err, err


def test_missing_default_model_is_named(capsys):
    from prosip.daemon.pipeline import default_model_path

    if default_model_path().is_file():
        pytest.skip("the default model exists in this checkout")
    code, err = run_cli(capsys, ["--device", "mock", "--endpoint", free_endpoint()])
    assert code == 2 and "default.onnx: model file not found" in err and len(err.splitlines()) == 1


def test_prosip_calibrate_non_interactive(tmp_path, capsys):
    from prosip.calibration.cli import main as calibrate_main

    config = tmp_path / "devices.toml"
    config.write_text('[[devices]]\nspec = "mock"\noptions = { fast = true, analytic = true }\n')
    out = tmp_path / "calibration.json"
    code = calibrate_main(["--config", str(config), "--out", str(out), "--non-interactive"])
    assert code == 0 and "calibration written" in capsys.readouterr().out
    cal = Calibration.load(out)
    truth = MockDevice(analytic=True).truth
    from prosip.rotations import geodesic_angle

    assert np.degrees(geodesic_angle(cal.r_sb, truth.R_SB)).max() < 0.01
    assert cal.sensor_ids == [f"mock:{i}" for i in range(6)]
    # five seconds reach into the motion after the 3 s T-pose: refused, nothing written
    out2 = tmp_path / "moving.json"
    code = calibrate_main(["--config", str(config), "--out", str(out2), "--non-interactive", "--seconds", "5"])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "capture refused" in err and len(err.splitlines()) == 1 and not out2.exists()


def test_prosip_calibrate_says_when_a_device_ended_while_the_person_got_ready():
    """Interactive runs drop what arrived during the countdown; a source that ended meanwhile is named then,
    not reported 10 s later as 'no data'."""
    from prosip.calibration.cli import FrameSource
    from prosip.daemon.config import DeviceConfig
    from prosip.errors import ProsipError

    recording = Path(__file__).resolve().parents[1] / "prosip" / "assets" / "demo_recording.prosiprec"
    source = FrameSource([DeviceConfig(f"replay:{recording}", options={"speed": 0})])
    try:
        source.readers[0].join(timeout=30)  # a fast replay: every sample and the end marker are queued
        assert not source.readers[0].is_alive()
        with pytest.raises(ProsipError, match="ended before the capture was complete"):
            source.discard()
    finally:
        source.close()


def test_prosipd_console_script_is_installed():
    scripts = Path(sys.executable).parent
    assert (scripts / "prosipd").exists() and (scripts / "prosip-replay").exists()
