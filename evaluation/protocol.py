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
from prosip.features import normalize_imu, reduced_to_full_local
from prosip.skeleton import ROOT_SENSOR
from prosip.types import ImuSequence

PROTOCOLS = ("online", "offline")


class WindowModel(Protocol):
    """A model the protocols can drive: its contract plus batched window and whole-sequence calls."""

    contract: ModelContract

    def predict_windows(self, windows: np.ndarray) -> np.ndarray:
        """(B, window_length, F) float32 -> (B, 15, 3, 3): the pose at window index `window_past`."""
        ...

    def predict_sequence(self, features: np.ndarray) -> np.ndarray:
        """(N, F) float32 -> (N, 15, 3, 3): one pose per input frame (offline protocol)."""
        ...


def online_window_indices(num_frames: int, past: int, future: int) -> np.ndarray:
    """(N, past+1+future) frame indices of the window whose index `past` is frame k (clamped)."""
    if num_frames <= 0:
        raise ValueError("a sequence needs at least one frame")
    offsets = np.arange(-past, future + 1)
    return np.clip(np.arange(num_frames)[:, None] + offsets[None, :], 0, num_frames - 1)


def sequence_features(seq: ImuSequence, contract: ModelContract) -> np.ndarray:
    """The network input (N, F) for a sequence, in the model's own layout and acceleration scale."""
    return normalize_imu(seq.ori, seq.acc, contract.input_layout, contract.acc_scale)


def predict_reduced(model: WindowModel, seq: ImuSequence, protocol: str = "online",
                    batch_windows: int = 256) -> np.ndarray:
    """Reduced-joint rotations (N, 15, 3, 3) for a sequence under the given protocol."""
    features = sequence_features(seq, model.contract)
    if protocol == "offline":
        return np.asarray(model.predict_sequence(features))
    if protocol != "online":
        raise ValueError(f"unknown protocol {protocol!r} (expected one of {', '.join(PROTOCOLS)})")
    index = online_window_indices(len(features), model.contract.window_past, model.contract.window_future)
    chunks = [model.predict_windows(features[index[i : i + batch_windows]])
              for i in range(0, len(index), batch_windows)]
    return np.concatenate(chunks, axis=0)


def predict_pose(model: WindowModel, seq: ImuSequence, protocol: str = "online") -> np.ndarray:
    """Full SMPL local pose (N, 24, 3, 3) for a sequence, root from the pelvis sensor (conventions §5)."""
    reduced = predict_reduced(model, seq, protocol)
    return reduced_to_full_local(reduced, seq.ori[:, ROOT_SENSOR])
