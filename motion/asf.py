"""ASF/AMC reader (Acclaim skeleton + motion, CMU's native format) -> rig-neutral SourceMotion.

ASF: `:units` (``length`` L: file lengths are inches × L, so one unit = 0.0254 / L metres — CMU
writes ``length 0.45``, 0.056444 m; ``angle`` deg or rad), `:root` (``order`` of the AMC root
values, ``axis`` order, ``position``, ``orientation``), `:bonedata` (per bone: ``direction``,
``length``, ``axis a b c ORDER``, ``dof``), `:hierarchy`.

Rotation maths (as in the CMU/Acclaim reference player): an order string such as ``XYZ`` means the
rotations are applied about fixed axes in that order, i.e. the matrix Rz·Ry·Rx. A bone's axis
rotation C is global; its motion rotation M composes its rotation dofs in the listed order. With
every joint frame aligned to the world at rest, the bone's rotation relative to its parent is
L = C·M·Cᵀ, and the bone tip is at start + G·(direction·length) with G its global rotation.

In the resulting joint tree each bone becomes a joint at the bone's *start* (so joint "ltibia" is
the knee and rotates the shin), leaf bones get an end joint at their tip, and the root carries the
AMC translation (plus the ASF position).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError
from prosip.motion.bvh import SourceMotion, SourceSkeleton
from prosip.motion.textfile import read_text
from prosip.rotations import euler_to_matrix

INCH_METRES = 0.0254


@dataclass(slots=True)
class AsfBone:
    name: str
    direction: np.ndarray  # (3,) unit vector in world axes at rest
    length: float  # file units
    axis: np.ndarray  # (3,) angles (radians) of the bone's axis frame
    axis_order: str  # e.g. "XYZ"
    dofs: list[str]  # e.g. ["rx", "ry", "rz"] (values in the AMC, in this order)


@dataclass(slots=True)
class AsfSkeleton:
    path: Path
    name: str
    unit_metres: float  # metres per file length unit
    angle_scale: float  # radians per file angle unit
    root_order: list[str]  # e.g. ["tx", "ty", "tz", "rx", "ry", "rz"]
    root_axis_order: str
    root_position: np.ndarray  # (3,) file units
    root_orientation: np.ndarray  # (3,) radians
    bones: dict[str, AsfBone] = field(default_factory=dict)
    children: dict[str, list[str]] = field(default_factory=dict)


def _fixed_axes_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Rotations applied about fixed axes in `order` ("XYZ" -> Rz·Ry·Rx)."""
    return euler_to_matrix(np.asarray(angles)[..., ::-1], order.upper()[::-1])


def read_asf(path: str | Path) -> AsfSkeleton:
    path = Path(path)
    lines = read_text(path).splitlines()

    def fail(lineno: int, problem: str) -> InputFileError:
        return InputFileError(path, f"line {lineno}: {problem}")

    def numbers(lineno: int, tokens: list[str], count: int, what: str) -> np.ndarray:
        if len(tokens) < count:
            raise fail(lineno, f"{what} needs {count} numbers")
        try:
            return np.array([float(t) for t in tokens[:count]])
        except ValueError:
            raise fail(lineno, f"{what} has a non-number") from None

    length_mult, angle_scale, name = 1.0, np.pi / 180.0, path.stem
    root_order = ["tx", "ty", "tz", "rx", "ry", "rz"]
    root_axis, root_pos, root_ori_raw = "XYZ", np.zeros(3), np.zeros(3)
    bones: dict[str, AsfBone] = {}
    children: dict[str, list[str]] = {}
    section, bone, in_hierarchy = "", None, False
    for lineno, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        key = tokens[0].lower()
        if key.startswith(":"):
            section = key
            if key == ":name" and len(tokens) > 1:
                name = tokens[1]
            continue
        if section == ":units":
            if key == "length":
                length_mult = float(numbers(lineno, tokens[1:], 1, "units length")[0])
                if length_mult <= 0:
                    raise fail(lineno, "units length must be positive")
            elif key == "angle":
                if len(tokens) < 2 or tokens[1].lower() not in ("deg", "rad"):
                    raise fail(lineno, "units angle must be 'deg' or 'rad'")
                angle_scale = np.pi / 180.0 if tokens[1].lower() == "deg" else 1.0
        elif section == ":root":
            if key == "order":
                root_order = [t.lower() for t in tokens[1:]]
            elif key == "axis":
                root_axis = tokens[1].upper() if len(tokens) > 1 else "XYZ"
            elif key == "position":
                root_pos = numbers(lineno, tokens[1:], 3, "root position")
            elif key == "orientation":
                root_ori_raw = numbers(lineno, tokens[1:], 3, "root orientation")
        elif section == ":bonedata":
            if key == "begin":
                bone = {"line": lineno}
            elif key == "end":
                if bone is None or "name" not in bone:
                    raise fail(lineno, "bone without a name")
                for needed in ("direction", "length"):
                    if needed not in bone:
                        raise fail(lineno, f"bone {bone['name']!r} has no {needed}")
                direction = bone["direction"]
                norm = np.linalg.norm(direction)
                bones[bone["name"]] = AsfBone(
                    bone["name"], direction / norm if norm > 0 else direction, bone["length"],
                    bone.get("axis", np.zeros(3)), bone.get("axis_order", "XYZ"), bone.get("dof", []),
                )
                bone = None
            elif bone is not None:
                if key == "name":
                    bone["name"] = tokens[1]
                elif key == "direction":
                    bone["direction"] = numbers(lineno, tokens[1:], 3, "bone direction")
                elif key == "length":
                    bone["length"] = float(numbers(lineno, tokens[1:], 1, "bone length")[0])
                elif key == "axis":
                    bone["axis"] = numbers(lineno, tokens[1:], 3, "bone axis")
                    bone["axis_order"] = tokens[4].upper() if len(tokens) > 4 else "XYZ"
                elif key == "dof":
                    dofs = [t.lower() for t in tokens[1:]]
                    bad = [d for d in dofs if d not in ("rx", "ry", "rz", "tx", "ty", "tz", "l")]
                    if bad:
                        raise fail(lineno, f"unknown dof {bad[0]!r}")
                    bone["dof"] = dofs
        elif section == ":hierarchy":
            if key == "begin":
                in_hierarchy = True
            elif key == "end":
                in_hierarchy = False
            elif in_hierarchy:
                children.setdefault(tokens[0], []).extend(tokens[1:])
    if not bones:
        raise InputFileError(path, "no :bonedata bones found (not an ASF file?)")
    for parent, kids in children.items():
        for n in [parent, *kids]:
            if n != "root" and n not in bones:
                raise InputFileError(path, f":hierarchy names bone {n!r} that is not in :bonedata")
    if "root" not in children:
        raise InputFileError(path, ":hierarchy has no 'root' line")
    for b in bones.values():
        b.axis = b.axis * angle_scale
    return AsfSkeleton(path, name, INCH_METRES / length_mult, angle_scale, root_order, root_axis,
                       root_pos, root_ori_raw * angle_scale, bones, children)


def read_amc(path: str | Path, skeleton: AsfSkeleton, max_frames: int | None = None) -> SourceMotion:
    """Parse an AMC motion against its ASF skeleton (fps: CMU's 120, the index may say otherwise)."""
    path = Path(path)
    lines = read_text(path).splitlines()
    widths = {n: len(b.dofs) for n, b in skeleton.bones.items()}
    widths["root"] = len(skeleton.root_order)
    frames: list[dict[str, np.ndarray]] = []
    current: dict[str, np.ndarray] | None = None
    for lineno, raw in enumerate(lines, start=1):
        tokens = raw.split()
        if not tokens or tokens[0].startswith(("#", ":")):
            continue
        if len(tokens) == 1 and tokens[0].isdigit():
            if max_frames is not None and len(frames) >= max_frames:
                current = None
                break
            current = {}
            frames.append(current)
            continue
        if current is None:
            raise InputFileError(path, f"line {lineno}: bone values before the first frame number")
        bone = tokens[0]
        if bone not in widths:
            raise InputFileError(path, f"line {lineno}: bone {bone!r} is not in {skeleton.path.name}")
        if len(tokens) - 1 != widths[bone]:
            raise InputFileError(path, f"line {lineno}: {bone} has {len(tokens) - 1} values, "
                                       f"{skeleton.path.name} gives it {widths[bone]} dofs")
        try:
            current[bone] = np.array([float(t) for t in tokens[1:]])
        except ValueError:
            raise InputFileError(path, f"line {lineno}: {bone} has a non-number") from None
    if max_frames is not None:
        frames = frames[:max_frames]
    if not frames:
        raise InputFileError(path, "no frames found (not an AMC file?)")
    if not frames[-1]:
        raise InputFileError(path, f"frame {len(frames)} is empty (truncated file?)")
    return _to_source_motion(path, skeleton, frames)


def asf_rest_pose(skeleton: AsfSkeleton) -> SourceMotion:
    """The skeleton in its rest pose (one frame, every dof zero)."""
    return _to_source_motion(skeleton.path, skeleton, [{}])


def _rotation_from_dofs(values: np.ndarray, dofs: list[str], angle_scale: float) -> np.ndarray:
    """(F, D) dof values -> (F, 3, 3), rotation dofs applied in the listed order."""
    out = np.broadcast_to(np.eye(3), (values.shape[0], 3, 3)).copy()
    for k, d in enumerate(dofs):
        if d in ("rx", "ry", "rz"):
            out = euler_to_matrix(values[:, k : k + 1] * angle_scale, d[1].upper()) @ out
    return out


def _to_source_motion(path: Path, asf: AsfSkeleton, frames: list[dict[str, np.ndarray]]) -> SourceMotion:
    n = len(frames)
    order: list[str] = []  # bones in depth-first order from the root (parents first)
    parent_of: dict[str, str] = {}
    stack = list(reversed(asf.children.get("root", [])))
    for c in asf.children.get("root", []):
        parent_of[c] = "root"
    while stack:
        b = stack.pop()
        order.append(b)
        for c in asf.children.get(b, []):
            parent_of[c] = b
        stack.extend(reversed(asf.children.get(b, [])))
    names = ["root"]
    parents = [-1]
    offsets = [np.zeros(3)]
    is_end = [False]
    local = [None]
    index = {"root": 0}

    def values(bone: str, width: int) -> np.ndarray:
        out = np.zeros((n, width))
        for f, frame in enumerate(frames):
            if bone in frame:
                out[f] = frame[bone]
        return out

    root_vals = values("root", len(asf.root_order))
    root_c = _fixed_axes_matrix(asf.root_orientation, asf.root_axis_order)
    root_m = _rotation_from_dofs(root_vals, asf.root_order, asf.angle_scale)
    local[0] = root_c @ root_m @ root_c.T
    root_pos = np.broadcast_to(asf.root_position, (n, 3)).copy()
    for k, d in enumerate(asf.root_order):
        if d in ("tx", "ty", "tz"):
            root_pos[:, "xyz".index(d[1])] += root_vals[:, k]
    for b in order:
        bone = asf.bones[b]
        p = parent_of[b]
        index[b] = len(names)
        names.append(b)
        parents.append(index[p])
        offsets.append(np.zeros(3) if p == "root" else asf.bones[p].direction * asf.bones[p].length)
        is_end.append(False)
        c = _fixed_axes_matrix(bone.axis, bone.axis_order)
        m = _rotation_from_dofs(values(b, len(bone.dofs)), bone.dofs, asf.angle_scale)
        local.append(c @ m @ c.T)
        if not asf.children.get(b):
            names.append(f"{b}_end")
            parents.append(index[b])
            offsets.append(bone.direction * bone.length)
            is_end.append(True)
            local.append(np.broadcast_to(np.eye(3), (n, 3, 3)))
    skeleton = SourceSkeleton(names, np.array(parents), np.stack(offsets), np.array(is_end))
    local_rot = np.stack([np.broadcast_to(r, (n, 3, 3)) for r in local], axis=1).copy()
    return SourceMotion(skeleton, local_rot, root_pos, 120.0, path, "amc", asf.unit_metres,
                        {"asf": str(asf.path)})
