"""Device discovery: protocol guesses from USB ids, sniffing bytes, and a probed pty listed as a port."""

from __future__ import annotations

import pytest
from sensors_support import BnoSim, WitMotionSim

from prosip.drivers import bno08x, discovery, witmotion, xsens
from prosip.drivers.base import split_spec


@pytest.mark.parametrize(
    ("vid", "pid", "description", "protocol"),
    [
        (0x1209, 0x7690, "SlimeVR Receiver", "slimevr-hid"),
        (0x2639, 0x0017, "MTi-630", "xsens"),
        (0x1A86, 0x7523, "USB Serial", "witmotion"),
        (0x10C4, 0xEA60, "CP2102 BNO085 breakout", "bno08x"),  # the description beats the bridge chip
        (0x0403, 0x6001, "FT232R Xsens USB-serial converter", "xsens"),
        (0x1234, 0x5678, "keyboard", ""),
        (None, None, "", ""),
    ],
)
def test_guess_protocol(vid, pid, description: str, protocol: str) -> None:
    assert discovery.guess_protocol(vid, pid, description)[0] == protocol


def test_sniff_protocol_from_bytes() -> None:
    wit = witmotion.build_frame(witmotion.ACC, (0, 0, 2048, 0)) + witmotion.build_frame(
        witmotion.QUATERNION, (32767, 0, 0, 0)
    )
    bno = bno08x.build_frame(1, 0, 0, 0, (0, 0, 1000)) + bno08x.build_frame(2, 0, 0, 0, (0, 0, 1000))
    mti = xsens.build_message(xsens.MTDATA2, b"") * 3
    assert discovery.sniff_protocol(b"\x00\x13" + wit * 2) == "witmotion"
    assert discovery.sniff_protocol(b"%Hillcrest\r\n" + bno) == "bno08x"
    assert discovery.sniff_protocol(mti) == "xsens"
    from prosip.drivers.hub import HubReading, encode_frame

    readings = [HubReading(quat=[1.0, 0, 0, 0], acc=[0, 0, 9.8])] * 6
    assert discovery.sniff_protocol(b"".join(encode_frame(k, 1000 * k, readings) for k in range(3))) == "hub"
    assert discovery.sniff_protocol(b"hello world\r\n" * 10) == ""


def test_list_devices_probes_ports_and_suggests_specs(monkeypatch: pytest.MonkeyPatch) -> None:
    from serial.tools import list_ports, list_ports_common

    with WitMotionSim(baud=9600, rate_hz=20) as wit, BnoSim() as bno:
        ports = []
        for path, vid, pid in ((wit.path, 0x1A86, 0x7523), (bno.path, 0x10C4, 0xEA60)):
            info = list_ports_common.ListPortInfo(path, skip_link_detection=True)
            info.vid, info.pid, info.description = vid, pid, "USB Serial"
            ports.append(info)
        monkeypatch.setattr(list_ports, "comports", lambda: ports)
        import hid

        receiver = {
            "path": b"/dev/hidraw7", "vendor_id": 0x1209, "product_id": 0x7690, "serial_number": "ABC",
            "manufacturer_string": "SlimeVR", "product_string": "SlimeVR Receiver", "interface_number": 0,
        }  # fmt: skip
        monkeypatch.setattr(hid, "enumerate", lambda *a, **k: [receiver])
        devices = discovery.list_devices(probe=True)
    by_address = {d.get("path") or d["address"]: d for d in devices}
    assert by_address[wit.path]["spec"] == f"witmotion:{wit.path}@9600"  # heard at 9600 after 115200 failed
    assert by_address[bno.path]["spec"] == f"bno08x:{bno.path}@115200"  # probing corrects the CP210x guess
    assert by_address["/dev/hidraw7"]["spec"] == "slimevr-hid:1209:7690,ABC"
    for d in devices:
        if d["spec"]:
            split_spec(d["spec"])  # every suggestion is a spec the daemon accepts
    table = discovery.format_device_list(devices)
    assert wit.path in table and "1a86:7523" in table and "SlimeVR Receiver" in table
    assert discovery.format_device_list([]) == "no serial, HID or USB devices found"


def test_prosipd_list_devices_prints_the_table(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture) -> None:
    import hid
    from serial.tools import list_ports, list_ports_common

    from prosip.daemon.main import main

    port = list_ports_common.ListPortInfo("/dev/ttyUSB7", skip_link_detection=True)
    port.vid, port.pid, port.description, port.manufacturer = 0x2639, 0x0301, "MTi USB converter", "Xsens"
    monkeypatch.setattr(list_ports, "comports", lambda: [port])
    monkeypatch.setattr(hid, "enumerate", lambda *a, **k: [])
    assert main(["--list-devices"]) == 0
    out = capsys.readouterr().out
    assert "/dev/ttyUSB7" in out and "2639:0301" in out and "xsens:/dev/ttyUSB7" in out
