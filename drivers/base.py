"""The driver interface: transports move bytes, protocols turn bytes into Samples (gpsd/pyserial style).

Any protocol runs over any transport: a `StreamDevice` pairs one `Transport` with one `Protocol`.
Sources that produce Samples without bytes (mock, replay) implement `Device` directly.
"""

from __future__ import annotations

import importlib
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any

from prosip.drivers.diagnosis import ByteWatch
from prosip.errors import DeviceError
from prosip.types import Sample

#: Largest |time| in seconds a sample may carry (317 years). Beyond ~1e16 s, t + 1/60 == t in float64
#: and a 60 Hz grid can no longer advance; well before that the grid loses its millisecond resolution.
MAX_ABS_TIME = 1e10


def time_problem(sample: Sample) -> str | None:
    """Why a sample's device or host time is unusable (non-finite or absurd), or None when it is fine."""
    for name in ("device_time", "host_time"):
        try:
            value = float(getattr(sample, name))
        except (TypeError, ValueError, OverflowError):
            return f"{name} is not a number"
        if not math.isfinite(value):
            return f"{name} is {value}"
        if abs(value) > MAX_ABS_TIME:
            return f"{name} {value:.3g} s is beyond ±{MAX_ABS_TIME:.0e} s"
    return None


class EndOfStream(DeviceError):
    """A finite source (a replay, a mock without looping) has delivered its last sample: stop, do not reopen."""


class DeviceRefused(DeviceError):
    """The device is not what the spec says (a foreign HID device): do not read it, do not retry it."""


@dataclass
class ProtocolStats:
    """Counters every protocol keeps; they appear in the daemon's `status` topic."""

    frames: int = 0  # frames that passed framing + checksum and produced samples
    checksum_errors: int = 0
    framing_errors: int = 0  # bad lengths, bad versions, undecodable frames
    bytes_skipped: int = 0  # garbage discarded while resynchronising
    rejected_values: int = 0  # checksum ok but absurd values (NaN, non-unit quaternion, out of range)

    def as_dict(self) -> dict[str, int]:
        return dict(vars(self))


class Transport(ABC):
    """A byte pipe to a device: serial port, USB bulk endpoints, HID device."""

    #: True when every read() returns exactly one device message (HID reports), False for byte streams.
    message_oriented: bool = False

    def __init__(self, address: str) -> None:
        self.address = address

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def read(self, timeout: float) -> bytes:
        """Return available bytes (or one report), b"" on timeout; raise DeviceError when the device is gone."""

    @abstractmethod
    def write(self, data: bytes) -> None: ...

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Transport:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Protocol(ABC):
    """Parses a device's bytes into Samples. Never raises on bad input: it counts and resynchronises."""

    name: str = "protocol"

    def __init__(self) -> None:
        self.stats = ProtocolStats()

    @abstractmethod
    def feed(self, data: bytes, host_time: float) -> list[Sample]:
        """Consume bytes (or one HID report) that arrived at host_time; return complete samples."""

    def start(self, transport: Transport) -> None:  # noqa: B027 - optional hook
        """Optional start-up exchange (configure output, rate, baud); default: nothing to do."""


class Device(ABC):
    """Anything that yields Samples: the daemon only sees this."""

    name: str = "device"

    @abstractmethod
    def open(self) -> None: ...

    @abstractmethod
    def read(self, timeout: float) -> list[Sample]:
        """Samples that arrived within `timeout` seconds (maybe none); DeviceError when the device is gone."""

    @abstractmethod
    def close(self) -> None: ...

    def status(self) -> dict[str, Any]:
        return {"name": self.name}

    def diagnose(self, now: float) -> str | None:
        """A one-line warning about the input when something is wrong with it (wrong baud or protocol,
        an unusable output configuration), None otherwise; the reader thread logs it."""
        return None

    def __enter__(self) -> Device:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class StreamDevice(Device):
    """A protocol over a transport."""

    transport: Transport
    protocol: Protocol
    name: str = ""
    _open: bool = field(default=False, init=False)
    watch: ByteWatch = field(default_factory=ByteWatch, init=False, repr=False)

    def __post_init__(self) -> None:
        if not self.name:
            self.name = f"{self.protocol.name}:{self.transport.address}"

    def open(self) -> None:
        self.transport.open()
        self._open = True
        self.protocol.start(self.transport)

    def read(self, timeout: float) -> list[Sample]:
        data = self.transport.read(timeout)
        return self._feed(data) if data else []

    def _feed(self, data: bytes) -> list[Sample]:
        """Parse what arrived now, and let the byte watch see it (bytes that never make a frame are diagnosed)."""
        import time

        now = time.monotonic()
        samples = self.protocol.feed(data, now)
        self.watch.saw(data, self.protocol.stats.frames, now)
        return samples

    def close(self) -> None:
        if self._open:
            self.transport.close()
            self._open = False

    def diagnose(self, now: float) -> str | None:
        """Bytes but no valid frame for a second: what they look like and the spec that would read them
        (prosip.drivers.diagnosis); else what the protocol itself has to say (e.g. unusable outputs)."""
        message = self.watch.diagnose(self, now)
        if message is None:
            extra = getattr(self.protocol, "diagnosis", None)
            message = extra() if callable(extra) else None
        return message

    def status(self) -> dict[str, Any]:
        """Name, the protocol's counters, a diagnosed problem, and what the protocol adds (`status_extra`)."""
        info = {"name": self.name, **self.protocol.stats.as_dict()}
        if self.watch.message:
            info["problem"] = self.watch.message
        extra = getattr(self.protocol, "status_extra", None)
        if callable(extra):
            info.update(extra())
        return info


# --- device specs ---------------------------------------------------------------------------------
# A spec names protocol, transport and address: "witmotion:/dev/ttyUSB3@115200", "xsens:/dev/ttyUSB0",
# "slimevr-hid:1209:7690", "hub-usb:1209:0001", "mock", "mock:CLIP.bvh", "replay:FILE". A bare
# serial path means the prosip hub protocol over serial. Factories are imported lazily so that a
# missing optional library only matters for the device that needs it.
DEVICE_FACTORIES: dict[str, str] = {
    "hub": "prosip.drivers.hub:open_hub_serial",
    "hub-usb": "prosip.drivers.hub:open_hub_usb",
    "mock": "prosip.drivers.mock:open_mock",
    "replay": "prosip.drivers.replay:open_replay",
    "witmotion": "prosip.drivers.witmotion:open_witmotion",
    "xsens": "prosip.drivers.xsens:open_xsens",
    "bno08x": "prosip.drivers.bno08x:open_bno08x",
    "slimevr-hid": "prosip.drivers.slimevr:open_slimevr_hid",
    "slimevr-udp": "prosip.drivers.slimevr_udp:open_slimevr_udp",
}


def split_spec(spec: str) -> tuple[str, str]:
    """'witmotion:/dev/ttyUSB3@115200' -> ('witmotion', '/dev/ttyUSB3@115200'); '/dev/ttyUSB0' -> ('hub', …)."""
    spec = spec.strip()
    if not spec:
        raise DeviceError("empty device spec")
    if spec.startswith(("/", ".")) or spec.upper().startswith("COM"):
        return "hub", spec
    scheme, _, rest = spec.partition(":")
    if scheme not in DEVICE_FACTORIES:
        known = ", ".join(sorted(DEVICE_FACTORIES))
        raise DeviceError(f"device spec {spec!r}: unknown protocol {scheme!r} (known: {known}, or a serial path)")
    return scheme, rest


def open_device(spec: str, **options: Any) -> Device:
    """Build (not yet open) the Device a spec names. Options pass through to the factory."""
    scheme, address = split_spec(spec)
    module_name, _, func_name = DEVICE_FACTORIES[scheme].partition(":")
    try:
        factory = getattr(importlib.import_module(module_name), func_name)
    except ImportError as exc:
        raise DeviceError(f"device spec {spec!r}: driver unavailable ({exc})") from None
    try:
        return factory(address, **options)
    except (TypeError, ValueError) as exc:  # an unknown option, or one of the wrong type or range
        text = " ".join(str(exc).split())[:200]
        raise DeviceError(f"device spec {spec!r}: bad option ({text})") from None
