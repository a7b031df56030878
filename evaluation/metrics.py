"""The field's pose-error metrics, computed exactly as the shared evaluator does (conventions §8.1-§8.2).

Per sequence (TransPose `PoseEvaluator` / articulate `FullMotionEvaluator`):
  1. ignored joints, the root included, are set to identity in prediction and truth (root-relative);
  2. forward kinematics of both with the mean-shape body, no translation, no pose blendshapes;
  3. root alignment: the true root position minus the predicted one is added to the prediction;
  4. per frame and joint: SIP error (hips and shoulders), joint angular error (JAE, all 24 joints,
     global rotations), joint position error (JPE, cm), mesh vertex error (VPE, cm, only with a
     mesh body model) and jitter of the prediction (third difference × fps³).
Each metric is a (mean, std) pair per sequence: mean over all frames × joints, std = unbiased per-joint
std over frames averaged over joints. A dataset's figure is the unweighted mean over sequences.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from prosip.rotations import geodesic_angle
from prosip.skeleton import FPS, IGNORED_JOINTS, NUM_JOINTS, SIP_JOINTS

#: Jitter is reported in TransPose's unit: jerk in m/s³ divided by 100 ("10² m/s³").
#: PIP/PNP divide by 1000 (km/s³): their numbers are 10× smaller for the same motion (conventions §11.1).
JITTER_DIVISOR = 100.0
JITTER_UNIT = "10² m/s³"

#: Metric keys, their display names and units, in table order.
METRICS: dict[str, tuple[str, str]] = {
    "sip": ("SIP error", "deg"),
    "jae": ("JAE", "deg"),
    "jpe": ("JPE", "cm"),
    "vpe": ("VPE", "cm"),
    "jitter": ("Jitter", JITTER_UNIT),
}


class BodyLike(Protocol):
    """What the metrics need from a body model (prosip.motion.body.BodyModel satisfies it)."""

    @property
    def has_mesh(self) -> bool: ...

    def forward(self, local_rot: np.ndarray, trans: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(N, 24, 3, 3) local rotations -> (global rotations (N, 24, 3, 3), joints (N, 24, 3) metres)."""
        ...

    def vertices(self, local_rot: np.ndarray, trans: np.ndarray | None = None) -> np.ndarray:
        """(N, 24, 3, 3) local rotations -> mesh vertices (N, V, 3) metres (only when has_mesh)."""
        ...


@dataclass
class FrameErrors:
    """Per-frame, per-joint errors of one sequence (what the summaries and plots are built from)."""

    angle_deg: np.ndarray  # (N, 24) global angular error per joint, degrees
    position_cm: np.ndarray  # (N, 24) root-aligned joint position error, cm
    vertex_cm: np.ndarray | None  # (N, V) root-aligned vertex error, cm; None without a mesh
    jerk_pred: np.ndarray  # (N-3, 24) |third difference| × fps³ of the prediction, m/s³
    jerk_true: np.ndarray  # (N-3, 24) the same for the truth (a reference, not an error)

    def __len__(self) -> int:
        return int(self.angle_deg.shape[0])


def root_relative(local_rot: np.ndarray) -> np.ndarray:
    """Copy of a local pose with every ignored joint (root included) set to identity (step 1)."""
    pose = np.array(local_rot, dtype=np.float64, copy=True)
    if pose.ndim != 4 or pose.shape[1:] != (NUM_JOINTS, 3, 3):
        raise ValueError(f"pose must have shape (N, 24, 3, 3), got {pose.shape}")
    pose[:, list(IGNORED_JOINTS)] = np.eye(3)
    return pose


def jerk_magnitude(points: np.ndarray, fps: float) -> np.ndarray:
    """|p_{t+3} − 3p_{t+2} + 3p_{t+1} − p_t| · fps³ for (N, J, 3) trajectories -> (N-3, J), m/s³."""
    third = points[3:] - 3.0 * points[2:-1] + 3.0 * points[1:-2] - points[:-3]
    return np.linalg.norm(third, axis=-1) * fps**3


def frame_errors(pred_local: np.ndarray, true_local: np.ndarray, body: BodyLike, fps: float = FPS,
                 with_mesh: bool = True) -> FrameErrors:
    """Steps 1-4 of the shared evaluator for one sequence of predicted and true local poses."""
    pred_local = np.asarray(pred_local)
    true_local = np.asarray(true_local)
    if pred_local.shape != true_local.shape:
        raise ValueError(f"prediction {pred_local.shape} and truth {true_local.shape} differ in shape")
    pred = root_relative(pred_local)
    true = root_relative(true_local)
    zeros = np.zeros((pred.shape[0], 3))
    glob_p, joints_p = body.forward(pred, zeros)
    glob_t, joints_t = body.forward(true, zeros)
    offset = (joints_t[:, 0] - joints_p[:, 0])[:, None, :]
    angle = np.degrees(geodesic_angle(glob_p, glob_t))
    position = np.linalg.norm(joints_p + offset - joints_t, axis=-1) * 100.0
    vertex = None
    if with_mesh and body.has_mesh:
        verts_p = body.vertices(pred, zeros)
        verts_t = body.vertices(true, zeros)
        vertex = np.linalg.norm(verts_p + offset - verts_t, axis=-1) * 100.0
    return FrameErrors(
        angle_deg=angle,
        position_cm=position,
        vertex_cm=vertex,
        jerk_pred=jerk_magnitude(joints_p, fps),
        jerk_true=jerk_magnitude(joints_t, fps),
    )


def mean_and_std(per_frame: np.ndarray) -> tuple[float, float]:
    """(frames, joints) -> (mean over all, unbiased per-joint std over frames averaged over joints)."""
    if per_frame.size == 0:
        return float("nan"), float("nan")
    mean = float(per_frame.mean())
    std = float(per_frame.std(axis=0, ddof=1).mean()) if per_frame.shape[0] > 1 else float("nan")
    return mean, std


def sequence_metrics(errors: FrameErrors) -> dict[str, tuple[float, float]]:
    """One sequence's (mean, std) per metric; 'vpe' is absent without a mesh body model."""
    out = {
        "sip": mean_and_std(errors.angle_deg[:, list(SIP_JOINTS)]),
        "jae": mean_and_std(errors.angle_deg),
        "jpe": mean_and_std(errors.position_cm),
    }
    if errors.vertex_cm is not None:
        out["vpe"] = mean_and_std(errors.vertex_cm)
    mean, std = mean_and_std(errors.jerk_pred)
    out["jitter"] = (mean / JITTER_DIVISOR, std / JITTER_DIVISOR)
    mean, std = mean_and_std(errors.jerk_true)
    out["jitter_true"] = (mean / JITTER_DIVISOR, std / JITTER_DIVISOR)
    return out


def aggregate(per_sequence: Sequence[dict[str, tuple[float, float]]]) -> dict[str, tuple[float, float]]:
    """Unweighted mean over sequences of each metric's per-sequence (mean, std) (conventions §8.2).

    Sequences too short for a value (jitter needs 4 frames, std 2) are left out of that metric only.
    """
    if not per_sequence:
        return {}
    keys = [k for k in per_sequence[0] if all(k in s for s in per_sequence)]
    out = {}
    for key in keys:
        values = np.array([s[key] for s in per_sequence], dtype=np.float64)  # (S, 2)
        means = values[:, 0][np.isfinite(values[:, 0])]
        stds = values[:, 1][np.isfinite(values[:, 1])]
        out[key] = (float(means.mean()) if means.size else float("nan"),
                    float(stds.mean()) if stds.size else float("nan"))
    return out
