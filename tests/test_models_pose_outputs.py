"""The pose post-processing inside the deploy graph equals the numpy reference (local rotations,
axis-angle, forward kinematics), also at the awkward rotations (identity, 180° about tied axes), and the
daemon still serves models exported without it."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import TensorProto, helper

from prosip.daemon.config import DaemonConfig
from prosip.features import reduced_to_full_local
from prosip.models.deploy_graph import OPSET, POSE_TENSORS, _GraphBuilder, _pose_outputs
from prosip.models.export import build_tiny_onnx
from prosip.motion.body import builtin_body
from prosip.poser import OnnxPoser
from prosip.rotations import axis_angle_to_matrix, matrix_to_axis_angle, quat_to_matrix


def post_only_session() -> ort.InferenceSession:
    """The post-processing subgraph alone: reduced [B, 1, 15, 3, 3] + root + offsets -> the three outputs."""
    g = _GraphBuilder()
    inputs, outputs = _pose_outputs(g, "reduced", POSE_TENSORS)
    reduced = helper.make_tensor_value_info("reduced", TensorProto.FLOAT, ["batch", 1, 15, 3, 3])
    graph = helper.make_graph(g.nodes, "post", [reduced, *inputs], outputs, g.initializers)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)])
    proto.ir_version = 8
    onnx.checker.check_model(proto)
    return ort.InferenceSession(proto.SerializeToString(), providers=["CPUExecutionProvider"])


def awkward_rotations() -> np.ndarray:
    axes = np.array([[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 0], [1, -1, 0], [0, 1, -1], [1, 1, 1], [-1, 1, 1]], float)
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = [0.0, 1e-7, 1e-3, 0.5, np.pi / 2, np.pi - 1e-4, np.pi]
    return np.array([axis_angle_to_matrix(a * x) for a in angles for x in axes])  # (56, 3, 3)


def test_graph_post_processing_equals_numpy_on_awkward_and_random_rotations() -> None:
    session = post_only_session()
    rng = np.random.default_rng(4)
    awkward = awkward_rotations()
    batch = 8
    reduced = quat_to_matrix(rng.standard_normal((batch, 15, 4)))
    reduced[:, :7] = awkward[rng.integers(0, len(awkward), (batch, 7))]  # awkward globals, and random ones
    root = quat_to_matrix(rng.standard_normal((batch, 4)))
    root[0] = np.eye(3)
    root[1] = awkward[-1]  # 180° about x as the root
    body = builtin_body(1.62)
    local, pose, joints = session.run(None, {"reduced": reduced[:, None].astype(np.float32),
                                             "root_rot": root.astype(np.float32),
                                             "bone_offsets": body.bone_offsets.astype(np.float32)})
    ref_local = reduced_to_full_local(reduced, root)
    assert np.abs(local - ref_local).max() < 1e-5
    _, ref_joints = body.forward(ref_local)
    assert np.abs(joints.reshape(batch, 24, 3) - ref_joints).max() < 1e-5
    # axis-angle: the same rotation (angles near π may flip the axis sign: compare as matrices too)
    got = pose.reshape(batch, 24, 3).astype(np.float64)
    assert np.abs(axis_angle_to_matrix(got) - ref_local).max() < 1e-4
    ref = matrix_to_axis_angle(ref_local)
    far_from_pi = np.linalg.norm(ref, axis=-1) < np.pi - 1e-2
    assert np.abs(got - ref)[far_from_pi].max() < 1e-5
    assert np.linalg.norm(got, axis=-1).max() <= np.pi + 1e-5
    ignored = [7, 8, 10, 11, 20, 21, 22, 23]
    assert np.all(local[:, ignored] == np.eye(3, dtype=np.float32)) and np.all(got[:, ignored] == 0)


def test_awkward_local_rotations_alone() -> None:
    """Each awkward rotation as the local rotation of joint 1 (root identity): axis-angle round-trips."""
    session = post_only_session()
    awkward = awkward_rotations()
    reduced = np.broadcast_to(np.eye(3), (len(awkward), 15, 3, 3)).copy()
    reduced[:, 0] = awkward  # joint 1's global = its local (parent is the root)
    identity = np.broadcast_to(np.eye(3, dtype=np.float32), (len(awkward), 3, 3)).copy()
    _, pose, _ = session.run(None, {"reduced": reduced[:, None].astype(np.float32), "root_rot": identity,
                                    "bone_offsets": np.zeros((24, 3), np.float32)})
    got = pose.reshape(-1, 24, 3)[:, 1].astype(np.float64)
    assert np.all(np.isfinite(got))
    assert np.abs(axis_angle_to_matrix(got) - awkward).max() < 1e-4


def test_old_models_without_pose_outputs_still_serve_the_daemon(tmp_path) -> None:
    """A model exported before the pose outputs (or with --no-pose-outputs): numpy does the same work."""
    import torch
    from pipeline_support import mock_config, run_pipeline

    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP

    with_post, without = tmp_path / "post.onnx", tmp_path / "plain.onnx"
    build_tiny_onnx(with_post, seed=2)
    with torch.random.fork_rng(devices=[]):  # the same weights as build_tiny_onnx(seed=2)
        torch.manual_seed(2)
        model = ProSIP(ModelConfig(**TINY_MODEL_CONFIG))
    export_onnx(model, without, graph="deploy", pose_outputs=False)
    assert OnnxPoser(with_post).contract.pose_outputs == POSE_TENSORS
    assert OnnxPoser(without).contract.pose_outputs is None
    runs = {}
    for name, path in (("graph", with_post), ("numpy", without)):
        cfg: DaemonConfig = mock_config(path, device_options={"analytic": True})
        poses, _, _ = run_pipeline(cfg)
        runs[name] = poses
    assert len(runs["graph"]) == len(runs["numpy"]) > 100
    a = np.array([p["pose"] for p in runs["graph"]])
    b = np.array([p["pose"] for p in runs["numpy"]])
    ja = np.array([p["joints"] for p in runs["graph"]])
    jb = np.array([p["joints"] for p in runs["numpy"]])
    assert np.abs(a - b).max() < 1e-4 and np.abs(ja - jb).max() < 1e-5


def test_contract_refuses_a_malformed_pose_outputs_field() -> None:
    from prosip.contract import ModelContract
    from prosip.errors import ContractError

    with pytest.raises(ContractError, match="pose_outputs"):
        ModelContract(pose_outputs={"root_input": "r"}).validate("m.onnx")
    ModelContract(pose_outputs=dict(POSE_TENSORS)).validate("m.onnx")


def test_evaluator_feeds_identity_roots_to_pose_output_graphs(tiny_model_path) -> None:
    poser = OnnxPoser(tiny_model_path)
    assert poser.contract.pose_outputs is not None
    rng = np.random.default_rng(0)
    ori, acc = quat_to_matrix(rng.standard_normal((40, 6, 4))), rng.standard_normal((40, 6, 3))
    assert poser.predict_sequence(ori, acc).shape == (40, 24, 3, 3)
