"""The streaming deploy graph (`prosip-export --graph stream`) and its runner, prosip.poser.StreamingWindow.

The graph's one-frame step is checked against the torch reference of prosip.tools.streaming_study
(tests/test_streaming_study.py); here: its contract, the runner's timing and state, its pose outputs, the
catch-up of skipped frames in one call, and the daemon streaming with it under load.
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import torch

from prosip.contract import ModelContract
from prosip.errors import ContractError, ProsipError
from prosip.features import reduced_to_full_local
from prosip.poser import OnnxPoser, StreamingWindow


class RecordingBinding:
    """An IOBinding that remembers the frames bound last."""

    def __init__(self, binding) -> None:
        self.binding = binding
        self.frames = None

    def bind_cpu_input(self, name, value):
        if name == "imu_frames":
            self.frames = value
        return self.binding.bind_cpu_input(name, value)

    def __getattr__(self, name):
        return getattr(self.binding, name)


class CountingSession:
    """An ONNX Runtime session that counts its calls and the frames fed to each."""

    def __init__(self, session) -> None:
        self.session = session
        self.frames: list[int] = []

    def run(self, names, feeds):
        self.frames.append(len(feeds["imu_frames"]))
        return self.session.run(names, feeds)

    def io_binding(self):
        return RecordingBinding(self.session.io_binding())

    def run_with_iobinding(self, binding, *args):
        self.frames.append(len(binding.frames))
        return self.session.run_with_iobinding(binding.binding, *args)

    def __getattr__(self, name):
        return getattr(self.session, name)


def _readings(frames: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    from prosip.models.data import generate_sequences

    seq = generate_sequences(1, frames, seed=seed)[0]
    return seq.ori, seq.acc


def test_export_writes_a_streaming_contract_the_poser_serves(tiny_stream_model_path) -> None:
    poser = OnnxPoser(tiny_stream_model_path)
    c = poser.contract
    assert c.graph == "deploy_stream" and c.input_name == "imu_frames" and c.output_time_index == 20
    assert poser.delay == 5 and not poser.full_sequence and c.pose_outputs is not None
    states = {s["input"]: s for s in c.stream["states"]}
    assert states["x_ring"]["shape"] == [5 + 2, 1, 60] and states["x_ring"]["init"] == "first_frame"
    assert states["p1_h"]["shape"] == [1, 1, 16] and states["p1_h"]["init"] == "zeros"
    assert len(states) == 11 and c.stream["warmup_frames"] == 20
    assert isinstance(poser.online_window(), StreamingWindow)
    ori, acc = _readings(90)
    reduced = poser.predict_reduced(ori, acc)
    assert reduced.shape == (90, 15, 3, 3) and np.isfinite(reduced).all()
    np.testing.assert_allclose(reduced @ np.swapaxes(reduced, -1, -2), np.broadcast_to(np.eye(3), reduced.shape),
                               atol=1e-4)
    with pytest.raises(ContractError, match="one frame at a time"):
        poser.run(np.zeros((1, 26, 60), np.float32))
    with pytest.raises(ContractError, match="online protocol only"):
        poser.predict_reduced(ori, acc, online=False)


def test_window_outputs_every_frame_with_the_graphs_pose_outputs(tiny_stream_model_path) -> None:
    poser = OnnxPoser(tiny_stream_model_path)
    window = poser.online_window()
    poser.session = window.poser.session = CountingSession(poser.session)
    ori, acc = _readings(60, seed=1)
    outputs = [window.push(o, a, tag=i) for i, (o, a) in enumerate(zip(ori, acc, strict=True))]
    assert all(out is None for out in outputs[:5])
    outputs = [out for out in outputs if out is not None] + window.flush()
    assert [out.tag for out in outputs] == list(range(60))  # one pose per frame, 5 frames late, in order
    # the first call starts the state on 20 copies of the first frame and the frame itself; then one frame a call
    assert poser.session.frames[0] == 21 and set(poser.session.frames[1:]) == {1}
    assert len(poser.session.frames) == 60 + 5
    from prosip.motion.body import builtin_body

    body = builtin_body()
    for out in outputs[10:13]:  # the graph's local rotations and joints, as numpy makes them from its rotations
        local = reduced_to_full_local(out.reduced, out.local_rot[0])  # the root: the filtered pelvis it was fed
        np.testing.assert_allclose(out.local_rot, local, atol=1e-5)
        _, joints = body.forward(out.local_rot.astype(np.float64))
        np.testing.assert_allclose(out.joints.reshape(24, 3), joints, atol=1e-5)
    # the same frames through predict_reduced (what prosip-eval runs) give the same poses
    np.testing.assert_allclose(poser.predict_reduced(ori, acc), np.stack([o.reduced for o in outputs]), atol=1e-6)


def test_skipped_frames_are_caught_up_in_one_call_and_a_long_gap_restarts(tiny_stream_model_path) -> None:
    poser = OnnxPoser(tiny_stream_model_path)
    window = poser.online_window()
    poser.session = window.poser.session = CountingSession(poser.session)
    ori, acc = _readings(120, seed=2)
    for i in range(30):
        window.push(ori[i], acc[i], tag=i)
    calls = len(poser.session.frames)
    for i in range(30, 37):  # seven frames skipped (the daemon behind real time), the eighth inferred
        assert window.push(ori[i], acc[i], tag=i, infer=False) is None
    out = window.push(ori[37], acc[37], tag=37)
    assert poser.session.frames[calls:] == [8] and out.tag == 32 and window.resyncs == 0
    calls = len(poser.session.frames)
    for i in range(38, 80):  # more frames waiting than the ring holds: a fresh state on its 26 frames
        window.push(ori[i], acc[i], tag=i, infer=False)
    out = window.push(ori[80], acc[80], tag=80)
    assert poser.session.frames[calls:] == [26] and out.tag == 75 and window.resyncs == 1
    assert np.isfinite(out.reduced).all()
    # the state is the past: the same newest frames after another history give another pose
    other = poser.online_window()
    for i in range(50, 81):
        last = other.push(ori[i], acc[i], tag=i)
    assert last.tag == 75 and not np.allclose(last.reduced, out.reduced, atol=1e-4)
    window.reset()  # a clock jump: the next frame starts a stream
    calls = len(poser.session.frames)
    assert window.push(ori[90], acc[90]) is None and poser.session.frames[calls:] == [21]


def test_catching_up_changes_the_pose_a_little_not_its_frame(tiny_stream_model_path) -> None:
    """Frame by frame the graph is the streaming step; a catch-up call differs only in the look-ahead its
    earlier frames get (checked here to stay a small difference after short gaps, not an identity)."""
    poser = OnnxPoser(tiny_stream_model_path)
    ori, acc = _readings(80, seed=3)
    stepped, caught_up = poser.online_window(), poser.online_window()
    for i in range(40):
        stepped.push(ori[i], acc[i], tag=i)
        caught_up.push(ori[i], acc[i], tag=i, infer=i % 2 == 0 or i < 30)
    a, b = stepped.push(ori[40], acc[40], tag=40), caught_up.push(ori[40], acc[40], tag=40)
    assert a.tag == b.tag == 35
    assert np.abs(a.reduced - b.reduced).max() < 0.5


def test_contract_refuses_a_malformed_stream_field() -> None:
    good = {"states": [{"input": "s", "output": "s_out", "shape": [1, 1, 4], "init": "zeros"}], "warmup_frames": 20}
    ModelContract(stream=good).validate("m.onnx")
    bad = [{"states": []}, {**good, "warmup_frames": -1},
           {**good, "states": [{"input": "s", "output": "s_out", "shape": [1, 0], "init": "zeros"}]},
           {**good, "states": [{"input": "s", "output": "s_out", "shape": [1], "init": "ones"}]},
           {**good, "states": [{"input": "s", "shape": [1], "init": "zeros"}]}]
    for stream in bad:
        with pytest.raises(ContractError, match="contract field stream"):
            ModelContract(stream=stream).validate("m.onnx")


def test_streaming_graph_needs_a_learned_prior_and_the_nodes_exporter(tmp_path) -> None:
    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP

    torch.manual_seed(0)
    regressor = ProSIP(ModelConfig(**TINY_MODEL_CONFIG, arch="regressor"))
    with pytest.raises(ProsipError, match="learned prior"):
        export_onnx(regressor, tmp_path / "r.onnx", graph="stream")
    prosip = ProSIP(ModelConfig(**TINY_MODEL_CONFIG))
    with pytest.raises(ProsipError, match="node by node"):
        export_onnx(prosip, tmp_path / "p.onnx", graph="stream", exporter="torchscript")


def test_daemon_streams_a_streaming_model_and_stays_real_time_under_load(tiny_stream_model_path, tmp_path,
                                                                         monkeypatch) -> None:
    import truth_support
    from test_daemon_realtime import SlowSession, _config, assert_latency_bounded
    from truth_support import LivePipeline

    from prosip.daemon.pipeline import Pipeline
    from prosip.drivers import base

    monkeypatch.setitem(base.DEVICE_FACTORIES, "gated", "truth_support:open_gated")
    truth_support.GATED.clear()
    cfg = _config(tiny_stream_model_path, tmp_path)
    pipeline = Pipeline(cfg)
    assert isinstance(pipeline.window, StreamingWindow)
    pipeline.poser.session = SlowSession(pipeline.poser.session, 0.045)  # 45 ms a call, 16.7 ms a frame
    with LivePipeline(cfg, pipeline) as live:
        assert live.wait_for(lambda lp: len(lp.poses) > 5, 10.0)
        time.sleep(3.0)
        poses, status = list(live.poses), live.status()
    assert not live.errors
    assert_latency_bounded(poses[5:])  # bounded, not growing (far below the no-skip baseline's seconds)
    assert status["skipped"] >= 60 and max(p["skipped"] for p in poses) >= 1
    assert status["model"]["graph"] == "deploy_stream" and status["model"]["stream_resyncs"] == 0


def test_prosip_export_cli_writes_the_streaming_graph(tmp_path, capsys) -> None:
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import TINY_MODEL_CONFIG
    from prosip.models.export import main as export_main
    from prosip.models.network import ModelConfig, ProSIP

    torch.manual_seed(1)
    save_checkpoint(tmp_path / "tiny.pt", ProSIP(ModelConfig(**TINY_MODEL_CONFIG, anchor_sensors=True)))
    assert export_main([str(tmp_path / "tiny.pt"), "-o", str(tmp_path / "s.onnx"), "--graph", "stream",
                        "--anchor-smoothing", "1"]) == 0
    out = capsys.readouterr().out
    assert "graph=deploy_stream" in out and "input imu_frames[frames, 1, 60] and 11 kept state tensors" in out
    assert OnnxPoser(tmp_path / "s.onnx").contract.stream["states"][0]["shape"] == [6, 1, 60]
    assert export_main([str(tmp_path / "tiny.pt"), "-o", str(tmp_path / "t.onnx"), "--graph", "stream",
                        "--exporter", "dynamo"]) != 0
    assert "node by node" in capsys.readouterr().err
    # int8 is allowed but warned about: it was measured to cost degrees with the streaming graph
    assert export_main([str(tmp_path / "tiny.pt"), "-o", str(tmp_path / "q.onnx"), "--graph", "stream",
                        "--precision", "int8"]) == 0
    err = capsys.readouterr().err
    assert "int8 with the streaming graph is not recommended" in err and len(err.strip().splitlines()) == 1
    assert OnnxPoser(tmp_path / "q.onnx").contract.graph == "deploy_stream_int8"


def test_int8_reverse_quantises_only_the_backward_passes_and_stays_close(tmp_path, tiny_stream_model_path) -> None:
    import onnx

    from prosip.errors import ProsipError
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP

    torch.manual_seed(2)
    model = ProSIP(ModelConfig(**TINY_MODEL_CONFIG, anchor_sensors=True))
    save_checkpoint(tmp_path / "tiny.pt", model)
    export_onnx(model, tmp_path / "f.onnx", graph="stream")
    contract = export_onnx(model, tmp_path / "q.onnx", graph="stream", precision="int8-reverse")
    assert contract.graph == "deploy_stream_int8_reverse"

    def lstms(path, op):
        return sorted(n.name for n in onnx.load(str(path)).graph.node if n.op_type == op)

    backward = [n.name for n in onnx.load(str(tmp_path / "f.onnx")).graph.node if n.op_type == "LSTM"
                and any(a.name == "direction" and a.s == b"reverse" for a in n.attribute)]
    assert backward and lstms(tmp_path / "q.onnx", "DynamicQuantizeLSTM") == sorted(f"{n}_int8" for n in backward)
    assert len(lstms(tmp_path / "q.onnx", "LSTM")) == len(lstms(tmp_path / "f.onnx", "LSTM")) - len(backward)
    ori, acc = _readings(60, seed=3)
    windows = [OnnxPoser(tmp_path / name).online_window() for name in ("f.onnx", "q.onnx")]
    poses = [[w.push(o, a) for o, a in zip(ori, acc, strict=True)][5:] for w in windows]
    difference = np.mean([np.abs(p.local_rot - q.local_rot).mean() for p, q in zip(*poses, strict=True)])
    assert 0.0 < difference < 0.05  # int8 rounding changes the poses, by little (mean |Δ| of matrix entries)
    with pytest.raises(ProsipError, match="use --graph stream"):
        export_onnx(model, tmp_path / "w.onnx", graph="deploy", precision="int8-reverse")
    every = export_onnx(model, tmp_path / "a.onnx", graph="stream", precision="int8-lstm")  # every LSTM node
    assert every.graph == "deploy_stream_int8_lstm" and not lstms(tmp_path / "a.onnx", "LSTM")
    assert len(lstms(tmp_path / "a.onnx", "DynamicQuantizeLSTM")) == len(lstms(tmp_path / "f.onnx", "LSTM"))
    window = OnnxPoser(tmp_path / "a.onnx").online_window()
    quantised = [window.push(o, a) for o, a in zip(ori, acc, strict=True)][5:]
    difference = np.mean([np.abs(p.local_rot - q.local_rot).mean() for p, q in zip(poses[0], quantised, strict=True)])
    assert 0.0 < difference < 0.05


def test_training_schedule_computes_what_the_streaming_graph_outputs(tmp_path) -> None:
    """`ProSIP.stream_online` (the schedule `lambda_stream` trains) against the exported streaming graph run frame
    by frame: the same poses once the graph's start-up (copies of the first frame, zero rings) has faded from
    its kept states; the windowed network's poses differ. The term trains: its gradient reaches both LSTMs."""
    from prosip.features import normalize_imu
    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP

    cfg = ModelConfig(**{**TINY_MODEL_CONFIG, "anchor_sensors": True, "anchor_smoothing": 2, "lambda_stream": 1.0,
                         "lambda_joints": 1.0})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = ProSIP(cfg).eval()
    export_onnx(model, tmp_path / "s.onnx", graph="stream")
    ori, acc = _readings(160, seed=3)
    streamed = OnnxPoser(tmp_path / "s.onnx").predict_reduced(ori, acc)
    x = torch.from_numpy(normalize_imu(ori, acc, cfg.input_layout).astype(np.float32))[None]
    with torch.no_grad():
        schedule = model.stream_online(x)[0].numpy()
        windowed = model.online(x)[0].numpy()  # frames 20 … 154 through 26-frame windows
    assert schedule.shape == (155, 15, 3, 3)
    np.testing.assert_allclose(schedule[60:], streamed[60:155], atol=1e-5)
    assert np.abs(windowed[40:] - streamed[60:155]).max() > 1e-3
    model.train()
    terms = model.loss(x, torch.from_numpy(np.broadcast_to(np.eye(3, dtype=np.float32), (1, 160, 15, 3, 3)).copy()))
    assert {"stream_rec", "stream_joints"} <= set(terms) and torch.isfinite(terms["total"])
    terms["stream_rec"].backward()
    for lstm in (model.prior_encoder.body.lstm, model.decoder.body.lstm):
        assert lstm.weight_hh_l1.grad is not None and lstm.weight_hh_l1_reverse.grad.abs().sum() > 0
    model.eval()  # stream_windows: the term on the first windows of a batch only
    pair, truth = torch.cat([x, x.flip(1)]), torch.eye(3).expand(2, 160, 15, 3, 3)  # not zeros: |R|² is always 3
    with torch.no_grad():
        every = model.stream_terms(pair, truth)["stream_rec"]
        model.cfg.stream_windows = 1
        first = model.stream_terms(pair, truth)["stream_rec"]
        alone = model.stream_terms(x, truth[:1])["stream_rec"]
    assert abs(float(first) - float(alone)) < 1e-5 and abs(float(every) - float(first)) > 1e-3
    # spread over the batch, whose sources come in blocks: 2 of 4 windows are the 1st and the 3rd
    blocks, truths = torch.cat([x, x, x.flip(1), x.flip(1)]), torch.eye(3).expand(4, 160, 15, 3, 3)
    with torch.no_grad():
        model.cfg.stream_windows = 2
        spread = model.stream_terms(blocks, truths)["stream_rec"]
        model.cfg.stream_windows = 0
    assert abs(float(spread) - float(every)) < 1e-5  # = the term on [x, x.flip(1)], not on [x, x]
    with pytest.raises(ValueError, match="at least 27 frames"):
        model.loss(x[:, :26], torch.zeros(1, 26, 15, 3, 3))
    with pytest.raises(ValueError, match="lambda_stream > 0 needs arch 'prosip'"):
        ModelConfig(**{**TINY_MODEL_CONFIG, "arch": "regressor", "lambda_stream": 1.0})


def test_stream_term_from_the_first_frame_trains_the_daemons_start(tmp_path) -> None:
    """`stream_start = "first_frame"`: the term's streams begin as the exported graph's does in the daemon (the
    first frame's copies filled in before it), so its poses follow the graph from the first output on, and the
    term scores the start-up too, where "burn_in" skips the first `WINDOW_PAST` frames."""
    from prosip.features import normalize_imu
    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP

    cfg = ModelConfig(**{**TINY_MODEL_CONFIG, "anchor_sensors": True, "anchor_smoothing": 2, "lambda_stream": 1.0,
                         "stream_start": "first_frame"})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = ProSIP(cfg).eval()
    export_onnx(model, tmp_path / "s.onnx", graph="stream")
    ori, acc = _readings(80, seed=5)
    streamed = OnnxPoser(tmp_path / "s.onnx").predict_reduced(ori, acc)[:75]
    x = torch.from_numpy(normalize_imu(ori, acc, cfg.input_layout).astype(np.float32))[None]
    truth = torch.from_numpy(np.concatenate([streamed, np.zeros((5, 15, 3, 3), np.float32)]))[None]
    with torch.no_grad():
        followed = float(model.stream_terms(x, truth)["stream_rec"])
        model.cfg.stream_start = "burn_in"
        skipped = float(model.stream_terms(x, truth)["stream_rec"])
        off = truth.clone()
        off[:, :10] = torch.eye(3)  # a start the poses do not follow
        burn_in_off = float(model.stream_terms(x, off)["stream_rec"])
        model.cfg.stream_start = "first_frame"
        first_frame_off = float(model.stream_terms(x, off)["stream_rec"])
    assert followed < 1e-4 and skipped < 1e-4  # the graph's poses, from its start and after the burn-in
    assert abs(burn_in_off - skipped) < 1e-6  # the burn-in never sees the first 10 frames
    assert first_frame_off > followed + 1e-2  # from the first frame on, it does
    with pytest.raises(ValueError, match="stream_start='cold' must be"):
        ModelConfig(**{**TINY_MODEL_CONFIG, "stream_start": "cold"})


def test_prosip63_streams_and_reads_the_pelvis_tilt(tmp_path) -> None:
    """A prosip63 network as the streaming graph: the poser's poses follow its training schedule, and the pelvis
    tilt reaches them. The whole body pitched by 40° about the world's x axis (every sensor and acceleration
    turned alike) leaves prosip60's root-relative values as they are and changes only R_5ᵀ ŷ."""
    from prosip.features import normalize_imu
    from prosip.models.export import TINY_MODEL_CONFIG, export_onnx
    from prosip.models.network import ModelConfig, ProSIP
    from prosip.rotations import axis_angle_to_matrix

    cfg = ModelConfig(**{**TINY_MODEL_CONFIG, "anchor_sensors": True, "anchor_smoothing": 2,
                         "input_layout": "prosip63"})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(0)
        model = ProSIP(cfg).eval()
    contract = export_onnx(model, tmp_path / "s.onnx", graph="stream")
    assert contract.input_layout == "prosip63"
    ori, acc = _readings(120, seed=4)
    poser = OnnxPoser(tmp_path / "s.onnx")
    streamed = poser.predict_reduced(ori, acc)
    x = torch.from_numpy(normalize_imu(ori, acc, "prosip63").astype(np.float32))[None]
    with torch.no_grad():
        schedule = model.stream_online(x)[0].numpy()
    np.testing.assert_allclose(schedule[60:], streamed[60:115], atol=1e-5)
    pitch = axis_angle_to_matrix(np.array([np.radians(40.0), 0.0, 0.0]))
    pitched_ori, pitched_acc = pitch @ ori, acc @ pitch.T
    np.testing.assert_allclose(normalize_imu(pitched_ori, pitched_acc, "prosip60"), normalize_imu(ori, acc, "prosip60"),
                               atol=1e-5)
    pitched = poser.predict_reduced(pitched_ori, pitched_acc)
    assert np.abs(pitched[60:] - streamed[60:]).max() > 1e-3
