"""One entry point for motion files: load_motion(path) -> MotionClip (SMPL-24, metres, M, 60 Hz).

Dispatches on the suffix (.bvh, .amc), auto-detects the rig from the joint names, retargets
(prosip.motion.retarget), drops a converter's rest-pose first frame (and its blend-in), resamples
to 60 Hz and grounds the clip. Inside a CMU-style folder (an ``index.tsv`` next to the subject
folders) the index supplies the true frame rate, the rest-frame flag and the ASF skeleton of each
trial (its rig label is recorded; the rig itself is detected); arguments override it.
"""

from __future__ import annotations

import csv
import functools
import math
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError, refuse_directory
from prosip.features import local_to_global
from prosip.motion.asf import read_amc, read_asf
from prosip.motion.augment import resample
from prosip.motion.bvh import SourceMotion, read_bvh
from prosip.motion.retarget import retarget
from prosip.motion.rigs import RigMap, detect_rig, resolve_rig
from prosip.motion.textfile import motion_stem, motion_suffix
from prosip.rotations import geodesic_angle
from prosip.skeleton import FPS, JOINT_NAMES, NUM_JOINTS, PARENTS
from prosip.types import MotionClip

SUFFIXES = (".bvh", ".amc")
FOOT_JOINTS = tuple(JOINT_NAMES.index(n) for n in ("left_ankle", "right_ankle", "left_foot", "right_foot"))


#: How to prepare a folder of motion files: what a user is told when its index.tsv is missing.
INDEX_HINT = ("a folder of motion files needs an index.tsv (tab-separated, columns file, subject, fps; "
              "docs/DATA.md §5), or give prosip-prepare one .bvh file at a time")


def load_cmu_index(cmu_dir: str | Path) -> list[dict]:
    """Rows of a CMU folder's index.tsv, typed: fps float, frames int, first_frame_is_rest_pose bool.

    Each row also gets ``path`` (absolute Path of the trial) and ``skeleton_path`` (the ASF, or None).
    """
    cmu_dir = Path(cmu_dir)
    index = cmu_dir / "index.tsv"
    if not index.exists() and cmu_dir.is_dir():
        raise InputFileError(index, f"not found: {INDEX_HINT}")
    try:
        with index.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh, delimiter="\t"))
    except OSError as exc:
        raise InputFileError(index, f"cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError as exc:
        raise InputFileError(index, f"not UTF-8 text (byte {exc.start})") from None
    out = []
    for line, row in enumerate(rows, start=2):
        try:
            rel = row["file"]
            typed = dict(row)
            typed["fps"] = float(row["fps"])
            if not (math.isfinite(typed["fps"]) and typed["fps"] > 0):
                raise InputFileError(index, f"line {line}: fps must be positive (got {row['fps']!r})")
            typed["frames"] = int(row["frames"]) if row.get("frames") else None
            typed["first_frame_is_rest_pose"] = str(row.get("first_frame_is_rest_pose", "0")).strip() == "1"
        except (KeyError, ValueError, TypeError) as exc:
            raise InputFileError(index, f"line {line}: bad row ({exc})") from None
        typed["path"] = cmu_dir / rel
        skel = (row.get("skeleton") or "").strip()
        typed["skeleton_path"] = (cmu_dir / rel).parent / skel if skel else None
        out.append(typed)
    return out


@functools.lru_cache(maxsize=16)
def _index_by_file(cmu_dir: str) -> dict[str, dict]:
    return {str(Path(r["path"]).resolve()): r for r in load_cmu_index(cmu_dir)}


def _index_row(path: Path) -> dict | None:
    """The index.tsv row of `path` when it lives in a CMU-style folder (subject/trial layout)."""
    for folder in (path.parent.parent, path.parent):
        if (folder / "index.tsv").is_file():
            try:
                return _index_by_file(str(folder.resolve())).get(str(path.resolve()))
            except InputFileError:
                return None
    return None


def _find_asf(path: Path, row: dict | None) -> Path:
    if row and row.get("skeleton_path") and Path(row["skeleton_path"]).is_file():
        return Path(row["skeleton_path"])
    candidates = [path.with_suffix(".asf"), path.parent / f"{path.stem.split('_')[0]}.asf"]
    candidates += sorted(path.parent.glob("*.asf"))
    for c in candidates:
        if c.is_file():
            return c
    raise InputFileError(path, "no ASF skeleton found next to the AMC (pass skeleton=...)")


def ground_offset(local_rot: np.ndarray, trans: np.ndarray, rest_offsets: np.ndarray | None = None) -> float:
    """Height of the floor under the clip: the 5th percentile of the lowest foot joint per frame.

    Subjects' legs differ from the built-in body's, and a few files carry a vertical offset (09_10's
    root sits 0.8 m low); the percentile ignores flight phases of runs and jumps.
    """
    from prosip.motion.builtin_offsets import REST_OFFSETS

    offsets = REST_OFFSETS if rest_offsets is None else np.asarray(rest_offsets, dtype=np.float64)
    glob = local_to_global(local_rot)
    pos = np.zeros((local_rot.shape[0], NUM_JOINTS, 3))
    pos[:, 0] = trans
    for j in range(1, NUM_JOINTS):
        pos[:, j] = pos[:, PARENTS[j]] + glob[:, PARENTS[j]] @ offsets[j]
    lowest = pos[:, list(FOOT_JOINTS), 1].min(axis=1)
    return float(np.percentile(lowest, 5))


def leading_blend_frames(local_rot: np.ndarray, jump_deg: float = 10.0, limit: int = 6) -> int:
    """Frames after a rest frame that still ease in from it (the Daz converter blends over four).

    Measured on every flagged CMU file: after the rest frame the largest joint change per frame
    runs about 25°, 22°, 15°, 6°, then 1-5° (at 120 and at 60 Hz alike). Frames are dropped while
    the change exceeds `jump_deg` and keeps shrinking, plus the blend's last, smaller step.
    """
    if len(local_rot) < limit + 2:
        return 0
    jumps = np.degrees(geodesic_angle(local_rot[1 : limit + 2], local_rot[: limit + 1])).max(axis=-1)
    k = 0
    while k < limit and jumps[k] > jump_deg and (k == 0 or jumps[k] <= jumps[k - 1]):
        k += 1
    if 0 < k < limit and jumps[k] > jump_deg / 2:
        k += 1
    return k


def looks_like_rest_frame(motion: SourceMotion) -> bool:
    """Heuristic for files without an index: frame 0 jumps to a pose far from frame 1.

    A converter's inserted T-pose differs from the first captured frame by tens of degrees at some
    joint, while consecutive captured frames differ by a few degrees at most.
    """
    if len(motion) < 4:
        return False
    rot = motion.local_rot
    first_jump = np.degrees(geodesic_angle(rot[0], rot[1])).max()
    later = np.degrees(geodesic_angle(rot[1:-1], rot[2:])).max(axis=-1)
    return bool(first_jump > 15.0 and first_jump > 5.0 * np.percentile(later, 99))


def read_source(path: str | Path, *, rig: str | None = None, skeleton: str | Path | None = None,
                max_frames: int | None = None) -> tuple[SourceMotion, RigMap, float, dict | None]:
    """The file as its rig has it (before retargeting): motion, rig table, metres per unit, index row."""
    path = Path(path)
    refuse_directory(path, "motion file")
    suffix = motion_suffix(path)
    if suffix not in SUFFIXES:
        raise InputFileError(path, f"unsupported motion file type {suffix or '(none)'!r} "
                                   "(expected .bvh or .amc, optionally compressed .xz/.gz/.bz2)")
    if not path.is_file():
        raise InputFileError(path, "no such file")
    row = _index_row(path)
    if suffix == ".bvh":
        motion = read_bvh(path, max_frames=max_frames)
    else:
        asf_path = Path(skeleton) if skeleton is not None else _find_asf(path, row)
        motion = read_amc(path, read_asf(asf_path), max_frames=max_frames)
    names = motion.skeleton.names
    rig_map = resolve_rig(rig, names, motion.fmt, path) if rig else detect_rig(names, motion.fmt, path)
    unit = motion.unit_metres if motion.unit_metres is not None else rig_map.translation_metres
    if unit is None:
        raise InputFileError(path, f"rig {rig_map.name!r} does not say its units")
    return motion, rig_map, float(unit), row


def load_motion(path: str | Path, *, rig: str | None = None, skeleton: str | Path | None = None,
                fps: float | None = None, drop_rest_frame: bool | None = None,
                max_frames: int | None = None, ground: bool = True,
                rest_offsets: np.ndarray | None = None) -> MotionClip:
    """Read a BVH or AMC file and return it as an SMPL-24 MotionClip at 60 Hz.

    rig: a rig label, a name from prosip.motion.rigs.RIGS or a family such as the CMU index's "daz"
        (default: detected from the joint names).
    skeleton: the ASF of an AMC (default: the index's, else the subject's .asf next to it).
    fps: the true capture rate (default: the CMU index's, else the file header's; AMC: 120).
    drop_rest_frame: drop frame 0 (default: the index's flag, else a jump heuristic), and with it
        the converter's blend-in frames that follow (leading_blend_frames).
    max_frames: read only the first frames of the file (previews, tests).
    ground: shift the clip vertically so the body's feet touch y = 0 (see ground_offset).
    rest_offsets: (24, 3) T-pose bone offsets the clip is retargeted onto (default: the built-in
        skeleton's REST_OFFSETS; pass an SMPL body's offsets to match its rest directions exactly).
    """
    path = Path(path)
    motion, rig_map, unit, row = read_source(path, rig=rig, skeleton=skeleton, max_frames=max_frames)
    src_fps = float(fps) if fps else (float(row["fps"]) if row else motion.fps)
    if drop_rest_frame is None:
        drop_rest_frame = bool(row["first_frame_is_rest_pose"]) if row else looks_like_rest_frame(motion)
    blend = 0
    if drop_rest_frame:
        blend = leading_blend_frames(motion.local_rot[1:])
        motion.local_rot = motion.local_rot[1 + blend :]
        motion.root_pos = motion.root_pos[1 + blend :]
    if len(motion) < 2:
        raise InputFileError(path, f"only {len(motion)} frame(s) of motion")

    from prosip.motion.builtin_offsets import REST_OFFSETS

    offsets = np.asarray(REST_OFFSETS if rest_offsets is None else rest_offsets, dtype=np.float64)
    if offsets.shape != (NUM_JOINTS, 3):
        raise ValueError(f"rest_offsets must be (24, 3), got {offsets.shape}")
    result = retarget(motion, rig_map, offsets, unit)
    at_60 = resample(MotionClip(name=path.name, local_rot=result.local_rot, trans=result.trans, fps=src_fps), FPS)
    local_rot, trans = at_60.local_rot, at_60.trans
    shift = ground_offset(local_rot, trans, offsets) if ground else 0.0
    trans[:, 1] -= shift
    subject = str(row["subject"]) if row else path.parent.name
    return MotionClip(
        name=motion_stem(path), local_rot=local_rot, trans=trans, fps=float(FPS), subject=subject,
        source=f"{motion.fmt}:{rig_map.name}",
        meta={"file": str(path), "rig": rig_map.name, "source_fps": src_fps, "header_fps": motion.fps,
              "dropped_rest_frame": bool(drop_rest_frame), "dropped_blend_frames": blend, "unit_metres": unit,
              "translation_scale": result.translation_scale, "ground_shift": float(shift),
              "index_rig": row.get("rig", "") if row else "",
              "description": row.get("description", "") if row else ""},
    )
