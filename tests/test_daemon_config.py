"""prosipd configuration: the documented TOML example, command-line overrides, one-line errors."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

from prosip.daemon.config import (
    ConfigError,
    add_arguments,
    build_config,
    load_config_file,
    parse_device_arg,
)
from prosip.errors import InputFileError

DOC = Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md"


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_documented_example_parses(tmp_path):
    example = re.search(r"```toml\n(.*?)```", DOC.read_text(), re.S).group(1)
    path = tmp_path / "prosipd.toml"
    path.write_text(example)
    cfg = load_config_file(path)
    assert cfg.log_level == "info" and cfg.body_height == 1.75 and cfg.threads == 1
    assert cfg.expect_layout == "prosip60" and cfg.expect_window == (20, 1, 5)
    assert cfg.calibration == Path("calibration.json") and cfg.heading_axis == "+z"
    assert cfg.endpoint == "tcp://127.0.0.1:5555" and not cfg.allow_remote and cfg.sndhwm == 1000
    assert cfg.record == Path("session.prosiprec") and cfg.late_tolerance == pytest.approx(0.05)
    assert [d.spec for d in cfg.devices] == ["/dev/ttyUSB0", "witmotion:/dev/ttyUSB3@115200"]
    assert cfg.devices[0].sensor_sites == {"hub:0": 0} and cfg.devices[1].site == 4


def test_command_line_overrides_the_file(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[model]\nthreads = 1\n[[devices]]\nspec = "mock"\n')
    cfg = build_config(args("--config", str(path), "--threads", "2", "--endpoint", "tcp://127.0.0.1:6000"))
    assert cfg.threads == 2 and cfg.endpoint == "tcp://127.0.0.1:6000" and cfg.devices[0].spec == "mock"
    cfg = build_config(args("--config", str(path)), [parse_device_arg("head=witmotion:/dev/ttyUSB3")])
    assert cfg.devices[0].spec == "witmotion:/dev/ttyUSB3" and cfg.devices[0].site == 4


def test_device_arguments():
    assert parse_device_arg("/dev/ttyUSB0").site is None
    assert parse_device_arg("left_forearm=xsens:/dev/ttyUSB1").site == 0
    assert parse_device_arg("replay:/tmp/a=b.prosiprec").spec == "replay:/tmp/a=b.prosiprec"
    with pytest.raises(ConfigError, match="unknown body site 'elbow'"):
        parse_device_arg("elbow=witmotion:/dev/ttyUSB3")


@pytest.mark.parametrize(("text", "problem"), [
    ("[model]\nthreads = 'two'\n", "model.threads: expected int"),
    ("[model]\nthreads = 0\n", "model.threads must be at least 1"),
    ("[assembler]\nclock = 'wall'\n", "assembler.clock 'wall'"),
    ("[[devices]]\nsite = 'head'\n", "devices[0]: missing key spec"),
    ("[[devices]]\nspec = 'mock'\nsite = 'knee'\n", "devices[0].site: unknown body site 'knee'"),
    ("log_level = 'loud'\n", "log_level 'loud'"),
    ("[publisher]\nendpoint = '5555'\n", "not a ZeroMQ endpoint"),
    ("[calibration]\nheading_axis = 'up'\n", "calibration.heading_axis"),
    ("devices = 3\n", "devices: expected an array"),
    ("[calibration]\ncapture_seconds = 0.2\n",
     "calibration.capture_seconds = 0.2 is out of range (expected a finite number in 0.5..60)"),
    # in range, but at 30 Hz too few frames for the T-pose check (the daemon would refuse every capture)
    ("[calibration]\ncapture_seconds = 0.6\n[assembler]\nfps = 30\n",
     "capture_seconds 0.6 s is 18 frames at 30 Hz; the T-pose check needs at least 30"),
])  # fmt: skip
def test_bad_values_name_file_and_field(tmp_path, text, problem):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputFileError) as info:
        load_config_file(path)
    message = str(info.value)
    assert message.startswith(str(path)) and problem in message and "\n" not in message


def test_no_device_is_an_error():
    with pytest.raises(ConfigError, match="no device given"):
        build_config(args())


@pytest.mark.parametrize(("devices", "problem"), [
    (["mock", "replay:x.prosiprec"], "devices 'mock' and 'replay:x.prosiprec' both deliver all six sites"),
    (["/dev/ttyUSB0", "hub-usb:1209:0001"], "both deliver all six sites"),
    (["pelvis=mock"], "device pelvis=mock: SITE= maps a one-sensor device, and mock delivers all six sites"),
])
def test_devices_that_would_mix_two_sensors_into_one_site_are_refused(devices, problem, capsys):
    from prosip.daemon.main import main

    argv = [arg for d in devices for arg in ("--device", d)]
    assert main([*argv, "--endpoint", "tcp://127.0.0.1:5599"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and problem in err[0], err


def test_a_whole_body_device_with_a_one_sensor_device_is_accepted():
    """A hub that lacks one site plus a WitMotion for it is a legitimate set-up (checked at run time)."""
    from prosip.daemon.config import check_device_sites

    check_device_sites([parse_device_arg("/dev/ttyUSB0"), parse_device_arg("head=witmotion:/dev/ttyUSB1")])
