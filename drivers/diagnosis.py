"""Say what is wrong with a byte stream that never makes a valid frame (wrong port, baud or protocol).

A byte device given the wrong protocol or baud rate delivers bytes that never pass framing and
checksum: the parser counts and discards them, and nothing else happens. `ByteWatch` watches that from
the stream device: once bytes have kept arriving for `after` seconds (default 1 s) without one valid
frame, it names what was expected, what the bytes look like — the probe `prosipd --list-devices
--probe` uses (`prosip.drivers.discovery.sniff_protocol`: which protocol's frames they hold), on a
serial port also the same probe at the other usual baud rates — and the spec that would fix it. The
line is given again every `repeat` seconds while the problem lasts, and forgotten once a frame passes.
"""

from __future__ import annotations

import contextlib
import time
from typing import Any

#: Bytes kept for the sniff: enough for several frames of every protocol at any rate.
KEEP_BYTES = 4096
#: Baud rates tried when the bytes match nothing at the configured rate (the usual factory defaults).
PROBE_BAUDS = (115200, 9600, 921600, 230400, 460800)


def spec_for(protocol: str, port: str, baud: int | None) -> str:
    """The device spec that reads `port` with `protocol` (the hub protocol is a bare path)."""
    at = f"@{baud}" if baud else ""
    return f"{port}{at}" if protocol == "hub" else f"{protocol}:{port}{at}"


def describe_bytes(data: bytes, limit: int = 12) -> str:
    return " ".join(f"{b:02x}" for b in data[:limit]) + (" …" if len(data) > limit else "")


class ByteWatch:
    """Per stream device: bytes seen since the last valid frame, and when the problem was last told."""

    def __init__(self, after: float = 1.0, repeat: float = 30.0) -> None:
        self.after = after
        self.repeat = repeat
        self.frames_seen = 0
        self.since: float | None = None  # first byte after the last valid frame
        self.bytes = 0
        self.kept = bytearray()
        self.told_at: float | None = None
        self.message: str | None = None  # the current diagnosis, also shown in the status

    def saw(self, data: bytes, frames: int, now: float) -> None:
        """Bytes arrived; `frames` is the protocol's count of valid frames after parsing them."""
        if frames != self.frames_seen:
            self.frames_seen = frames
            self.since, self.bytes, self.told_at, self.message = None, 0, None, None
            self.kept.clear()
            return
        if not data:
            return
        if self.since is None:
            self.since = now
        self.bytes += len(data)
        room = KEEP_BYTES - len(self.kept)
        if room > 0:
            self.kept += data[:room]

    def due(self, now: float) -> bool:
        if self.since is None or now - self.since < self.after:
            return False
        return self.told_at is None or now - self.told_at >= self.repeat

    def diagnose(self, device: Any, now: float | None = None) -> str | None:
        """The line to log now (None: nothing new to say). May briefly re-probe a serial port."""
        now = time.monotonic() if now is None else now
        if not self.due(now):
            return None
        self.told_at = now
        self.message = self._explain(device, now)
        return self.message

    def _explain(self, device: Any, now: float) -> str:
        from prosip.drivers.discovery import sniff_protocol

        protocol = device.protocol.name
        transport = device.transport
        port = getattr(transport, "port_name", transport.address)
        baud = getattr(transport, "baudrate", None)
        at = f" at {baud} baud" if baud else ""
        head = (f"{device.name}: {self.bytes} bytes in {now - self.since:.1f} s{at} and not one valid {protocol} "
                f"frame")
        sniffed = sniff_protocol(bytes(self.kept))
        if sniffed and sniffed != protocol:
            return (f"{head}; the bytes are {sniffed} frames — give the device as {spec_for(sniffed, port, baud)}")
        if baud and isinstance(port, str) and port.startswith("/"):
            found, other = self._probe_other_bauds(transport, port, baud)
            if found:
                return (f"{head}; at {other} baud they are {found} frames — give the device as "
                        f"{spec_for(found, port, other)}")
        auto = ", or @auto for WitMotion" if protocol == "witmotion" else ""
        return (f"{head}; the bytes ({describe_bytes(bytes(self.kept))}) match no known protocol — check the port "
                f"and the baud rate (@BAUD after the port{auto}; `prosipd --list-devices --probe` listens to every "
                "port)")

    @staticmethod
    def _probe_other_bauds(transport: Any, port: str, baud: int) -> tuple[str, int]:
        """Close the port, listen at the other usual rates (nothing is written), reopen it as it was."""
        from prosip.drivers.discovery import probe_serial
        from prosip.errors import DeviceError

        bauds = tuple(b for b in PROBE_BAUDS if b != baud)
        transport.close()
        try:
            found, other = probe_serial(port, bauds=bauds, listen_seconds=0.15)
        finally:
            with contextlib.suppress(DeviceError):  # the next read reports a vanished port as usual
                transport.open()
        return found, other
