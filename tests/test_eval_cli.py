"""prosip-eval end to end: a tiny exported model on a tiny generated cache -> table, JSON and figures."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prosip.evaluation.cli import main
from prosip.motion.cache import save_cache


@pytest.fixture(scope="module")
def tiny_cache(tmp_path_factory):
    from prosip.models.data import generate_sequences

    sequences = generate_sequences(num_sequences=5, frames=90, seed=7, subjects=3)
    # subjects s0, s1 -> test; s2 -> train
    path = tmp_path_factory.mktemp("cache") / "tiny.npz"
    save_cache(path, sequences, {"s0": "test", "s1": "test", "s2": "train"})
    return path


def _run(capsys, *argv):
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def test_table_json_and_figures(tiny_model_path, tiny_cache, tmp_path, capsys):
    out = tmp_path / "eval"
    code, stdout, _ = _run(capsys, tiny_model_path, tiny_model_path, "--label", "learned", "--label", "fixed",
                           "--cache", tiny_cache, "--out", out, "--quiet", "--render-frames", "3")
    assert code == 0
    assert "**Pooled**" in stdout and "**Per subject**" in stdout and "| learned | s0 |" in stdout
    assert "VPE skipped" in stdout
    assert (out / "results.md").read_text() == stdout
    data = json.loads((out / "results.json").read_text())
    first = data["models"][0]
    assert first["protocol"] == "online" and first["split"] == "test"
    assert first["pooled"]["sequences"] == 4 and first["pooled"]["frames"] == 4 * 90
    assert set(first["per_subject"]) == {"s0", "s1"}
    assert "vpe" not in first["pooled"] and first["vpe"].startswith("skipped")
    assert first["pooled"]["jae"]["mean"] > 0 and first["units"]["jitter"] == "10² m/s³"
    truth = first["pooled"]["jitter_true"]["mean"]  # the mocap's own jitter, printed beside the models'
    assert truth > 0 and f"Jitter of the ground truth itself (the mocap through the same forward kinematics): " \
        f"{truth:.2f}" in stdout
    # the same file under two labels: identical numbers
    assert data["models"][1]["pooled"]["jae"] == first["pooled"]["jae"]
    for name in ("error_histogram", "per_joint_error", "error_over_time", "skeletons"):
        assert (out / f"{name}.png").stat().st_size > 5000, name


def test_mirror_average_changes_the_estimate_not_the_report(tiny_model_path, tiny_cache, tmp_path, capsys):
    plain = tmp_path / "plain"
    averaged = tmp_path / "averaged"
    common = ["--cache", tiny_cache, "--quiet", "--no-plots", "--no-static", "--no-references"]
    assert _run(capsys, tiny_model_path, *common, "--out", plain)[0] == 0
    assert _run(capsys, tiny_model_path, *common, "--out", averaged, "--mirror-average")[0] == 0
    a, b = (json.loads((d / "results.json").read_text())["models"][0]["pooled"] for d in (plain, averaged))
    assert a["frames"] == b["frames"] and a["jae"]["mean"] != b["jae"]["mean"]


def test_checkpoint_offline_and_prior_samples(tiny_cache, tmp_path, capsys):
    torch = pytest.importorskip("torch")
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import TINY_MODEL_CONFIG
    from prosip.models.network import ModelConfig, ProSIP

    torch.manual_seed(0)
    ckpt = tmp_path / "tiny.pt"
    save_checkpoint(ckpt, ProSIP(ModelConfig(**TINY_MODEL_CONFIG)))
    out = tmp_path / "eval"
    code, stdout, _ = _run(capsys, ckpt, "--cache", tiny_cache, "--offline", "--out", out, "--quiet",
                           "--prior-samples", "3", "--split", "train")
    assert code == 0
    assert "offline protocol" in stdout
    assert json.loads((out / "results.json").read_text())["models"][0]["pooled"]["sequences"] == 1
    assert (out / "prior_samples.png").stat().st_size > 5000


@pytest.mark.parametrize("case", ["no-cache", "not-onnx", "bad-split", "offline-deploy", "labels", "sequence"])
def test_bad_inputs_give_one_line_errors(case, tiny_model_path, tiny_cache, tmp_path, capsys):
    junk = tmp_path / "junk.onnx"
    junk.write_bytes(b"not a model")
    argv = {
        "no-cache": [tiny_model_path, "--cache", tmp_path / "missing.npz"],
        "not-onnx": [junk, "--cache", tiny_cache],
        "bad-split": [tiny_model_path, "--cache", tiny_cache, "--split", "nope"],
        "offline-deploy": [tiny_model_path, "--cache", tiny_cache, "--offline"],
        "labels": [tiny_model_path, "--cache", tiny_cache, "--label", "a", "--label", "b"],
        "sequence": [tiny_model_path, "--cache", tiny_cache, "--sequence", "absent"],
    }[case]
    code, _, err = _run(capsys, *argv, "--quiet")
    assert code != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("prosip-eval: error:"), err
    assert "Traceback" not in err


def test_reference_rows_joint_groups_and_static_poses(tiny_model_path, tiny_cache, tmp_path, capsys):
    out = tmp_path / "eval"
    code, stdout, _ = _run(capsys, tiny_model_path, "--label", "tiny", "--cache", tiny_cache, "--out", out,
                           "--quiet", "--no-plots")
    assert code == 0
    assert "**Per joint group**" in stdout and "**Static poses**" in stdout and "**Per trial**" in stdout
    assert "| *sensor copy* |" in stdout and "| *mean pose* |" in stdout
    for pose in ("T-pose", "A-pose", "arms down", "sitting", "squat"):
        assert f"| tiny | {pose} |" in stdout
    models = {m["label"]: m for m in json.loads((out / "results.json").read_text())["models"]}
    assert models["sensor copy"]["reference"] and not models["tiny"]["reference"]
    # the generated sequences' sensors are exact: copying them leaves no error on the sensored bones
    assert models["sensor copy"]["joint_groups_deg"]["sensored bones"] < 0.1
    assert models["mean pose"]["joint_groups_deg"]["sensored bones"] > 1.0
    # away from the sensored bones both references are the same mean pose
    assert models["sensor copy"]["joint_groups_deg"]["other reduced joints"] == pytest.approx(
        models["mean pose"]["joint_groups_deg"]["other reduced joints"], abs=1e-6)
    assert set(models["tiny"]["static_poses_deg"]) == {"T-pose", "A-pose", "arms down", "sitting", "squat"}
    # per trial: every test sequence on stdout
    assert stdout.count("| generated_") >= 4
    code, stdout, _ = _run(capsys, tiny_model_path, "--cache", tiny_cache, "--quiet", "--no-references",
                           "--no-static", "--no-per-trial")
    assert code == 0 and "sensor copy" not in stdout and "Static poses" not in stdout and "Per trial" not in stdout


def test_static_poses_are_the_poses_they_are_named_after():
    import numpy as np

    from prosip.evaluation.static_poses import static_pose_sequences
    from prosip.features import local_to_global
    from prosip.rotations import geodesic_angle
    from prosip.skeleton import JOINT_NAMES

    seqs = {s.name.removeprefix("static/"): s for s in static_pose_sequences(seconds=0.5)}
    tpose = seqs["T-pose"]
    assert len(tpose) == 30 and np.abs(tpose.acc).max() < 1e-9  # still: no acceleration
    np.testing.assert_allclose(tpose.ori, np.broadcast_to(np.eye(3), tpose.ori.shape), atol=1e-9)
    down = np.array([0.0, -1.0, 0.0])
    for name in ("sitting", "squat"):
        glob = local_to_global(seqs[name].pose[:1])[0]
        thigh = glob[JOINT_NAMES.index("left_hip")] @ down
        foot = glob[JOINT_NAMES.index("left_ankle")]
        np.testing.assert_allclose(thigh, [0.0, 0.0, 1.0], atol=1e-9)  # thighs level, pointing forward
        np.testing.assert_allclose(foot, np.eye(3), atol=1e-9)  # feet flat
    shin = local_to_global(seqs["sitting"].pose[:1])[0][JOINT_NAMES.index("left_knee")] @ down
    np.testing.assert_allclose(shin, down, atol=1e-9)  # sitting: shins upright
    arms = local_to_global(seqs["A-pose"].pose[:1])[0][JOINT_NAMES.index("left_shoulder")]
    assert np.degrees(geodesic_angle(arms, np.eye(3))) == pytest.approx(45.0, abs=1e-6)


def test_static_poses_reached_by_a_transition(tiny_model_path, capsys):
    """--transition: stand in the T-pose 1 s, ease into the pose, hold it; the feet stay on the floor."""
    import numpy as np

    from prosip.evaluation.static_poses import HELD_FROM, STATIC_POSES, static_pose_sequences
    from prosip.evaluation.static_poses import main as static_main
    from prosip.motion.body import builtin_body

    cold = {s.name: s for s in static_pose_sequences(seconds=0.5)}
    assert all(s.meta[HELD_FROM] == 0 for s in cold.values())
    reached = {s.name: s for s in static_pose_sequences(seconds=0.5, transition=0.5)}
    squat = reached["transition/squat"]
    assert squat.meta[HELD_FROM] == 60 + 30 and len(squat) == 90 + 30
    np.testing.assert_allclose(squat.pose[:60], np.broadcast_to(np.eye(3), squat.pose[:60].shape), atol=1e-12)
    np.testing.assert_allclose(squat.pose[90:], np.broadcast_to(STATIC_POSES["squat"], squat.pose[90:].shape),
                               atol=1e-9)
    assert np.abs(squat.acc[:55]).max() < 1e-9 and np.abs(squat.acc[65:85]).max() > 0.1  # still, then moving
    _, world = builtin_body().forward(squat.pose, squat.trans)
    lowest = world[:, [7, 8, 10, 11], 1].min(axis=1)
    np.testing.assert_allclose(lowest, lowest[0], atol=1e-9)  # the lowest foot point never leaves the floor
    np.testing.assert_allclose(cold["static/squat"].ori, squat.ori[90:], atol=1e-9)  # the same held pose
    assert static_main(["--model", str(tiny_model_path), "--transition", "0.5"]) == 0
    rows = [line for line in capsys.readouterr().out.splitlines() if line.startswith("| ") and "worst" not in line]
    assert [r.split("|")[1].strip() for r in rows] == list(STATIC_POSES)


def test_training_curves_figure(tmp_path):
    from prosip.evaluation.plots import training_curves

    logs = []
    for k, extra in enumerate(("", ",train_prior_rec")):
        path = tmp_path / f"log{k}.csv"
        rows = [f"step,train_rec,val_loss,val_angle_deg{extra}"]
        rows += [f"{s},{1.0 / s},{2.0 / s},{10 + 1.0 / s}" + (f",{1.5 / s}" if extra else "") for s in (1, 2, 3)]
        path.write_text("\n".join(rows) + "\n")
        logs.append((f"stage{k + 1}", path))
    out = training_curves(logs, tmp_path / "curves.png")
    assert out.stat().st_size > 5000


def test_results_tool_writes_a_report_per_evaluation_and_the_summary(tiny_cache, tiny_model_path, tmp_path,
                                                                      monkeypatch, capsys):
    """`make results` in small: the evaluation caches it finds, one report each, one summary row per model."""
    import shutil

    from prosip.tools import results

    monkeypatch.chdir(tmp_path)
    (tmp_path / "cache").mkdir()
    shutil.copy(tiny_cache, tmp_path / "cache" / "tiny_eval.npz")  # present: nothing is prepared
    monkeypatch.setattr(results, "EVALUATIONS", (("tiny_test", "tiny", "test"),))
    assert results.main(["--model", f"a={tiny_model_path}", "--model", f"b={tiny_model_path}", "--out", "out",
                         "--threads", "2"]) == 0
    summary = (tmp_path / "out" / "summary.md").read_text()
    rows = [line for line in summary.splitlines() if line.startswith("| tiny_test")]
    assert [r.split("|")[2].strip() for r in rows] == ["a", "b", "*sensor copy*", "*mean pose*"]
    a, b = ([float(v) for v in row.split("|")[5:8]] for row in rows[:2])
    np.testing.assert_allclose(a, b, atol=0.02, err_msg="the same model gives the same figures (JAE, JPE, SIP)")
    assert (tmp_path / "out" / "tiny_test" / "results.md").is_file() and summary in capsys.readouterr().out


def test_sensor_caps_tool_gives_the_evaluations_sensored_bones_and_the_cap_flag_agrees(tiny_model_path, tiny_cache,
                                                                                       tmp_path, capsys):
    """python -m prosip.tools.sensor_caps: its model and sensor-copy rows are prosip-eval's "sensored bones" of the
    model and of the sensor-copy reference; a cap row is what `prosip-eval --sensor-cap` reports; a cap wider
    than any correction leaves the model as it is."""
    from prosip.tools.sensor_caps import main as caps

    common = ["--cache", tiny_cache, "--quiet", "--no-plots", "--no-static"]
    assert _run(capsys, tiny_model_path, *common, "--out", tmp_path / "plain")[0] == 0
    assert _run(capsys, tiny_model_path, *common, "--no-references", "--out", tmp_path / "capped",
                "--sensor-cap", "5")[0] == 0
    plain = json.loads((tmp_path / "plain" / "results.json").read_text())["models"]
    capped = json.loads((tmp_path / "capped" / "results.json").read_text())["models"][0]
    group = {m["label"]: m["joint_groups_deg"]["sensored bones"] for m in plain}
    assert caps(["--cache", str(tiny_cache), "--model", str(tiny_model_path), "--caps", "5,180"]) == 0
    rows = {line.split("|")[1].strip(): line.split("|")[2:-1] for line in capsys.readouterr().out.splitlines()
            if line.startswith("| ") and not line.startswith("| estimate")}
    mean = {label: float(cells[5].strip(" *")) for label, cells in rows.items()}
    assert set(mean) == {"sensor copy", "model", "cap 5°", "cap 180°"}
    model_label = next(label for label in group if label not in ("sensor copy", "mean pose"))
    assert mean["model"] == pytest.approx(group[model_label], abs=2e-3)
    assert mean["sensor copy"] == pytest.approx(group["sensor copy"], abs=2e-3)
    assert mean["cap 5°"] == pytest.approx(capped["joint_groups_deg"]["sensored bones"], abs=2e-3)
    assert mean["cap 180°"] == pytest.approx(mean["model"], abs=2e-3)
    assert mean["cap 5°"] != pytest.approx(mean["model"], abs=1e-3)  # the tiny model strays further than 5°
    with pytest.raises(SystemExit):
        caps(["--cache", str(tiny_cache), "--caps", "0"])
    assert "each cap must be positive" in capsys.readouterr().err


def test_tilt_upright_flag_leaves_a_prosip60_model_as_it_is(tiny_model_path, tiny_cache, tmp_path, capsys):
    """--tilt-upright turns the readings a prosip60 model cannot see the tilt of: the same figures."""
    common = ["--cache", tiny_cache, "--quiet", "--no-plots", "--no-static", "--no-references"]
    assert _run(capsys, tiny_model_path, *common, "--out", tmp_path / "plain")[0] == 0
    assert _run(capsys, tiny_model_path, *common, "--out", tmp_path / "upright", "--tilt-upright")[0] == 0
    plain, upright = (json.loads((tmp_path / folder / "results.json").read_text())["models"][0]
                      for folder in ("plain", "upright"))
    for metric in ("jae", "jpe", "sip"):
        assert plain["pooled"][metric]["mean"] == pytest.approx(upright["pooled"][metric]["mean"], abs=1e-3), metric
