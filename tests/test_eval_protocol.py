"""The online 20/1/5 protocol: N outputs for N frames, output k the estimate of frame k, same graph as the daemon."""

from __future__ import annotations

import numpy as np
import pytest

from prosip.evaluation.protocol import MirrorAveraged, online_window_indices, predict_pose
from prosip.features import normalize_imu, reduced_to_full_local
from prosip.poser import OnnxPoser
from prosip.rotations import random_rotations
from prosip.types import ImuSequence


def _sequence(n: int, seed: int) -> ImuSequence:
    rng = np.random.default_rng(seed)
    return ImuSequence(name=f"seq{seed}", ori=random_rotations(n * 6, rng).reshape(n, 6, 3, 3),
                       acc=rng.normal(scale=3.0, size=(n, 6, 3)),
                       pose=random_rotations(n * 24, rng).reshape(n, 24, 3, 3), trans=np.zeros((n, 3)), subject="x")


def test_window_indices_pad_with_first_and_last_frame():
    index = online_window_indices(8, 20, 5)
    assert index.shape == (8, 26)
    assert np.all(index[:, 20] == np.arange(8))  # output k is read at window index 20 = frame k
    assert np.all(index[0, :21] == 0) and list(index[0, 21:]) == [1, 2, 3, 4, 5]
    assert list(index[7, 15:20]) == [2, 3, 4, 5, 6] and np.all(index[7, 20:] == 7)
    with pytest.raises(ValueError):
        online_window_indices(0, 20, 5)


def test_online_outputs_align_with_frames_and_match_the_streaming_daemon_window(tiny_model_path):
    poser = OnnxPoser(tiny_model_path)
    seq = _sequence(40, 1)
    pred = predict_pose(poser, seq, "online")
    assert pred.shape == (40, 24, 3, 3)
    # output k = the graph on frames k-20 … k+5 (clamped), root from frame k's pelvis sensor
    feats = normalize_imu(seq.ori, seq.acc, poser.contract.input_layout, poser.contract.acc_scale)
    for k in (0, 3, 20, 34, 39):
        window = feats[np.clip(np.arange(k - 20, k + 6), 0, 39)][None]
        expected = reduced_to_full_local(poser.run(window)[0, 0], seq.ori[k, 5])
        assert np.allclose(pred[k], expected, atol=1e-5)
    # the daemon's streaming window (push every frame, flush the 5 owed poses) gives the same N poses
    stream = poser.online_window()
    outputs = [o for frame in range(40) if (o := stream.push(seq.ori[frame], seq.acc[frame], frame)) is not None]
    outputs += stream.flush()
    assert [o.tag for o in outputs[:35]] == list(range(35))
    assert len(outputs) == 40
    streamed = np.stack([o.local_rot for o in outputs])
    assert np.allclose(streamed, pred, atol=1e-5)


def test_checkpoint_and_its_onnx_export_evaluate_alike(tmp_path):
    torch = pytest.importorskip("torch")
    from prosip.evaluation.adapters import CheckpointWindowModel
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP

    torch.manual_seed(3)
    model = ProSIP(ModelConfig(**TINY_MODEL_CONFIG)).eval()
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, model)
    export_onnx(model, tmp_path / "deploy.onnx", graph="deploy")
    export_onnx(model, tmp_path / "full.onnx", graph="full")
    seq = _sequence(30, 2)
    from_ckpt = CheckpointWindowModel(ckpt)
    online_ckpt = predict_pose(from_ckpt, seq, "online")
    assert np.allclose(online_ckpt, predict_pose(OnnxPoser(tmp_path / "deploy.onnx"), seq, "online"), atol=1e-4)
    full = OnnxPoser(tmp_path / "full.onnx")
    assert np.allclose(predict_pose(from_ckpt, seq, "offline"), predict_pose(full, seq, "offline"), atol=1e-4)
    # a bidirectional model sees the whole sequence offline: the two protocols differ
    assert not np.allclose(predict_pose(full, seq, "offline"), online_ckpt, atol=1e-4)


def test_mirror_average_is_mirror_equivariant_and_returns_rotations(tiny_model_path):
    """--mirror-average: the estimate of a mirrored sequence is the mirror image of the estimate (whatever the
    network), every output is a rotation, and a model that is itself mirror-equivariant is left unchanged."""
    from prosip.evaluation.protocol import MIRROR_REDUCED
    from prosip.motion.augment import mirror
    from prosip.skeleton import MIRROR_REFLECTION as P

    poser = OnnxPoser(tiny_model_path)
    averaged = MirrorAveraged(poser)
    seq = _sequence(30, 2)
    out = averaged.predict_reduced(seq.ori, seq.acc)
    flipped = mirror(seq)
    out_of_mirror = averaged.predict_reduced(flipped.ori, flipped.acc)
    np.testing.assert_allclose(out_of_mirror, P @ out[:, list(MIRROR_REDUCED)] @ P, atol=2e-5)
    np.testing.assert_allclose(out @ np.swapaxes(out, -1, -2), np.broadcast_to(np.eye(3), out.shape), atol=1e-5)
    assert np.allclose(np.linalg.det(out), 1.0, atol=1e-5)
    direct = poser.predict_reduced(seq.ori, seq.acc)
    assert not np.allclose(out, direct, atol=1e-3), "a random network is not mirror-symmetric"
    assert averaged.contract is poser.contract and averaged.full_sequence == poser.full_sequence

    class Equivariant:  # estimates each joint as a fixed function that commutes with mirroring
        contract = poser.contract

        def predict_reduced(self, ori, acc, online=True):
            return np.repeat(ori[:, [4]], 15, axis=1)  # every joint takes the head sensor's orientation

    head = MirrorAveraged(Equivariant()).predict_reduced(seq.ori, seq.acc)
    np.testing.assert_allclose(head, np.repeat(seq.ori[:, [4]], 15, axis=1), atol=1e-6)


def test_knee_hinge_leaves_a_hinge_knee_alone_and_makes_every_knee_a_hinge(tiny_model_path):
    """--knee-hinge: a knee that already bends about x is unchanged, any knee comes out as a rotation about x,
    the kept bone is the predicted one, and every other joint is untouched."""
    from prosip.evaluation.protocol import KNEE_PAIRS, KneeHinged
    from prosip.rotations import axis_angle_to_matrix

    rng = np.random.default_rng(7)
    poser = OnnxPoser(tiny_model_path)
    seq = _sequence(30, 2)
    frames = len(seq)
    thighs = axis_angle_to_matrix(rng.normal(scale=0.8, size=(frames, 2, 3)))
    bend = axis_angle_to_matrix(np.stack([rng.uniform(0.0, 2.0, (frames, 2)), np.zeros((frames, 2)),
                                          np.zeros((frames, 2))], axis=-1))
    twist = axis_angle_to_matrix(rng.normal(scale=0.3, size=(frames, 2, 3)))

    class Fixed:  # whatever the readings: random thighs, knees bent about x (then twisted off the hinge)
        contract = poser.contract
        off_hinge = False

        def predict_reduced(self, ori, acc, online=True):
            out = np.broadcast_to(np.eye(3), (frames, 15, 3, 3)).copy()
            out[:, 7] = ori[:, 4]
            for side, (thigh, shin) in enumerate(KNEE_PAIRS):
                out[:, thigh] = thighs[:, side]
                local = bend[:, side] @ twist[:, side] if self.off_hinge else bend[:, side]
                out[:, shin] = thighs[:, side] @ local
            return out

    fixed = Fixed()
    direct = fixed.predict_reduced(seq.ori, seq.acc)
    for keep in ("shin", "thigh"):
        np.testing.assert_allclose(KneeHinged(fixed, keep).predict_reduced(seq.ori, seq.acc), direct, atol=1e-5)
    fixed.off_hinge = True
    direct = fixed.predict_reduced(seq.ori, seq.acc)
    for keep in ("shin", "thigh"):
        out = KneeHinged(fixed, keep).predict_reduced(seq.ori, seq.acc)
        others = [j for j in range(15) if all(j not in pair for pair in KNEE_PAIRS)]
        np.testing.assert_allclose(out[:, others], direct[:, others], atol=1e-6)
        for thigh, shin in KNEE_PAIRS:
            kept = shin if keep == "shin" else thigh
            np.testing.assert_allclose(out[:, kept], direct[:, kept], atol=1e-6)
            local = np.swapaxes(out[:, thigh], -1, -2) @ out[:, shin]
            np.testing.assert_allclose(local[:, 0], np.broadcast_to([1.0, 0.0, 0.0], (frames, 3)), atol=1e-5)
            assert not np.allclose(out[:, thigh] if keep == "shin" else out[:, shin],
                                   direct[:, thigh] if keep == "shin" else direct[:, shin], atol=1e-3)
    with pytest.raises(ValueError, match="keep must be one of"):
        KneeHinged(fixed, "hip")


def test_sensor_cap_keeps_each_sensored_bone_within_the_cap_of_its_sensor(tiny_model_path):
    """--sensor-cap: an estimate within the cap is unchanged, one beyond it is turned back onto the cap about the
    same axis, and no other joint moves."""
    from prosip.evaluation.protocol import SensorCapped
    from prosip.evaluation.references import SENSORED_OUTPUTS as SENSORED_SLOTS
    from prosip.rotations import axis_angle_to_matrix, geodesic_angle
    from prosip.skeleton import ROOT_SENSOR

    rng = np.random.default_rng(11)
    poser = OnnxPoser(tiny_model_path)
    seq = _sequence(30, 3)
    frames = len(seq)
    axes = rng.normal(size=(frames, 5, 3))
    axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
    angles = rng.uniform(0.0, np.radians(40.0), size=(frames, 5, 1))
    others = axis_angle_to_matrix(rng.normal(scale=0.5, size=(frames, 15, 3)))

    class Fixed:  # the sensored bones off their sensors by a known rotation, random elsewhere
        contract = poser.contract

        def predict_reduced(self, ori, acc, online=True):
            out = others.copy()
            copy = np.swapaxes(ori[:, ROOT_SENSOR], -1, -2)[:, None] @ ori[:, :ROOT_SENSOR]
            out[:, list(SENSORED_SLOTS)] = copy @ axis_angle_to_matrix(axes * angles)
            return out

    direct = Fixed().predict_reduced(seq.ori, seq.acc)
    out = SensorCapped(Fixed(), 12.0).predict_reduced(seq.ori, seq.acc).astype(np.float64)
    ori = np.asarray(seq.ori, np.float64)
    copy = np.swapaxes(ori[:, ROOT_SENSOR], -1, -2)[:, None] @ ori[:, :ROOT_SENSOR]
    off = np.degrees(geodesic_angle(copy, out[:, list(SENSORED_SLOTS)]))
    expected = np.minimum(np.degrees(angles[..., 0]), 12.0)
    np.testing.assert_allclose(off, expected, atol=1e-3)
    inside = np.degrees(angles[..., 0]) < 12.0
    np.testing.assert_allclose(out[:, list(SENSORED_SLOTS)][inside], direct[:, list(SENSORED_SLOTS)][inside], atol=1e-5)
    beyond = ~inside  # on the arc from the sensor to the estimate: the rest of the way is the estimate's own
    rest = np.degrees(geodesic_angle(out[:, list(SENSORED_SLOTS)], direct[:, list(SENSORED_SLOTS)]))
    np.testing.assert_allclose(rest[beyond], np.degrees(angles[..., 0])[beyond] - 12.0, atol=1e-3)
    unsensored = [j for j in range(15) if j not in SENSORED_SLOTS]
    np.testing.assert_allclose(out[:, unsensored], direct[:, unsensored], atol=1e-6)
    with pytest.raises(ValueError, match="must be positive"):
        SensorCapped(Fixed(), 0.0)


def test_tilt_upright_reads_the_pelvis_upright_and_keeps_every_root_relative_value(tiny_model_path):
    """--tilt-upright: the wrapped model sees each frame turned so that R_5ᵀ ŷ = ŷ (prosip63's tilt upright)
    while prosip60's root-relative values stay; a prosip60 model's poses are the same with and without it."""
    from prosip.evaluation.protocol import TiltUpright, upright_turns

    seq = _sequence(30, 4)
    seen = {}

    class Recorder:
        contract = OnnxPoser(tiny_model_path).contract

        def predict_reduced(self, ori, acc, online=True):
            seen["ori"], seen["acc"] = ori, acc
            return np.zeros((len(ori), 15, 3, 3))

    TiltUpright(Recorder()).predict_reduced(seq.ori, seq.acc)
    before, after = normalize_imu(seq.ori, seq.acc, "prosip63"), normalize_imu(seen["ori"], seen["acc"], "prosip63")
    assert np.abs(before[:, 60:] - [0.0, 1.0, 0.0]).max() > 0.5  # random pelvis orientations: tilted
    np.testing.assert_allclose(after[:, 60:], np.broadcast_to([0.0, 1.0, 0.0], (30, 3)), atol=1e-6)
    np.testing.assert_allclose(after[:, :60], before[:, :60], atol=1e-5)
    identity = np.broadcast_to(np.eye(3), (2, 3, 3))
    np.testing.assert_allclose(upright_turns(identity), identity)
    upside_down = np.diag([1.0, -1.0, -1.0])[None]
    np.testing.assert_allclose((upright_turns(upside_down) @ upside_down)[0, :, 1], [0.0, 1.0, 0.0], atol=1e-12)
    poser = OnnxPoser(tiny_model_path)  # prosip60
    np.testing.assert_allclose(TiltUpright(poser).predict_reduced(seq.ori, seq.acc),
                               poser.predict_reduced(seq.ori, seq.acc), atol=1e-4)
