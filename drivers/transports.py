"""Byte transports: serial (pyserial), USB bulk (pyusb), HID (hidapi). They know nothing of protocols.

Every failure that means "the device is gone or unusable" becomes a `DeviceError` with one line that
names the address, so the daemon can report it and reopen with backoff.
"""

from __future__ import annotations

import contextlib
import errno
import re
from typing import Any

from prosip.drivers.base import Transport
from prosip.errors import DeviceError

DEFAULT_BAUDRATE = 115200
#: Baud rates a serial port can be asked for: 50 (the slowest POSIX rate) to 12 Mbaud (FTDI FT232H, the
#: fastest USB-serial bridge in use); anything else is a typing mistake, refused before the port is opened.
MIN_BAUDRATE, MAX_BAUDRATE = 50, 12_000_000


def check_baudrate(baud: int, address: str) -> int:
    """The baud rate, or a one-line DeviceError naming the address when it is outside what a UART can do."""
    if not MIN_BAUDRATE <= baud <= MAX_BAUDRATE:
        raise DeviceError(f"serial address {address!r}: baud rate {baud} is out of range "
                          f"{MIN_BAUDRATE}..{MAX_BAUDRATE:,} (typical: 9600, 115200, 921600)")
    return baud


def parse_serial_address(address: str, default_baudrate: int = DEFAULT_BAUDRATE) -> tuple[str, int]:
    """ "/dev/ttyUSB0@921600" -> ("/dev/ttyUSB0", 921600); no "@" -> the default baud rate."""
    port, sep, baud = address.rpartition("@")
    if not sep:
        port, baud = address, str(default_baudrate)
    port, baud = port.strip(), baud.strip()
    if not port:
        raise DeviceError(f"serial address {address!r}: no port path")
    if not baud.isdigit() or int(baud) <= 0:
        raise DeviceError(f"serial address {address!r}: baud rate {baud!r} is not a positive integer")
    return port, check_baudrate(int(baud), address)


def parse_usb_address(address: str) -> tuple[int, int, str | None]:
    """ "1209:0001" or "1209:0001,SERIAL" (hex ids) -> (vid, pid, serial or None)."""
    match = re.fullmatch(r"\s*([0-9a-fA-F]{1,4}):([0-9a-fA-F]{1,4})\s*(?:,\s*(\S.*?))?\s*", address)
    if not match:
        raise DeviceError(f"USB address {address!r}: expected VID:PID[,serial] in hex, e.g. 1209:0001")
    vid, pid, serial = match.groups()
    return int(vid, 16), int(pid, 16), serial


class SerialTransport(Transport):
    """A serial port, USB-CDC device or pty through pyserial (pyserial URLs like loop:// work too)."""

    def __init__(
        self,
        address: str,
        baudrate: int | None = None,
        exclusive: bool = True,
        read_size: int = 4096,
    ) -> None:
        super().__init__(address)
        self.port_name, parsed_baud = parse_serial_address(address)
        self.baudrate = check_baudrate(int(baudrate), address) if baudrate else parsed_baud
        self.exclusive = exclusive
        self.read_size = read_size
        self._serial = None

    def open(self) -> None:
        import serial

        try:
            if "://" in self.port_name:
                self._serial = serial.serial_for_url(self.port_name, baudrate=self.baudrate, timeout=0)
            else:
                self._serial = serial.Serial(
                    self.port_name, baudrate=self.baudrate, timeout=0, exclusive=self.exclusive
                )
        except (serial.SerialException, OSError, ValueError) as exc:
            if "exclusively lock" in str(exc):  # pyserial's words for a port another process holds
                raise DeviceError(f"serial port {self.port_name}: in use by another program (another prosipd or "
                                  "prosip-calibrate? a running prosipd takes a new T-pose with `prosip-control "
                                  "calibrate`)") from None
            raise DeviceError(f"serial port {self.port_name}: cannot open ({_reason(exc)})") from None

    def _port(self):
        if self._serial is None:
            raise DeviceError(f"serial port {self.port_name}: not open")
        return self._serial

    def read(self, timeout: float) -> bytes:
        import serial

        port = self._port()
        try:
            timeout = max(timeout, 0.0)
            if port.timeout != timeout:  # setting it reconfigures the tty: only when it changes
                port.timeout = timeout
            first = port.read(1)  # waits up to `timeout` for the first byte
            if not first:
                return b""
            waiting = port.in_waiting
            return first + (port.read(min(waiting, self.read_size)) if waiting else b"")
        except (serial.SerialException, OSError, TypeError, AttributeError) as exc:
            # TypeError/AttributeError: pyserial internals after the fd was closed underneath it
            self._drop()
            raise DeviceError(f"serial port {self.port_name}: device disconnected ({_reason(exc)})") from None

    def write(self, data: bytes) -> None:
        import serial

        port = self._port()
        try:
            port.write(data)
        except (serial.SerialException, OSError) as exc:
            self._drop()
            raise DeviceError(f"serial port {self.port_name}: write failed ({_reason(exc)})") from None

    def _drop(self) -> None:
        try:
            if self._serial is not None:
                self._serial.close()
        except Exception:  # noqa: BLE001 - closing a port that already vanished
            pass
        self._serial = None

    def close(self) -> None:
        self._drop()


class UsbBulkTransport(Transport):
    """A vendor-specific USB interface with one bulk IN and (optionally) one bulk OUT endpoint (pyusb).

    `backend` is any pyusb backend; leave it None for libusb, pass a custom `usb.backend.IBackend`
    in tests (see prosip.drivers.fake_usb).
    """

    def __init__(
        self,
        address: str,
        backend: Any = None,
        interface: int = 0,
        read_size: int = 512,
    ) -> None:
        super().__init__(address)
        self.vid, self.pid, self.serial = parse_usb_address(address)
        self.backend = backend
        self.interface_number = interface
        self.read_size = read_size
        self._dev = None
        self._ep_in = None
        self._ep_out = None

    def _label(self) -> str:
        return f"USB device {self.vid:04x}:{self.pid:04x}" + (f" serial {self.serial}" if self.serial else "")

    def open(self) -> None:
        import usb.core
        import usb.util

        backend = self.backend
        if backend is None:
            import usb.backend.libusb1

            backend = usb.backend.libusb1.get_backend()
            if backend is None:
                raise DeviceError(f"{self._label()}: no libusb-1.0 library found (install libusb)")

        def serial_matches(dev) -> bool:
            if self.serial is None:
                return True
            try:
                return usb.util.get_string(dev, dev.iSerialNumber) == self.serial
            except (usb.core.USBError, ValueError, NotImplementedError):
                return False

        try:
            dev = usb.core.find(idVendor=self.vid, idProduct=self.pid, backend=backend, custom_match=serial_matches)
            if dev is None:
                raise DeviceError(f"{self._label()}: not found")
            try:
                if dev.is_kernel_driver_active(self.interface_number):
                    dev.detach_kernel_driver(self.interface_number)
            except (NotImplementedError, usb.core.USBError):
                pass
            try:
                dev.set_configuration()
            except usb.core.USBError as exc:
                if exc.errno != errno.EBUSY:
                    raise
            cfg = dev.get_active_configuration()
            intf = usb.util.find_descriptor(cfg, bInterfaceNumber=self.interface_number)
            if intf is None:
                raise DeviceError(f"{self._label()}: has no interface {self.interface_number}")
            usb.util.claim_interface(dev, intf)

            def bulk(direction: int):
                def match(ep) -> bool:
                    return (
                        usb.util.endpoint_direction(ep.bEndpointAddress) == direction
                        and usb.util.endpoint_type(ep.bmAttributes) == usb.util.ENDPOINT_TYPE_BULK
                    )

                return usb.util.find_descriptor(intf, custom_match=match)

            self._ep_in = bulk(usb.util.ENDPOINT_IN)
            self._ep_out = bulk(usb.util.ENDPOINT_OUT)
            if self._ep_in is None:
                raise DeviceError(f"{self._label()}: interface {self.interface_number} has no bulk IN endpoint")
            self._dev = dev
        except usb.core.USBError as exc:
            raise DeviceError(f"{self._label()}: cannot open ({_reason(exc)})") from None

    def read(self, timeout: float) -> bytes:
        import usb.core

        if self._dev is None:
            raise DeviceError(f"{self._label()}: not open")
        try:
            data = self._dev.read(self._ep_in.bEndpointAddress, self.read_size, timeout=max(1, int(timeout * 1000)))
        except usb.core.USBTimeoutError:
            return b""
        except usb.core.USBError as exc:
            if exc.errno == errno.ETIMEDOUT:
                return b""
            self._drop()
            raise DeviceError(f"{self._label()}: device disconnected ({_reason(exc)})") from None
        return bytes(data)

    def write(self, data: bytes) -> None:
        import usb.core

        if self._dev is None:
            raise DeviceError(f"{self._label()}: not open")
        if self._ep_out is None:
            raise DeviceError(f"{self._label()}: has no bulk OUT endpoint to write to")
        try:
            self._dev.write(self._ep_out.bEndpointAddress, data, timeout=1000)
        except usb.core.USBError as exc:
            self._drop()
            raise DeviceError(f"{self._label()}: write failed ({_reason(exc)})") from None

    def _drop(self) -> None:
        import usb.util

        if self._dev is not None:
            with contextlib.suppress(Exception):  # it may already be gone
                usb.util.dispose_resources(self._dev)
        self._dev = None

    def close(self) -> None:
        self._drop()


class HidTransport(Transport):
    """A HID device through hidapi: every read returns one input report.

    Address "VID:PID[,serial]" (hex) or a hidraw path ("/dev/hidraw3"). Pass `device` (an object with
    hidapi's `hid.device` methods) to use an already-built or fake device in tests.
    """

    message_oriented = True

    def __init__(self, address: str, device: Any = None, report_size: int = 64) -> None:
        super().__init__(address)
        self.report_size = report_size
        self._injected = device
        self._dev = None
        if address.startswith("/"):
            self.path: str | None = address
            self.vid = self.pid = 0
            self.serial = None
        else:
            self.path = None
            self.vid, self.pid, self.serial = parse_usb_address(address)

    def _label(self) -> str:
        return f"HID device {self.path or f'{self.vid:04x}:{self.pid:04x}'}"

    def open(self) -> None:
        try:
            if self._injected is not None:
                dev = self._injected
            else:
                import hid

                dev = hid.device()
            if self.path is not None:
                dev.open_path(self.path.encode())
            else:
                dev.open(self.vid, self.pid, self.serial)
        except ImportError as exc:
            raise DeviceError(f"{self._label()}: hidapi is not installed ({exc})") from None
        except (OSError, ValueError) as exc:
            raise DeviceError(f"{self._label()}: cannot open ({_reason(exc)})") from None
        self._dev = dev

    def read(self, timeout: float) -> bytes:
        if self._dev is None:
            raise DeviceError(f"{self._label()}: not open")
        try:
            # hidapi blocks forever with timeout_ms=0, so never pass 0
            report = self._dev.read(self.report_size, max(1, int(timeout * 1000)))
        except (OSError, ValueError) as exc:
            self._drop()
            raise DeviceError(f"{self._label()}: device disconnected ({_reason(exc)})") from None
        return bytes(report)

    def write(self, data: bytes) -> None:
        """Send an output report; the first byte is the report ID (0x00 when the device has none)."""
        if self._dev is None:
            raise DeviceError(f"{self._label()}: not open")
        try:
            if self._dev.write(data) < 0:
                raise OSError("write returned -1")
        except (OSError, ValueError) as exc:
            self._drop()
            raise DeviceError(f"{self._label()}: write failed ({_reason(exc)})") from None

    def _drop(self) -> None:
        if self._dev is not None:
            with contextlib.suppress(Exception):  # it may already be gone
                self._dev.close()
        self._dev = None

    def close(self) -> None:
        self._drop()


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().replace("\n", " ")
    return text or type(exc).__name__
