"""BVH and ASF/AMC readers on tiny hand-written files with known answers; resampling; errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from prosip.errors import InputFileError
from prosip.motion.asf import read_amc, read_asf
from prosip.motion.augment import resample
from prosip.motion.bvh import read_bvh
from prosip.motion.load import load_motion
from prosip.motion.retarget import align_directions, twist_about
from prosip.rotations import euler_to_matrix, geodesic_angle, rot_x, rot_y, rot_z
from prosip.types import MotionClip

TINY_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
  JOINT Chest
  {
    OFFSET 0 10 0
    CHANNELS 3 Xrotation Yrotation Zrotation
    End Site
    {
      OFFSET 0 5 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.5
1 2 3 90 0 0 0 0 0
0 0 0 0 90 0 0 0 90
0 0 0 30 40 50 10 20 30
"""


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def test_tiny_bvh_parses_to_known_values(tmp_path: Path) -> None:
    motion = read_bvh(write(tmp_path, "tiny.bvh", TINY_BVH))
    assert motion.skeleton.names == ["Hips", "Chest", "Chest_end"]
    assert list(motion.skeleton.parents) == [-1, 0, 1]
    assert motion.skeleton.is_end.tolist() == [False, False, True]
    assert motion.fps == pytest.approx(2.0)
    assert len(motion) == 3
    pos = motion.global_positions()
    # frame 0: root at (1, 2, 3) turned 90° about z; the chest points along -x
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [-9, 2, 3], [-14, 2, 3]], atol=1e-9)
    # frame 1: root 90° about x (the second channel of Z X Y), chest 90° about z (third of X Y Z)
    np.testing.assert_allclose(pos[1], [[0, 0, 0], [0, 0, 10], [-5, 0, 10]], atol=1e-9)
    # frame 2: channel order composes first-listed outermost: Rz·Rx·Ry and Rx·Ry·Rz
    d = np.radians
    np.testing.assert_allclose(motion.local_rot[2, 0], rot_z(d(30)) @ rot_x(d(40)) @ rot_y(d(50)), atol=1e-12)
    np.testing.assert_allclose(motion.local_rot[2, 1], rot_x(d(10)) @ rot_y(d(20)) @ rot_z(d(30)), atol=1e-12)


@pytest.mark.parametrize(
    ("broken", "line", "words"),
    [
        (TINY_BVH.replace("OFFSET 0 10 0", "OFFSET 0 ten 0"), 8, "non-number"),
        (TINY_BVH.replace("CHANNELS 3 Xrotation", "CHANNELS 4 Xrotation"), 9, "says 4"),
        (TINY_BVH.replace("Zrotation Xrotation Yrotation", "Zrotation Xrotation Wrotation"), 5, "unknown channel"),
        (TINY_BVH.replace("0 0 0 0 90 0 0 0 90", "0 0 0 0 90 0 0 0"), 20, "8 values"),
        (TINY_BVH.replace("Frame Time: 0.5", "Frame Time: 0"), 18, "positive"),
        (TINY_BVH.replace("  JOINT Chest\n  {", "  JOINT Chest\n  ("), 7, "expected '{'"),
    ],
)
def test_malformed_bvh_names_file_and_line(tmp_path: Path, broken: str, line: int, words: str) -> None:
    path = write(tmp_path, "broken.bvh", broken)
    with pytest.raises(InputFileError) as err:
        read_bvh(path)
    message = str(err.value)
    assert "broken.bvh" in message and f"line {line}:" in message and words in message
    assert "\n" not in message


def test_truncated_bvh_is_reported(tmp_path: Path) -> None:
    path = write(tmp_path, "cut.bvh", TINY_BVH.rsplit("\n", 2)[0] + "\n")
    with pytest.raises(InputFileError, match=r"cut\.bvh: line \d+: header says 3 frames .*truncated"):
        read_bvh(path)
    assert len(read_bvh(path, max_frames=2)) == 2  # reading only the first frames still works


def test_not_a_bvh_and_unknown_rig(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="not a BVH file"):
        read_bvh(write(tmp_path, "x.bvh", "hello\n"))
    with pytest.raises(InputFileError, match="unknown skeleton"):
        load_motion(write(tmp_path, "tiny.bvh", TINY_BVH))
    with pytest.raises(InputFileError, match="unsupported motion file type"):
        load_motion(write(tmp_path, "x.txt", "x"))


TINY_ASF = """# tiny
:version 1.10
:name TINY
:units
  mass 1.0
  length 0.5
  angle rad
:root
   order TX TY TZ RX RY RZ
   axis XYZ
   position 0 0 0
   orientation 0 0 0
:bonedata
  begin
     id 1
     name a
     direction 1 0 0
     length 2
     axis 0 0 1.5707963267948966 XYZ
    dof rx
  end
  begin
     id 2
     name b
     direction 2 0 0
     length 1
     axis 0 0 0 XYZ
    dof rz ry
  end
:hierarchy
  begin
    root a
    a b
  end
"""

TINY_AMC = """:FULLY-SPECIFIED
:RADIANS
1
root 1 2 3 0 0 0
a 0.5
b 0.3 0.2
2
root 0 0 0 0 0 1.5707963267948966
a 0
b 0 0
"""


def test_tiny_asf_amc_units_axis_and_dof_order(tmp_path: Path) -> None:
    asf = read_asf(write(tmp_path, "tiny.asf", TINY_ASF))
    assert asf.unit_metres == pytest.approx(0.0254 / 0.5)  # inches × length multiplier
    np.testing.assert_allclose(asf.bones["b"].direction, [1, 0, 0], atol=1e-6)  # normalised
    motion = read_amc(write(tmp_path, "tiny_01.amc", TINY_AMC), asf)
    assert motion.skeleton.names == ["root", "a", "b", "b_end"]
    assert motion.unit_metres == pytest.approx(0.0508)
    pos = motion.global_positions()
    # bone a's axis frame is turned 90° about z, so its rx dof turns it about world y
    a_tip = rot_y(0.5) @ np.array([2.0, 0, 0])
    # bone b's dofs "rz ry" apply rz first: M = Ry(0.2)·Rz(0.3)
    b_tip = a_tip + rot_y(0.5) @ rot_y(0.2) @ rot_z(0.3) @ np.array([1.0, 0, 0])
    np.testing.assert_allclose(pos[0], [[1, 2, 3], [1, 2, 3], [1, 2, 3] + a_tip, [1, 2, 3] + b_tip], atol=1e-9)
    # frame 2: the root turned 90° about z carries the straight chain onto +y
    np.testing.assert_allclose(pos[1, 3], [0, 3, 0], atol=1e-9)


def test_amc_errors_name_file_and_line(tmp_path: Path) -> None:
    asf = read_asf(write(tmp_path, "tiny.asf", TINY_ASF))
    with pytest.raises(InputFileError, match=r"bad\.amc: line 6: b has 1 values, tiny\.asf gives it 2 dofs"):
        read_amc(write(tmp_path, "bad.amc", TINY_AMC.replace("b 0.3 0.2", "b 0.3")), asf)
    with pytest.raises(InputFileError, match=r"line 5: bone 'zz' is not in tiny\.asf"):
        read_amc(write(tmp_path, "bad.amc", TINY_AMC.replace("a 0.5", "zz 0.5")), asf)
    with pytest.raises(InputFileError, match="not in :bonedata"):
        read_asf(write(tmp_path, "bad.asf", TINY_ASF.replace("a b\n", "a c\n")))


def test_resample_halves_120_and_slerps_fractional_rates() -> None:
    n = 9
    angles = np.linspace(0.0, np.pi / 2, n)
    rot = np.repeat(rot_z(angles)[:, None], 24, axis=1)
    trans = np.stack([angles, np.zeros(n), np.zeros(n)], axis=1)
    half_rot = resample(MotionClip(name="x", local_rot=rot, trans=trans, fps=120.0), 60.0).local_rot
    assert len(half_rot) == 5  # ceil(9 / 2)
    np.testing.assert_allclose(half_rot, rot[::2], atol=1e-6)
    # 90 Hz -> 60 Hz: frames at 1.5-step positions; slerp keeps the constant angular rate exact
    at_60 = resample(MotionClip(name="x", local_rot=rot, trans=trans, fps=90.0), 60.0)
    r60, t60 = at_60.local_rot, at_60.trans
    step = (np.pi / 2) / (n - 1)
    expected = np.arange(len(r60)) * 1.5 * step
    np.testing.assert_allclose(geodesic_angle(r60[:, 3], np.eye(3)), expected, atol=1e-9)
    np.testing.assert_allclose(t60[:, 0], expected, atol=1e-12)


def test_alignment_and_twist_helpers() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        a, b = rng.normal(size=3), rng.normal(size=3)
        s = align_directions(a, b)
        np.testing.assert_allclose(s @ (a / np.linalg.norm(a)), b / np.linalg.norm(b), atol=1e-9)
        np.testing.assert_allclose(s @ s.T, np.eye(3), atol=1e-9)
    # opposite directions (a rig whose legs point up at rest): turn about the forward axis z
    flip = align_directions(np.array([0.0, -1.0, 0.0]), np.array([0.01, 1.0, 0.0]))
    assert flip[2, 2] == pytest.approx(1.0, abs=1e-3)
    # the twist of a rotation about x·y·z-composed axes is its x part when the axis is x
    local = euler_to_matrix(np.radians([[25.0, 10.0, 5.0]]), "XYZ")
    twist = twist_about(local, np.array([1.0, 0.0, 0.0]))
    axis_angle = np.degrees(geodesic_angle(twist, np.eye(3)))
    assert 20.0 < axis_angle[0] < 30.0
    assert abs(twist[0, 0, 0] - 1.0) < 1e-12  # a pure rotation about x


MIXAMO_NAMES = (
    "Hips", "LeftUpLeg", "RightUpLeg", "Spine", "LeftLeg", "RightLeg", "Spine1", "LeftFoot", "RightFoot",
    "Spine2", "LeftToeBase", "RightToeBase", "Neck", "LeftShoulder", "RightShoulder", "Head", "LeftArm",
    "RightArm", "LeftForeArm", "RightForeArm", "LeftHand", "RightHand", "LeftHandMiddle1", "RightHandMiddle1",
)  # fmt: skip


def _zyx_degrees(r: np.ndarray) -> np.ndarray:
    """Inverse of euler_to_matrix(·, "ZYX") (R = Rz·Ry·Rx), degrees."""
    y = -np.arcsin(np.clip(r[..., 2, 0], -1.0, 1.0))
    x = np.arctan2(r[..., 2, 1], r[..., 2, 2])
    z = np.arctan2(r[..., 1, 0], r[..., 0, 0])
    return np.degrees(np.stack([z, y, x], axis=-1))


def _write_mixamo_bvh(path: Path, local_rot: np.ndarray, trans: np.ndarray, fps: float) -> None:
    """A Mixamo-named BVH of an SMPL-24 motion on the built-in skeleton (cm, ZYX channels)."""
    from prosip.motion.builtin_offsets import REST_OFFSETS
    from prosip.skeleton import PARENTS

    lines = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
        pad = "  " * depth
        head = "ROOT" if j == 0 else "JOINT"
        offset = np.zeros(3) if j == 0 else REST_OFFSETS[j] * 100.0
        channels = "6 Xposition Yposition Zposition" if j == 0 else "3"
        lines.extend([f"{pad}{head} mixamorig:{MIXAMO_NAMES[j]}", f"{pad}{{",
                      f"{pad}  OFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}",
                      f"{pad}  CHANNELS {channels} Zrotation Yrotation Xrotation"])
        children = [c for c in range(24) if PARENTS[c] == j]
        for c in children:
            joint(c, depth + 1)
        if not children:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 5 0", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    joint(0, 0)
    order: list[int] = []

    def walk(j: int) -> None:
        order.append(j)
        for c in range(24):
            if PARENTS[c] == j:
                walk(c)

    walk(0)
    angles = _zyx_degrees(local_rot)
    lines += ["MOTION", f"Frames: {len(local_rot)}", f"Frame Time: {1.0 / fps:.8f}"]
    for f in range(len(local_rot)):
        values = list(trans[f] * 100.0)
        for j in order:
            values.extend(angles[f, j])
        lines.append(" ".join(f"{v:.8f}" for v in values))
    path.write_text("\n".join(lines) + "\n")


def test_mixamo_named_bvh_round_trips_an_smpl_motion(tmp_path: Path) -> None:
    """SMPL motion -> BVH with Mixamo names on the built-in skeleton -> load_motion: the same motion."""
    rng = np.random.default_rng(7)
    n = 40
    t = np.arange(n)[:, None] / 60.0
    freq, phase, amp = rng.uniform(0.5, 2.0, (24, 3)), rng.uniform(0, 6.3, (24, 3)), rng.uniform(0.1, 0.6, (24, 3))
    axis_angle = amp[None] * np.sin(2 * np.pi * freq[None] * t[..., None] + phase[None])
    axis_angle[:, [20, 21, 22, 23]] = 0.0  # wrists carry no forearm twist here (the elbow would take it)
    from prosip.rotations import axis_angle_to_matrix

    local = axis_angle_to_matrix(axis_angle)
    trans = np.stack([np.linspace(0, 1, n), 0.95 + 0.02 * np.sin(t[:, 0] * 6), np.linspace(0, 0.5, n)], axis=1)
    path = tmp_path / "mixamo.bvh"
    _write_mixamo_bvh(path, local, trans, 60.0)
    clip = load_motion(path, drop_rest_frame=False)
    assert clip.meta["rig"] == "mixamo" and len(clip) == n
    assert np.degrees(geodesic_angle(clip.local_rot, local)).max() < 1e-3
    shift = trans - clip.trans
    np.testing.assert_allclose(shift[:, [0, 2]], 0.0, atol=1e-6)
    np.testing.assert_allclose(shift[:, 1], shift[0, 1], atol=1e-6)  # only grounded (a constant lift)


def test_rest_frame_heuristic_without_an_index(tmp_path: Path) -> None:
    """No index.tsv: a converter's T-pose frame 0 (a jump to the zero pose) is detected and dropped."""
    from prosip.rotations import axis_angle_to_matrix

    n = 31
    t = np.arange(n)[:, None, None] / 60.0
    axis_angle = np.zeros((n, 24, 3))
    axis_angle[:, 16, 2] = -1.2 + 0.1 * np.sin(2 * np.pi * t[:, 0, 0])  # left arm down, swinging a little
    axis_angle[:, 4, 0] = 0.3
    local = axis_angle_to_matrix(axis_angle)
    local[0] = np.eye(3)  # the T-pose frame
    trans = np.tile([0.0, 0.95, 0.0], (n, 1))
    _write_mixamo_bvh(tmp_path / "rest.bvh", local, trans, 60.0)
    clip = load_motion(tmp_path / "rest.bvh")
    assert clip.meta["dropped_rest_frame"] and len(clip) == n - 1
    _write_mixamo_bvh(tmp_path / "plain.bvh", local[1:], trans[1:], 60.0)
    assert not load_motion(tmp_path / "plain.bvh").meta["dropped_rest_frame"]
