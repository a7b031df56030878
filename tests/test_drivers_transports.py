"""Transports with real parts: a pty pair through pyserial, pyusb with a custom backend, hidapi's API."""

from __future__ import annotations

import contextlib
import os
import threading
import time
import tty

import numpy as np
import pytest

from prosip.drivers.base import open_device
from prosip.drivers.fake_usb import FakeUsbBackend, FakeUsbDevice
from prosip.drivers.hub import FORMAT_I16, HubReading, encode_frame
from prosip.drivers.transports import (
    HidTransport,
    SerialTransport,
    UsbBulkTransport,
    parse_serial_address,
    parse_usb_address,
)
from prosip.errors import DeviceError


def frames(n: int, seed: int = 0, **kw) -> list[tuple[list[HubReading], bytes]]:
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        readings = []
        for _ in range(6):
            q = rng.normal(size=4)
            readings.append(HubReading(q / np.linalg.norm(q), rng.normal(size=3) * 3, rng.normal(size=3)))
        out.append((readings, encode_frame(k, k * 16667, readings, gyro=True, **kw)))
    return out


def collect(dev, n_samples: int, deadline: float = 5.0) -> list:
    got = []
    end = time.monotonic() + deadline
    while len(got) < n_samples and time.monotonic() < end:
        got.extend(dev.read(0.05))
    return got


@pytest.fixture
def pty_pair():
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)  # the driver opens the slave by its path, like a real port
    yield master, path
    with contextlib.suppress(OSError):
        os.close(master)


def test_address_parsing() -> None:
    assert parse_serial_address("/dev/ttyUSB0@921600") == ("/dev/ttyUSB0", 921600)
    assert parse_serial_address("/dev/ttyACM0") == ("/dev/ttyACM0", 115200)
    assert parse_usb_address("1209:0001") == (0x1209, 0x0001, None)
    assert parse_usb_address("1209:7690,ABC 12") == (0x1209, 0x7690, "ABC 12")
    for bad in ("/dev/ttyUSB0@fast", "@9600"):
        with pytest.raises(DeviceError, match="serial address"):
            parse_serial_address(bad)
    with pytest.raises(DeviceError, match="VID:PID"):
        parse_usb_address("hub0")


def test_hub_over_a_real_pty_end_to_end(pty_pair) -> None:
    master, path = pty_pair
    dev = open_device(path)  # a bare path means the hub protocol over serial
    assert dev.name == f"hub:{path}"
    sent = frames(40)
    dev.open()

    def firmware() -> None:
        for _, data in sent:
            for i in range(0, len(data), 37):  # arbitrary chunking, as a UART delivers it
                os.write(master, data[i : i + 37])
            time.sleep(0.002)

    writer = threading.Thread(target=firmware)
    writer.start()
    got = collect(dev, 240)
    writer.join()
    assert len(got) == 240
    for k, (readings, _) in enumerate(sent):
        for slot in range(6):
            np.testing.assert_allclose(got[6 * k + slot].acc, readings[slot].acc, atol=1e-5)
    assert dev.status()["frames"] == 40 and dev.status()["checksum_errors"] == 0
    # host -> device bytes reach the other end of the pty
    dev.transport.write(b"\x00hello\x00")
    time.sleep(0.05)
    assert os.read(master, 100) == b"\x00hello\x00"
    # the port vanishing (the other end closed) becomes a DeviceError
    os.close(master)
    with pytest.raises(DeviceError, match="disconnected"):
        for _ in range(20):
            dev.read(0.05)
    dev.close()


def test_serial_baud_in_address_and_open_errors(pty_pair) -> None:
    _, path = pty_pair
    t = SerialTransport(f"{path}@460800")
    t.open()
    assert t._serial.baudrate == 460800
    assert t.read(0.01) == b""
    t.close()
    with pytest.raises(DeviceError, match="cannot open"):
        SerialTransport("/dev/does-not-exist-prosip").open()
    with pytest.raises(DeviceError, match="not open"):
        SerialTransport("/dev/x").read(0.01)


def test_a_serial_port_another_program_holds_is_named_as_such(pty_pair) -> None:
    """Two readers of one port would split its bytes: the second is refused, and told what to do instead."""
    _, path = pty_pair
    first = SerialTransport(path)
    first.open()
    try:
        with pytest.raises(DeviceError, match="in use by another program .*prosip-control calibrate"):
            SerialTransport(path).open()
    finally:
        first.close()


def test_serial_url_loopback() -> None:
    t = SerialTransport("loop://")
    t.open()
    t.write(b"abc")
    assert t.read(0.2) == b"abc"
    t.close()


def test_hub_over_usb_bulk_with_a_pyusb_custom_backend() -> None:
    fake = FakeUsbDevice(serial="HUB-42")
    dev = open_device("hub-usb:1209:0001,HUB-42", backend=FakeUsbBackend(fake))
    dev.open()
    sent = frames(30, seed=4, fmt=FORMAT_I16)
    blob = b"".join(data for _, data in sent)
    for i in range(0, len(blob), 512):  # bulk transfers cut frames anywhere
        fake.push(blob[i : i + 512])
    got = collect(dev, 180)
    assert len(got) == 180 and got[-1].sensor_id == "hub:5"
    np.testing.assert_allclose(got[7].acc, sent[1][0][1].acc, atol=1 / 256)
    assert dev.read(0.02) == []  # USB timeout -> no data, not an error
    dev.transport.write(b"cmd")
    assert bytes(fake.written) == b"cmd"
    fake.unplug()
    with pytest.raises(DeviceError, match="disconnected"):
        dev.read(0.05)
    dev.close()


def test_usb_not_found_and_wrong_serial() -> None:
    with pytest.raises(DeviceError, match="not found"):
        UsbBulkTransport("1209:0001,OTHER", backend=FakeUsbBackend()).open()
    with pytest.raises(DeviceError, match="not found"):
        UsbBulkTransport("dead:beef", backend=FakeUsbBackend()).open()
    unplugged = FakeUsbDevice()
    unplugged.unplug()
    with pytest.raises(DeviceError, match="not found"):
        UsbBulkTransport("1209:0001", backend=FakeUsbBackend(unplugged)).open()


class FakeHid:
    """Speaks the hidapi `hid.device` API (open, read(max, timeout_ms) -> list[int], write, close)."""

    def __init__(self, reports: list[bytes]) -> None:
        self.reports = list(reports)
        self.opened = None
        self.written: list[bytes] = []
        self.gone = False
        self.timeouts: list[int] = []

    def open(self, vid, pid, serial=None):
        self.opened = (vid, pid, serial)

    def open_path(self, path):
        self.opened = path

    def read(self, size, timeout_ms=0):
        self.timeouts.append(timeout_ms)
        if self.gone:
            raise OSError("read error")
        return list(self.reports.pop(0)[:size]) if self.reports else []

    def write(self, data):
        self.written.append(bytes(data))
        return len(data)

    def close(self):
        pass


def test_hid_transport_is_message_oriented() -> None:
    reports = [bytes([1] * 64), bytes([2] * 64)]
    fake = FakeHid(reports)
    t = HidTransport("1209:7690", device=fake)
    assert t.message_oriented
    t.open()
    assert fake.opened == (0x1209, 0x7690, None)
    assert t.read(0.1) == reports[0] and t.read(0.1) == reports[1]
    assert t.read(0.0) == b"" and min(fake.timeouts) >= 1  # never hidapi's blocking timeout 0
    t.write(b"\x00\x01")
    assert fake.written == [b"\x00\x01"]
    fake.gone = True
    with pytest.raises(DeviceError, match="disconnected"):
        t.read(0.1)
    path_t = HidTransport("/dev/hidraw3", device=FakeHid([]))
    path_t.open()
    assert path_t._dev.opened == b"/dev/hidraw3"


def test_hid_open_failure_is_device_error() -> None:
    class Refuses(FakeHid):
        def open(self, vid, pid, serial=None):
            raise OSError("open failed")

    with pytest.raises(DeviceError, match="cannot open"):
        HidTransport("1209:7690", device=Refuses([])).open()


def test_usb_without_a_custom_backend_fails_cleanly() -> None:
    # the system libusb either is missing or has no such device; both are one-line DeviceErrors
    with pytest.raises(DeviceError, match="USB device 1209:7fff"):
        UsbBulkTransport("1209:7fff").open()
