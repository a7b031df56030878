"""`prosipd --list-devices`: serial ports, HID and USB devices, and the protocol each most likely speaks.

The guess comes from USB vendor/product ids and descriptions; with `probe=True` serial ports are also
opened read-only-in-spirit (nothing is written) and listened to for a moment, and the bytes are
matched against each protocol's framing (WitMotion 0x55 frames, Xbus FA FF, BNO08x AA AA, the hub's
COBS frames with CRC-32).
"""

from __future__ import annotations

import logging
import time
from typing import Any

log = logging.getLogger(__name__)

# (vid, pid or None for any) -> (protocol, note)
KNOWN_USB_IDS: dict[tuple[int, int | None], tuple[str, str]] = {
    (0x1209, 0x7690): ("slimevr-hid", "SlimeVR nRF receiver"),
    (0x1209, 0x7692): ("slimevr-hid", "SlimeVR tracker connected directly"),
    (0x2639, 0x0101): ("", "Xsens Awinda station (needs the vendor XDA SDK; not supported)"),
    (0x2639, 0x0102): ("", "Xsens Awinda dongle (needs the vendor XDA SDK; not supported)"),
    (0x2639, 0x0200): ("", "Xsens MTw (needs the vendor XDA SDK; not supported)"),
    (0x2639, None): ("xsens", "Xsens device"),
    (0x1A86, 0x7523): ("witmotion", "CH340 USB-serial (WitMotion WT901C and many others)"),
    (0x1A86, 0x55D4): ("witmotion", "CH9102 USB-serial (WitMotion and others)"),
    (0x10C4, 0xEA60): ("witmotion", "CP210x USB-serial (WitMotion, BNO08x boards and others)"),
    (0x0403, 0x6001): ("", "FTDI USB-serial: set latency_timer to 1 ms (docs/SENSORS.md)"),
    (0x0403, 0x6015): ("", "FTDI USB-serial: set latency_timer to 1 ms (docs/SENSORS.md)"),
}
_DESCRIPTION_HINTS = (("xsens", "xsens"), ("mti", "xsens"), ("witmotion", "witmotion"), ("wt901", "witmotion"),
                      ("slimevr", "slimevr-hid"), ("bno08", "bno08x"), ("prosip", "hub"))  # fmt: skip


def guess_protocol(vid: int | None, pid: int | None, description: str = "") -> tuple[str, str]:
    """(protocol, note) from USB ids and description; protocol "" when nothing suggests one."""
    if vid is not None:
        for key in ((vid, pid), (vid, None)):
            if key in KNOWN_USB_IDS:
                protocol, note = KNOWN_USB_IDS[key]
                text = description.lower()
                for hint, hinted in _DESCRIPTION_HINTS:  # a description beats a generic bridge chip
                    if hint in text:
                        return hinted, note
                return protocol, note
    text = description.lower()
    for hint, hinted in _DESCRIPTION_HINTS:
        if hint in text:
            return hinted, ""
    return "", ""


def sniff_protocol(data: bytes) -> str:
    """Which protocol a burst of received bytes belongs to ("" when none matches), by valid frames."""
    from prosip.drivers.base import ProtocolStats
    from prosip.drivers.bno08x import Bno08xRvcProtocol
    from prosip.drivers.hub import HubProtocol
    from prosip.drivers.witmotion import WitMotionProtocol
    from prosip.drivers.xsens import XbusFramer

    witmotion, bno, hub = WitMotionProtocol(), Bno08xRvcProtocol(), HubProtocol()
    witmotion.feed(data, 0.0)
    bno.feed(data, 0.0)
    hub.feed(data, 0.0)
    scores = {
        "witmotion": witmotion.stats.frames,
        "bno08x": bno.stats.frames,
        "xsens": len(XbusFramer(ProtocolStats()).feed(data)),  # any valid Xbus message counts
        "hub": hub.stats.frames,
    }
    best = max(scores, key=lambda name: scores[name])
    return best if scores[best] >= 2 else ""


def _serial_ports() -> list[dict[str, Any]]:
    try:
        from serial.tools import list_ports
    except ImportError:  # pragma: no cover - pyserial is a core dependency
        return []
    out = []
    for port in sorted(list_ports.comports(), key=lambda p: p.device):
        description = " ".join(x for x in (port.manufacturer, port.product, port.description) if x and x != "n/a")
        protocol, note = guess_protocol(port.vid, port.pid, description)
        out.append(
            {
                "kind": "serial",
                "address": port.device,
                "vid": port.vid,
                "pid": port.pid,
                "serial_number": port.serial_number,
                "description": description or "n/a",
                "protocol": protocol,
                "note": note,
            }
        )
    return out


def _hid_devices() -> list[dict[str, Any]]:
    try:
        import hid
    except ImportError:
        return []
    out = []
    seen = set()
    try:
        entries = hid.enumerate()
    except Exception as exc:  # noqa: BLE001 - a broken HID backend must not break the listing
        log.debug("hid.enumerate failed: %s", exc)
        return []
    for d in entries:
        path = d.get("path", b"")
        path = path.decode(errors="replace") if isinstance(path, bytes) else str(path)
        key = (d.get("vendor_id"), d.get("product_id"), d.get("serial_number"), d.get("interface_number"))
        if key in seen:
            continue
        seen.add(key)
        description = " ".join(x for x in (d.get("manufacturer_string"), d.get("product_string")) if x)
        protocol, note = guess_protocol(d.get("vendor_id"), d.get("product_id"), description)
        out.append(
            {
                "kind": "hid",
                "address": f"{d.get('vendor_id', 0):04x}:{d.get('product_id', 0):04x}",
                "path": path,
                "vid": d.get("vendor_id"),
                "pid": d.get("product_id"),
                "serial_number": d.get("serial_number") or None,
                "description": description or "n/a",
                "protocol": protocol,
                "note": note,
            }
        )
    return out


def _usb_devices() -> list[dict[str, Any]]:
    try:
        import usb.backend.libusb1
        import usb.core
    except ImportError:
        return []
    backend = usb.backend.libusb1.get_backend()
    if backend is None:
        return []  # no libusb on this machine: nothing to list
    out = []
    try:
        devices = list(usb.core.find(find_all=True, backend=backend))
    except Exception as exc:  # noqa: BLE001
        log.debug("usb enumeration failed: %s", exc)
        return []
    for dev in devices:
        protocol, note = guess_protocol(dev.idVendor, dev.idProduct)
        out.append(
            {
                "kind": "usb",
                "address": f"{dev.idVendor:04x}:{dev.idProduct:04x}",
                "vid": dev.idVendor,
                "pid": dev.idProduct,
                "serial_number": None,
                "description": f"bus {dev.bus} address {dev.address}",
                "protocol": protocol,
                "note": note,
            }
        )
    return out


def probe_serial(
    port: str, bauds: tuple[int, ...] = (115200, 9600, 921600), listen_seconds: float = 0.3
) -> tuple[str, int]:
    """Listen on a port (nothing is written) and name the protocol its bytes match: (protocol, baud)."""
    from prosip.drivers.sensor_common import serial_transport
    from prosip.errors import DeviceError

    for baud in bauds:
        transport = serial_transport(port, baud)
        try:
            transport.open()
        except DeviceError:
            return "", 0
        try:
            data = bytearray()
            deadline = time.monotonic() + listen_seconds
            while time.monotonic() < deadline:
                data += transport.read(0.05)
        except DeviceError:
            return "", 0
        finally:
            transport.close()
        protocol = sniff_protocol(bytes(data))
        if protocol:
            return protocol, baud
    return "", 0


def list_devices(probe: bool = False) -> list[dict[str, Any]]:
    """Every serial port, HID device and USB device, each with a `spec` suggestion when one is known."""
    devices = _serial_ports() + _hid_devices() + _usb_devices()
    for d in devices:
        if probe and d["kind"] == "serial":
            sniffed, baud = probe_serial(d["address"])
            if sniffed:
                d["protocol"], d["baud"] = sniffed, baud
                d["note"] = (d["note"] + "; " if d["note"] else "") + f"heard {sniffed} frames at {baud} baud"
        d["spec"] = _spec(d)
    return devices


def _spec(d: dict[str, Any]) -> str:
    protocol = d.get("protocol", "")
    if not protocol:
        return ""
    if d["kind"] == "serial":
        if protocol == "hub":
            return d["address"] + (f"@{d['baud']}" if d.get("baud") else "")
        return f"{protocol}:{d['address']}" + (f"@{d['baud']}" if d.get("baud") else "")
    if protocol == "slimevr-hid":
        serial = d.get("serial_number")
        return f"slimevr-hid:{d['address']}" + (f",{serial}" if serial else "")
    if protocol == "hub":
        return f"hub-usb:{d['address']}"
    return ""


def format_device_list(devices: list[dict[str, Any]]) -> str:
    """A plain table for the terminal; an empty list says so."""
    if not devices:
        return "no serial, HID or USB devices found"
    rows = [("KIND", "ADDRESS", "VID:PID", "DESCRIPTION", "LIKELY PROTOCOL / SPEC")]
    for d in devices:
        ids = f"{d['vid']:04x}:{d['pid']:04x}" if d.get("vid") is not None and d.get("pid") is not None else "-"
        guess = d.get("spec") or d.get("protocol") or "?"
        if d.get("note"):
            guess += f"  ({d['note']})"
        rows.append((d["kind"], d.get("path") or d["address"], ids, d.get("description", ""), guess))
    widths = [max(len(str(r[i])) for r in rows) for i in range(4)]
    return "\n".join("  ".join(str(c).ljust(w) for c, w in zip(r[:4], widths, strict=True)) + "  " + r[4] for r in rows)
