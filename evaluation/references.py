"""Reference rows every evaluation carries: what the input already says, with no learning at all.

* **sensor copy**: the five sensored bones (forearms, lower legs, head) take their calibrated,
  root-relative sensor orientation R_5ᵀR_i, every other reduced joint the training set's mean pose.
  A model that does worse than this on the sensored bones has not learned what its input says.
* **mean pose**: the training set's mean pose everywhere (only the root follows the pelvis sensor).

Both are WindowModels (prosip.evaluation.protocol), so they go through the same protocol, metrics
and tables as a real model. The mean pose is the chordal mean of each reduced joint's root-relative
global rotation over the training frames, projected back onto SO(3).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from prosip.contract import ModelContract
from prosip.features import pose_targets
from prosip.rotations import project_to_so3
from prosip.skeleton import REDUCED_JOINTS, ROOT_SENSOR, SENSOR_JOINTS
from prosip.types import ImuSequence

#: Output slots (of the 15 reduced joints) of the sensored bones, in sensor-slot order 0..4.
SENSORED_OUTPUTS: tuple[int, ...] = tuple(REDUCED_JOINTS.index(SENSOR_JOINTS[i]) for i in range(ROOT_SENSOR))


def sensor_copy(ori: np.ndarray) -> np.ndarray:
    """(N, 5, 3, 3) the five sensored bones as their calibrated sensors say: R_5ᵀR_i (root-relative)."""
    ori = np.asarray(ori, dtype=np.float64)
    return np.swapaxes(ori[:, ROOT_SENSOR], -1, -2)[:, None] @ ori[:, :ROOT_SENSOR]


def mean_pose(sequences: Sequence[ImuSequence], max_frames: int = 200_000) -> np.ndarray:
    """(15, 3, 3) chordal mean of the reduced joints' root-relative rotations over (a stride of) the frames."""
    total = sum(len(s) for s in sequences)
    if total == 0:
        raise ValueError("no frames to average")
    stride = max(1, total // max_frames)
    acc = np.zeros((len(REDUCED_JOINTS), 3, 3))
    for seq in sequences:
        acc += pose_targets(np.asarray(seq.pose)[::stride]).astype(np.float64).sum(axis=0)
    return project_to_so3(acc)


class MeanPoseModel:
    """The training set's mean pose for every frame."""

    def __init__(self, pose: np.ndarray) -> None:
        self.pose = np.asarray(pose, dtype=np.float64)
        self.contract = ModelContract(graph="reference:mean_pose")

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        return np.broadcast_to(self.pose, (len(ori), *self.pose.shape)).copy()


class SensorCopyModel(MeanPoseModel):
    """The sensored bones from their sensors, the mean pose elsewhere."""

    def __init__(self, pose: np.ndarray) -> None:
        super().__init__(pose)
        self.contract = ModelContract(graph="reference:sensor_copy")

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        out = super().predict_reduced(ori, acc, online)
        out[:, list(SENSORED_OUTPUTS)] = sensor_copy(ori)
        return out
