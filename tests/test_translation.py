"""The translation stage: fusion rules, ground truth, the network's export/contract, training and evaluation."""

from __future__ import annotations

import numpy as np
import pytest
from pipeline_support import mock_config, run_pipeline

from prosip.errors import ContractError, InputFileError, ProsipError
from prosip.motion.body import builtin_body
from prosip.translation import (
    ANCHOR_JOINTS,
    LEG_CHAINS,
    LOCK_FADE_S,
    LOCK_MAX_OFFSET_M,
    LOCK_POSE_CONTACT,
    FootLock,
    OnnxTranslator,
    RootFuser,
    TranslationContract,
    contact_labels,
    fuse_sequence,
    lock_feet_sequence,
    root_velocity_targets,
    sole_heights,
)

FPS = 60


def standing_joints(frames: int) -> np.ndarray:
    _, joints = builtin_body().forward(np.broadcast_to(np.eye(3), (frames, 24, 3, 3)))
    return joints.copy()


def test_planted_foot_does_not_slide_and_pelvis_height_follows_the_leg():
    n = 60
    joints = standing_joints(n)
    joints[:, [7, 10], 2] -= 0.01 * np.arange(n)[:, None]  # the stance foot goes back under a body moving forward
    joints[:, [8, 11], 1] += 0.05  # the other foot is lifted
    bend = 0.0007 * np.arange(n)  # the stance knee bends: the foot comes up towards the pelvis (< the other)
    joints[:, [7, 10], 1] += bend[:, None]
    contact = np.tile([0.95, 0.05], (n, 1))
    velocity = np.tile([5.0, 0.0, 0.0], (n, 1))  # a wrong network velocity: ignored while the foot is planted
    root = fuse_sequence(joints, contact, velocity, FPS)
    toe_world = root + joints[:, ANCHOR_JOINTS[0]]
    assert np.ptp(toe_world, axis=0).max() < 1e-9, "the planted toe stays where it is"
    np.testing.assert_allclose(np.diff(root[:, 2]), 0.01, atol=1e-9)
    lowest = (root[:, None, 1] + sole_heights(joints)).min(axis=1)
    np.testing.assert_allclose(lowest, 0.0, atol=1e-9)  # standing on the floor, however the knee bends
    assert root[-1, 1] < root[0, 1] - 0.04, "the pelvis comes down with the bent knee"


def test_without_contact_the_network_velocity_moves_the_root_but_never_below_the_floor():
    n = 31
    joints = standing_joints(n)
    contact = np.zeros((n, 2))
    velocity = np.tile([1.2, -3.0, 0.0], (n, 1))  # forwards and (wrongly) down
    root = fuse_sequence(joints, contact, velocity, FPS)
    np.testing.assert_allclose(root[-1, 0] - root[0, 0], 1.2 * (n - 1) / FPS, atol=1e-9)
    lowest = (root[:, None, 1] + sole_heights(joints)).min(axis=1)
    assert lowest.min() > -1e-9 and np.allclose(lowest, 0.0, atol=1e-9)


def test_a_flight_longer_than_anyone_jumps_stands_the_body_on_its_lower_foot():
    """No contact for more than max_flight_s (a missed contact, not a jump): the lower foot takes over as the
    anchor, easing in, so the network's velocity no longer carries a body whose feet do not move."""
    n = 90  # 1.5 s
    joints = standing_joints(n)
    joints[:, [8, 11], 1] += 0.03  # the right foot a little higher: the left one is the lower foot
    contact = np.zeros((n, 2))
    velocity = np.tile([1.2, 0.0, 0.0], (n, 1))
    free = fuse_sequence(joints, contact, velocity, FPS, RootFuser(FPS, max_flight_s=None))
    fallback = RootFuser(FPS, max_flight_s=0.5)
    root = fuse_sequence(joints, contact, velocity, FPS, fallback)
    assert fallback.long_flight_frames == n - 31  # every frame after the first 0.5 s of flight
    np.testing.assert_allclose(free[-1, 0] - free[0, 0], 1.2 * (n - 1) / FPS, atol=1e-9)
    np.testing.assert_allclose(root[:31], free[:31], atol=1e-12)  # a 0.5 s flight is a jump: the velocity moves it
    ramp = 12  # FLIGHT_RAMP_S at 60 Hz
    assert np.all(np.diff(root[31 : 31 + ramp, 0]) < 1.2 / FPS)  # easing onto the foot
    np.testing.assert_allclose(np.diff(root[31 + ramp :, 0]), 0.0, atol=1e-12)  # then standing on it
    lowest = (root[:, None, 1] + sole_heights(joints)).min(axis=1)
    np.testing.assert_allclose(lowest[31 + ramp :], 0.0, atol=1e-9)
    fuser = RootFuser(FPS, max_flight_s=0.5)
    for j, v in zip(joints[:60], velocity[:60], strict=True):
        fuser.step(j, np.zeros(2), v)
    fuser.step(joints[60], np.array([0.9, 0.1]), velocity[60])  # a contact seen again ends the flight
    assert fuser.flight == 0
    with pytest.raises(ValueError, match="max_flight_s"):
        RootFuser(FPS, max_flight_s=0.0)


def test_contact_blend_between_the_thresholds():
    fuser = RootFuser(FPS)
    assert fuser.anchor_weight(np.array([0.3, 0.4])) == (1, 0.0)
    foot, w = fuser.anchor_weight(np.array([0.65, 0.2]))
    assert foot == 0 and w == pytest.approx(0.5)
    assert fuser.anchor_weight(np.array([0.1, 0.99])) == (1, 1.0)
    with pytest.raises(ValueError):
        RootFuser(FPS, blend_low=0.9, blend_high=0.5)


def test_reset_puts_the_body_back_at_the_origin():
    joints = standing_joints(1)[0]
    fuser = RootFuser(FPS)
    for _ in range(30):
        fuser.step(joints, np.zeros(2), np.array([0.0, 0.0, 2.0]))
    assert fuser.position[2] == pytest.approx(29 * 2.0 / FPS) and fuser.distance == pytest.approx(29 * 2.0 / FPS)
    fuser.reset()
    p = fuser.step(joints, np.zeros(2), np.array([0.0, 0.0, 2.0]))
    assert p[0] == 0.0 and p[2] == 0.0 and p[1] == pytest.approx(-sole_heights(joints).min())
    assert fuser.resets == 1 and fuser.distance == 0.0
    for _ in range(10):
        fuser.step(joints, np.zeros(2), np.array([0.0, 0.0, 2.0]))
    fuser.restart()  # a clock jump: no step from the old stretch, the position is kept
    q = fuser.step(joints, np.zeros(2), np.array([0.0, 0.0, 2.0]))
    assert q[2] == pytest.approx(10 * 2.0 / FPS)


def sliding_double_support(frames: int, swing_deg_per_frame: float = 0.2):
    """Both feet on the floor, the pose's right hip swinging forward: its foot slides in the pose's own frame."""
    from prosip.rotations import rot_x

    local = np.broadcast_to(np.eye(3), (frames, 24, 3, 3)).copy()
    swing = np.radians(swing_deg_per_frame * np.arange(frames))
    local[:, 2] = rot_x(-swing)  # the right hip flexes ...
    local[:, 8] = rot_x(swing)  # ... and the ankle keeps the foot flat
    _, joints = builtin_body().forward(local)
    contact = np.tile([0.97, 0.9], (frames, 1))  # the left foot anchors the root, the right one is also planted
    return local, joints, contact


def test_foot_lock_pins_the_second_foot_of_a_double_support():
    from prosip.features import local_to_global

    n = 40
    local, joints, contact = sliding_double_support(n)
    root = fuse_sequence(joints, contact, np.zeros((n, 3)), FPS)
    right_toe = root + joints[:, ANCHOR_JOINTS[1]]
    assert np.linalg.norm(right_toe[-1] - right_toe[0]) > 0.05, "without the lock the right foot slides"
    locked_rot, locked = lock_feet_sequence(local, joints, root, contact, FPS)
    pinned = root + locked[:, ANCHOR_JOINTS[1]]
    np.testing.assert_allclose(pinned, np.repeat(pinned[:1], n, axis=0), atol=1e-6)
    # the corrected rotations and joints are one pose: forward kinematics of the one gives the other
    _, again = builtin_body().forward(locked_rot)
    np.testing.assert_allclose(again, locked, atol=1e-6)
    # only the right leg changed, and its foot kept its global orientation (the ankle rotation compensates)
    untouched = [j for j in range(24) if j not in LEG_CHAINS[1][:3]]
    np.testing.assert_allclose(locked_rot[:, untouched], local[:, untouched], atol=1e-12)
    g_before, g_after = local_to_global(local), local_to_global(locked_rot)
    np.testing.assert_allclose(g_after[:, [8, 11]], g_before[:, [8, 11]], atol=1e-6)
    assert not np.allclose(g_after[-1, 2], g_before[-1, 2]), "the hip was bent to hold the foot"


def test_foot_lock_axis_angle_matches_its_rotations_on_every_shepperd_branch():
    """The message's axis-angle of the bent joints (plain floats) is matrix_to_axis_angle of the returned rotations."""
    from prosip.rotations import axis_angle_to_matrix, matrix_to_axis_angle

    n = 40
    local, joints, contact = sliding_double_support(n)
    rng = np.random.default_rng(5)
    ankles = rng.standard_normal((n, 3))  # right ankle turned by up to ~180° about random axes, some near 180°
    ankles *= (np.linspace(0.2, np.pi - 1e-4, n) / np.linalg.norm(ankles, axis=-1))[:, None]
    local[:, 8] = axis_angle_to_matrix(ankles)
    _, joints = builtin_body().forward(local)
    root = fuse_sequence(joints, contact, np.zeros((n, 3)), FPS)
    lock, bent = FootLock(FPS), 0
    for i in range(n):
        axis_angle = matrix_to_axis_angle(local[i]).reshape(-1)
        rot, _, vectors, changed = lock.step_with_axis_angle(local[i], joints[i], axis_angle, root[i], contact[i])
        bent += bool(changed)
        expected = matrix_to_axis_angle(rot)
        got = vectors.reshape(24, 3)
        # near 180° the vector's sign is a free choice: compare the rotations they stand for as well
        np.testing.assert_allclose(axis_angle_to_matrix(got), rot, atol=1e-9)
        far = np.linalg.norm(expected, axis=-1) < np.pi - 1e-3
        np.testing.assert_allclose(got[far], expected[far], atol=1e-9)
    assert bent > n // 2, "the lock bent the right leg on most frames"


def test_foot_lock_lets_go_without_a_jump_and_the_correction_fades():
    n, lifted = 60, 30
    local, joints, contact = sliding_double_support(n)
    contact[lifted:, 1] = 0.05  # the network says the right foot leaves the floor ...
    root = fuse_sequence(joints, contact, np.zeros((n, 3)), FPS)
    # ... though this pose keeps it low and slow, which the default lock would take as a contact of its own
    _, locked = lock_feet_sequence(local, joints, root, contact, FPS, FootLock(FPS, pose_contact=None))
    correction = np.linalg.norm(locked[:, ANCHOR_JOINTS[1]] - joints[:, ANCHOR_JOINTS[1]], axis=-1)
    assert correction[lifted - 1] > 0.02, "held while planted"
    decay = np.exp(-1.0 / (LOCK_FADE_S * FPS))
    np.testing.assert_allclose(correction[lifted + 1:lifted + 10] / correction[lifted:lifted + 9], decay, rtol=1e-3)
    toe_world = root + locked[:, ANCHOR_JOINTS[1]]
    pose_step = np.linalg.norm(np.diff(root + joints[:, ANCHOR_JOINTS[1]], axis=0), axis=-1).max()
    largest_step = np.linalg.norm(np.diff(toe_world, axis=0), axis=-1).max()
    assert largest_step <= pose_step + (1 - decay) * correction.max() + 1e-6, "it catches up, never pops"


def test_foot_lock_never_holds_a_foot_far_from_the_pose_and_resets():
    n = 90
    local, joints, contact = sliding_double_support(n, swing_deg_per_frame=1.0)  # a long slide: 1° a frame
    root = fuse_sequence(joints, contact, np.zeros((n, 3)), FPS)
    lock = FootLock(FPS)
    _, locked = lock_feet_sequence(local, joints, root, contact, FPS, lock=lock)
    correction = np.linalg.norm(locked[:, ANCHOR_JOINTS[1]] - joints[:, ANCHOR_JOINTS[1]], axis=-1)
    assert correction.max() <= LOCK_MAX_OFFSET_M + 1e-6 and correction[-1] > 0.5 * LOCK_MAX_OFFSET_M
    assert lock.pins[1] is not None
    lock.reset()
    assert lock.pins == [None, None]
    _, joints_out, changed = lock.step(local[-1], joints[-1], root[-1], contact[-1])
    assert changed == [], "after a reset the first pose is left as it is"
    np.testing.assert_allclose(joints_out, joints[-1], atol=1e-12)
    with pytest.raises(ValueError, match="thresholds"):
        FootLock(FPS, on=0.3, off=0.5)


def test_foot_lock_on_the_pose_contact_pins_a_low_slow_foot_the_network_missed():
    """pose_contact (on by default since docs/RESULTS.md "The foot lock on the pose's own contacts"): the sliding
    right foot is on the floor and slow, so it is pinned although the network gives it no contact; fast or
    lifted, it is not; with pose_contact=None only the network's contacts pin."""
    n = 40
    local, joints, contact = sliding_double_support(n)  # the right toe slides ~0.1 m/s
    contact[:, 1] = 0.0  # the network missed the right foot's contact
    root = fuse_sequence(joints, contact, np.zeros((n, 3)), FPS)
    _, plain = lock_feet_sequence(local, joints, root, contact, FPS, FootLock(FPS, pose_contact=None))
    np.testing.assert_allclose(plain, joints, atol=1e-12)  # no contact from the network, none asked of the pose
    assert FootLock(FPS).pose_contact == LOCK_POSE_CONTACT == (0.03, 0.4)
    _, locked = lock_feet_sequence(local, joints, root, contact, FPS)
    pinned = root + locked[:, ANCHOR_JOINTS[1]]
    np.testing.assert_allclose(pinned[1:], np.repeat(pinned[1:2], n - 1, axis=0), atol=1e-6)
    _, slow_only = lock_feet_sequence(local, joints, root, contact, FPS, FootLock(FPS, pose_contact=(0.03, 0.01)))
    np.testing.assert_allclose(slow_only, joints, atol=1e-12)  # faster than 1 cm/s: not held
    lifted = root.copy()
    lifted[:, 1] += 0.05
    _, high = lock_feet_sequence(local, joints, lifted, contact, FPS, FootLock(FPS, pose_contact=(0.03, 0.4)))
    np.testing.assert_allclose(high, joints, atol=1e-12)  # 5 cm above the floor: not held
    with pytest.raises(ValueError, match="pose_contact"):
        FootLock(FPS, pose_contact=(0.0, 0.4))


def test_ground_truth_contact_and_root_velocity():
    n = 20
    world = standing_joints(n)
    world[:, [8, 11], 1] += np.linspace(0.0, 0.3, n)[:, None]  # the right foot rises (fast and high)
    world[:, [8, 11], 2] += np.linspace(0.0, 0.5, n)[:, None]
    labels = contact_labels(world, FPS)
    assert labels[:, 0].all() and not labels[5:, 1].any()
    trans = np.stack([np.zeros(n), np.zeros(n), np.arange(n) * 0.02], axis=1)  # 1.2 m/s forwards
    turn = np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])  # pelvis sensor turned 90° about y
    v = root_velocity_targets(trans, np.broadcast_to(turn, (n, 3, 3)), FPS)
    np.testing.assert_allclose(v, np.tile([-1.2, 0.0, 0.0], (n, 1)), atol=1e-9)  # R_5ᵀ v


def test_contract_round_trip_and_one_line_errors(tmp_path):
    c = TranslationContract()
    assert TranslationContract.from_json(c.to_json()).window_length == 26
    with pytest.raises(ContractError, match="contract_version"):
        TranslationContract.from_json(c.to_json().replace('"contract_version": 1', '"contract_version": 9'))
    with pytest.raises(ContractError, match="velocity_output"):
        TranslationContract.from_json(c.to_json().replace("root_sensor_mps", "world"))
    with pytest.raises(InputFileError, match="not found"):
        OnnxTranslator(tmp_path / "missing.onnx")


@pytest.fixture(scope="module")
def tiny_translation_path(tmp_path_factory):
    from prosip.models.translation import build_tiny_translation_onnx

    path = tmp_path_factory.mktemp("translation") / "tiny_translation.onnx"
    build_tiny_translation_onnx(path, seed=0)
    return path


@pytest.fixture(scope="module")
def tiny_stream_translation_path(tmp_path_factory):
    from prosip.models.translation import build_tiny_translation_onnx

    path = tmp_path_factory.mktemp("translation") / "tiny_translation_stream.onnx"
    build_tiny_translation_onnx(path, seed=0, graph="stream")
    return path


def test_streaming_graph_is_the_network_with_kept_forward_states(tmp_path):
    """One layer (the tiny network): the output of frame t is the forward LSTM over everything before it — 5
    zero embeddings and 21 copies of the first frame (the start), then frames 1 … t — and the backward LSTM
    over frames t … t+5, as the graph's schedule says (models/translation.py)."""
    import torch

    from prosip.models.translation import TINY_CONFIG, TranslationNet, TranslationNetConfig, export_translation

    torch.manual_seed(5)
    net = TranslationNet(TranslationNetConfig(**TINY_CONFIG)).eval()
    export_translation(net, tmp_path / "s.onnx", graph="stream")
    translator = OnnxTranslator(tmp_path / "s.onnx")
    assert translator.contract.graph == "translation_stream" and translator.contract.input_name == "imu_frames"
    from prosip.models.data import generate_sequences

    seq = generate_sequences(1, frames=40, seed=4)[0]
    contact, velocity = translator.predict_sequence(seq.ori, seq.acc)
    feats = torch.from_numpy(translator.features(seq.ori, seq.acc).astype(np.float32))
    padded = torch.cat([feats, feats[-1:].expand(5, -1)])
    lstm = net.lstm
    with torch.no_grad():
        e = net.embed(padded)
        forward = torch.nn.LSTM(lstm.input_size, lstm.hidden_size)
        backward = torch.nn.LSTM(lstm.input_size, lstm.hidden_size)
        for name, param in forward.named_parameters():
            param.copy_(getattr(lstm, name))
            getattr(backward, name).copy_(getattr(lstm, name + "_reverse"))
        start = torch.cat([torch.zeros(5, e.shape[1]), e[:1].expand(20, -1)])
        for t in (0, 7, 39):
            fwd = forward(torch.cat([start, e[: t + 1]]))[0][-1]
            bwd = backward(torch.flip(e[t : t + 6], [0]))[0][-1]
            out = net.head(torch.cat([fwd, bwd]))
            np.testing.assert_allclose(contact[t], torch.sigmoid(out[:2]).numpy(), atol=1e-5)
            root = np.asarray(seq.ori[t, 5], dtype=np.float64)
            np.testing.assert_allclose(velocity[t], root @ out[2:].numpy(), atol=1e-5)
    with pytest.raises(ContractError, match="one frame at a time"):
        translator.run_windows(np.zeros((1, 26, 72), np.float32))


def test_two_layer_streaming_graph_runs_frame_by_frame(tmp_path):
    import torch

    from prosip.models.translation import TranslationNet, TranslationNetConfig, export_translation

    torch.manual_seed(6)
    export_translation(TranslationNet(TranslationNetConfig(hidden=8, width=8, layers=2)), tmp_path / "s.onnx",
                       graph="stream")
    translator = OnnxTranslator(tmp_path / "s.onnx")
    assert {s["input"] for s in translator.contract.stream["states"]} == {"embed_ring", "fwd1_ring", "l1_h", "l1_c",
                                                                           "l2_h", "l2_c"}
    from prosip.models.data import generate_sequences

    seq = generate_sequences(1, frames=30, seed=5)[0]
    stream = translator.stream()
    outs = [stream.push(o, a) for o, a in zip(seq.ori, seq.acc, strict=True)]
    assert all(o is None for o in outs[:5])
    outs = [o for o in outs if o is not None] + stream.flush()
    assert len(outs) == 30 and all(((o.contact > 0) & (o.contact < 1)).all() for o in outs)
    contact, velocity = translator.predict_sequence(seq.ori, seq.acc)
    np.testing.assert_allclose(np.stack([o.contact for o in outs]), contact, atol=1e-6)
    with pytest.raises(ProsipError, match="1 or 2 LSTM layers"):
        export_translation(TranslationNet(TranslationNetConfig(hidden=8, width=8, layers=3)), tmp_path / "x.onnx",
                           graph="stream")


@pytest.mark.parametrize("layers", [1, 2])
def test_training_schedule_computes_what_the_streaming_graph_outputs(tmp_path, layers):
    """`stream_outputs` (the streaming schedule the trainer runs) against the exported streaming graph run frame by
    frame: the same outputs once the graph's start-up (its zero rings and copies of the first frame) has
    faded from the kept states, and different from the windowed network's, which restarts at every window."""
    import torch

    from prosip.models.data import generate_sequences
    from prosip.models.translation import TranslationNet, TranslationNetConfig, export_translation, stream_outputs

    torch.manual_seed(6)
    net = TranslationNet(TranslationNetConfig(hidden=8, width=8, layers=layers)).eval()
    export_translation(net, tmp_path / "s.onnx", graph="stream")
    translator = OnnxTranslator(tmp_path / "s.onnx")
    seq = generate_sequences(1, frames=160, seed=5)[0]
    contact, velocity = translator.predict_sequence(seq.ori, seq.acc)
    feats = torch.from_numpy(translator.features(seq.ori, seq.acc).astype(np.float32))
    with torch.no_grad():
        logits, root_velocity = stream_outputs(net, feats[None])
        windowed = torch.sigmoid(net(feats[None])[0][0]).numpy()
    assert logits.shape == (1, 155, 2) and root_velocity.shape == (1, 155, 3)
    steady = slice(60, 155)
    np.testing.assert_allclose(torch.sigmoid(logits[0, steady]).numpy(), contact[steady], atol=1e-5)
    rotated = np.einsum("tij,tj->ti", np.asarray(seq.ori[steady, 5], np.float64), root_velocity[0, steady].numpy())
    np.testing.assert_allclose(rotated, velocity[steady], atol=1e-5)
    assert np.abs(windowed[steady] - contact[steady]).max() > 1e-3


def test_streaming_schedule_training_resumes_and_exports_the_streaming_graph(tmp_path, capsys):
    """--sequence trains on the streaming schedule from --init's weights; a stopped and resumed run equals the
    uninterrupted one, and --export writes the streaming graph."""

    from prosip.models.translation import read_checkpoint, train, train_main

    cache = walking_cache(tmp_path / "walk.npz")
    base = ["-o", str(tmp_path / "a"), "--steps", "6", "--batch", "4", "--width", "8", "--hidden", "8",
            "--val-subjects", "s1", "--sequence", "40", "--spans", "5,30"]
    assert train_main([str(cache), *base, "--export", str(tmp_path / "a.onnx")]) == 0
    translator = OnnxTranslator(tmp_path / "a.onnx")
    assert translator.contract.graph == "translation_stream"
    first = read_checkpoint(tmp_path / "a" / "last.pt")
    assert first["summary"]["options"]["sequence"] == 40 and first["summary"]["options"]["spans"] == [5, 30]
    from prosip.models.translation import TrainOptions

    options = dict(cache=str(cache), batch=4, steps=6, width=8, hidden=8, val_subjects=("s1",), sequence=40,
                   spans=(5, 30), init=str(tmp_path / "a" / "last.pt"), eval_every=3, checkpoint_every=1)
    whole = train(TrainOptions(out_dir=str(tmp_path / "whole"), **options), progress=False)
    train(TrainOptions(out_dir=str(tmp_path / "part"), stop_after=2, **options), progress=False)
    resumed = train(TrainOptions(out_dir=str(tmp_path / "part"), **options), resume=True, progress=False)
    assert whole["steps"] == resumed["steps"] == 6
    started = first["model_state"]
    a = read_checkpoint(tmp_path / "whole" / "last.pt")["model_state"]
    b = read_checkpoint(tmp_path / "part" / "last.pt")["model_state"]
    for key in a:
        np.testing.assert_allclose(a[key].numpy(), b[key].numpy(), atol=1e-5)
    assert max(float((a[key] - started[key]).abs().max()) for key in a) > 1e-4  # it trained, from --init's weights
    assert whole["best_val"]["velocity_rmse_m_s"] > 0
    wider = ["-o", str(tmp_path / "c"), "--steps", "1", "--width", "16", "--hidden", "8"]
    assert train_main([str(cache), *wider, "--init", str(tmp_path / "a" / "last.pt")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "differs from this run's" in err and "--width" in err


def test_pose_model_is_refused_as_translation_model(tiny_model_path):
    with pytest.raises(InputFileError, match="prosip_translation_contract.*pose model"):
        OnnxTranslator(tiny_model_path)


def test_stream_equals_whole_sequence(tiny_translation_path):
    from prosip.models.data import generate_sequences

    seq = generate_sequences(1, frames=50, seed=3)[0]
    translator = OnnxTranslator(tiny_translation_path)
    contact, velocity = translator.predict_sequence(seq.ori, seq.acc)
    assert contact.shape == (50, 2) and velocity.shape == (50, 3)
    assert ((contact > 0) & (contact < 1)).all()
    stream = translator.stream()
    outs = [o for o in (stream.push(o, a) for o, a in zip(seq.ori, seq.acc, strict=True)) if o is not None]
    outs += stream.flush()
    assert len(outs) == 50
    np.testing.assert_allclose(np.stack([o.contact for o in outs]), contact, atol=1e-6)
    np.testing.assert_allclose(np.stack([o.velocity for o in outs]), velocity, atol=1e-6)


def walking_cache(path, sequences: int = 6, frames: int = 150, straight: bool = False):
    """Generated motions with a root trajectory (1 m/s along the body's heading, or along x when `straight`),
    as a real cache file."""
    from prosip.models.data import generate_sequences
    from prosip.motion.cache import save_cache

    seqs = generate_sequences(sequences, frames=frames, seed=1, subjects=3)
    for k, s in enumerate(seqs):
        heading = s.ori[:, 5] @ np.array([0.0, 0.0, 1.0])
        heading[:, 1] = 0.0
        if straight:
            heading = np.repeat([[1.0, 0.0, 0.0]], len(heading), axis=0)
        s.trans[:] = np.cumsum(heading / FPS, axis=0) + [0.0, 0.95, 0.0]
        s.meta["split"] = "test" if k == 0 else "train"
    save_cache(path, seqs)
    return path


def test_training_is_resumable_and_exports(tmp_path):
    from prosip.models.translation import TrainOptions, load_net, read_checkpoint, train

    cache = walking_cache(tmp_path / "walk.npz")
    base = dict(cache=str(cache), batch=8, steps=8, eval_every=4, checkpoint_every=2, val_subjects=("s1",))
    whole = train(TrainOptions(out_dir=str(tmp_path / "whole"), **base), progress=False)
    assert whole["steps"] == 8 and whole["data"]["val_subjects"] == ["s1"]
    part = train(TrainOptions(out_dir=str(tmp_path / "part"), stop_after=3, **base), progress=False)
    assert part["steps"] == 3 and part["stop_reason"] == "stop_after"
    resumed = train(TrainOptions(out_dir=str(tmp_path / "part"), **base), resume=True, progress=False)
    assert resumed["steps"] == 8
    a = read_checkpoint(tmp_path / "whole" / "last.pt")["model_state"]
    b = read_checkpoint(tmp_path / "part" / "last.pt")["model_state"]
    for key in a:  # the resumed run drew the same batches and made the same updates
        np.testing.assert_allclose(a[key].numpy(), b[key].numpy(), atol=1e-5)
    net, _ = load_net(tmp_path / "whole" / "best.pt")
    from prosip.models.translation import export_translation

    contract = export_translation(net, tmp_path / "t.onnx", training={"steps": 8})
    assert OnnxTranslator(tmp_path / "t.onnx").contract.training["steps"] == 8 == contract.training["steps"]


@pytest.mark.parametrize("layers", [1, 2, 3])
def test_exported_graph_computes_the_network_at_its_read_index(tmp_path, layers):
    """The deploy graph's shortened last layer is the same function as the whole BiLSTM read at index 20."""
    import torch

    from prosip.models.translation import TranslationNet, TranslationNetConfig, export_translation

    torch.manual_seed(layers)
    net = TranslationNet(TranslationNetConfig(hidden=8, width=8, layers=layers)).eval()
    windows = np.random.default_rng(layers).standard_normal((5, 26, net.cfg.input_features)).astype(np.float32)
    with torch.no_grad():
        logits, velocity = net(torch.from_numpy(windows))
    export_translation(net, tmp_path / "t.onnx")
    contact, root_velocity = OnnxTranslator(tmp_path / "t.onnx").run_windows(windows)
    np.testing.assert_allclose(contact, torch.sigmoid(logits[:, 20]).numpy(), atol=1e-6)
    np.testing.assert_allclose(root_velocity, velocity[:, 20].numpy(), atol=1e-5)
    # written node by node: one LSTM node per lower layer and two for the last, no shape arithmetic
    import onnx

    ops = [n.op_type for n in onnx.load(tmp_path / "t.onnx").graph.node]
    assert ops.count("LSTM") == layers + 1 and not {"Shape", "ConstantOfShape", "Gather"} & set(ops)


def test_training_pools_caches_and_validates_on_their_val_splits(tmp_path):
    from prosip.models.translation import TrainOptions, train

    first, second = walking_cache(tmp_path / "a.npz"), walking_cache(tmp_path / "b.npz", sequences=4)
    for path in (first, second):  # give each cache a validation split, as prosip-prepare does per dataset
        from prosip.motion.cache import load_sequences, save_cache

        seqs = load_sequences(path)
        seqs[-1].meta["split"] = "val"
        save_cache(path, seqs)
    summary = train(TrainOptions(cache=(str(first), str(second)), out_dir=str(tmp_path / "run"), batch=8, steps=2,
                                 eval_every=2, val_split="val", weights=(0.7, 0.3)), progress=False)
    data = summary["data"]
    assert data["weights"] == [0.7, 0.3]
    assert data["per_cache"] == {"a.npz": {"train_sequences": 4, "val_sequences": 1},
                                 "b.npz": {"train_sequences": 2, "val_sequences": 1}}
    assert data["train_sequences"] == 6 and data["val_sequences"] == 2 and data["val_split"] == "val"


def test_training_sizes_the_network_as_asked_and_the_export_serves_it(tmp_path):
    from prosip.models.translation import TrainOptions, load_net, train
    from prosip.translation import OnnxTranslator

    cache = walking_cache(tmp_path / "walk.npz", sequences=3)
    out = tmp_path / "run"
    summary = train(TrainOptions(cache=(str(cache),), out_dir=str(out), batch=4, steps=2, eval_every=2, width=12,
                                 hidden=10), progress=False)
    net, _ = load_net(out / "best.pt")
    assert net.cfg.width == 12 and net.cfg.hidden == 10
    assert summary["parameters"] == sum(p.numel() for p in net.parameters())
    from prosip.models.translation import export_translation

    export_translation(net, tmp_path / "t.onnx")
    translator = OnnxTranslator(tmp_path / "t.onnx")
    assert translator.contract.model["width"] == 12 and translator.contract.model["hidden"] == 10


def _loss_with_velocity_error(window_past: int, error):
    """translation_loss of a tiny network against targets that differ from its prediction by `error` (m/s)."""
    import torch

    from prosip.models.translation import TINY_CONFIG, TranslationNet, TranslationNetConfig, translation_loss

    torch.manual_seed(0)
    net = TranslationNet(TranslationNetConfig(**TINY_CONFIG, window_past=window_past))
    x = torch.randn(4, net.cfg.window, net.cfg.input_features, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        _, pred = net(x)
        err = torch.tensor(np.array(error(pred.shape)), dtype=pred.dtype)
        return err, translation_loss(net, x, torch.zeros(*pred.shape[:2], 2), pred - err, window_past)


def test_accumulated_displacement_loss_of_the_default_window():
    rng = np.random.default_rng(2)
    err, terms = _loss_with_velocity_error(20, lambda shape: rng.normal(size=shape))
    expected = sum(float((err[:, 21 - n : 21].sum(dim=1) / FPS).square().sum(-1).mean()) / n for n in (5, 10, 20))
    np.testing.assert_allclose(float(terms["cumulative"]), expected, rtol=1e-5)
    total = float(terms["contact"]) + float(terms["velocity"]) + 10.0 * expected
    np.testing.assert_allclose(float(terms["loss"]), total, rtol=1e-5)


@pytest.mark.parametrize("window_past, spans", [(20, (5, 10, 20)), (10, (5, 10, 11)), (5, (5, 6, 6))])
def test_accumulated_displacement_spans_stop_at_the_window_start(window_past, spans):
    """A constant 1 m/s error over m frames is m/60 m of displacement: (m/60)² / m = m/3600 per span; a span
    longer than the frames up to the read index takes the frames there are (no wrap-around to the future)."""
    _, terms = _loss_with_velocity_error(window_past, lambda shape: np.broadcast_to([1.0, 0.0, 0.0], shape))
    np.testing.assert_allclose(float(terms["cumulative"]), sum(spans) / FPS**2, rtol=1e-5)


def test_batches_mix_the_caches_at_the_given_ratio_not_by_size():
    from prosip.models.translation import TranslationExamples, mixed_window_batch

    def part(value: float, frames: int) -> TranslationExamples:
        return TranslationExamples([np.full((frames, 72), value, np.float32)], [np.zeros((frames, 2), np.float32)],
                                   [np.zeros((frames, 3), np.float32)])

    big, small = part(1.0, 5000), part(2.0, 40)  # 125 times the frames, a quarter of the batch
    x, c, v = mixed_window_batch([big, small], (0.75, 0.25), np.random.default_rng(0), 16, 26)
    assert x.shape == (16, 26, 72) and c.shape == (16, 26, 2) and v.shape == (16, 26, 3)
    origin = x[:, 0, 0]  # the first feature is not the turned R_5 block
    assert (origin == 1.0).sum() == 12 and (origin == 2.0).sum() == 4
    with pytest.raises(ProsipError, match="non-negative"):
        mixed_window_batch([big, small], (-1.0, 1.0), np.random.default_rng(0), 16, 26)


def test_evaluation_reports_every_table(tmp_path, tiny_translation_path):
    from prosip.evaluation.translation import main, window_errors

    truth = np.stack([np.arange(200) * 0.01, np.zeros(200), np.zeros(200)], axis=1)
    still = np.zeros_like(truth)
    np.testing.assert_allclose(window_errors(still, truth, 60, 15), 0.6, atol=1e-9)  # zero velocity: distance walked
    np.testing.assert_allclose(window_errors(truth + 3.0, truth, 60, 15), 0.0, atol=1e-9)  # first-frame alignment
    cache = walking_cache(tmp_path / "walk.npz", sequences=3, frames=700)
    out = tmp_path / "eval"
    assert main(["--cache", str(cache), "--split", "test", "--model", str(tiny_translation_path), "--true-pose",
                 "--out", str(out)]) == 0
    import json

    report = json.loads((out / "translation.json").read_text())
    overall = report["overall"]
    assert set(overall["window_error_cm"]) == {"fused", "network velocity", "zero velocity", "double integration"}
    assert overall["window_error_cm"]["zero velocity"]["1s"] == pytest.approx(100.0, rel=0.02)  # 1 m/s
    assert {"fixed height", "fused", "network velocity", "mocap (truth)"} <= set(overall["floor_cm"])
    assert overall["floor_cm"]["fused"]["penetration"] < 0.5  # the fusion never puts a foot under the floor
    assert (out / "translation_topdown.png").stat().st_size > 5000
    assert "| fused |" in (out / "translation.md").read_text()
    assert "| fused + foot lock |" in (out / "translation.md").read_text()
    lock = overall["floor_cm"]["fused + foot lock"]
    assert lock["penetration"] < 0.5 and overall["skating_cm_s"]["fused + foot lock"] is not None
    cost = overall["foot_lock_cost"]
    assert cost["pose"]["leg_angle_deg"] == pytest.approx(0.0, abs=1e-3), "the true pose has no leg error"
    assert cost["foot lock"]["leg_angle_deg"] >= 0.0 and cost["foot lock"]["joint_position_cm"] >= 0.0
    assert report["max_flight_s"] == pytest.approx(0.5)  # the daemon's fusion unless asked otherwise


def test_evaluation_max_flight_and_lock_pose_contact_options(tmp_path, tiny_translation_path, capsys):
    import json

    from prosip.evaluation.translation import main

    cache = walking_cache(tmp_path / "walk.npz", sequences=1, frames=300)
    out = tmp_path / "eval"
    assert main(["--cache", str(cache), "--split", "test", "--model", str(tiny_translation_path), "--true-pose",
                 "--out", str(out), "--max-flight", "none"]) == 0
    assert json.loads((out / "translation.json").read_text())["max_flight_s"] is None
    capsys.readouterr()
    for bad in ("-1", "soon"):
        with pytest.raises(SystemExit) as exit_info:
            main(["--cache", str(cache), "--max-flight", bad])
        assert exit_info.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert "--max-flight" in err[-1] and bad in err[-1]
    assert main(["--cache", str(cache), "--split", "test", "--model", str(tiny_translation_path), "--true-pose",
                 "--out", str(out)]) == 0
    assert json.loads((out / "translation.json").read_text())["lock_pose_contact"] == [0.03, 0.4]  # the default
    assert main(["--cache", str(cache), "--split", "test", "--model", str(tiny_translation_path), "--true-pose",
                 "--out", str(out), "--lock-pose-contact", "none"]) == 0
    assert json.loads((out / "translation.json").read_text())["lock_pose_contact"] is None
    capsys.readouterr()
    for bad in ("0.03", "0,0.4", "low,slow"):
        with pytest.raises(SystemExit):
            main(["--cache", str(cache), "--lock-pose-contact", bad])
        assert "--lock-pose-contact" in capsys.readouterr().err.strip().splitlines()[-1]


def test_evaluation_every_option_holds_the_network_outputs_between_frames(tmp_path, tiny_translation_path, capsys):
    import json

    from prosip.evaluation.translation import main, run

    cache = walking_cache(tmp_path / "walk.npz", sequences=1, frames=300)
    every1, _ = run(str(cache), "test", tiny_translation_path, true_pose=True)
    again, _ = run(str(cache), "test", tiny_translation_path, true_pose=True, every=1)
    every4, _ = run(str(cache), "test", tiny_translation_path, true_pose=True, every=4)
    assert again["overall"] == every1["overall"] and "translation_every" not in every1
    assert every4["translation_every"] == 4 and every4["overall"] != every1["overall"]
    out = tmp_path / "eval"
    assert main(["--cache", str(cache), "--split", "test", "--model", str(tiny_translation_path), "--true-pose",
                 "--out", str(out), "--every", "4"]) == 0
    assert json.loads((out / "translation.json").read_text())["overall"] == json.loads(json.dumps(every4["overall"]))
    capsys.readouterr()
    with pytest.raises(SystemExit):
        main(["--cache", str(cache), "--every", "0"])
    assert "--every" in capsys.readouterr().err.strip().splitlines()[-1]


def test_fusion_variants_tool_scores_the_shipped_fusion_as_the_evaluation_does(tmp_path, tiny_model_path,
                                                                             tiny_translation_path, capsys):
    """prosip.tools.fusion_variants (the not-kept fusion rules of docs/RESULTS.md): its "shipped" row is
    prosip-eval-translation's fused root on the same outputs, every variant gets a row, --strides, --sources
    and --plot produce their tables and figure."""
    import json

    from prosip.evaluation.translation import main as evaluate
    from prosip.tools.fusion_variants import SOURCES, VARIANTS
    from prosip.tools.fusion_variants import main as variants

    cache = walking_cache(tmp_path / "walk.npz", sequences=2, frames=700, straight=True)
    common = ["--cache", str(cache), "--split", "test", "--model", str(tiny_translation_path)]
    assert evaluate([*common, "--pose-model", str(tiny_model_path), "--out", str(tmp_path / "eval")]) == 0
    fused = json.loads((tmp_path / "eval" / "translation.json").read_text())["overall"]["window_error_cm"]["fused"]
    capsys.readouterr()
    assert variants([*common, "--pose-model", str(tiny_model_path)]) == 0
    rows = {line.split("|")[1].strip(): line.split("|")[2:-1] for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and not line.startswith("| fusion")}
    assert set(rows) == set(VARIANTS)
    assert float(rows["shipped"][0]) == pytest.approx(fused["1s"], abs=0.01)
    assert float(rows["shipped"][1]) == pytest.approx(fused["2s"], abs=0.01)
    assert variants([*common, "--pose-model", str(tiny_model_path), "--strides"]) == 0
    pooled = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| **all** |")]
    assert pooled  # the walks go somewhere in a straight line
    assert variants([*common, "--pose-model", str(tiny_model_path), "--sources"]) == 0
    shares = {line.split("|")[1].strip(): float(line.split("|")[2]) for line in capsys.readouterr().out.splitlines()
              if line.startswith("| ") and not line.startswith("| the fusion")}
    assert set(shares) == set(SOURCES)
    fused_share = float(pooled[0].split("|")[3].strip(" *"))  # the same fused root, pooled the same way
    assert shares["pose model, network contact, network velocity (shipped)"] == pytest.approx(fused_share, abs=1e-3)
    assert all(np.isfinite(v) for v in shares.values())  # (these generated walks glide: no row is near 1)
    from prosip.motion.cache import load_sequences

    name = next(iter(load_sequences(cache, split="test"))).name
    figure = tmp_path / "one.png"
    assert variants([*common, "--pose-model", str(tiny_model_path), "--plot", name, "--figure", str(figure)]) == 0
    assert figure.stat().st_size > 5000
    assert variants([*common, "--pose-model", str(tiny_model_path), "--plot", "nope", "--figure", str(figure)]) == 2
    assert "no sequence 'nope'" in capsys.readouterr().err


# --- the daemon runs the stage beside the pose model -------------------------------------------------
def run_daemon(cfg, reset_after: int | None = None):
    """The pipeline in-process on a real socket; optionally a reset request after `reset_after` poses."""
    def hook_reset(pipeline) -> None:  # the request arrives (as from SIGUSR1) just before pose `reset_after`
        publish = pipeline._publish

        def publish_with_reset(*args):
            if pipeline.seq == reset_after:
                pipeline.reset_translation()
            publish(*args)

        pipeline._publish = publish_with_reset

    return run_pipeline(cfg, prepare=hook_reset if reset_after is not None else None)


@pytest.mark.parametrize("graph", ["window", "stream"])
def test_daemon_publishes_the_fused_root_of_the_offline_stage(tiny_model_path, tiny_translation_path,
                                                              tiny_stream_translation_path, graph):
    from prosip.drivers.mock import MockDevice
    from prosip.poser import OnnxPoser

    if graph == "stream":  # the streaming translation graph: the daemon and the evaluator run the same runner
        tiny_translation_path = tiny_stream_translation_path

    poses, statuses, pipeline = run_daemon(mock_config(tiny_model_path, tiny_translation_path))
    truth = MockDevice(fast=True, loop=False).truth
    start = pipeline._capture_needed
    assert len(poses) == len(truth.ori) - start
    assert all(p["v"] == 2 and len(p["trans"]) == 3 and len(p["contact"]) == 2 for p in poses)
    local = OnnxPoser(tiny_model_path).predict_sequence(truth.ori[start:], truth.acc[start:])
    _, joints = builtin_body().forward(local)
    contact, velocity = OnnxTranslator(tiny_translation_path).predict_sequence(truth.ori[start:], truth.acc[start:])
    offline = RootFuser(FPS)
    expected = fuse_sequence(joints, contact, velocity, FPS, offline)
    got = np.array([p["trans"] for p in poses])
    np.testing.assert_allclose(got, expected, atol=2e-4)  # float32 graph, rounded to 0.01 mm on the wire
    np.testing.assert_allclose([p["contact"] for p in poses], contact, atol=2e-4)
    # the legs as the offline foot lock bends them (joints and axis-angle of the message agree with it)
    from prosip.rotations import matrix_to_axis_angle

    locked_rot, locked = lock_feet_sequence(local, joints, expected, contact, FPS)
    np.testing.assert_allclose([p["joints"] for p in poses], locked.reshape(len(poses), -1), atol=2e-4)
    published = np.array([p["pose"] for p in poses]).reshape(-1, 24, 3)
    np.testing.assert_allclose(published, matrix_to_axis_angle(locked_rot), atol=2e-4)
    assert statuses[-1]["translation"]["foot_lock"] is True
    assert np.ptp(got[:, [0, 2]], axis=0).max() > 0.01, "the body moves"
    last = statuses[-1]["translation"]
    assert last["path"] == str(tiny_translation_path) and last["resets"] == 0
    np.testing.assert_allclose(last["position"], got[-1], atol=1e-3)
    assert last["long_flight_poses"] == offline.long_flight_frames


def test_reset_request_puts_the_next_pose_at_the_origin(tiny_model_path, tiny_translation_path):
    poses, statuses, _ = run_daemon(mock_config(tiny_model_path, tiny_translation_path), reset_after=40)
    trans = np.array([p["trans"] for p in poses])
    moved = np.hypot(trans[:, 0], trans[:, 2])
    assert moved[39] > 0.0 and moved[40] == 0.0, "the pose after the request stands at the origin"
    assert moved[-1] > 0.0, "and moves on from there"
    assert statuses[-1]["translation"]["resets"] == 1


def test_schema_version_1_and_no_stage(tiny_model_path, tiny_translation_path):
    from prosip.daemon.pipeline import Pipeline
    from prosip.daemon.publisher import pose_payload
    from prosip.types import PoseFrame

    pose = PoseFrame(seq=0, time=0.0, local_rot=np.broadcast_to(np.eye(3), (24, 3, 3)), joints=np.zeros((24, 3)),
                     stale=np.zeros(6, bool), latency_ms=1.0, root_pos=np.array([1.0, 0.9, 2.0]),
                     contact=np.array([0.9, 0.1]))
    v2, v1 = pose_payload(pose), pose_payload(pose, 1)
    assert v2["v"] == 2 and v2["trans"] == [1.0, 0.9, 2.0] and v2["contact"] == [0.9, 0.1]
    assert v1["v"] == 1 and set(v1) == {"v", "seq", "t", "pose", "joints", "stale", "latency_ms"}
    old = run_daemon(mock_config(tiny_model_path, tiny_translation_path, schema_version=1))[0]
    assert old and all(p["v"] == 1 and "trans" not in p for p in old[:5])
    pipeline = Pipeline(mock_config(tiny_model_path, None))  # a pose model of the user's own: no stage
    assert pipeline.translator is None and pipeline.status()["translation"] is None


def test_the_packaged_pose_models_run_the_packaged_translation_stage():
    from prosip.daemon.pipeline import Pipeline, default_model_path
    from prosip.translation import default_translation_path

    for name in ("default.onnx", "commercial.onnx"):
        pipeline = Pipeline(mock_config(default_model_path().parent / name, None))
        assert pipeline.translator is not None and pipeline.translator.path == default_translation_path(), name


def test_longer_past_runs_in_lockstep_and_another_delay_is_refused(tiny_model_path, tmp_path):
    from prosip.daemon.pipeline import Pipeline
    from prosip.models.data import generate_sequences
    from prosip.models.translation import build_tiny_translation_onnx
    from prosip.translation import TRANSLATION_METADATA_KEY

    longer = tmp_path / "past40.onnx"
    build_tiny_translation_onnx(longer, window_past=40)
    translator = OnnxTranslator(longer)
    assert translator.window_length == 46 and translator.delay == 5
    seq = generate_sequences(1, frames=70, seed=2)[0]
    contact, _ = translator.predict_sequence(seq.ori, seq.acc)
    stream = translator.stream()
    outs = [o for o in (stream.push(o, a) for o, a in zip(seq.ori, seq.acc, strict=True)) if o is not None]
    outs += stream.flush()
    np.testing.assert_allclose(np.stack([o.contact for o in outs]), contact, atol=1e-6)
    assert Pipeline(mock_config(tiny_model_path, longer)).translator is not None  # same delay: accepted
    import onnx  # a contract that reads the window's last frame (delay 0) cannot run beside the pose model

    proto = onnx.load(str(longer))
    entry = next(e for e in proto.metadata_props if e.key == TRANSLATION_METADATA_KEY)
    entry.value = entry.value.replace('"output_time_index": 40', '"output_time_index": 45')
    onnx.save(proto, str(tmp_path / "delay0.onnx"))
    with pytest.raises(ContractError, match="delay0.onnx: .*cannot run in lockstep"):
        Pipeline(mock_config(tiny_model_path, tmp_path / "delay0.onnx"))
    with pytest.raises(InputFileError, match="missing.onnx: translation model file not found"):
        Pipeline(mock_config(tiny_model_path, tmp_path / "missing.onnx"))


def test_config_file_keys(tmp_path):
    from prosip.daemon.config import config_from_dict, validate

    cfg = config_from_dict({"model": {"translation": "walk.onnx"}, "publisher": {"schema_version": 1}})
    assert str(cfg.translation) == "walk.onnx" and cfg.translation_enabled and cfg.schema_version == 1
    off = config_from_dict({"model": {"translation": False}})
    assert off.translation is None and not off.translation_enabled
    bad = config_from_dict({"publisher": {"schema_version": 3}})
    with pytest.raises(Exception, match="schema_version must be 1 or 2"):
        validate(bad)
    assert config_from_dict({}).foot_lock and not config_from_dict({"model": {"foot_lock": False}}).foot_lock
    with pytest.raises(Exception, match="model.foot_lock: expected bool"):
        config_from_dict({"model": {"foot_lock": "no"}})


def test_no_foot_lock_publishes_the_legs_as_the_pose_model_gives_them(tiny_model_path, tiny_translation_path):
    import argparse

    from prosip.daemon.config import add_arguments, build_config

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert not build_config(parser.parse_args(["--no-foot-lock"]), devices=mock_config(None).devices).foot_lock
    locked, locked_status, _ = run_daemon(mock_config(tiny_model_path, tiny_translation_path))
    free, free_status, _ = run_daemon(mock_config(tiny_model_path, tiny_translation_path, foot_lock=False))
    np.testing.assert_allclose([p["trans"] for p in free], [p["trans"] for p in locked], atol=1e-6)
    bent = locked_status[-1]["translation"]["foot_locked_poses"]
    off = free_status[-1]["translation"]
    assert off["foot_lock"] is False and off["foot_locked_poses"] == 0
    differ = sum(not np.allclose(a["joints"], b["joints"], atol=1e-6) for a, b in zip(locked, free, strict=True))
    assert bent > 0 and differ == bent, "exactly the poses the lock bent differ"


def test_sigusr1_resets_the_running_daemon(tiny_model_path, tiny_translation_path):
    import signal
    import time

    from clients_support import RealDaemon

    from prosip.clients.posestream import iter_messages, open_subscriber

    with RealDaemon(tiny_model_path, "--translation-model", str(tiny_translation_path),
                    "--calibrate-on-start") as daemon:
        import zmq

        sock = open_subscriber(zmq.Context.instance(), daemon.endpoint)
        sent_at, resets = None, None
        deadline = time.monotonic() + 30
        for topic, msg in iter_messages(sock, timeout_s=20):
            if topic == "pose" and sent_at is None and msg["seq"] >= 30:
                daemon.proc.send_signal(signal.SIGUSR1)
                sent_at = msg["seq"]
            if topic == "status" and sent_at is not None and msg["translation"]["resets"] >= 1:
                resets = msg["translation"]["resets"]
                break
            if time.monotonic() > deadline:
                break
        sock.close()
        log = daemon.stop()
    assert sent_at is not None and resets == 1, log


# --- downstream: VMC and the exports carry the translation -------------------------------------------
def test_vmc_root_walks_and_hips_keep_the_pelvis_height():
    from clients_support import pose_message, wave_pose

    from prosip.clients.posestream import decode_pose
    from prosip.clients.vmc import VmcSender

    frame = decode_pose(pose_message(0, 0.0, wave_pose(0.2), trans=np.array([0.5, 0.91, 2.0])))
    assert frame.root_pos is not None and frame.contact is None
    sender = VmcSender("127.0.0.1", 9)  # built, not sent
    contents = [m for bundle in sender.bundles(frame, frame.root_pos) for m in bundle]  # split under the MTU
    messages = {m.address: m.params for m in contents}
    np.testing.assert_allclose(messages["/VMC/Ext/Root/Pos"][1:4], [-0.5, 0.0, 2.0], atol=1e-6)  # Unity x flips
    bones = [m.params for m in contents if m.address == "/VMC/Ext/Bone/Pos"]
    hips = next(p for p in bones if p[0] == "Hips")
    np.testing.assert_allclose(hips[1:4], [0.0, 0.91, 0.0], atol=1e-6)


def test_recording_export_carries_the_root_translation(tmp_path, tiny_model_path, tiny_translation_path):
    from clients_support import RealDaemon

    from prosip.clients.export_motion import main as export_main
    from prosip.clients.export_motion import recording_to_clip
    from prosip.motion.bvh import read_bvh

    recording = tmp_path / "walk.prosiprec"
    with RealDaemon(tiny_model_path, "--record", str(recording), "--translation-model",
                    str(tiny_translation_path)) as daemon:
        from prosip.clients.posestream import capture

        assert capture(daemon.endpoint, tmp_path / "live.posestream", frames=60, idle_timeout_s=30) == 60
        daemon.stop()
    out_bvh, out_npz = tmp_path / "walk.bvh", tmp_path / "walk.npz"
    assert export_main([str(recording), "--model", str(tiny_model_path), "--translation-model",
                        str(tiny_translation_path), "-o", str(out_bvh), "-o", str(out_npz)]) == 0
    clip = recording_to_clip(recording, tiny_model_path, None, translation=tiny_translation_path)
    assert clip.meta["has_trans"] and np.ptp(clip.trans[:, [0, 2]], axis=0).max() > 1e-3, "the root moves"
    motion = read_bvh(out_bvh)
    np.testing.assert_allclose(motion.root_pos, clip.trans, atol=1e-4)  # metres, BVH in M
    with np.load(out_npz) as data:  # AMASS z-up: (x, y, z)_M -> (x, -z, y)
        np.testing.assert_allclose(data["trans"], clip.trans @ np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0.0]]),
                                   atol=1e-6)


@pytest.mark.slow
def test_viewer_walks_the_body_over_the_floor_in_chromium(tmp_path):
    """A captured walk with translation and contact, played in the viewer: the body moves, the feet show contact."""
    from clients_support import pose_message, wave_pose
    from test_clients_viewer import ViewerThread, body_pixels, page, screenshot

    from prosip.clients.posestream import CaptureWriter
    from prosip.clients.viewer import capture_messages

    path = tmp_path / "walk.posestream"
    with CaptureWriter(path, "test") as writer:
        for seq in range(240):  # 4 s walking 1 m/s forwards, left/right feet alternating
            msg = pose_message(seq, seq / 60, wave_pose(seq / 60), trans=np.array([0.0, 0.93, seq / 60]))
            left = (seq // 30) % 2 == 0
            msg.update(v=2, contact=[0.9 if left else 0.1, 0.1 if left else 0.9])
            writer.write("pose", msg)
    with ViewerThread(lambda: capture_messages(path), source="capture") as viewer, \
            page(viewer.url, tmp_path / "profile") as tools:  # skips without chromium (CI installs it)
        tools.wait_for("window.prosip && window.prosip.webgl && window.prosip.frames > 20", timeout=60)
        tools.wait_for("window.prosip.root && window.prosip.root[2] > 1.0", timeout=30)
        contact = tools.evaluate("window.prosip.contact")
        text = tools.evaluate("document.getElementById('contact').textContent")
        root_text = tools.evaluate("document.getElementById('root').textContent")
        shot, _ = screenshot(tools)
        errors = tools.evaluate("window.prosip.errors")
    assert errors == [], "no script error in the page"
    assert contact is not None and len(contact) == 2 and ("●" in text and "○" in text), text
    assert root_text.endswith(" m") and root_text != "–"
    assert body_pixels(shot).sum() > 2000, "the camera follows the walking body: it is still in view"


def test_viewer_camera_comes_back_with_the_body_when_the_translation_stops(tmp_path):
    """A walk with translation, then the same stream without it (a v1 stream, a daemon restarted with
    --no-translation): the camera follows the walking body, and when the body is drawn at the origin again the
    camera comes back with it."""
    from clients_support import pose_message, wave_pose
    from test_clients_viewer import ViewerThread, page

    from prosip.clients.posestream import CaptureWriter
    from prosip.clients.viewer import capture_messages

    path = tmp_path / "walk_then_still.posestream"
    with CaptureWriter(path, "test") as writer:
        for seq in range(720):  # 2 s walking 1 m/s forwards, then 10 s on the spot without translation
            walking = seq < 120
            trans = np.array([0.0, 0.93, seq / 60]) if walking else None
            writer.write("pose", pose_message(seq, seq / 60, wave_pose(seq / 60), trans=trans))
    with ViewerThread(lambda: capture_messages(path), source="capture") as viewer, \
            page(viewer.url, tmp_path / "profile") as tools:  # skips without chromium (CI installs it)
        # walking (more than 1 m out), the camera looks at the body, however late the page drew its first pose (a
        # viewer joining a walk in progress); a slow page may be in the still part of the loop: the walk comes again
        tools.wait_for("window.prosip && window.prosip.webgl && window.prosip.root && window.prosip.root[2] > 1.0"
                       " && Math.abs(window.prosip.target[1] - window.prosip.root[2]) < 0.01", timeout=60)
        tools.wait_for("window.prosip.root === null && window.prosip.drawn > 0", timeout=30)
        tools.wait_for("window.prosip.root === null && Math.hypot(...window.prosip.target) < 0.01", timeout=30)
        errors = tools.evaluate("window.prosip.errors")
    assert errors == [], "no script error in the page"


def test_training_options_give_one_line_errors(tmp_path, capsys):
    from prosip.models.translation import train_main

    cache = walking_cache(tmp_path / "walk.npz", sequences=3)
    cases = {
        ("--weights", "a,b"): "--weights 'a,b': expected comma-separated numbers",
        ("--weights", "1"): "1 weights for 2 caches: give one per cache",
        ("--weights=-1,1",): "must be non-negative",
        ("--val-split", "val"): "no sequences in split 'val'",
        ("--hidden", "0"): "--width 48 / --hidden 0: both must be positive",
        ("--spans", "5,x"): "--spans '5,x': expected comma-separated frame counts",
        ("--spans", "0"): "every span must be at least 1 frame",
        ("--sequence", "20"): "sequence 20: a streaming sequence needs at least 27 frames",
        ("--init", "missing.pt"): "missing.pt: checkpoint file not found (--init)",
        ("--init", "x.pt", "--resume"): "--init and --resume both choose the starting weights",
    }
    for extra, expected in cases.items():
        code = train_main([str(cache), str(cache), "-o", str(tmp_path / "run"), "--steps", "1", *extra])
        err = capsys.readouterr().err
        assert code != 0 and len(err.strip().splitlines()) == 1 and expected in err, (extra, err)


def test_a_root_step_over_skipped_frames_moves_their_frames_worth():
    """The daemon skips poses when it is behind real time; the next root step covers the skipped frames too
    (`frames`), so the body does not walk short: one step over ten frames = ten steps of one, in flight."""
    from prosip.motion.body import builtin_body
    from prosip.translation import RootFuser

    _, joints = builtin_body().forward(np.broadcast_to(np.eye(3), (1, 24, 3, 3)).copy())
    joints = joints[0] - joints[0, 0]
    no_contact, velocity = np.zeros(2), np.array([1.2, 0.0, 0.3])
    every, skipping = RootFuser(max_flight_s=None), RootFuser(max_flight_s=None)
    for fuser in (every, skipping):
        fuser.step(joints, no_contact, velocity)
    for _ in range(10):
        every.step(joints, no_contact, velocity)
    skipping.step(joints, no_contact, velocity, frames=10)
    np.testing.assert_allclose(skipping.position, every.position, atol=1e-12)
    assert every.flight == skipping.flight == 10  # the first step places the body, the next ten fly
    np.testing.assert_allclose(every.position[[0, 2]], [1.2 * 10 / 60, 0.3 * 10 / 60], atol=1e-12)


def test_two_foot_fusion_variant_steps_by_both_planted_feet():
    """TwoFootFuser (a not-kept variant of docs/RESULTS.md): with both feet planted the root steps by the mean of
    the two toes' displacements; with one foot in the air it steps as the shipped rule does."""
    from prosip.tools.fusion_variants import TwoFootFuser

    def joints(left_toe_x: float, right_toe_x: float) -> np.ndarray:
        j = np.zeros((24, 3))
        j[[7, 8, 10, 11], 1] = -0.9  # ankles and toes on the floor, 0.9 m below the pelvis
        j[10, 0], j[11, 0] = left_toe_x, right_toe_x
        return j

    still = np.zeros(3)
    for contact, expected in (((1.0, 1.0), -0.02), ((1.0, 0.0), -0.01)):
        two, shipped = TwoFootFuser(60.0), RootFuser(60.0)
        for fuser in (two, shipped):
            fuser.step(joints(0.0, 0.0), np.array(contact), still)
        moved = two.step(joints(0.01, 0.03), np.array(contact), still)  # the toes slid forward in the pose
        assert abs(moved[0] - expected) < 1e-12 and abs(moved[1] - 0.9) < 1e-12
        if contact[1] == 0.0:
            assert np.abs(moved - shipped.step(joints(0.01, 0.03), np.array(contact), still)).max() < 1e-12
