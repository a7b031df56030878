"""The field's metrics on hand-made cases whose answers are known in closed form."""

from __future__ import annotations

import numpy as np
import pytest

from prosip.evaluation import metrics
from prosip.features import local_to_global
from prosip.rotations import random_rotations, rot_x, rot_z
from prosip.skeleton import NUM_JOINTS, PARENTS


class StickBody:
    """Forward kinematics over fixed bone offsets (a stand-in with no mesh, for closed-form answers)."""

    has_mesh = False

    def __init__(self, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        self.offsets = rng.normal(scale=0.15, size=(NUM_JOINTS, 3))
        self.offsets[0] = 0.0

    def forward(self, local_rot, trans=None):
        glob = local_to_global(np.asarray(local_rot, dtype=np.float64))
        joints = np.zeros(glob.shape[:-2] + (3,))
        for j in range(1, NUM_JOINTS):
            p = PARENTS[j]
            joints[:, j] = joints[:, p] + np.einsum("nij,j->ni", glob[:, p], self.offsets[j])
        if trans is not None:
            joints = joints + np.asarray(trans)[:, None, :]
        return glob, joints


class MeshBody(StickBody):
    """Each 'vertex' is a joint position: lets the VPE path be checked against JPE."""

    has_mesh = True

    def vertices(self, local_rot, trans=None):
        return self.forward(local_rot, trans)[1]


def _random_pose(n: int, seed: int) -> np.ndarray:
    return random_rotations(n * NUM_JOINTS, np.random.default_rng(seed)).reshape(n, NUM_JOINTS, 3, 3)


def test_identical_poses_give_zero_error_and_static_pose_zero_jitter():
    pose = np.repeat(_random_pose(1, 0), 10, axis=0)
    errors = metrics.frame_errors(pose, pose, MeshBody())
    summary = metrics.sequence_metrics(errors)
    for key in ("sip", "jae", "jpe", "vpe", "jitter", "jitter_true"):
        assert summary[key][0] == pytest.approx(0.0, abs=1e-9), key


def test_one_hip_rotated_by_30_degrees():
    """A 30° error at the left hip is inherited by its chain (hip, knee, ankle, foot): 4 of 24 joints."""
    body = StickBody(1)
    true = _random_pose(6, 1)
    pred = true.copy()
    pred[:, 1] = pred[:, 1] @ rot_x(np.radians(30.0))
    summary = metrics.sequence_metrics(metrics.frame_errors(pred, true, body))
    assert summary["jae"][0] == pytest.approx(4 * 30.0 / 24, abs=1e-6)
    assert summary["sip"][0] == pytest.approx(30.0 / 4, abs=1e-6)
    # constant error on every frame: per-joint std is zero
    assert summary["jae"][1] == pytest.approx(0.0, abs=1e-6)
    # position: each joint below the hip moves on a circle about the hip by 30°
    true_rr = metrics.root_relative(true)
    _, joints_t = body.forward(true_rr)
    glob_t = local_to_global(true_rr)
    axis = glob_t[:, 1] @ np.array([1.0, 0.0, 0.0])  # the hip's x axis in M
    expected = np.zeros(6)
    for j in (4, 7, 10):
        rel = joints_t[:, j] - joints_t[:, 1]
        radial = rel - np.sum(rel * axis, axis=-1, keepdims=True) * axis
        expected += 2 * np.linalg.norm(radial, axis=-1) * np.sin(np.radians(15.0)) * 100
    assert summary["jpe"][0] == pytest.approx((expected / 24).mean(), rel=1e-6)


def test_root_and_ignored_joints_do_not_count():
    """Errors at the root (global heading) and at the ignored wrists/ankles are set aside by step 1."""
    true = _random_pose(4, 2)
    pred = true.copy()
    pred[:, 0] = rot_z(1.0) @ pred[:, 0]
    pred[:, [7, 8, 10, 11, 20, 21, 22, 23]] = _random_pose(4, 3)[:, :8]
    summary = metrics.sequence_metrics(metrics.frame_errors(pred, true, StickBody()))
    assert summary["jae"][0] == pytest.approx(0.0, abs=1e-9)
    assert summary["jpe"][0] == pytest.approx(0.0, abs=1e-9)


def test_jerk_of_a_constant_jerk_trajectory():
    fps = 60.0
    jerk = np.array([3.0, -4.0, 12.0])  # |j| = 13 m/s³
    t = np.arange(20) / fps
    points = (t[:, None] ** 3 / 6.0 * jerk + 0.5 * t[:, None] ** 2 * 2.0 + 0.1)[:, None, :]
    magnitude = metrics.jerk_magnitude(points, fps)
    assert magnitude.shape == (17, 1)
    assert np.allclose(magnitude, 13.0, rtol=1e-6, atol=1e-6)


def test_jitter_is_measured_on_the_prediction_in_the_stated_unit():
    """Jitter is the predicted joints' third difference × fps³ (truth only as a reference), reported /100."""
    body = StickBody(4)
    n, fps = 30, 60.0
    t = np.arange(n) / fps
    alpha = 40.0  # rad/s²: angle = alpha t² / 2
    true = np.repeat(np.eye(3)[None, None], n, 0).repeat(NUM_JOINTS, 1)
    pred = true.copy()
    pred[:, 16] = rot_z(0.5 * alpha * t**2)
    errors = metrics.frame_errors(pred, true, body)
    _, joints = body.forward(metrics.root_relative(pred))
    manual = np.linalg.norm(np.diff(joints, n=3, axis=0), axis=-1) * fps**3
    assert np.allclose(errors.jerk_pred, manual, atol=1e-6)
    assert np.allclose(errors.jerk_true, 0.0, atol=1e-6)
    summary = metrics.sequence_metrics(errors)
    assert summary["jitter"][0] == pytest.approx(manual.mean() / 100.0)
    assert metrics.JITTER_UNIT == "10² m/s³"


def test_mesh_error_follows_the_vertices_and_is_skipped_without_a_mesh():
    true, pred = _random_pose(5, 5), _random_pose(5, 6)
    with_mesh = metrics.sequence_metrics(metrics.frame_errors(pred, true, MeshBody()))
    assert with_mesh["vpe"] == pytest.approx(with_mesh["jpe"])
    without = metrics.sequence_metrics(metrics.frame_errors(pred, true, StickBody()))
    assert "vpe" not in without


def test_std_is_per_joint_over_frames_and_aggregation_is_per_sequence():
    per_frame = np.array([[0.0, 10.0], [2.0, 10.0], [4.0, 10.0]])
    mean, std = metrics.mean_and_std(per_frame)
    assert mean == pytest.approx(6.0)
    assert std == pytest.approx((2.0 + 0.0) / 2)  # joint 0 std (ddof=1) = 2, joint 1 = 0
    long_seq = {"jae": (10.0, 1.0)}
    short_seq = {"jae": (20.0, 3.0)}
    assert metrics.aggregate([long_seq, short_seq])["jae"] == pytest.approx((15.0, 2.0))


def test_mismatched_shapes_are_refused():
    with pytest.raises(ValueError, match="shape"):
        metrics.frame_errors(_random_pose(3, 0), _random_pose(4, 0), StickBody())
