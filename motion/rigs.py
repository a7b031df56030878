"""Joint-mapping tables: how each source rig's joints drive the 24 SMPL joints, plus auto-detection.

A table row per SMPL joint names
  * ``drive`` – the source joint whose *global* rotation becomes the SMPL joint's global rotation
    (after the rest-pose alignment in prosip.motion.retarget),
  * ``at`` – the source joint that sits where the SMPL joint sits (rest-pose bone directions are
    measured between the ``at`` joints of an SMPL joint and of its child); defaults to ``drive``,
  * ``twist`` – optionally a child of ``drive`` whose local twist about the bone's axis is added
    to the SMPL joint. Used for the elbows: rigs converted from CMU keep the forearm's pronation in
    the wrist/hand joint (conventions §6.6), but the forearm sensor near the wrist turns with it,
    and SMPL's elbow joint is the one that carries forearm twist.

CMU-derived rigs put the twist in a joint of its own: ``cmu_asf``/``cmu_amc2bvh`` have ``lwrist``
(dof ``ry`` only = twist about the forearm), so the elbow is *driven* by ``lwrist``;
``cmu_mb2_renamed``, ``daz`` and ``iclone_cc`` keep it in the hand, so the elbow takes the hand's twist.

Tables: cmu_asf, cmu_amc2bvh, cmu_mb2_renamed, daz, makehuman (49_04: Daz skeleton, MakeHuman names;
family "daz"), iclone_cc — the rigs of ../shared/data/cmu —, hdm05_asf, bandai and reactidle — the
other datasets of ../shared/data —, and mixamo and cmu_max (no sample; synthetic tests).
To add a rig (see docs/MOTION_IMPORT.md, Mixamo is the worked example): add a RigMap with its 24
rows and the metres per translation unit, and register it in RIGS. Detection needs every
``drive``/``at``/``twist`` name to be present in the file (names compare case-insensitively, with
any ``prefix:`` dropped).
"""

from __future__ import annotations

from dataclasses import dataclass

from prosip.errors import InputFileError
from prosip.skeleton import JOINT_NAMES

CMU_UNIT_METRES = 0.0254 / 0.45  # CMU's ASF ":units length 0.45" (inches × 0.45), 0.056444 m


@dataclass(frozen=True, slots=True)
class JointMap:
    drive: str
    at: str | None = None
    twist: str | None = None

    @property
    def location(self) -> str:
        return self.at or self.drive


@dataclass(frozen=True, slots=True)
class RigMap:
    name: str
    description: str
    joints: tuple[JointMap, ...]  # 24 rows in SMPL order
    translation_metres: float | None  # metres per file unit of the root translation; None: the file says
    formats: tuple[str, ...] = ("bvh",)
    #: True for motion already retargeted onto a character of another size (iClone's ~2 m CC body):
    #: the root path is scaled by (built-in leg length / the rig's leg length) so feet stay grounded.
    translation_to_body: bool = False
    #: the rig label a dataset index may use for this table ("daz" for the MakeHuman-named variant)
    family: str = ""
    #: True when the rig's zero pose *is* its T-pose by construction (motion retargeted onto it by
    #: matching T-poses, as cgspeed's Daz-friendly files): SMPL zero pose = the rig's zero pose, no
    #: per-bone direction alignment (Daz's slightly bent elbows and knees at rest are not copied).
    zero_pose_is_tpose: bool = False
    #: The rig's T-pose as local rotations, for rigs whose zero pose is not a human pose (bandai: every
    #: bone along X): rows of (joint, Euler order, degrees). The retarget rebases the motion onto this
    #: pose first (prosip.motion.retarget.rebase), so what the rig's joint frames mean about the bone's
    #: roll comes from a real body pose, not from the zero rotations.
    reference_pose: tuple[tuple[str, str, tuple[float, float, float]], ...] = ()

    def __post_init__(self) -> None:
        if len(self.joints) != len(JOINT_NAMES):
            raise ValueError(f"rig {self.name}: {len(self.joints)} rows, expected {len(JOINT_NAMES)}")

    def names(self) -> set[str]:
        out: set[str] = set()
        for row in self.joints:
            out.update(n for n in (row.drive, row.at, row.twist) if n)
        return out


def _table(rows: dict[str, tuple]) -> tuple[JointMap, ...]:
    missing = [n for n in JOINT_NAMES if n not in rows]
    if missing:
        raise ValueError(f"mapping misses SMPL joints {missing}")
    return tuple(JointMap(*rows[n]) for n in JOINT_NAMES)


def _cmu_rows(root: str) -> dict[str, tuple]:
    """CMU bone names (ASF and cgspeed's amc2bvh): a joint named after a bone sits at the bone's start."""
    rows: dict[str, tuple] = {
        "pelvis": (root,), "spine1": ("lowerback",), "spine2": ("upperback",), "spine3": ("thorax",),
        "neck": ("lowerneck",), "head": ("head",),
    }  # fmt: skip
    for side, s in (("left", "l"), ("right", "r")):
        rows |= {
            f"{side}_hip": (f"{s}femur",), f"{side}_knee": (f"{s}tibia",), f"{side}_ankle": (f"{s}foot",),
            f"{side}_foot": (f"{s}toes",), f"{side}_collar": (f"{s}clavicle",),
            f"{side}_shoulder": (f"{s}humerus",),
            # the elbow is driven by the distal forearm bone (lwrist: the twist dof) from the elbow on
            f"{side}_elbow": (f"{s}wrist", f"{s}radius"), f"{side}_wrist": (f"{s}hand",),
            f"{side}_hand": (f"{s}fingers",),
        }  # fmt: skip
    return rows


def _mb2_renamed_rows() -> dict[str, tuple]:
    rows: dict[str, tuple] = {
        "pelvis": ("hip",), "spine1": ("lowerback",), "spine2": ("abdomen",), "spine3": ("chest",),
        "neck": ("neck",), "head": ("head",),
    }  # fmt: skip
    for side, s in (("left", "l"), ("right", "r")):
        rows |= {
            f"{side}_hip": (f"{s}hip",), f"{side}_knee": (f"{s}knee",), f"{side}_ankle": (f"{s}foot",),
            f"{side}_foot": (f"{side}toebase",), f"{side}_collar": (f"{s}collar",),
            f"{side}_shoulder": (f"{s}shoulder",), f"{side}_elbow": (f"{s}elbow", None, f"{s}hand"),
            f"{side}_wrist": (f"{s}hand",), f"{side}_hand": (f"{side}handindex1",),
        }  # fmt: skip
    return rows


def _daz_rows() -> dict[str, tuple]:
    # Daz has two spine bones: abdomen (waist) and chest; SMPL spine2 and spine3 both follow chest.
    rows: dict[str, tuple] = {
        "pelvis": ("hip",), "spine1": ("abdomen",), "spine2": ("chest",), "spine3": ("chest",),
        "neck": ("neck",), "head": ("head",),
    }  # fmt: skip
    for side, s in (("left", "l"), ("right", "r")):
        rows |= {
            f"{side}_hip": (f"{s}Thigh",), f"{side}_knee": (f"{s}Shin",), f"{side}_ankle": (f"{s}Foot",),
            # no toe joint: the SMPL foot sits at the foot's end site and follows the foot
            f"{side}_foot": (f"{s}Foot", f"{s}Foot_end"), f"{side}_collar": (f"{s}Collar",),
            f"{side}_shoulder": (f"{s}Shldr",), f"{side}_elbow": (f"{s}ForeArm", None, f"{s}Hand"),
            f"{side}_wrist": (f"{s}Hand",), f"{side}_hand": (f"{s}Mid1",),
        }  # fmt: skip
    return rows


def _makehuman_rows() -> dict[str, tuple]:
    """The Daz-friendly skeleton with MakeHuman-style names (49_04: lhip lknee ..., toe3-1.l)."""
    rows: dict[str, tuple] = {
        "pelvis": ("hip",), "spine1": ("abdomen",), "spine2": ("chest",), "spine3": ("chest",),
        "neck": ("neck",), "head": ("head",),
    }  # fmt: skip
    for side, s in (("left", "l"), ("right", "r")):
        rows |= {
            f"{side}_hip": (f"{s}hip",), f"{side}_knee": (f"{s}knee",), f"{side}_ankle": (f"{s}foot",),
            f"{side}_foot": (f"{s}foot", f"toe3-1.{s}"), f"{side}_collar": (f"{s}collar",),
            f"{side}_shoulder": (f"{s}shoulder",), f"{side}_elbow": (f"{s}elbow", None, f"{s}hand"),
            f"{side}_wrist": (f"{s}hand",), f"{side}_hand": (f"finger3-1.{s}",),
        }  # fmt: skip
    return rows


def _iclone_rows() -> dict[str, tuple]:
    p = "CC_Base_"
    rows: dict[str, tuple] = {
        # CC's Waist->Spine01 bone is 5 cm long and leans 40° forward in a standing body; SMPL spine1
        # spans Waist->Spine02 instead (driven by Spine01, direction fixed by the retarget's bend
        # correction) and spine2/spine3 both follow Spine02, so the spine locals stay small.
        "pelvis": (p + "Pelvis",), "spine1": (p + "Spine01", p + "Waist"), "spine2": (p + "Spine02",),
        "spine3": (p + "Spine02",), "neck": (p + "NeckTwist01",), "head": (p + "Head",),
    }  # fmt: skip
    for side, s in (("left", "L"), ("right", "R")):
        q = f"{p}{s}_"
        rows |= {
            f"{side}_hip": (q + "Thigh",), f"{side}_knee": (q + "Calf",), f"{side}_ankle": (q + "Foot",),
            f"{side}_foot": (q + "ToeBase",), f"{side}_collar": (q + "Clavicle",),
            f"{side}_shoulder": (q + "Upperarm",), f"{side}_elbow": (q + "Forearm", None, q + "Hand"),
            f"{side}_wrist": (q + "Hand",), f"{side}_hand": (q + "Mid1",),
        }  # fmt: skip
    return rows


def _mixamo_rows() -> dict[str, tuple]:
    """Adobe Mixamo (``mixamorig:`` prefix dropped by the name matching). No sample in the CMU data:
    tested with a synthetic file written with these names (tests/test_motion_import.py)."""
    rows: dict[str, tuple] = {
        "pelvis": ("Hips",), "spine1": ("Spine",), "spine2": ("Spine1",), "spine3": ("Spine2",),
        "neck": ("Neck",), "head": ("Head",),
    }  # fmt: skip
    for side, s in (("left", "Left"), ("right", "Right")):
        rows |= {
            f"{side}_hip": (f"{s}UpLeg",), f"{side}_knee": (f"{s}Leg",), f"{side}_ankle": (f"{s}Foot",),
            f"{side}_foot": (f"{s}ToeBase",), f"{side}_collar": (f"{s}Shoulder",),
            f"{side}_shoulder": (f"{s}Arm",), f"{side}_elbow": (f"{s}ForeArm", None, f"{s}Hand"),
            f"{side}_wrist": (f"{s}Hand",), f"{side}_hand": (f"{s}HandMiddle1",),
        }  # fmt: skip
    return rows


def _cmu_max_rows() -> dict[str, tuple]:
    """cgspeed's "3ds Max-friendly" CMU conversion: CMU's bones under Biped-like names.

    The joint named after a body part sits where the CMU bone of that part starts (LeftHip = lfemur,
    LeftKnee = ltibia, LeftShoulder = lhumerus, LeftElbow = lradius, LeftWrist = lwrist = the forearm's
    twist dof), so the table is cmu_asf's with the names changed.
    """
    rows: dict[str, tuple] = {
        "pelvis": ("Hips",), "spine1": ("lowerback",), "spine2": ("Chest",), "spine3": ("Chest2",),
        "neck": ("lowerneck",), "head": ("Head",),
    }  # fmt: skip
    for side, s, c in (("left", "Left", "L"), ("right", "Right", "R")):
        rows |= {
            f"{side}_hip": (f"{s}Hip",), f"{side}_knee": (f"{s}Knee",), f"{side}_ankle": (f"{s}Ankle",),
            f"{side}_foot": (f"{s}Toe",), f"{side}_collar": (f"{s}Collar",),
            f"{side}_shoulder": (f"{s}Shoulder",), f"{side}_elbow": (f"{s}Wrist", f"{s}Elbow"),
            f"{side}_wrist": (f"{c.lower()}hand",), f"{side}_hand": (f"{c}Fingers",),
        }  # fmt: skip
    return rows


def _bandai_rows() -> dict[str, tuple]:
    """Bandai Namco Research's rig: one spine bone and a chest, no fingers (hand = the hand's end)."""
    rows: dict[str, tuple] = {
        "pelvis": ("Hips",), "spine1": ("Spine",), "spine2": ("Chest",), "spine3": ("Chest",),
        "neck": ("Neck",), "head": ("Head",),
    }  # fmt: skip
    for side, s in (("left", "L"), ("right", "R")):
        rows |= {
            f"{side}_hip": (f"UpperLeg_{s}",), f"{side}_knee": (f"LowerLeg_{s}",), f"{side}_ankle": (f"Foot_{s}",),
            f"{side}_foot": (f"Toes_{s}",), f"{side}_collar": (f"Shoulder_{s}",),
            f"{side}_shoulder": (f"UpperArm_{s}",), f"{side}_elbow": (f"LowerArm_{s}", None, f"Hand_{s}"),
            f"{side}_wrist": (f"Hand_{s}",), f"{side}_hand": (f"Hand_{s}", f"Hand_{s}_end"),
        }  # fmt: skip
    return rows


#: bandai's T-pose in its own channels (Z, X, Y order, degrees). Every bandai bone lies along its
#: parent's local ±X, and the joint frames' roll is baked into the motion: a standing frame has
#: Hips at Zrot ≈ +90°. Rotating Hips by Z 90 stands the spine up, Spine by X 90 turns the chest's
#: frame to face forward (the spine bones' Y axis points forward, the hips' Z axis does), the shoulders
#: by (∓90, 0, -90) turn the arms out along ±X and the thighs by Z 180 (left) / Z 180 Y 180 (right)
#: point the legs down; everything else keeps its parent's frame (feet and toes then continue the
#: shin: the retarget's direction alignment bends them forward without changing their roll). Derived
#: from the standing first frames of the dataset-1 "normal" clips: each of these angles is within 5°
#: of what minimal bone swings from those frames to a T-pose give (docs/MOTION_IMPORT.md).
BANDAI_TPOSE: tuple[tuple[str, str, tuple[float, float, float]], ...] = (
    ("Hips", "ZXY", (90.0, 0.0, 0.0)),
    ("Spine", "ZXY", (0.0, 90.0, 0.0)),
    ("Shoulder_L", "ZXY", (-90.0, 0.0, -90.0)),
    ("Shoulder_R", "ZXY", (90.0, 0.0, -90.0)),
    ("UpperLeg_L", "ZXY", (180.0, 0.0, 0.0)),
    ("UpperLeg_R", "ZXY", (180.0, 0.0, 180.0)),
)


def _reactidle_rows() -> dict[str, tuple]:
    """ReActIdle's Rigify-metarig names: no hands or toes; the forearm's end site is the wrist."""
    rows: dict[str, tuple] = {
        "pelvis": ("pelvis",), "spine1": ("spine",), "spine2": ("spine.001",), "spine3": ("spine.001",),
        "neck": ("neck",), "head": ("face",),
    }  # fmt: skip
    for side, s in (("left", "L"), ("right", "R")):
        rows |= {
            f"{side}_hip": (f"thigh.{s}",), f"{side}_knee": (f"shin.{s}",), f"{side}_ankle": (f"foot.{s}",),
            f"{side}_foot": (f"foot.{s}", f"foot.{s}_end"), f"{side}_collar": (f"shoulder.{s}",),
            f"{side}_shoulder": (f"upper_arm.{s}",), f"{side}_elbow": (f"forearm.{s}",),
            f"{side}_wrist": (f"forearm.{s}", f"forearm.{s}_end"), f"{side}_hand": (f"forearm.{s}", f"forearm.{s}_end"),
        }  # fmt: skip
    return rows


RIGS: dict[str, RigMap] = {
    "cmu_asf": RigMap("cmu_asf", "CMU ASF/AMC (per-subject skeleton, CMU bone names)",
                      _table(_cmu_rows("root")), None, ("amc",)),
    "cmu_amc2bvh": RigMap("cmu_amc2bvh", "CMU bone names in BVH (amc2bvh), CMU units",
                          _table(_cmu_rows("hip")), CMU_UNIT_METRES),
    "cmu_mb2_renamed": RigMap("cmu_mb2_renamed", "MotionBuilder-style CMU skeleton, renamed joints",
                              _table(_mb2_renamed_rows()), CMU_UNIT_METRES),
    "daz": RigMap("daz", "Daz-friendly CMU conversion (hip abdomen chest lShldr lForeArm ...), cm",
                  _table(_daz_rows()), 0.01, zero_pose_is_tpose=True),
    "makehuman": RigMap("makehuman", "the Daz-friendly skeleton with MakeHuman names (lhip lknee toe3-1.l), cm",
                        _table(_makehuman_rows()), 0.01, zero_pose_is_tpose=True,
                        family="daz"),
    "mixamo": RigMap("mixamo", "Adobe Mixamo (mixamorig:Hips ... LeftUpLeg LeftForeArm), cm",
                     _table(_mixamo_rows()), 0.01),
    "iclone_cc": RigMap("iclone_cc", "Reallusion iClone CC_Base rig, cm", _table(_iclone_rows()), 0.01,
                        translation_to_body=True),
    "cmu_max": RigMap("cmu_max", "CMU's 3ds Max-friendly BVH conversion (Hips LHipJoint LeftHip ... Chest2), CMU units",
                      _table(_cmu_max_rows()), CMU_UNIT_METRES),
    "hdm05_asf": RigMap("hdm05_asf", "HDM05 ASF/AMC (Vicon BodyBuilder: CMU's bone names and units)",
                        _table(_cmu_rows("root")), None, ("amc",)),
    "bandai": RigMap("bandai", "Bandai Namco Research rig (Hips Spine Chest UpperArm_L ... Toes_R), cm, bones along X",
                     _table(_bandai_rows()), 0.01, reference_pose=BANDAI_TPOSE),
    "reactidle": RigMap("reactidle", "ReActIdle (Rigify metarig names: pelvis spine.001 upper_arm.L ... foot.R), m",
                        _table(_reactidle_rows()), 1.0),
}


def normalize_name(name: str) -> str:
    """Case-insensitive joint name without a namespace prefix ("mixamorig:Hips" -> "hips")."""
    return name.rsplit(":", 1)[-1].strip().lower()


def detect_rig(names: list[str], fmt: str, path: object = "") -> RigMap:
    """The rig whose every mapped joint is present (the most specific one if several are)."""
    have = {normalize_name(n) for n in names}
    candidates = [r for r in RIGS.values() if fmt in r.formats]
    matching = [r for r in candidates if {normalize_name(n) for n in r.names()} <= have]
    if matching:
        return max(matching, key=lambda r: len(r.names()))
    if not candidates:
        raise InputFileError(path, f"no rig mapping for format {fmt!r}")
    nearest = min(candidates, key=lambda r: len({normalize_name(n) for n in r.names()} - have))
    missing = sorted({normalize_name(n) for n in nearest.names()} - have)
    raise InputFileError(
        path, f"unknown skeleton: no rig table matches its joint names (nearest {nearest.name!r} "
              f"lacks {', '.join(missing[:6])}{' ...' if len(missing) > 6 else ''}); "
              "see docs/MOTION_IMPORT.md to add a rig",
    )


def get_rig(name: str) -> RigMap:
    try:
        return RIGS[name]
    except KeyError:
        raise InputFileError(name, f"unknown rig (known: {', '.join(RIGS)})") from None


def resolve_rig(name: str, names: list[str], fmt: str, path: object = "") -> RigMap:
    """The table for a rig label (as an index gives it) that fits the file's joint names.

    A label names a family: "daz" covers the Daz-friendly skeleton and its MakeHuman-named variant.
    """
    family = [r for r in RIGS.values() if name in (r.name, r.family)]
    if not family:
        get_rig(name)  # raises: unknown rig
    have = {normalize_name(n) for n in names}
    for rig in sorted(family, key=lambda r: r.name != name):
        if {normalize_name(n) for n in rig.names()} <= have:
            return rig
    try:
        detected = detect_rig(names, fmt, path).name
        hint = f"; its joint names match rig {detected!r} (leave the rig unset to detect it)"
    except InputFileError:
        hint = ""
    missing = sorted({normalize_name(n) for n in RIGS[name].names()} - have) if name in RIGS else []
    raise InputFileError(path, f"rig {name!r} does not fit this skeleton (no {', '.join(missing[:4])}){hint}")
