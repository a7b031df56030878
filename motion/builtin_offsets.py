"""Rest joint offsets of the built-in (licence-free) SMPL-24 skeleton, measured from the CMU subjects.

REST_OFFSETS[j] is joint j's position relative to its parent in the T-pose (the SMPL zero pose),
metres, frame M (y up, facing +z, +x = body left); row 0 is the pelvis position above the floor
(x = z = 0). REFERENCE_HEIGHT is the standing height (floor to top of head) they describe;
prosip.motion.body.builtin_body(height) scales them.

How they were derived (derive_rest_offsets, re-run with ``python -m prosip.motion.builtin_offsets``):

1. Every distinct ASF skeleton in ../shared/data/cmu (12 files, 11 distinct: unk_charleston1/2 are
   the same skeleton; 09 and 49 are the same person calibrated twice and both count) is put in its
   rest pose (all dofs zero) and converted to metres with its own :units.
2. Each SMPL joint takes the position of the CMU joint that the cmu_asf retarget table
   (prosip.motion.rigs) places there — e.g. left_hip = start of lfemur, left_knee = start of
   ltibia, left_elbow = start of lradius, left_wrist = start of lhand, neck = start of lowerneck —
   except spine1, put halfway up the lowerback bone (CMU's lowerback starts at the root, which
   would give SMPL a zero-length pelvis→spine1 bone). CMU's rest pose spreads the legs by 20°;
   each leg is first turned about its hip so that hip→knee points straight down (what the mb2
   converter's T-pose frame does), making the zero pose a T-pose with straight legs. Arms are
   horizontal in the CMU rest pose already. The floor is the lowest joint (the toes). CMU has
   no separate collar point: its clavicles start at the top of the thorax, so the SMPL collars
   sit on the midline at the neck's base.
3. The stature H of each subject is estimated by a least-squares fit of its knee, hip and shoulder
   heights to the anthropometric ratios 0.285 H, 0.530 H and 0.818 H (Drillis & Contini, as
   tabulated in Winter, *Biomechanics and Motor Control of Human Movement*); the CMU head-bone tip
   then lies at 0.97–0.99 H, which is where the crown should be.
4. Each subject's joint positions are divided by its H, averaged over the subjects, symmetrised
   (left = mean of left and mirrored right, midline joints at x = 0), and multiplied by the mean
   stature, which is REFERENCE_HEIGHT.
5. Offsets are child − parent positions; the pelvis row is its height above the floor.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np

from prosip.skeleton import JOINT_NAMES, MIRROR_JOINTS, NUM_JOINTS, PARENTS

#: Drillis & Contini segment-height ratios (fraction of stature) used to estimate each subject's height.
STATURE_RATIOS = {"knee": 0.285, "hip": 0.530, "shoulder": 0.818}

#: Standing height (floor to top of head) the offsets describe, metres (mean CMU subject stature).
REFERENCE_HEIGHT = 1.6636

REST_OFFSETS = np.array(
    [
        [0.0000, 0.9651, 0.0000],  # 0 pelvis (height above floor)
        [0.0902, -0.1004, 0.0427],  # 1 left_hip
        [-0.0902, -0.1004, 0.0427],  # 2 right_hip
        [0.0000, 0.0584, -0.0038],  # 3 spine1
        [0.0000, -0.4022, 0.0000],  # 4 left_knee
        [0.0000, -0.4022, 0.0000],  # 5 right_knee
        [0.0000, 0.0584, -0.0038],  # 6 spine2
        [0.0000, -0.4292, 0.0000],  # 7 left_ankle
        [0.0000, -0.4292, 0.0000],  # 8 right_ankle
        [0.0000, 0.1171, -0.0017],  # 9 spine3
        [0.0000, -0.0286, 0.1122],  # 10 left_foot
        [0.0000, -0.0286, 0.1122],  # 11 right_foot
        [0.0000, 0.1179, 0.0016],  # 12 neck
        [0.0000, 0.1179, 0.0016],  # 13 left_collar
        [0.0000, 0.1179, 0.0016],  # 14 right_collar
        [0.0000, 0.1894, -0.0096],  # 15 head
        [0.1851, 0.0589, -0.0035],  # 16 left_shoulder
        [-0.1851, 0.0589, -0.0035],  # 17 right_shoulder
        [0.2920, 0.0000, 0.0000],  # 18 left_elbow
        [-0.2920, 0.0000, 0.0000],  # 19 right_elbow
        [0.2805, 0.0000, 0.0000],  # 20 left_wrist
        [-0.2805, 0.0000, 0.0000],  # 21 right_wrist
        [0.0364, 0.0000, 0.0000],  # 22 left_hand
        [-0.0364, 0.0000, 0.0000],  # 23 right_hand
    ]
)  # as printed by derive_rest_offsets (tests check they still agree)


def _asf_joint_positions(asf_path: Path) -> tuple[np.ndarray, float]:
    """SMPL-24 joint positions (metres, floor at y = 0) of one ASF skeleton and its estimated stature."""
    from prosip.motion.asf import asf_rest_pose, read_asf
    from prosip.motion.retarget import minimal_rotation
    from prosip.motion.rigs import RIGS

    asf = read_asf(asf_path)
    motion = asf_rest_pose(asf)
    skeleton = motion.skeleton
    rest = skeleton.rest_positions() * asf.unit_metres
    # CMU's rest pose has the legs 20° apart; stand them straight (as the mb2 converter's T-pose
    # does) by turning each femur's subtree about the hip so that hip -> knee points straight down.
    for side in "lr":
        hip, knee = skeleton.index(f"{side}femur"), skeleton.index(f"{side}tibia")
        turn = minimal_rotation(rest[knee] - rest[hip], np.array([0.0, -1.0, 0.0]))
        subtree = [j for j in range(len(skeleton.names)) if _descends(skeleton.parents, j, hip)]
        rest[subtree] = (rest[subtree] - rest[hip]) @ turn.T + rest[hip]
    rest[:, 1] -= rest[:, 1].min()
    rig = RIGS["cmu_asf"]
    joints = np.stack([rest[skeleton.index(row.location)] for row in rig.joints])
    spine1 = JOINT_NAMES.index("spine1")
    joints[spine1] = 0.5 * (rest[skeleton.index("lowerback")] + rest[skeleton.index("upperback")])

    def height(name: str) -> float:
        return 0.5 * (joints[JOINT_NAMES.index(f"left_{name}"), 1] + joints[JOINT_NAMES.index(f"right_{name}"), 1])

    h = np.array([height(n) for n in STATURE_RATIOS])
    r = np.array(list(STATURE_RATIOS.values()))
    return joints, float(h @ r / (r @ r))


def _descends(parents: np.ndarray, joint: int, ancestor: int) -> bool:
    while joint > ancestor:
        joint = int(parents[joint])
    return joint == ancestor


def _skeleton_key(path: Path) -> str:
    """Content of the :bonedata section, so identical skeletons under two names count once."""
    text = path.read_text(encoding="utf-8", errors="replace")
    body = text[text.find(":bonedata") :]
    return hashlib.sha1(" ".join(body.split()).encode()).hexdigest()


def derive_rest_offsets(cmu_dir: str | Path) -> tuple[np.ndarray, float, list[str]]:
    """Re-derive (REST_OFFSETS, REFERENCE_HEIGHT, skeletons used) from a CMU folder's ASF files."""
    seen: dict[str, Path] = {}
    for path in sorted(Path(cmu_dir).glob("*/*.asf")):
        seen.setdefault(_skeleton_key(path), path)
    if not seen:
        raise FileNotFoundError(f"no ASF skeletons under {cmu_dir}")
    normalised, statures = [], []
    for path in seen.values():
        joints, stature = _asf_joint_positions(path)
        normalised.append(joints / stature)
        statures.append(stature)
    mean = np.mean(normalised, axis=0)
    mirrored = mean[list(MIRROR_JOINTS)] * np.array([-1.0, 1.0, 1.0])
    sym = 0.5 * (mean + mirrored)
    sym[[j for j in range(NUM_JOINTS) if MIRROR_JOINTS[j] == j], 0] = 0.0
    height = float(np.mean(statures))
    positions = sym * height
    offsets = np.empty_like(positions)
    offsets[0] = [0.0, positions[0, 1], 0.0]
    for j in range(1, NUM_JOINTS):
        offsets[j] = positions[j] - positions[PARENTS[j]]
    return offsets, height, [p.name for p in seen.values()]


def format_constants(offsets: np.ndarray, height: float) -> str:
    """Python source of the two constants, as committed above."""
    lines = [f"REFERENCE_HEIGHT = {height:.4f}", "", "REST_OFFSETS = np.array(", "    ["]
    for j, (x, y, z) in enumerate(offsets):
        note = " (height above floor)" if j == 0 else ""
        lines.append(f"        [{x:.4f}, {y:.4f}, {z:.4f}],  # {j} {JOINT_NAMES[j]}{note}")
    lines += ["    ]", ")"]
    return "\n".join(lines)


if __name__ == "__main__":
    import sys

    default = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "cmu"
    folder = Path(sys.argv[1]) if len(sys.argv) > 1 else default
    offs, ref_height, used = derive_rest_offsets(folder)
    print(f"# from {len(used)} skeletons: {', '.join(used)}")
    print(format_constants(offs, ref_height).replace("-0.0000", "0.0000"))
