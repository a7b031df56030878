"""prosip.tools.streaming_study: the streaming form of the network, its ONNX step and the study's report."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prosip.models.checkpoint import save_checkpoint
from prosip.models.export import TINY_MODEL_CONFIG
from prosip.models.network import ModelConfig, ProSIP
from prosip.tools.streaming_study import (
    StreamingPoser,
    build_step_graph,
    export_step,
    initial_state,
    main,
    stream_sequence,
    streaming_step,
)


@pytest.fixture(scope="module")
def tiny_anchored(tmp_path_factory):
    cfg = ModelConfig(**TINY_MODEL_CONFIG, anchor_sensors=True, anchor_smoothing=2)
    torch.manual_seed(3)
    model = ProSIP(cfg).eval()
    path = tmp_path_factory.mktemp("ckpt") / "tiny.pt"
    save_checkpoint(path, model)
    return model, path


def test_both_onnx_steps_stream_what_the_torch_step_does(tiny_anchored, tmp_path):
    model, _ = tiny_anchored
    rng = np.random.default_rng(0)
    features = rng.normal(size=(40, model.cfg.input_features)).astype(np.float32)
    step = streaming_step(model)

    def torch_run(*tensors):
        with torch.no_grad():
            return [t.numpy() for t in step(*(torch.from_numpy(np.asarray(a)) for a in tensors))]

    expected = stream_sequence(torch_run, initial_state(model, features[0]), features)
    assert expected.shape == (40, 15, 3, 3)
    np.testing.assert_allclose(expected @ np.swapaxes(expected, -1, -2), np.broadcast_to(np.eye(3), expected.shape),
                               atol=1e-4)
    export_step(model, tmp_path / "step.onnx")

    class Windowed:  # what StreamingPoser borrows from the windowed poser
        contract = None

        @staticmethod
        def features(ori, acc):
            return features

    for poser in (StreamingPoser(Windowed(), str(tmp_path / "step.onnx"), model, time_major=False),
                  StreamingPoser(Windowed(), build_step_graph(model).SerializeToString(), model)):
        got = poser.predict_reduced(np.zeros((40, 6, 3, 3)), np.zeros((40, 6, 3)))
        np.testing.assert_allclose(got, expected, atol=1e-4)
    # the forward states carry the past: the same frames after another history give another pose
    shifted = stream_sequence(torch_run, initial_state(model, features[0]), np.concatenate([features[20:], features]))
    assert not np.allclose(shifted[20:25], expected[:5], atol=1e-3)


def test_study_reports_both_forms_on_a_cache(tiny_anchored, tmp_path, capsys):
    from prosip.models.data import generate_sequences
    from prosip.motion.cache import save_cache

    _, checkpoint = tiny_anchored
    cache = tmp_path / "tiny.npz"
    save_cache(cache, generate_sequences(num_sequences=2, frames=60, seed=1, subjects=1), {"s0": "val"})
    assert main(["--checkpoint", str(checkpoint), "--cache", str(cache), "--split", "val", "--calls", "12"]) == 0
    out = capsys.readouterr().out
    assert "| windowed (what the daemon runs) |" in out and "| streaming, weights as trained |" in out
    assert "median thread CPU per call" in out and "streaming node by node" in out and "26 frames in one call" in out
    assert "still poses, worst joint (deg): windowed T-pose" in out
    assert main(["--checkpoint", str(tmp_path / "none.pt"), "--cache", str(cache)]) != 0
    assert "checkpoint file not found" in capsys.readouterr().err
