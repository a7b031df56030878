"""The daemon pipeline in-process with real parts: mock/replay devices, ONNX Runtime, a ZeroMQ SUB socket."""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_support import mock_config, run_pipeline

from prosip.calibration.tpose import Calibration
from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.drivers.mock import MockDevice
from prosip.poser import OnnxPoser
from prosip.recording import read_recording
from prosip.rotations import axis_angle_to_matrix, geodesic_angle

POSE_KEYS = {"v", "seq", "t", "pose", "joints", "stale", "latency_ms", "sensor_flags", "skipped"}


def test_published_pose_equals_offline_poser(tiny_model_path):
    """Mock clip -> calibration at start -> window -> ZeroMQ equals OnnxPoser on the true readings."""
    poses, statuses, pipeline = run_pipeline(mock_config(tiny_model_path))
    truth = MockDevice(fast=True, loop=False).truth
    start = pipeline._capture_needed  # frames consumed by the T-pose capture
    assert pipeline.ended and len(poses) == len(truth.ori) - start
    assert [p["seq"] for p in poses] == list(range(len(poses)))
    for p in poses[:3] + poses[-3:]:
        assert set(p) == POSE_KEYS and p["v"] == 2 and len(p["pose"]) == 72 and len(p["joints"]) == 72
        assert len(p["stale"]) == 6 and not any(p["stale"])
    # the calibration captured at start recovers the mock's hidden mounting
    cal = pipeline.calibration
    assert np.degrees(geodesic_angle(cal.r_sb, truth.R_SB)).max() < 0.01
    expected = OnnxPoser(tiny_model_path).predict_sequence(truth.ori[start:], truth.acc[start:])
    got = axis_angle_to_matrix(np.array([p["pose"] for p in poses]).reshape(-1, 24, 3))
    assert np.degrees(geodesic_angle(got, expected)).max() < 0.01
    assert np.allclose([p["t"] for p in poses], np.arange(start, len(truth.ori)) / 60.0, atol=1e-6)
    joints = np.array(poses[10]["joints"]).reshape(24, 3)
    assert np.allclose(joints[0], 0.0, atol=1e-6)  # root-relative
    assert 0.2 < np.linalg.norm(joints[15]) < 1.0  # head above
    last = statuses[-1]
    assert last["poses"] == len(poses) and last["calibration"]["state"] == "calibrated"
    assert last["model"]["graph"] and last["sensors"][0]["site"] == "left_forearm"
    assert last["devices"][0]["ended"] and last["publisher"]["dropped"] == 0


def test_filtered_anchors_stream_the_offline_poses_root_included(tmp_path):
    """A model whose anchors are filtered over t-2 … t+2 filters the pelvis orientation (the published root)
    the same way; the daemon's stream equals OnnxPoser.predict_sequence, edges included."""
    from prosip.models.export import build_tiny_onnx
    from prosip.rotations import smooth_rotations

    path = tmp_path / "smooth.onnx"
    build_tiny_onnx(path, anchor_sensors=True, anchor_smoothing=2)
    poser = OnnxPoser(path)
    assert poser.anchor_smoothing == 2
    poses, _, pipeline = run_pipeline(mock_config(path))
    truth = MockDevice(fast=True, loop=False).truth
    start = pipeline._capture_needed
    expected = poser.predict_sequence(truth.ori[start:], truth.acc[start:])
    got = axis_angle_to_matrix(np.array([p["pose"] for p in poses]).reshape(-1, 24, 3))
    assert len(got) == len(expected) and np.degrees(geodesic_angle(got, expected)).max() < 0.01
    root = smooth_rotations(truth.ori[start:, 5].astype(np.float64), 2)
    assert np.degrees(geodesic_angle(expected[:, 0], root)).max() < 1e-3
    raw = truth.ori[start:, 5].astype(np.float64)
    assert np.degrees(geodesic_angle(expected[:, 0], raw)).max() > 1e-3  # filtered, not the raw pelvis


def test_record_then_replay_twice_is_identical(tiny_model_path, tmp_path):
    rec_path = tmp_path / "session.prosiprec"
    cfg = mock_config(tiny_model_path, device_options={"analytic": True})
    cfg.record = rec_path
    live, _, _ = run_pipeline(cfg)
    rec = read_recording(rec_path)
    assert rec.torn is None and len(rec.samples) == 6 * 720 and rec.calibration is not None
    assert rec.metadata["created_by"] == "prosipd"
    Calibration.from_dict(rec.calibration, "recorded")  # the stored calibration loads strictly

    def replay() -> list[dict]:
        cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{rec_path}", options={"speed": 0})],
                           model=tiny_model_path)
        poses, _, pipeline = run_pipeline(cfg)
        assert pipeline.calibration_source.startswith("recording")
        for p in poses:
            p.pop("latency_ms")
        return poses

    first, second = replay(), replay()
    assert len(first) == 720 and first == second
    # The replay applies the recorded calibration from frame 0; the live run spent 120 frames capturing it.
    # Once the live window holds only post-capture frames (20 frames on), both runs compute the same poses.
    assert len(live) == 600
    assert all(live[j]["pose"] == first[120 + j]["pose"] for j in range(20, 600))


def test_bad_calibration_for_other_sensors_is_refused(tiny_model_path, tmp_path):
    """A calibration made for other sensor ids stops the pipeline with a one-line ContractError."""
    from prosip.errors import ContractError

    truth = MockDevice(fast=True, analytic=True).truth
    cal = Calibration(r_mi=np.broadcast_to(truth.R_MI, (6, 3, 3)), r_sb=truth.R_SB, acc_offset=np.zeros((6, 3)),
                      sensor_ids=[f"other:{i}" for i in range(6)])
    path = tmp_path / "cal.json"
    cal.save(path)
    cfg = mock_config(tiny_model_path, device_options={"analytic": True})
    cfg.calibration = path
    with pytest.raises(ContractError, match="cal.json: slot 0 .*other:0"):
        run_pipeline(cfg)


class FlakyMock(MockDevice):
    """A mock that vanishes once (read raises DeviceError, the first reopen fails too), then comes back."""

    def __init__(self) -> None:
        super().__init__(fast=True, loop=False, analytic=True)
        self.failures = 0
        self.open_calls = 0

    def open(self) -> None:
        self.open_calls += 1
        if self.open_calls == 2:  # the first attempt to reopen finds nothing
            from prosip.errors import DeviceError

            raise DeviceError("flaky: not there yet")
        if self._t0 is None:
            super().open()

    def close(self) -> None:  # keep the stream position: the "device" comes back where it was
        pass

    def read(self, timeout: float):
        if self.frame == 300 and self.failures == 0:
            from prosip.errors import DeviceError

            self.failures += 1
            raise DeviceError("flaky: unplugged")
        return super().read(timeout)


def open_flaky(address: str = "", **options) -> FlakyMock:
    return FlakyMock()


def test_vanished_device_is_reopened_and_reported(tiny_model_path, monkeypatch):
    from prosip.drivers import base

    monkeypatch.setitem(base.DEVICE_FACTORIES, "flaky", f"{__name__}:open_flaky")
    cfg = DaemonConfig(devices=[DeviceConfig("flaky")], model=tiny_model_path)
    poses, statuses, pipeline = run_pipeline(cfg)
    device = statuses[-1]["devices"][0]
    assert device["reconnects"] == 1 and "not there yet" in device["last_error"]
    assert len(poses) == 720 - 120  # nothing lost across the reconnect


def test_hub_protocol_over_usb_bulk(tiny_model_path):
    """The hub protocol through pyusb (custom backend) into the pipeline, out through ZeroMQ."""
    from prosip.drivers.fake_usb import FakeUsbBackend, FakeUsbDevice
    from prosip.drivers.hub import HubReading, encode_frame

    mock = MockDevice(fast=True, analytic=True)
    fake = FakeUsbDevice()
    for k in range(300):
        quat, acc, _ = mock.raw_frame(k)
        fake.push(encode_frame(k, round(k * 1e6 / 60), [HubReading(quat[s], acc[s]) for s in range(6)]))
    heading = ",".join(repr(float(v)) for v in mock.truth.R_SB[5][:, 2])
    cfg = DaemonConfig(devices=[DeviceConfig("hub-usb:1209:0001", options={"backend": FakeUsbBackend(fake)})],
                       model=tiny_model_path, heading_axis=heading,
                       skip_frames=False)  # 5 s of frames arrive at once: infer them all, none skipped
    poses, statuses, pipeline = run_pipeline(cfg, timeout=30, want=300 - 120 - 5)
    assert [p["seq"] for p in poses] == list(range(300 - 120 - 5))
    assert np.degrees(geodesic_angle(pipeline.calibration.r_sb, mock.truth.R_SB)).max() < 0.01
    assert pipeline.assembler.sensor_ids() == [f"hub:{i}" for i in range(6)]


def test_looped_replay_loses_no_frame_at_the_seam(tiny_model_path):
    """A looping replay's clock jumps back to 0: the old stretch is flushed, the window restarts."""
    from prosip.tools.demo import demo_recording_path

    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{demo_recording_path()}", options={"speed": 0, "loop": True})],
                       model=tiny_model_path)
    poses, _, pipeline = run_pipeline(cfg, want=1170 + 60)
    t = np.array([p["t"] for p in poses])
    assert np.allclose(t[:1170], np.arange(1170) / 60, atol=1e-6)
    assert np.allclose(t[1170:1230], np.arange(60) / 60, atol=1e-6)
    assert pipeline.assembler.resyncs >= 1 and [p["seq"] for p in poses] == list(range(len(poses)))


def test_a_flagged_sample_in_a_replay_flags_only_the_poses_made_from_it(tiny_model_path, tmp_path):
    """A recording (format 3 keeps Sample.flags) replayed as fast as it goes: the frames of one batch each carry
    their own samples' flags, so one clipped sample flags the one or two poses interpolated from it, no more."""
    from dataclasses import replace

    from prosip.recording import RecordingWriter, iter_records
    from prosip.tools.demo import demo_recording_path

    path = tmp_path / "flagged.prosiprec"
    head_samples = 0
    with RecordingWriter(path, {"source": "demo"}, fsync_interval=-1) as writer:
        for kind, item in iter_records(demo_recording_path()):
            if kind == "calibration":
                writer.write_calibration(item)
            elif kind == "sample":
                if item.site == 4:
                    head_samples += 1
                    if head_samples == 600:  # 10 s in: the head sensor's sample clipped
                        item = replace(item, flags=2)
                writer.write_sample(item)
                if head_samples > 900:
                    break
    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{path}", options={"speed": 0})], model=tiny_model_path)
    poses, _, _ = run_pipeline(cfg)
    flagged = [p["sensor_flags"] for p in poses if any(p["sensor_flags"])]
    assert len(poses) > 800 and 1 <= len(flagged) <= 2 and all(f == [0, 0, 0, 0, 2, 0] for f in flagged), flagged
