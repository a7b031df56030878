"""prosip-hub-sim: mock and recording sources into a real pty, decoded by the hub driver."""

from __future__ import annotations

import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from prosip.drivers.base import open_device
from prosip.drivers.hub import FORMAT_I16, HubProtocol
from prosip.drivers.mock import MockDevice
from prosip.recording import RecordingWriter
from prosip.tools.hub_sim import (
    fd_writer,
    main,
    mock_frames,
    open_pty,
    recording_frames,
    start_background,
)
from prosip.types import AccFrame, Sample


def test_mock_frames_carry_the_mocks_raw_readings() -> None:
    mock = MockDevice(seed=3, fast=True)
    proto = HubProtocol()
    samples = [s for f in mock_frames(seed=3, max_frames=250) for s in proto.feed(f, 0.0)]
    assert len(samples) == 250 * 6 and proto.stats.dropped_frames == 0
    for k in (0, 100, 249):
        quat, acc, gyro = mock.raw_frame(k)
        got = samples[6 * k : 6 * k + 6]
        np.testing.assert_allclose([s.quat for s in got], quat, atol=1e-6)
        np.testing.assert_allclose([s.acc for s in got], acc, atol=1e-5)
        np.testing.assert_allclose([s.gyro for s in got], gyro, atol=1e-5)
        assert got[0].device_time == pytest.approx(k / 60, abs=1e-6)


def test_mock_into_a_pty_through_the_serial_driver() -> None:
    master, slave, path = open_pty()
    try:
        stats = start_background(mock_frames(seed=1, loop=True, fmt=FORMAT_I16), fd_writer(master), rate=240)
        dev = open_device(path)
        dev.open()
        got = []
        end = time.monotonic() + 5
        while len(got) < 120 * 6 and time.monotonic() < end:
            got.extend(dev.read(0.05))
        stats.stop.set()
        dev.close()
        assert len(got) >= 120 * 6
        assert {s.sensor_id for s in got} == {f"hub:{i}" for i in range(6)}
        # the first frames are the mock's still T-pose: |specific force| = g
        np.testing.assert_allclose(np.linalg.norm([s.acc for s in got[:60]], axis=-1), 9.80665, atol=0.01)
    finally:
        import os

        os.close(master)
        os.close(slave)


def test_recording_source_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "r.prec"
    mock = MockDevice(seed=2, fast=True)
    mock.open()
    recorded = []
    with RecordingWriter(path, {}) as w:
        for _ in range(30):
            for s in mock.read(0):
                w.write_sample(s)
                recorded.append(s)
        # a gravity-free world-frame sample is converted to the hub's specific force in the sensor frame
        q = np.array([np.cos(0.3), 0, np.sin(0.3), 0])
        w.write_sample(Sample("other:0", 0, 1.0, 99.0, q, np.zeros(3), AccFrame.WORLD, False))
    proto = HubProtocol()
    frames = list(recording_frames(path))
    assert len(frames) == 31
    samples = [s for f in frames for s in proto.feed(f, 0.0)]
    np.testing.assert_allclose([s.acc for s in samples[:180]], [s.acc for s in recorded], atol=1e-5)
    still = samples[-1]
    from prosip.rotations import quat_to_matrix

    np.testing.assert_allclose(quat_to_matrix(still.quat) @ still.acc, [0, 0, 9.80665], atol=1e-5)
    looped = list(recording_frames(path, loop=True, max_frames=70))
    assert len(looped) == 70


def test_cli_streams_into_a_pty_it_creates() -> None:
    proc = subprocess.Popen(
        [sys.executable, "-m", "prosip.tools.hub_sim", "pty", "--mock", "--rate", "300", "--frames", "600"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        path = proc.stdout.readline().strip()
        assert path.startswith("/dev/")
        dev = open_device(path)
        dev.open()
        got = []
        end = time.monotonic() + 10
        while len(got) < 60 * 6 and time.monotonic() < end:
            got.extend(dev.read(0.05))
        dev.close()
        assert len(got) >= 60 * 6
    finally:
        proc.wait(20)
    assert proc.returncode == 0
    # after the reader closed, the pty filled up and further frames were dropped, as on a real UART
    sent, dropped = map(int, re.search(r"sent (\d+) frames, dropped (\d+)", proc.stderr.read()).groups())
    assert sent >= 60 and sent + dropped == 600


def test_cli_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    bad = tmp_path / "x.prec"
    bad.write_text("nope")
    assert main(["pty", "--recording", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a prosip recording" in err[0] and str(bad) in err[0]
    assert main(["/dev/does-not-exist-prosip", "--mock", "--frames", "1"]) == 2
    assert "cannot open" in capsys.readouterr().err
    assert main(["pty", "--clip", str(tmp_path / "missing.bvh")]) == 2
    assert "not found" in capsys.readouterr().err
