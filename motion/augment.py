"""Augmentations for small motion datasets: left/right mirroring and playback-speed changes.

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

from prosip.rotations import matrix_to_quat, quat_to_matrix, slerp
from prosip.skeleton import MIRROR_JOINTS, MIRROR_REFLECTION, MIRROR_SENSORS
from prosip.types import ImuSequence, MotionClip

T = TypeVar("T", MotionClip, ImuSequence)
MIRROR_SUFFIX = "~mirror"
_P = MIRROR_REFLECTION


def _mirror_rotations(rot: np.ndarray, swap: tuple[int, ...]) -> np.ndarray:
    return _P @ np.asarray(rot)[:, list(swap)] @ _P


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
                                   local_rot=_mirror_rotations(item.local_rot, MIRROR_JOINTS))
    return dataclasses.replace(
        item, name=_mirror_name(item.name), meta=meta, trans=trans,
        pose=_mirror_rotations(item.pose, MIRROR_JOINTS),
        ori=_mirror_rotations(item.ori, MIRROR_SENSORS),
        acc=np.asarray(item.acc)[:, list(MIRROR_SENSORS)] @ _P,
    )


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
