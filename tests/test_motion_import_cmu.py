"""The importers on real CMU files, one trial per rig: detection, units, facing, left/right, 60 Hz."""

from __future__ import annotations

import dataclasses
import shutil
from pathlib import Path

import numpy as np
import pytest

from prosip.errors import InputFileError
from prosip.features import local_to_global
from prosip.motion.asf import read_amc, read_asf
from prosip.motion.builtin_offsets import REFERENCE_HEIGHT, REST_OFFSETS, derive_rest_offsets
from prosip.motion.bvh import read_bvh
from prosip.motion.load import load_cmu_index, load_motion
from prosip.motion.retarget import MAIN_CHILD, retarget
from prosip.motion.rigs import detect_rig, normalize_name
from prosip.rotations import geodesic_angle
from prosip.skeleton import JOINT_NAMES, MIRROR_JOINTS, PARENTS
from prosip.tools.render_clip import joint_positions
from prosip.tools.render_clip import main as render_main

#: one trial per rig; each travels forward except the jump (16_01)
TRIALS = {
    "cmu_asf": "02/02_01.amc",  # walk
    "cmu_amc2bvh": "16/16_01.bvh",  # jump
    "cmu_mb2_renamed": "102/102_01.bvh",  # run, wide right turn
    "daz": "05/05_01.bvh",  # walk
    "iclone_cc": "06/06_02.bvh",  # basketball, forward dribble
    "makehuman": "49/49_04.bvh",  # run, leap (a Daz-labelled file with MakeHuman joint names)
}
SENSOR_BONES = (18, 19, 4, 5, 15)  # forearms, lower legs, head (conventions §2)


@pytest.fixture(scope="module")
def index(cmu_dir: Path) -> dict[str, dict]:
    return {row["file"]: row for row in load_cmu_index(cmu_dir)}


@pytest.fixture(scope="module")
def clips(cmu_dir: Path) -> dict:
    return {rig: load_motion(cmu_dir / rel) for rig, rel in TRIALS.items()}


def _source(cmu_dir: Path, rel: str, index: dict):
    path = cmu_dir / rel
    if path.suffix == ".amc":
        return read_amc(path, read_asf(index[rel]["skeleton_path"]))
    return read_bvh(path)


def test_index_is_parsed_with_true_rates(index: dict) -> None:
    assert len(index) == 149
    assert {row["rig"] for row in index.values()} == {"cmu_asf", "cmu_amc2bvh", "cmu_mb2_renamed", "daz", "iclone_cc"}
    assert index["16/16_01.bvh"]["fps"] == 120.0 and "corrected" in index["16/16_01.bvh"]["header_fix"]
    assert index["60/60_01.bvh"]["fps"] == 60.0
    assert index["05/05_01.bvh"]["first_frame_is_rest_pose"] is True
    assert index["02/02_01.amc"]["skeleton_path"].name == "02.asf"


@pytest.mark.parametrize("rig", list(TRIALS))
def test_each_rig_loads_detected_at_60hz(rig: str, clips: dict, index: dict) -> None:
    clip = clips[rig]
    row = index[TRIALS[rig]]
    assert clip.meta["rig"] == rig  # detected from the joint names alone
    assert row["rig"] == rig or (rig == "makehuman" and row["rig"] == "daz")
    assert clip.fps == 60.0 and clip.meta["source_fps"] == row["fps"]
    real = row["frames"] - clip.meta["dropped_blend_frames"]  # the index does not count the rest frame
    assert clip.meta["dropped_blend_frames"] == (4 if rig in ("daz", "makehuman") else 0)
    expected = int(np.floor((real - 1) / row["fps"] * 60 + 1e-6)) + 1
    assert len(clip) == expected
    rot = clip.local_rot
    assert rot.shape == (len(clip), 24, 3, 3) and np.isfinite(rot).all()
    np.testing.assert_allclose(rot @ np.swapaxes(rot, -1, -2), np.broadcast_to(np.eye(3), rot.shape), atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(rot), 1.0, atol=1e-9)
    assert 0.8 < np.median(clip.trans[:, 1]) < 1.2  # pelvis height, metres
    _, pos = joint_positions(clip)
    bones = np.linalg.norm(pos[:, 1:] - pos[:, list(PARENTS[1:])], axis=-1)
    np.testing.assert_allclose(bones, np.broadcast_to(bones[0], bones.shape), atol=1e-9)
    feet = pos[:, [7, 8, 10, 11], 1].min(axis=1)
    assert abs(np.percentile(feet, 5)) < 0.02  # grounded


@pytest.mark.parametrize("rig", list(TRIALS))
def test_smpl_bones_point_where_the_rig_bones_point(rig: str, cmu_dir: Path, index: dict) -> None:
    """The retarget's core promise, on the rig's own forward kinematics (no resampling)."""
    source = _source(cmu_dir, TRIALS[rig], index)
    source.local_rot, source.root_pos = source.local_rot[:200], source.root_pos[:200]
    table = detect_rig(source.skeleton.names, source.fmt)
    if table.zero_pose_is_tpose:
        table = dataclasses.replace(table, zero_pose_is_tpose=False)  # the geometric mapping, for this check
    result = retarget(source, table, REST_OFFSETS, 0.01)
    lookup = {normalize_name(n): i for i, n in enumerate(source.skeleton.names)}
    src_pos = source.global_positions() @ result.facing.T
    glob = result.local_rot.copy()
    for j in range(1, 24):
        glob[:, j] = glob[:, PARENTS[j]] @ result.local_rot[:, j]
    checked = 0
    for j, c in enumerate(MAIN_CHILD):
        if j == 0 or c is None:
            continue
        a, b = lookup[normalize_name(table.joints[j].location)], lookup[normalize_name(table.joints[c].location)]
        src_dir = src_pos[:, b] - src_pos[:, a]
        if np.linalg.norm(src_dir[0]) < 1e-6:
            continue  # Daz's spine2 and spine3 share a joint
        smpl_dir = glob[:, j] @ REST_OFFSETS[c]
        cos = np.sum(smpl_dir * src_dir, -1) / np.linalg.norm(smpl_dir, axis=-1) / np.linalg.norm(src_dir, axis=-1)
        assert cos.min() > 0.9999, f"{rig}: {JOINT_NAMES[j]} -> {JOINT_NAMES[c]}"
        checked += 1
    assert checked >= 17
    # left is left: the rig's left hip lies on +x of the retargeted pelvis frame
    hips = [lookup[normalize_name(table.joints[j].location)] for j in (1, 2)]
    left = src_pos[:, hips[0]] - src_pos[:, hips[1]]
    body_left = np.einsum("nji,nj->ni", result.local_rot[:, 0], left)
    assert (body_left[:, 0] > 0.7 * np.linalg.norm(left, axis=-1)).all()


@pytest.mark.parametrize("rig", list(TRIALS))
def test_body_faces_where_it_goes_and_toes_point_forward(rig: str, clips: dict) -> None:
    clip = clips[rig]
    glob, pos = joint_positions(clip)
    heading = glob[:, 0] @ np.array([0.0, 0.0, 1.0])
    step = 15  # 0.25 s
    move = clip.trans[step:] - clip.trans[:-step]
    move[:, 1] = 0.0
    dist = np.linalg.norm(move, axis=-1)
    moving = dist > 0.05
    if rig != "cmu_amc2bvh":  # 16_01 jumps on the spot
        assert moving.sum() > 0.5 * len(move)
        along = np.sum(move[moving] * heading[:-step][moving], -1) / dist[moving]
        assert np.average(along, weights=dist[moving]) > 0.85
    toes = pos[:, [10, 11]] - pos[:, [7, 8]]
    toes[..., 1] = 0.0
    toes_along = np.sum(toes * heading[:, None], -1) / np.linalg.norm(toes, axis=-1)
    assert np.median(toes_along) > 0.8  # (a runner's trailing foot may point back for a moment)


def test_daz_zero_pose_is_the_smpl_zero_pose(cmu_dir: Path) -> None:
    """Daz files were retargeted by matching T-poses: their all-zero rest frame is the SMPL zero pose."""
    rest = load_motion(cmu_dir / "05/05_01.bvh", drop_rest_frame=False, max_frames=3).local_rot[0, 1:]
    assert np.degrees(geodesic_angle(rest, np.eye(3))).max() < 5.0  # the file's rest frame is not exactly zero


@pytest.mark.parametrize(("rig", "rel"), [("daz", "05/05_01.bvh"), ("cmu_mb2_renamed", "102/102_01.bvh")])
def test_rest_frame_is_dropped_and_is_a_t_pose(rig: str, rel: str, cmu_dir: Path, index: dict) -> None:
    kept = load_motion(cmu_dir / rel, drop_rest_frame=False, max_frames=41)
    dropped = load_motion(cmu_dir / rel, max_frames=41)
    assert dropped.meta["dropped_rest_frame"] and not kept.meta["dropped_rest_frame"]
    blend = dropped.meta["dropped_blend_frames"]
    assert blend == (4 if rig == "daz" else 0)  # Daz eases in from its rest frame over four frames
    assert len(kept) == 21 and len(dropped) == int(np.floor((40 - blend - 1) / 2)) + 1  # 120 Hz -> 60 Hz
    again = load_motion(cmu_dir / rel, max_frames=12)
    np.testing.assert_allclose(dropped.local_rot[0], again.local_rot[0], atol=1e-6)
    # the converter's rest frame is a T-pose: forearms and lower legs within 12° of the SMPL zero pose
    # (root heading removed); the head within 25° (mb2's converter tilts the neck chain by 16°)
    rest = kept.local_rot[:1].copy()
    rest[:, 0] = np.eye(3)
    glob, _ = joint_positions(type(kept)(name="rest", local_rot=rest, trans=np.zeros((1, 3))))
    angles = np.degrees(np.arccos(np.clip((np.trace(glob[0, list(SENSOR_BONES)], axis1=-2, axis2=-1) - 1) / 2, -1, 1)))
    assert angles[:4].max() < 12.0 and angles[4] < 25.0, angles


def test_index_rate_beats_a_wrong_header(cmu_dir: Path, tmp_path: Path) -> None:
    """A copy whose header says 30 fps, with an index row saying 120 (like 16_01's original file)."""
    (tmp_path / "16").mkdir()
    text = (cmu_dir / "16/16_01.bvh").read_text().replace("Frame Time: 0.008333", "Frame Time: 0.033333")
    (tmp_path / "16/16_01.bvh").write_text(text)
    header = (cmu_dir / "index.tsv").read_text().splitlines()[0]
    row = next(line for line in (cmu_dir / "index.tsv").read_text().splitlines() if line.startswith("16/16_01.bvh"))
    (tmp_path / "index.tsv").write_text(header + "\n" + row + "\n")
    clip = load_motion(tmp_path / "16/16_01.bvh")
    assert clip.meta["header_fps"] == pytest.approx(30.0, rel=1e-3) and clip.meta["source_fps"] == 120.0
    assert len(clip) == 161  # 322 frames at 120 Hz
    assert len(load_motion(tmp_path / "16/16_01.bvh", fps=60)) == 322  # an explicit rate wins
    shutil.copy(cmu_dir / "16/16_01.bvh", tmp_path / "alone.bvh")  # no index: the header's rate
    assert load_motion(tmp_path / "alone.bvh").meta["source_fps"] == pytest.approx(120.0, rel=1e-3)


def test_amc_finds_its_asf_and_explicit_skeleton(cmu_dir: Path, tmp_path: Path) -> None:
    shutil.copy(cmu_dir / "07/07_01.amc", tmp_path / "07_01.amc")
    shutil.copy(cmu_dir / "07/07.asf", tmp_path / "07.asf")
    clip = load_motion(tmp_path / "07_01.amc", max_frames=20)  # no index: the subject's ASF next to it
    assert clip.meta["rig"] == "cmu_asf" and len(clip) == 10
    clip2 = load_motion(tmp_path / "07_01.amc", skeleton=cmu_dir / "07/07.asf", max_frames=20)
    np.testing.assert_allclose(clip.local_rot, clip2.local_rot, atol=1e-6)


def test_builtin_offsets_are_the_cmu_derivation(cmu_dir: Path) -> None:
    offsets, height, used = derive_rest_offsets(cmu_dir)
    assert len(used) == 11
    np.testing.assert_allclose(REST_OFFSETS, offsets, atol=6e-5)
    assert pytest.approx(height, abs=6e-5) == REFERENCE_HEIGHT
    mirrored = REST_OFFSETS[list(MIRROR_JOINTS)] * [-1.0, 1.0, 1.0]
    np.testing.assert_allclose(REST_OFFSETS[1:], mirrored[1:], atol=1e-12)  # symmetric
    assert 1.5 < REFERENCE_HEIGHT < 1.9 and 0.85 < REST_OFFSETS[0, 1] < 1.05
    rest = np.zeros((24, 3))
    rest[0] = REST_OFFSETS[0]
    for j in range(1, 24):
        rest[j] = rest[PARENTS[j]] + REST_OFFSETS[j]
    assert abs(rest[[10, 11], 1]).max() < 0.02  # toes on the floor
    assert rest[16, 0] > 0.1 and rest[22, 0] > 0.7  # left arm along +x in the T-pose


def test_render_cli_writes_png(cmu_dir: Path, tmp_path: Path) -> None:
    out = tmp_path / "r.png"
    assert render_main([str(cmu_dir / "16/16_01.bvh"), "-o", str(out), "--frames", "0", "100"]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert render_main([str(cmu_dir / "16/16_01.bvh"), "-o", str(out), "--frames", "9999"]) == 2
    assert render_main([str(tmp_path / "missing.bvh"), "-o", str(out)]) == 2


def test_index_rig_label_is_a_family(cmu_dir: Path) -> None:
    """49_04 is labelled daz in the index but uses MakeHuman names; the label still loads it."""
    clip = load_motion(cmu_dir / "49/49_04.bvh", rig="daz", max_frames=21)
    assert clip.meta["rig"] == "makehuman"
    with pytest.raises(InputFileError, match=r"rig 'iclone_cc' does not fit .*match rig 'makehuman'"):
        load_motion(cmu_dir / "49/49_04.bvh", rig="iclone_cc", max_frames=21)
    with pytest.raises(InputFileError, match="unknown rig"):
        load_motion(cmu_dir / "49/49_04.bvh", rig="nope", max_frames=21)


def test_retarget_onto_other_rest_offsets(cmu_dir: Path) -> None:
    """Retargeting onto another T-pose (e.g. an SMPL body's) keeps every bone pointing the same way."""
    other = REST_OFFSETS.copy()
    other[4] = [0.03, -0.38, 0.01]  # knees 4.5° outward, as in SMPL's own T-pose
    other[5] = [-0.03, -0.38, 0.01]
    base = load_motion(cmu_dir / "02/02_01.amc", max_frames=61)
    moved = load_motion(cmu_dir / "02/02_01.amc", max_frames=61, rest_offsets=other)
    g0 = local_to_global(base.local_rot)
    g1 = local_to_global(moved.local_rot)
    for j, c in ((1, 4), (2, 5)):  # thigh directions agree although the rest directions differ
        d0, d1 = g0[:, j] @ REST_OFFSETS[c], g1[:, j] @ other[c]
        cos = np.sum(d0 * d1, -1) / np.linalg.norm(d0, axis=-1) / np.linalg.norm(d1, axis=-1)
        assert cos.min() > 0.9999
    assert np.degrees(geodesic_angle(g0[:, 1], g1[:, 1])).mean() > 2.0  # but the rotations differ
