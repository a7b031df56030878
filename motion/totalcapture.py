"""TotalCapture in the DIP format -> ImuSequence (real IMU data, 60 Hz), conventions §7.2.

A DIP-format pickle per sequence (e.g. ``s1_acting1.pkl``) holds ``ori`` [N, 6, 3, 3], ``acc`` [N, 6, 3]
(global free acceleration) and ``gt`` [N, 72] (SMPL axis-angle). Its sensors are **legs-first**
(L_LowLeg, R_LowLeg, L_LowArm, R_LowArm, Head, Pelvis); the canonical order is indices [2, 3, 0, 1, 4, 5].
If pose and IMU lengths differ the longer is truncated at the end (TransPose/PIP).

Translation (optional): the official ``S1..S5/<motion>/gt_skel_gbl_pos.txt`` (a header of tab-separated
joint names, then per frame tab-separated "x y z" per joint). The ``Spine`` joint is used, inches ->
metres, x and z negated (a 180° turn about y), relative to frame 0, truncated to the IMU length. Files
are paired by name (``s1_acting1.pkl`` <-> ``S1/acting1``) rather than by sorted listings.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError
from prosip.motion.smpl_file import numeric_fields, safe_load_pickle
from prosip.rotations import axis_angle_to_matrix
from prosip.skeleton import FPS
from prosip.types import ImuSequence

TC_TO_CANONICAL = (2, 3, 0, 1, 4, 5)
INCH = 0.0254
TC_POSITION_JOINT = "Spine"
_NAME = re.compile(r"^s(\d+)_(.+)$", re.IGNORECASE)


def read_tc_positions(path: str | Path, joint: str = TC_POSITION_JOINT) -> np.ndarray:
    """``gt_skel_gbl_pos.txt`` -> (N, 3) translation in M, metres, relative to the first frame."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as exc:
        raise InputFileError(path, f"unreadable ({exc.strerror or exc})") from None
    if not lines:
        raise InputFileError(path, "empty positions file")
    header = [h.strip() for h in lines[0].split("\t") if h.strip()]
    if joint not in header:
        raise InputFileError(path, f"no {joint!r} column in the header")
    col = header.index(joint)
    rows = []
    for number, line in enumerate(lines[1:], start=2):
        if not line.strip():
            continue
        cells = [c for c in line.split("\t") if c.strip()]
        try:
            rows.append([float(v) for v in cells[col].split()][:3])
        except (IndexError, ValueError):
            raise InputFileError(path, f"line {number}: no x y z for {joint}") from None
    pos = np.asarray(rows, dtype=np.float64).reshape(-1, 3) * INCH
    pos[:, [0, 2]] *= -1.0
    return pos - pos[:1]


def positions_file_for(tc_root: str | Path, pkl_path: str | Path) -> Path | None:
    """``<root>/S1/acting1/gt_skel_gbl_pos.txt`` for ``s1_acting1.pkl`` (None when absent)."""
    m = _NAME.match(Path(pkl_path).stem)
    if not m:
        return None
    candidate = Path(tc_root) / f"S{int(m.group(1))}" / m.group(2) / "gt_skel_gbl_pos.txt"
    return candidate if candidate.is_file() else None


def load_totalcapture(path: str | Path, positions_path: str | Path | None = None,
                      name: str | None = None) -> ImuSequence:
    """One TotalCapture sequence in canonical sensor order; translation from the official file when given."""
    path = Path(path)
    ori, acc, gt = numeric_fields(safe_load_pickle(path), path, ("ori", "acc", "gt"),
                                  "a TotalCapture (DIP-format) file")
    if gt.ndim < 1 or gt.size == 0 or gt.size % 72 or ori.ndim != 4 or acc.ndim != 3:
        raise InputFileError(path, f"unexpected shapes ori {ori.shape}, acc {acc.shape}, gt {gt.shape} "
                                   "(expected [N,6,3,3], [N,6,3], [N,72])")
    gt = gt.reshape(len(gt), -1)
    if ori.shape[1:] != (6, 3, 3) or acc.shape[1:] != (6, 3) or gt.shape[1] != 72 or len(ori) != len(acc):
        raise InputFileError(path, f"unexpected shapes ori {ori.shape}, acc {acc.shape}, gt {gt.shape}")
    n = min(len(ori), len(gt))  # truncate the longer at the end
    trans = np.zeros((n, 3))
    if positions_path is not None:
        pos = read_tc_positions(positions_path)
        n = min(n, len(pos))
        trans = pos[:n]
    order = list(TC_TO_CANONICAL)
    ori, acc, gt = ori[:n][:, order], acc[:n][:, order], gt[:n]
    if not (np.isfinite(ori).all() and np.isfinite(acc).all() and np.isfinite(gt).all()):
        raise InputFileError(path, "ori, acc or gt contain NaN/inf")
    m = _NAME.match(path.stem)
    subject = f"S{int(m.group(1))}" if m else path.parent.name
    return ImuSequence(
        name=name or path.stem,
        ori=ori,
        acc=acc,
        pose=axis_angle_to_matrix(gt.reshape(n, 24, 3)),
        trans=trans,
        fps=float(FPS),
        subject=subject,
        source="real:totalcapture",
        meta={"file": str(path), "has_trans": positions_path is not None, "split": "test"},
    )
