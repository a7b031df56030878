"""AMASS ``*_poses.npz`` -> MotionClip (SMPL-24, y up, 60 Hz), as TransPose/PIP prepare AMASS.

Conventions §7.3 and §6.4: ``poses`` holds axis-angle local rotations of SMPL-H (156 = 52 joints),
SMPL-X (165 = 55 joints) or SMPL (72); ``trans`` the root translation; ``betas`` the shape (first 10
used); the frame rate is ``mocap_framerate`` (SMPL-X ``*_stageii.npz``: ``mocap_frame_rate``).

* SMPL-H -> SMPL: joints 0–22 as they are, SMPL 23 (right_hand) from SMPL-H 37 (right_index1).
  SMPL-X -> SMPL: body 0–21, left_hand from 25 (left_index1), right_hand from 40 (right_index1).
* z-up -> y-up: ``trans <- A trans`` and the root rotation ``R_0 <- A R_0`` with A = [[1,0,0],[0,0,1],[0,−1,0]].
* Frame rate: whole multiples of 60 Hz keep every k-th frame (120 -> every 2nd), 59/60 Hz are kept as
  they are (TransPose's int(framerate) rule), and — where TransPose *skips* other rates — prosip
  resamples them to 60 Hz with slerp, so that e.g. 100 Hz or 250 Hz captures are not lost.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError
from prosip.motion.augment import resample
from prosip.npz_limits import check_npz
from prosip.rotations import axis_angle_to_matrix
from prosip.skeleton import FPS
from prosip.types import MotionClip

AMASS_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: Which source joint fills each of the 24 SMPL joints, by pose width.
_JOINT_SELECTION: dict[int, list[int]] = {
    72: list(range(24)),  # SMPL
    156: [*range(23), 37],  # SMPL-H (52 joints)
    165: [*range(22), 25, 40],  # SMPL-X (55 joints)
}


def _frame_rate(data: np.lib.npyio.NpzFile, path: Path) -> float:
    for key in ("mocap_framerate", "mocap_frame_rate"):
        if key in data.files:
            return float(data[key])
    raise InputFileError(path, "no mocap_framerate / mocap_frame_rate (not a motion file, e.g. a shape.npz)")


def load_amass(path: str | Path, name: str | None = None, subject: str | None = None,
               target_fps: float = FPS) -> MotionClip:
    """One AMASS motion file as a MotionClip at `target_fps` (default 60 Hz)."""
    path = Path(path)
    check_npz(path, "AMASS .npz")
    try:
        with np.load(path, allow_pickle=False) as data:
            missing = [k for k in ("poses", "trans") if k not in data.files]
            if missing:
                raise InputFileError(path, f"not an AMASS motion file: missing {', '.join(missing)}")
            fps = _frame_rate(data, path)
            poses = np.asarray(data["poses"], dtype=np.float64)
            trans = np.asarray(data["trans"], dtype=np.float64)
            betas = np.asarray(data["betas"], dtype=np.float64).ravel()[:10] if "betas" in data.files else None
            gender = str(data["gender"]) if "gender" in data.files and data["gender"].dtype.kind in "SU" else ""
    except InputFileError:
        raise
    except FileNotFoundError:
        raise InputFileError(path, "file not found") from None
    except (zipfile.BadZipFile, OSError, EOFError, ValueError, KeyError, TypeError, MemoryError) as exc:
        raise InputFileError(path, f"unreadable or truncated AMASS .npz ({type(exc).__name__}: {exc})") from None
    if poses.ndim != 2 or poses.shape[1] not in _JOINT_SELECTION:
        raise InputFileError(path, f"poses has shape {poses.shape}; expected (T, 72|156|165)")
    if trans.shape != (poses.shape[0], 3):
        raise InputFileError(path, f"trans has shape {trans.shape}; expected ({poses.shape[0]}, 3)")
    if not (np.isfinite(poses).all() and np.isfinite(trans).all()):
        raise InputFileError(path, "poses or trans contain NaN/inf")
    if not fps > 0:
        raise InputFileError(path, f"frame rate {fps} is not positive")

    rate = int(fps)  # TransPose/PIP: int(mocap_framerate)
    if rate % int(target_fps) == 0 and rate >= target_fps:
        step = rate // int(target_fps)
        poses, trans, fps_used = poses[::step], trans[::step], float(target_fps)
    elif rate in (int(target_fps) - 1, int(target_fps)):
        fps_used = float(target_fps)
    else:
        fps_used = fps  # resampled below

    aa = poses.reshape(len(poses), -1, 3)[:, _JOINT_SELECTION[poses.shape[1]]]
    local = axis_angle_to_matrix(aa)
    local[:, 0] = AMASS_TO_Y_UP @ local[:, 0]
    trans = trans @ AMASS_TO_Y_UP.T
    clip = MotionClip(
        name=name or path.stem.removesuffix("_poses"),
        local_rot=local,
        trans=trans,
        fps=fps_used,
        subject=subject if subject is not None else path.parent.name,
        source="amass",
        betas=betas,
        meta={"file": str(path), "source_fps": fps, "gender": gender},
    )
    if not np.isclose(fps_used, target_fps):
        clip = resample(clip, target_fps)
        clip.meta["resampled"] = True
    return clip
