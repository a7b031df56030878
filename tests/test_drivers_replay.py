"""Replay of recordings: content, re-based host times, pacing, fast mode, looping, bad files."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from prosip.drivers.base import EndOfStream, open_device
from prosip.drivers.mock import MockDevice
from prosip.drivers.replay import ReplayDevice, open_replay, parse_speed
from prosip.errors import InputFileError, ProsipError
from prosip.recording import RecordingWriter, read_recording

FRAMES = 60


@pytest.fixture(scope="module")
def recording(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "mock.prec"
    mock = MockDevice(seed=5, fast=True)
    mock.open()
    with RecordingWriter(path, {"devices": ["mock"]}) as w:
        w.write_event({"type": "start"})
        for k in range(FRAMES):
            for s in mock.read(0):
                w.write_sample(s)
            if k == 10:
                w.write_calibration({"version": 1, "note": "test"})
    return path


def drain(dev, limit: float = 10.0) -> list[list]:
    reads = []
    end = time.monotonic() + limit
    with pytest.raises(EndOfStream):
        while time.monotonic() < end:
            batch = dev.read(0.05)
            if batch:
                reads.append(batch)
    return reads


def test_fast_replay_yields_recorded_samples(recording: Path) -> None:
    original = read_recording(recording).samples
    dev = open_device(f"replay:{recording}", speed="fast")
    assert isinstance(dev, ReplayDevice) and dev.speed == 0
    dev.open()
    start = time.monotonic()
    reads = drain(dev)
    assert time.monotonic() - start < 2.0
    assert [len(r) for r in reads] == [6] * FRAMES  # one arrival per read
    got = [s for r in reads for s in r]
    for a, b in zip(original, got, strict=True):
        assert (a.sensor_id, a.site, a.device_time) == (b.sensor_id, b.site, b.device_time)
        np.testing.assert_array_equal(a.quat, b.quat)
        np.testing.assert_array_equal(a.acc, b.acc)
        np.testing.assert_array_equal(a.gyro, b.gyro)
    # host times: re-based to the start, recorded gaps kept
    rebased = np.array([s.host_time for s in got])
    recorded = np.array([s.host_time for s in original])
    np.testing.assert_allclose(np.diff(rebased), np.diff(recorded), atol=1e-9)
    assert abs(rebased[0] - start) < 0.5
    assert dev.calibration == {"version": 1, "note": "test"} and dev.events[0]["type"] == "start"


def test_fast_replay_is_identical_twice(recording: Path) -> None:
    def run() -> list:
        dev = open_replay(str(recording), speed=0)
        dev.open()
        return [(s.sensor_id, s.device_time, s.host_time - dev._t0, s.quat.tobytes()) for r in drain(dev) for s in r]

    assert run() == run()


@pytest.mark.parametrize("speed", [1.0, 3.0])
def test_real_time_pacing(recording: Path, speed: float) -> None:
    dev = open_replay(str(recording), speed=speed)
    dev.open()
    start = time.monotonic()
    got = []
    while time.monotonic() - start < 0.3:
        got.extend(dev.read(0.02))
    elapsed = time.monotonic() - start  # the time actually spent: a late last read() brings every frame due by then
    frames = len(got) / 6
    expected = elapsed * 60 * speed
    assert expected * 0.7 - 2 <= frames <= expected * 1.3 + 2, (frames, elapsed)
    # nothing is delivered before its time, host times follow the scaled recorded gaps
    assert max(s.host_time for s in got) <= time.monotonic()
    gaps = np.diff([s.host_time for s in got[::6]])
    np.testing.assert_allclose(gaps, 1 / 60 / speed, atol=1e-6)


def test_loop_restarts_and_keeps_host_time_increasing(recording: Path) -> None:
    dev = open_replay(str(recording), speed="fast", loop=True)
    dev.open()
    got = [s for _ in range(FRAMES * 2 + 5) for s in dev.read(0)]
    assert dev.passes == 3 and len(got) == (FRAMES * 2 + 5) * 6
    times = [s.host_time for s in got]
    assert all(b >= a for a, b in zip(times, times[1:], strict=False))
    assert got[FRAMES * 6].device_time == got[0].device_time


def test_torn_recording_replays_up_to_the_tear(recording: Path, tmp_path: Path) -> None:
    torn = tmp_path / "torn.prec"
    data = recording.read_bytes()
    torn.write_bytes(data[: len(data) - 50])
    dev = open_replay(str(torn), speed=0)
    dev.open()
    n = sum(len(r) for r in drain(dev))
    assert n == FRAMES * 6 - 1 and dev.torn is not None and dev.status()["torn_tail"]


def test_bad_files_and_speeds(tmp_path: Path) -> None:
    bad = tmp_path / "notes.txt"
    bad.write_text("not a recording")
    with pytest.raises(InputFileError, match="bad magic"):
        open_device(f"replay:{bad}")
    with pytest.raises(InputFileError, match="not found"):
        open_device(f"replay:{tmp_path / 'missing.prec'}")
    assert parse_speed("fast") == 0 and parse_speed("2x") == 2.0 and parse_speed(0.5) == 0.5
    for wrong in ("quick", -1.0):
        with pytest.raises(ProsipError, match="replay speed"):
            parse_speed(wrong)


def test_cli_style_error_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.prec"
    bad.write_bytes(b"PROSIPR\x00\x01\x00garbage")
    code = (
        "import sys\n"
        "from prosip.errors import cli_entry\n"
        "from prosip.drivers.replay import open_replay\n"
        "sys.exit(cli_entry('t')(lambda: open_replay(sys.argv[1]))())"
    )
    proc = subprocess.run([sys.executable, "-c", code, str(bad)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and str(bad) in lines[0] and "header" in lines[0]
