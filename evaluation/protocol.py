"""The online (20 past / 1 current / 5 future) and offline evaluation protocols (conventions §8.3).

Online, as TransPose's `forward_online` + `evaluate_pose`: the window starts as 26 copies of the
first frame, every call drops the oldest frame and appends the next, the pose is read at window
index 20, and the sequence is padded with 5 copies of its last frame with the first 5 outputs
discarded. The result is the same as running, for every frame k, the window of frames
k−20 … k+5 clamped to the sequence — N outputs for N frames, output k the estimate of frame k.
Offline: the whole sequence through the bidirectional networks at once.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np

from prosip.contract import ModelContract
from prosip.evaluation.references import SENSORED_OUTPUTS, sensor_copy
from prosip.features import reduced_to_full_local
from prosip.motion.augment import mirror_readings, mirror_rotations
from prosip.rotations import axis_angle_to_matrix, matrix_to_axis_angle, matrix_to_sixd, rot_x, sixd_to_matrix
from prosip.skeleton import MIRROR_JOINTS, REDUCED_JOINTS, ROOT_SENSOR
from prosip.types import ImuSequence

PROTOCOLS = ("online", "offline")


class WindowModel(Protocol):
    """A model the protocols can drive (prosip.poser.OnnxPoser is one; checkpoints are adapted to it)."""

    contract: ModelContract

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        """Whole sequence (N, 6, 3, 3), (N, 6, 3) -> reduced rotations (N, 15, 3, 3), one per input frame."""
        ...


#: Output slot of each reduced joint's left/right counterpart.
MIRROR_REDUCED: tuple[int, ...] = tuple(REDUCED_JOINTS.index(MIRROR_JOINTS[j]) for j in REDUCED_JOINTS)


class WrappedModel:
    """A WindowModel that changes another's estimate; everything else (full_sequence, path, ...) is the
    wrapped model's."""

    def __init__(self, model: WindowModel) -> None:
        self.model = model
        self.contract = model.contract

    def __getattr__(self, name: str):
        return getattr(self.model, name)


class MirrorAveraged(WrappedModel):
    """Left/right test-time augmentation of a WindowModel (`prosip-eval --mirror-average`).

    The model runs on the readings and on their mirror image (`prosip.motion.augment.mirror_readings`: sensor
    slots swapped, R -> P R P, a -> P a), the second result is mirrored back and the two are averaged
    (their mean matrix, back onto SO(3) by Gram-Schmidt). Twice the inference; the daemon does not run it.
    """

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        direct = np.asarray(self.model.predict_reduced(ori, acc, online=online), dtype=np.float64)
        mirrored_ori, mirrored_acc = mirror_readings(np.asarray(ori, np.float64), np.asarray(acc, np.float64))
        mirrored = np.asarray(self.model.predict_reduced(mirrored_ori, mirrored_acc, online=online), dtype=np.float64)
        back = mirror_rotations(mirrored, MIRROR_REDUCED)
        return sixd_to_matrix(matrix_to_sixd((direct + back) / 2)).astype(np.float32)


#: (thigh, shin) output slots of the two knees (SMPL joints 1/4 and 2/5).
KNEE_PAIRS: tuple[tuple[int, int], ...] = tuple((REDUCED_JOINTS.index(hip), REDUCED_JOINTS.index(knee))
                                                for hip, knee in ((1, 4), (2, 5)))
KNEE_HINGE_KEEPS = ("shin", "thigh")


class KneeHinged(WrappedModel):
    """Each predicted knee made a pure hinge about the knee's x axis (`prosip-eval --knee-hinge KEEP`).

    Every dataset's true knees are such hinges (docs/RESULTS.md, "After v7"). The knee's local rotation
    Gₜᵀ Gₛ is replaced by the nearest rotation about x (largest trace), and the bone named by `keep` stays
    as predicted while the other follows: "shin" keeps the sensor-anchored lower leg and moves the thigh
    onto it, "thigh" the reverse. An experiment, measured and not kept; the daemon does not run it.
    """

    def __init__(self, model: WindowModel, keep: str = "shin") -> None:
        if keep not in KNEE_HINGE_KEEPS:
            raise ValueError(f"keep must be one of {', '.join(KNEE_HINGE_KEEPS)}, got {keep!r}")
        super().__init__(model)
        self.keep = keep

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        reduced = np.array(self.model.predict_reduced(ori, acc, online=online), dtype=np.float64)
        for thigh, shin in KNEE_PAIRS:
            upper, lower = reduced[:, thigh].copy(), reduced[:, shin].copy()
            local = np.swapaxes(upper, -1, -2) @ lower
            hinge = rot_x(np.arctan2(local[:, 2, 1] - local[:, 1, 2], local[:, 1, 1] + local[:, 2, 2]))
            if self.keep == "shin":
                reduced[:, thigh] = lower @ np.swapaxes(hinge, -1, -2)
            else:
                reduced[:, shin] = upper @ hinge
        return reduced.astype(np.float32)


def cap_sensored_bones(reduced: np.ndarray, ori: np.ndarray, degrees: float) -> np.ndarray:
    """`reduced` (N, 15, 3, 3) with each sensored bone turned back to at most `degrees` from its sensor copy,
    about the same axis (float64)."""
    if not degrees > 0:
        raise ValueError(f"the cap must be positive degrees, got {degrees!r}")
    reduced = np.array(reduced, dtype=np.float64)
    copy, slots = sensor_copy(ori), list(SENSORED_OUTPUTS)
    offset = matrix_to_axis_angle(np.swapaxes(copy, -1, -2) @ reduced[:, slots])
    angle = np.linalg.norm(offset, axis=-1, keepdims=True)
    scale = np.minimum(1.0, np.radians(float(degrees)) / np.maximum(angle, 1e-12))
    reduced[:, slots] = copy @ axis_angle_to_matrix(offset * scale)
    return reduced


class SensorCapped(WrappedModel):
    """Each sensored bone kept within `degrees` of its calibrated sensor (`prosip-eval --sensor-cap DEG`).

    The network corrects each sensored bone's measured orientation (the mounting error, the filter's lag);
    on motion unlike its training data it may correct a bone away from its sensor. An experiment, measured
    and not kept (docs/RESULTS.md, "After v7"; `python -m prosip.tools.sensor_caps` sweeps the cap); the
    daemon does not run it.
    """

    def __init__(self, model: WindowModel, degrees: float) -> None:
        if not degrees > 0:
            raise ValueError(f"the cap must be positive degrees, got {degrees!r}")
        super().__init__(model)
        self.degrees = float(degrees)

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        reduced = self.model.predict_reduced(ori, acc, online=online)
        return cap_sensored_bones(reduced, ori, self.degrees).astype(np.float32)


def upright_turns(pelvis: np.ndarray) -> np.ndarray:
    """(N, 3, 3) world rotations T that stand each pelvis orientation R_5 (N, 3, 3) upright, (T R_5)ᵀ ŷ = ŷ: the
    smallest turn taking R_5 ŷ onto ŷ, about the horizontal axis R_5 ŷ × ŷ (identity where it is upright, half a
    turn about x where it is upside down)."""
    up = np.asarray(pelvis, np.float64)[:, :, 1]  # R_5 ŷ: the pelvis sensor's y axis in the world
    axis = np.cross(up, [0.0, 1.0, 0.0])
    sin = np.linalg.norm(axis, axis=-1, keepdims=True)
    angle = np.arctan2(sin, up[:, 1:2])
    flip = np.where(up[:, 1:2] < 0, [np.pi, 0.0, 0.0], 0.0)  # upside down: half a turn about x
    return axis_angle_to_matrix(np.where(sin > 1e-12, axis / np.maximum(sin, 1e-12) * angle, flip))


class TiltUpright(WrappedModel):
    """The model given readings whose pelvis tilt reads upright (`prosip-eval --tilt-upright`): an ablation of
    the prosip63 input. Each frame's readings are turned as a whole by `upright_turns` of its pelvis sensor, so
    every root-relative value (prosip60's) stays as it is and R_5ᵀ ŷ becomes ŷ; what a prosip63 model loses
    here is what its tilt input brings. A prosip60 model's estimate does not change.
    """

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        ori, acc = np.asarray(ori, np.float64), np.asarray(acc, np.float64)
        turn = upright_turns(ori[:, ROOT_SENSOR])
        return self.model.predict_reduced(turn[:, None] @ ori, acc @ np.swapaxes(turn, -1, -2), online=online)


def online_window_indices(num_frames: int, past: int, future: int) -> np.ndarray:
    """(N, past+1+future) frame indices of the window whose index `past` is frame k (clamped)."""
    if num_frames <= 0:
        raise ValueError("a sequence needs at least one frame")
    offsets = np.arange(-past, future + 1)
    return np.clip(np.arange(num_frames)[:, None] + offsets[None, :], 0, num_frames - 1)


def predict_pose(model: WindowModel, seq: ImuSequence, protocol: str = "online") -> np.ndarray:
    """Full SMPL local pose (N, 24, 3, 3) for a sequence, root from the pelvis sensor (conventions §5)."""
    if protocol not in PROTOCOLS:
        raise ValueError(f"unknown protocol {protocol!r} (expected one of {', '.join(PROTOCOLS)})")
    reduced = np.asarray(model.predict_reduced(seq.ori, seq.acc, online=protocol == "online"))
    if reduced.shape != (len(seq), 15, 3, 3):
        raise ValueError(f"model returned {reduced.shape} for {len(seq)} frames of {seq.name!r}")
    return reduced_to_full_local(reduced, seq.ori[:, ROOT_SENSOR])
