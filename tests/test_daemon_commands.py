"""The daemon's command socket (prosip.control): commands over a real ZeroMQ socket, a T-pose re-captured while
streaming, and a recording of it that replays as it ran."""

from __future__ import annotations

import argparse
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zmq
from pipeline_support import curve_keys, run_pipeline

from prosip.calibration.tpose import Calibration
from prosip.clients.control import main as control_main
from prosip.clients.control import send_command
from prosip.control import COMMANDS, control_endpoint_for, request_problem
from prosip.daemon.config import (
    ConfigError,
    DaemonConfig,
    DeviceConfig,
    add_arguments,
    build_config,
    load_config_file,
    parse_device_arg,
)
from prosip.daemon.pipeline import Pipeline
from prosip.daemon.publisher import EndpointError
from prosip.drivers.base import EndOfStream
from prosip.drivers.mock import MockDevice
from prosip.errors import InputFileError
from prosip.recording import RecordingWriter, read_recording

TPOSE_S = 2.5  # the mock's opening still T-pose


class Running:
    """A pipeline on a thread, its poses collected by a subscriber on this one."""

    def __init__(self, cfg: DaemonConfig, wait_subscriber: float = 10.0) -> None:
        """`wait_subscriber`: how long the pipeline waits for this subscriber (0 when it cannot subscribe)."""
        cfg.endpoint = "tcp://127.0.0.1:*"
        cfg.control = "tcp://127.0.0.1:*"
        cfg.sndhwm = 100_000
        self.pipeline = Pipeline(cfg)
        endpoint = self.pipeline.open_sockets().bound_endpoint
        assert self.pipeline.control is not None
        self.control = self.pipeline.control.bound_endpoint
        self.sub = zmq.Context.instance().socket(zmq.SUB)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"pose")
        self.sub.connect(endpoint)
        cfg.wait_subscriber = wait_subscriber
        self.errors: list[BaseException] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()
        self.poses: list[dict] = []

    def _run(self) -> None:
        try:
            self.pipeline.run()
        except BaseException as exc:  # surfaced by finish()
            self.errors.append(exc)

    def take(self, until: float = 0.2) -> None:
        """Collect the poses published within `until` seconds."""
        deadline = time.monotonic() + until
        while time.monotonic() < deadline:
            if self.sub.poll(20):
                self.poses.append(msgpack.unpackb(self.sub.recv_multipart()[1]))

    def finish(self, timeout: float = 30.0) -> list[dict]:
        deadline = time.monotonic() + timeout
        while self.thread.is_alive() and time.monotonic() < deadline:
            self.take(0.1)
        self.pipeline.stop()
        self.thread.join(10)
        self.take(0.2)
        self.sub.close(linger=0)
        if self.errors:
            raise self.errors[0]
        return self.poses


def mock_samples(seconds: float) -> tuple[list, MockDevice]:
    mock = MockDevice(seed=0, fast=True, loop=False, tpose_seconds=TPOSE_S)
    samples: list = []
    while True:
        try:
            batch = mock.read(0.0)
        except EndOfStream:
            break
        samples += batch
        if batch and batch[-1].device_time >= seconds:
            break
    return samples, mock


def shifted(samples: list, start: float, end: float, by: float) -> list:
    return [replace(s, device_time=s.device_time + by, host_time=s.host_time + by)
            for s in samples if start <= s.device_time < end]


def tpose_twice_recording(path: Path) -> Calibration:
    """T-pose, motion, a second still T-pose (2.5 s), motion: a session to re-calibrate in; calibrated by the
    mock's truth. Returns that calibration."""
    samples, mock = mock_samples(4.0)
    truth = mock.truth
    cal = Calibration(r_mi=np.broadcast_to(truth.R_MI, (6, 3, 3)), r_sb=truth.R_SB, acc_offset=np.zeros((6, 3)),
                      sensor_ids=[f"mock:{i}" for i in range(6)], source="mock truth")
    stream = (shifted(samples, 0.0, 4.0, 0.0) + shifted(samples, 0.0, TPOSE_S, 4.0)
              + shifted(samples, TPOSE_S, 4.0, 4.0))
    writer = RecordingWriter(path, {"created_by": "test", "fps": 60.0})
    writer.write_calibration(cal.to_dict())
    for s in stream:
        writer.write_sample(s)
    writer.close()
    return cal


def test_protocol_names_endpoints_and_requests():
    assert control_endpoint_for("tcp://127.0.0.1:5555") == "tcp://127.0.0.1:5556"
    assert control_endpoint_for("tcp://127.0.0.1:*") == "tcp://127.0.0.1:*"
    assert control_endpoint_for("ipc:///tmp/prosip") == "ipc:///tmp/prosip.control"
    assert request_problem({"command": "reset"}) is None
    assert "unknown command 'jump'" in request_problem({"command": "jump"})
    assert all(name in request_problem({"command": "jump"}) for name in COMMANDS)
    assert "map" in request_problem([1, 2])


def test_commands_answered_while_streaming(tiny_model_path, capsys):
    """status, reset without a translation stage, a calibrate refused while another runs, malformed requests."""
    cfg = DaemonConfig(devices=[DeviceConfig("mock", options={"loop": True})], model=tiny_model_path,
                       capture_seconds=1.0)
    run = Running(cfg)
    try:
        deadline = time.monotonic() + 20  # the start T-pose is captured, then the mock walks (from 4 s on)
        while not (run.poses and run.poses[-1]["t"] > 4.5) and time.monotonic() < deadline:
            run.take(0.1)
        assert run.poses
        status = send_command(run.control, "status")
        assert status["ok"] and status["status"]["state"] == "running"
        assert status["status"]["control"]["endpoint"] == run.control
        reset = send_command(run.control, "reset")
        assert not reset["ok"] and "no translation stage" in reset["error"]
        first = send_command(run.control, "calibrate")
        assert first["ok"] and first["frames_needed"] == 60 and first["seconds"] == pytest.approx(1.0)
        again = send_command(run.control, "calibrate")
        assert not again["ok"] and "being captured already" in again["error"]
        sock = zmq.Context.instance().socket(zmq.REQ)
        sock.setsockopt(zmq.LINGER, 0)
        sock.connect(run.control)
        sock.send(b"\xc1 not msgpack")
        assert sock.poll(3000)
        bad = msgpack.unpackb(sock.recv())
        sock.close()
        assert not bad["ok"] and "not a msgpack request" in bad["error"]
        unknown = send_command(run.control, "jump")
        assert not unknown["ok"] and "unknown command" in unknown["error"]
        deadline = time.monotonic() + 10  # the mock walks: its "T-pose" is refused, the calibration kept
        while time.monotonic() < deadline:
            cal = send_command(run.control, "status")["status"]["calibration"]
            if cal["capturing"] is None:
                break
            run.take(0.1)
        assert cal["capturing"] is None and cal["recalibrations"] == 0 and "moved" in cal["last_error"]
        assert cal["from"] == "T-pose at start"
        assert control_main(["calibrate", "--control", run.control, "--timeout", "30"]) == 1  # waits; says why refused
        assert "T-pose refused, the calibration in use is kept" in capsys.readouterr().err
    finally:
        run.finish(timeout=0)
    assert run.pipeline.control is None  # closed with the publisher


def test_hostile_command_clients_cannot_stop_or_stall_the_stream(tiny_model_path):
    """A request of two frames, a msgpack map keyed by a list (msgpack raises TypeError), and a client that
    floods requests and never reads a reply: each used to stop or block the main loop. The poses go on, and a
    well-behaved client is still answered."""
    cfg = DaemonConfig(devices=[DeviceConfig("mock", options={"loop": True})], model=tiny_model_path,
                       capture_seconds=1.0)
    run = Running(cfg)
    ctx = zmq.Context.instance()
    try:
        deadline = time.monotonic() + 20
        while len(run.poses) < 30 and time.monotonic() < deadline:
            run.take(0.1)
        dealer = ctx.socket(zmq.DEALER)
        dealer.setsockopt(zmq.LINGER, 0)
        dealer.connect(run.control)
        dealer.send_multipart([b"", msgpack.packb({"command": "status"}), b"extra"])
        assert dealer.poll(3000)
        two_frames = msgpack.unpackb(dealer.recv_multipart()[-1])
        assert not two_frames["ok"] and "one message frame, not 2" in two_frames["error"]
        dealer.send_multipart([b"", b"\x81\x91\x01\x01"])  # {[1]: 1}
        assert dealer.poll(3000)
        list_key = msgpack.unpackb(dealer.recv_multipart()[-1])
        assert not list_key["ok"] and "not a msgpack request" in list_key["error"]
        flood = ctx.socket(zmq.DEALER)
        flood.setsockopt(zmq.LINGER, 0)
        flood.connect(run.control)
        request = msgpack.packb({"command": "status"})
        for _ in range(3000):  # never read: its replies are dropped once its queue is full
            flood.send_multipart([b"", request])
        before = len(run.poses)
        run.take(2.0)
        assert len(run.poses) - before >= 20  # the stream goes on (a loaded machine may skip some frames)
        status = send_command(run.control, "status", timeout_s=10)
        assert status["ok"] and status["status"]["state"] == "running"
        dealer.close()
        flood.close()
    finally:
        run.finish(timeout=0)


def test_recalibration_on_command_is_recorded_and_replays_as_it_ran(tiny_model_path, tmp_path, capsys):
    source = tmp_path / "session.prosiprec"
    truth = tpose_twice_recording(source)
    recorded = tmp_path / "again.prosiprec"
    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{source}", options={"speed": 1.0})], model=tiny_model_path,
                       capture_seconds=1.0, record=recorded, skip_frames=False)
    run = Running(cfg)
    code = None
    deadline = time.monotonic() + 60
    while code is None and time.monotonic() < deadline:
        run.take(0.05)
        newest = run.poses[-1]["t"] if run.poses else 0.0
        # The second still T-pose lasts 4.0 … 6.5 s: trigger only while the 1 s capture still fits inside it
        # (a late test thread that first sees a pose past the window fails here, not with a confusing capture).
        if newest >= 4.3:
            assert newest <= 5.2, f"the test thread first saw t={newest:.2f} s, too late to capture the T-pose"
            code = control_main(["calibrate", "--control", run.control, "--timeout", "30"])  # waits for it
    live = run.finish()
    out = capsys.readouterr().out
    assert code == 0 and "calibrated (T-pose on command)" in out, out
    pipeline = run.pipeline
    assert pipeline.recalibrations == 1 and pipeline.calibration_source == "T-pose on command"
    rec = read_recording(recorded)
    assert len(rec.calibrations) == 2
    assert Calibration.from_dict(rec.calibrations[0]).calibrates_like(truth)
    assert not Calibration.from_dict(rec.calibrations[1]).calibrates_like(truth)

    replay_cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{recorded}", options={"speed": 0})],
                              model=tiny_model_path)
    replayed, _, again = run_pipeline(replay_cfg)
    assert again.recalibrations == 1 and again.calibration_source.startswith("recording")
    assert len(replayed) == len(live) > 400
    got = np.array([p["pose"] for p in replayed])
    want = np.array([p["pose"] for p in live])
    assert np.allclose(got, want, atol=1e-6)


def test_recorded_calibration_ignored_when_the_user_gives_one(tiny_model_path, tmp_path):
    source = tmp_path / "session.prosiprec"
    truth = tpose_twice_recording(source)
    path = tmp_path / "mine.json"
    mine = Calibration(r_mi=truth.r_mi, r_sb=truth.r_sb, acc_offset=truth.acc_offset, sensor_ids=truth.sensor_ids,
                       apply_acc_offset=False)
    mine.save(path)
    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{source}", options={"speed": 0})], model=tiny_model_path,
                       calibration=path)
    _, _, pipeline = run_pipeline(cfg)
    assert pipeline.recalibrations == 0 and pipeline.calibration_source == str(path)


def config(*argv: str) -> DaemonConfig:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return build_config(parser.parse_args(list(argv)), [parse_device_arg("mock")])


def test_control_configuration(tmp_path):
    assert config().control == "auto"
    assert config("--no-control").control is None
    assert config("--control", "ipc:///tmp/prosip-ctl").control == "ipc:///tmp/prosip-ctl"
    with pytest.raises(ConfigError, match="publisher.control 'udp://x:1'"):
        config("--control", "udp://x:1")
    with pytest.raises(ConfigError, match="is the pose stream's endpoint"):
        config("--control", "tcp://127.0.0.1:5555")
    toml = tmp_path / "d.toml"
    toml.write_text('[publisher]\ncontrol = false\n\n[[devices]]\nspec = "mock"\n')
    assert load_config_file(toml).control is None
    toml.write_text('[publisher]\ncontrol = true\n\n[[devices]]\nspec = "mock"\n')
    with pytest.raises(InputFileError, match="publisher.control: give an endpoint"):
        load_config_file(toml)


def test_command_endpoint_taken(tiny_model_path):
    """The default place is skipped with a warning when taken; an endpoint the user chose must bind (exit 2)."""
    blocker = zmq.Context.instance().socket(zmq.REP)
    port = blocker.bind_to_random_port("tcp://127.0.0.1")
    try:
        cfg = DaemonConfig(devices=[DeviceConfig("mock")], model=tiny_model_path,
                           endpoint=f"tcp://127.0.0.1:{port - 1}")
        pipeline = Pipeline(cfg)
        try:
            pipeline.open_sockets()
        except EndpointError:
            pytest.skip(f"port {port - 1} is taken on this machine")
        assert pipeline.control is None
        pipeline.shutdown()
        cfg = DaemonConfig(devices=[DeviceConfig("mock")], model=tiny_model_path, endpoint="tcp://127.0.0.1:*",
                           control=f"tcp://127.0.0.1:{port}")
        pipeline = Pipeline(cfg)
        with pytest.raises(EndpointError, match="command endpoint .*cannot bind") as err:
            pipeline.open_sockets()
        assert err.value.exit_code == 2 and pipeline.publisher is None
    finally:
        blocker.close(linger=0)


def test_prosip_control_exit_codes(tiny_model_path, capsys):
    assert control_main(["status", "--control", "tcp://127.0.0.1:1", "--timeout", "0.2"]) == 2
    assert "no answer from tcp://127.0.0.1:1" in capsys.readouterr().err
    cfg = DaemonConfig(devices=[DeviceConfig("mock", options={"loop": True})], model=tiny_model_path,
                       capture_seconds=1.0)
    run = Running(cfg)
    try:
        assert control_main(["reset", "--control", run.control, "--timeout", "30"]) == 1
        assert "no translation stage" in capsys.readouterr().err
        assert control_main(["status", "--control", run.control, "--timeout", "30"]) == 0
        assert '"state"' in capsys.readouterr().out
    finally:
        run.finish(timeout=0)


def test_recording_started_and_stopped_by_command(tiny_model_path, tmp_path, capsys):
    takes = tmp_path / "takes"
    takes.mkdir()
    (takes / "kept.prosiprec").write_bytes(b"someone's take")
    cfg = DaemonConfig(devices=[DeviceConfig("mock", options={"loop": True})], model=tiny_model_path,
                       capture_seconds=1.0, record_dir=takes)
    run = Running(cfg)
    try:
        assert not send_command(run.control, "stop_recording")["ok"]
        for bad in ("../escape", "sub/dir.prosiprec", ".hidden", ""):
            answer = send_command(run.control, "record", name=bad)
            assert not answer["ok"] and "not a plain file name" in answer["error"], bad
        taken = send_command(run.control, "record", name="kept")
        assert not taken["ok"] and "already exists; refusing to overwrite it" in taken["error"]
        assert (takes / "kept.prosiprec").read_bytes() == b"someone's take"
        assert control_main(["record", "take1", "--control", run.control, "--timeout", "30"]) == 0
        assert "take1.prosiprec" in capsys.readouterr().out
        again = send_command(run.control, "record")
        assert not again["ok"] and "already recording to" in again["error"]
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:  # until the start T-pose is captured and poses flow
            run.take(0.1)
            if send_command(run.control, "status")["status"]["recording"]["records"] > 400:
                break
        status = send_command(run.control, "status")["status"]["recording"]
        assert status["active"] and status["path"] == str(takes / "take1.prosiprec")
        stopped = send_command(run.control, "stop_recording")
        assert stopped["ok"] and stopped["records"] > 400
        auto = send_command(run.control, "record")  # no name: one from the date and time
        assert auto["ok"] and Path(auto["path"]).parent == takes and auto["path"].endswith(".prosiprec")
        assert control_main(["stop_recording", "--control", run.control, "--timeout", "30"]) == 0
        assert control_main(["status", "take2", "--control", run.control]) == 2
        assert "takes no name" in capsys.readouterr().err
    finally:
        run.finish(timeout=0)
    rec = read_recording(takes / "take1.prosiprec")
    assert rec.torn is None and rec.metadata["created_by"] == "prosipd" and len(rec.samples) > 400
    assert rec.calibration is not None  # the calibration in use when the recording started, or captured in it
    assert Path(auto["path"]).is_file()


def test_recording_folder_must_exist(tmp_path):
    with pytest.raises(ConfigError, match="recording.folder .* is not a directory"):
        config("--record-dir", str(tmp_path / "missing"))


def test_command_socket_under_curve_answers_authorised_clients_only(tiny_model_path, tmp_path):
    from prosip.clients.control import NoDaemonError
    from prosip.clients.posestream import CurveKeys
    from prosip.models.translation import build_tiny_translation_onnx

    translation = tmp_path / "translation.onnx"
    build_tiny_translation_onnx(translation, seed=0)

    keys = curve_keys(tmp_path)
    cfg = DaemonConfig(devices=[DeviceConfig("mock", options={"loop": True})], model=tiny_model_path,
                       translation=translation, curve_secret_key=keys.server_secret, curve_clients=keys.authorised)
    run = Running(cfg, wait_subscriber=0.0)  # this test's plaintext subscriber is (rightly) not let in
    try:
        client = CurveKeys.load(keys.server_public, keys.client_secret)
        assert send_command(run.control, "status", curve=client)["ok"]
        assert send_command(run.control, "reset", curve=client)["ok"]  # a translation stage: reset is done
        stranger = CurveKeys.load(keys.server_public, keys.stranger_secret)
        for curve in (stranger, None):  # a valid key pair that is not authorised, and no encryption at all
            with pytest.raises(NoDaemonError, match="no answer"):
                send_command(run.control, "reset", curve=curve, timeout_s=0.5)
        assert run.pipeline.control.served == {"status": 1, "reset": 1}  # neither other reset reached it
    finally:
        run.finish(timeout=0)


def test_a_pose_endpoint_taken_by_a_command_socket_says_so():
    """Two daemons on neighbouring ports: the second's pose port may be the first's command socket."""
    from prosip.daemon.publisher import Publisher

    other = zmq.Context.instance().socket(zmq.REP)
    port = other.bind_to_random_port("tcp://127.0.0.1")
    try:
        with pytest.raises(EndpointError, match=r"Address already in use.*; another prosipd .* command socket"):
            Publisher(f"tcp://127.0.0.1:{port}")
    finally:
        other.close(linger=0)
