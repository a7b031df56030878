"""BVH reader: hierarchy (any joint tree, any channel order and count, End Sites) and MOTION data.

The parser is strict: anything malformed raises InputFileError naming the file and the line, so a
batch import can report the file and move on. The result is a rig-neutral SourceMotion (local
joint rotations + root path in the file's own units and axes); retargeting onto SMPL-24 is
prosip.motion.retarget's job.

Conventions (the Biovision format as written by MotionBuilder, Daz, iClone, cgspeed's CMU
conversions): with every rotation channel at zero all joint frames are aligned with the file's
world frame, OFFSETs are in the parent's frame, rotation channels compose in the listed order with
the first listed outermost (``Zrotation Xrotation Yrotation`` -> Rz·Rx·Ry, column vectors), angles
in degrees. The root's position channels are added to its OFFSET (files with a non-zero root OFFSET,
such as iClone's and ReActIdle's, then stand at the right height; files with a zero root OFFSET are
unaffected); any other joint's position channels replace its OFFSET (bandai, ReActIdle).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError
from prosip.motion.textfile import read_text
from prosip.rotations import euler_to_matrix

_ROT_CHANNELS = {"xrotation": "x", "yrotation": "y", "zrotation": "z"}
_POS_CHANNELS = {"xposition": 0, "yposition": 1, "zposition": 2}


@dataclass(slots=True)
class SourceSkeleton:
    """A joint tree in a source file's own units and axes (frames world-aligned at zero rotation)."""

    names: list[str]
    parents: np.ndarray  # (J,) int, -1 for the root; parents precede children
    offsets: np.ndarray  # (J, 3) position of each joint in its parent's frame at rest
    is_end: np.ndarray  # (J,) bool: an End Site / bone tip with no rotation of its own

    def index(self, name: str) -> int:
        return self.names.index(name)

    def children(self, joint: int) -> list[int]:
        return [int(c) for c in np.flatnonzero(self.parents == joint)]

    def rest_positions(self) -> np.ndarray:
        """Joint positions (J, 3) with every rotation at zero (the rig's own rest/zero pose)."""
        pos = np.zeros_like(self.offsets)
        for j, p in enumerate(self.parents):
            pos[j] = self.offsets[j] if p < 0 else pos[p] + self.offsets[j]
        return pos


@dataclass(slots=True)
class SourceMotion:
    """Rig-neutral motion as read from a file, before retargeting."""

    skeleton: SourceSkeleton
    local_rot: np.ndarray  # (F, J, 3, 3) joint rotations relative to the parent frame
    root_pos: np.ndarray  # (F, 3) root joint position in the file's world frame, file units
    fps: float  # as the file's header says (the CMU index may know better)
    path: Path
    fmt: str  # "bvh" or "amc"
    unit_metres: float | None = None  # metres per file unit when the format says (ASF), else None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.local_rot.shape[0])

    def global_rot(self) -> np.ndarray:
        """Forward kinematics of the rotations: (F, J, 3, 3) joint frames in the file's world frame."""
        glob = np.empty_like(self.local_rot)
        for j, p in enumerate(self.skeleton.parents):
            glob[:, j] = self.local_rot[:, j] if p < 0 else glob[:, p] @ self.local_rot[:, j]
        return glob

    def global_positions(self, glob: np.ndarray | None = None) -> np.ndarray:
        """Joint positions (F, J, 3) in file units (offsets rotated by the parents' frames)."""
        glob = self.global_rot() if glob is None else glob
        offsets = self.skeleton.offsets
        pos = np.empty((len(self), len(offsets), 3))
        for j, p in enumerate(self.skeleton.parents):
            pos[:, j] = self.root_pos if p < 0 else pos[:, p] + glob[:, p] @ offsets[j]
        return pos


@dataclass(slots=True)
class _Joint:
    name: str
    parent: int
    offset: np.ndarray
    channels: list[str]
    line: int
    is_end: bool = False


class _Lines:
    """Line-numbered token reader over the HIERARCHY section."""

    def __init__(self, path: Path, lines: list[str]) -> None:
        self.path, self.lines, self.i = path, lines, 0

    def error(self, problem: str, line: int | None = None) -> InputFileError:
        return InputFileError(self.path, f"line {self.i if line is None else line}: {problem}")

    def next(self) -> list[str]:
        """Tokens of the next non-empty line (1-based line number in self.i)."""
        while self.i < len(self.lines):
            self.i += 1
            tokens = self.lines[self.i - 1].split()
            if tokens:
                return tokens
        raise InputFileError(self.path, f"line {self.i}: unexpected end of file in HIERARCHY")


def _floats(reader: _Lines, tokens: list[str], count: int, what: str) -> np.ndarray:
    if len(tokens) != count:
        raise reader.error(f"{what} needs {count} numbers, found {len(tokens)}")
    try:
        return np.array([float(t) for t in tokens])
    except ValueError:
        raise reader.error(f"{what} has a non-number in {' '.join(tokens)!r}") from None


def _parse_joint(reader: _Lines, joints: list[_Joint], name: str, parent: int, is_end: bool) -> None:
    start = reader.i
    tokens = reader.next()
    if tokens != ["{"]:
        raise reader.error(f"expected '{{' after {name!r}, found {' '.join(tokens)!r}")
    tokens = reader.next()
    if tokens[0].upper() != "OFFSET":
        raise reader.error(f"expected OFFSET for joint {name!r}, found {tokens[0]!r}")
    offset = _floats(reader, tokens[1:], 3, f"OFFSET of {name!r}")
    me = len(joints)
    joints.append(_Joint(name, parent, offset, [], start, is_end))
    if is_end:
        tokens = reader.next()
        if tokens != ["}"]:
            raise reader.error(f"expected '}}' closing End Site of {joints[parent].name!r}")
        return
    tokens = reader.next()
    if tokens[0].upper() != "CHANNELS":
        raise reader.error(f"expected CHANNELS for joint {name!r}, found {tokens[0]!r}")
    try:
        count = int(tokens[1])
    except (IndexError, ValueError):
        raise reader.error(f"CHANNELS of {name!r} needs a count") from None
    channels = [t.lower() for t in tokens[2:]]
    if len(channels) != count:
        raise reader.error(f"CHANNELS of {name!r} says {count} but lists {len(channels)}")
    for ch in channels:
        if ch not in _ROT_CHANNELS and ch not in _POS_CHANNELS:
            raise reader.error(f"unknown channel {ch!r} for joint {name!r}")
    joints[me].channels = channels
    while True:
        tokens = reader.next()
        head = tokens[0].upper()
        if head == "}":
            return
        if head == "JOINT":
            if len(tokens) < 2:
                raise reader.error("JOINT without a name")
            _parse_joint(reader, joints, " ".join(tokens[1:]), me, False)
        elif head == "END":
            taken = {j.name for j in joints}
            end_name = f"{name}_end" if f"{name}_end" not in taken else f"{name}_end{len(joints)}"
            _parse_joint(reader, joints, end_name, me, True)
        else:
            raise reader.error(f"expected JOINT, End Site or '}}' inside {name!r}, found {tokens[0]!r}")


def read_bvh(path: str | Path, max_frames: int | None = None) -> SourceMotion:
    """Parse a BVH file into a SourceMotion (rotations in the file's frames; units untouched).

    `max_frames` reads only the first frames (fast previews and tests); the header's frame count
    is still checked against the file when reading everything.
    """
    path = Path(path)
    lines = read_text(path).splitlines()
    reader = _Lines(path, lines)
    tokens = reader.next()
    if tokens[0].upper() != "HIERARCHY":
        raise reader.error(f"not a BVH file (expected HIERARCHY, found {tokens[0]!r})")
    tokens = reader.next()
    if tokens[0].upper() != "ROOT" or len(tokens) < 2:
        raise reader.error("expected 'ROOT <name>'")
    joints: list[_Joint] = []
    _parse_joint(reader, joints, " ".join(tokens[1:]), -1, False)
    tokens = reader.next()
    if tokens[0].upper() != "MOTION":
        raise reader.error(f"expected MOTION after the hierarchy, found {tokens[0]!r} (only one ROOT supported)")
    tokens = reader.next()
    if tokens[0].lower() != "frames:" or len(tokens) != 2:
        raise reader.error("expected 'Frames: <count>'")
    try:
        num_frames = int(tokens[1])
    except ValueError:
        raise reader.error(f"frame count {tokens[1]!r} is not an integer") from None
    tokens = reader.next()
    if [t.lower() for t in tokens[:2]] != ["frame", "time:"] or len(tokens) != 3:
        raise reader.error("expected 'Frame Time: <seconds>'")
    try:
        frame_time = float(tokens[2])
    except ValueError:
        raise reader.error(f"frame time {tokens[2]!r} is not a number") from None
    if not frame_time > 0:
        raise reader.error(f"frame time must be positive, found {frame_time}")
    data = _read_frames(reader, lines[reader.i :], reader.i, joints, num_frames, max_frames)
    return _to_source_motion(path, joints, data, 1.0 / frame_time)


def _read_frames(reader: _Lines, rows: list[str], first_line: int, joints: list[_Joint],
                 num_frames: int, max_frames: int | None) -> np.ndarray:
    width = sum(len(j.channels) for j in joints)
    wanted = num_frames if max_frames is None else min(num_frames, max_frames)
    body: list[tuple[int, str]] = []
    for k, row in enumerate(rows):
        if row.strip():
            body.append((first_line + k + 1, row))
            if max_frames is not None and len(body) == wanted:
                break
    if max_frames is None and len(body) != num_frames:
        raise reader.error(f"header says {num_frames} frames but the file has {len(body)} frame lines"
                           + (" (truncated?)" if len(body) < num_frames else ""), first_line)
    if len(body) < wanted:
        raise reader.error(f"header says {num_frames} frames but the file has only {len(body)}", first_line)
    try:
        flat = np.array(" ".join(r for _, r in body).split(), dtype=np.float64)
    except ValueError:
        for lineno, r in body:
            try:
                np.array(r.split(), dtype=np.float64)
            except ValueError:
                raise reader.error("frame line has a non-number", lineno) from None
        raise
    if flat.size != wanted * width:
        for lineno, r in body:
            n = len(r.split())
            if n != width:
                raise reader.error(f"frame line has {n} values, the hierarchy has {width} channels", lineno)
    if not np.all(np.isfinite(flat)):
        bad = int(np.flatnonzero(~np.isfinite(flat))[0]) // max(width, 1)
        raise reader.error("frame line has a non-finite value", body[bad][0])
    return flat.reshape(wanted, width)


def _to_source_motion(path: Path, joints: list[_Joint], data: np.ndarray, fps: float) -> SourceMotion:
    n_frames, n_joints = data.shape[0], len(joints)
    offsets = np.stack([j.offset for j in joints])
    local_rot = np.broadcast_to(np.eye(3), (n_frames, n_joints, 3, 3)).copy()
    root_pos = np.broadcast_to(offsets[0], (n_frames, 3)).copy()
    extra_trans: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # joint -> (values (F, 3), axes present)
    col = 0
    for k, joint in enumerate(joints):
        rot_cols, rot_axes = [], ""
        for ch in joint.channels:
            if ch in _ROT_CHANNELS:
                rot_cols.append(col)
                rot_axes += _ROT_CHANNELS[ch]
            elif k == 0:
                root_pos[:, _POS_CHANNELS[ch]] += data[:, col]
            else:
                values, present = extra_trans.setdefault(k, (np.zeros((n_frames, 3)), np.zeros(3, dtype=bool)))
                values[:, _POS_CHANNELS[ch]] = data[:, col]
                present[_POS_CHANNELS[ch]] = True
            col += 1
        if rot_cols:
            local_rot[:, k] = euler_to_matrix(np.deg2rad(data[:, rot_cols]), rot_axes.upper())
    offsets = offsets.copy()
    for k, (values, present) in extra_trans.items():
        # A non-root joint's position channels *are* its translation in the parent (they replace the
        # OFFSET, as Unity/MotionBuilder exports and bandai/ReActIdle write them). Where they move over
        # time under the root (bandai's Hips carry the whole trajectory below a static joint_Root),
        # the movement is folded into the root path so the joint still follows it.
        offsets[k, present] = values[0, present]
        moving = values[:, present] - values[:1, present]
        if joints[k].parent == 0 and np.abs(moving).max(initial=0.0) > 1e-9 * max(1.0, np.abs(values).max()):
            delta = np.zeros((n_frames, 3))
            delta[:, present] = moving
            root_pos += np.einsum("fij,fj->fi", local_rot[:, 0], delta)
    skeleton = SourceSkeleton(
        names=[j.name for j in joints],
        parents=np.array([j.parent for j in joints]),
        offsets=offsets,
        is_end=np.array([j.is_end for j in joints]),
    )
    meta = {"channels": {j.name: list(j.channels) for j in joints if j.channels}}
    if extra_trans:
        meta["joint_translation"] = {joints[k].name: v for k, (v, _) in extra_trans.items()}
    return SourceMotion(skeleton, local_rot, root_pos, fps, path, "bvh", None, meta)
