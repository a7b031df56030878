"""Output paths of every tool (prosip.outputs): checked before the work, written atomically, never over a recording.

Each test runs a tool's `main([...])` on real files in tmp_path and checks the exit status (2 for a path the
user can fix), the one stderr line naming the file, and that what was there before is intact.
"""

from __future__ import annotations

import asyncio
import errno
import os
import resource
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from clients_support import free_tcp_endpoint, pose_message, wave_pose

from prosip.clients.posestream import CAPTURE_RECORD_START, CaptureWriter, read_capture
from prosip.recording import RecordingWriter

REPO = Path(__file__).resolve().parents[1]
DEMO_RECORDING = REPO / "prosip" / "assets" / "demo_recording.prosiprec"


def one_error_line(err: str, prog: str, path: Path | str) -> str:
    """The single `PROG: error: PATH: …` line of stderr (no traceback), returned for further checks."""
    lines = [line for line in err.splitlines() if line.strip()]
    assert "Traceback" not in err, err
    errors = [line for line in lines if line.startswith(f"{prog}: error: ")]
    assert len(errors) == 1 and str(path) in errors[0], err
    return errors[0]


@pytest.fixture
def recording(tmp_path: Path) -> tuple[Path, bytes]:
    """A small real recording (what no tool may overwrite) and its bytes."""
    path = tmp_path / "session.prosiprec"
    with RecordingWriter(path, {"take": 1}, fsync_interval=-1) as writer:
        writer.write_event({"note": "precious"})
    return path, path.read_bytes()


def write_capture(path: Path, frames: int) -> None:
    with CaptureWriter(path, "test") as writer:
        for seq in range(frames):
            writer.write("pose", pose_message(seq, seq / 60, wave_pose(seq / 60)))


def fail_fsync_with_enospc(monkeypatch: pytest.MonkeyPatch) -> None:
    """Every fsync fails as on a full disk: the last step before an atomic output replaces its target."""

    def full(_fd: int) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(os, "fsync", full)


def leftovers(folder: Path, keep: set[str]) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name not in keep)


# --- finding 1: prosip-export-motion --capture ---------------------------------------------------------


def test_capture_refuses_an_existing_recording_and_leaves_it_intact(recording, capsys):
    from prosip.clients.export_motion import main

    path, before = recording
    code = main(["--capture", str(path), "--endpoint", free_tcp_endpoint(), "--duration", "0.2"])
    assert code == 2
    line = one_error_line(capsys.readouterr().err, "prosip-export-motion", path)
    assert "is a prosip recording" in line and "refusing to overwrite" in line
    assert path.read_bytes() == before


def test_capture_refuses_any_existing_file(tmp_path, capsys):
    from prosip.clients.export_motion import main

    earlier = tmp_path / "take1.posestream"
    write_capture(earlier, frames=5)
    before = earlier.read_bytes()
    assert main(["--capture", str(earlier), "--endpoint", free_tcp_endpoint(), "--duration", "0.2"]) == 2
    assert "refusing to overwrite" in one_error_line(capsys.readouterr().err, "prosip-export-motion", earlier)
    assert earlier.read_bytes() == before


def test_capture_that_gets_no_pose_creates_no_file(tmp_path, capsys):
    from prosip.clients.export_motion import main

    path = tmp_path / "new.posestream"
    code = main(["--capture", str(path), "--endpoint", free_tcp_endpoint(), "--duration", "0.3",
                 "--idle-timeout", "0.3"])
    assert code == 2 and "no pose arrived" in capsys.readouterr().err
    assert not path.exists()


def test_capture_checks_its_outputs_before_capturing(tmp_path, capsys):
    from prosip.clients.export_motion import main

    capture = tmp_path / "new.posestream"
    assert main(["--capture", str(capture), "--endpoint", free_tcp_endpoint(), "-o", str(tmp_path / "take.bvh"),
                 "-o", str(tmp_path), "--duration", "5"]) == 2
    one_error_line(capsys.readouterr().err, "prosip-export-motion", tmp_path)
    assert not capture.exists()


# --- finding 2: no output replaces a recording or a capture ---------------------------------------------


def test_calibrate_refuses_to_overwrite_a_recording_before_capturing(recording, capsys):
    from prosip.calibration.cli import main

    path, before = recording
    assert main(["--non-interactive", "--device", "mock", "--out", str(path)]) == 2
    line = one_error_line(capsys.readouterr().err, "prosip-calibrate", path)
    assert "exists and is a prosip recording, not a calibration; refusing to overwrite it" in line
    assert path.read_bytes() == before


def test_prepare_refuses_to_overwrite_a_capture(tmp_path, capsys):
    from prosip.motion.prepare import main

    capture = tmp_path / "take.npz"  # a capture, whatever its name says
    write_capture(capture, frames=3)
    before = capture.read_bytes()
    clip = tmp_path / "clip.bvh"
    clip.write_text("HIERARCHY\n")
    assert main([str(clip), "-o", str(capture), "--no-progress"]) == 2
    assert "is a pose-stream capture" in one_error_line(capsys.readouterr().err, "prosip-prepare", capture)
    assert capture.read_bytes() == before


def test_exports_refuse_to_overwrite_a_recording(tmp_path, recording, capsys):
    import torch

    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import main as export_main
    from prosip.models.network import ModelConfig, ProSIP
    from prosip.models.translation import TranslationNet, TranslationNetConfig
    from prosip.models.translation import export_main as export_translation_main
    from prosip.models.translation import save_checkpoint as save_translation

    path, before = recording
    torch.manual_seed(0)
    pose_checkpoint = tmp_path / "pose.pt"
    save_checkpoint(pose_checkpoint, ProSIP(ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1)))
    translation_checkpoint = tmp_path / "translation.pt"
    save_translation(translation_checkpoint, TranslationNet(TranslationNetConfig(width=8, hidden=8)))
    for main, prog, checkpoint in ((export_main, "prosip-export", pose_checkpoint),
                                   (export_translation_main, "prosip-export-translation", translation_checkpoint)):
        assert main([str(checkpoint), "-o", str(path)]) == 2
        assert "is a prosip recording" in one_error_line(capsys.readouterr().err, prog, path)
    assert export_main([str(pose_checkpoint), "-o", str(tmp_path / "x.onnx"), "--weights", str(path)]) == 2
    assert "is a prosip recording" in one_error_line(capsys.readouterr().err, "prosip-export", path)
    assert path.read_bytes() == before and not (tmp_path / "x.onnx").exists()


# --- finding 3: a full disk keeps the previous file, leaves no temporary file -----------------------------


def test_export_on_a_full_disk_keeps_the_old_model_and_weights(tmp_path, monkeypatch, capsys):
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import main
    from prosip.models.network import ModelConfig, ProSIP

    checkpoint = tmp_path / "best.pt"
    save_checkpoint(checkpoint, ProSIP(ModelConfig(width=16, lstm_hidden=8, latent=8, encoder_blocks=1)))
    out = tmp_path / "out"
    out.mkdir()
    model, weights = out / "model.onnx", out / "w.pt"
    model.write_bytes(b"old model")
    weights.write_bytes(b"old weights")
    real_fsync = os.fsync
    full_suffix = ".onnx"

    def full_disk_for(fd: int) -> None:  # only the files of one suffix hit the full disk
        if os.readlink(f"/proc/self/fd/{fd}").endswith(full_suffix):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full_disk_for)
    assert main([str(checkpoint), "-o", str(model)]) == 2
    line = one_error_line(capsys.readouterr().err, "prosip-export", model)
    assert line.endswith("cannot write (No space left on device)")
    full_suffix = ".pt"  # the model goes elsewhere, the weights hit the full disk
    assert main([str(checkpoint), "-o", str(tmp_path / "fresh.onnx"), "--weights", str(weights)]) == 2
    assert "No space left on device" in one_error_line(capsys.readouterr().err, "prosip-export", weights)
    assert model.read_bytes() == b"old model" and weights.read_bytes() == b"old weights"
    assert leftovers(out, {"model.onnx", "w.pt"}) == []


def test_export_motion_on_a_full_disk_keeps_the_old_bvh(tmp_path, monkeypatch, capsys):
    from prosip.clients.export_motion import main

    capture = tmp_path / "take.posestream"
    write_capture(capture, frames=30)
    out = tmp_path / "out"
    out.mkdir()
    (out / "take.bvh").write_text("old export\n")
    fail_fsync_with_enospc(monkeypatch)
    assert main([str(capture), "-o", str(out / "take.bvh")]) == 2
    assert "No space left on device" in one_error_line(capsys.readouterr().err, "prosip-export-motion",
                                                        out / "take.bvh")
    assert (out / "take.bvh").read_text() == "old export\n" and leftovers(out, {"take.bvh"}) == []


def test_keys_on_a_full_disk_leave_no_empty_key_behind(tmp_path, monkeypatch, capsys):
    import zmq.auth

    from prosip.tools.keys import main

    real = zmq.auth.create_certificates

    def full_disk(directory: str, name: str):
        Path(directory, f"{name}.key").write_bytes(b"")  # what a full disk leaves: an empty file
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    keys = tmp_path / "keys"
    monkeypatch.setattr(zmq.auth, "create_certificates", full_disk)
    assert main(["-d", str(keys), "server"]) == 2
    assert "No space left on device" in one_error_line(capsys.readouterr().err, "prosip-keys", keys)
    assert sorted(os.listdir(keys)) == []
    monkeypatch.setattr(zmq.auth, "create_certificates", real)
    assert main(["-d", str(keys), "server"]) == 0  # the rerun is not refused
    assert sorted(os.listdir(keys)) == ["server.key", "server.key_secret"]
    assert (keys / "server.key_secret").stat().st_mode & 0o077 == 0


def _limit_file_size() -> None:
    """Child side: every file it writes may grow to 60 kB (a full disk, as far as the recording can tell)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (60_000, 60_000))


def test_replay_whose_recording_hits_a_full_disk_exits_non_zero(tmp_path, tiny_model_path):
    record = tmp_path / "copy.prosiprec"
    proc = subprocess.run(
        [sys.executable, "-c", "from prosip.daemon.main import replay_main; raise SystemExit(replay_main())",
         str(DEMO_RECORDING), "--fast", "--no-translation", "--model", str(tiny_model_path),
         "--endpoint", free_tcp_endpoint(), "--record", str(record)],
        capture_output=True, text=True, timeout=120, preexec_fn=_limit_file_size, stdin=subprocess.DEVNULL)
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr and "recording stopped" in proc.stderr
    assert f"prosip-replay: error: {record} is incomplete" in proc.stderr
    assert 0 < record.stat().st_size <= 60_000


# --- finding 8: an unusable output path is refused before the work, in one line ---------------------------


def test_calibrate_checks_out_before_the_t_pose(tmp_path, capsys):
    from prosip.calibration.cli import main

    folder = tmp_path / "adir.json"
    folder.mkdir()
    assert main(["--non-interactive", "--device", "mock", "--out", str(folder)]) == 2
    err = capsys.readouterr()
    assert "is a directory, not a calibration" in one_error_line(err.err, "prosip-calibrate", folder)
    assert "T-pose" not in err.out  # refused before the person was asked to stand still


@pytest.fixture(scope="module")
def small_cache(tmp_path_factory) -> Path:
    from prosip.models.data import generate_sequences
    from prosip.motion.cache import save_cache

    path = tmp_path_factory.mktemp("cache") / "small.npz"
    save_cache(path, generate_sequences(num_sequences=2, frames=60, seed=3, subjects=2), {})
    return path


def test_folder_outputs_given_a_file_are_refused_up_front(tmp_path, tiny_model_path, small_cache, repo_root,
                                                          capsys):
    from prosip.evaluation.cli import main as eval_main
    from prosip.evaluation.translation import main as eval_translation_main
    from prosip.models.train import main as train_main
    from prosip.models.translation import train_main as train_translation_main
    from prosip.tools.keys import main as keys_main

    file = tmp_path / "notes.txt"
    file.write_text("mine\n")
    runs = [
        (eval_main, "prosip-eval", [str(tiny_model_path), "--cache", str(small_cache), "--split", "all",
                                    "--out", str(file)]),
        (eval_translation_main, "prosip-eval-translation", ["--cache", str(small_cache), "--out", str(file)]),
        (train_main, "prosip-train", ["--config", str(repo_root / "models/configs/tiny.toml"), "--out", str(file)]),
        (train_translation_main, "prosip-train-translation", [str(small_cache), "-o", str(file), "--steps", "1"]),
        (keys_main, "prosip-keys", ["-d", str(file), "server"]),
    ]
    for main, prog, argv in runs:
        assert main(argv) == 2, prog
        err = capsys.readouterr()
        assert "is a file, not a folder" in one_error_line(err.err, prog, file)
        assert err.out == "", prog  # nothing was evaluated or trained
    assert file.read_text() == "mine\n" and leftovers(tmp_path, {"notes.txt"}) == []


def test_file_outputs_given_a_directory_are_refused_up_front(tmp_path, small_cache, capsys):
    from prosip.models.translation import train_main
    from prosip.motion.prepare import main as prepare_main
    from prosip.tools.bench import main as bench_main

    folder = tmp_path / "adir.onnx"
    folder.mkdir()
    clip = tmp_path / "clip.bvh"
    clip.write_text("HIERARCHY\n")
    runs = [
        (prepare_main, "prosip-prepare", [str(clip), "-o", str(folder), "--no-progress"]),
        (train_main, "prosip-train-translation", [str(small_cache), "-o", str(tmp_path / "run"), "--steps", "1",
                                                  "--export", str(folder)]),
        (bench_main, "prosip-bench", ["--tiny", "--skip", "inference,options,stages,daemon,baseline,translation,"
                                      "stream,eval", "--out", str(folder)]),
    ]
    for main, prog, argv in runs:
        assert main(argv) == 2, prog
        assert "is a directory, not" in one_error_line(capsys.readouterr().err, prog, folder)
    assert not (tmp_path / "run").exists()  # refused before training


def test_figures_with_a_suffix_matplotlib_cannot_write_are_refused_up_front(tmp_path, small_cache, capsys):
    from prosip.evaluation.translation import main as eval_translation_main
    from prosip.tools.render_clip import main as render_main

    clip = tmp_path / "missing.bvh"  # the output is checked before the clip is read
    assert render_main([str(clip), "-o", str(tmp_path / "o.txt")]) == 2
    assert "cannot write a picture as .txt" in one_error_line(capsys.readouterr().err, "prosip-render",
                                                               tmp_path / "o.txt")
    figure = tmp_path / "fig.txt"
    assert eval_translation_main(["--cache", str(small_cache), "--out", str(tmp_path / "et"),
                                  "--figure", str(figure)]) == 2
    err = capsys.readouterr()
    assert ".txt" in one_error_line(err.err, "prosip-eval-translation", figure) and err.out == ""
    assert leftovers(tmp_path, set()) == []


def test_missing_output_folders_are_created(tmp_path, capsys):
    from prosip.clients.export_motion import main

    capture = tmp_path / "take.posestream"
    write_capture(capture, frames=30)
    out = tmp_path / "exports" / "today" / "take.bvh"
    assert main([str(capture), "-o", str(out)]) == 0
    assert out.read_text().startswith("HIERARCHY") and leftovers(out.parent, {"take.bvh"}) == []


def test_an_output_folder_under_a_file_is_one_line(tmp_path, capsys):
    from prosip.clients.export_motion import main

    capture = tmp_path / "take.posestream"
    write_capture(capture, frames=30)
    out = capture / "sub" / "take.bvh"
    assert main([str(capture), "-o", str(out)]) == 2
    assert "is a file, not a folder" in one_error_line(capsys.readouterr().err, "prosip-export-motion", out)


# --- finding 12: damaged inputs are exported with a report; a damaged capture is salvaged ----------------


def damaged_capture(tmp_path: Path, frames: int = 120) -> Path:
    """A capture with junk written over records 40 and 41 (bytes that do not decode as msgpack records)."""
    path = tmp_path / "damaged.posestream"
    write_capture(path, frames)
    data = bytearray(path.read_bytes())
    starts = [i for i in range(len(data)) if data.startswith(CAPTURE_RECORD_START, i)]
    begin, end = starts[40], starts[42]
    data[begin:end] = b"\xc1" * (end - begin)
    path.write_bytes(bytes(data))
    return path


def test_export_of_a_damaged_capture_keeps_the_intact_poses_and_reports_the_damage(tmp_path, caplog):
    from prosip.clients.export_motion import main

    capture = damaged_capture(tmp_path)
    out = tmp_path / "take.bvh"
    assert main([str(capture), "-o", str(out)]) == 0
    err = caplog.text
    assert "1 damaged region(s) skipped" in err and "record 41 is corrupt" in err and str(capture) in err
    assert "Frames: 120" in out.read_text()  # the two lost frames are filled between their neighbours
    stream = read_capture(capture)
    assert [p.seq for p in stream.poses] == [s for s in range(120) if s not in (40, 41)]


def test_export_of_a_cut_short_capture_reports_the_torn_tail(tmp_path, caplog):
    from prosip.clients.export_motion import main

    capture = tmp_path / "take.posestream"
    write_capture(capture, frames=60)
    capture.write_bytes(capture.read_bytes()[:-100])
    assert main([str(capture), "-o", str(tmp_path / "take.bvh")]) == 0
    err = caplog.text
    assert "torn tail at byte" in err and "record 60 is incomplete" in err
    assert "Frames: 59" in (tmp_path / "take.bvh").read_text()


def test_export_of_a_cut_short_recording_reports_the_torn_tail_like_replay(tmp_path, tiny_model_path, caplog):
    from prosip.clients.export_motion import main

    recording = tmp_path / "cut.prosiprec"
    recording.write_bytes(DEMO_RECORDING.read_bytes()[:200_000])
    out = tmp_path / "cut.bvh"
    assert main([str(recording), "-o", str(out), "--model", str(tiny_model_path)]) == 0
    err = caplog.text
    assert f"{recording}: exported the intact part; torn tail at byte" in err and out.is_file()


def test_viewer_plays_the_intact_poses_of_a_damaged_capture(tmp_path):
    from prosip.clients.viewer import capture_messages

    capture = damaged_capture(tmp_path, frames=45)

    async def collect() -> list[int]:
        return [msg["seq"] async for _, msg in capture_messages(capture, loop_forever=False)]

    assert asyncio.run(collect()) == [s for s in range(45) if s not in (40, 41)]


def test_a_calibration_that_cannot_be_written_after_the_t_pose_is_kept(tmp_path, monkeypatch, capsys):
    """The disk fills while the person stands: the calibration is kept in the temporary folder, and the
    one error line says where."""
    import tempfile

    from prosip.calibration.cli import main
    from prosip.calibration.tpose import Calibration

    config = tmp_path / "devices.toml"
    config.write_text('[[devices]]\nspec = "mock"\noptions = { fast = true, analytic = true }\n')
    out, spare = tmp_path / "out", tmp_path / "tmp"
    out.mkdir()
    spare.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(spare))
    real_fsync = os.fsync

    def full_disk_in_out(fd: int) -> None:
        if os.readlink(f"/proc/self/fd/{fd}").startswith(str(out)):
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", full_disk_in_out)
    assert main(["--config", str(config), "--out", str(out / "cal.json"), "--non-interactive"]) == 2
    line = one_error_line(capsys.readouterr().err, "prosip-calibrate", out / "cal.json")
    (kept,) = spare.glob("prosip-calibration-*.json")
    assert "No space left on device" in line and f"the calibration was kept in {kept}" in line
    assert Calibration.load(kept).method and leftovers(out, set()) == []
