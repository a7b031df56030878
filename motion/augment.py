"""Augmentations for small motion datasets: left/right mirroring, playback-speed changes, still
segments and random pose offsets.

Mirroring reflects the world through the body's sagittal plane, P = MIRROR_REFLECTION = diag(−1, 1, 1)
(+x is body-left in M), and swaps left and right: joint j takes the rotation of MIRROR_JOINTS[j] and
sensor slot i the reading of MIRROR_SENSORS[i]. A rotation R becomes P R P (a proper rotation again),
positions and accelerations p become P p. For a left/right-symmetric skeleton the FK of the mirrored
pose is exactly the mirrored FK, so synthesising IMUs and mirroring commute.

Speed changes (and frame-rate conversion) resample with slerp on every joint's local rotation and
linear interpolation of the translation; accelerations must then be re-synthesised from the clip.
"""

from __future__ import annotations

import dataclasses
from typing import TypeVar

import numpy as np

from prosip.rotations import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix, rot_x, rot_y, slerp
from prosip.skeleton import JOINT_NAMES, MIRROR_JOINTS, MIRROR_REFLECTION, MIRROR_SENSORS
from prosip.types import ImuSequence, MotionClip

T = TypeVar("T", MotionClip, ImuSequence)
MIRROR_SUFFIX = "~mirror"
_P = MIRROR_REFLECTION


def mirror_rotations(rot: np.ndarray, swap: tuple[int, ...]) -> np.ndarray:
    """Rotations (N, K, 3, 3) of K joints or sensor slots -> their mirror image, slot k taking slot swap[k]."""
    return _P @ np.asarray(rot)[:, list(swap)] @ _P


def mirror_readings(ori: np.ndarray, acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Six sensors' orientations (N, 6, 3, 3) and accelerations (N, 6, 3) -> those of the mirrored body."""
    return mirror_rotations(ori, MIRROR_SENSORS), np.asarray(acc)[:, list(MIRROR_SENSORS)] @ _P


def _mirror_name(name: str) -> str:
    return name[: -len(MIRROR_SUFFIX)] if name.endswith(MIRROR_SUFFIX) else name + MIRROR_SUFFIX


def mirror(item: T) -> T:
    """The left/right mirror image of a MotionClip or ImuSequence (applying it twice is the identity)."""
    if not isinstance(item, (MotionClip, ImuSequence)):
        raise TypeError(f"mirror() takes a MotionClip or ImuSequence, not {type(item).__name__}")
    meta = dict(item.meta)
    meta["mirrored"] = not meta.get("mirrored", False)
    trans = np.asarray(item.trans) @ _P
    if isinstance(item, MotionClip):
        return dataclasses.replace(item, name=_mirror_name(item.name), meta=meta, trans=trans,
                                   local_rot=mirror_rotations(item.local_rot, MIRROR_JOINTS))
    ori, acc = mirror_readings(item.ori, item.acc)
    return dataclasses.replace(item, name=_mirror_name(item.name), meta=meta, trans=trans,
                               pose=mirror_rotations(item.pose, MIRROR_JOINTS), ori=ori, acc=acc)


def resample_frames(clip: MotionClip, positions: np.ndarray, fps: float) -> MotionClip:
    """The clip sampled at fractional frame `positions` (slerp / linear), labelled with frame rate `fps`."""
    n = len(clip)
    pos = np.clip(np.asarray(positions, dtype=np.float64), 0.0, n - 1)
    lo = np.floor(pos).astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    frac = pos - lo
    local = np.asarray(clip.local_rot, dtype=np.float64)
    trans = np.asarray(clip.trans, dtype=np.float64)
    if np.all(frac == 0.0):
        new_rot, new_trans = local[lo], trans[lo]
    else:
        q = matrix_to_quat(local)
        new_rot = quat_to_matrix(slerp(q[lo], q[hi], np.broadcast_to(frac[:, None], (len(pos), q.shape[1]))))
        new_trans = trans[lo] + frac[:, None] * (trans[hi] - trans[lo])
    return dataclasses.replace(clip, local_rot=new_rot, trans=new_trans, fps=float(fps), meta=dict(clip.meta))


def resample(clip: MotionClip, fps: float) -> MotionClip:
    """Convert a clip to frame rate `fps` (integer ratios such as 120 -> 60 pick frames exactly)."""
    if clip.fps <= 0 or fps <= 0:
        raise ValueError(f"frame rates must be positive (clip {clip.fps}, target {fps})")
    if np.isclose(clip.fps, fps):
        return dataclasses.replace(clip, fps=float(fps), meta=dict(clip.meta))
    step = clip.fps / fps
    count = int(np.floor((len(clip) - 1) / step + 1e-9)) + 1
    positions = np.arange(count) * step
    if np.isclose(step, round(step)):
        positions = np.arange(count) * int(round(step))
    return resample_frames(clip, positions, fps)


def change_speed(clip: MotionClip, factor: float) -> MotionClip:
    """Play the motion `factor` times faster (> 1 shorter, < 1 longer) at the same frame rate."""
    if not factor > 0:
        raise ValueError(f"speed factor must be positive, got {factor}")
    count = int(np.floor((len(clip) - 1) / factor + 1e-9)) + 1
    out = resample_frames(clip, np.arange(count) * factor, clip.fps)
    out.meta["speed"] = float(clip.meta.get("speed", 1.0)) * float(factor)
    return out


def _yaw_only(rot: np.ndarray) -> np.ndarray:
    """The heading part of a root rotation: the yaw about +y that turns +z where R turns it."""
    forward = np.asarray(rot) @ np.array([0.0, 0.0, 1.0])
    angle = np.arctan2(forward[0], forward[2])
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def _blend(a_rot: np.ndarray, b_rot: np.ndarray, a_trans: np.ndarray, b_trans: np.ndarray,
           frames: int) -> tuple[np.ndarray, np.ndarray]:
    """`frames` poses easing from pose a to pose b (smoothstep slerp), both ends excluded."""
    t = np.arange(1, frames + 1) / (frames + 1)
    w = t * t * (3.0 - 2.0 * t)
    qa, qb = matrix_to_quat(a_rot), matrix_to_quat(b_rot)
    q = slerp(np.broadcast_to(qa, (frames, *qa.shape)), np.broadcast_to(qb, (frames, *qb.shape)),
              np.broadcast_to(w[:, None], (frames, qa.shape[0])))
    return quat_to_matrix(q), a_trans + w[:, None] * (b_trans - a_trans)


def tpose_height() -> float:
    """Pelvis height of the built-in body standing in the T-pose (feet on the floor at y = 0)."""
    from prosip.motion.builtin_offsets import REST_OFFSETS
    from prosip.skeleton import PARENTS

    pos = np.zeros((len(PARENTS), 3))
    for j in range(1, len(PARENTS)):
        pos[j] = pos[PARENTS[j]] + REST_OFFSETS[j]
    return float(-pos[:, 1].min())


#: The rest stance a user drops into after the calibration T-pose: both arms lowered from the T-pose
#: by a common angle (plus a little per arm), swung slightly forward, elbows a little bent, legs straight.
STANCE_ARMS_DOWN_DEG = (10.0, 88.0)
STANCE_ARM_SPREAD_DEG = 8.0
STANCE_SWING_DEG = (0.0, 15.0)
STANCE_ELBOW_DEG = (0.0, 20.0)


def rest_stance(rng: np.random.Generator) -> np.ndarray:
    """Local rotations (24, 3, 3) of a random standing stance with the arms somewhere between T and down.

    Still poses other than the T-pose are where the model has least to go on: the upper arm carries no
    sensor, so a forearm pointing down-and-out is an A-pose only if the network has seen one held
    (docs/RESULTS.md, "v4"). Axes are those of the frame M (+x body-left, +y up, +z forward);
    the right arm is the mirror image of the left.
    """
    local = np.broadcast_to(np.eye(3), (len(JOINT_NAMES), 3, 3)).copy()
    common = rng.uniform(*STANCE_ARMS_DOWN_DEG)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        down = np.radians(np.clip(common + rng.uniform(-1, 1) * STANCE_ARM_SPREAD_DEG, 0.0, 90.0))
        swing = np.radians(rng.uniform(*STANCE_SWING_DEG))
        elbow = np.radians(rng.uniform(*STANCE_ELBOW_DEG))
        # lower the arm about the forward axis, then swing it forward about the vertical
        local[JOINT_NAMES.index(f"{side}_shoulder")] = (axis_angle_to_matrix(np.array([0.0, -sign * swing, 0.0]))
                                                        @ axis_angle_to_matrix(np.array([0.0, 0.0, -sign * down])))
        local[JOINT_NAMES.index(f"{side}_elbow")] = axis_angle_to_matrix(np.array([0.0, -sign * elbow, 0.0]))
    return local


def with_still_segments(clip: MotionClip, rng: np.random.Generator) -> MotionClip:
    """The clip as a user would record it: a still calibration T-pose, the arms lowered into a held rest
    stance, easing into the motion, and one pause mid-clip where a pose of the clip is held.

    Still poses are where an IMU says least (no acceleration, only orientations), and the first pose a
    user sees is the calibration T-pose: without such segments the network never sees either
    (docs/RESULTS.md, "Still poses"). The T-pose keeps the clip's initial heading and position; it is
    held 1-2.5 s, eases over 0.3-0.8 s into a `rest_stance` held 1-2 s, which eases into the first frame
    over 0.3-0.8 s; the pause holds a random frame 0.5-2 s.
    """
    fps = clip.fps
    local = np.asarray(clip.local_rot, dtype=np.float64)
    trans = np.asarray(clip.trans, dtype=np.float64)
    tpose = np.broadcast_to(np.eye(3), local.shape[1:]).copy()
    tpose[0] = _yaw_only(local[0, 0])
    stance = rest_stance(rng)
    stance[0] = tpose[0]
    t_trans = np.array([trans[0, 0], tpose_height(), trans[0, 2]])
    hold = int(rng.uniform(1.0, 2.5) * fps)
    to_stance = int(rng.uniform(0.3, 0.8) * fps)
    stance_hold = int(rng.uniform(1.0, 2.0) * fps)
    ease = int(rng.uniform(0.3, 0.8) * fps)
    to_stance_rot, to_stance_trans = _blend(tpose, stance, t_trans, t_trans, to_stance)
    ease_rot, ease_trans = _blend(stance, local[0], t_trans, trans[0], ease)
    pause_at = int(rng.integers(0, len(clip)))
    pause = int(rng.uniform(0.5, 2.0) * fps)
    rot = np.concatenate([np.broadcast_to(tpose, (hold, *tpose.shape)), to_stance_rot,
                          np.broadcast_to(stance, (stance_hold, *tpose.shape)), ease_rot, local[: pause_at + 1],
                          np.broadcast_to(local[pause_at], (pause, *tpose.shape)), local[pause_at + 1:]])
    pos = np.concatenate([np.broadcast_to(t_trans, (hold + to_stance + stance_hold, 3)), ease_trans,
                          trans[: pause_at + 1], np.broadcast_to(trans[pause_at], (pause, 3)), trans[pause_at + 1:]])
    lead = hold + to_stance + stance_hold + ease
    meta = dict(clip.meta, still_segments={"tpose_frames": hold, "stance_at": hold + to_stance,
                                           "stance_frames": stance_hold, "lead_in_frames": lead,
                                           "pause_at": lead + pause_at, "pause_frames": pause})
    return dataclasses.replace(clip, name=f"{clip.name}+still", local_rot=rot, trans=pos, meta=meta)


#: Largest offset (degrees, as a share of `with_pose_offsets`' `degrees`) per joint: the legs and arms,
#: whose unsensored bones (thighs, upper arms) a network must infer from the sensored ones, most; the spine
#: and neck a little. The knees bend only about their hinge (x), within their range; the elbows and the
#: rest stay as recorded.
POSE_OFFSET_SHARES: dict[str, float] = {
    "left_hip": 1.0, "right_hip": 1.0, "left_shoulder": 1.0, "right_shoulder": 1.0,
    "spine1": 0.3, "spine2": 0.3, "spine3": 0.3, "neck": 0.3, "left_collar": 0.3, "right_collar": 0.3,
}
KNEE_BEND_SHARE = 0.7
KNEE_RANGE_RAD = (0.0, np.radians(150.0))
POSE_OFFSET_KEY_SECONDS = (0.7, 2.0)


def _smooth_keys(rng: np.random.Generator, frames: int, fps: float, size: int) -> np.ndarray:
    """(frames, size) values easing (smoothstep) between uniform [-1, 1] keys 0.7-2 s apart."""
    times = [0]
    while times[-1] < frames - 1:
        times.append(times[-1] + max(1, int(rng.uniform(*POSE_OFFSET_KEY_SECONDS) * fps)))
    keys = rng.uniform(-1.0, 1.0, size=(len(times), size))
    frame = np.arange(frames)
    seg = np.clip(np.searchsorted(times, frame, side="right") - 1, 0, len(times) - 2)
    u = (frame - np.asarray(times)[seg]) / np.diff(times)[seg]
    w = (u * u * (3.0 - 2.0 * u))[:, None]
    return keys[seg] * (1.0 - w) + keys[seg + 1] * w


def with_pose_offsets(clip: MotionClip, rng: np.random.Generator, degrees: float = 30.0) -> MotionClip:
    """The clip with slowly changing random offsets on the hips, shoulders, spine and knees: poses no
    dataset holds (a leg raised higher, an arm further out), whose synthetic IMUs follow from them.

    The unsensored thighs and upper arms are what a network guesses from the motion it has seen; with
    offsets it must read them more from the sensored shins and forearms (docs/RESULTS.md, "Pose offsets").
    Each offset is a rotation in the joint's own frame, its axis-angle vector easing between random keys
    0.7-2 s apart, at most `degrees` × the joint's share (POSE_OFFSET_SHARES) per axis; each knee's bend
    changes by up to 0.7 × `degrees` about x and stays within 0-150°. Root, translation and timing stay.
    """
    local = np.array(clip.local_rot, dtype=np.float64, copy=True)
    frames = len(clip)
    names = list(POSE_OFFSET_SHARES)
    shares = np.array([POSE_OFFSET_SHARES[n] for n in names])
    offsets = _smooth_keys(rng, frames, clip.fps, 3 * len(names)).reshape(frames, len(names), 3)
    offsets *= np.radians(degrees) * shares[None, :, None]
    joints = [JOINT_NAMES.index(n) for n in names]
    local[:, joints] = local[:, joints] @ axis_angle_to_matrix(offsets)
    bends = _smooth_keys(rng, frames, clip.fps, 2) * np.radians(degrees) * KNEE_BEND_SHARE
    for side, knee in enumerate((JOINT_NAMES.index("left_knee"), JOINT_NAMES.index("right_knee"))):
        rot = local[:, knee]
        bend = np.arctan2(rot[:, 2, 1] - rot[:, 1, 2], rot[:, 1, 1] + rot[:, 2, 2])
        target = np.clip(bend + bends[:, side], *KNEE_RANGE_RAD)
        local[:, knee] = rot @ axis_angle_to_matrix(np.multiply.outer(target - bend, [1.0, 0.0, 0.0]))
    return dataclasses.replace(clip, name=f"{clip.name}+offsets", local_rot=local,
                               meta=dict(clip.meta, pose_offsets_deg=float(degrees)))


#: The crouch a `with_crouch_hold` copy holds, by depth d in [0, 1] (degrees about the body's x axis: a
#: positive angle tilts the pelvis forward or bends a knee, a negative one flexes a hip): knee bend
#: 35 + 105 d, shin 8 + 27 d forward of the vertical, pelvis 5 + 30 d forward, the feet flat.
CROUCH_DEPTH = (0.2, 1.0)
CROUCH_HOLD_SECONDS = (1.0, 3.0)
CROUCH_EASE_SECONDS = (0.4, 1.2)
CROUCH_AFTER_SECONDS = 3.0  # of the clip itself after the crouch, so that it also eases out into motion
_FOOT_JOINTS = [JOINT_NAMES.index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot")]


def crouch_pose(first: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Local rotations (24, 3, 3) of a random crouch, with the heading of `first` (a clip's first frame).

    The arms keep `first`'s pose or reach forward for balance; the knees may turn out a little."""
    depth = rng.uniform(*CROUCH_DEPTH)
    local = np.array(first, dtype=np.float64, copy=True)
    pelvis = 5.0 + 30.0 * depth + rng.uniform(-8.0, 8.0)
    local[0] = _yaw_only(first[0]) @ rot_x(np.radians(pelvis))
    lean = 0.0
    for name in ("spine1", "spine2", "spine3"):
        bend = rng.uniform(0.0, 15.0 * depth)
        local[JOINT_NAMES.index(name)] = rot_x(np.radians(bend))
        lean += bend
    local[JOINT_NAMES.index("neck")] = rot_x(np.radians(-rng.uniform(0.3, 0.8) * (pelvis + lean)))
    knee_common, shin_common = 35.0 + 105.0 * depth, 8.0 + 27.0 * depth + rng.uniform(-5.0, 5.0)
    turn_out = rng.uniform(0.0, 20.0)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        knee = float(np.clip(knee_common + rng.uniform(-6.0, 6.0), 0.0, 150.0))
        shin = shin_common + rng.uniform(-3.0, 3.0)
        hip = rot_y(np.radians(sign * turn_out)) @ rot_x(np.radians(shin - knee - pelvis))
        local[JOINT_NAMES.index(f"{side}_hip")] = hip
        local[JOINT_NAMES.index(f"{side}_knee")] = rot_x(np.radians(knee))
        local[JOINT_NAMES.index(f"{side}_ankle")] = rot_x(np.radians(-shin + rng.uniform(-5.0, 5.0)))
        local[JOINT_NAMES.index(f"{side}_foot")] = np.eye(3)
        if rng.random() < 0.5:  # reach forward, as the static-pose check's squat does
            local[JOINT_NAMES.index(f"{side}_shoulder")] = rot_y(np.radians(-sign * rng.uniform(60.0, 95.0)))
            local[JOINT_NAMES.index(f"{side}_elbow")] = rot_y(np.radians(-sign * rng.uniform(0.0, 30.0)))
    return local


def with_crouch_hold(clip: MotionClip, rng: np.random.Generator) -> MotionClip:
    """The clip's first frame held, easing down into a random crouch held 1-3 s and back up, then the
    clip's first 3 s: a crouch or squat held still, which no dataset here holds.

    Six IMUs can see a squat at rest (the pelvis and shins tilt, the trunk leans), but the network had only
    seen squats in motion and drew a held one standing (docs/RESULTS.md, "Still poses"). The feet stay
    planted: the root moves so that the feet's midpoint and the lower foot's height stay where they were.
    """
    from prosip.motion.body import builtin_body

    fps = clip.fps
    local = np.asarray(clip.local_rot, dtype=np.float64)
    trans = np.asarray(clip.trans, dtype=np.float64)
    crouch = crouch_pose(local[0], rng)
    lead = int(rng.uniform(0.3, 1.0) * fps)
    down, up = (int(rng.uniform(*CROUCH_EASE_SECONDS) * fps) for _ in range(2))
    hold = int(rng.uniform(*CROUCH_HOLD_SECONDS) * fps)
    down_rot, _ = _blend(local[0], crouch, trans[0], trans[0], down)
    up_rot, _ = _blend(crouch, local[0], trans[0], trans[0], up)
    still = np.concatenate([np.broadcast_to(local[0], (lead + 1, *crouch.shape)), down_rot,
                            np.broadcast_to(crouch, (hold, *crouch.shape)), up_rot])
    _, joints = builtin_body().forward(still)
    feet = joints[:, _FOOT_JOINTS]
    anchor = np.concatenate([feet[..., [0, 2]].mean(axis=1), feet[..., 1].min(axis=1, keepdims=True)], axis=1)
    anchor = anchor[:, [0, 2, 1]]  # x, y, z
    still_trans = trans[0] + anchor[0] - anchor
    after = min(len(clip), int(CROUCH_AFTER_SECONDS * fps) + 1)
    rot = np.concatenate([still, local[1:after]])
    pos = np.concatenate([still_trans, trans[1:after]])
    meta = dict(clip.meta, crouch={"hold_at": lead + 1 + down, "hold_frames": hold})
    return dataclasses.replace(clip, name=f"{clip.name}+crouch", local_rot=rot, trans=pos, meta=meta)
