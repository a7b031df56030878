"""prosip-export-motion: capture -> BVH / AMASS-style npz, read back by prosip.motion's own readers."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from clients_support import REST_OFFSETS, FakeDaemon, RealDaemon, free_tcp_endpoint, pose_message, wave_pose

from prosip.clients.export_motion import bvh_joint_order, clip_offsets, main, recording_to_clip, write_bvh
from prosip.clients.posestream import CaptureWriter, capture, capture_to_clip, decode_pose, poses_to_clip, read_capture
from prosip.errors import ProsipError
from prosip.motion.amass import AMASS_TO_Y_UP, load_amass
from prosip.motion.bvh import read_bvh
from prosip.recording import RecordingWriter, iter_records
from prosip.rotations import (
    axis_angle_to_matrix,
    euler_to_matrix,
    geodesic_angle,
    matrix_to_euler,
    random_rotations,
    rot_y,
    rot_z,
)
from prosip.skeleton import JOINT_NAMES
from prosip.types import MotionClip

DEMO_RECORDING = Path(__file__).resolve().parents[1] / "prosip" / "assets" / "demo_recording.prosiprec"

def write_capture(path, frames: int = 120, start_seq: int = 0, skip=()) -> None:
    with CaptureWriter(path, "test") as writer:
        for seq in range(start_seq, start_seq + frames):
            if seq in skip:
                continue
            writer.write("pose", pose_message(seq, seq / 60, wave_pose(seq / 60)))


@pytest.mark.parametrize("order", ["ZYX", "ZXY", "XYZ", "XZY", "YXZ", "YZX"])
def test_matrix_to_euler_inverts_euler_to_matrix(order):
    rot = random_rotations(500, np.random.default_rng(1))
    assert np.max(geodesic_angle(euler_to_matrix(matrix_to_euler(rot, order), order), rot)) < 1e-9
    locked = euler_to_matrix(np.array([[0.3, np.pi / 2, -0.4], [1.0, -np.pi / 2, 0.2]]), order)
    assert np.max(geodesic_angle(euler_to_matrix(matrix_to_euler(locked, order), order), locked)) < 1e-9


def test_skeleton_is_recovered_from_the_stream(tmp_path):
    write_capture(tmp_path / "a.posestream", frames=30)
    offsets = clip_offsets(capture_to_clip(tmp_path / "a.posestream"))
    np.testing.assert_allclose(offsets[1:], REST_OFFSETS[1:], atol=1e-9)


@pytest.mark.parametrize(("order", "units"), [("ZYX", "m"), ("zxy", "cm")])  # --order in any case
def test_bvh_round_trip_through_the_motion_parser(tmp_path, order, units):
    capture = tmp_path / "wave.posestream"
    write_capture(capture, frames=150, skip={40, 41, 97})
    out = tmp_path / "wave.bvh"
    assert main([str(capture), "-o", str(out), "--order", order, "--units", units]) == 0
    clip = capture_to_clip(capture)
    motion = read_bvh(out)
    assert motion.fps == pytest.approx(60.0, abs=1e-5)
    assert len(motion) == len(clip) == 150
    names = motion.skeleton.names
    assert [n for n, end in zip(names, motion.skeleton.is_end, strict=True) if not end] == [
        JOINT_NAMES[j] for j in bvh_joint_order()
    ]
    rows = [names.index(name) for name in JOINT_NAMES]
    worst = np.max(geodesic_angle(motion.local_rot[:, rows], clip.local_rot))
    assert worst < 1e-4, f"round-trip error {worst} rad"
    scale = 100.0 if units == "cm" else 1.0
    np.testing.assert_allclose(motion.skeleton.offsets[rows][1:] / scale, REST_OFFSETS[1:], atol=1e-6)
    # the body stands on the floor: pelvis at the skeleton's standing height, feet at y = 0 at rest
    np.testing.assert_allclose(motion.root_pos / scale, [[0.0, 0.93, 0.0]] * len(motion), atol=1e-6)
    # and the posed joints the BVH describes are the ones the daemon streamed (root-relative)
    received = [s for s in range(150) if s not in {40, 41, 97}]
    positions = motion.global_positions()[received][:, rows] / scale
    expected = np.array([pose_message(s, 0, wave_pose(s / 60))["joints"] for s in received]).reshape(-1, 24, 3)
    np.testing.assert_allclose(positions - positions[:, :1], expected, atol=1e-5)


def test_npz_is_amass_style_and_loads_back(tmp_path):
    capture = tmp_path / "wave.posestream"
    write_capture(capture, frames=90)
    out = tmp_path / "wave.npz"
    assert main([str(capture), "-o", str(out), "--gender", "male"]) == 0
    with np.load(out) as data:
        assert data["poses"].shape == (90, 156) and data["trans"].shape == (90, 3)
        assert data["betas"].shape == (16,) and data["dmpls"].shape == (90, 8)
        assert float(data["mocap_framerate"]) == 60.0
        assert str(data["gender"]) == "male" and str(data["surface_model_type"]) == "smplh"
        assert str(data["trans_convention"]) == "pelvis"
        np.testing.assert_allclose(data["trans"][:, 2], 0.93, atol=1e-9)  # AMASS is z-up: the height is z
        hands = data["poses"].reshape(90, 52, 3)[:, 22:]
        np.testing.assert_allclose(hands, 0.0, atol=1e-12)  # hand joints zero (prosip's hands are identity)
    clip = capture_to_clip(capture)
    back = load_amass(out)
    assert len(back) == 90 and back.fps == 60
    assert np.max(geodesic_angle(back.local_rot, clip.local_rot)) < 1e-6
    np.testing.assert_allclose(back.trans, [[0.0, 0.93, 0.0]] * 90, atol=1e-9)


def _transpose_style_load(path):
    """AMASS the way TransPose/PIP's preprocess.py reads it (public code, in numpy): poses viewed as
    (N, 52, 3), SMPL's right hand taken from SMPL+H joint 37, the first 24 joints kept, betas[:10]."""
    data = np.load(path)
    assert int(data["mocap_framerate"]) == 60  # their 60 Hz branch keeps every frame
    pose = np.asarray(data["poses"], np.float32).reshape(-1, 52, 3)
    pose[:, 23] = pose[:, 37]
    pose = pose[:, :24].copy()
    tran = np.asarray(data["trans"], np.float32)
    shape = np.asarray(data["betas"][:10], np.float32).reshape(-1, 10)
    return pose, tran, shape


def test_npz_loads_in_a_transpose_style_amass_loader(tmp_path):
    """117 frames (a multiple of 13): a 72-wide file would silently become 54 garbage frames here."""
    capture = tmp_path / "wave.posestream"
    write_capture(capture, frames=117)
    out = tmp_path / "wave.npz"
    assert main([str(capture), "-o", str(out)]) == 0
    pose, tran, shape = _transpose_style_load(out)
    assert pose.shape == (117, 24, 3) and tran.shape == (117, 3) and shape.shape == (1, 10)
    clip = capture_to_clip(capture)
    local = axis_angle_to_matrix(pose.astype(np.float64))
    local[:, 0] = AMASS_TO_Y_UP @ local[:, 0]  # their z-up -> y-up step
    assert np.max(geodesic_angle(local, clip.local_rot)) < 1e-5  # float32 in their loader
    np.testing.assert_allclose(tran @ AMASS_TO_Y_UP.T, [[0.0, 0.93, 0.0]] * 117, atol=1e-6)


def test_npz_smpl_layout_behind_a_flag(tmp_path):
    capture = tmp_path / "wave.posestream"
    write_capture(capture, frames=30)
    out = tmp_path / "wave72.npz"
    assert main([str(capture), "-o", str(out), "--npz-layout", "smpl"]) == 0
    with np.load(out) as data:
        assert data["poses"].shape == (30, 72) and data["betas"].shape == (10,) and "dmpls" not in data.files
        assert str(data["surface_model_type"]) == "smpl" and str(data["trans_convention"]) == "pelvis"
    back = load_amass(out)
    assert np.max(geodesic_angle(back.local_rot, capture_to_clip(capture).local_rot)) < 1e-6


def test_live_capture_then_export(tmp_path):
    capture = tmp_path / "live.posestream"
    bvh, npz = tmp_path / "live.bvh", tmp_path / "live.npz"
    with FakeDaemon() as daemon:
        assert main(["--capture", str(capture), "--endpoint", daemon.endpoint, "--frames", "60",
                     "-o", str(bvh), "-o", str(npz)]) == 0
    motion = read_bvh(bvh)
    assert len(motion) >= 60
    with np.load(npz) as data:
        assert data["poses"].shape == (len(motion), 156)


@pytest.mark.slow
def test_recording_export_matches_the_live_stream(tmp_path, tiny_model_path):
    """A session recorded by prosipd, exported offline, gives exactly the poses the daemon streamed live."""
    recording, live = tmp_path / "session.prosiprec", tmp_path / "live.posestream"
    with RealDaemon(tiny_model_path, "--record", str(recording)) as daemon:
        captured = capture(daemon.endpoint, live, frames=120, idle_timeout_s=30)
        daemon.stop()
    assert captured == 120
    out_bvh, out_npz = tmp_path / "session.bvh", tmp_path / "session.npz"
    assert main([str(recording), "--model", str(tiny_model_path), "-o", str(out_bvh), "-o", str(out_npz)]) == 0
    clip = recording_to_clip(recording, tiny_model_path, None)
    live_stream = read_capture(live)
    # the offline run starts at the recording's first frame (its calibration is in the file); the live
    # stream after the daemon's own T-pose calibration: compare the frames both have, by time
    offline_time0 = clip.meta["first_seq"] / 60.0
    compared = 0
    for frame in live_stream.poses:
        index = round((frame.time - offline_time0) * 60.0)
        if 0 <= index < len(clip):
            assert np.max(geodesic_angle(clip.local_rot[index], frame.local_rot)) < 1e-6
            compared += 1
    assert compared == 120
    motion = read_bvh(out_bvh)
    assert len(motion) == len(clip)
    with np.load(out_npz) as data:
        assert data["poses"].shape == (len(clip), 156)


def test_gap_filled_clip_writes_every_frame(tmp_path):
    poses = [decode_pose(pose_message(s, s / 60, wave_pose(s / 60))) for s in (0, 1, 5)]
    clip = poses_to_clip(poses)
    out = tmp_path / "gap.bvh"
    write_bvh(clip, out, clip_offsets(clip))
    assert len(read_bvh(out)) == 6


@pytest.mark.parametrize(
    ("args", "problem"),
    [(["missing.posestream", "-o", "x.bvh"], "no such file"),
     (["{capture}", "-o", "x.fbx"], "unknown output type '.fbx'"),
     (["{capture}"], "at least one output"),
     (["{notcapture}", "-o", "x.bvh"], "notcapture.bin")],
)
def test_bad_input_is_a_one_line_error(tmp_path, args, problem):
    write_capture(tmp_path / "c.posestream", frames=5)
    (tmp_path / "notcapture.bin").write_bytes(b"\x00garbage")
    args = [a.format(capture=tmp_path / "c.posestream", notcapture=tmp_path / "notcapture.bin") for a in args]
    result = subprocess.run([sys.executable, "-m", "prosip.clients.export_motion", *args], cwd=tmp_path,
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 2, result.stderr
    assert problem in result.stderr and result.stderr.count("\n") == 1, result.stderr


def test_a_bad_order_is_refused_before_any_work(tmp_path):
    """argparse refuses it (usage, then one error line), before the input is even looked at."""
    result = subprocess.run([sys.executable, "-m", "prosip.clients.export_motion", "missing.posestream",
                             "-o", "x.bvh", "--order", "zyz"], cwd=tmp_path, capture_output=True, text=True,
                            timeout=60)
    assert result.returncode == 2 and "Traceback" not in result.stderr, result.stderr
    errors = [line for line in result.stderr.splitlines() if "error:" in line]
    assert len(errors) == 1 and "argument --order: invalid choice: 'ZYZ'" in errors[0], result.stderr
    assert "no such file" not in result.stderr and not (tmp_path / "x.bvh").exists()


def test_capture_refuses_an_existing_capture_in_plain_words(tmp_path, capsys):
    earlier = tmp_path / "take1.posestream"
    write_capture(earlier, frames=5)
    before = earlier.read_bytes()
    assert main(["--capture", str(earlier), "--endpoint", free_tcp_endpoint(), "--duration", "0.2"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines == [f"prosip-export-motion: error: {earlier}: already exists; refusing to overwrite it "
                     "(choose another file name or remove it)"]
    assert earlier.read_bytes() == before


@pytest.fixture(scope="module")
def short_recording(tmp_path_factory) -> Path:
    """The first 4 s (241 frames) of the bundled demo session, its calibration included, by the real recorder."""
    path = tmp_path_factory.mktemp("recording") / "short.prosiprec"
    first = None
    with RecordingWriter(path, {"source": DEMO_RECORDING.name}, fsync_interval=-1) as writer:
        for kind, item in iter_records(DEMO_RECORDING):
            if kind == "calibration":
                writer.write_calibration(item)
            elif kind == "sample":
                first = item.host_time if first is None else first
                if item.host_time - first > 4.0:
                    break
                writer.write_sample(item)
    return path


def test_recording_export_under_an_idle_limit_keeps_every_frame(short_recording, tiny_model_path):
    """Only silence is limited (an hour of recording replays for ~20 minutes): a replay that keeps sending is
    exported whole. (A margin of seconds: a loaded CI machine can pause a process for a fraction of one.)"""
    clip = recording_to_clip(short_recording, tiny_model_path, None, idle_timeout_s=5.0)
    assert len(clip) == 241 and clip.meta["filled"] == 0 and clip.meta["damage"] is None


def test_a_replay_that_stays_silent_is_stopped(short_recording, tiny_model_path):
    """No replay gets its first message out within 50 ms of starting (the imports alone take longer)."""
    started = time.monotonic()
    with pytest.raises(ProsipError, match=r"short.prosiprec: the replay sent nothing for 0.05 s after it started"):
        recording_to_clip(short_recording, tiny_model_path, None, start_timeout_s=0.05)
    assert time.monotonic() - started < 10  # stopped at once, its daemon killed


def _builtin_clip(frames: int = 20):
    """The wave with the collars turned (up to ~21°), on the daemon's built-in body (collars on the neck)."""
    local = np.stack([wave_pose(i / 60) for i in range(frames)])
    for i in range(frames):
        local[i, 13] = rot_z(0.3 * np.sin(i / 5)) @ rot_y(0.2)
        local[i, 14] = rot_z(-0.25)
    return MotionClip(name="wave", local_rot=local, trans=np.zeros((frames, 3)), fps=60, source="test",
                      meta={"has_trans": False})


def test_bvh_collars_leave_the_neck_and_load_in_a_third_party_parser(tmp_path):
    """bvhio (PyPI) reads the export; no joint sits on another; the motion is the stream's."""
    bvhio = pytest.importorskip("bvhio")
    from prosip.clients.export_motion import COLLAR_FRACTION, builtin_offsets
    from prosip.motion.body import builtin_body

    clip = _builtin_clip()
    body_offsets = builtin_offsets()
    assert np.linalg.norm(body_offsets[13] - body_offsets[12]) < 1e-9  # the built-in body's collars: on the neck
    out = tmp_path / "builtin.bvh"
    write_bvh(clip, out, body_offsets)
    root = bvhio.readAsHierarchy(str(out))
    names = [joint.Name for joint, _, _ in root.layout()]
    assert names == [JOINT_NAMES[j] for j in bvh_joint_order()]
    root.loadRestPose()
    rest = {joint.Name: np.array(joint.PositionWorld) for joint, _, _ in root.layout()}
    points = np.array([rest[name] for name in JOINT_NAMES])
    gaps = np.linalg.norm(points[:, None] - points[None], axis=-1) + np.eye(len(points))
    assert gaps.min() > 0.03, "two joints of the BVH coincide"
    for side, (collar, shoulder) in enumerate(((13, 16), (14, 17))):
        np.testing.assert_allclose(rest[JOINT_NAMES[collar]] - rest["neck"],
                                   COLLAR_FRACTION * body_offsets[shoulder], atol=1e-6)
        assert (-1) ** side * (rest[JOINT_NAMES[collar]][0] - rest["neck"][0]) > 0.04  # to its own side
    _, joints = builtin_body().forward(clip.local_rot)
    worst = np.zeros(24)
    for frame in range(len(clip)):
        root.loadPose(frame)
        posed = {joint.Name: np.array(joint.PositionWorld) for joint, _, _ in root.layout()}
        got = np.array([posed[name] for name in JOINT_NAMES])
        error = np.linalg.norm((got - got[0]) - (joints[frame] - joints[frame, 0]), axis=-1)
        worst = np.maximum(worst, error)
    arm = [16, 17, 18, 19, 20, 21, 22, 23]
    body = [j for j in range(24) if j not in (13, 14, *arm)]
    assert worst[body].max() < 1e-5  # exact (6 decimals in the file)
    assert worst[arm].max() < 0.006  # collars turned by up to 21°: the documented swing bound (5 mm at 20°)
