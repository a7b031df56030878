"""Every console script as a user meets it: --version, Ctrl-C at start-up, progress in logs, odd stdin,
damaged recordings, and the research CLIs' messages (prosip-prepare one file, prosip-eval splits/--offline)."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from prosip import __version__
from prosip.cli import COMMANDS, progress_bar
from prosip.contract import CONTRACT_VERSION

REPO = Path(__file__).resolve().parents[1]
SCRIPTS = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
DEMO = REPO / "prosip" / "assets" / "demo_recording.prosiprec"


def _target(name: str):
    import importlib

    module, _, function = COMMANDS[name].partition(":")
    return getattr(importlib.import_module(module), function)


def test_every_console_script_has_a_launcher():
    assert sorted(SCRIPTS) == sorted(COMMANDS)
    import prosip.cli

    for name, entry in SCRIPTS.items():
        module, _, attr = entry.partition(":")
        assert module == "prosip.cli", f"{name} bypasses the launcher"
        assert callable(getattr(prosip.cli, attr))


@pytest.mark.parametrize("name", sorted(COMMANDS))
def test_version_on_every_console_script(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        _target(name)(["--version"])
    assert exit_info.value.code == 0
    assert capsys.readouterr().out.strip() == f"{name} {__version__} (model contract {CONTRACT_VERSION})"


def test_installed_console_script_prints_its_version():
    script = Path(sys.executable).parent / "prosip-eval"
    if not script.is_file():
        pytest.skip("prosip is not installed as console scripts in this environment")
    done = subprocess.run([str(script), "--version"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0
    assert done.stdout.strip() == f"prosip-eval {__version__} (model contract {CONTRACT_VERSION})"


def test_ctrl_c_during_start_up_exits_130_without_a_traceback(tmp_path):
    """SIGINT while the command's module is still importing (as prosip-train importing torch)."""
    marker = tmp_path / "importing"
    (tmp_path / "slow_start.py").write_text(
        "import pathlib, time\n"
        f"pathlib.Path({str(marker)!r}).write_text('x')\n"
        "time.sleep(60)\n"
        "def main():\n    return 0\n"
    )
    code = "import sys; from prosip.cli import _launcher; sys.exit(_launcher('prosip-slow', 'slow_start:main')())"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    proc = subprocess.Popen([sys.executable, "-c", code], env=env, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 30
        while not marker.exists():
            assert proc.poll() is None and time.monotonic() < deadline, "the command never started importing"
            time.sleep(0.02)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 130
    assert "Traceback" not in err and err.strip() == "prosip-slow: interrupted"


def test_ctrl_c_in_a_real_command_start_up(tmp_path):
    """The real prosip-train, interrupted while it imports torch (seen in /proc: torch's libraries are mapped)."""
    script = Path(sys.executable).parent / "prosip-train"
    if not script.is_file():
        pytest.skip("prosip is not installed as console scripts in this environment")
    if not Path("/proc/self/maps").is_file():
        pytest.skip("needs /proc to see when the command is importing torch")
    proc = subprocess.Popen([str(script), "--help"], stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    maps = Path(f"/proc/{proc.pid}/maps")
    deadline = time.monotonic() + 60
    while proc.poll() is None and time.monotonic() < deadline:
        try:
            if "libtorch" in maps.read_text():
                break
        except OSError:
            pass
        time.sleep(0.005)
    if proc.poll() is not None:
        pytest.skip("prosip-train finished importing before the signal could be sent")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err


# --- progress off a terminal ----------------------------------------------------------------------


def test_progress_bar_writes_whole_lines_to_a_log():
    log = io.StringIO()
    with progress_bar(total=5, desc="work", unit="item", file=log, interval=0.0) as bar:
        for _ in range(5):
            bar.update(1)
    text = log.getvalue()
    lines = text.splitlines()
    assert "\r" not in text
    assert lines[0].startswith("work:   0%") and lines[-1].startswith("work: 100%")
    assert len(lines) >= 5  # periodic lines, not just the last one
    assert all(line.startswith("work:") for line in lines)


def test_progress_bar_can_be_turned_off():
    log = io.StringIO()
    with progress_bar(total=3, file=log, disable=True) as bar:
        bar.update(3)
    assert log.getvalue() == ""


def test_prepare_reports_progress_when_stderr_is_a_file(tmp_path, cmu_dir):
    bvh = cmu_dir / "13" / "13_11.bvh"
    log = tmp_path / "stderr.log"
    with log.open("w") as err:
        done = subprocess.run([sys.executable, "-m", "prosip.motion.prepare", str(bvh), "-o", str(tmp_path / "c.npz"),
                               "--jobs", "1"], stdout=subprocess.PIPE, stderr=err, text=True, timeout=120)
    assert done.returncode == 0, log.read_text()
    text = log.read_text()
    assert "\r" not in text
    bars = [line.split("|")[0].strip() for line in text.splitlines()]
    assert bars == ["prosip-prepare:   0%", "prosip-prepare: 100%"]


# --- prosip-calibrate, prosip-replay -----------------------------------------------------------------


def test_calibrate_with_stdin_not_a_terminal_says_use_non_interactive(tmp_path):
    done = subprocess.run([sys.executable, "-m", "prosip.calibration.cli", "--device", "mock", "--out",
                           str(tmp_path / "cal.json")], stdin=subprocess.DEVNULL, capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr and len(done.stderr.strip().splitlines()) == 1
    assert "stdin is not a terminal" in done.stderr and "--non-interactive" in done.stderr
    assert not (tmp_path / "cal.json").exists()


def _replay(path: Path) -> subprocess.CompletedProcess:
    code = "import sys; from prosip.daemon.main import replay_main; sys.exit(replay_main())"
    return subprocess.run([sys.executable, "-c", code, str(path), "--fast", "--endpoint", "tcp://127.0.0.1:*",
                           "--log-level", "warning"], capture_output=True, text=True, timeout=120)


def test_replay_of_a_truncated_recording_replays_the_valid_part_and_says_what_was_cut(tmp_path):
    cut = tmp_path / "cut.prosiprec"
    cut.write_bytes(DEMO.read_bytes()[:300_000])  # about 6 s of the demo session, the last record torn
    done = _replay(cut)
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    message = [line for line in done.stderr.splitlines() if "cut short" in line]
    assert len(message) == 1 and str(cut) in message[0] and "not replayed" in message[0]
    published = int(message[0].split(" poses published")[0].rsplit("(", 1)[1])
    assert published > 300  # 6 s at 60 Hz after the recorded 2 s calibration


def test_replay_of_a_recording_with_nothing_valid_exits_non_zero(tmp_path):
    cut = tmp_path / "stub.prosiprec"
    cut.write_bytes(DEMO.read_bytes()[:5_000])  # header + a few samples, before any calibration
    done = _replay(cut)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert "cut short" in done.stderr and "nothing to replay: no pose was published" in done.stderr


# --- prosip-prepare / prosip-eval messages ---------------------------------------------------------------


def test_prepare_one_bvh_file(tmp_path, cmu_dir, capsys):
    from prosip.motion.cache import load_sequences
    from prosip.motion.prepare import main

    out = tmp_path / "one.npz"
    assert main([str(cmu_dir / "13" / "13_11.bvh"), "-o", str(out), "--jobs", "1", "--no-progress"]) == 0
    assert "1 sequences" in capsys.readouterr().out
    (seq,) = load_sequences(out)
    assert seq.name == "motion/13_11" and seq.subject == "13" and len(seq) > 100


def test_prepare_file_of_an_unknown_kind_is_a_one_line_error(tmp_path, capsys):
    from prosip.motion.prepare import main

    odd = tmp_path / "take.c3d"
    odd.write_bytes(b"\x00" * 64)
    assert main([str(odd), "-o", str(tmp_path / "x.npz"), "--no-progress"]) == 2
    err = capsys.readouterr().err
    assert "take.c3d" in err and ".bvh" in err and len(err.strip().splitlines()) == 1


@pytest.fixture(scope="module")
def train_only_cache(tmp_path_factory):
    from prosip.models.data import generate_sequences
    from prosip.motion.cache import save_cache

    path = tmp_path_factory.mktemp("cache") / "unsplit.npz"
    save_cache(path, generate_sequences(num_sequences=2, frames=60, seed=3, subjects=2), {})
    return path


def test_eval_without_a_test_split_says_what_to_do(tiny_model_path, train_only_cache, capsys):
    from prosip.evaluation.cli import main

    assert main([str(tiny_model_path), "--cache", str(train_only_cache), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "no sequences in split 'test'" in err and "--split all" in err and "--test-subjects" in err
    assert main([str(tiny_model_path), "--cache", str(train_only_cache), "--quiet", "--split", "all"]) == 0
    assert "**Pooled**" in capsys.readouterr().out


def test_eval_offline_on_a_window_graph_says_what_to_type(tiny_model_path, train_only_cache, capsys):
    from prosip.evaluation.cli import main

    assert main([str(tiny_model_path), "--cache", str(train_only_cache), "--split", "all", "--offline"]) == 2
    err = capsys.readouterr().err
    assert "online=True" not in err
    assert "leave out --offline" in err and "prosip-export CHECKPOINT --graph full" in err
