"""Body models: forward kinematics, skinning and the six virtual-sensor points.

Two implementations behind one class, so synthesis, metrics and the daemon work with either:

* **SMPL** (``load_smpl``): the user's official model file (``.pkl`` with chumpy objects, read through
  the restricted unpickler of ``prosip.motion.smpl_file``, or ``.npz``). Joints are regressed from the
  shaped template, vertices by linear blend skinning, no pose blendshapes unless asked (conventions
  §6.1, §8.1). Sensor points are the TransPose/PIP vertices (``prosip.skeleton.SENSOR_VERTICES``).
* **built-in** (``builtin_body``): a licence-free SMPL-24 skeleton from
  ``prosip.motion.builtin_offsets.REST_OFFSETS``, scaled to a body height. It has no mesh; each
  sensor point is a fixed offset in the frame of the sensor's joint (``BUILTIN_SENSOR_OFFSETS``).

Placement follows the articulate convention: the pelvis joint is at ``trans`` (conventions §9).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError
from prosip.skeleton import NUM_JOINTS, NUM_SENSORS, PARENTS, SENSOR_JOINTS, SENSOR_VERTICES

#: Sensor points of the built-in body, as offsets in the frame of the sensor's joint (bone frame = M in
#: the T-pose), at REFERENCE_HEIGHT; scaled with the body. Expressed as (joint to interpolate toward,
#: fraction of that bone, extra surface offset in metres). Where the field's vertices sit:
#:   0/1 forearm: 80 % of the way from the elbow to the wrist ("near the wrist", TransPose issue #37);
#:   2/3 lower leg: 20 % of the way from the knee to the ankle, 5 cm in front (on the shin, below the knee);
#:   4 head: 10 cm above and 5 cm in front of the head joint (forehead);
#:   5 pelvis: 10 cm behind the pelvis joint (sacrum, where suits such as Xsens strap the pelvis sensor).
BUILTIN_SENSOR_SITES: tuple[tuple[int | None, float, tuple[float, float, float]], ...] = (
    (20, 0.8, (0.0, 0.0, 0.0)),
    (21, 0.8, (0.0, 0.0, 0.0)),
    (7, 0.2, (0.0, 0.0, 0.05)),
    (8, 0.2, (0.0, 0.0, 0.05)),
    (None, 0.0, (0.0, 0.10, 0.05)),
    (None, 0.0, (0.0, 0.0, -0.10)),
)

_FRAME_CHUNK = 64  # frames skinned at once: bounds the (chunk, V, 3, 3) blend to ~32 MB for SMPL


@dataclass
class BodyModel:
    """SMPL-24 kinematic body; optionally a skinned mesh (SMPL).

    `rest_joints` are the joint positions in the zero pose (SMPL: regressed from the shaped template;
    built-in: accumulated rest offsets). Only their differences matter for `forward`.
    """

    name: str
    parents: np.ndarray  # (24,) int, -1 for the root
    rest_joints: np.ndarray  # (24, 3) metres, zero pose
    sensor_offsets: np.ndarray  # (6, 3) sensor points in their joint's bone frame (used without a mesh)
    v_shaped: np.ndarray | None = None  # (V, 3) shaped template (SMPL)
    weights: np.ndarray | None = None  # (V, 24) skinning weights
    faces: np.ndarray | None = None  # (F, 3)
    posedirs: np.ndarray | None = None  # (V, 3, 207)
    sensor_vertices: tuple[int, ...] | None = None  # vertex per sensor slot when the mesh has them
    height: float | None = None  # metres (built-in only)

    def __post_init__(self) -> None:
        self.parents = np.asarray(self.parents, dtype=np.int64)
        self.rest_joints = np.asarray(self.rest_joints, dtype=np.float64)
        self.sensor_offsets = np.asarray(self.sensor_offsets, dtype=np.float64)
        if self.rest_joints.shape != (NUM_JOINTS, 3):
            raise ValueError(f"rest_joints must be (24, 3), got {self.rest_joints.shape}")
        if tuple(self.parents) != PARENTS:
            raise ValueError("body model parents differ from the SMPL-24 tree (prosip.skeleton.PARENTS)")
        self._bone_offsets = self.rest_joints - self.rest_joints[np.maximum(self.parents, 0)]
        self._bone_offsets[0] = 0.0

    @property
    def has_mesh(self) -> bool:
        return self.v_shaped is not None and self.weights is not None

    @property
    def bone_offsets(self) -> np.ndarray:
        """(24, 3) rest offset of each joint from its parent (root row zero)."""
        return self._bone_offsets.copy()

    # --- kinematics -------------------------------------------------------------------------
    def forward(self, local_rot: np.ndarray, trans: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Local rotations (N, 24, 3, 3) [+ pelvis position (N, 3)] -> global rotations and joint positions."""
        local_rot = np.asarray(local_rot, dtype=np.float64)
        single = local_rot.ndim == 3
        if single:
            local_rot = local_rot[None]
        n = local_rot.shape[0]
        glob = np.empty_like(local_rot)
        joints = np.empty((n, NUM_JOINTS, 3))
        glob[:, 0] = local_rot[:, 0]
        joints[:, 0] = 0.0 if trans is None else np.asarray(trans, dtype=np.float64).reshape(n, 3)
        for j in range(1, NUM_JOINTS):
            p = self.parents[j]
            glob[:, j] = glob[:, p] @ local_rot[:, j]
            joints[:, j] = joints[:, p] + glob[:, p] @ self._bone_offsets[j]
        if single:
            return glob[0], joints[0]
        return glob, joints

    def sensor_points(self, local_rot: np.ndarray, trans: np.ndarray | None = None) -> np.ndarray:
        """(N, 6, 3) positions whose second derivative is each sensor's acceleration."""
        glob, joints = self.forward(local_rot, trans)
        if self.has_mesh and self.sensor_vertices is not None:
            return self._skin(glob, joints, np.asarray(self.sensor_vertices), local_rot=None)
        return self.points_on_sensor_bones(glob, joints, self.sensor_offsets)

    @staticmethod
    def points_on_sensor_bones(glob: np.ndarray, joints: np.ndarray, offsets: np.ndarray) -> np.ndarray:
        """Points rigidly attached to each sensor joint: p_j + R_j · offset (offsets (6, 3) or (N, 6, 3))."""
        sj = list(SENSOR_JOINTS)
        return joints[..., sj, :] + np.einsum("...sij,...sj->...si", glob[..., sj, :, :], offsets)

    def vertices(self, local_rot: np.ndarray, trans: np.ndarray | None = None,
                 pose_blendshapes: bool = False) -> np.ndarray:
        """(N, V, 3) skinned mesh vertices (SMPL only); pose blendshapes off by default as in the field."""
        if not self.has_mesh:
            raise ValueError(f"body model {self.name!r} has no mesh (give an SMPL model file for vertices)")
        local_rot = np.asarray(local_rot, dtype=np.float64)
        single = local_rot.ndim == 3
        if single:
            local_rot = local_rot[None]
        glob, joints = self.forward(local_rot, trans)
        out = self._skin(glob, joints, None, local_rot if pose_blendshapes else None)
        return out[0] if single else out

    def _skin(self, glob: np.ndarray, joints: np.ndarray, vertex_ids: np.ndarray | None,
              local_rot: np.ndarray | None) -> np.ndarray:
        """Linear blend skinning: v = Σ_j w_vj (G_j (v_rest − J_j) + p_j)."""
        assert self.v_shaped is not None and self.weights is not None
        ids = slice(None) if vertex_ids is None else vertex_ids
        rest = self.v_shaped[ids]
        w = self.weights[ids]
        # Affine transform per joint: x -> G x + (p − G J_rest)
        transl = joints - np.einsum("njab,jb->nja", glob, self.rest_joints)
        out = np.empty((glob.shape[0], rest.shape[0], 3))
        for start in range(0, glob.shape[0], _FRAME_CHUNK):
            sl = slice(start, start + _FRAME_CHUNK)
            v = np.broadcast_to(rest, (glob[sl].shape[0], *rest.shape))
            if local_rot is not None and self.posedirs is not None:
                feat = (local_rot[sl, 1:] - np.eye(3)).reshape(-1, 207)
                v = v + np.einsum("vcp,np->nvc", self.posedirs[ids], feat)
            rot = np.einsum("vj,njab->nvab", w, glob[sl])
            tr = np.einsum("vj,nja->nva", w, transl[sl])
            out[sl] = np.einsum("nvab,nvb->nva", rot, v) + tr
        return out


# --- constructors ---------------------------------------------------------------------------
def builtin_body(height: float | None = None) -> BodyModel:
    """The licence-free SMPL-24 skeleton, uniformly scaled to `height` metres (None: reference height)."""
    from prosip.motion.builtin_offsets import REFERENCE_HEIGHT, REST_OFFSETS

    offsets = np.asarray(REST_OFFSETS, dtype=np.float64)
    scale = 1.0 if height is None else float(height) / float(REFERENCE_HEIGHT)
    if not scale > 0:
        raise ValueError(f"body height must be positive, got {height}")
    offsets = offsets * scale
    rest = np.zeros((NUM_JOINTS, 3))
    rest[0] = offsets[0]
    for j in range(1, NUM_JOINTS):
        rest[j] = rest[PARENTS[j]] + offsets[j]
    return BodyModel(
        name="builtin",
        parents=np.asarray(PARENTS),
        rest_joints=rest,
        sensor_offsets=_builtin_sensor_offsets(rest, scale),
        height=float(REFERENCE_HEIGHT) * scale,
    )


def _builtin_sensor_offsets(rest: np.ndarray, scale: float) -> np.ndarray:
    offsets = np.zeros((NUM_SENSORS, 3))
    for slot, (toward, fraction, surface) in enumerate(BUILTIN_SENSOR_SITES):
        joint = SENSOR_JOINTS[slot]
        along = 0.0 if toward is None else fraction * (rest[toward] - rest[joint])
        offsets[slot] = along + scale * np.asarray(surface)
    return offsets


_SMPL_KEYS = ("v_template", "shapedirs", "J_regressor", "weights")


def load_smpl(path: str | Path, betas: np.ndarray | None = None) -> BodyModel:
    """An SMPL model file (official .pkl with chumpy objects, or .npz) shaped by `betas` (None: mean shape)."""
    from prosip.motion.smpl_file import safe_load_pickle

    path = Path(path)
    if path.suffix.lower() == ".npz":
        from prosip.npz_limits import check_npz

        check_npz(path, "SMPL .npz")
        try:
            with np.load(path, allow_pickle=False) as data:
                model = {k: data[k] for k in data.files}
        except FileNotFoundError:
            raise InputFileError(path, "file not found") from None
        except (ValueError, OSError, EOFError, MemoryError) as exc:
            raise InputFileError(path, f"not a readable SMPL .npz ({exc})") from None
    else:
        model = safe_load_pickle(path)
    if not isinstance(model, dict):
        raise InputFileError(path, "not an SMPL model (expected a dict of arrays)")
    missing = [k for k in _SMPL_KEYS if k not in model]
    if missing:
        raise InputFileError(path, f"not an SMPL model: missing {', '.join(missing)}")
    try:
        v_template = np.asarray(model["v_template"], dtype=np.float64)
        shapedirs = np.asarray(model["shapedirs"], dtype=np.float64)
        regressor = np.asarray(model["J_regressor"], dtype=np.float64)
        weights = np.asarray(model["weights"], dtype=np.float64)
    except (TypeError, ValueError, OverflowError) as exc:
        raise InputFileError(path, f"SMPL arrays unreadable ({exc})") from None
    try:
        return _smpl_from_arrays(path, model, v_template, shapedirs, regressor, weights, betas)
    except (TypeError, ValueError, IndexError, OverflowError) as exc:
        raise InputFileError(path, f"SMPL arrays inconsistent ({' '.join(str(exc).split())[:160]})") from None


def _smpl_from_arrays(path: Path, model: dict, v_template: np.ndarray, shapedirs: np.ndarray,
                      regressor: np.ndarray, weights: np.ndarray, betas: np.ndarray | None) -> BodyModel:
    if v_template.ndim != 2 or shapedirs.ndim != 3 or not all(np.isfinite(a).all() for a in
                                                            (v_template, shapedirs, regressor, weights)):
        raise InputFileError(path, f"SMPL arrays have wrong ranks or non-finite values (v_template "
                                   f"{v_template.shape}, shapedirs {shapedirs.shape})")
    nv = v_template.shape[0]
    if v_template.shape != (nv, 3) or regressor.shape != (NUM_JOINTS, nv) or weights.shape != (nv, NUM_JOINTS):
        raise InputFileError(path, f"SMPL arrays have inconsistent shapes (v_template {v_template.shape}, "
                                   f"J_regressor {regressor.shape}, weights {weights.shape})")
    if "kintree_table" in model:
        parents = np.asarray(model["kintree_table"], dtype=np.int64)[0].copy()
        parents[0] = -1  # the root is stored as 4294967295
        if tuple(parents) != PARENTS:
            raise InputFileError(path, "kintree_table is not the SMPL-24 tree")
    v_shaped = v_template.copy()
    if betas is not None:
        betas = np.asarray(betas, dtype=np.float64).ravel()
        k = min(betas.size, shapedirs.shape[-1], 10)
        v_shaped = v_shaped + shapedirs[..., :k] @ betas[:k]
    rest = regressor @ v_shaped
    posedirs = model.get("posedirs")
    posedirs = None if posedirs is None else np.asarray(posedirs, dtype=np.float64).reshape(nv, 3, -1)
    if posedirs is not None and posedirs.shape[-1] != 207:
        posedirs = None
    faces = model.get("f")
    vertex_ids = SENSOR_VERTICES if nv > max(SENSOR_VERTICES) else None
    height = float(v_shaped[:, 1].max() - v_shaped[:, 1].min())
    return BodyModel(
        name=f"smpl:{path.name}",
        parents=np.asarray(PARENTS),
        rest_joints=rest,
        sensor_offsets=_builtin_sensor_offsets(rest, height / 1.75 if height > 0 else 1.0),
        v_shaped=v_shaped,
        weights=weights,
        faces=None if faces is None else np.asarray(faces, dtype=np.int64),
        posedirs=posedirs,
        sensor_vertices=vertex_ids,
    )


def load_body(smpl_path: str | Path | None = None, betas: np.ndarray | None = None,
              height: float | None = None) -> BodyModel:
    """SMPL when a model file is given, else the built-in skeleton (scaled to `height` when given)."""
    if smpl_path:
        return load_smpl(smpl_path, betas=betas)
    return builtin_body(height)
