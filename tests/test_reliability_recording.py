"""Nothing lost: recordings survive kill -9, a full disk or a vanished folder stops only the recording,
and an existing recording is never overwritten. Real `prosipd --record` processes, real files."""

from __future__ import annotations

import json
import resource
import shutil
import signal
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from prosip.drivers.mock import MockDevice
from prosip.recording import RecordingError, RecordingWriter, read_recording
from prosip.skeleton import FPS
from prosip.tools.soak import PoseCollector, console_script, free_tcp_endpoint, mock_calibration_dict


def start_prosipd(tmp_path: Path, model: Path, record: Path, preexec=None) -> tuple[subprocess.Popen, PoseCollector]:
    """A real-time mock prosipd recording to `record`, with the mock's exact calibration (poses from frame 0)."""
    cal = tmp_path / "mock_cal.json"
    cal.write_text(json.dumps(mock_calibration_dict(MockDevice(fast=True))))
    endpoint = free_tcp_endpoint()
    collector = PoseCollector(endpoint)
    proc = subprocess.Popen([console_script("prosipd"), "--device", "mock", "--model", str(model), "--calibration",
                             str(cal), "--record", str(record), "--endpoint", endpoint],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, preexec_fn=preexec)
    return proc, collector


def stop(proc: subprocess.Popen, collector: PoseCollector) -> str:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=20)
    collector.close()
    return err


def recording_status(c: PoseCollector) -> dict:
    return c.statuses[-1]["recording"] if c.statuses else {}


def test_recording_survives_kill_9_up_to_the_last_complete_record(tmp_path: Path, tiny_model_path: Path) -> None:
    record = tmp_path / "session.prosiprec"
    proc, collector = start_prosipd(tmp_path, tiny_model_path, record)
    try:
        assert collector.wait_for(lambda c: (recording_status(c).get("records") or 0) > 600, 30)
        reported = recording_status(collector)["records"]
        proc.send_signal(signal.SIGKILL)  # no handler, no flush, no close
        proc.wait(10)
    finally:
        stop(proc, collector)
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(record)  # reads back; a torn last record is reported, not raised
    assert rec.metadata["created_by"] == "prosipd" and rec.calibration is not None
    assert len(rec.samples) + 1 >= reported  # everything the daemon had reported written (+ the calibration record)
    assert rec.torn is None or rec.torn.dropped_bytes < 200  # at most the one record being written
    mock = MockDevice(fast=True)  # the daemon's mock: same seed, same raw readings
    for s in rec.samples[:: max(1, len(rec.samples) // 50)] + rec.samples[-6:]:
        frame = round(s.device_time * FPS)
        quat, acc, _ = mock.raw_frame(frame)
        slot = int(s.sensor_id.split(":")[1])
        assert np.array_equal(s.quat, quat[slot]) and np.array_equal(s.acc, acc[slot])  # complete, intact records


def _limit_file_size() -> None:
    """Child side: every file it writes may grow to 120 kB (a full disk, as far as the recording can tell)."""
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # write() then fails with EFBIG instead of killing the process
    resource.setrlimit(resource.RLIMIT_FSIZE, (120_000, 120_000))


def test_full_disk_stops_the_recording_and_the_stream_goes_on(tmp_path: Path, tiny_model_path: Path) -> None:
    record = tmp_path / "full.prosiprec"
    proc, collector = start_prosipd(tmp_path, tiny_model_path, record, preexec=_limit_file_size)
    try:
        assert collector.wait_for(lambda c: recording_status(c).get("error"), 30), "the recording never failed"
        failed_at = len(collector.seqs)
        assert collector.wait_for(lambda c: len(c.seqs) > failed_at + 90, 10), "the stream stopped with the recording"
        status = collector.statuses[-1]
        assert status["recording"]["active"] is False and "File too large" in status["recording"]["error"]
        assert proc.poll() is None
    finally:
        err = stop(proc, collector)
    # the stream went on to the end; the exit status says the recording is incomplete
    assert proc.returncode == 1 and "Traceback" not in err
    assert f"recording stopped: writing recording {record} failed: File too large" in err
    assert f"prosipd: error: {record} is incomplete: " in err.strip().splitlines()[-1]
    rec = read_recording(record)
    assert len(rec.samples) > 100 and record.stat().st_size <= 120_000
    assert collector.gaps() == 0


def test_vanished_recording_folder_stops_the_recording_and_the_stream_goes_on(tmp_path: Path,
                                                                           tiny_model_path: Path) -> None:
    folder = tmp_path / "usb-stick"
    folder.mkdir()
    record = folder / "take1.prosiprec"
    proc, collector = start_prosipd(tmp_path, tiny_model_path, record)
    try:
        assert collector.wait_for(lambda c: (recording_status(c).get("records") or 0) > 100, 30)
        shutil.rmtree(folder)
        assert collector.wait_for(lambda c: recording_status(c).get("error"), 10), "the vanished path went unnoticed"
        failed_at = len(collector.seqs)
        assert collector.wait_for(lambda c: len(c.seqs) > failed_at + 90, 10)
        assert "vanished" in collector.statuses[-1]["recording"]["error"] and proc.poll() is None
    finally:
        err = stop(proc, collector)
    assert proc.returncode == 1 and "Traceback" not in err
    assert f"recording stopped: recording {record} vanished" in err
    assert f"prosipd: error: {record} is incomplete: " in err.strip().splitlines()[-1]


def test_an_existing_recording_is_never_overwritten(tmp_path: Path, tiny_model_path: Path) -> None:
    record = tmp_path / "yesterday.prosiprec"
    with RecordingWriter(record, {"take": 1}) as w:
        w.write_event({"note": "precious"})
    before = record.read_bytes()
    with pytest.raises(RecordingError, match="already exists; refusing to overwrite"):
        RecordingWriter(record, {"take": 2})
    proc, collector = start_prosipd(tmp_path, tiny_model_path, record)
    _, err = proc.communicate(timeout=60)  # it must exit by itself, before streaming
    collector.close()
    assert proc.returncode == 2 and "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("prosipd: error:")]
    assert errors == [f"prosipd: error: recording {record} already exists; refusing to overwrite it "
                      "(choose another file name or remove it)"]
    assert record.read_bytes() == before
    assert read_recording(record).events[0]["note"] == "precious"


def test_sigterm_delivered_twice_is_one_clean_stop(tmp_path: Path, tiny_model_path: Path) -> None:
    """`timeout 60 prosipd` signals prosipd and then its process group: one stop, delivered twice. It must stay
    the clean stop (exit 0, the recording closed), not the escalation a second, later signal asks for."""
    record = tmp_path / "session.prosiprec"
    proc, collector = start_prosipd(tmp_path, tiny_model_path, record)
    try:
        assert collector.wait_for(lambda c: (recording_status(c).get("records") or 0) > 120, 30)
        proc.send_signal(signal.SIGTERM)
        time.sleep(0.005)  # after the first handler has run and before the stop (about 20 ms) is over
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=20)
    finally:
        err = stop(proc, collector) if proc.poll() is None else err
    assert "again: interrupting" not in err and "Traceback" not in err, err
    assert "signal SIGTERM: stopping" in err and f"recording {record} closed" in err, err
    # exit 0; or, on a machine so busy that the second signal came only after the whole stop, killed by it then
    assert proc.returncode in (0, -signal.SIGTERM), err
    rec = read_recording(record)
    assert rec.torn is None and len(rec.samples) > 120
