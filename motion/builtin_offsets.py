"""PROVISIONAL rest offsets of the built-in SMPL-24 skeleton (engineer B2's placeholder).

PROVISIONAL: rough standard adult proportions (about the SMPL mean male), NOT yet derived from the
CMU subject skeletons. Engineer B1 owns this file and replaces it with offsets measured from
../shared/data/cmu; keep the names REST_OFFSETS and REFERENCE_HEIGHT.

REST_OFFSETS[j] is joint j's position relative to its parent in the T-pose (zero pose), metres, frame
M (y up, facing +z, +x = body left); row 0 is the pelvis above the floor.
"""

from __future__ import annotations

import numpy as np

#: Standing height (floor to top of head) the offsets describe, metres.
REFERENCE_HEIGHT = 1.72

REST_OFFSETS = np.array(
    [
        [0.000, 0.930, 0.000],  # 0 pelvis (height above floor)
        [0.070, -0.090, 0.000],  # 1 left_hip
        [-0.070, -0.090, 0.000],  # 2 right_hip
        [0.000, 0.110, -0.020],  # 3 spine1
        [0.040, -0.380, 0.000],  # 4 left_knee
        [-0.040, -0.380, 0.000],  # 5 right_knee
        [0.000, 0.130, 0.000],  # 6 spine2
        [-0.010, -0.400, -0.040],  # 7 left_ankle
        [0.010, -0.400, -0.040],  # 8 right_ankle
        [0.000, 0.050, 0.020],  # 9 spine3
        [0.030, -0.060, 0.120],  # 10 left_foot
        [-0.030, -0.060, 0.120],  # 11 right_foot
        [0.000, 0.210, -0.030],  # 12 neck
        [0.080, 0.120, -0.010],  # 13 left_collar
        [-0.080, 0.120, -0.010],  # 14 right_collar
        [0.000, 0.090, 0.050],  # 15 head
        [0.120, 0.050, -0.010],  # 16 left_shoulder
        [-0.120, 0.050, -0.010],  # 17 right_shoulder
        [0.260, 0.000, -0.020],  # 18 left_elbow
        [-0.260, 0.000, -0.020],  # 19 right_elbow
        [0.250, 0.000, 0.000],  # 20 left_wrist
        [-0.250, 0.000, 0.000],  # 21 right_wrist
        [0.080, 0.000, 0.000],  # 22 left_hand
        [-0.080, 0.000, 0.000],  # 23 right_hand
    ]
)
