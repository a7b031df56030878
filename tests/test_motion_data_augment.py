"""Mirroring and speed/frame-rate resampling."""

from __future__ import annotations

import numpy as np
import pytest

from prosip.motion.augment import (
    KNEE_RANGE_RAD,
    POSE_OFFSET_SHARES,
    change_speed,
    mirror,
    resample,
    with_crouch_hold,
    with_pose_offsets,
)
from prosip.motion.body import BodyModel, builtin_body
from prosip.motion.imu import synthesize
from prosip.rotations import axis_angle_to_matrix, geodesic_angle, rot_x, rot_y, rot_z
from prosip.skeleton import JOINT_NAMES, MIRROR_JOINTS, MIRROR_REFLECTION, MIRROR_SENSORS
from prosip.types import MotionClip

P = MIRROR_REFLECTION


def _clip(n=60, seed=0) -> MotionClip:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 60.0
    aa = 0.6 * np.sin(t[:, None, None] * rng.uniform(1, 4, (1, 24, 3)) + rng.uniform(0, 6, (1, 24, 3)))
    return MotionClip(name="c", local_rot=axis_angle_to_matrix(aa),
                      trans=np.stack([np.sin(t), 0.9 + 0.1 * t, t], -1), subject="s", source="test")


def _symmetric_body() -> BodyModel:
    """The built-in skeleton made exactly left/right symmetric (mirroring then commutes with FK)."""
    body = builtin_body()
    off = body.bone_offsets
    sym = 0.5 * (off + off[list(MIRROR_JOINTS)] @ P)
    rest = np.zeros_like(off)
    for j in range(1, 24):
        rest[j] = rest[body.parents[j]] + sym[j]
    sensor = 0.5 * (body.sensor_offsets + body.sensor_offsets[list(MIRROR_SENSORS)] @ P)
    return BodyModel(name="sym", parents=body.parents, rest_joints=rest, sensor_offsets=sensor)


def test_mirror_twice_is_identity():
    clip = _clip()
    twice = mirror(mirror(clip))
    np.testing.assert_allclose(twice.local_rot, clip.local_rot, atol=1e-15)
    np.testing.assert_allclose(twice.trans, clip.trans, atol=1e-6)
    assert twice.name == clip.name and not twice.meta["mirrored"] and mirror(clip).meta["mirrored"]
    seq = synthesize(clip, builtin_body())
    back = mirror(mirror(seq))
    for field in ("ori", "acc", "pose", "trans"):
        np.testing.assert_allclose(getattr(back, field), getattr(seq, field), atol=1e-15)


def test_mirror_swaps_sides_and_commutes_with_synthesis():
    body = _symmetric_body()
    clip = _clip()
    clip.local_rot[:, 16] = rot_z(np.full(len(clip), 1.2))  # raise the left arm
    mirrored = mirror(clip)
    _, joints = body.forward(clip.local_rot, clip.trans)
    _, mjoints = body.forward(mirrored.local_rot, mirrored.trans)
    np.testing.assert_allclose(mjoints, joints[:, list(MIRROR_JOINTS)] @ P, atol=1e-12)
    # the left wrist went up in the original; the right wrist goes up in the mirror
    assert joints[0, 20, 1] - joints[0, 16, 1] > 0.2
    assert mjoints[0, 21, 1] - mjoints[0, 17, 1] > 0.2
    a = mirror(synthesize(clip, body))
    b = synthesize(mirrored, body)
    np.testing.assert_allclose(b.ori, a.ori, atol=1e-12)
    np.testing.assert_allclose(b.acc, a.acc, atol=1e-8)
    np.testing.assert_allclose(b.ori[:, 1], P @ synthesize(clip, body).ori[:, 0] @ P, atol=1e-12)
    assert np.allclose(np.linalg.det(b.ori), 1.0, atol=1e-6)
    with pytest.raises(TypeError):
        mirror("clip")


def test_resample_120_to_60_picks_frames_and_other_rates_slerp():
    clip = _clip(n=121)
    clip.fps = 120.0
    half = resample(clip, 60)
    assert half.fps == 60 and len(half) == 61
    np.testing.assert_array_equal(half.local_rot, clip.local_rot[::2])
    # constant spin about y at 100 Hz -> 60 Hz: slerp keeps the angle linear in time
    n = 101
    spin = MotionClip(name="s", local_rot=np.broadcast_to(np.eye(3), (n, 24, 3, 3)).copy(), trans=np.zeros((n, 3)),
                      fps=100.0)
    spin.local_rot[:, 0] = rot_y(np.linspace(0, 2.0, n))
    out = resample(spin, 60)
    assert len(out) == 61
    np.testing.assert_allclose(out.local_rot[:, 0], rot_y(2.0 * np.arange(61) / 60), atol=1e-9)


def test_change_speed():
    n = 61
    clip = MotionClip(name="s", local_rot=np.broadcast_to(np.eye(3), (n, 24, 3, 3)).copy(),
                      trans=np.stack([np.arange(n) * 0.01, np.zeros(n), np.zeros(n)], -1))
    clip.local_rot[:, 5] = rot_y(np.linspace(0, 1.2, n))
    fast = change_speed(clip, 2.0)
    assert len(fast) == 31 and fast.fps == clip.fps and fast.meta["speed"] == 2.0
    np.testing.assert_allclose(fast.local_rot, clip.local_rot[::2], atol=1e-12)
    slow = change_speed(clip, 0.5)
    assert len(slow) == 121
    np.testing.assert_allclose(slow.local_rot[1, 5], rot_y(0.01), atol=1e-9)  # slerp midpoint
    np.testing.assert_allclose(slow.trans[1], [0.005, 0, 0], atol=1e-6)
    with pytest.raises(ValueError):
        change_speed(clip, 0)


def test_pose_offsets_move_only_the_chosen_joints_smoothly_and_keep_the_knees_hinges():
    """--pose-offsets: hips, shoulders, spine and knees change by at most their share of the size, slowly;
    every other joint, the root and the translation stay; a knee stays a bend about x within its range."""
    n = 600
    clip = _clip(n, seed=3)
    local = clip.local_rot.copy()
    knees = [JOINT_NAMES.index("left_knee"), JOINT_NAMES.index("right_knee")]
    local[:, knees] = rot_x(np.linspace(0.0, 2.5, n))[:, None]  # a hinge, up to 143°
    clip = MotionClip(name="c", local_rot=local, trans=clip.trans, subject="s", source="test")
    out = with_pose_offsets(clip, np.random.default_rng(0), degrees=30.0)
    assert out.name == "c+offsets" and out.meta["pose_offsets_deg"] == 30.0
    moved = np.degrees(geodesic_angle(clip.local_rot, out.local_rot))  # (n, 24)
    shares = {JOINT_NAMES.index(name): share for name, share in POSE_OFFSET_SHARES.items()}
    for j in range(24):
        if j in shares:  # at most the share of 30° on each of three axes, and really moved
            assert moved[:, j].max() <= 30.0 * shares[j] * np.sqrt(3) + 1e-6 and moved[:, j].mean() > 1.0
        elif j not in knees:
            assert moved[:, j].max() < 1e-6, JOINT_NAMES[j]
    np.testing.assert_allclose(out.trans, clip.trans, atol=1e-12)
    for knee in knees:
        rot = out.local_rot[:, knee]
        np.testing.assert_allclose(rot[:, 0], np.broadcast_to([1.0, 0.0, 0.0], (n, 3)), atol=1e-9)
        bend = np.arctan2(rot[:, 2, 1], rot[:, 1, 1])
        assert bend.min() >= KNEE_RANGE_RAD[0] - 1e-9 and bend.max() <= KNEE_RANGE_RAD[1] + 1e-9
        assert moved[:, knee].max() <= 30.0 * 0.7 + 1e-6 and moved[:, knee].mean() > 1.0
    step = np.degrees(geodesic_angle(out.local_rot[1:], out.local_rot[:-1]) -
                      geodesic_angle(clip.local_rot[1:], clip.local_rot[:-1]))
    assert np.abs(step).max() < 3.0  # slow: a few degrees a frame at most on top of the motion's own
    again = with_pose_offsets(clip, np.random.default_rng(0), degrees=30.0)
    np.testing.assert_allclose(again.local_rot, out.local_rot, atol=1e-12)


def test_crouch_hold_eases_into_a_held_crouch_with_the_feet_planted_then_goes_on_with_the_clip():
    """--crouch: the first frame held, a crouch (knees bent, shins forward, feet flat) held still with the
    feet where they stood and the lower foot on its floor, then the clip from its second frame on."""
    clip = _clip(400, seed=5)
    body = builtin_body()
    for seed in range(6):
        out = with_crouch_hold(clip, np.random.default_rng(seed))
        assert out.name == "c+crouch"
        at, frames = out.meta["crouch"]["hold_at"], out.meta["crouch"]["hold_frames"]
        assert 55 <= frames <= 180
        lead = len(out) - (3 * 60)  # the copy ends with the clip's frames 1..180
        np.testing.assert_allclose(out.local_rot[lead:], clip.local_rot[1:181], atol=1e-12)
        np.testing.assert_allclose(out.trans[lead:], clip.trans[1:181], atol=1e-12)
        held = out.local_rot[at : at + frames]
        np.testing.assert_allclose(held, np.broadcast_to(held[0], held.shape), atol=1e-12)
        glob, joints = body.forward(out.local_rot[:lead], out.trans[:lead])
        feet = joints[:, [7, 8, 10, 11]]
        np.testing.assert_allclose(feet[..., [0, 2]].mean(axis=1), np.broadcast_to(feet[0][:, [0, 2]].mean(axis=0),
                                   (lead, 2)), atol=1e-9)
        np.testing.assert_allclose(feet[..., 1].min(axis=1), feet[0, :, 1].min(), atol=1e-9)
        for side in ("left", "right"):
            knee = np.degrees(geodesic_angle(held[0, JOINT_NAMES.index(f"{side}_knee")], np.eye(3)))
            shin_axis = glob[at, JOINT_NAMES.index(f"{side}_knee")] @ np.array([0.0, -1.0, 0.0])
            shin_tilt = np.degrees(np.arccos(-shin_axis[1]))
            foot_up = glob[at, JOINT_NAMES.index(f"{side}_ankle")] @ np.array([0.0, 1.0, 0.0])
            assert 29.0 <= knee <= 150.0 and 0.0 < shin_tilt < 45.0
            assert np.degrees(np.arccos(np.clip(foot_up[1], -1, 1))) < 15.0  # the feet flat on the floor
        heading = glob[at, 0] @ np.array([0.0, 0.0, 1.0])
        first = clip.local_rot[0, 0] @ np.array([0.0, 0.0, 1.0])
        assert np.degrees(abs(np.arctan2(heading[0], heading[2]) - np.arctan2(first[0], first[2]))) < 1e-6
        seq = synthesize(out, body, None)
        assert np.abs(seq.acc[at + 5 : at + frames - 5]).max() < 1e-9  # still inside the hold
    again = with_crouch_hold(clip, np.random.default_rng(0))
    np.testing.assert_allclose(again.local_rot, with_crouch_hold(clip, np.random.default_rng(0)).local_rot, atol=1e-12)
