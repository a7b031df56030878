"""Pose-stream client: schema checks, capture to a file over a real ZeroMQ socket, read back, gap filling."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from clients_support import FakeDaemon, forward_kinematics, pose_message, wave_pose

from prosip.clients.posestream import (
    CaptureWriter,
    capture,
    capture_to_clip,
    decode_pose,
    is_capture_file,
    poses_to_clip,
    read_capture,
)
from prosip.errors import ContractError, InputFileError
from prosip.rotations import geodesic_angle


def test_decode_pose_reads_the_schema():
    local = wave_pose(0.3)
    frame = decode_pose(pose_message(7, 0.1, local, stale=[0, 1, 0, 0, 0, 1], latency_ms=3.0))
    assert frame.seq == 7 and frame.time == pytest.approx(0.1) and frame.latency_ms == 3.0
    assert np.max(geodesic_angle(frame.local_rot, local)) < 1e-9
    np.testing.assert_allclose(frame.joints, forward_kinematics(local), atol=1e-6)
    assert frame.stale.tolist() == [False, True, False, False, False, True]


@pytest.mark.parametrize(
    ("change", "field"),
    [({"v": 3}, "version"), ({"pose": [0.0] * 71}, "'pose'"), ({"contact": [0.5]}, "'contact'"),
     ({"joints": "x"}, "'joints'"),
     ({"stale": [False] * 5}, "'stale'"), ({"seq": None}, "'seq'"), ({"joints": [float("nan")] * 72}, "NaN")],
)
def test_decode_pose_names_the_bad_field(change, field):
    msg = {**pose_message(0, 0.0, wave_pose(0.0)), **change}
    with pytest.raises(ContractError, match=field):
        decode_pose(msg)


def test_unmeasured_latency_is_nan():
    frame = decode_pose({**pose_message(0, 0.0, wave_pose(0.0)), "latency_ms": None})
    assert np.isnan(frame.latency_ms)


def test_capture_over_zmq_and_read_back(tmp_path):
    path = tmp_path / "live.posestream"
    with FakeDaemon(stale_slot=2) as daemon:
        written = capture(daemon.endpoint, path, frames=75, idle_timeout_s=5.0)
    assert written == 75
    assert is_capture_file(path)
    stream = read_capture(path)
    assert len(stream.poses) == 75 and stream.statuses, "poses and at least one status were captured"
    assert stream.header["endpoint"].startswith("tcp://")
    for frame in stream.poses:  # every captured pose is the fake daemon's motion at its time
        expected = wave_pose(frame.time)
        assert np.max(geodesic_angle(frame.local_rot, expected)) < 1e-6
        assert frame.stale.tolist() == [False, False, True, False, False, False]
    clip = capture_to_clip(path)
    assert len(clip) == stream.poses[-1].seq - stream.poses[0].seq + 1
    assert clip.fps == 60


def test_capture_of_an_encrypted_stream(tmp_path):
    import zmq.auth

    from prosip.clients.posestream import CurveKeys

    server_public, server_secret = zmq.auth.create_certificates(str(tmp_path), "server")
    _, client_secret = zmq.auth.create_certificates(str(tmp_path), "viewer")
    keys = CurveKeys.load(server_public, client_secret)
    with FakeDaemon(curve_secret_file=server_secret) as daemon:
        assert capture(daemon.endpoint, tmp_path / "a.posestream", frames=10, curve=keys) == 10
        # without keys the handshake never completes: nothing arrives
        assert capture(daemon.endpoint, tmp_path / "b.posestream", frames=10, idle_timeout_s=0.5) == 0
    with pytest.raises(InputFileError, match="no secret key"):
        CurveKeys.load(server_public, server_public)


def test_gaps_are_filled_by_slerp():
    poses = [decode_pose(pose_message(s, s / 60, wave_pose(s / 60))) for s in (10, 11, 14, 15)]
    clip = poses_to_clip(poses)
    assert len(clip) == 6 and clip.meta["filled"] == 2
    # the motion is smooth, so the filled frames lie close to the true ones
    for i, seq in enumerate(range(10, 16)):
        assert np.max(geodesic_angle(clip.local_rot[i], wave_pose(seq / 60))) < 0.01
    assert np.isnan(clip.meta["joints"][2]).all() and not np.isnan(clip.meta["joints"][0]).any()


def test_not_a_capture_is_a_one_line_error(tmp_path):
    bad = tmp_path / "bad.posestream"
    bad.write_bytes(msgpack.packb({"format": "something-else"}))
    with pytest.raises(InputFileError, match="not a pose-stream capture"):
        read_capture(bad)
    empty = tmp_path / "empty.posestream"
    with CaptureWriter(empty):
        pass
    with pytest.raises(InputFileError, match="no pose messages"):
        read_capture(empty)
    corrupt = tmp_path / "corrupt.posestream"
    with CaptureWriter(corrupt) as writer:
        writer.write("pose", {**pose_message(0, 0.0, wave_pose(0.0)), "pose": [1.0, 2.0]})
    with pytest.raises(InputFileError, match=r"record 1: .*'pose' has 2 values"):
        read_capture(corrupt)
    assert not is_capture_file(tmp_path / "missing.posestream")
