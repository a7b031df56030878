"""Retarget a rig-neutral SourceMotion onto SMPL-24 (frame M, metres) and resample to 60 Hz.

How (details and the reasoning in docs/MOTION_IMPORT.md):

1. Rest pose. With every rotation at zero a BVH/ASF rig stands in its own zero pose: all joint
   frames equal the file's world frame, bones point wherever the OFFSETs say (a T-pose for Daz,
   legs 20° apart for CMU, every bone pointing up for iClone's CC rig). A rig whose zero pose is no
   human pose at all (bandai: every bone along X) names a reference T-pose (RigMap.reference_pose)
   and the motion is first rebased onto it (rebase), which makes that pose its zero pose.
2. Facing. The yaw F that puts the rig's left hip on +x (y stays up) turns the file's world into M,
   so the rig faces +z in its zero pose.
3. Rest alignment. For each SMPL joint j with child c, the source bone direction d_s (between the
   rig joints that sit at j and c, zero pose, in M) is matched to the SMPL T-pose direction d_ref of
   the built-in skeleton (REST_OFFSETS) by a rotation S_j with S_j·d_ref = d_s, built down the
   chain: S_j = A_j·S_parent, A_j the minimal rotation taking S_parent·d_ref onto d_s (so a bone
   keeps its parent's roll, as rigs build their chains), and for near-opposite directions (CC's
   legs point up at zero) the 180° turn that keeps a body axis perpendicular to both in place
   (forward z, else left x, else up y). Joints without a child direction inherit their parent's S.
   Rigs whose zero pose is a T-pose by construction (RigMap.zero_pose_is_tpose: Daz) take S_j = I.
4. Motion. The SMPL joint's global rotation is R_j = F·G_s·Fᵀ·S_j with G_s the driving source
   joint's global rotation (forward kinematics of the file). So the SMPL zero pose is the rig's
   T-pose, and every SMPL bone points exactly where the rig's bone points. Where one SMPL bone
   spans two rotating rig bones (CMU's lowerneck + upperneck, CC's two neck-twist bones) R_j is
   turned by the minimal rotation that makes it point at the rig's next joint again. Locals
   follow with prosip.features.global_to_local.
5. Translation: the pelvis position (the rig joint at the SMPL pelvis) × metres per unit, rotated by
   F; for motion already retargeted onto another character (iClone) also × built-in leg length /
   the rig's leg length, so the feet of the built-in body stay on the ground.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from prosip.errors import InputFileError
from prosip.features import global_to_local
from prosip.motion.bvh import SourceMotion, SourceSkeleton
from prosip.motion.rigs import RigMap, normalize_name
from prosip.rotations import euler_to_matrix, matrix_to_quat, quat_normalize, quat_to_matrix, rot_y
from prosip.skeleton import JOINT_NAMES, NUM_JOINTS, PARENTS

#: SMPL child that defines each joint's bone direction (None: no bone of its own to align).
MAIN_CHILD: tuple[int | None, ...] = tuple(
    None if j == 0 else next((c for c in range(NUM_JOINTS) if PARENTS[c] == j), None)
    for j in range(NUM_JOINTS)
)
_AXES = (np.array([0.0, 0.0, 1.0]), np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]))


@dataclass(slots=True)
class RetargetResult:
    local_rot: np.ndarray  # (F, 24, 3, 3)
    trans: np.ndarray  # (F, 3) metres in M
    facing: np.ndarray  # (3, 3) F: file world -> M
    rest_alignment: np.ndarray  # (24, 3, 3) S_j
    translation_scale: float = 1.0  # applied for rigs with translation_to_body


def _basis(direction: np.ndarray, helper: np.ndarray) -> np.ndarray:
    e1 = direction / np.linalg.norm(direction)
    e2 = helper - np.dot(helper, e1) * e1
    e2 /= np.linalg.norm(e2)
    return np.stack([e1, e2, np.cross(e1, e2)], axis=-1)


def minimal_rotation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Smallest rotation taking direction a onto direction b (both non-zero, not opposite)."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    axis = np.cross(a, b)
    s, c = np.linalg.norm(axis), float(np.dot(a, b))
    if s < 1e-12:
        return np.eye(3)
    k = axis / s
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + s * kx + (1.0 - c) * (kx @ kx)


def minimal_rotations(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched smallest rotations (N, 3, 3) taking directions a (N, 3) onto b (N, 3)."""
    a = a / np.linalg.norm(a, axis=-1, keepdims=True)
    b = b / np.linalg.norm(b, axis=-1, keepdims=True)
    v = np.cross(a, b)
    c = np.sum(a * b, axis=-1)
    vx = np.zeros((*v.shape[:-1], 3, 3))
    vx[..., 0, 1], vx[..., 0, 2], vx[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    vx[..., 1, 0], vx[..., 2, 0], vx[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    scale = (1.0 / np.maximum(1.0 + c, 1e-9))[..., None, None]
    return np.eye(3) + vx + vx @ vx * scale


def _segment_bends(motion: SourceMotion, start: int, end: int, drive: int) -> bool:
    """Does a joint from `start` up to (not including) its descendant `end`, other than the drive, rotate?

    Those joints move the segment start -> end; if one besides the drive turns, the drive's frame
    alone does not point the SMPL bone at `end`.
    """
    movers, k = [], int(motion.skeleton.parents[end])
    while k not in (start, -1):
        movers.append(k)
        k = int(motion.skeleton.parents[k])
    if k != start:
        return False  # not a chain (cannot happen with the tables' `at` joints)
    movers.append(start)
    return any(k != drive and not np.allclose(motion.local_rot[:, k], np.eye(3), atol=1e-9) for k in movers)


def align_directions(d_ref: np.ndarray, d_src: np.ndarray) -> np.ndarray:
    """Rotation S with S·d_ref ∥ d_src: the minimal one, or for near-opposite directions (> 150°)
    the one keeping a body axis perpendicular to both in place (forward z, else left x, else up y)."""
    a = d_ref / np.linalg.norm(d_ref)
    b = d_src / np.linalg.norm(d_src)
    if np.dot(a, b) > np.cos(np.radians(150.0)):
        return minimal_rotation(a, b)
    scores = [max(abs(np.dot(axis, a)), abs(np.dot(axis, b))) for axis in _AXES]
    helper = next((axis for axis, s in zip(_AXES, scores, strict=True) if s < 0.7), _AXES[int(np.argmin(scores))])
    return _basis(b, helper) @ _basis(a, helper).T


def facing_rotation(left: np.ndarray) -> np.ndarray:
    """Yaw about +y that turns the rig's left direction onto +x of M."""
    angle = np.arctan2(left[2], left[0])
    if np.hypot(left[0], left[2]) < 1e-9:
        raise ValueError("left hip and right hip are at the same place")
    return rot_y(angle)


def twist_about(local: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """Twist part (F, 3, 3) of local rotations about `axis` (swing-twist decomposition)."""
    axis = axis / np.linalg.norm(axis)
    q = matrix_to_quat(local)
    along = (q[..., 1:] @ axis)[..., None] * axis
    twist = np.concatenate([q[..., :1], along], axis=-1)
    small = np.linalg.norm(twist, axis=-1) < 1e-9
    twist[small] = [1.0, 0.0, 0.0, 0.0]
    return quat_to_matrix(quat_normalize(twist))


def _joint_positions(motion: SourceMotion, glob: np.ndarray, joint: int) -> np.ndarray:
    """World position (F, 3) of one source joint, walking its chain from the root."""
    chain = []
    k = joint
    while k >= 0:
        chain.append(k)
        k = int(motion.skeleton.parents[k])
    pos = motion.root_pos.copy()
    for k in reversed(chain[:-1]):
        pos = pos + glob[:, motion.skeleton.parents[k]] @ motion.skeleton.offsets[k]
    return pos


def rebase(motion: SourceMotion, reference_pose: tuple[tuple[str, str, tuple[float, float, float]], ...]
           ) -> SourceMotion:
    """The same motion re-expressed so that its zero pose is the rig's reference (T-)pose.

    With Q_k the global frame of joint k in the reference pose, the new global frames are G_k·Q_kᵀ
    and each OFFSET turns into its parent's reference frame (Q_parent·o_k): every joint position of
    every frame is unchanged, only what "zero rotation" means moves to the reference pose.
    """
    sk = motion.skeleton
    lookup = {normalize_name(n): i for i, n in enumerate(sk.names)}
    pose = np.broadcast_to(np.eye(3), (len(sk.names), 3, 3)).copy()
    for name, order, degrees in reference_pose:
        k = lookup.get(normalize_name(name))
        if k is None:
            raise InputFileError(motion.path, f"the rig's reference pose names joint {name!r}, not in the file")
        pose[k] = euler_to_matrix(np.radians(np.asarray(degrees, dtype=np.float64)), order)
    ref = np.empty_like(pose)
    for k, p in enumerate(sk.parents):
        ref[k] = pose[k] if p < 0 else ref[p] @ pose[k]
    glob = motion.global_rot() @ np.swapaxes(ref, -1, -2)
    local = np.empty_like(glob)
    offsets = sk.offsets.copy()
    for k, p in enumerate(sk.parents):
        if p < 0:
            local[:, k] = glob[:, k]
        else:
            local[:, k] = np.swapaxes(glob[:, p], -1, -2) @ glob[:, k]
            offsets[k] = ref[p] @ sk.offsets[k]
    skeleton = SourceSkeleton(list(sk.names), sk.parents.copy(), offsets, sk.is_end.copy())
    return SourceMotion(skeleton, local, motion.root_pos.copy(), motion.fps, motion.path, motion.fmt,
                        motion.unit_metres, dict(motion.meta, rebased=True))


def retarget(motion: SourceMotion, rig: RigMap, reference_offsets: np.ndarray, unit_metres: float) -> RetargetResult:
    """SourceMotion -> SMPL-24 local rotations and pelvis translation (metres, M), same frame rate."""
    if rig.reference_pose:
        motion = rebase(motion, rig.reference_pose)
    sk = motion.skeleton
    lookup = {normalize_name(n): i for i, n in enumerate(sk.names)}

    def idx(name: str) -> int:
        try:
            return lookup[normalize_name(name)]
        except KeyError:
            raise InputFileError(motion.path, f"rig {rig.name!r} needs joint {name!r}, not in the file") from None

    drive = [idx(row.drive) for row in rig.joints]
    at = [idx(row.location) for row in rig.joints]
    rest = sk.rest_positions()
    left = rest[at[JOINT_NAMES.index("left_hip")]] - rest[at[JOINT_NAMES.index("right_hip")]]
    try:
        facing = facing_rotation(left)
    except ValueError as exc:
        raise InputFileError(motion.path, f"rig {rig.name!r}: {exc}") from None

    src_dir: list[np.ndarray | None] = []  # zero-pose bone directions in the file's world
    dir_end: list[int | None] = []  # the SMPL joint whose rig joint each direction points at
    for j in range(NUM_JOINTS):
        c, d, end = MAIN_CHILD[j], None, None
        while c is not None:
            v = rest[at[c]] - rest[at[j]]
            if np.linalg.norm(v) > 1e-6 * max(1.0, np.abs(rest).max()):
                d, end = v, c
                break
            c = MAIN_CHILD[c]
        src_dir.append(d)
        dir_end.append(end)
    ref_pos = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        ref_pos[j] = ref_pos[PARENTS[j]] + reference_offsets[j]
    align = np.empty((NUM_JOINTS, 3, 3))
    for j in range(NUM_JOINTS):
        c = MAIN_CHILD[j]
        if rig.zero_pose_is_tpose:
            align[j] = np.eye(3)
        elif j == 0 or c is None or src_dir[j] is None:
            align[j] = np.eye(3) if j == 0 else align[PARENTS[j]]
        else:
            # the parent's alignment first (rigs roll their bones along the chain), then the rest
            parent_align = align[PARENTS[j]]
            ref = parent_align @ (ref_pos[dir_end[j]] - ref_pos[j])
            align[j] = align_directions(ref, facing @ src_dir[j]) @ parent_align

    glob_src = motion.global_rot()
    glob = np.empty((len(motion), NUM_JOINTS, 3, 3))
    src_pos = None
    for j, row in enumerate(rig.joints):
        g = glob_src[:, drive[j]]
        if row.twist is not None and src_dir[j] is not None:
            g = g @ twist_about(motion.local_rot[:, idx(row.twist)], src_dir[j])
        glob[:, j] = facing @ g @ facing.T @ align[j]
        end = dir_end[j]
        if (j > 0 and end is not None and not rig.zero_pose_is_tpose
                and _segment_bends(motion, at[j], at[end], drive[j])):
            # the rig's segment bends at a joint of its own (CMU lowerneck + upperneck = SMPL neck):
            # turn the drive's frame so the SMPL bone still points at the rig's next joint
            if src_pos is None:
                src_pos = motion.global_positions(glob_src) @ facing.T
            target = src_pos[:, at[end]] - src_pos[:, at[j]]
            glob[:, j] = minimal_rotations(glob[:, j] @ (ref_pos[end] - ref_pos[j]), target) @ glob[:, j]
    local = global_to_local(glob)
    trans = (_joint_positions(motion, glob_src, at[0]) * unit_metres) @ facing.T
    scale = 1.0
    if rig.translation_to_body:
        legs = [(JOINT_NAMES.index(f"{s}_hip"), JOINT_NAMES.index(f"{s}_knee"), JOINT_NAMES.index(f"{s}_ankle"))
                for s in ("left", "right")]
        src_leg = np.mean([np.linalg.norm(rest[at[k]] - rest[at[h]]) + np.linalg.norm(rest[at[a]] - rest[at[k]])
                           for h, k, a in legs]) * unit_metres
        ref_leg = np.mean([np.linalg.norm(reference_offsets[k]) + np.linalg.norm(reference_offsets[a])
                           for _, k, a in legs])
        scale = float(ref_leg / src_leg)
        trans = trans * scale
    return RetargetResult(local, trans, facing, align, scale)
