"""The model's input and output conventions (numpy), shared by training, evaluation and the daemon.

Input layouts (conventions §4; the chosen one is recorded in every checkpoint and ONNX contract):
  * ``prosip60`` (default, the paper's X ∈ R^{5×(9+3)}): for each non-root slot i = 0..4, the
    root-relative orientation R̃_i = R_5ᵀ R_i (9, row-major) then the root-relative acceleration
    ã_i = R_5ᵀ (a_i − a_5) / s (3). The root's own global orientation is not an input: the output
    root rotation comes from the pelvis sensor.
  * ``transpose72``: [ã_0 … ã_4, R_5ᵀ a_5 / s] (18) then [R̃_0 … R̃_4, R_5] (54), as TransPose.
The acceleration scale s is 30 m/s² for both (TransPose: accelerations lie within about ±30 m/s²).

Output: the 15 reduced joints as root-relative *global* rotations, 3×3 (conventions §5).
"""

from __future__ import annotations

import numpy as np

from prosip.skeleton import IGNORED_JOINTS, NUM_JOINTS, PARENTS, REDUCED_JOINTS, ROOT_SENSOR

ACC_SCALE = 30.0
LAYOUTS: dict[str, int] = {"prosip60": 60, "transpose72": 72}
DEFAULT_LAYOUT = "prosip60"


def num_features(layout: str) -> int:
    try:
        return LAYOUTS[layout]
    except KeyError:
        raise ValueError(f"unknown input layout {layout!r} (expected one of {', '.join(LAYOUTS)})") from None


def normalize_imu(ori: np.ndarray, acc: np.ndarray, layout: str = DEFAULT_LAYOUT,
                  acc_scale: float = ACC_SCALE) -> np.ndarray:
    """Calibrated readings (…, 6, 3, 3) and (…, 6, 3) -> network input (…, F), float32."""
    num_features(layout)
    ori = np.asarray(ori, dtype=np.float32)
    acc = np.asarray(acc, dtype=np.float32)
    root = ori[..., ROOT_SENSOR, :, :]
    root_t = np.swapaxes(root, -1, -2)
    rel_ori = root_t[..., None, :, :] @ ori[..., :ROOT_SENSOR, :, :]  # (…, 5, 3, 3)
    rel_acc = (acc[..., :ROOT_SENSOR, :] - acc[..., ROOT_SENSOR : ROOT_SENSOR + 1, :])
    rel_acc = np.einsum("...ij,...kj->...ki", root_t, rel_acc) / acc_scale  # R_5ᵀ (a_i − a_5)
    batch = ori.shape[:-3]
    if layout == "prosip60":
        per_sensor = np.concatenate([rel_ori.reshape(*batch, 5, 9), rel_acc], axis=-1)
        return per_sensor.reshape(*batch, 60).astype(np.float32, copy=False)
    root_acc = np.einsum("...ij,...j->...i", root_t, acc[..., ROOT_SENSOR, :]) / acc_scale
    accs = np.concatenate([rel_acc, root_acc[..., None, :]], axis=-2).reshape(*batch, 18)
    oris = np.concatenate([rel_ori, root[..., None, :, :]], axis=-3).reshape(*batch, 54)
    return np.concatenate([accs, oris], axis=-1).astype(np.float32, copy=False)


def reduced_to_full_local(reduced: np.ndarray, root: np.ndarray) -> np.ndarray:
    """15 root-relative global rotations (…, 15, 3, 3) + root orientation (…, 3, 3) -> (…, 24, 3, 3) local.

    Conventions §5: non-reduced joints get global identity (relative to the root), locals are
    G_parentᵀ G_j, ignored joints are set to identity, and the root takes the pelvis sensor's R_5.
    """
    reduced = np.asarray(reduced, dtype=np.float64)
    batch = reduced.shape[:-3]
    glob = np.broadcast_to(np.eye(3), (*batch, NUM_JOINTS, 3, 3)).copy()
    glob[..., list(REDUCED_JOINTS), :, :] = reduced
    local = np.empty_like(glob)
    local[..., 0, :, :] = glob[..., 0, :, :]
    parents = np.asarray(PARENTS[1:])
    local[..., 1:, :, :] = np.swapaxes(glob[..., parents, :, :], -1, -2) @ glob[..., 1:, :, :]
    local[..., list(IGNORED_JOINTS), :, :] = np.eye(3)
    local[..., 0, :, :] = root
    return local


def global_to_local(glob: np.ndarray) -> np.ndarray:
    """Global joint rotations (…, 24, 3, 3) -> local rotations."""
    glob = np.asarray(glob)
    local = np.empty_like(glob)
    local[..., 0, :, :] = glob[..., 0, :, :]
    parents = np.asarray(PARENTS[1:])
    local[..., 1:, :, :] = np.swapaxes(glob[..., parents, :, :], -1, -2) @ glob[..., 1:, :, :]
    return local


def local_to_global(local: np.ndarray) -> np.ndarray:
    """Local joint rotations (…, 24, 3, 3) -> global rotations by chaining parents."""
    local = np.asarray(local)
    glob = np.empty_like(local)
    glob[..., 0, :, :] = local[..., 0, :, :]
    for j in range(1, NUM_JOINTS):
        glob[..., j, :, :] = glob[..., PARENTS[j], :, :] @ local[..., j, :, :]
    return glob


def pose_targets(local: np.ndarray) -> np.ndarray:
    """True local pose (…, 24, 3, 3) -> training target: reduced joints' root-relative global rotations.

    The root is set to identity first, so the targets are the same whatever way the body faces.
    """
    local = np.array(local, dtype=np.float64, copy=True)
    local[..., 0, :, :] = np.eye(3)
    glob = local_to_global(local)
    return glob[..., list(REDUCED_JOINTS), :, :].astype(np.float32)
