"""The one definition of the SMPL-24 skeleton, the six sensor sites and the frame convention.

Frame M (the SMPL/DIP model frame): right-handed, y up; in the SMPL zero pose (a T-pose) the body
faces +z and +x points to the body's left. Every bone frame equals M in the zero pose.
Sources: ../shared/notes/conventions.md §1-§3.
"""

from __future__ import annotations

import numpy as np

NUM_JOINTS = 24

JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee",
    "spine2", "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot",
    "neck", "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)  # fmt: skip

PARENTS: tuple[int, ...] = (-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21)

#: Joints the network predicts (DIP's SMPL_MAJOR_JOINTS); every parent is reduced or the root.
REDUCED_JOINTS: tuple[int, ...] = (1, 2, 3, 4, 5, 6, 9, 12, 13, 14, 15, 16, 17, 18, 19)
#: Joints whose rotation is not estimated (set to identity); with REDUCED they partition the 24.
IGNORED_JOINTS: tuple[int, ...] = (0, 7, 8, 10, 11, 20, 21, 22, 23)
LEAF_JOINTS: tuple[int, ...] = (7, 8, 12, 20, 21)
#: Hips and shoulders: the joints of the SIP error metric.
SIP_JOINTS: tuple[int, ...] = (1, 2, 16, 17)

#: Left/right counterpart of each joint (used for mirroring).
MIRROR_JOINTS: tuple[int, ...] = tuple(
    JOINT_NAMES.index(n.replace("left_", "@").replace("right_", "left_").replace("@", "right_"))
    for n in JOINT_NAMES
)

# --- the six sensor sites, canonical order (TransPose: larm, rarm, lleg, rleg, head, root) ---------
SENSOR_SITES: tuple[str, ...] = (
    "left_forearm", "right_forearm", "left_lower_leg", "right_lower_leg", "head", "pelvis",
)  # fmt: skip
NUM_SENSORS = 6
ROOT_SENSOR = 5
#: SMPL joint whose global rotation each sensor measures.
SENSOR_JOINTS: tuple[int, ...] = (18, 19, 4, 5, 15, 0)
#: SMPL vertex each sensor's synthetic acceleration is taken from (TransPose/PIP).
SENSOR_VERTICES: tuple[int, ...] = (1961, 5424, 1176, 4662, 411, 3021)
#: Left/right counterpart of each sensor slot.
MIRROR_SENSORS: tuple[int, ...] = (1, 0, 3, 2, 4, 5)

# --- frame convention and timing --------------------------------------------------------------
UP = np.array([0.0, 1.0, 0.0])
LEFT = np.array([1.0, 0.0, 0.0])
GRAVITY_M = np.array([0.0, -9.80665, 0.0])  # gravity vector in M (points down), m/s²
#: Reflection that mirrors the body left <-> right in M (x is body-left).
MIRROR_REFLECTION = np.diag([-1.0, 1.0, 1.0])

FPS = 60
WINDOW_PAST = 20
WINDOW_FUTURE = 5
WINDOW_LENGTH = WINDOW_PAST + 1 + WINDOW_FUTURE  # 26 frames; the output is read at index WINDOW_PAST


def site_index(name: str) -> int:
    """Canonical slot of a sensor site name (accepts a few common aliases)."""
    aliases = {
        "larm": "left_forearm", "rarm": "right_forearm", "lleg": "left_lower_leg",
        "rleg": "right_lower_leg", "root": "pelvis", "left_arm": "left_forearm",
        "right_arm": "right_forearm", "left_leg": "left_lower_leg", "right_leg": "right_lower_leg",
    }  # fmt: skip
    key = name.strip().lower().replace("-", "_")
    key = aliases.get(key, key)
    try:
        return SENSOR_SITES.index(key)
    except ValueError:
        raise ValueError(f"unknown body site {name!r} (expected one of {', '.join(SENSOR_SITES)})") from None
