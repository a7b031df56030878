"""An in-process USB device for pyusb: a custom `usb.backend.IBackend` with one bulk interface.

pyusb's documented extension point is the backend, so code under test runs the real `usb.core.find`,
`Device.read`/`write`, descriptor parsing and string lookup against this fake. Tests (and
prosip-hub-sim users without hardware) queue device->host bytes with `push()` and read host->device
bytes from `written`; `unplug()` makes every further transfer fail with ENODEV like a pulled cable.
"""

from __future__ import annotations

import errno
import threading
from array import array
from dataclasses import dataclass, field

import usb.backend
import usb.core

ENDPOINT_IN = 0x81
ENDPOINT_OUT = 0x01
_LIBUSB_ERROR_TIMEOUT = -7
_LIBUSB_ERROR_NO_DEVICE = -4


@dataclass
class _Descriptor:
    """Plain attribute bag: pyusb reads the standard descriptor fields off whatever we return."""

    fields: dict

    def __getattr__(self, name: str):
        try:
            return self.__dict__["fields"][name]
        except KeyError:
            raise AttributeError(name) from None


@dataclass
class FakeUsbDevice:
    """State of the simulated device; `push` feeds the bulk IN endpoint."""

    vid: int = 0x1209
    pid: int = 0x0001
    serial: str = "PROSIP-HUB-0001"
    product: str = "prosip IMU hub (simulated)"
    max_packet: int = 512
    written: bytearray = field(default_factory=bytearray)
    _pending: bytearray = field(default_factory=bytearray)
    _cond: threading.Condition = field(default_factory=threading.Condition)
    _present: bool = True

    def push(self, data: bytes) -> None:
        with self._cond:
            self._pending += data
            self._cond.notify_all()

    def unplug(self) -> None:
        with self._cond:
            self._present = False
            self._cond.notify_all()

    @property
    def present(self) -> bool:
        return self._present


def _no_device() -> usb.core.USBError:
    return usb.core.USBError("No such device (it may have been disconnected)", _LIBUSB_ERROR_NO_DEVICE, errno.ENODEV)


class FakeUsbBackend(usb.backend.IBackend):
    """Enumerates one `FakeUsbDevice` (vendor class interface 0, bulk IN 0x81, bulk OUT 0x01)."""

    def __init__(self, device: FakeUsbDevice | None = None) -> None:
        self.device = device or FakeUsbDevice()
        self._configuration = 0
        self._strings = {1: "prosip", 2: self.device.product, 3: self.device.serial}

    # --- enumeration and descriptors ---------------------------------------------------------------
    def enumerate_devices(self):
        if self.device.present:
            yield self.device

    def get_device_descriptor(self, dev):
        return _Descriptor(
            dict(
                bLength=18, bDescriptorType=1, bcdUSB=0x0200, bDeviceClass=0, bDeviceSubClass=0,
                bDeviceProtocol=0, bMaxPacketSize0=64, idVendor=dev.vid, idProduct=dev.pid, bcdDevice=0x0100,
                iManufacturer=1, iProduct=2, iSerialNumber=3, bNumConfigurations=1,
                address=7, bus=1, port_number=1, port_numbers=(1,), speed=3,
            )
        )  # fmt: skip

    def get_configuration_descriptor(self, dev, config):
        if config != 0:
            raise IndexError(config)
        return _Descriptor(
            dict(
                bLength=9, bDescriptorType=2, wTotalLength=32, bNumInterfaces=1, bConfigurationValue=1,
                iConfiguration=0, bmAttributes=0x80, bMaxPower=50, extra_descriptors=[],
            )
        )  # fmt: skip

    def get_interface_descriptor(self, dev, intf, alt, config):
        if (intf, alt, config) != (0, 0, 0):
            raise IndexError((intf, alt, config))
        return _Descriptor(
            dict(
                bLength=9, bDescriptorType=4, bInterfaceNumber=0, bAlternateSetting=0, bNumEndpoints=2,
                bInterfaceClass=0xFF, bInterfaceSubClass=0, bInterfaceProtocol=0, iInterface=0,
                extra_descriptors=[],
            )
        )  # fmt: skip

    def get_endpoint_descriptor(self, dev, ep, intf, alt, config):
        if ep not in (0, 1):
            raise IndexError(ep)
        return _Descriptor(
            dict(
                bLength=7, bDescriptorType=5, bEndpointAddress=ENDPOINT_IN if ep == 0 else ENDPOINT_OUT,
                bmAttributes=0x02, wMaxPacketSize=dev.max_packet, bInterval=0, bRefresh=0, bSynchAddress=0,
                extra_descriptors=[],
            )
        )  # fmt: skip

    # --- device handle -------------------------------------------------------------------------------
    def open_device(self, dev):
        if not dev.present:
            raise _no_device()
        return dev

    def close_device(self, dev_handle) -> None:
        pass

    def set_configuration(self, dev_handle, config_value) -> None:
        self._check(dev_handle)
        self._configuration = config_value

    def get_configuration(self, dev_handle) -> int:
        self._check(dev_handle)
        return self._configuration

    def claim_interface(self, dev_handle, intf) -> None:
        self._check(dev_handle)

    def release_interface(self, dev_handle, intf) -> None:
        pass

    def is_kernel_driver_active(self, dev_handle, intf) -> bool:
        return False

    def ctrl_transfer(self, dev_handle, bmRequestType, bRequest, wValue, wIndex, data, timeout):
        """Only GET_DESCRIPTOR(string) is supported: enough for `usb.util.get_string`."""
        self._check(dev_handle)
        if bmRequestType == 0x80 and bRequest == 0x06 and wValue >> 8 == 3:
            index = wValue & 0xFF
            body = b"\x09\x04" if index == 0 else self._strings.get(index, "").encode("utf-16-le")
            desc = bytes([2 + len(body), 3]) + body
            n = min(len(desc), len(data))
            data[:n] = array("B", desc[:n])
            return n
        raise usb.core.USBError("Pipe error (request not supported)", -9, errno.EPIPE)

    # --- bulk transfers ------------------------------------------------------------------------------
    def bulk_read(self, dev_handle, ep, intf, buff, timeout):
        if ep != ENDPOINT_IN:
            raise usb.core.USBError("Invalid parameter", -2, errno.EINVAL)
        dev = dev_handle
        with dev._cond:
            dev._cond.wait_for(lambda: dev._pending or not dev.present, timeout=max(timeout, 1) / 1000.0)
            if not dev.present:
                raise _no_device()
            if not dev._pending:
                raise usb.core.USBTimeoutError("Operation timed out", _LIBUSB_ERROR_TIMEOUT, errno.ETIMEDOUT)
            n = min(len(buff), len(dev._pending))
            buff[:n] = array("B", dev._pending[:n])
            del dev._pending[:n]
            return n

    def bulk_write(self, dev_handle, ep, intf, data, timeout):
        if ep != ENDPOINT_OUT:
            raise usb.core.USBError("Invalid parameter", -2, errno.EINVAL)
        self._check(dev_handle)
        dev_handle.written += bytes(data)
        return len(data)

    @staticmethod
    def _check(dev_handle) -> None:
        if not dev_handle.present:
            raise _no_device()
