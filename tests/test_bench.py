"""prosip-bench in its tiny mode: every section runs (real daemon over a pty, real prosip-eval) and the
JSON has every figure. No timing is asserted: the numbers belong to docs/PERFORMANCE.md, not to tests."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prosip.motion.cache import save_cache
from prosip.tools.bench import VARIANTS, main, sample_windows


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    from prosip.models.data import generate_sequences

    sequences = generate_sequences(num_sequences=3, frames=60, seed=3, subjects=2)
    path = tmp_path_factory.mktemp("cache") / "tiny.npz"
    save_cache(path, sequences, {"s0": "test", "s1": "train"})
    return path


@pytest.mark.slow
def test_tiny_bench_writes_every_section(tiny_cache, tmp_path, capsys):
    out = tmp_path / "bench.json"
    code = main(["--tiny", "--cache", str(tiny_cache), "--out", str(out), "--iterations", "20", "--seconds", "2"])
    printed = capsys.readouterr().out
    assert code == 0
    data = json.loads(out.read_text())
    assert data["machine"]["cpu_count"] >= 1 and data["machine"]["cpu_model"]
    for name in VARIANTS:
        for threads in ("threads_1", "threads_2"):
            timing = data["inference"][name][threads]
            assert timing["n"] == 20 and 0 < timing["p50"] <= timing["p99"]
    assert set(data["inference"]["speedup_threads_1"]) == set(VARIANTS)
    # graph post-processing, the numpy baseline, and prosipd's default with the packaged translation stage
    # … and the same network as the streaming graph, alone and with the translation stage
    for key in ("daemon", "daemon_numpy_post", "daemon_translation", "daemon_stream", "daemon_stream_translation"):
        daemon = data[key]
        assert daemon["poses"] > 0 and daemon["added_latency_ms"]["p50"] >= 0
        assert daemon["rss_mb"] > 0 and daemon["start_to_first_pose_s"] > 0
        assert daemon["daemon_cpu_fraction_of_a_core"] > 0
    assert data["daemon"]["poses_with_root_position"] == 0  # --model alone: no translation stage
    assert data["daemon_translation"]["poses_with_root_position"] == data["daemon_translation"]["poses"]
    stages = data["stages"]
    for label in ("graph", "numpy", "stream"):
        costs = stages[label]["stages"]
        # with the packaged translation stage (as prosipd runs by default) its call and the fusion are stages too
        assert set(costs) == {"assemble", "calibrate", "features", "inference", "post_processing", "translation",
                              "fusion", "publish"}
        assert stages["translation_model"] is not None
        assert all(v["cpu_ms_per_frame"] >= 0 and v["n"] > 0 for v in costs.values())
        assert stages[label]["cpu_ms_per_frame"] > 0
    assert stages["post_processing_speedup"] > 0 and "1b. daemon main thread" in printed
    # the streaming graph's call with its state bound in place against the state fed through session.run
    state = data["stream_state"]
    assert state["calls"] > 0 and state["bound"]["cpu_p50"] > 0 and state["fed"]["cpu_p50"] > 0
    assert state["max_output_difference"] < 1e-5 and "1c. streaming graph call" in printed
    # the floor under every ONNX Runtime call: an empty graph, paced and back to back, run and bound
    floor = data["call_floor"]
    assert floor["calls"] > 0 and "1d. an empty ONNX Runtime call" in printed
    assert all(floor[f"{kind}_{pace}"]["cpu_p50"] > 0 for kind in ("run", "bound") for pace in ("paced", "warm"))
    assert data["throughput"]["threads_1"]["frames"] == data["throughput"]["threads_2"]["frames"] > 0
    accuracy = data["accuracy"]
    # the float32 graphs compute the torch model's function: the same errors to rounding
    for name in ("full", "deploy_traced", "deploy_fp32"):
        assert abs(accuracy[name]["jae_minus_fp32_deg"]) < 1e-3, name
    assert np.isfinite(accuracy["deploy_int8"]["jae_deg"])
    assert "1. inference per output frame" in printed and "5. accuracy" in printed


def test_bad_arguments_are_one_line(tmp_path, capsys):
    missing = tmp_path / "missing.npz"
    assert main(["--tiny", "--cache", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(missing) in err and len(err.splitlines()) == 1
    assert main(["--tiny", "--skip", "everything"]) == 2
    assert "unknown section" in capsys.readouterr().err


def test_sample_windows_follow_the_models_layout(tiny_cache):
    """A transpose72 model gets 72-feature windows of the cache's test data (it used to crash: prosip60 only)."""
    wide = sample_windows(tiny_cache, "transpose72", 8, seed=1)
    paper = sample_windows(tiny_cache, "prosip60", 8, seed=1)
    assert wide.shape == (8, 26, 72) and paper.shape == (8, 26, 60)
    # the same windows: the five root-relative orientations agree between the two layouts (not seeded noise)
    np.testing.assert_array_equal(wide[..., 18:63].reshape(8, 26, 5, 9), paper.reshape(8, 26, 5, 12)[..., :9])
    # transpose72's last nine features are the root sensor's own orientation: a rotation matrix
    root = wide[..., 63:].reshape(-1, 3, 3).astype(np.float64)
    np.testing.assert_allclose(root @ np.swapaxes(root, -1, -2), np.broadcast_to(np.eye(3), root.shape), atol=1e-5)


def test_parallel_batches_give_the_same_poses(tiny_model_path):
    """OnnxPoser with 2 threads runs batches concurrently: the result must not depend on it."""
    from prosip.poser import OnnxPoser

    rng = np.random.default_rng(0)
    windows = rng.standard_normal((100, 26, 60)).astype(np.float32)
    one = OnnxPoser(tiny_model_path, threads=1).run_windows(windows)
    two = OnnxPoser(tiny_model_path, threads=2).run_windows(windows)
    assert one.shape == (100, 15, 3, 3)
    np.testing.assert_allclose(one, two, rtol=0, atol=1e-6)  # float32 graph: no bit-exactness across kernels
