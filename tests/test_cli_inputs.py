"""Bad input files and nonsense option values: one line naming the problem and exit status 2 (audit
findings 5, 6, 9, 10, 11, 13), never a traceback, never silent garbage."""

from __future__ import annotations

import json
import os
import signal
import socket
import threading
import time
import zipfile
from pathlib import Path

import numpy as np
import pytest

from prosip.models.data import generate_sequences
from prosip.motion.cache import save_cache

REPO = Path(__file__).resolve().parents[1]
TINY_TOML = REPO / "models" / "configs" / "tiny.toml"


def _one_line_error(text: str, *needles: str) -> str:
    """The stderr of a refused command: exactly one line, naming every needle."""
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    assert "Traceback" not in text
    for needle in needles:
        assert needle in lines[0], lines[0]
    return lines[0]


def _refused_by_argparse(main, argv: list[str], capsys, *needles: str) -> None:
    """argparse's refusal: exit 2, usage, then one error line that names the option and the rule."""
    with pytest.raises(SystemExit) as exit_info:
        main(argv)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    last = err.strip().splitlines()[-1]
    assert "error: argument" in last
    for needle in needles:
        assert needle in last, last


def _cache(path: Path, splits: dict[str, str] | None = None) -> Path:
    sequences = generate_sequences(num_sequences=3, frames=60, seed=3, subjects=3)
    save_cache(path, sequences, splits or {"s0": "test", "s1": "train", "s2": "train"})
    return path


def _rewrite_cache(src: Path, dst: Path, edit) -> Path:
    """A copy of cache `src` with `edit(index, arrays)` applied (the damage a bad copy or tool could do)."""
    with np.load(src, allow_pickle=False) as data:
        arrays = {k: data[k].copy() for k in data.files}
    index = json.loads(str(arrays["index"][()]))
    edit(index, arrays)
    arrays["index"] = np.array(json.dumps(index))
    np.savez(dst, **arrays)
    return dst


# --- option values (findings 9 and 10): the shared argparse type= checks -------------------------------
def _mains():
    from prosip.calibration.cli import main as calibrate
    from prosip.clients.export_motion import main as export_motion
    from prosip.clients.vmc import main as vmc
    from prosip.daemon.main import main as prosipd
    from prosip.evaluation.cli import main as evaluate
    from prosip.evaluation.translation import main as eval_translation
    from prosip.models.train import main as train
    from prosip.models.translation import train_main as train_translation
    from prosip.motion.prepare import main as prepare
    from prosip.tools.bench import main as bench
    from prosip.tools.hub_sim import main as hub_sim
    from prosip.tools.render_clip import main as render

    return {"prepare": prepare, "render": render, "hub_sim": hub_sim, "train": train,
            "train_translation": train_translation, "eval": evaluate, "eval_translation": eval_translation,
            "calibrate": calibrate, "vmc": vmc, "prosipd": prosipd, "bench": bench, "export_motion": export_motion}


BAD_OPTIONS = [
    ("prepare", ["good.bvh", "-o", "p.npz", "--height", "0"], "--height", "0.5..3 m"),
    ("prepare", ["good.bvh", "-o", "p.npz", "--height", "50"], "--height", "0.5..3 m"),
    ("prepare", ["good.bvh", "-o", "p.npz", "--height", "nan"], "--height", "finite"),
    ("render", ["good.bvh", "-o", "o.png", "--fps", "-30"], "--fps", "positive"),
    ("render", ["good.bvh", "-o", "o.png", "--fps", "0"], "--fps", "positive"),
    ("render", ["good.bvh", "-o", "o.png", "--fps", "nan"], "--fps", "finite"),
    ("hub_sim", ["pty", "--mock", "--rate", "nan"], "--rate", "finite"),
    ("hub_sim", ["pty", "--mock", "--frames", "-1"], "--frames", "at least 1"),
    ("train_translation", ["c.npz", "--batch", "0"], "--batch", "at least 1"),
    ("train_translation", ["c.npz", "--batch", "-4"], "--batch", "at least 1"),
    ("train_translation", ["c.npz", "--lr", "-1"], "--lr", "positive"),
    ("train_translation", ["c.npz", "--lr", "nan"], "--lr", "finite"),
    ("train_translation", ["c.npz", "--steps", "-1"], "--steps", "at least 1"),
    ("train_translation", ["c.npz", "--window-past", "-3"], "--window-past", "at least 1"),
    ("train_translation", ["c.npz", "--threads", "0"], "--threads", "at least 1"),
    ("train_translation", ["c.npz", "--minutes", "-1"], "--minutes", "positive"),
    ("train", ["--config", "t.toml", "--max-steps", "-5"], "--max-steps", "0 or more"),
    ("train", ["--config", "t.toml", "--max-minutes", "-1"], "--max-minutes", ">= 0"),
    ("train", ["--config", "t.toml", "--threads", "0"], "--threads", "at least 1"),
    ("eval", ["m.onnx", "--cache", "c.npz", "--limit", "-1"], "--limit", "0 or more"),
    ("eval", ["m.onnx", "--cache", "c.npz", "--threads", "0"], "--threads", "at least 1"),
    ("eval_translation", ["--cache", "c.npz", "--threads", "0"], "--threads", "at least 1"),
    ("calibrate", ["--device", "mock", "--out", "c.json", "--seconds", "1e9"], "--seconds", "0.5..60 s"),
    ("calibrate", ["--device", "mock", "--out", "c.json", "--countdown", "-5"], "--countdown", "0 or more"),
    ("vmc", ["--frames", "0"], "--frames", "at least 1"),
    ("vmc", ["--idle-timeout", "-1"], "--idle-timeout", "positive"),
    ("prosipd", ["--list-devices", "--listen", "-1"], "--listen", ">= 0"),
    ("bench", ["--iterations", "0"], "--iterations", "at least 1"),
    ("bench", ["--seconds", "-1"], "--seconds", "positive"),
    ("export_motion", ["r.prosiprec", "-o", "m.npz", "--gender", "alien"], "--gender", "invalid choice"),
]


@pytest.mark.parametrize(("tool", "argv", "option", "rule"), BAD_OPTIONS,
                         ids=[f"{t}{' '.join(a[-2:])}" for t, a, _, _ in BAD_OPTIONS])
def test_nonsense_option_values_are_refused_before_any_work(tool, argv, option, rule, capsys):
    _refused_by_argparse(_mains()[tool], argv, capsys, option, rule)


def test_the_shared_checks_accept_what_the_help_documents():
    from prosip.cli import float_in, non_negative_float, non_negative_int, positive_float, positive_int

    assert positive_int("3") == 3 and non_negative_int("0") == 0
    assert positive_float("0.5") == 0.5 and non_negative_float("0") == 0.0
    assert float_in(0.5, 3.0, "m")("1.75") == 1.75


# --- input files (findings 9 and 13) ------------------------------------------------------------------
def test_an_empty_or_onnx_file_given_as_a_checkpoint_is_named(tmp_path, tiny_model_path, capsys):
    from prosip.models.export import main as export_main

    empty = tmp_path / "empty.pt"
    empty.write_bytes(b"")
    assert export_main([str(empty), "-o", str(tmp_path / "x.onnx")]) == 2
    _one_line_error(capsys.readouterr().err, "empty.pt: empty file, not a checkpoint")
    assert export_main([str(tiny_model_path), "-o", str(tmp_path / "y.onnx")]) == 2
    _one_line_error(capsys.readouterr().err, "an ONNX export, not a training checkpoint (.pt)")


def test_a_directory_given_for_a_file_says_so(tmp_path, tiny_model_path, capsys):
    from prosip.evaluation.cli import main as evaluate
    from prosip.models.export import main as export_main
    from prosip.models.train import main as train
    from prosip.tools.render_clip import main as render

    folder = tmp_path / "adir.bvh"
    folder.mkdir()
    assert render([str(folder), "-o", str(tmp_path / "o.png")]) == 2
    _one_line_error(capsys.readouterr().err, "adir.bvh: is a directory, not a motion file")
    assert evaluate([str(tiny_model_path), "--cache", str(folder)]) == 2
    _one_line_error(capsys.readouterr().err, "is a directory, not a prosip cache")
    assert train(["--config", str(folder)]) == 2
    _one_line_error(capsys.readouterr().err, "is a directory, not a config file")
    assert export_main([str(folder), "-o", str(tmp_path / "x.onnx")]) == 2
    _one_line_error(capsys.readouterr().err, "is a directory, not a checkpoint file")


def test_a_translation_model_given_as_the_pose_model_gets_a_hint(tmp_path, capsys):
    from prosip.evaluation.cli import main as evaluate
    from prosip.models.translation import build_tiny_translation_onnx

    translation = tmp_path / "translation.onnx"
    build_tiny_translation_onnx(translation)
    assert evaluate([str(translation), "--cache", str(_cache(tmp_path / "c.npz"))]) == 2
    _one_line_error(capsys.readouterr().err, "a translation model? give it as --translation-model")


def _index_folder(root: Path, rows: list[str]) -> Path:
    """A CMU-style folder: index.tsv (file, subject, fps) and placeholder motion files."""
    (root / "01").mkdir(parents=True)
    (root / "01" / "01_01.bvh").write_text("HIERARCHY\n")
    (root / "index.tsv").write_text("file\tsubject\tfps\n" + "".join(r + "\n" for r in rows))
    return root


def test_prepare_names_a_bad_index_and_says_how_to_prepare_a_plain_folder(tmp_path, capsys):
    from prosip.motion.prepare import main as prepare

    out = str(tmp_path / "x.npz")
    fps0 = _index_folder(tmp_path / "fps0", ["01/01_01.bvh\t01\t0"])
    assert prepare([str(fps0), "-o", out, "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, "index.tsv: line 2: fps must be positive")
    binary = _index_folder(tmp_path / "binary", [])
    (binary / "index.tsv").write_bytes(b"file\tsubject\tfps\ngarbage\x00\xff\n")
    assert prepare([str(binary), "-o", out, "--format", "cmu", "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, "index.tsv: not UTF-8 text")
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "walk.bvh").write_text("HIERARCHY\n")
    assert prepare([str(plain), "-o", out]) == 2
    _one_line_error(capsys.readouterr().err, "plain: no index.tsv", "columns file, subject, fps",
                    "one .bvh file at a time")
    assert prepare([str(plain), "-o", out, "--format", "cmu"]) == 2
    _one_line_error(capsys.readouterr().err, "index.tsv: not found", "one .bvh file at a time")


def test_prepare_refuses_subjects_that_are_not_in_the_data(tmp_path, capsys):
    from prosip.motion.prepare import main as prepare

    folder = _index_folder(tmp_path / "data", ["01/01_01.bvh\t01\t120"])
    out = tmp_path / "x.npz"
    assert prepare([str(folder), "-o", str(out), "--test-subjects", "99", "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, "--test-subjects: subject(s) 99 not in the data (subjects: 01)")
    assert prepare([str(folder), "-o", str(out), "--val-subjects", "01,7", "--no-progress"]) == 2
    _one_line_error(capsys.readouterr().err, "--val-subjects: subject(s) 7 not in the data")
    assert not out.exists()


# --- the cache loader (findings 9 and 11) -------------------------------------------------------------
def _drop(key):
    def edit(index, arrays):
        del index["sequences"][1][key]
    return edit


def _set(key, value):
    def edit(index, arrays):
        index["sequences"][1][key] = value
    return edit


def _nan_acc(index, arrays):
    arrays["acc"][index["sequences"][1]["start"] + 5, 2, 1] = np.nan


def _zero_quat(index, arrays):
    arrays["ori_quat"][index["sequences"][2]["start"] + 7, 0] = 0.0


def _inf_trans(index, arrays):
    arrays["trans"][3] = np.inf


DAMAGE = {
    "no fps": (_drop("fps"), "sequence 'generated_001' has no fps"),
    "no split": (_drop("split"), "sequence 'generated_001' has no split"),
    "no length": (_drop("length"), "sequence 'generated_001' has no length"),
    "text length": (_set("length", "abc"), "sequence 'generated_001' has length 'abc' of the wrong type"),
    "fps 0": (_set("fps", 0), "sequence 'generated_001' has fps 0 (must be positive)"),
    "fps -60": (_set("fps", -60.0), "sequence 'generated_001' has fps -60.0 (must be positive)"),
    "nan acc": (_nan_acc, "acc holds non-finite values (sequence 'generated_001', frame 5)"),
    "zero quaternion": (_zero_quat, "ori_quat holds a zero-length quaternion (sequence 'generated_002', frame 7)"),
    "inf trans": (_inf_trans, "trans holds non-finite values (sequence 'generated_000', frame 3)"),
}


@pytest.fixture(scope="module")
def good_cache(tmp_path_factory) -> Path:
    return _cache(tmp_path_factory.mktemp("cache") / "good.npz")


@pytest.mark.parametrize("damage", sorted(DAMAGE))
def test_a_damaged_cache_is_refused_naming_the_array_and_sequence(damage, good_cache, tmp_path):
    from prosip.errors import InputFileError
    from prosip.motion.cache import load_sequences

    edit, problem = DAMAGE[damage]
    with np.load(good_cache) as data:
        names = [e["name"] for e in json.loads(str(data["index"][()]))["sequences"]]
    assert names == ["generated_000", "generated_001", "generated_002"]  # what the messages above name
    bad = _rewrite_cache(good_cache, tmp_path / "bad.npz", edit)
    with pytest.raises(InputFileError) as error:
        load_sequences(bad)
    assert str(error.value) == f"{bad}: corrupt prosip cache: {problem}"


def test_prosip_eval_refuses_a_cache_with_nan_values(good_cache, tiny_model_path, tmp_path, capsys):
    from prosip.evaluation.cli import main as evaluate

    bad = _rewrite_cache(good_cache, tmp_path / "nan_acc.npz", _nan_acc)
    assert evaluate([str(tiny_model_path), "--cache", str(bad), "--split", "all", "--quiet"]) == 2
    _one_line_error(capsys.readouterr().err, "nan_acc.npz: corrupt prosip cache: acc holds non-finite values")


def test_an_empty_or_broken_npz_is_still_reported_as_unreadable(tmp_path):
    from prosip.errors import InputFileError
    from prosip.motion.cache import load_sequences

    broken = tmp_path / "broken.npz"
    with zipfile.ZipFile(broken, "w") as archive:
        archive.writestr("index.npy", b"not an array")
    with pytest.raises(InputFileError, match="broken.npz"):
        load_sequences(broken)


# --- cross-option checks (finding 10) -----------------------------------------------------------------
def test_prosip_eval_prior_samples_need_a_checkpoint(good_cache, tiny_model_path, tmp_path, capsys):
    from prosip.evaluation.cli import main as evaluate

    argv = [str(tiny_model_path), "--cache", str(good_cache), "--prior-samples", "5", "--out", str(tmp_path / "e")]
    assert evaluate(argv) == 2
    _one_line_error(capsys.readouterr().err, "--prior-samples needs a training checkpoint", "ONNX export")


def test_eval_translation_refuses_a_plot_subject_it_does_not_evaluate(good_cache, capsys):
    from prosip.evaluation.translation import main as eval_translation

    assert eval_translation(["--cache", str(good_cache), "--true-pose", "--plot-subject", "99"]) == 2
    _one_line_error(capsys.readouterr().err, "--plot-subject 99: not among the evaluated subjects (s0)")


def test_prosip_train_max_steps_0_means_no_limit_and_is_checked_with_the_config(tmp_path, capsys):
    from prosip.models.train import main as train

    with pytest.raises(SystemExit):
        train(["--help"])
    assert "0: no limit" in " ".join(capsys.readouterr().out.split())
    cosine = tmp_path / "cosine.toml"
    cosine.write_text(TINY_TOML.read_text() + 'lr_schedule = "cosine"\n')  # [train] is the last table
    assert train(["--config", str(cosine), "--out", str(tmp_path / "run"), "--max-steps", "0"]) == 2
    _one_line_error(capsys.readouterr().err, "--max-steps 0 with", "cosine.toml",
                    "field train.lr_schedule = cosine needs train.max_steps is out of range")
    assert not (tmp_path / "run").exists()


def test_hub_sim_refuses_a_baud_rate_for_a_pty(capsys):
    from prosip.tools.hub_sim import main as hub_sim

    assert hub_sim(["pty", "--mock", "--baud", "9600"]) == 2
    _one_line_error(capsys.readouterr().err, "--baud is for a serial device")


def test_vmc_with_no_daemon_fails_after_the_idle_timeout(capsys):
    from prosip.clients.vmc import main as vmc

    with socket.socket() as probe:  # a free port: nobody publishes there
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    endpoint = f"tcp://127.0.0.1:{port}"
    assert vmc(["--endpoint", endpoint, "--idle-timeout", "0.3"]) == 2
    _one_line_error(capsys.readouterr().err, f"no pose arrived from {endpoint} within 0.3 s")


# --- prosip-train-translation (findings 6 and 10) -----------------------------------------------------
@pytest.fixture(scope="module")
def walking_cache(tmp_path_factory) -> Path:
    """Generated motions with a root trajectory, as a cache with a train split (subjects s0..s2) and a val split."""
    from prosip.skeleton import FPS

    sequences = generate_sequences(4, frames=120, seed=1, subjects=3)
    for k, seq in enumerate(sequences):
        seq.trans[:] = np.arange(len(seq))[:, None] * [1.0 / FPS, 0.0, 0.0] + [0.0, 0.95, 0.0]
        seq.meta["split"] = "val" if k == 0 else "train"
    path = tmp_path_factory.mktemp("walk") / "walk.npz"
    save_cache(path, sequences)
    return path


TINY_TRANSLATION = ["--batch", "4", "--width", "8", "--hidden", "8", "--val-split", "val"]


def test_train_translation_resume_without_last_pt_fails(walking_cache, tmp_path, capsys):
    from prosip.models.translation import train_main

    out = tmp_path / "run"
    assert train_main([str(walking_cache), "-o", str(out), "--steps", "2", *TINY_TRANSLATION, "--resume"]) == 2
    _one_line_error(capsys.readouterr().err, "last.pt: checkpoint file not found")


def test_train_translation_refuses_unknown_validation_subjects(walking_cache, tmp_path, capsys):
    from prosip.models.translation import train_main

    argv = [str(walking_cache), "-o", str(tmp_path / "run"), "--steps", "2", "--batch", "4", "--val-subjects", "99"]
    assert train_main(argv) == 2
    _one_line_error(capsys.readouterr().err, "--val-subjects: subject(s) 99 not in the train split",
                    "(subjects: s0, s1, s2)")


def test_train_translation_keeps_last_pt_on_ctrl_c_and_resumes(walking_cache, tmp_path, capsys, monkeypatch):
    import prosip.models.translation as translation

    real_loss, calls = translation.translation_loss, []

    def interrupted_at_step_3(*args, **kwargs):  # Ctrl-C during the third step
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real_loss(*args, **kwargs)

    out = tmp_path / "run"
    argv = [str(walking_cache), "-o", str(out), "--steps", "4", *TINY_TRANSLATION]
    monkeypatch.setattr(translation, "translation_loss", interrupted_at_step_3)
    assert translation.train_main(argv) == 130
    line = _one_line_error(capsys.readouterr().err, "interrupted at step 2", "resume with --resume")
    assert line.startswith("prosip-train-translation: ")
    assert translation.read_checkpoint(out / "last.pt")["trainer"]["step"] == 2
    monkeypatch.setattr(translation, "translation_loss", real_loss)
    assert translation.train_main([*argv, "--resume"]) == 0
    assert translation.read_checkpoint(out / "last.pt")["trainer"]["step"] == 4
    assert "4 steps (max_steps)" in capsys.readouterr().out


# --- prosip-prepare --jobs N and SIGINT to the main process only (finding 5) -------------------------
def _stuck_worker(item):
    """A worker that hangs: writes its pid, then sleeps far longer than the test."""
    Path(item.path).write_text(str(os.getpid()))
    time.sleep(120)


def test_prepare_pool_stops_its_workers_on_ctrl_c(tmp_path):
    from prosip.motion.prepare import Options, WorkItem, run_items

    items = [WorkItem(i, str(tmp_path / f"pid{i}"), f"item{i}", "s") for i in range(4)]
    pid_files = [Path(item.path) for item in items[:2]]

    running = threading.Event()  # a SIGINT outside run_items would stop the whole test session

    def interrupt_when_both_workers_run() -> None:
        deadline = time.monotonic() + 30
        while not all(p.exists() and p.read_text() for p in pid_files) and time.monotonic() < deadline:
            time.sleep(0.02)
        if running.is_set():
            os.kill(os.getpid(), signal.SIGINT)  # to this process only, as `kill -INT` or a supervisor sends it

    trigger = threading.Thread(target=interrupt_when_both_workers_run, daemon=True)
    started = time.monotonic()
    with pytest.raises(KeyboardInterrupt):
        running.set()
        trigger.start()
        try:
            list(run_items(items, Options(fmt="dip"), jobs=2, progress=False, worker=_stuck_worker))
        finally:
            running.clear()
    assert time.monotonic() - started < 20  # the workers sleep 120 s: nothing waited for them
    trigger.join(timeout=5)
    for pid in (int(p.read_text()) for p in pid_files):
        with pytest.raises(ProcessLookupError):  # terminated and reaped
            os.kill(pid, 0)
    assert not any(Path(item.path).exists() for item in items[2:])  # the queued files were cancelled


def test_prepare_ctrl_c_exits_130_with_one_line(tmp_path, capsys, monkeypatch):
    import prosip.motion.prepare as prepare

    def interrupted(item):
        raise KeyboardInterrupt

    monkeypatch.setattr(prepare, "process_item", interrupted)
    folder = _index_folder(tmp_path / "data", ["01/01_01.bvh\t01\t120"])
    out = tmp_path / "x.npz"
    assert prepare.main([str(folder), "-o", str(out), "--jobs", "1", "--no-progress"]) == 130
    assert _one_line_error(capsys.readouterr().err) == "prosip-prepare: interrupted"
    assert not out.exists()
