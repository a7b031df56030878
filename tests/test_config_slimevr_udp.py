"""Network devices in the configuration: [sites] by tracker MAC, SITE=slimevr-udp:MAC, the --allow-remote opt-in,
the calibration method and per-sensor axes; and the server never failing on arbitrary datagrams."""

from __future__ import annotations

import argparse

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from prosip.daemon.config import add_arguments, build_config, load_config_file, parse_device_arg
from prosip.daemon.main import main as prosipd_main
from prosip.drivers import slimevr_udp as udp
from prosip.drivers.base import open_device
from prosip.errors import DeviceError, InputFileError

MAC = "02:5e:10:00:00:14"


def args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(list(argv))


def test_sites_table_maps_tracker_macs_and_sensor_ids(tmp_path) -> None:
    path = tmp_path / "trackers.toml"
    path.write_text('[calibration]\nsensor_axes = { left_forearm = "-y" }\n'
                    '[[devices]]\nspec = "slimevr-udp:7000"\n[[devices]]\nspec = "/dev/ttyUSB0"\n'
                    f'[sites]\n"{MAC.upper()}" = "head"\n"slimevr-udp:02:5e:10:00:00:15/1" = 5\n"hub:3" = "pelvis"\n')
    cfg = load_config_file(path)
    assert cfg.calibration_method == "auto" and cfg.sensor_axes == {0: "-y"}
    udp_dev, hub_dev = cfg.devices
    assert udp_dev.options == {"allow_remote": False, "trackers": {MAC.upper(): 4, "02:5e:10:00:00:15/1": 5}}
    assert hub_dev.options == {} and hub_dev.sensor_sites == {"hub:3": 5} and udp_dev.sensor_sites == {"hub:3": 5}
    device = open_device(udp_dev.spec, **udp_dev.options)
    assert device.sites == {MAC: 4, "02:5e:10:00:00:15/1": 5} and device.port == 7000
    # the command line replaces the devices; the config's [sites] still apply to them
    cfg = build_config(args("--config", str(path)), [parse_device_arg("slimevr-udp:7001")])
    assert cfg.devices[0].options["trackers"] == {MAC.upper(): 4, "02:5e:10:00:00:15/1": 5}


@pytest.mark.parametrize("own", [f'"{MAC}=left_forearm"', f'{{ "{MAC}" = "left_forearm" }}'])
def test_a_devices_own_trackers_win_over_sites_in_either_form(tmp_path, own: str) -> None:
    """A device's `trackers` (string or table) beats `[sites]` for the same MAC, whichever form it is written in,
    and the daemon's second pass over the config (build_config after load_config_file) changes nothing."""
    path = tmp_path / "trackers.toml"
    path.write_text(f'[[devices]]\nspec = "slimevr-udp:7000"\noptions = {{ trackers = {own} }}\n'
                    f'[sites]\n"{MAC}" = "pelvis"\n"02:5e:10:00:00:15" = "head"\n')
    cfg = build_config(args("--config", str(path)))
    device = open_device(cfg.devices[0].spec, **cfg.devices[0].options)
    assert device.sites == {MAC: 0, "02:5e:10:00:00:15": 4}


def test_site_devices_and_the_remote_opt_in_reach_the_driver() -> None:
    devices = [parse_device_arg(f"head=slimevr-udp:7000:{MAC}"), parse_device_arg("slimevr-udp:0.0.0.0:7001")]
    cfg = build_config(args(), devices)
    assert cfg.devices[0].site == 4 and cfg.devices[0].options == {"allow_remote": False, "site": 4}
    with pytest.raises(DeviceError, match="0.0.0.0 is not a loopback address.*--allow-remote"):
        open_device(cfg.devices[1].spec, **cfg.devices[1].options)
    cfg = build_config(args("--allow-remote"), [parse_device_arg("slimevr-udp:0.0.0.0:7001")])
    assert open_device(cfg.devices[0].spec, **cfg.devices[0].options).host == "0.0.0.0"
    assert open_device(devices[0].spec, **devices[0].options).sites == {MAC: 4}


def test_prosipd_refuses_a_non_loopback_listener_without_the_opt_in(tiny_model_path, capsys) -> None:
    code = prosipd_main(["--device", "slimevr-udp:0.0.0.0:6969", "--model", str(tiny_model_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "needs --allow-remote" in err and len(err.splitlines()) == 1


@pytest.mark.parametrize(("text", "field"), [
    ('[sites]\n"aa:bb:cc:dd:ee:ff" = "elbow"\n', "sites.aa:bb:cc:dd:ee:ff"),
    ('[calibration]\nmethod = "magic"\n', "calibration.method"),
    ('[calibration]\nsensor_axes = { head = "sideways" }\n', "calibration.sensor_axes.head"),
    ('[calibration]\nsensor_axes = { knee = "+z" }\n', "calibration.sensor_axes.knee"),
    ('sites = 3\n', "sites"),
])  # fmt: skip
def test_bad_values_name_the_field(tmp_path, text: str, field: str) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputFileError) as err:
        load_config_file(path)
    assert field in str(err.value) and "\n" not in str(err.value)


@settings(max_examples=100, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(st.one_of(
    st.binary(max_size=80),
    st.builds(lambda kind, n, body: udp.server_packet(kind, n, body),
              st.sampled_from([0, 1, 3, 4, 10, 15, 17, 23, 100, 101, 12, 77]), st.integers(0, 2**64 - 1),
              st.binary(max_size=60)),
), max_size=30))  # fmt: skip
def test_arbitrary_datagrams_never_break_the_server(datagrams: list[bytes]) -> None:
    server = udp.SlimeVrUdpServer("127.0.0.1", 1)  # not started: _handle is the whole receive path
    sub = server.subscribe(None, {})
    hello = bytes.fromhex("00000003" + "00" * 8 + "00000009" + "00" * 24 + "00" + "025e10000014")
    server._handle(hello, ("127.0.0.1", 5000), 0.0)
    for k, data in enumerate(datagrams):
        server._handle(data, ("127.0.0.1", 5000 + k % 2), 0.01 * k)
    stats = server.stats
    assert stats.datagrams == len(datagrams) + 1
    for sample in sub.take(0):
        assert abs(float(sample.quat @ sample.quat) - 1.0) < 1e-6 and sample.sensor_id.startswith("slimevr-udp:")
    assert len(server.trackers) <= udp.MAX_TRACKERS


def test_a_flood_of_handshakes_is_bounded() -> None:
    server = udp.SlimeVrUdpServer("127.0.0.1", 1)
    for k in range(udp.MAX_TRACKERS + 36):
        mac = (0x020000000000 + k).to_bytes(6, "big")
        server._handle(udp.server_packet(udp.HANDSHAKE, 0, bytes(28) + b"\x00" + mac), ("127.0.0.1", 6000 + k), 0.0)
    assert len(server.trackers) == udp.MAX_TRACKERS and server.stats.refused_trackers == 36


def test_prosipd_refuses_a_shared_frame_method_for_trackers(tiny_model_path, tmp_path, capsys) -> None:
    config = tmp_path / "shared.toml"
    config.write_text('[calibration]\nmethod = "gravity_heading"\n')
    code = prosipd_main(["--config", str(config), "--device", "slimevr-udp:7003", "--model", str(tiny_model_path)])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "cannot be calibrated with gravity_heading" in err and len(err.splitlines()) == 1
