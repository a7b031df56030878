"""Training: the data interface, loss going down, determinism and resume, DDP with two gloo processes,
and the prosip-train / prosip-export command lines end to end."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
import torch

from prosip.contract import read_onnx_contract
from prosip.errors import InputFileError
from prosip.models.checkpoint import load_checkpoint, read_checkpoint
from prosip.models.data import MixedBatches, WindowSource, generate_sequences, split_by_subject, split_counts
from prosip.models.export import main as export_main
from prosip.models.train import load_config, parse_config, train
from prosip.models.train import main as train_main

REPO = Path(__file__).resolve().parents[1]
TINY_TOML = REPO / "models" / "configs" / "tiny.toml"
BIN = Path(sys.executable).parent


@pytest.fixture(autouse=True, scope="module")
def one_torch_thread():
    """Tiny models run fastest on one thread, above all on a busy shared machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def tiny_config(out: Path, **train_overrides):
    data = tomllib.loads(TINY_TOML.read_text())
    data["train"].update(out_dir=str(out), **train_overrides)
    return parse_config(data, TINY_TOML)


# --- data interface -----------------------------------------------------------------------------
def test_batches_mix_sources_at_the_fixed_ratio() -> None:
    assert split_counts(128, [0.8, 0.2]) == [102, 26]
    assert sum(split_counts(7, [1, 1, 1])) == 7
    synthetic = WindowSource("synthetic", generate_sequences(3, 80, seed=1), window=20)
    real = WindowSource("real", [s for s in generate_sequences(2, 80, seed=9)], window=20)
    real.inputs = [x + 100.0 for x in real.inputs]  # mark the real windows
    batches = MixedBatches([synthetic, real], [0.8, 0.2], batch_size=10, seed=4)
    x, y = batches.batch(0)
    assert x.shape == (10, 20, 60) and y.shape == (10, 20, 15, 3, 3) and x.dtype == torch.float32
    assert int((x.mean(dim=(1, 2)) > 50).sum()) == 2
    assert torch.equal(batches.batch(5)[0], batches.batch(5)[0])
    assert not torch.equal(batches.batch(5)[0], batches.batch(6)[0])
    other_rank = MixedBatches([synthetic, real], [0.8, 0.2], batch_size=10, seed=4, rank=1)
    assert not torch.equal(other_rank.batch(0)[0], x)


def test_windows_hold_normalised_inputs_and_targets() -> None:
    from prosip.features import normalize_imu, pose_targets

    seqs = generate_sequences(2, 50, seed=3)
    source = WindowSource("g", seqs + generate_sequences(1, 10, seed=4), window=25)
    assert source.skipped == 1 and source.num_sequences == 2
    x, y = source.tiled_windows()
    assert x.shape == (4, 25, 60)
    assert np.allclose(x[1], normalize_imu(seqs[0].ori, seqs[0].acc)[25:50], atol=1e-6)
    assert np.allclose(y[2], pose_targets(seqs[1].pose)[:25], atol=1e-6)


def test_split_by_subject_keeps_subjects_apart() -> None:
    seqs = generate_sequences(8, 30, seed=0, subjects=4)
    train_part, val_part = split_by_subject(seqs, val_fraction=0.25, seed=0)
    assert len(val_part) == 2 and {s.subject for s in train_part}.isdisjoint({s.subject for s in val_part})
    train_part, val_part = split_by_subject(seqs, val_subjects=["s1", "s3"])
    assert {s.subject for s in val_part} == {"s1", "s3"} and len(train_part) == 4


# --- training -----------------------------------------------------------------------------------
def test_tiny_training_lowers_the_loss(tmp_path: Path) -> None:
    summary = train(tiny_config(tmp_path, max_steps=30, eval_every=10), progress=False)
    rows = (tmp_path / "log.csv").read_text().splitlines()
    header, values = rows[0].split(","), [dict(zip(rows[0].split(","), r.split(","), strict=True)) for r in rows[1:]]
    assert {"train_rec", "train_kl", "train_exp", "val_loss", "val_angle_deg", "val_joints_cm"} <= set(header)
    first, last = float(values[0]["val_loss"]), float(values[-1]["val_loss"])
    assert last < 0.85 * first
    assert float(values[-1]["val_joints_cm"]) < float(values[0]["val_joints_cm"])  # the joints follow the rotations
    assert float(values[-1]["train_total"]) < float(values[0]["train_total"])
    assert summary["steps"] == 30 and summary["stop_reason"] == "max_steps"
    state = torch.load(tmp_path / "best.pt", weights_only=True)
    assert state["input_layout"] == "prosip60" and state["config"]["model"]["latent"] == 16


def test_online_terms_are_logged_and_pick_the_best_checkpoint(tmp_path: Path) -> None:
    data = tomllib.loads(TINY_TOML.read_text())
    data["model"].update(lambda_online=1.0, lambda_online_velocity=10.0)
    data["train"].update(out_dir=str(tmp_path), max_steps=6, eval_every=3, select_on="val_online_loss")
    summary = train(parse_config(data, TINY_TOML), progress=False)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert {"train_online_rec", "train_online_vel", "val_online_loss", "val_online_vel",
            "val_online_angle_deg"} <= set(rows[0])
    best = min(float(r["val_online_loss"]) for r in rows)
    assert summary["best_val_loss"] == pytest.approx(best)


def test_keep_checkpoints_saves_the_weights_of_every_validation(tmp_path: Path) -> None:
    train(tiny_config(tmp_path, max_steps=6, eval_every=3, keep_checkpoints=True), progress=False)
    kept = sorted(p.name for p in tmp_path.glob("step*.pt"))
    assert kept == ["step3.pt", "step6.pt"]
    last, six = (torch.load(tmp_path / n, weights_only=True) for n in ("last.pt", "step6.pt"))
    for name, value in last["model_state"].items():
        torch.testing.assert_close(six["model_state"][name], value)
    train(tiny_config(tmp_path / "plain", max_steps=3, eval_every=3), progress=False)
    assert not list((tmp_path / "plain").glob("step*.pt"))


def test_training_is_deterministic_and_resumes_exactly(tmp_path: Path) -> None:
    train(tiny_config(tmp_path / "a", max_steps=8, eval_every=4), progress=False)
    train(tiny_config(tmp_path / "b", max_steps=4, eval_every=4), progress=False)
    train(tiny_config(tmp_path / "b", max_steps=8, eval_every=4), resume=tmp_path / "b" / "last.pt", progress=False)
    a = read_checkpoint(tmp_path / "a" / "last.pt")
    b = read_checkpoint(tmp_path / "b" / "last.pt")
    assert a["trainer"]["step"] == b["trainer"]["step"] == 8
    for key, value in a["model_state"].items():
        torch.testing.assert_close(value, b["model_state"][key], rtol=1e-5, atol=1e-6, msg=key)
    assert len((tmp_path / "b" / "log.csv").read_text().splitlines()) == 3  # header + 2 validations


def test_init_fine_tunes_from_weights_with_a_fresh_schedule(tmp_path: Path) -> None:
    train(tiny_config(tmp_path / "pre", max_steps=6, eval_every=3), progress=False)
    pretrained = read_checkpoint(tmp_path / "pre" / "last.pt")
    summary = train(tiny_config(tmp_path / "fine", max_steps=0, eval_every=1, patience=1, lr=1e-12),
                    init=tmp_path / "pre" / "last.pt", progress=False)
    fine = read_checkpoint(tmp_path / "fine" / "best.pt")
    assert fine["trainer"]["step"] == 1 and fine["trainer"]["init"].endswith("last.pt")
    assert summary["stop_reason"] == "early_stopping"  # best-so-far restarted: step 1 is the first best
    for key, value in pretrained["model_state"].items():  # lr ~ 0: the weights are the pre-trained ones
        assert torch.allclose(value, fine["model_state"][key], atol=1e-6), key


def test_init_names_the_loss_settings_that_differ_from_the_checkpoint(tmp_path: Path, capsys) -> None:
    """A checkpoint from before a field existed trained with its default: a config that sets it is named."""
    train(tiny_config(tmp_path / "pre", max_steps=1, eval_every=1), progress=False)
    state = read_checkpoint(tmp_path / "pre" / "last.pt")
    del state["model_config"]["lambda_joint_velocity"]  # as written before the field was added
    torch.save(state, tmp_path / "old.pt")
    cfg = tiny_config(tmp_path / "fine", max_steps=1, eval_every=1)
    cfg.model.lambda_joint_velocity = 0.5
    capsys.readouterr()
    train(cfg, init=tmp_path / "old.pt", progress=False)
    assert "same network, new lambda_joint_velocity from the config" in capsys.readouterr().out


def test_early_stopping_and_wall_time(tmp_path: Path) -> None:
    summary = train(tiny_config(tmp_path / "es", max_steps=0, eval_every=1, patience=1, lr=1e-9), progress=False)
    assert summary["stop_reason"] == "early_stopping" and summary["steps"] < 20
    summary = train(tiny_config(tmp_path / "wt", max_steps=0, max_minutes=1e-9), progress=False)
    assert summary["stop_reason"] == "max_minutes"
    assert (tmp_path / "wt" / "last.pt").is_file() and (tmp_path / "wt" / "best.pt").is_file()
    summary = train(tiny_config(tmp_path / "cut", max_steps=50, stop_at_step=3, lr_schedule="cosine"), progress=False)
    assert summary["stop_reason"] == "stop_at_step" and summary["steps"] == 3


@pytest.mark.parametrize("switch", [{"prior": "fixed"}, {"arch": "regressor"}])
def test_ablation_switches_train_and_load(tmp_path: Path, switch: dict) -> None:
    data = tomllib.loads(TINY_TOML.read_text())
    data["model"].update(switch)
    data["train"].update(out_dir=str(tmp_path), max_steps=4, eval_every=2)
    train(parse_config(data, TINY_TOML), progress=False)
    model, cfg = load_checkpoint(tmp_path / "best.pt")
    assert {k: getattr(cfg, k) for k in switch} == switch
    assert model(torch.zeros(1, 26, 60)).shape == (1, 26, 15, 3, 3)


def test_ddp_two_gloo_processes(tmp_path: Path) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [str(BIN / "torchrun"), "--standalone", "--nproc_per_node=2", "-m", "prosip.models.train",
           "--config", str(TINY_TOML), "--out", str(tmp_path), "--max-steps", "4", "--no-progress"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=240)
    assert done.returncode == 0, done.stderr[-2000:]
    state = read_checkpoint(tmp_path / "last.pt")
    assert state["summary"]["world_size"] == 2 and state["trainer"]["step"] == 4
    assert state["trainer"]["frames"] == 4 * 16 * 30  # the global batch of 16 split over 2 processes


# --- command lines ------------------------------------------------------------------------------
def test_train_and_export_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert train_main(["--config", str(TINY_TOML), "--out", str(tmp_path / "run"), "--max-steps", "10",
                       "--no-progress"]) == 0
    assert train_main(["--config", str(TINY_TOML), "--out", str(tmp_path / "run"), "--max-steps", "12",
                       "--no-progress", "--resume"]) == 0
    assert read_checkpoint(tmp_path / "run" / "last.pt")["trainer"]["step"] == 12
    for graph in ("deploy", "full"):
        onnx_path = tmp_path / f"{graph}.onnx"
        assert export_main([str(tmp_path / "run" / "best.pt"), "-o", str(onnx_path), "--graph", graph]) == 0
        contract = read_onnx_contract(onnx_path)
        assert contract.training["steps"] == 10 and contract.training["checkpoint"] == "best.pt"
        assert contract.output_time_index == (20 if graph == "deploy" else None)
    assert "wrote" in capsys.readouterr().out
    # --seed overrides train.seed: another seed, other weights
    assert train_main(["--config", str(TINY_TOML), "--out", str(tmp_path / "seed3"), "--max-steps", "1",
                       "--no-progress", "--seed", "3"]) == 0
    other = read_checkpoint(tmp_path / "seed3" / "last.pt")
    assert other["config"]["train"]["seed"] == 3
    first = read_checkpoint(tmp_path / "run" / "last.pt")["model_state"]
    assert any(not torch.equal(first[k], other["model_state"][k]) for k in first)


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    cases = {
        "not valid TOML": "[model\n",
        "unknown field model.widht": "[model]\nwidht = 3\n",
        "arch='gan'": '[model]\narch = "gan"\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "train.batch_size": '[train]\nbatch_size = "big"\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "cache file not found": '[[data.sources]]\nname="cmu"\npath="/nonexistent/cmu.npz"\n',
        "no [[data.sources]]": "[train]\nseed = 1\n",
        "data.val_subjects='01' must be a list":
            '[data]\nval_subjects = "01"\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "train.device (cpu, cuda or auto)": '[train]\ndevice = "tpu"\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "bad generated table": '[[data.sources]]\nname="g"\ngenerated={ frams = 3 }\n',
        "train.select_on (val_loss or val_online_loss)":
            '[train]\nselect_on = "jae"\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "data.window (the online terms":
            '[model]\nlambda_online = 1.0\n[data]\nwindow = 20\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "field data.sources[0].path=5 must be str": '[[data.sources]]\nname="x"\npath=5\n',
        "field data.validation[0].path=[] must be str":
            '[[data.sources]]\nname="x"\ngenerated={}\n[[data.validation]]\nname="v"\npath=[]\n',
        "field data.sources[0].name=7 must be str": '[[data.sources]]\nname=7\ngenerated={}\n',
        "field data.sources[0].generated=3 must be a table": '[[data.sources]]\nname="x"\ngenerated=3\n',
        "field train.stop_at_step is out of range":
            '[train]\nstop_at_step = -3\n[[data.sources]]\nname="x"\ngenerated={}\n',
        "field train.warmup_steps is out of range":
            '[train]\nwarmup_steps = -1\n[[data.sources]]\nname="x"\ngenerated={}\n',
    }
    for expected, text in cases.items():
        bad.write_text(text)
        assert train_main(["--config", str(bad), "--out", str(tmp_path / "o")]) != 0, expected
        err = capsys.readouterr().err
        assert len(err.strip().splitlines()) == 1 and expected in err and str(bad) in err, err
    assert train_main(["--config", str(tmp_path / "absent.toml")]) != 0
    assert "config file not found" in capsys.readouterr().err
    (tmp_path / "junk.pt").write_bytes(b"not a checkpoint")
    assert train_main(["--config", str(TINY_TOML), "--init", str(tmp_path / "junk.pt"), "--resume"]) != 0
    assert "give one of them" in capsys.readouterr().err
    assert train_main(["--config", str(TINY_TOML), "--out", str(tmp_path / "o"), "--init",
                       str(tmp_path / "junk.pt")]) != 0
    assert "junk.pt" in capsys.readouterr().err
    assert export_main([str(tmp_path / "junk.pt"), "-o", str(tmp_path / "j.onnx")]) != 0
    assert "not a readable checkpoint" in capsys.readouterr().err
    # the installed console script really exits non-zero with one line on stderr
    done = subprocess.run([str(BIN / "prosip-export"), str(tmp_path / "missing.pt"), "-o", str(tmp_path / "m.onnx")],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode != 0 and done.stderr.strip().count("\n") == 0 and "checkpoint file not found" in done.stderr
    assert load_config(TINY_TOML).model.width == 32
    paper = load_config(REPO / "models" / "configs" / "paper.toml")
    assert (paper.model.width, paper.model.latent, paper.train.batch_size) == (256, 1024, 128)
    assert [s.weight for s in paper.data.sources] == [0.8, 0.2]


def test_resume_refuses_a_weights_only_checkpoint_before_loading_data(tmp_path: Path, capsys) -> None:
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.network import ProSIP

    run = tmp_path / "run.pt"  # what training writes: weights, optimiser and trainer state
    model = ProSIP(load_config(TINY_TOML).model)
    save_checkpoint(run, model, optimizer_state=torch.optim.Adamax(model.parameters()).state_dict(),
                    trainer={"step": 3, "frames": 90}, summary={"stop_reason": "max_steps"})
    weights = tmp_path / "weights.pt"
    assert export_main([str(run), "-o", str(tmp_path / "m.onnx"), "--weights", str(weights)]) == 0
    capsys.readouterr()
    assert train_main(["--config", str(TINY_TOML), "--out", str(tmp_path / "o"), "--no-progress",
                       "--resume", str(weights)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "weights.pt" in err, err
    assert "weights only (no optimiser state): use --init to start from it" in err
    assert not (tmp_path / "o" / "last.pt").exists()
    # the checkpoint is read before the data: a missing one is named, not the config's missing cache
    config = tmp_path / "absent_cache.toml"
    config.write_text('[[data.sources]]\nname="cmu"\npath="/nonexistent/cmu.npz"\n')
    for option in ("--resume", "--init"):
        assert train_main(["--config", str(config), "--out", str(tmp_path / "o"), option,
                           str(tmp_path / "missing.pt")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "missing.pt: checkpoint file not found" in err, (option, err)


@pytest.mark.parametrize("config", sorted((REPO / "models" / "configs").rglob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_loads(config: Path) -> None:
    """The recipes in docs/RESULTS.md and the Makefile parse (a misspelt field would only show hours in)."""
    cfg = load_config(config)
    assert cfg.train.out_dir and cfg.data.sources


def test_trains_from_a_prepared_cache_file(tmp_path: Path) -> None:
    from prosip.motion.cache import save_cache

    seqs = generate_sequences(6, 90, seed=5, subjects=3)
    cache = save_cache(tmp_path / "cmu_train.npz", seqs, splits={"s0": "train", "s1": "train", "s2": "test"})
    data = tomllib.loads(TINY_TOML.read_text())
    data["data"].update(val_subjects=["s1"])
    data["data"]["sources"] = [{"name": "cmu", "path": str(cache), "split": "train", "weight": 1.0}]
    data["train"].update(out_dir=str(tmp_path / "run"), max_steps=2, eval_every=2)
    summary = train(parse_config(data, TINY_TOML), progress=False)
    (source,) = summary["data"]["sources"]
    assert source["sequences"] == 2 and source["val_subjects"] == ["s1"]  # s2 is test: never seen
    assert summary["data"]["val_frames"] == 180


def test_a_source_can_take_only_the_sequences_of_one_augmentation(tmp_path: Path) -> None:
    """`name_contains` (e.g. "+offsets"): one augmentation of a cache as its own share of every batch."""
    import dataclasses

    from prosip.errors import InputFileError
    from prosip.models.train import SourceConfig, load_source
    from prosip.motion.cache import save_cache

    seqs = generate_sequences(4, 60, seed=5, subjects=2)
    seqs += [dataclasses.replace(seqs[0], name=f"{seqs[0].name}+offsets")]
    cache = save_cache(tmp_path / "c.npz", seqs, splits={"s0": "train", "s1": "train"})
    chosen = load_source(SourceConfig(name="c", path=str(cache), name_contains="+offsets"), "cfg.toml")
    assert [s.name for s in chosen] == [f"{seqs[0].name}+offsets"]
    assert len(load_source(SourceConfig(name="c", path=str(cache)), "cfg.toml")) == 5
    with pytest.raises(InputFileError, match="whose name contains '~nothing'"):
        load_source(SourceConfig(name="c", path=str(cache), name_contains="~nothing"), "cfg.toml")


def test_cosine_learning_rate_schedule_is_a_function_of_the_step() -> None:
    from prosip.models.train import OptimConfig, learning_rate

    t = OptimConfig(lr=1e-3, lr_schedule="cosine", lr_final_fraction=0.1, max_steps=1000)
    assert learning_rate(t, 0) == pytest.approx(1e-3)
    assert learning_rate(t, 500) == pytest.approx(0.55e-3)
    assert learning_rate(t, 1000) == pytest.approx(1e-4) and learning_rate(t, 5000) == pytest.approx(1e-4)
    assert all(learning_rate(t, k) >= learning_rate(t, k + 1) for k in range(0, 1000, 50))
    assert learning_rate(OptimConfig(lr=2e-3), 700) == 2e-3  # constant by default
    warm = OptimConfig(lr=1e-3, lr_schedule="cosine", lr_final_fraction=0.1, max_steps=1000, warmup_steps=100)
    assert learning_rate(warm, 0) == pytest.approx(1e-5, rel=1e-3)
    assert learning_rate(warm, 49) == pytest.approx(0.5 * learning_rate(t, 49))
    assert all(learning_rate(warm, k) < learning_rate(warm, k + 1) for k in range(99))
    assert learning_rate(warm, 500) == pytest.approx(learning_rate(t, 500))  # then the schedule as without


def test_fresh_sensor_errors_are_a_mounting_rotation_of_each_sensor() -> None:
    """perturb_sensors on normalised windows = normalize_imu of the same readings with every sensor turned by
    its own E_i (the strap sitting differently), and acceleration noise of the asked size."""
    from prosip.features import ACC_SCALE, normalize_imu
    from prosip.models.data import perturb_sensors
    from prosip.models.rotations import axis_angle_to_matrix

    seq = generate_sequences(1, frames=40, seed=3)[0]
    ori, acc = np.asarray(seq.ori, np.float64), np.asarray(seq.acc, np.float64)
    x = torch.from_numpy(normalize_imu(ori, acc, "prosip60").astype(np.float32))[None]
    assert torch.equal(perturb_sensors(x, 0.0, 0.0), x)
    std = np.radians(5.0)
    out = perturb_sensors(x, std, 0.0, torch.Generator().manual_seed(7))
    mount = axis_angle_to_matrix(torch.randn(1, 6, 3, generator=torch.Generator().manual_seed(7)) * std)[0]
    expected = normalize_imu(ori @ mount.double().numpy()[None], acc, "prosip60")
    np.testing.assert_allclose(out[0].numpy(), expected, atol=1e-5)
    rot = out[0].reshape(40, 5, 12)[..., :9].reshape(40, 5, 3, 3)
    np.testing.assert_allclose((rot @ rot.transpose(-1, -2)).numpy(), np.broadcast_to(np.eye(3), rot.shape), atol=1e-5)
    noisy = perturb_sensors(x.expand(64, -1, -1), 0.0, 0.5, torch.Generator().manual_seed(1))
    delta = (noisy - x).reshape(64, 40, 5, 12)
    assert torch.count_nonzero(delta[..., :9]) == 0  # orientations untouched
    assert float(delta[..., 9:].std()) * ACC_SCALE == pytest.approx(0.5, rel=0.05)
    with pytest.raises(ValueError, match="prosip60"):
        perturb_sensors(torch.zeros(1, 4, 72), 0.1, 0.0)
    # prosip63: the pelvis tilt turns with the pelvis sensor's strap
    x63 = torch.from_numpy(normalize_imu(ori, acc, "prosip63").astype(np.float32))[None]
    out = perturb_sensors(x63, std, 0.0, torch.Generator().manual_seed(7))
    np.testing.assert_allclose(out[0].numpy(), normalize_imu(ori @ mount.double().numpy()[None], acc, "prosip63"),
                               atol=1e-5)


def test_augmented_training_runs_and_refuses_other_layouts(tmp_path: Path) -> None:
    data = tomllib.loads(TINY_TOML.read_text())
    data["data"].update(augment_rotation_deg=3.0, augment_acc_std=0.2)
    data["train"].update(out_dir=str(tmp_path), max_steps=4, eval_every=2)
    assert train(parse_config(data, TINY_TOML), progress=False)["steps"] == 4
    data["model"]["input_layout"] = "transpose72"
    with pytest.raises(InputFileError, match="augment_rotation_deg"):
        parse_config(data, TINY_TOML)


def test_average_checkpoints_tool_averages_the_weights_of_one_network(tmp_path: Path, capsys) -> None:
    from prosip.models.checkpoint import load_checkpoint
    from prosip.tools.average_checkpoints import main as average_main

    train(tiny_config(tmp_path / "run", max_steps=4, eval_every=2, keep_checkpoints=True), progress=False)
    a, b = tmp_path / "run" / "step2.pt", tmp_path / "run" / "step4.pt"
    assert average_main([str(a), str(b), "-o", str(tmp_path / "avg.pt")]) == 0
    model, _ = load_checkpoint(tmp_path / "avg.pt")
    sa, sb = read_checkpoint(a)["model_state"], read_checkpoint(b)["model_state"]
    for key, value in model.state_dict().items():
        if key in sa:
            torch.testing.assert_close(value, (sa[key] + sb[key]) / 2, rtol=1e-5, atol=1e-6, msg=key)
    assert not torch.equal(sa[next(iter(sa))], sb[next(iter(sb))]), "two different steps"
    assert "optimizer_state" not in read_checkpoint(tmp_path / "avg.pt")
    other = tiny_config(tmp_path / "wide", max_steps=1, eval_every=1)
    other.model.width *= 2
    train(other, progress=False)
    capsys.readouterr()
    assert average_main([str(a), str(tmp_path / "wide" / "last.pt"), "-o", str(tmp_path / "x.pt")]) != 0
    assert "not the network of" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()
    assert average_main([str(a), "-o", str(tmp_path / "x.pt")]) != 0
    assert average_main([str(a), str(b), "-o", str(a)]) != 0


def test_widen_checkpoint_tool_keeps_the_function_and_trains_on(tmp_path: Path, capsys) -> None:
    from prosip.tools.widen_checkpoint import main as widen_main

    train(tiny_config(tmp_path / "run", max_steps=2, eval_every=2), progress=False)
    small_path, wide_path = tmp_path / "run" / "last.pt", tmp_path / "wide.pt"
    # width 32 -> 64, lstm_hidden 16 -> 32 (the MLP stays residual), latent 16 -> 40
    assert widen_main([str(small_path), "-o", str(wide_path), "--width", "64", "--lstm-hidden", "32",
                       "--latent", "40"]) == 0
    small, _ = load_checkpoint(small_path)
    wide, cfg = load_checkpoint(wide_path)
    assert (cfg.width, cfg.lstm_hidden, cfg.latent) == (64, 32, 40)
    assert sum(p.numel() for p in wide.parameters()) > 3 * sum(p.numel() for p in small.parameters())
    x = torch.from_numpy(np.random.default_rng(3).normal(size=(2, 26, 60)).astype(np.float32))
    y = torch.linalg.matrix_exp(torch.randn(2, 26, 15, 3, 3).mT - torch.randn(2, 26, 15, 3, 3))
    with torch.no_grad():
        torch.testing.assert_close(wide(x), small(x), rtol=0, atol=1e-5)
        torch.testing.assert_close(wide.prior_mean(x)[..., :16], small.prior_mean(x), rtol=0, atol=1e-5)
        torch.testing.assert_close(wide.posterior(x, y)[0][..., :16], small.posterior(x, y)[0], rtol=0, atol=1e-5)
        torch.testing.assert_close(wide.posterior(x, y)[1][..., :16], small.posterior(x, y)[1], rtol=0, atol=1e-5)
        # the new units are initialised, not silent: a wider network is not the small one padded with zeros
        assert wide.decoder.body.lstm.weight_ih_l0[16:32].abs().sum() > 0
    assert "optimizer_state" not in read_checkpoint(wide_path)
    # it is a start for --init of the wider configuration
    wider = tiny_config(tmp_path / "wide_run", max_steps=2, eval_every=2)
    wider.model.width, wider.model.lstm_hidden, wider.model.latent = 64, 32, 40
    summary = train(wider, progress=False, init=wide_path)
    assert summary["steps"] == 2 and np.isfinite(summary["best_val_loss"])
    capsys.readouterr()
    # shrinking, or widening the MLP out of its residual form, is refused with one line
    assert widen_main([str(small_path), "-o", str(tmp_path / "x.pt"), "--width", "16", "--lstm-hidden", "16",
                       "--latent", "16"]) != 0
    assert "cannot shrink" in capsys.readouterr().err
    assert widen_main([str(small_path), "-o", str(tmp_path / "x.pt"), "--width", "64", "--lstm-hidden", "16",
                       "--latent", "16"]) != 0
    assert "widen both or neither" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()


def test_widen_checkpoint_appends_the_pelvis_tilt_input(tmp_path: Path, capsys) -> None:
    """--input-layout prosip63: the three tilt values are read through zero weights (the same poses, whatever the
    tilt), the result starts a prosip63 run, and a layout that is not prosip60 plus values is refused."""
    from prosip.tools.widen_checkpoint import main as widen_main

    train(tiny_config(tmp_path / "run", max_steps=2, eval_every=2), progress=False)
    small_path, tilt_path = tmp_path / "run" / "last.pt", tmp_path / "tilt.pt"
    assert widen_main([str(small_path), "-o", str(tilt_path), "--input-layout", "prosip63"]) == 0
    assert "input layout prosip63" in capsys.readouterr().out
    small, _ = load_checkpoint(small_path)
    tilted, cfg = load_checkpoint(tilt_path)
    assert cfg.input_layout == "prosip63" and (cfg.width, cfg.lstm_hidden, cfg.latent) == (32, 16, 16)
    x = torch.from_numpy(np.random.default_rng(4).normal(size=(2, 26, 60)).astype(np.float32))
    x63 = torch.cat([x, torch.from_numpy(np.random.default_rng(5).normal(size=(2, 26, 3)).astype(np.float32))], -1)
    y = torch.linalg.matrix_exp(torch.randn(2, 26, 15, 3, 3).mT - torch.randn(2, 26, 15, 3, 3))
    with torch.no_grad():
        torch.testing.assert_close(tilted(x63), small(x), rtol=0, atol=1e-5)
        torch.testing.assert_close(tilted.posterior(x63, y)[0], small.posterior(x, y)[0], rtol=0, atol=1e-5)
    run = tiny_config(tmp_path / "tilt_run", max_steps=2, eval_every=2)
    run.model.input_layout = "prosip63"
    assert train(run, progress=False, init=tilt_path)["steps"] == 2
    assert read_checkpoint(tmp_path / "tilt_run" / "last.pt")["input_layout"] == "prosip63"
    capsys.readouterr()
    assert widen_main([str(tilt_path), "-o", str(tmp_path / "x.pt"), "--input-layout", "prosip60"]) != 0
    assert "can only append" in capsys.readouterr().err and not (tmp_path / "x.pt").exists()
