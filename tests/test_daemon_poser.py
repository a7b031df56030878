"""OnnxPoser / OnlineWindow: the 20/1/5 protocol, streaming == batch, deploy graph == full graph."""

from __future__ import annotations

import numpy as np
import pytest

from prosip.errors import ContractError, InputFileError
from prosip.features import normalize_imu
from prosip.poser import OnnxPoser
from prosip.rotations import random_rotations


@pytest.fixture(scope="module")
def graphs(tmp_path_factory, tiny_model_path):
    from prosip.models.export import build_tiny_onnx

    folder = tmp_path_factory.mktemp("graphs")
    build_tiny_onnx(folder / "full.onnx", layout="prosip60", seed=0, graph="full")
    build_tiny_onnx(folder / "t72.onnx", layout="transpose72", seed=1)
    return {"deploy": tiny_model_path, "full": folder / "full.onnx", "t72": folder / "t72.onnx"}


def readings(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return random_rotations(n * 6, rng).reshape(n, 6, 3, 3), rng.normal(scale=4.0, size=(n, 6, 3))


@pytest.mark.parametrize("name", ["deploy", "full", "t72"])
def test_streaming_window_equals_padded_sequence(graphs, name):
    poser = OnnxPoser(graphs[name])
    assert poser.read_index == 20 and poser.delay == 5 and poser.window_length == 26
    ori, acc = readings(37)
    expected = poser.predict_sequence(ori, acc, online=True)
    window = poser.online_window()
    outs = [o for k in range(37) if (o := window.push(ori[k], acc[k], tag=k)) is not None]
    assert len(outs) == 32 and outs[0].tag == 0  # the first 5 calls output nothing (frames before the first)
    outs += window.flush()
    assert [o.tag for o in outs] == list(range(37))
    got = np.stack([o.local_rot for o in outs])
    assert np.abs(got - expected).max() < 1e-5
    assert np.allclose(got[:, 0], ori[:, 5], atol=1e-6)  # root = the pelvis sensor's orientation of that frame


def test_first_window_is_copies_of_the_first_frame(graphs):
    """Output k of the online protocol is for frame k-5; the window is clamped at both ends."""
    poser = OnnxPoser(graphs["deploy"])
    ori, acc = readings(30, seed=3)
    feats = normalize_imu(ori, acc)
    index = np.clip(np.arange(-20, 6), 0, 29)  # window of output frame 0
    manual = poser.run(feats[index][None])[0, 0]
    assert np.allclose(poser.predict_reduced(ori, acc)[0], manual, atol=1e-6)
    index = np.clip(np.arange(29 - 20, 29 + 6), 0, 29)  # last frame: padded with copies of itself
    assert np.allclose(poser.predict_reduced(ori, acc)[29], poser.run(feats[index][None])[0, 0], atol=1e-6)


def test_deploy_graph_equals_full_graph_online(graphs):
    ori, acc = readings(40, seed=1)
    deploy = OnnxPoser(graphs["deploy"]).predict_sequence(ori, acc)
    full = OnnxPoser(graphs["full"])
    assert np.abs(full.predict_sequence(ori, acc) - deploy).max() < 1e-5
    offline = full.predict_sequence(ori, acc, online=False)  # whole sequence at once: a different protocol
    assert offline.shape == (40, 24, 3, 3)
    with pytest.raises(ContractError, match="only serves windows"):
        OnnxPoser(graphs["deploy"]).predict_sequence(ori, acc, online=False)


def test_bad_model_files(tmp_path, graphs):
    with pytest.raises(InputFileError, match="not found"):
        OnnxPoser(tmp_path / "none.onnx")
    broken = tmp_path / "broken.onnx"
    broken.write_bytes(graphs["deploy"].read_bytes()[:3000])
    with pytest.raises(InputFileError, match="broken.onnx: not a loadable ONNX model"):
        OnnxPoser(broken)
    import onnx

    proto = onnx.load(str(graphs["deploy"]))
    del proto.metadata_props[:]
    bare = tmp_path / "bare.onnx"
    onnx.save(proto, str(bare))
    with pytest.raises(InputFileError, match="no 'prosip_contract'"):
        OnnxPoser(bare)
