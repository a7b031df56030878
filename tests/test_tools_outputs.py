"""Output paths of the developer tools (prosip.tools.*): checked before the work, one line for a path the user
can fix, and a resumable run's own records read back without a traceback.

Each test runs a tool's `main([...])` in tmp_path and checks the exit status and the single stderr line.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest


def one_error_line(err: str, prog: str, path: Path | str) -> str:
    """The single `PROG: error: …PATH…` line of stderr (no traceback), returned for further checks."""
    assert "Traceback" not in err, err
    lines = [line for line in err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"{prog}: error: ") and str(path) in lines[0], err
    return lines[0]


def must_not_run(*_args, **_kwargs):
    raise AssertionError("the work ran although the output path was unusable")


def test_widen_checkpoint_refuses_a_directory_before_widening(tmp_path, monkeypatch, capsys):
    import prosip.tools.widen_checkpoint as widen
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import TINY_MODEL_CONFIG
    from prosip.models.network import ModelConfig, ProSIP

    small = tmp_path / "small.pt"
    save_checkpoint(small, ProSIP(ModelConfig(**TINY_MODEL_CONFIG)))
    folder = tmp_path / "wide"
    folder.mkdir()
    monkeypatch.setattr(widen, "widen_checkpoint", must_not_run)
    code = widen.main([str(small), "-o", str(folder), "--width", "64", "--lstm-hidden", "32", "--latent", "40"])
    assert code == 2
    line = one_error_line(capsys.readouterr().err, "widen_checkpoint", folder)
    assert "is a directory" in line
    assert list(folder.iterdir()) == []


def test_soak_run_twice_into_one_folder_is_one_line(tmp_path, capsys):
    from prosip.tools.soak import main

    keep = tmp_path / "soak"
    keep.mkdir()
    earlier = keep / "soak.prosiprec"  # what a first `--keep` run left there
    earlier.write_bytes(b"the first run's recording")
    assert main(["--minutes", "0.01", "--keep", str(keep)]) == 2
    assert "already exists" in one_error_line(capsys.readouterr().err, "prosip-soak", earlier)
    assert earlier.read_bytes() == b"the first run's recording"


def test_soak_keep_given_a_file_is_one_line(tmp_path, capsys):
    from prosip.tools.soak import main

    file = tmp_path / "notes.txt"
    file.write_text("mine\n")
    assert main(["--minutes", "0.01", "--keep", str(file)]) == 2
    assert "is a file, not a folder" in one_error_line(capsys.readouterr().err, "prosip-soak", file)
    assert file.read_text() == "mine\n"


def test_results_refuses_a_file_as_its_folder_before_evaluating(tmp_path, monkeypatch, capsys):
    import prosip.tools.results as results

    model = tmp_path / "model.onnx"
    model.write_bytes(b"onnx")
    file = tmp_path / "notes.txt"
    file.write_text("mine\n")
    monkeypatch.setattr(results, "run", must_not_run)
    assert results.main(["--model", f"m={model}", "--out", str(file)]) == 2
    assert "is a file, not a folder" in one_error_line(capsys.readouterr().err, "prosip-results", file)


def test_viewer_screenshot_refuses_a_directory_before_the_replay(tmp_path, monkeypatch, capsys):
    import prosip.tools.viewer_screenshot as screenshot

    folder = tmp_path / "shot.png"
    folder.mkdir()
    monkeypatch.setattr(screenshot, "capture_replay", must_not_run)
    assert screenshot.main(["-o", str(folder)]) == 2
    assert "is a directory" in one_error_line(capsys.readouterr().err, "viewer_screenshot", folder)


def test_fusion_variants_checks_the_figure_before_the_network_runs(tmp_path, monkeypatch, capsys):
    pytest.importorskip("matplotlib")
    import prosip.tools.fusion_variants as fusion

    monkeypatch.setattr(fusion, "network_outputs", must_not_run)
    folder = tmp_path / "fig.png"
    folder.mkdir()
    assert fusion.main(["--cache", "c.npz", "--plot", "cmu/02/02_07", "--figure", str(folder)]) == 2
    assert "is a directory" in one_error_line(capsys.readouterr().err, "prosip-fusion-variants", folder)
    figure = tmp_path / "fig.txt"
    assert fusion.main(["--cache", "c.npz", "--plot", "cmu/02/02_07", "--figure", str(figure)]) == 2
    assert ".txt" in one_error_line(capsys.readouterr().err, "prosip-fusion-variants", figure)


@pytest.fixture
def experiment(tmp_path, monkeypatch) -> Path:
    """A working folder with prosip-experiments' inputs and one arm, `x`, whose done.json is the test's."""
    monkeypatch.chdir(tmp_path)
    for cache in ("cache/cmu_train.npz", "cache/cmu_eval.npz"):
        Path(cache).parent.mkdir(exist_ok=True)
        Path(cache).write_bytes(b"")
    configs = Path("models/configs/experiments")
    configs.mkdir(parents=True)
    (configs / "x.toml").write_text('[train]\nout_dir = "runs/x"\nmax_steps = 1\n')
    Path("runs/x").mkdir(parents=True)
    return Path("runs/x/done.json")


def test_experiments_skip_a_finished_arm(experiment, capsys):
    from prosip.tools.experiments import main

    experiment.write_text(json.dumps({"arm": "x", "seconds": {}}))
    assert main(["--arms", "x", "--log", "log.txt"]) == 0
    assert "x: done already" in capsys.readouterr().out


@pytest.mark.parametrize("text", ['{"arm": "x", "sec', "[1, 2]"])
def test_experiments_name_a_damaged_done_json_in_one_line(experiment, text, capsys):
    from prosip.tools.experiments import main

    experiment.write_text(text)  # cut short by a crash, or not what the tool writes
    assert main(["--arms", "x", "--log", "log.txt"]) == 1
    out = capsys.readouterr()
    assert "Traceback" not in out.err + out.out
    failed = [line for line in out.out.splitlines() if "FAILED" in line]
    assert len(failed) == 1 and str(experiment) in failed[0] and "delete it to run the arm again" in failed[0]
