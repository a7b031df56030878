"""The model's input and output conventions (numpy), shared by training, evaluation and the daemon.

Input layouts (conventions §4; the chosen one is recorded in every checkpoint and ONNX contract):
  * ``prosip60`` (default, the paper's X ∈ R^{5×(9+3)}): for each non-root slot i = 0..4, the
    root-relative orientation R̃_i = R_5ᵀ R_i (9, row-major) then the root-relative acceleration
    ã_i = R_5ᵀ (a_i − a_5) / s (3). The root's own global orientation is not an input: the output
    root rotation comes from the pelvis sensor.
  * ``prosip63``: ``prosip60`` then the world's up direction in the pelvis sensor's frame, R_5ᵀ ŷ (3): the
    pelvis tilt. Free accelerations and root-relative orientations carry no gravity, so at rest a squat,
    a lean and lying down read alike in ``prosip60``; R_5ᵀ ŷ tells them apart and, unlike ``transpose72``'s
    R_5, does not depend on the heading.
  * ``transpose72``: [ã_0 … ã_4, R_5ᵀ a_5 / s] (18) then [R̃_0 … R̃_4, R_5] (54), as TransPose.
The acceleration scale s is 30 m/s² for all (TransPose: accelerations lie within about ±30 m/s²).

Output: the 15 reduced joints as root-relative *global* rotations, 3×3 (conventions §5).
"""

from __future__ import annotations

import numpy as np

from prosip.skeleton import IGNORED_JOINTS, NUM_JOINTS, NUM_SENSORS, PARENTS, REDUCED_JOINTS, ROOT_SENSOR

ACC_SCALE = 30.0
LAYOUTS: dict[str, int] = {"prosip60": 60, "prosip63": 63, "transpose72": 72}
#: The layouts that begin with prosip60's 60 values (per slot: R̃_i row-major, then ã_i).
PROSIP60_PREFIX = ("prosip60", "prosip63")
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
    if layout in PROSIP60_PREFIX:
        per_sensor = np.concatenate([rel_ori.reshape(*batch, 5, 9), rel_acc], axis=-1).reshape(*batch, 60)
        if layout == "prosip63":  # R_5ᵀ ŷ is the middle row of R_5
            per_sensor = np.concatenate([per_sensor, root[..., 1, :]], axis=-1)
        return per_sensor.astype(np.float32, copy=False)
    root_acc = np.einsum("...ij,...j->...i", root_t, acc[..., ROOT_SENSOR, :]) / acc_scale
    accs = np.concatenate([rel_acc, root_acc[..., None, :]], axis=-2).reshape(*batch, 18)
    oris = np.concatenate([rel_ori, root[..., None, :, :]], axis=-3).reshape(*batch, 54)
    return np.concatenate([accs, oris], axis=-1).astype(np.float32, copy=False)


class FeatureRing:
    """The last `length` frames of network input on a preallocated ring (no per-frame allocation).

    Every frame is written twice (slots s and s + length), so the window oldest … newest is always one
    contiguous slice (`window()`), ready for ONNX Runtime without a copy; the pelvis orientation and a tag
    of each frame are kept beside it. The first push fills the whole window with copies of that frame.
    Both streaming windows of the daemon (the pose model's and the translation model's) run on it.
    """

    def __init__(self, length: int, layout: str = DEFAULT_LAYOUT, acc_scale: float = ACC_SCALE) -> None:
        self.length = length
        self.layout = layout
        self._scale = np.float32(acc_scale)
        self.features = np.zeros((2 * length, num_features(layout)), dtype=np.float32)
        self.roots = np.zeros((2 * length, 3, 3), dtype=np.float64)
        self.tags: list = [None] * length
        self.slot = -1  # ring slot of the newest frame
        self._ori32 = np.empty((NUM_SENSORS, 3, 3), dtype=np.float32)
        self._acc32 = np.empty((NUM_SENSORS, 3), dtype=np.float32)
        self._rel_ori = np.empty((ROOT_SENSOR, 3, 3), dtype=np.float32)
        self._diff = np.empty((ROOT_SENSOR, 3), dtype=np.float32)
        self._rel_acc = np.empty((ROOT_SENSOR, 3), dtype=np.float32)
        self._root_acc = np.empty(3, dtype=np.float32)

    def clear(self) -> None:
        self.slot = -1
        self.tags = [None] * self.length

    @property
    def start(self) -> int:
        """Ring index of the window's oldest frame (its frame k is at start + k)."""
        return self.slot + 1

    def window(self) -> np.ndarray:
        """(1, length, F) float32, oldest first: a view, valid until the next push."""
        return self.features[self.start : self.start + self.length][None]

    def root(self, k: int) -> np.ndarray:
        """The pelvis orientation (3, 3) of window frame k."""
        return self.roots[self.start + k]

    def tag(self, k: int):
        return self.tags[(self.start + k) % self.length]

    def push(self, ori: np.ndarray, acc: np.ndarray, tag=None) -> None:
        """Append one calibrated frame (6, 3, 3), (6, 3)."""
        length = self.length
        if self.slot < 0:  # first frame: the whole window is copies of it
            self._write(self.features[0], ori, acc)
            self.features[:] = self.features[0]
            self.roots[:] = ori[ROOT_SENSOR]
            self.tags = [tag] * length
            self.slot = length - 1
        else:
            s = (self.slot + 1) % length
            self._write(self.features[s], ori, acc)
            self.features[s + length] = self.features[s]
            self.roots[s] = self.roots[s + length] = ori[ROOT_SENSOR]
            self.tags[s] = tag
            self.slot = s

    def _write(self, row: np.ndarray, ori: np.ndarray, acc: np.ndarray) -> None:
        """normalize_imu for one frame, written into `row` in place (the same formulas)."""
        np.copyto(self._ori32, ori, casting="same_kind")
        np.copyto(self._acc32, acc, casting="same_kind")
        root = self._ori32[ROOT_SENSOR]
        np.matmul(root.T, self._ori32[:ROOT_SENSOR], out=self._rel_ori)  # R_5ᵀ R_i
        np.subtract(self._acc32[:ROOT_SENSOR], self._acc32[ROOT_SENSOR], out=self._diff)
        np.matmul(self._diff, root, out=self._rel_acc)  # rows (R_5ᵀ (a_i − a_5))ᵀ
        np.divide(self._rel_acc, self._scale, out=self._rel_acc)
        if self.layout in PROSIP60_PREFIX:
            per_sensor = row[:60].reshape(ROOT_SENSOR, 12)
            per_sensor[:, :9] = self._rel_ori.reshape(ROOT_SENSOR, 9)
            per_sensor[:, 9:] = self._rel_acc
            if self.layout == "prosip63":
                row[60:63] = root[1]  # R_5ᵀ ŷ
        else:  # transpose72
            np.matmul(self._acc32[ROOT_SENSOR], root, out=self._root_acc)
            np.divide(self._root_acc, self._scale, out=self._root_acc)
            row[:15] = self._rel_acc.reshape(15)
            row[15:18] = self._root_acc
            row[18:63] = self._rel_ori.reshape(45)
            row[63:72] = root.reshape(9)


def reduced_to_full_local(reduced: np.ndarray, root: np.ndarray) -> np.ndarray:
    """15 root-relative global rotations (…, 15, 3, 3) + root orientation (…, 3, 3) -> (…, 24, 3, 3) local.

    Conventions §5: non-reduced joints get global identity (relative to the root), locals are
    G_parentᵀ G_j, ignored joints are set to identity, and the root takes the pelvis sensor's R_5.
    """
    reduced = np.asarray(reduced, dtype=np.float64)
    batch = reduced.shape[:-3]
    glob = np.broadcast_to(np.eye(3), (*batch, NUM_JOINTS, 3, 3)).copy()
    glob[..., list(REDUCED_JOINTS), :, :] = reduced
    local = global_to_local(glob)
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
