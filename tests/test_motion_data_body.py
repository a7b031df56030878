"""Body model kinematics, virtual-IMU synthesis and the sensor error model."""

from __future__ import annotations

import numpy as np
import pytest

from prosip.motion.body import BodyModel, builtin_body, load_body
from prosip.motion.imu import finite_difference_acceleration, synthesize
from prosip.motion.sensor_noise import SensorNoise
from prosip.rotations import geodesic_angle, random_rotations, rot_y
from prosip.skeleton import PARENTS, ROOT_SENSOR, SENSOR_JOINTS
from prosip.types import ImuSequence, MotionClip


def _still_clip(n: int, fps: float = 60.0) -> MotionClip:
    return MotionClip(name="still", local_rot=np.broadcast_to(np.eye(3), (n, 24, 3, 3)).copy(),
                      trans=np.zeros((n, 3)), fps=fps, subject="t", source="test")


def test_fk_keeps_bone_lengths_for_random_poses():
    body = builtin_body()
    rng = np.random.default_rng(0)
    local = random_rotations(50 * 24, rng).reshape(50, 24, 3, 3)
    trans = rng.normal(size=(50, 3))
    glob, joints = body.forward(local, trans)
    rest_lengths = np.linalg.norm(body.bone_offsets, axis=-1)
    for j in range(1, 24):
        lengths = np.linalg.norm(joints[:, j] - joints[:, PARENTS[j]], axis=-1)
        np.testing.assert_allclose(lengths, rest_lengths[j], atol=1e-9)
    np.testing.assert_allclose(joints[:, 0], trans, atol=1e-6)  # pelvis at trans (articulate convention)
    np.testing.assert_allclose(glob[:, 0], local[:, 0], atol=1e-6)
    np.testing.assert_allclose(np.swapaxes(glob, -1, -2) @ glob, np.broadcast_to(np.eye(3), glob.shape), atol=1e-9)


def test_zero_pose_is_rest_skeleton_and_height_scales():
    body = builtin_body()
    _, joints = body.forward(np.broadcast_to(np.eye(3), (1, 24, 3, 3)), None)
    np.testing.assert_allclose(joints[0], body.rest_joints - body.rest_joints[0], atol=1e-12)
    tall = builtin_body(height=2.0 * body.height)
    np.testing.assert_allclose(tall.bone_offsets, 2.0 * body.bone_offsets, atol=1e-6)
    np.testing.assert_allclose(tall.sensor_offsets, 2.0 * body.sensor_offsets, atol=1e-6)
    assert load_body(None).name == "builtin" and not body.has_mesh
    with pytest.raises(ValueError, match="no mesh"):
        body.vertices(np.broadcast_to(np.eye(3), (1, 24, 3, 3)))


def test_builtin_sensor_points_sit_where_documented():
    body = builtin_body()
    pts = body.sensor_points(np.broadcast_to(np.eye(3), (1, 24, 3, 3)), np.zeros((1, 3)))[0]
    _, j = body.forward(np.broadcast_to(np.eye(3), (1, 24, 3, 3)), np.zeros((1, 3)))
    j = j[0]
    np.testing.assert_allclose(pts[0], j[18] + 0.8 * (j[20] - j[18]), atol=1e-6)  # left forearm near the wrist
    assert pts[0][0] > 0 and pts[1][0] < 0  # +x is body-left
    assert j[7][1] < pts[2][1] < j[4][1]  # lower leg: below the knee, above the ankle
    assert pts[4][1] > j[15][1]  # head sensor above the head joint


def test_constant_translation_acceleration_is_exact():
    n, fps, a = 40, 60.0, np.array([1.5, -2.0, 0.5])
    clip = _still_clip(n, fps)
    t = np.arange(n) / fps
    clip.trans = 0.5 * a * t[:, None] ** 2
    seq = synthesize(clip, builtin_body())
    np.testing.assert_allclose(seq.acc[1:-1], np.broadcast_to(a, (n - 2, 6, 3)), atol=1e-9)
    np.testing.assert_allclose(seq.acc[[0, -1]], 0.0, atol=1e-6)


def test_spinning_pelvis_gives_centripetal_acceleration():
    """The pelvis sensor sits 10 cm behind the pelvis; spinning at ω about y gives |a| = ω² r inward."""
    n, fps, omega = 120, 60.0, 2.0 * np.pi * 0.5
    clip = _still_clip(n, fps)
    clip.local_rot[:, 0] = rot_y(omega * np.arange(n) / fps)
    body = builtin_body()
    seq = synthesize(clip, body)
    r = np.linalg.norm(body.sensor_offsets[ROOT_SENSOR])
    center = np.zeros(3)
    inner = slice(4, n - 4)
    points = body.sensor_points(clip.local_rot, clip.trans)[:, ROOT_SENSOR]
    expected = -(omega**2) * (points - center)
    # step-4 difference of a circle: factor (2 − 2cos ωh)/h² vs ω², h = 4/f: < 0.5 % at this ω
    np.testing.assert_allclose(seq.acc[inner, ROOT_SENSOR], expected[inner], rtol=0, atol=0.005 * omega**2 * r)
    # orientation = global rotation of the sensor joint
    np.testing.assert_allclose(seq.ori[:, ROOT_SENSOR], clip.local_rot[:, 0], atol=1e-6)


def test_swinging_forearm_matches_analytic_acceleration():
    """Left elbow swinging forward/back sinusoidally: the wrist-side sensor point follows a known arc."""
    n, fps = 180, 60.0
    t = np.arange(n) / fps
    amp, freq = 0.8, 0.5  # slow enough that the step-4 difference (h = 1/15 s) is within 3 %
    theta = amp * np.sin(2 * np.pi * freq * t)
    clip = _still_clip(n, fps)
    clip.local_rot[:, 18] = rot_y(theta)
    body = builtin_body()
    seq = synthesize(clip, body)
    d = body.sensor_offsets[0]  # offset from the elbow, rotated about y
    w = 2 * np.pi * freq
    th_d = amp * w * np.cos(w * t)
    th_dd = -amp * w * w * np.sin(w * t)
    # p = elbow + Ry(θ) d; p'' = Ry'' d = (θ'' K + θ'² K²) Ry(θ) d with K = skew(y)
    k = np.array([[0, 0, 1], [0, 0, 0], [-1, 0, 0]], float)
    rd = rot_y(theta) @ d
    analytic = th_dd[:, None] * (rd @ k.T) + (th_d**2)[:, None] * (rd @ (k @ k).T)
    inner = slice(4, n - 4)
    err = np.abs(seq.acc[inner, 0] - analytic[inner]).max()
    assert np.abs(analytic).max() > 0.5
    assert err < 0.03 * np.abs(analytic).max(), err
    assert np.allclose(seq.acc[:, 1], 0.0, atol=1e-6)  # the right arm did not move


def test_finite_difference_matches_conventions_formula():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(20, 2, 3))
    a = finite_difference_acceleration(p, 30.0)
    assert np.all(a[0] == 0) and np.all(a[-1] == 0)
    np.testing.assert_allclose(a[2], (p[1] - 2 * p[2] + p[3]) * 900, atol=1e-6)
    np.testing.assert_allclose(a[10], (p[6] - 2 * p[10] + p[14]) * 900 / 16, atol=1e-6)
    np.testing.assert_allclose(a[15], (p[11] - 2 * p[15] + p[19]) * 900 / 16, atol=1e-6)
    np.testing.assert_allclose(a[16], (p[15] - 2 * p[16] + p[17]) * 900, atol=1e-6)


def _random_motion(n: int = 90, seed: int = 2) -> MotionClip:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 60.0
    aa = np.sin(t[:, None, None] * rng.uniform(1, 4, (1, 24, 3)) + rng.uniform(0, 6, (1, 24, 3))) * 0.4
    from prosip.rotations import axis_angle_to_matrix

    clip = _still_clip(n)
    clip.local_rot = axis_angle_to_matrix(aa)
    clip.trans = np.stack([np.sin(t), 0.9 + 0.05 * np.cos(3 * t), 0.3 * t], -1)
    return clip


def test_noise_is_seeded_and_off_is_exact():
    clip, body = _random_motion(), builtin_body()
    exact = synthesize(clip, body)
    assert isinstance(exact, ImuSequence) and exact.meta["noise"] is False
    off = synthesize(clip, body, SensorNoise.off(), np.random.default_rng(5))
    np.testing.assert_array_equal(off.acc, exact.acc)
    np.testing.assert_array_equal(off.ori, exact.ori)
    noisy1 = synthesize(clip, body, SensorNoise(seed=3))
    noisy2 = synthesize(clip, body, SensorNoise(seed=3))
    noisy3 = synthesize(clip, body, SensorNoise(), np.random.default_rng(4))
    np.testing.assert_array_equal(noisy1.acc, noisy2.acc)
    np.testing.assert_array_equal(noisy1.ori, noisy2.ori)
    assert not np.allclose(noisy1.acc, noisy3.acc, atol=1e-6)
    # errors of the size the parameters describe: a few degrees, well under 1 m/s² on average
    ang = np.degrees(geodesic_angle(noisy1.ori, exact.ori))
    assert 0.5 < ang.mean() < 10.0
    acc_err = np.linalg.norm(noisy1.acc - exact.acc, axis=-1)
    assert 0.05 < np.median(acc_err) < 2.0
    # still unit rotations
    np.testing.assert_allclose(noisy1.ori @ np.swapaxes(noisy1.ori, -1, -2),
                               np.broadcast_to(np.eye(3), noisy1.ori.shape), atol=1e-9)


def test_noise_gravity_leak_follows_tilt():
    """A still body: with only orientation jitter, the acc error is the gravity leak g·sin(tilt)."""
    clip, body = _still_clip(200), builtin_body()
    noise = SensorNoise(acc_white_std=0, acc_bias_std=0, ori_white_deg=1.0, heading_drift_deg_per_sqrt_s=0,
                        mount_rot_deg=0, placement_std_m=0, seed=0)
    seq = synthesize(clip, body, noise)
    tilt = np.arccos(np.clip(seq.ori[..., 1, 1], -1, 1))  # angle between the bone's y and up
    leak = np.linalg.norm(seq.acc, axis=-1)
    np.testing.assert_allclose(leak, 2 * 9.80665 * np.sin(tilt / 2), rtol=1e-6, atol=1e-9)


def test_heading_drift_only_turns_about_vertical():
    clip, body = _still_clip(600), builtin_body()
    noise = SensorNoise(0, 0, 0, heading_drift_deg_per_sqrt_s=2.0, mount_rot_deg=0, placement_std_m=0, seed=1)
    seq = synthesize(clip, body, noise)
    np.testing.assert_allclose(seq.ori[..., 1, :], np.broadcast_to([0, 1, 0], seq.ori.shape[:-1]), atol=1e-9)
    np.testing.assert_allclose(seq.ori[0], np.broadcast_to(np.eye(3), (6, 3, 3)), atol=1e-12)
    assert np.degrees(geodesic_angle(seq.ori[-1], np.eye(3))).max() > 0.5
    np.testing.assert_allclose(seq.acc, 0.0, atol=1e-9)  # gravity stays vertical under heading drift


def test_body_model_rejects_wrong_tree():
    with pytest.raises(ValueError, match="parents"):
        BodyModel(name="x", parents=np.arange(24) - 1, rest_joints=np.zeros((24, 3)), sensor_offsets=np.zeros((6, 3)))
    assert SENSOR_JOINTS == (18, 19, 4, 5, 15, 0)
