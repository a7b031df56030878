"""DIP-IMU ``s_XX/*.pkl`` -> ImuSequence with the six canonical sensors (real IMU data, 60 Hz).

Conventions §7.1 (as TransPose/PIP read it): a Python-2 latin1 pickle (read with the restricted
unpickler) with ``imu_acc`` [N, 17, 3] (global free acceleration), ``imu_ori`` [N, 17, 3, 3] (calibrated
bone orientations) and ``gt`` [N, 72] (SMPL axis-angle). Sensor slots are the raw indices
[7, 8, 11, 12, 0, 2]. Missing values: four passes, each filling NaNs from the previous frame and then
from the next frame; then 6 frames are trimmed at each end; a sequence that still has a NaN is
discarded. DIP-IMU has no translation (zeros). Test split: subjects s_09 and s_10.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from prosip.errors import InputFileError
from prosip.motion.smpl_file import numeric_fields, safe_load_pickle
from prosip.rotations import axis_angle_to_matrix
from prosip.skeleton import FPS
from prosip.types import ImuSequence

DIP_SENSOR_INDICES = (7, 8, 11, 12, 0, 2)
DIP_TEST_SUBJECTS = ("s_09", "s_10")
NAN_FILL_PASSES = 4
TRIM_FRAMES = 6


class DiscardedSequence(InputFileError):
    """The file is readable but the field discards the sequence (e.g. NaNs left after filling)."""


def fill_nans(x: np.ndarray, passes: int = NAN_FILL_PASSES) -> np.ndarray:
    """TransPose's NaN filling: per pass, NaN <- previous frame's value, then NaN <- next frame's value.

    Each step uses the values from before the step (vectorised, as torch's masked_scatter_ does), so a
    pass moves values by one frame in each direction.
    """
    x = np.array(x, dtype=np.float64, copy=True)
    for _ in range(passes):
        mask = np.isnan(x[1:])
        x[1:][mask] = x[:-1][mask]
        mask = np.isnan(x[:-1])
        x[:-1][mask] = x[1:][mask]
    return x


def dip_split(subject: str) -> str:
    return "test" if subject in DIP_TEST_SUBJECTS else "train"


def load_dip(path: str | Path, subject: str | None = None, name: str | None = None) -> ImuSequence:
    """One DIP-IMU recording; raises DiscardedSequence when NaNs remain after filling and trimming."""
    path = Path(path)
    acc, ori, gt = numeric_fields(safe_load_pickle(path), path, ("imu_acc", "imu_ori", "gt"), "a DIP-IMU recording")
    n = len(acc) if acc.ndim else -1
    if acc.shape != (n, 17, 3) or ori.shape != (n, 17, 3, 3) or gt.shape != (n, 72):
        raise InputFileError(path, f"unexpected shapes imu_acc {acc.shape}, imu_ori {ori.shape}, gt {gt.shape} "
                                   "(expected [N,17,3], [N,17,3,3], [N,72])")
    sel = list(DIP_SENSOR_INDICES)
    acc = fill_nans(acc[:, sel])[TRIM_FRAMES:-TRIM_FRAMES]
    ori = fill_nans(ori[:, sel])[TRIM_FRAMES:-TRIM_FRAMES]
    gt = gt[TRIM_FRAMES:-TRIM_FRAMES]
    for key, arr in (("imu_acc", acc), ("imu_ori", ori), ("gt", gt)):
        if np.isnan(arr).any():
            raise DiscardedSequence(path, f"NaN left in {key} after filling (discarded, as the field does)")
    subject = subject if subject is not None else path.parent.name
    return ImuSequence(
        name=name or f"{subject}/{path.stem}",
        ori=ori,
        acc=acc,
        pose=axis_angle_to_matrix(gt.reshape(-1, 24, 3)),
        trans=np.zeros((len(acc), 3)),
        fps=float(FPS),
        subject=subject,
        source="real:dip",
        meta={"file": str(path), "split": dip_split(subject)},
    )
