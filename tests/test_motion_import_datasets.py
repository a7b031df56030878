"""The datasets beside CMU (bandai, HDM05, ReActIdle), compressed motion files and the cmu_max rig."""

from __future__ import annotations

import bz2
import csv
import gzip
import lzma
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import SHARED_DIR

from prosip.motion.load import load_motion
from prosip.motion.prepare import main as prepare_main
from prosip.rotations import axis_angle_to_matrix, geodesic_angle
from prosip.skeleton import JOINT_NAMES, PARENTS

DATA = SHARED_DIR / "data"


def _joint(name: str) -> int:
    return JOINT_NAMES.index(name)


def _positions(clip) -> np.ndarray:
    from prosip.motion.body import builtin_body

    return builtin_body().forward(clip.local_rot, clip.trans)[1]


def _assert_stands_like_a_person(clip, frame: int = 0) -> None:
    """Upright, left on the body's left, feet on the floor, hands below the shoulders."""
    pos = _positions(clip)[frame]
    assert pos[_joint("head"), 1] - pos[_joint("pelvis"), 1] > 0.4
    assert min(pos[_joint("left_foot"), 1], pos[_joint("right_foot"), 1]) < 0.12
    assert pos[_joint("left_knee"), 1] < pos[_joint("left_hip"), 1] - 0.3
    for side in ("left", "right"):
        assert pos[_joint(f"{side}_wrist"), 1] < pos[_joint(f"{side}_shoulder"), 1] - 0.2
    # the body's left (+x of its own root frame) is where its left hip is
    root = clip.local_rot[frame, 0]
    left_in_body = root.T @ (pos[_joint("left_hip")] - pos[_joint("right_hip")])
    assert left_in_body[0] > 0.1


def test_compressed_files_read_exactly_like_plain_ones(tmp_path: Path, cmu_dir: Path) -> None:
    plain = cmu_dir / "05" / "05_01.bvh"
    reference = load_motion(plain, max_frames=60)
    data = plain.read_bytes()
    for suffix, compress in ((".xz", lzma.compress), (".gz", gzip.compress), (".bz2", bz2.compress)):
        path = tmp_path / f"05_01.bvh{suffix}"
        path.write_bytes(compress(data))
        clip = load_motion(path, max_frames=60, drop_rest_frame=reference.meta["dropped_rest_frame"],
                           fps=reference.meta["source_fps"])
        assert clip.name == "05_01" and clip.meta["rig"] == reference.meta["rig"]
        np.testing.assert_allclose(clip.local_rot, reference.local_rot, atol=1e-9)
    broken = tmp_path / "broken.bvh.xz"
    broken.write_bytes(lzma.compress(data)[:200])
    from prosip.errors import InputFileError

    with pytest.raises(InputFileError, match="broken.bvh.xz: cannot decompress"):
        load_motion(broken)


# --- cmu_max: no file of it is in ../shared/data, so the test writes one from the rig's description ----
#: SMPL joint -> cmu_max joint at the same place; the rig also has LHipJoint/RHipJoint (pelvis -> hip),
#: Neck (half-way up the neck), LeftWrist/RightWrist (half-way along the forearm) and the thumbs.
_CMU_MAX = {
    "pelvis": "Hips", "left_hip": "LeftHip", "right_hip": "RightHip", "spine1": "lowerback",
    "left_knee": "LeftKnee", "right_knee": "RightKnee", "spine2": "Chest", "left_ankle": "LeftAnkle",
    "right_ankle": "RightAnkle", "spine3": "Chest2", "left_foot": "LeftToe", "right_foot": "RightToe",
    "neck": "lowerneck", "left_collar": "LeftCollar", "right_collar": "RightCollar", "head": "Head",
    "left_shoulder": "LeftShoulder", "right_shoulder": "RightShoulder", "left_elbow": "LeftElbow",
    "right_elbow": "RightElbow", "left_wrist": "lhand", "right_wrist": "rhand", "left_hand": "LFingers",
    "right_hand": "RFingers",
}  # fmt: skip


def _write_cmu_max_bvh(path: Path, local: np.ndarray, trans: np.ndarray) -> None:
    """An SMPL-24 motion on the built-in skeleton under cmu_max names, CMU units, ZYX channels."""
    from prosip.motion.builtin_offsets import REST_OFFSETS
    from prosip.motion.rigs import CMU_UNIT_METRES

    unit = 1.0 / CMU_UNIT_METRES
    nodes: list[tuple[str, int, np.ndarray, int | None]] = []  # name, parent node, offset, SMPL joint

    def add(name: str, parent: int, offset: np.ndarray, smpl: int | None) -> int:
        nodes.append((name, parent, offset * unit, smpl))
        return len(nodes) - 1

    def build(j: int, node: int) -> None:
        for c in (c for c in range(24) if PARENTS[c] == j):
            name, offset = JOINT_NAMES[c], REST_OFFSETS[c]
            if name.endswith("_hip"):
                hip = add(("LHipJoint", "RHipJoint")[name.startswith("right")], node, offset, None)
                build(c, add(_CMU_MAX[name], hip, np.zeros(3), c))
            elif name == "head":
                mid = add("Neck", node, offset / 2, None)
                build(c, add("Head", mid, offset / 2, c))
            elif name.endswith("_wrist"):
                side = "Left" if name.startswith("left") else "Right"
                mid = add(f"{side}Wrist", node, offset / 2, None)
                hand = add(_CMU_MAX[name], mid, offset / 2, c)
                add(f"{side[0]}Thumb", hand, np.array([0.0, -0.02, 0.03]) * (1 if side == "Left" else -1), None)
                build(c, hand)
            else:
                build(c, add(_CMU_MAX[name], node, offset, c))

    build(0, add("Hips", -1, np.zeros(3), 0))
    children = {k: [c for c, n in enumerate(nodes) if n[1] == k] for k in range(len(nodes))}
    lines = ["HIERARCHY"]

    def emit(k: int, depth: int) -> None:
        pad = "  " * depth
        name, _, offset, _ = nodes[k]
        channels = "6 Xposition Yposition Zposition Zrotation Yrotation Xrotation" if k == 0 else \
            "3 Zrotation Yrotation Xrotation"
        lines.extend([f"{pad}{'ROOT' if k == 0 else 'JOINT'} {name}", f"{pad}{{",
                      f"{pad}  OFFSET {offset[0]:.6f} {offset[1]:.6f} {offset[2]:.6f}", f"{pad}  CHANNELS {channels}"])
        for c in children[k]:
            emit(c, depth + 1)
        if not children[k]:
            lines.extend([f"{pad}  End Site", f"{pad}  {{", f"{pad}    OFFSET 0 1 0", f"{pad}  }}"])
        lines.append(f"{pad}}}")

    order: list[int] = []

    def walk(k: int) -> None:
        order.append(k)
        for c in children[k]:
            walk(c)

    emit(0, 0)
    walk(0)
    from prosip.rotations import matrix_to_euler

    lines += ["MOTION", f"Frames: {len(local)}", f"Frame Time: {1.0 / 120:.8f}"]
    for f in range(len(local)):
        values = list(trans[f] * unit)
        for k in order:
            smpl = nodes[k][3]
            rot = local[f, smpl] if smpl is not None else np.eye(3)
            values.extend(np.degrees(matrix_to_euler(rot, "ZYX")))
        lines.append(" ".join(f"{v:.8f}" for v in values))
    path.write_text("\n".join(lines) + "\n")


def test_cmu_max_rig_is_detected_and_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    n = 48
    t = np.arange(n)[:, None, None] / 120.0
    axis_angle = rng.uniform(0.1, 0.5, (1, 24, 3)) * np.sin(2 * np.pi * rng.uniform(0.5, 2, (1, 24, 3)) * t
                                                            + rng.uniform(0, 6.3, (1, 24, 3)))
    axis_angle[:, [10, 11, 20, 21, 22, 23]] = 0.0  # toes, wrists and hands: their twist would move to the elbow
    local = axis_angle_to_matrix(axis_angle)
    trans = np.stack([np.linspace(0, 1, n), np.full(n, 0.95), np.zeros(n)], axis=1)
    path = tmp_path / "86_01.bvh"
    _write_cmu_max_bvh(path, local, trans)
    clip = load_motion(path, drop_rest_frame=False, fps=120)
    assert clip.meta["rig"] == "cmu_max" and len(clip) == n // 2  # 120 -> 60 Hz
    keep = [j for j in range(24) if j not in (10, 11, 20, 21, 22, 23)]
    err = np.degrees(geodesic_angle(clip.local_rot[:, keep], local[::2][:, keep]))
    assert err.max() < 1e-3


# --- the three shared datasets ---------------------------------------------------------------------
def test_bandai_rig_rebases_onto_its_tpose_and_stands_up() -> None:
    path = DATA / "bandai" / "dataset-1" / "dataset-1_bow_normal_001.bvh.xz"
    clip = load_motion(path)
    assert clip.meta["rig"] == "bandai" and clip.meta["source_fps"] == pytest.approx(30.0, abs=1e-3)
    assert len(clip) == 2 * 138 - 1  # 138 frames at 30 fps -> 60 Hz, same duration
    _assert_stands_like_a_person(clip)
    # the hips' position channels carry the root (they replace the OFFSET): pelvis about 0.9-1 m up
    assert 0.8 < clip.trans[0, 1] < 1.1
    # the reference T-pose is a T-pose: FK of the rig with it has arms along ±x and legs down
    from prosip.motion.bvh import read_bvh
    from prosip.motion.retarget import rebase
    from prosip.motion.rigs import RIGS

    source = read_bvh(path, max_frames=1)
    rest = rebase(source, RIGS["bandai"].reference_pose).skeleton.rest_positions()
    names = source.skeleton.names
    arm = rest[names.index("Hand_L")] - rest[names.index("UpperArm_L")]
    leg = rest[names.index("Foot_R")] - rest[names.index("UpperLeg_R")]
    spine = rest[names.index("Head")] - rest[names.index("Hips")]
    assert arm[0] > 0.99 * np.linalg.norm(arm) and -leg[1] > 0.99 * np.linalg.norm(leg)
    assert spine[1] > 0.99 * np.linalg.norm(spine)


def test_bandai_walk_moves_forward_through_the_room() -> None:
    clip = load_motion(DATA / "bandai" / "dataset-2" / "dataset-2_walk_normal_001.bvh.xz")
    travelled = np.linalg.norm(clip.trans[-1, [0, 2]] - clip.trans[0, [0, 2]])
    seconds = len(clip) / 60.0
    assert 0.6 < travelled / seconds < 2.0  # a walking speed, m/s
    _assert_stands_like_a_person(clip)


def test_reactidle_mixed_channels_and_24_fps() -> None:
    clip = load_motion(DATA / "reactidle" / "genuine" / "002_genuine.bvh.xz", max_frames=240)
    assert clip.meta["rig"] == "reactidle" and clip.meta["source_fps"] == pytest.approx(24.0, abs=1e-3)
    assert len(clip) == int(np.floor(239 / 24 * 60 + 1e-6)) + 1
    _assert_stands_like_a_person(clip)
    # resampled with rotation interpolation: consecutive 60 Hz frames stay close (idle motion)
    step = np.degrees(geodesic_angle(clip.local_rot[1:], clip.local_rot[:-1])).max()
    assert step < 10.0


def test_hdm05_amc_reads_with_its_actor_skeleton() -> None:
    clip = load_motion(DATA / "hdm05" / "bd" / "HDM_bd_squat1Reps_001_120.amc.xz", rig="hdm05_asf")
    assert clip.meta["rig"] == "hdm05_asf" and clip.meta["source_fps"] == 120.0
    pos = _positions(clip)
    knee_bend = np.degrees(geodesic_angle(clip.local_rot[:, _joint("left_knee")], np.eye(3)))
    assert knee_bend.max() > 60.0  # the squat
    assert pos[0, _joint("head"), 1] > 1.3


def _copy_dataset(src: Path, dst: Path, keep: list[str], rig: str | None = None) -> None:
    with (src / "index.tsv").open(newline="") as f:
        reader = csv.DictReader(f, delimiter="\t")
        fields = reader.fieldnames
        rows = [r for r in reader if r["file"] in keep]
    for row in rows:
        (dst / row["file"]).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(src / row["file"], dst / row["file"])
        if row["skeleton"]:
            shutil.copy(src / Path(row["file"]).parent / row["skeleton"], dst / Path(row["file"]).parent)
        if rig is not None:
            row["rig"] = rig
    with (dst / "index.tsv").open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields, delimiter="\t")
        writer.writeheader()
        writer.writerows(rows)


def test_prepare_splits_each_dataset_and_says_which_rig(tmp_path: Path, capsys) -> None:
    from prosip.motion.cache import load_sequences

    hdm = tmp_path / "hdm05"
    _copy_dataset(DATA / "hdm05", hdm, ["bd/HDM_bd_hopBothLegs1hops_001_120.amc.xz",
                                         "mm/HDM_mm_hopBothLegs1hops_031_120.amc.xz"])
    assert prepare_main([str(hdm), "-o", str(tmp_path / "h.npz"), "--jobs", "1", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "hdm05_asf (index): 2 file(s)" in printed
    splits = {s.subject: s.meta["split"] for s in load_sequences(tmp_path / "h.npz")}
    assert splits == {"bd": "train", "mm": "val"}
    assert all(s.name.startswith("hdm05/") for s in load_sequences(tmp_path / "h.npz"))

    bandai = tmp_path / "bandai"
    _copy_dataset(DATA / "bandai", bandai, ["dataset-1/dataset-1_bye_normal_001.bvh.xz",
                                            "dataset-1/dataset-1_bye_old_001.bvh.xz"], rig="someone's label")
    assert prepare_main([str(bandai), "-o", str(tmp_path / "b.npz"), "--jobs", "1", "--no-progress",
                         "--still", "--crouch"]) == 0
    printed = capsys.readouterr().out
    assert "bandai (detected from the joint names): 2 file(s)" in printed
    seqs = load_sequences(tmp_path / "b.npz")
    assert {s.name: s.meta["split"] for s in seqs} == {
        "bandai/dataset-1/dataset-1_bye_normal_001": "train",
        "bandai/dataset-1/dataset-1_bye_normal_001+still": "train",
        "bandai/dataset-1/dataset-1_bye_normal_001+crouch": "train",
        "bandai/dataset-1/dataset-1_bye_old_001": "val"}  # a held-out style; no still or crouch copy outside train


def test_still_segments_hold_a_tpose_then_a_rest_stance_then_ease_into_the_motion() -> None:
    from prosip.motion.augment import STANCE_ARMS_DOWN_DEG, tpose_height, with_still_segments
    from prosip.motion.body import builtin_body
    from prosip.motion.imu import synthesize
    from prosip.skeleton import JOINT_NAMES

    clip = load_motion(DATA / "bandai" / "dataset-1" / "dataset-1_bye_normal_001.bvh.xz")
    still = with_still_segments(clip, np.random.default_rng(0))
    info = still.meta["still_segments"]
    hold, lead, pause_at, pause = info["tpose_frames"], info["lead_in_frames"], info["pause_at"], info["pause_frames"]
    stance_at, stance_len = info["stance_at"], info["stance_frames"]
    assert len(still) == len(clip) + lead + pause
    assert hold < stance_at < stance_at + stance_len < lead
    # the T-pose: every joint but the root at identity, upright, the clip's heading
    np.testing.assert_allclose(still.local_rot[:hold, 1:], np.broadcast_to(np.eye(3), (hold, 23, 3, 3)), atol=1e-12)
    assert still.local_rot[0, 0, 1, 1] == pytest.approx(1.0)
    assert still.trans[0, 1] == pytest.approx(tpose_height())
    # the rest stance: held, legs and spine as in the T-pose, both upper arms lowered within the drawn range
    stance = still.local_rot[stance_at : stance_at + stance_len]
    np.testing.assert_allclose(stance, np.broadcast_to(stance[0], stance.shape), atol=1e-12)
    arms = {"left_shoulder", "right_shoulder", "left_elbow", "right_elbow"}
    others = [j for j, name in enumerate(JOINT_NAMES) if j > 0 and name not in arms]
    np.testing.assert_allclose(stance[0, others], np.broadcast_to(np.eye(3), (len(others), 3, 3)), atol=1e-12)
    for side in ("left", "right"):
        upper_arm_down = np.degrees(geodesic_angle(stance[0, JOINT_NAMES.index(f"{side}_shoulder")], np.eye(3)))
        assert STANCE_ARMS_DOWN_DEG[0] - 9.0 < upper_arm_down < 95.0
    # the ease ends next to the clip's first frame
    jump_in = np.degrees(geodesic_angle(still.local_rot[lead - 1], clip.local_rot[0])).max()
    assert jump_in < 15.0
    seq = synthesize(still, builtin_body(), None)
    # still segments are still: no acceleration inside them (away from their edges' finite differences)
    assert np.abs(seq.acc[5 : hold - 5]).max() < 1e-9
    assert np.abs(seq.acc[stance_at + 5 : stance_at + stance_len - 5]).max() < 1e-9
    assert np.abs(seq.acc[pause_at + 5 : pause_at + pause - 5]).max() < 1e-9


def test_render_draws_the_source_rig_above_its_retarget(tmp_path: Path, capsys) -> None:
    from prosip.tools.render_clip import main as render_main

    out = tmp_path / "bow.png"
    path = DATA / "bandai" / "dataset-1" / "dataset-1_bow_normal_001.bvh.xz"
    assert render_main([str(path), "--source", "-o", str(out), "--frames", "0", "90"]) == 0
    assert out.stat().st_size > 10_000 and "wrote" in capsys.readouterr().out
