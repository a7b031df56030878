"""`make run`: the demo streams the bundled recording through the real pipeline."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time

from prosip.calibration.tpose import Calibration
from prosip.recording import read_recording
from prosip.tools.demo import demo_recording_path, main


def test_bundled_recording_is_small_and_complete():
    path = demo_recording_path()
    assert path.is_file() and path.stat().st_size < 2_000_000
    rec = read_recording(path)
    assert rec.torn is None and len(rec.samples) >= 6 * 1170 and len(rec.calibrations) == 1
    Calibration.from_dict(rec.calibration, str(path))
    assert {s.sensor_id for s in rec.samples} == {f"mock:{i}" for i in range(6)}


def test_demo_prints_streamed_poses(tiny_model_path, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp://127.0.0.1:{s.getsockname()[1]}"
    assert main(["--model", str(tiny_model_path), "--duration", "4", "--endpoint", endpoint,
                 "--viewer-port", "0"]) == 0
    out = capsys.readouterr().out
    assert "live 3D view at http://127.0.0.1:" in out
    assert f"subscribe to {endpoint}" in out and "pose seq=0 " in out and "poses received" in out
    received = int(out.rsplit("prosip demo: ", 1)[1].split()[0])
    # real time: ~3 s of 60 Hz poses after start-up (~180); a busy machine may skip frames of the paced replay,
    # so the bound only proves that the poses stream, not that every frame became one
    assert received >= 30, received


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def test_demo_stops_cleanly_on_sigterm_delivered_twice(tiny_model_path, tmp_path):
    """`timeout 60 make run` sends SIGTERM to the demo and then to its process group, so the demo gets it twice,
    the second often while it is already stopping; a user may press Ctrl-C twice. Neither may cut the stop
    short (that finalised Python with the pipeline thread inside ONNX Runtime: an abort) nor orphan the viewer."""
    out_path, err_path = tmp_path / "out.txt", tmp_path / "err.txt"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen([sys.executable, "-m", "prosip.tools.demo", "--model", str(tiny_model_path),
                                 "--endpoint", _free_endpoint(), "--viewer-port", "0"], stdout=out, stderr=err)
        try:
            deadline = time.monotonic() + 60
            while "pose seq=1 " not in out_path.read_text() and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.05)
            assert proc.poll() is None, err_path.read_text()
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.03)  # the second one lands while the first stop is under way
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(30)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    out_text, err_text = out_path.read_text(), err_path.read_text()
    assert "terminate called" not in err_text and "Traceback" not in err_text, err_text[-2000:]
    assert "poses received; stopped" in out_text, (rc, err_text[-2000:])
    # exit 0; or, on a machine so busy that the second signal came only after the whole stop, killed by it then
    assert rc == 0 or rc == -signal.SIGTERM, (rc, err_text[-2000:])
    viewer_url = out_text.split("live 3D view at ", 1)[1].split()[0]
    port = int(viewer_url.rstrip("/").rsplit(":", 1)[1])
    with socket.socket() as s:  # the viewer child went with it: its port is free again
        assert s.connect_ex(("127.0.0.1", port)) != 0


def test_shipped_model_draws_the_demo_opening_tpose_as_a_tpose():
    """The demo recording opens with a still T-pose: the shipped model must draw it as one."""
    import numpy as np
    from pipeline_support import run_pipeline

    from prosip.daemon.config import DaemonConfig, DeviceConfig
    from prosip.rotations import axis_angle_to_matrix, geodesic_angle
    from prosip.skeleton import JOINT_NAMES
    from prosip.tools.demo import demo_recording_path

    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{demo_recording_path()}", options={"speed": 0})])
    poses, _, _ = run_pipeline(cfg, want=150)
    still = [p for p in poses if p["t"] < 2.5]  # the recording holds the T-pose for 3 s
    assert len(still) >= 100
    local = axis_angle_to_matrix(np.array([p["pose"] for p in still]).reshape(len(still), 24, 3))
    bend = np.degrees(geodesic_angle(local, np.eye(3))).mean(axis=0)  # each joint's mean angle from the T-pose
    for name in ("left_hip", "right_hip", "left_knee", "right_knee", "left_shoulder", "right_shoulder",
                 "left_elbow", "right_elbow", "spine1", "neck"):
        assert bend[JOINT_NAMES.index(name)] < 8.0, (name, bend[JOINT_NAMES.index(name)])
