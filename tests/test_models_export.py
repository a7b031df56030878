"""ONNX export: ONNX Runtime matches torch, the deploy graph equals the full graph at index 20,
and the contract survives the round trip through the ONNX metadata."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from prosip.contract import read_onnx_contract
from prosip.models.export import TINY_MODEL_CONFIG, build_tiny_onnx, export_onnx
from prosip.models.network import ModelConfig, ProSIP


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny models run fastest on one thread, above all on a busy shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def run_onnx(path: Path, x: np.ndarray) -> np.ndarray:
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {"imu": x}
    if any(i.name == "root_rot" for i in session.get_inputs()):  # deploy graphs with pose outputs
        feeds |= {"root_rot": np.broadcast_to(np.eye(3, dtype=np.float32), (len(x), 3, 3)).copy(),
                  "bone_offsets": np.zeros((24, 3), np.float32)}
    return session.run(None, feeds)[0]


@pytest.fixture(scope="module")
def model() -> ProSIP:
    torch.manual_seed(5)
    return ProSIP(ModelConfig(**TINY_MODEL_CONFIG)).eval()


@pytest.fixture(scope="module")
def exported(model: ProSIP, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    folder = tmp_path_factory.mktemp("export")
    paths = {graph: folder / f"{graph}.onnx" for graph in ("deploy", "full")}
    for graph, path in paths.items():
        export_onnx(model, path, graph=graph, training={"steps": 0})
    # the traced DeployGraph (torchscript) as well as the default node-by-node deploy graph
    paths["deploy_traced"] = folder / "deploy_traced.onnx"
    export_onnx(model, paths["deploy_traced"], graph="deploy", exporter="torchscript")
    return paths


def test_full_graph_matches_torch_at_any_length(model: ProSIP, exported: dict[str, Path]) -> None:
    rng = np.random.default_rng(0)
    for shape in [(2, 26, 60), (1, 97, 60)]:
        x = rng.normal(size=shape).astype(np.float32)
        expected = model(torch.from_numpy(x)).detach().numpy()
        got = run_onnx(exported["full"], x)
        assert got.shape == (*shape[:2], 15, 3, 3)
        assert np.abs(got - expected).max() < 1e-4


def test_deploy_graph_is_the_full_graph_at_index_20(model: ProSIP, exported: dict[str, Path]) -> None:
    x = np.random.default_rng(1).normal(size=(3, 26, 60)).astype(np.float32)
    deploy = run_onnx(exported["deploy"], x)
    traced = run_onnx(exported["deploy_traced"], x)
    full = run_onnx(exported["full"], x)
    torch_out = model(torch.from_numpy(x)).detach().numpy()
    assert deploy.shape == traced.shape == (3, 1, 15, 3, 3)
    for out in (deploy, traced):
        assert np.abs(out[:, 0] - full[:, 20]).max() < 1e-5
        assert np.abs(out[:, 0] - torch_out[:, 20]).max() < 1e-4
    # outputs are rotations
    r = deploy.reshape(-1, 3, 3).astype(np.float64)
    assert np.allclose(r @ np.swapaxes(r, -1, -2), np.eye(3), atol=1e-5)
    assert np.allclose(np.linalg.det(r), 1.0, atol=1e-5)


def test_contract_round_trip(exported: dict[str, Path]) -> None:
    deploy = read_onnx_contract(exported["deploy"])
    full = read_onnx_contract(exported["full"])
    assert (deploy.output_time_index, deploy.graph) == (20, "deploy_window")
    assert (full.output_time_index, full.graph) == (None, "prior_mean_decoder")
    for contract in (deploy, full):
        assert contract.input_layout == "prosip60" and contract.acc_scale == 30.0
        assert (contract.window_past, contract.window_future, contract.fps) == (20, 5, 60)
        assert contract.model["latent"] == TINY_MODEL_CONFIG["latent"]
        assert contract.training == {"steps": 0}


def test_build_tiny_onnx_is_seeded_and_serves_both_layouts(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a.onnx", tmp_path / "b.onnx", tmp_path / "c.onnx"
    build_tiny_onnx(a, seed=3)
    build_tiny_onnx(b, seed=3)
    contract = build_tiny_onnx(c, layout="transpose72", seed=3)
    x = np.random.default_rng(2).normal(size=(1, 26, 60)).astype(np.float32)
    assert np.array_equal(run_onnx(a, x), run_onnx(b, x))
    assert contract.input_layout == "transpose72" == read_onnx_contract(c).input_layout
    out = run_onnx(c, np.zeros((2, 26, 72), np.float32))
    assert out.shape == (2, 1, 15, 3, 3) and np.isfinite(out).all()


def test_tiny_model_fixture_is_a_deploy_model(tiny_model_path: Path) -> None:
    contract = read_onnx_contract(tiny_model_path)
    assert contract.output_time_index == 20 and contract.input_name == "imu"


@pytest.mark.parametrize("switch", [{"prior": "fixed"}, {"arch": "regressor"}, {"input_layout": "transpose72"},
                                    {"anchor_sensors": True},
                                    {"anchor_sensors": True, "input_layout": "transpose72"},
                                    {"anchor_sensors": True, "anchor_smoothing": 2},
                                    {"anchor_sensors": True, "anchor_smoothing": 2, "input_layout": "prosip63"},
                                    {"anchor_sensors": True, "anchor_smoothing": 5, "input_layout": "transpose72"}])
def test_switches_export_and_match_torch(switch: dict, tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = ProSIP(ModelConfig(**TINY_MODEL_CONFIG, **switch)).eval()
    x = np.random.default_rng(0).normal(size=(2, 26, model.cfg.input_features)).astype(np.float32)
    if model.cfg.anchor_sensors:  # proper rotations where the sensors' orientations sit (the filter averages them)
        from prosip.models.network import sensor_orientations
        from prosip.rotations import random_rotations

        rots = random_rotations(2 * 26 * 5, np.random.default_rng(1)).astype(np.float32).reshape(2, 26, 5, 9)
        if model.cfg.input_layout in ("prosip60", "prosip63"):
            block = x[..., :60].reshape(2, 26, 5, 12)  # a copy for prosip63 (its last 3 values: the tilt)
            block[..., :9] = rots
            x[..., :60] = block.reshape(2, 26, 60)
        else:
            x[..., 18:63] = rots.reshape(2, 26, 45)
        assert np.allclose(sensor_orientations(torch.from_numpy(x), model.cfg.input_layout).numpy().reshape(rots.shape),
                           rots)
    expected = model(torch.from_numpy(x)).detach().numpy()[:, 20:21]
    for exporter in ("nodes", "torchscript"):  # the node-by-node deploy graph and the traced one
        contract = export_onnx(model, tmp_path / "m.onnx", graph="deploy", exporter=exporter)
        got = run_onnx(tmp_path / "m.onnx", x)
        assert np.abs(got - expected).max() < 1e-4, exporter
    assert {k: contract.model[k] for k in switch} == switch


def test_export_cli_writes_fp32_deploy_and_weights_only_checkpoint(model: ProSIP, tmp_path: Path) -> None:
    from prosip.models.checkpoint import load_checkpoint, save_checkpoint
    from prosip.models.export import main

    trained = tmp_path / "last.pt"
    optimizer = torch.optim.Adamax(model.parameters())
    save_checkpoint(trained, model, optimizer_state=optimizer.state_dict(), trainer={"step": 7, "frames": 70},
                    summary={"stop_reason": "max_steps"})
    onnx_path, weights = tmp_path / "m.onnx", tmp_path / "weights.pt"
    assert main([str(trained), "-o", str(onnx_path), "--weights", str(weights)]) == 0
    assert read_onnx_contract(onnx_path).graph == "deploy_window"  # float32 unless --precision int8
    state = torch.load(weights, map_location="cpu", weights_only=True)
    assert "optimizer_state" not in state and state["trainer"]["step"] == 7
    reloaded, _ = load_checkpoint(weights)
    x = torch.randn(1, 26, model.cfg.input_features, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        torch.testing.assert_close(reloaded(x), model(x), rtol=1e-4, atol=1e-5)  # a reloaded graph may fuse ops


def test_export_sets_the_anchor_filter_without_training(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--anchor-smoothing K re-exports a sensor-anchored checkpoint with the filter (weights and file agree);
    a model without anchors or a K outside the window's future is refused in one line."""
    from prosip.models.checkpoint import load_checkpoint, save_checkpoint
    from prosip.models.export import main

    torch.manual_seed(0)
    anchored = ProSIP(ModelConfig(**TINY_MODEL_CONFIG, anchor_sensors=True)).eval()
    save_checkpoint(tmp_path / "a.pt", anchored)
    assert main([str(tmp_path / "a.pt"), "-o", str(tmp_path / "a.onnx"), "--weights", str(tmp_path / "w.pt"),
                 "--anchor-smoothing", "2"]) == 0
    contract = read_onnx_contract(tmp_path / "a.onnx")
    assert contract.model["anchor_smoothing"] == 2 and contract.training["anchor_smoothing_set_at_export"] == 2
    model, _ = load_checkpoint(tmp_path / "w.pt")
    assert model.cfg.anchor_smoothing == 2
    x = np.random.default_rng(0).normal(size=(1, 26, model.cfg.input_features)).astype(np.float32)
    x.reshape(1, 26, 5, 12)[..., :9] = np.eye(3, dtype=np.float32).reshape(9)  # proper (identity) orientations
    expected = model(torch.from_numpy(x)).detach().numpy()[:, 20:21]
    assert np.abs(run_onnx(tmp_path / "a.onnx", x) - expected).max() < 1e-4
    save_checkpoint(tmp_path / "plain.pt", ProSIP(ModelConfig(**TINY_MODEL_CONFIG)))
    for path, k, message in ((tmp_path / "plain.pt", "2", "needs a sensor-anchored model"),
                             (tmp_path / "a.pt", "6", "must be 0 … 5")):
        assert main([str(path), "-o", str(tmp_path / "x.onnx"), "--anchor-smoothing", k]) != 0
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and message in err, err


def test_export_shrinks_the_sensored_bones_corrections(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """--anchor-correction-scale 0 outputs each sensored bone as its sensor's orientation, 1 changes nothing,
    0.5 lands in between; the unsensored joints never move. Out of range: one line, non-zero exit."""
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import main
    from prosip.models.network import ANCHORED_OUTPUTS
    from prosip.rotations import geodesic_angle

    torch.manual_seed(0)
    anchored = ProSIP(ModelConfig(**TINY_MODEL_CONFIG, anchor_sensors=True)).eval()
    with torch.no_grad():  # a trained-looking correction: clearly away from the identity
        anchored.decoder.mlp.output.bias.normal_(0.0, 0.3)
    save_checkpoint(tmp_path / "a.pt", anchored)
    rng = np.random.default_rng(0)
    x = rng.normal(size=(1, 26, anchored.cfg.input_features)).astype(np.float32)
    sensors = torch.linalg.qr(torch.from_numpy(rng.normal(size=(26, 5, 3, 3))))[0]
    sensors = sensors * torch.det(sensors)[..., None, None]  # proper rotations
    x.reshape(1, 26, 5, 12)[..., :9] = sensors.numpy().reshape(26, 5, 9)
    out = {}
    for scale in ("0", "0.5", "1"):
        assert main([str(tmp_path / "a.pt"), "-o", str(tmp_path / f"s{scale}.onnx"),
                     "--anchor-correction-scale", scale]) == 0
        out[scale] = run_onnx(tmp_path / f"s{scale}.onnx", x)[0, 0]
    anchored_rows = list(ANCHORED_OUTPUTS)
    np.testing.assert_allclose(out["0"][anchored_rows], sensors[20].numpy(), atol=1e-5)
    with torch.no_grad():
        as_trained = anchored(torch.from_numpy(x))[0, 20].numpy()
    np.testing.assert_allclose(out["1"], as_trained, atol=1e-5)
    others = [j for j in range(15) if j not in anchored_rows]
    for scale in ("0", "0.5"):
        np.testing.assert_allclose(out[scale][others], as_trained[others], atol=1e-5)
    off_full = geodesic_angle(out["1"][anchored_rows], sensors[20].numpy())
    off_half = geodesic_angle(out["0.5"][anchored_rows], sensors[20].numpy())
    assert np.all(off_half < off_full) and np.all(off_half > 0.2 * off_full)
    assert main([str(tmp_path / "a.pt"), "-o", str(tmp_path / "x.onnx"), "--anchor-correction-scale", "1.5"]) != 0
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "must be within 0 … 1" in err, err
