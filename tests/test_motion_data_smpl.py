"""SMPL model files: the restricted unpickler (fake chumpy, sparse regressor), .npz, LBS vertices."""

from __future__ import annotations

import functools
import os
import pickle
import struct
import sys
import types
from pathlib import Path

import numpy as np
import pytest

from prosip.errors import InputFileError
from prosip.motion.body import load_body, load_smpl
from prosip.motion.imu import synthesize
from prosip.motion.smpl_file import safe_load_pickle
from prosip.rotations import random_rotations
from prosip.skeleton import PARENTS, SENSOR_VERTICES
from prosip.types import MotionClip

NV = 6890


@functools.lru_cache(maxsize=1)
def _fake_smpl_arrays(seed: int = 0) -> dict[str, np.ndarray]:
    """A synthetic model with SMPL's shapes: each vertex sits near one joint and follows it rigidly."""
    rng = np.random.default_rng(seed)
    from prosip.motion.body import builtin_body

    joints = builtin_body().rest_joints
    owner = rng.integers(0, 24, NV)
    v_template = joints[owner] + rng.normal(0, 0.03, (NV, 3))
    weights = np.zeros((NV, 24))
    weights[np.arange(NV), owner] = 1.0
    # blend a few vertices between their joint and its parent
    blend = rng.choice(NV, 500, replace=False)
    parent = np.maximum(np.asarray(PARENTS)[owner[blend]], 0)
    weights[blend, owner[blend]] = 0.6
    weights[blend, parent] += 0.4
    regressor = np.zeros((24, NV))
    for j in range(24):
        members = np.flatnonzero(owner == j)
        regressor[j, members] = 1.0 / len(members)
    regressor = regressor  # joint = centroid of its vertices
    kintree = np.stack([np.array([4294967295, *PARENTS[1:]], dtype=np.int64), np.arange(24)])
    return {
        "v_template": v_template,
        "shapedirs": rng.normal(0, 0.01, (NV, 3, 10)),
        "posedirs": rng.normal(0, 0.001, (NV, 3, 207)),
        "J_regressor": regressor,
        "weights": weights,
        "kintree_table": kintree,
        "f": rng.integers(0, NV, (100, 3)),
    }


class _FakeSparse:
    """Pickles like scipy.sparse.csc_matrix (module scipy.sparse.csc, state = its __dict__)."""

    __module__ = "scipy.sparse.csc"
    __qualname__ = "csc_matrix"

    def __init__(self, dense: np.ndarray) -> None:
        rows, cols = np.nonzero(dense.T)  # column-major order: CSC
        self.data = dense.T[rows, cols]
        self.indices = cols.astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=dense.shape[1]))]).astype(np.int32)
        self._shape = dense.shape
        self.maxprint = 50


class _FakeCh:
    """Pickles like chumpy.ch.Ch: state = __dict__ with the value in ``x`` plus chumpy bookkeeping."""

    __module__ = "chumpy.ch"
    __qualname__ = "Ch"

    def __init__(self, x: np.ndarray) -> None:
        self.x = x
        self._dirty_vars = {"x"}
        self._itr = None
        self._depends_on_deps = {}
        self._make_dense = False
        self._make_sparse = False


@pytest.fixture
def fake_foreign_modules(monkeypatch):
    """Register the stand-ins under chumpy's and scipy's module names just while pickling."""
    for module_name, cls, name in (("chumpy.ch", _FakeCh, "Ch"), ("scipy.sparse.csc", _FakeSparse, "csc_matrix")):
        parts = module_name.split(".")
        for i in range(1, len(parts)):
            package = ".".join(parts[:i])
            if package not in sys.modules:
                monkeypatch.setitem(sys.modules, package, types.ModuleType(package))
        module = types.ModuleType(module_name)
        setattr(module, name, cls)
        monkeypatch.setitem(sys.modules, module_name, module)
    yield


def _write_official_style_pkl(path: Path, arrays: dict[str, np.ndarray], protocol: int) -> None:
    obj = {k: v for k, v in arrays.items() if k != "posedirs"}  # optional in the loader; keeps the test fast
    obj["shapedirs"] = _FakeCh(arrays["shapedirs"])
    obj["v_template"] = _FakeCh(arrays["v_template"])
    obj["J_regressor"] = _FakeSparse(arrays["J_regressor"])
    obj["bs_style"], obj["bs_type"] = "lbs", "lrotmin"
    with path.open("wb") as f:
        pickle.dump(obj, f, protocol=protocol)


@pytest.mark.parametrize("protocol", [0, 2])
def test_pkl_with_chumpy_and_sparse_loads_as_numpy(tmp_path, fake_foreign_modules, protocol):
    arrays = _fake_smpl_arrays()
    path = tmp_path / "SMPL_male.pkl"
    _write_official_style_pkl(path, arrays, protocol)
    raw = safe_load_pickle(path)
    assert isinstance(raw["shapedirs"], np.ndarray) and raw["shapedirs"].shape == (NV, 3, 10)
    np.testing.assert_allclose(raw["J_regressor"], arrays["J_regressor"], atol=1e-6)
    assert raw["bs_type"] == "lrotmin"
    body = load_smpl(path)
    assert body.has_mesh and body.sensor_vertices == SENSOR_VERTICES
    np.testing.assert_allclose(body.rest_joints, arrays["J_regressor"] @ arrays["v_template"], atol=1e-6)


def test_npz_model_zero_pose_vertices_equal_template_and_betas_shape(tmp_path):
    arrays = _fake_smpl_arrays()
    path = tmp_path / "SMPL_male.npz"
    np.savez(path, **arrays)
    body = load_body(path)
    zero = np.broadcast_to(np.eye(3), (2, 24, 3, 3))
    verts = body.vertices(zero, np.zeros((2, 3)) + body.rest_joints[0])
    np.testing.assert_allclose(verts[0], arrays["v_template"], atol=1e-12)
    np.testing.assert_allclose(verts[1], arrays["v_template"], atol=1e-12)
    betas = np.linspace(-1, 1, 10)
    shaped = load_smpl(path, betas=betas)
    expected = arrays["v_template"] + arrays["shapedirs"] @ betas
    np.testing.assert_allclose(shaped.vertices(zero[:1], shaped.rest_joints[:1])[0], expected, atol=1e-12)
    np.testing.assert_allclose(shaped.rest_joints, arrays["J_regressor"] @ expected, atol=1e-6)


def test_lbs_rigid_vertices_follow_their_joint(tmp_path):
    arrays = _fake_smpl_arrays()
    path = tmp_path / "m.npz"
    np.savez(path, **arrays)
    body = load_smpl(path)
    rng = np.random.default_rng(3)
    local = random_rotations(3 * 24, rng).reshape(3, 24, 3, 3)
    trans = rng.normal(size=(3, 3))
    glob, joints = body.forward(local, trans)
    verts = body.vertices(local, trans)
    rigid = np.flatnonzero(arrays["weights"].max(axis=1) == 1.0)[:50]
    owner = arrays["weights"][rigid].argmax(axis=1)
    expected = joints[:, owner] + np.einsum("nvab,vb->nva", glob[:, owner],
                                            arrays["v_template"][rigid] - body.rest_joints[owner])
    np.testing.assert_allclose(verts[:, rigid], expected, atol=1e-10)
    # pose blendshapes are off by default and change the mesh when on
    with_pbs = body.vertices(local, trans, pose_blendshapes=True)
    assert not np.allclose(with_pbs, verts, atol=1e-6)
    # sensor points are the TransPose vertices
    np.testing.assert_allclose(body.sensor_points(local, trans), verts[:, list(SENSOR_VERTICES)], atol=1e-10)
    clip = MotionClip(name="c", local_rot=np.repeat(local, 10, axis=0), trans=np.repeat(trans, 10, axis=0))
    assert synthesize(clip, body).acc.shape == (30, 6, 3)


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned > /tmp/prosip_pwned",))


def test_malicious_pickle_is_refused(tmp_path):
    path = tmp_path / "evil.pkl"
    with path.open("wb") as f:
        pickle.dump({"v_template": _Evil()}, f, protocol=2)
    with pytest.raises(InputFileError, match=r"evil\.pkl: unsafe pickle: refused to load global"):
        load_smpl(path)
    assert not Path("/tmp/prosip_pwned").exists()
    path.write_bytes(b"cbuiltins\neval\n(S'1+1'\ntR.")
    with pytest.raises(InputFileError, match="builtins.eval"):
        safe_load_pickle(path)


def test_bad_model_files_give_one_line_errors(tmp_path):
    trunc = tmp_path / "trunc.pkl"
    data = pickle.dumps({k: v for k, v in _fake_smpl_arrays().items() if k != "posedirs"}, protocol=2)
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(InputFileError, match="trunc.pkl: truncated or corrupt") as err:
        load_smpl(trunc)
    assert "\n" not in str(err.value)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, poses=np.zeros((3, 72)))
    with pytest.raises(InputFileError, match="missing v_template"):
        load_smpl(wrong)
    with pytest.raises(InputFileError, match="file not found"):
        load_smpl(tmp_path / "nope.pkl")


def _py2_str(raw: bytes) -> bytes:
    """A Python-2 ``str`` opcode (SHORT_BINSTRING / BINSTRING), which Python 3 picklers never write."""
    return b"U" + bytes([len(raw)]) + raw if len(raw) < 256 else b"T" + struct.pack("<i", len(raw)) + raw


def _py2_ndarray(a: np.ndarray) -> bytes:
    """Opcodes a Python-2 numpy writes for a float64 array (raw data as a py2 str)."""
    a = np.ascontiguousarray(a, dtype="<f8")
    shape = b"".join(b"J" + struct.pack("<i", d) for d in a.shape) + {1: b"\x85", 2: b"\x86", 3: b"\x87"}[a.ndim]
    return (b"cnumpy.core.multiarray\n_reconstruct\ncnumpy\nndarray\nK\x00\x85" + _py2_str(b"b") + b"\x87R(K\x01"
            + shape + b"cnumpy\ndtype\n" + _py2_str(b"f8") + b"K\x00K\x01\x87R(K\x03" + _py2_str(b"<")
            + b"NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tb\x89" + _py2_str(a.tobytes()) + b"tb")


def test_python2_pickle_with_chumpy_newobj(tmp_path):
    """Byte-level Python-2 protocol-2 pickle, as the official SMPL file and DIP-IMU are written."""
    x = np.arange(6.0).reshape(2, 3)
    chumpy = (b"cchumpy.ch\nCh\n)\x81}(" + _py2_str(b"x") + _py2_ndarray(2 * x) + _py2_str(b"_dirty_vars")
              + b"c__builtin__\nset\n]" + _py2_str(b"x") + b"a\x85R" + _py2_str(b"_itr") + b"Nub")
    path = tmp_path / "py2.pkl"
    path.write_bytes(b"\x80\x02}(" + _py2_str(b"a") + _py2_ndarray(x) + _py2_str(b"shapedirs") + chumpy + b"u.")
    loaded = safe_load_pickle(path)
    np.testing.assert_array_equal(loaded["a"], x)
    np.testing.assert_array_equal(loaded["shapedirs"], 2 * x)
