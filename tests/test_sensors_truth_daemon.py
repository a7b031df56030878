"""What the daemon says about its sensors, through the real pipeline and a real ZeroMQ socket: missing
sites, a site going stale, a stall (rates decay, time keeps wall-clock continuity), sensor flags, a reader
that raises, a device path that does not exist yet, a foreign HID device."""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time

import numpy as np
import pytest
import truth_support
from test_sensors_slimevr import FakeHidDevice
from test_sensors_truth_input import dualshock4_reports
from truth_support import LivePipeline, mock_calibration

from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.drivers import base
from prosip.errors import DeviceError
from prosip.skeleton import SENSOR_SITES
from prosip.types import SampleFlag


@pytest.fixture
def gated(monkeypatch):
    monkeypatch.setitem(base.DEVICE_FACTORIES, "gated", "truth_support:open_gated")
    truth_support.GATED.clear()
    yield truth_support.GATED


def gated_config(model, tmp_path) -> DaemonConfig:
    cal = tmp_path / "cal.json"
    mock_calibration(cal)
    return DaemonConfig(devices=[DeviceConfig("gated")], model=model, calibration=cal)


def test_missing_sites_are_named_and_no_pose_is_published_until_all_six_deliver(tiny_model_path, tmp_path,
                                                                               gated, caplog) -> None:
    caplog.set_level(logging.INFO, logger="prosip.daemon")
    cfg = gated_config(tiny_model_path, tmp_path)
    live = LivePipeline(cfg)
    mock = gated[0]
    mock.muted = {1, 2, 3, 4, 5}  # only the left forearm is connected, from the start
    with live:
        assert live.wait_for(lambda lp: "waiting for sensors: no data" in caplog.text, 3.0), caplog.text
        assert live.wait_for(lambda lp: lp.status().get("state") == "waiting for sensors", 1.0)
        status = live.status()
        assert status["missing"] == list(SENSOR_SITES[1:]) and status["poses"] == 0 and not live.poses
        line = next(r.getMessage() for r in caplog.records if "waiting for sensors" in r.getMessage())
        assert "right_forearm, left_lower_leg, right_lower_leg, head, pelvis" in line and "1 of 6" in line
        mock.muted = set()
        assert live.wait_for(lambda lp: len(lp.poses) > 30, 5.0), "no poses once all six delivered"
        assert live.wait_for(lambda lp: lp.status().get("state") == "running", 1.0)
        assert live.status()["missing"] == []
    assert not live.errors


def test_stale_site_degrades_a_stall_stalls_and_time_keeps_wall_clock(tiny_model_path, tmp_path, gated,
                                                                      caplog) -> None:
    caplog.set_level(logging.INFO, logger="prosip.daemon")
    cfg = gated_config(tiny_model_path, tmp_path)
    with LivePipeline(cfg) as live:
        mock = gated[0]
        assert live.wait_for(lambda lp: len(lp.poses) > 30 and lp.status().get("state") == "running", 6.0)
        rate = live.status()["sensors"][4]["rate_hz"]
        assert 40 < rate < 80, rate  # host-clock rate of a 60 Hz mock
        mock.muted = {4}  # the head sensor goes quiet while the others deliver
        assert live.wait_for(lambda lp: lp.status().get("state") == "degraded", 2.0), live.status().get("state")
        assert live.status()["stale_sites"] == ["head"] and live.status()["sensors"][4]["stale"]
        assert live.wait_for(lambda lp: lp.poses[-1]["stale"][4], 1.0)
        stale_lines = [r.getMessage() for r in caplog.records if "stale: no sample" in r.getMessage()]
        assert stale_lines == [stale_lines[0]] and "sensor head (mock:4)" in stale_lines[0]  # logged once
        mock.muted = set()
        assert live.wait_for(lambda lp: lp.status().get("state") == "running", 2.0)
        # a 2 s stall: nothing arrives, the device keeps counting (its samples are lost)
        before = len(live.poses)
        t_before, wall_before = live.poses[-1]["t"], live.received_at[-1]
        mock.paused = True
        assert live.wait_for(lambda lp: lp.status().get("state") == "stalled", 2.0), live.status().get("state")
        assert live.wait_for(lambda lp: all(s["rate_hz"] == 0 for s in lp.status()["sensors"]), 1.0)
        time.sleep(2.0 - 0.5)
        stalled = live.status()
        assert stalled["state"] == "stalled" and all(s["age_s"] > 1.0 for s in stalled["sensors"])
        mock.paused = False
        assert live.wait_for(lambda lp: len(lp.poses) > before + 30, 5.0)
        assert live.wait_for(lambda lp: lp.status().get("state") == "running", 2.0)
        gap = next(i for i in range(before, len(live.poses)) if live.poses[i]["t"] - live.poses[i - 1]["t"] > 0.5)
        t_jump = live.poses[gap]["t"] - t_before
        wall_jump = live.received_at[gap] - wall_before
        assert abs(t_jump - wall_jump) < 0.25, (t_jump, wall_jump)  # t did not carry on as if nothing happened
        assert any("stalled: no sample from any sensor" in r.getMessage() for r in caplog.records)
        assert any("data again after a" in r.getMessage() for r in caplog.records)
    assert not live.errors


def test_sensor_flags_reach_the_pose_and_the_status(tiny_model_path, tmp_path, gated) -> None:
    cfg = gated_config(tiny_model_path, tmp_path)
    with LivePipeline(cfg) as live:
        mock = gated[0]
        assert live.wait_for(lambda lp: len(lp.poses) > 10, 6.0)
        mock.flags = {2: int(SampleFlag.CLIPPED), 5: int(SampleFlag.FILTER_INVALID)}
        assert live.wait_for(lambda lp: lp.poses[-1]["sensor_flags"] == [0, 0, 2, 0, 0, 1], 2.0)
        assert live.wait_for(lambda lp: lp.status()["sensors"][2]["clipped"] > 0
                             and lp.status()["sensors"][5]["filter_invalid"] > 0, 1.0)
        assert live.status()["sensors"][0]["clipped"] == 0
    assert not live.errors


class ExplodingMock(truth_support.GatedMock):
    """A driver with bugs: its first open raises OverflowError, a later read raises RuntimeError."""

    def __init__(self) -> None:
        super().__init__()
        self.opens = 0
        self.reads = 0

    def open(self) -> None:
        self.opens += 1
        if self.opens == 1:
            raise OverflowError("Python int too large to convert to C int")
        super().open()

    def read(self, timeout: float):
        self.reads += 1
        if self.reads == 120:
            raise RuntimeError("driver bug")
        return super().read(timeout)


def open_exploding(address: str = "", **options) -> ExplodingMock:
    return ExplodingMock()


def test_reader_exceptions_are_logged_counted_and_the_device_retried(tiny_model_path, tmp_path, monkeypatch,
                                                                     caplog) -> None:
    monkeypatch.setitem(base.DEVICE_FACTORIES, "exploding", f"{__name__}:open_exploding")
    cfg = gated_config(tiny_model_path, tmp_path)
    cfg.devices = [DeviceConfig("exploding")]
    with LivePipeline(cfg) as live:
        # the second error (the lost read) is followed by a reopen after the back-off: wait for that too
        assert live.wait_for(lambda lp: lp.status() and lp.status()["devices"][0]["errors"] == 2
                             and lp.status()["devices"][0]["reconnects"] == 1
                             and lp.status()["devices"][0]["connected"] and len(lp.poses) > 30, 10.0), \
            live.status().get("devices")
        device = live.status()["devices"][0]
        assert device["connected"] and device["reconnects"] == 1 and "RuntimeError: driver bug" in device["last_error"]
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert any("device exploding cannot be opened" in r.getMessage() and "OverflowError" in r.getMessage()
               for r in errors)
    assert any("device exploding lost" in r.getMessage() and "driver bug" in r.getMessage() for r in errors)
    assert not live.errors


def test_a_device_that_opens_but_never_reads_is_retried_with_backoff() -> None:
    """Open succeeds, every read fails (a port that enumerates but gives EIO): the reader used to reopen it in a
    busy loop (tens of thousands of opens a second, each logged). It backs off as after a failed open."""
    import errno
    import queue
    import threading

    from prosip.daemon.reader import DeviceReader

    class Broken:
        name, opens = "broken", 0

        def open(self) -> None:
            Broken.opens += 1

        def read(self, timeout: float):
            raise OSError(errno.EIO, "Input/output error")

        def close(self) -> None:
            pass

    stop = threading.Event()
    reader = DeviceReader(0, DeviceConfig("broken"), Broken(), queue.Queue(), stop)
    reader.start()
    time.sleep(1.5)  # backoff 0.25 + 0.5 s, then 1 s: three opens, four on a slow start
    stop.set()
    reader.join(5)
    assert 1 <= Broken.opens <= 4 and reader.errors == Broken.opens and not reader.is_alive()


def test_foreign_hid_device_stops_the_daemon_with_one_line(tiny_model_path, tmp_path) -> None:
    cfg = gated_config(tiny_model_path, tmp_path)
    node = tmp_path / "hidraw7"  # the node exists; hidapi (faked) reads a game pad's reports from it
    node.touch()
    cfg.devices = [DeviceConfig(f"slimevr-hid:{node}", options={"device": FakeHidDevice(dualshock4_reports(50))})]
    with LivePipeline(cfg) as live:
        assert live.wait_for(lambda lp: not lp.alive, 5.0)
    (error,) = live.errors
    assert isinstance(error, DeviceError) and "not a SlimeVR receiver report" in str(error)
    assert "\n" not in str(error) and not live.poses


def test_device_path_not_there_yet_is_waited_for_and_found(tiny_model_path, tmp_path, caplog) -> None:
    caplog.set_level(logging.INFO, logger="prosip.daemon")
    link = tmp_path / "ttyUSB7"
    cfg = gated_config(tiny_model_path, tmp_path)
    cfg.devices = [DeviceConfig(f"witmotion:{link}@115200")]
    with LivePipeline(cfg) as live:
        assert live.wait_for(lambda lp: "does not exist; waiting for it to be plugged in" in caplog.text, 2.0)
        assert live.wait_for(lambda lp: lp.status() and lp.status()["devices"][0]["waiting_for"] == str(link), 1.0)
        time.sleep(0.6)
        assert caplog.text.count("waiting for it to be plugged in") == 1  # one line, not one per retry
        master, slave = os.openpty()
        try:
            link.symlink_to(os.ttyname(slave))
            assert live.wait_for(lambda lp: lp.status()["devices"][0]["connected"], 3.0)
            assert f"{link} appeared" in caplog.text
        finally:
            live.pipeline.stop()
            time.sleep(0.3)
            os.close(master)
            os.close(slave)
    assert not live.errors


@pytest.mark.parametrize("tool", ["prosipd", "prosip-calibrate"])
def test_no_wait_exits_2_when_the_device_path_does_not_exist(tool: str, tiny_model_path, tmp_path) -> None:
    missing = tmp_path / "ttyUSB9"
    module = {"prosipd": "prosip.daemon.main", "prosip-calibrate": "prosip.calibration.cli"}[tool]
    extra = (["--model", str(tiny_model_path), "--endpoint", "tcp://127.0.0.1:*"] if tool == "prosipd"
             else ["--out", str(tmp_path / "cal.json"), "--non-interactive"])
    proc = subprocess.run([sys.executable, "-m", module, "--device", f"head=witmotion:{missing}", "--no-wait", *extra],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert lines[-1] == (f"{tool}: error: device witmotion:{missing}: {missing} does not exist (plug it in; "
                         f"without --no-wait {tool} waits for it)")
    assert "Traceback" not in proc.stderr


def test_absurd_baud_rate_exits_2_in_one_line(tiny_model_path) -> None:
    proc = subprocess.run([sys.executable, "-m", "prosip.daemon.main", "--device", "/dev/ttyUSB0@99999999999",
                           "--model", str(tiny_model_path)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    assert "baud rate 99999999999 is out of range" in proc.stderr.strip().splitlines()[-1]


def test_status_rates_are_none_for_sites_that_never_delivered(tiny_model_path, tmp_path, gated) -> None:
    cfg = gated_config(tiny_model_path, tmp_path)
    live = LivePipeline(cfg)
    gated[0].muted = {3}
    with live:
        assert live.wait_for(lambda lp: lp.status().get("state") == "waiting for sensors", 3.0)
        assert live.wait_for(lambda lp: lp.status()["sensors"][0]["rate_hz"], 1.0)
        sensors = live.status()["sensors"]
        assert sensors[3]["rate_hz"] is None and sensors[3]["age_s"] is None
        assert np.isfinite(sensors[0]["age_s"]) and sensors[0]["age_s"] < 0.5
    assert not live.errors
