"""SlimeVR Wi-Fi trackers over UDP: prosipd plays the SlimeVR server the trackers look for (port 6969).

ESP8266/ESP32 trackers running SlimeVR-Tracker-ESP broadcast a handshake until a server answers, then
stream rotation and acceleration packets to the server's address and expect keep-alive traffic back.
This module is the server side: it answers handshakes, sends heartbeats and pings, keeps one state per
tracker (keyed by the MAC address of its handshake), orders packets by their packet number (duplicates
and late packets are dropped and counted, as the SlimeVR server does), notices reboots, and turns the
trackers' packets into `prosip.types.Sample`s. The byte layout, with test vectors, is in docs/SENSORS.md
("SlimeVR Wi-Fi trackers"); the facts come from SlimeVR-Server's UDP parser and SlimeVR-Tracker-ESP's
network code (see the notes there for what is assumed).

One UDP socket serves every `slimevr-udp` device on the same address: `--device slimevr-udp` streams
all trackers, `--device head=slimevr-udp:MAC` only one, and six such devices share one socket.

Frames and sign conventions:
* Orientation: the tracker's fusion frame, z up (gravity), heading arbitrary per tracker (6-axis fusion
  or an unaligned magnetometer): raw tracker quaternion (x, y, z, w on the wire) -> w-first R_IS; the
  SlimeVR server's extra −90° about x (its y-up AXES_OFFSET) is NOT applied. Every tracker has its own
  world heading, so the device says `independent_headings` and the calibration solves one per tracker.
* Acceleration: the firmware sends *linear* acceleration (gravity removed) in the tracker's sensor
  frame; gravity is restored from the quaternion (f_S = a_S + R_ISᵀ·(0, 0, g)) so the Sample carries
  specific force like every other IMU (AccFrame.SENSOR, acc_includes_gravity=True).
* Clock: none on the wire; samples are stamped with their host arrival time (strictly increasing per
  sensor) and aligned by the assembler.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import re
import select
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from prosip.drivers.base import Device
from prosip.drivers.sensor_common import implausible, reject_unknown_options, resolve_site
from prosip.errors import DeviceError
from prosip.skeleton import GRAVITY_M, SENSOR_SITES
from prosip.types import AccFrame, Sample

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 6969
SCHEME = "slimevr-udp"

# --- packet types (big-endian i32 at the start of every packet) -----------------------------------
HEARTBEAT = 0  # tracker -> server keep-alive (and its answer to the server heartbeat)
ROTATION = 1  # legacy rotation of sensor 0, tracker -> server
SERVER_HEARTBEAT = 1  # server -> tracker keep-alive (SlimeVR-Tracker-ESP: PACKET_RECEIVE_HEARTBEAT)
HANDSHAKE = 3
ACCEL = 4
PING_PONG = 10
SENSOR_INFO = 15
ROTATION_DATA = 17
ROTATION_AND_ACCELERATION = 23
BUNDLE = 100
BUNDLE_COMPACT = 101
#: Known tracker packets prosip has no use for: counted as `ignored`, not as errors (gyro, magnetometer,
#: raw calibration data, config, serial text, battery, tap, error, rotation 2, magnetometer accuracy,
#: signal strength, temperature, user action, feature flags, config acknowledgements, flex data,
#: protocol change).
IGNORED_TYPES = frozenset({2, 5, 6, 7, 8, 9, 11, 12, 13, 14, 16, 18, 19, 20, 21, 22, 24, 25, 26, 200})

DATA_NORMAL, DATA_CORRECTION = 1, 2
SENSOR_STATUS = {0: "offline", 1: "ok", 2: "error"}
#: The server's handshake answer: packet type 3 as one byte, then the greeting (trackers check "Hey OVR =D").
HANDSHAKE_REPLY = b"\x03Hey OVR =D 5"
Q15 = 1.0 / 32768.0
Q7 = 1.0 / 128.0
GRAVITY = float(np.linalg.norm(GRAVITY_M))  # the magnitude the calibration removes again
#: Trackers kept per server: a bound on memory against a flood of handshakes with made-up MACs.
MAX_TRACKERS = 64

#: Names for the handshake's numbers (SlimeVR-Tracker-ESP `src/consts.h`, from memory: unknown numbers
#: are shown as numbers, and every listing shows the number too).
BOARD_NAMES = {0: "unknown", 1: "SlimeVR legacy", 2: "SlimeVR dev", 3: "NodeMCU", 4: "custom", 5: "WROOM32",
               6: "Wemos D1 mini", 7: "TTGO T-Base", 8: "ESP-01", 9: "SlimeVR", 10: "Lolin C3 mini",
               11: "Beetle32C3", 12: "ESP32-C3 DevKitM-1", 13: "owoTrack", 14: "Wrangler", 15: "Mocopi",
               16: "Wemos WROOM-02", 17: "XIAO ESP32C3", 18: "Haritora", 19: "ESP32-C6 DevKitC-1"}  # fmt: skip
IMU_NAMES = {0: "unknown", 1: "MPU9250", 2: "MPU6500", 3: "BNO080", 4: "BNO085", 5: "BNO055", 6: "MPU6050",
             7: "BNO086", 8: "BMI160", 9: "ICM20948", 10: "ICM42688", 11: "BMI270", 12: "LSM6DS3TR-C",
             13: "LSM6DSV", 14: "LSM6DSO", 15: "LSM6DSR", 16: "ICM45686", 17: "ICM45605"}  # fmt: skip
MCU_NAMES = {0: "unknown", 1: "ESP8266", 2: "ESP32", 3: "owoTrack Android", 4: "Wrangler", 5: "owoTrack iOS",
             6: "ESP32-C3", 7: "Mocopi", 8: "Haritora"}  # fmt: skip


def type_name(table: dict[int, str], number: int) -> str:
    return f"{table.get(number, 'unknown')} ({number})"


class MalformedPacket(ValueError):
    """A datagram that does not parse: counted and ignored, never raised out of the server."""


# --- wire format ------------------------------------------------------------------------------------
_HEAD = struct.Struct(">iQ")  # packet type, packet number


def split_datagram(data: bytes) -> tuple[int, int, list[tuple[int, bytes]]]:
    """A tracker datagram -> (type, packet number, [(packet type, payload), …]); bundles are unpacked."""
    if len(data) < _HEAD.size:
        raise MalformedPacket(f"{len(data)}-byte datagram is shorter than a packet header")
    kind, number = _HEAD.unpack_from(data)
    body = data[_HEAD.size :]
    if kind == BUNDLE:
        inner, i = [], 0
        while i < len(body):
            if len(body) - i < 2:
                raise MalformedPacket("bundle: truncated length")
            (length,) = struct.unpack_from(">H", body, i)
            if length < 4 or i + 2 + length > len(body):
                raise MalformedPacket(f"bundle: inner packet length {length} does not fit")
            (inner_kind,) = struct.unpack_from(">i", body, i + 2)
            inner.append((inner_kind, body[i + 6 : i + 2 + length]))
            i += 2 + length
        return kind, number, inner
    if kind == BUNDLE_COMPACT:
        inner, i = [], 0
        while i < len(body):
            length = body[i]
            if length < 1 or i + 1 + length > len(body):
                raise MalformedPacket(f"compact bundle: inner packet length {length} does not fit")
            inner.append((body[i + 1], body[i + 2 : i + 1 + length]))
            i += 1 + length
        return kind, number, inner
    return kind, number, [(kind, body)]


@dataclass(frozen=True)
class Handshake:
    board: int = 0
    imu: int = 0
    mcu: int = 0
    firmware_build: int = 0
    firmware: str = ""
    mac: str | None = None  # "aa:bb:cc:dd:ee:ff"


def decode_handshake(payload: bytes) -> Handshake:
    """Handshake payload (after type and packet number). Old firmware sends fewer fields: all are optional."""
    ints = []
    i = 0
    while len(ints) < 7 and len(payload) - i >= 4:
        ints.append(struct.unpack_from(">i", payload, i)[0])
        i += 4
    ints += [0] * (7 - len(ints))
    board, imu, mcu, _, _, _, build = ints
    firmware, mac = "", None
    if i < len(payload):
        n = payload[i]
        if i + 1 + n > len(payload):
            raise MalformedPacket("handshake: firmware string runs past the end")
        firmware = payload[i + 1 : i + 1 + n].decode("ascii", errors="replace")
        i += 1 + n
        if len(payload) - i >= 6:
            mac = payload[i : i + 6].hex(":")
    return Handshake(board, imu, mcu, build, firmware, mac)


def _need(payload: bytes, n: int, what: str) -> None:
    if len(payload) < n:
        raise MalformedPacket(f"{what}: {len(payload)} bytes, need {n}")


def _wxyz(x: float, y: float, z: float, w: float) -> np.ndarray:
    return np.array([w, x, y, z], dtype=np.float64)


def decode_rotation_data(payload: bytes) -> tuple[int, int, np.ndarray, int]:
    """ROTATION_DATA (17): sensor id, data type, quaternion (w-first), calibration accuracy."""
    _need(payload, 18, "rotation data")
    sensor, data_type = payload[0], payload[1]
    x, y, z, w = struct.unpack_from(">4f", payload, 2)
    return sensor, data_type, _wxyz(x, y, z, w), payload[18] if len(payload) > 18 else 0


def decode_accel(payload: bytes) -> tuple[int, np.ndarray]:
    """ACCEL (4): linear acceleration x, y, z in m/s², then (newer firmware) the sensor id."""
    _need(payload, 12, "acceleration")
    acc = np.array(struct.unpack_from(">3f", payload), dtype=np.float64)
    return (payload[12] if len(payload) > 12 else 0), acc


def decode_rotation_and_acceleration(payload: bytes) -> tuple[int, np.ndarray, np.ndarray]:
    """ROTATION_AND_ACCELERATION (23): sensor id, Q15 quaternion x, y, z, w, Q7 acceleration (m/s²)."""
    _need(payload, 15, "rotation and acceleration")
    x, y, z, w, ax, ay, az = struct.unpack_from(">7h", payload, 1)
    return payload[0], _wxyz(x, y, z, w) * Q15, np.array([ax, ay, az], dtype=np.float64) * Q7


def decode_legacy_rotation(payload: bytes) -> np.ndarray:
    """ROTATION (1), sensor 0 only: quaternion x, y, z, w as float32."""
    _need(payload, 16, "rotation")
    return _wxyz(*struct.unpack_from(">4f", payload))


def decode_sensor_info(payload: bytes) -> tuple[int, int, int | None]:
    """SENSOR_INFO (15): sensor id, sensor status, IMU type (further optional fields are not used)."""
    _need(payload, 2, "sensor info")
    return payload[0], payload[1], (payload[2] if len(payload) > 2 else None)


def server_packet(kind: int, number: int, payload: bytes = b"") -> bytes:
    """A server -> tracker packet: i32 type, u64 packet number, payload."""
    return _HEAD.pack(kind, number) + payload


def restore_gravity(quat_wxyz: np.ndarray, linear_acc: np.ndarray) -> np.ndarray:
    """Specific force in the sensor frame from linear acceleration: a + R_ISᵀ·(0, 0, g) (tracker frame is z up)."""
    w, x, y, z = quat_wxyz
    up_in_sensor = np.array([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)])
    return linear_acc + GRAVITY * up_in_sensor


# --- addresses --------------------------------------------------------------------------------------
_HEX2 = re.compile(r"[0-9a-fA-F]{2}")
_HOST_PORT = re.compile(r"^(?:\[(?P<v6>[^\]]+)\]|(?P<host>[^:\[\]]*))(?::(?P<port>\d*))?$")


def normalise_mac(text: str) -> str | None:
    """'AA:BB:CC:DD:EE:FF', 'aa-bb-…' or 'aabbccddeeff' -> 'aa:bb:cc:dd:ee:ff'; None when it is no MAC."""
    t = text.strip().lower().replace("-", ":")
    parts = t.split(":") if ":" in t else [t[i : i + 2] for i in range(0, len(t), 2)] if len(t) == 12 else []
    if len(parts) == 6 and all(_HEX2.fullmatch(p) for p in parts):
        return ":".join(parts)
    return None


def tracker_key(text: str, what: str) -> str:
    """'MAC', 'MAC/1' or 'slimevr-udp:MAC[/N]' -> 'aa:bb:cc:dd:ee:ff' (sensor 0) or 'aa:…:ff/1'."""
    t = text.strip()
    if t.lower().startswith(SCHEME + ":"):
        t = t[len(SCHEME) + 1 :]
    mac_text, sep, sensor = t.partition("/")
    mac = normalise_mac(mac_text)
    if mac is None:
        raise DeviceError(f"{what}: {text!r} is not a tracker MAC address (aa:bb:cc:dd:ee:ff[/SENSOR])")
    if sep:
        if not sensor.isdigit() or int(sensor) > 255:
            raise DeviceError(f"{what}: {text!r}: sensor index {sensor!r} is not 0..255")
        if int(sensor):
            return f"{mac}/{int(sensor)}"
    return mac


def parse_address(address: str) -> tuple[str, int, str | None]:
    """'' | 'PORT' | 'HOST[:PORT]' | 'MAC[/N]' | 'PORT:MAC' | 'HOST:PORT:MAC' -> (host, port, tracker key)."""
    what = f"{SCHEME}:{address}"
    text = address.strip()
    key = None
    parts = text.split(":")
    tail = parts[-1].partition("/")[0]
    if len(parts) >= 6 and normalise_mac(":".join(parts[-6:-1] + [tail])):
        key = tracker_key(":".join(parts[-6:]), what)
        text = ":".join(parts[:-6])
    elif normalise_mac(tail):  # one part: 12 hex digits or dash-separated
        key = tracker_key(parts[-1], what)
        text = ":".join(parts[:-1])
    host, port = DEFAULT_HOST, DEFAULT_PORT
    if text.isdigit():
        port = int(text)
    elif text:
        match = _HOST_PORT.match(text)
        if not match:
            raise DeviceError(f"{what}: expected [HOST:]PORT and/or a tracker MAC, "
                              "e.g. slimevr-udp:6969:aa:bb:cc:dd:ee:ff")
        host = match.group("v6") or match.group("host") or DEFAULT_HOST
        if match.group("port") is not None:
            if not match.group("port"):
                raise DeviceError(f"{what}: empty port")
            port = int(match.group("port"))
    if not 0 < port < 65536:
        raise DeviceError(f"{what}: port {port} is not 1..65535")
    return host, port, key


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_bind_allowed(host: str, port: int, allow_remote: bool, what: str) -> None:
    if not is_loopback(host) and not allow_remote:
        raise DeviceError(f"{what}: {host} is not a loopback address; listening for trackers on other "
                          "interfaces needs --allow-remote (or publisher.allow_remote = true)")


def _bind(host: str, port: int, what: str) -> socket.socket:
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)
    except socket.gaierror as exc:
        raise DeviceError(f"{what}: cannot resolve {host} ({exc.strerror})") from None
    family, _, _, _, sockaddr = infos[0]
    sock = socket.socket(family, socket.SOCK_DGRAM)
    try:
        sock.bind(sockaddr)
    except OSError as exc:
        sock.close()
        raise DeviceError(f"{what}: cannot listen on UDP {host}:{port} ({exc.strerror or exc})") from None
    sock.setblocking(False)
    return sock


# --- per-tracker state ------------------------------------------------------------------------------
@dataclass
class SensorState:
    status: int | None = None
    imu: int | None = None
    linear_acc: np.ndarray | None = None  # latest acceleration packet (None: this sensor sends none)
    last_time: float = -math.inf
    samples: int = 0


@dataclass
class TrackerState:
    key: str  # MAC address, or "ip:port" for firmware without one
    address: tuple[Any, ...]
    handshake: Handshake
    connected_at: float
    last_packet: float
    last_data: float = -math.inf
    last_number: int | None = None
    number_before_handshake: int | None = None
    handshakes: int = 1
    reboots: int = 0
    reconnects: int = 0
    duplicates: int = 0
    out_of_order: int = 0
    lost: int = 0  # gaps in the packet numbers
    corrections: int = 0  # ROTATION_DATA of data type 2 (magnetometer correction), not used
    ping_ms: float | None = None
    stale: bool = False
    sensors: dict[int, SensorState] = field(default_factory=dict)


@dataclass
class UdpStats:
    datagrams: int = 0
    packets: int = 0  # inner packets used or ignored on purpose
    malformed: int = 0
    unknown_types: int = 0
    unknown_senders: int = 0  # data from an address that never sent a handshake
    ignored: int = 0  # known packet types prosip does not use
    rejected_values: int = 0  # NaN, zero or non-unit quaternions, absurd accelerations
    refused_trackers: int = 0  # handshakes beyond MAX_TRACKERS
    send_errors: int = 0


class _Subscription:
    """What one slimevr-udp device receives: one tracker sensor (`key`) or every unclaimed one."""

    def __init__(self, key: str | None, sites: dict[str, int], maxlen: int = 4096) -> None:
        self.key = key
        self.sites = sites
        self.samples: deque[Sample] = deque(maxlen=maxlen)
        self.overflow = 0
        self.cond = threading.Condition()

    def put(self, sample: Sample) -> None:
        with self.cond:
            if len(self.samples) == self.samples.maxlen:
                self.overflow += 1
            self.samples.append(sample)
            self.cond.notify()

    def take(self, timeout: float) -> list[Sample]:
        with self.cond:
            if not self.samples and timeout > 0:
                self.cond.wait(timeout)
            out = list(self.samples)
            self.samples.clear()
        return out


class SlimeVrUdpServer:
    """The SlimeVR server role on one UDP address, shared by every device listening there."""

    def __init__(self, host: str, port: int, heartbeat_interval: float = 0.5, ping_interval: float = 1.0,
                 stale_after: float = 1.0) -> None:
        self.host, self.port = host, port
        self.label = f"{SCHEME}:{host}:{port}"
        self.heartbeat_interval = heartbeat_interval
        self.ping_interval = ping_interval
        self.stale_after = stale_after
        self.stats = UdpStats()
        self.trackers: dict[str, TrackerState] = {}
        self.error: str | None = None
        self._by_address: dict[tuple[Any, ...], str] = {}
        self._subs: list[_Subscription] = []
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self._number = 0
        self._pings: dict[str, tuple[int, float]] = {}
        self.users = 0

    # --- life cycle ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._sock = _bind(self.host, self.port, self.label)
        self._thread = threading.Thread(target=self._run, name=f"slimevr-udp {self.port}", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def subscribe(self, key: str | None, sites: dict[str, int]) -> _Subscription:
        with self._lock:
            for sub in self._subs:
                if sub.key == key:
                    which = f"tracker {key}" if key else "every tracker"
                    raise DeviceError(f"{self.label}: {which} is already taken by another --device on this port")
            sub = _Subscription(key, sites)
            self._subs.append(sub)
            return sub

    def unsubscribe(self, sub: _Subscription) -> None:
        with self._lock:
            if sub in self._subs:
                self._subs.remove(sub)

    # --- the receive loop ---------------------------------------------------------------------------
    def _run(self) -> None:
        sock = self._sock
        assert sock is not None
        next_heartbeat = next_ping = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_heartbeat:
                self._keepalive(now, ping=now >= next_ping)
                if now >= next_ping:
                    next_ping = now + self.ping_interval
                next_heartbeat = now + self.heartbeat_interval
            try:
                readable, _, _ = select.select([sock], [], [], max(0.0, min(0.05, next_heartbeat - now)))
            except (OSError, ValueError):
                break  # closed underneath us (stop)
            if not readable:
                continue
            for _ in range(512):  # drain what is queued, then look at the clock again
                try:
                    data, addr = sock.recvfrom(4096)
                except BlockingIOError:
                    break
                except (ConnectionRefusedError, ConnectionResetError):
                    continue  # ICMP "port unreachable" from a tracker that went away: nothing to do
                except OSError as exc:
                    if not self._stop.is_set():
                        self.error = f"{self.label}: receive failed ({exc.strerror or exc})"
                        log.error("%s", self.error)
                    return
                self._handle(data, addr, time.monotonic())

    def _send(self, data: bytes, addr: tuple[Any, ...]) -> None:
        try:
            if self._sock is not None:
                self._sock.sendto(data, addr)
        except OSError:
            self.stats.send_errors += 1

    def _next_number(self) -> int:
        self._number += 1
        return self._number

    def _keepalive(self, now: float, ping: bool) -> None:
        with self._lock:
            for tracker in self.trackers.values():
                if now - tracker.last_packet > 30.0:
                    continue  # long gone: it will handshake again when it comes back
                self._send(server_packet(SERVER_HEARTBEAT, self._next_number()), tracker.address)
                if ping:
                    ping_id = self._next_number() & 0x7FFFFFFF
                    self._pings[tracker.key] = (ping_id, now)
                    self._send(server_packet(PING_PONG, self._next_number(), struct.pack(">i", ping_id)),
                               tracker.address)
                self._check_stale(tracker, now)

    def _check_stale(self, tracker: TrackerState, now: float) -> None:
        quiet = now - max(tracker.last_data, tracker.connected_at)
        if quiet > self.stale_after and not tracker.stale:
            tracker.stale = True
            log.warning("%s: tracker %s (%s) sent no data for %.1f s: stale", self.label, tracker.key,
                        self.site_label(tracker.key), quiet)

    # --- one datagram -------------------------------------------------------------------------------
    def _handle(self, data: bytes, addr: tuple[Any, ...], now: float) -> None:
        with self._lock:
            self.stats.datagrams += 1
            try:
                kind, number, packets = split_datagram(data)
                if kind == HANDSHAKE:
                    self._handshake(decode_handshake(packets[0][1]), addr, now)
                    return
                key = self._by_address.get(addr)
                if key is None:
                    self.stats.unknown_senders += 1
                    return
                tracker = self.trackers[key]
                tracker.last_packet = now
                if kind == PING_PONG:  # our own ping echoed: it carries our packet number, not the tracker's
                    self._pong(tracker, packets[0][1], now)
                    return
                if not self._in_order(tracker, number):
                    return
                updates: dict[int, np.ndarray] = {}
                for inner_kind, payload in packets:
                    self._packet(tracker, inner_kind, payload, updates)
                for sensor, quat in updates.items():
                    self._emit(tracker, sensor, quat, now)
            except MalformedPacket as exc:
                self.stats.malformed += 1
                log.debug("%s: malformed datagram from %s: %s", self.label, addr, exc)
            except Exception:  # noqa: BLE001 - a bad packet must never stop the server
                self.stats.malformed += 1
                log.debug("%s: datagram from %s failed", self.label, addr, exc_info=True)

    def _handshake(self, hs: Handshake, addr: tuple[Any, ...], now: float) -> None:
        key = hs.mac or f"{addr[0]}:{addr[1]}"
        tracker = self.trackers.get(key)
        if tracker is None and len(self.trackers) >= MAX_TRACKERS:
            self.stats.refused_trackers += 1
            return
        self._send(HANDSHAKE_REPLY, addr)
        if tracker is None:
            tracker = TrackerState(key=key, address=addr, handshake=hs, connected_at=now, last_packet=now)
            self.trackers[key] = tracker
            log.info("%s: tracker %s connected from %s (board %s, IMU %s, firmware %s) -> %s", self.label, key,
                     addr[0], type_name(BOARD_NAMES, hs.board), type_name(IMU_NAMES, hs.imu), hs.firmware or "?",
                     self.site_label(key))
        else:
            # A handshake from a known tracker: it rebooted or lost the connection. Which one shows in its
            # next packet numbers (a reboot restarts them); until then, accept whatever comes next.
            if tracker.last_number is not None:
                tracker.number_before_handshake = tracker.last_number
            tracker.last_number = None
            tracker.handshakes += 1
            tracker.handshake = hs
            tracker.last_packet = now
            tracker.connected_at = now
            if tracker.address != addr:
                self._by_address.pop(tracker.address, None)
                tracker.address = addr
        self._by_address[addr] = key

    def _in_order(self, tracker: TrackerState, number: int) -> bool:
        """SlimeVR's rule: packet number 0 is always taken, otherwise it must exceed the last one."""
        last = tracker.last_number
        if last is None:
            before = tracker.number_before_handshake
            if before is not None:
                tracker.number_before_handshake = None
                if number < before:
                    tracker.reboots += 1
                    log.warning("%s: tracker %s (%s) rebooted: its heading was reset, recalibrate (T-pose) "
                                "for correct poses", self.label, tracker.key, self.site_label(tracker.key))
                else:
                    tracker.reconnects += 1
                    log.info("%s: tracker %s (%s) reconnected", self.label, tracker.key,
                             self.site_label(tracker.key))
            tracker.last_number = number
            return True
        if number == 0:
            return True
        if number == last:
            tracker.duplicates += 1
            return False
        if number < last:
            tracker.out_of_order += 1
            return False
        tracker.lost += number - last - 1
        tracker.last_number = number
        return True

    def _pong(self, tracker: TrackerState, payload: bytes, now: float) -> None:
        if len(payload) >= 4:
            (ping_id,) = struct.unpack_from(">i", payload)
            sent = self._pings.get(tracker.key)
            if sent and sent[0] == ping_id:
                tracker.ping_ms = round((now - sent[1]) * 1e3, 3)
        self.stats.packets += 1

    def _sensor(self, tracker: TrackerState, sensor: int) -> SensorState:
        state = tracker.sensors.get(sensor)
        if state is None:
            state = tracker.sensors[sensor] = SensorState()
        return state

    def _packet(self, tracker: TrackerState, kind: int, payload: bytes, updates: dict[int, np.ndarray]) -> None:
        if kind == ROTATION_DATA:
            sensor, data_type, quat, _accuracy = decode_rotation_data(payload)
            if data_type == DATA_NORMAL:
                updates[sensor] = quat
            else:
                tracker.corrections += 1
        elif kind == ROTATION_AND_ACCELERATION:
            sensor, quat, acc = decode_rotation_and_acceleration(payload)
            self._sensor(tracker, sensor).linear_acc = acc
            updates[sensor] = quat
        elif kind == ACCEL:
            sensor, acc = decode_accel(payload)
            self._sensor(tracker, sensor).linear_acc = acc
        elif kind == ROTATION:
            updates[0] = decode_legacy_rotation(payload)
        elif kind == SENSOR_INFO:
            sensor, status, imu = decode_sensor_info(payload)
            state = self._sensor(tracker, sensor)
            state.status, state.imu = status, imu
            # acknowledge, as the SlimeVR server does (the firmware repeats sensor info until it is)
            self._send(server_packet(SENSOR_INFO, self._next_number(), bytes([sensor, status])), tracker.address)
        elif kind == HEARTBEAT:
            pass
        elif kind in IGNORED_TYPES:
            self.stats.ignored += 1
            return
        else:
            self.stats.unknown_types += 1
            return
        self.stats.packets += 1

    def _emit(self, tracker: TrackerState, sensor: int, quat: np.ndarray, now: float) -> None:
        state = self._sensor(tracker, sensor)
        linear = state.linear_acc if state.linear_acc is not None else np.zeros(3)
        if implausible(quat, linear) is not None:
            self.stats.rejected_values += 1
            return
        quat = quat / np.linalg.norm(quat)
        key = tracker.key if sensor == 0 else f"{tracker.key}/{sensor}"
        sub = self._route(key)
        tracker.last_data = now
        if tracker.stale:
            tracker.stale = False
            log.info("%s: tracker %s (%s) is sending again", self.label, tracker.key, self.site_label(tracker.key))
        if sub is None:
            return
        t = max(now, state.last_time + 1e-6)  # arrival time, strictly increasing per sensor
        state.last_time = t
        state.samples += 1
        sub.put(Sample(sensor_id=f"{SCHEME}:{key}", site=sub.sites.get(key), device_time=t, host_time=now,
                       quat=quat, acc=restore_gravity(quat, linear), acc_frame=AccFrame.SENSOR,
                       acc_includes_gravity=True))

    def _route(self, key: str) -> _Subscription | None:
        catch_all = None
        for sub in self._subs:
            if sub.key == key:
                return sub
            if sub.key is None:
                catch_all = sub
        return catch_all

    # --- reporting ----------------------------------------------------------------------------------
    def site_of(self, key: str) -> int | None:
        for sub in self._subs:
            if key in sub.sites:
                return sub.sites[key]
        return None

    def site_label(self, key: str) -> str:
        site = self.site_of(key)
        return SENSOR_SITES[site] if site is not None else "no site mapped"

    def tracker_status(self, keys: set[str] | None = None) -> dict[str, Any]:
        now = time.monotonic()
        with self._lock:
            out = {}
            for tracker in self.trackers.values():
                if keys is not None and not any(k.partition("/")[0] == tracker.key for k in keys):
                    continue
                self._check_stale(tracker, now)
                hs = tracker.handshake
                site = self.site_of(tracker.key)
                out[tracker.key] = {
                    "site": SENSOR_SITES[site] if site is not None else None,
                    "address": f"{tracker.address[0]}:{tracker.address[1]}",
                    "board": type_name(BOARD_NAMES, hs.board), "imu": type_name(IMU_NAMES, hs.imu),
                    "mcu": type_name(MCU_NAMES, hs.mcu), "firmware": hs.firmware, "firmware_build": hs.firmware_build,
                    "stale": tracker.stale,
                    "quiet_s": round(now - max(tracker.last_data, tracker.connected_at), 3),
                    "handshakes": tracker.handshakes, "reboots": tracker.reboots, "reconnects": tracker.reconnects,
                    "lost": tracker.lost, "duplicates": tracker.duplicates, "out_of_order": tracker.out_of_order,
                    "ping_ms": tracker.ping_ms,
                    "sensors": {
                        str(sid): {"status": SENSOR_STATUS.get(s.status, s.status) if s.status is not None else None,
                                   "imu": type_name(IMU_NAMES, s.imu) if s.imu is not None else None,
                                   "acceleration": s.linear_acc is not None, "samples": s.samples}
                        for sid, s in sorted(tracker.sensors.items())
                    },
                }  # fmt: skip
            return out


_SERVERS: dict[tuple[str, int], SlimeVrUdpServer] = {}
_SERVERS_LOCK = threading.Lock()


def _acquire(host: str, port: int, settings: dict[str, float]) -> SlimeVrUdpServer:
    with _SERVERS_LOCK:
        server = _SERVERS.get((host, port))
        if server is None:
            server = SlimeVrUdpServer(host, port, **settings)
            server.start()  # DeviceError when the port is taken
            _SERVERS[(host, port)] = server
        server.users += 1
        return server


def _release(server: SlimeVrUdpServer) -> None:
    with _SERVERS_LOCK:
        server.users -= 1
        if server.users <= 0:
            _SERVERS.pop((server.host, server.port), None)
            server.stop()


# --- the device ---------------------------------------------------------------------------------------
class SlimeVrUdpDevice(Device):
    """Samples of every tracker on an address (`key` None) or of one tracker sensor."""

    #: Every tracker fuses its own orientation with its own heading: no shared world frame.
    independent_headings = True

    def __init__(self, host: str, port: int, key: str | None, sites: dict[str, int],
                 settings: dict[str, float], name: str) -> None:
        self.host, self.port, self.key = host, port, key
        self.sites = sites
        self.settings = settings
        self.name = name
        self._server: SlimeVrUdpServer | None = None
        self._sub: _Subscription | None = None

    def open(self) -> None:
        if self._server is not None:
            return
        server = _acquire(self.host, self.port, self.settings)
        try:
            self._sub = server.subscribe(self.key, self.sites)
        except DeviceError:
            _release(server)
            raise
        self._server = server
        if not is_loopback(self.host):
            log.warning("%s: listening for SlimeVR trackers on %s (not loopback)", self.name, self.host)

    def read(self, timeout: float) -> list[Sample]:
        if self._server is None or self._sub is None:
            raise DeviceError(f"{self.name}: not open")
        if self._server.error:
            raise DeviceError(self._server.error)
        return self._sub.take(timeout)

    def close(self) -> None:
        if self._server is not None:
            if self._sub is not None:
                self._server.unsubscribe(self._sub)
            _release(self._server)
        self._server = None
        self._sub = None

    def status(self) -> dict[str, Any]:
        info: dict[str, Any] = {"name": self.name, "listening": f"{self.host}:{self.port}",
                                "world_frame": "tracker fusion frame, z up; heading arbitrary per tracker"}
        server = self._server
        if server is None:
            return info
        info.update(vars(server.stats))
        info["queue_overflow"] = self._sub.overflow if self._sub else 0
        info["trackers"] = server.tracker_status({self.key} if self.key else None)
        if self.key and self.key.partition("/")[0] not in info["trackers"]:
            site = self.sites.get(self.key)
            info["waiting_for"] = f"tracker {self.key} ({SENSOR_SITES[site] if site is not None else 'no site'})"
        return info


def parse_sites(trackers: Any, what: str) -> dict[str, int]:
    """{"aa:bb:cc:dd:ee:ff": "head", "aa:…:ff/1": 2} or "MAC=SITE,…" -> tracker key -> slot."""
    if trackers is None:
        return {}
    if isinstance(trackers, str):
        pairs = []
        for item in filter(None, (p.strip() for p in trackers.split(","))):
            key, sep, site = item.rpartition("=")
            if not sep:
                raise DeviceError(f"{what}: tracker mapping {item!r} is not MAC=SITE")
            pairs.append((key, site))
    elif isinstance(trackers, dict):
        pairs = list(trackers.items())
    else:
        raise DeviceError(f"{what}: trackers must be a mapping or 'MAC=SITE,…', got {type(trackers).__name__}")
    out: dict[str, int] = {}
    for key, site in pairs:
        slot = resolve_site(site, what)
        assert slot is not None
        out[tracker_key(str(key), what)] = slot
    return out


def open_slimevr_udp(address: str, **options: Any) -> SlimeVrUdpDevice:
    """Spec `slimevr-udp[:[HOST:]PORT][:MAC[/SENSOR]]` (default 127.0.0.1:6969; a MAC selects one tracker).

    Options: site (the body site of the one tracker a MAC selects), trackers ({MAC: site} or
    "MAC=SITE,…"), allow_remote (listen on a non-loopback address; prosipd passes --allow-remote),
    stale_after (s without data before a tracker is reported stale, default 1), heartbeat_interval (0.5 s),
    ping_interval (1 s).
    """
    what = f"{SCHEME}:{address}" if address else SCHEME
    host, port, key = parse_address(address)
    sites = parse_sites(options.pop("trackers", None), what)
    site = resolve_site(options.pop("site", None), what)
    if site is not None:
        if key is None:
            raise DeviceError(f"{what}: a site needs one tracker: give its MAC (SITE={SCHEME}:[PORT:]MAC)")
        sites[key] = site
    allow_remote = bool(options.pop("allow_remote", False))
    settings = {}
    for name, default in (("stale_after", 1.0), ("heartbeat_interval", 0.5), ("ping_interval", 1.0)):
        value = options.pop(name, default)
        if isinstance(value, bool) or not isinstance(value, int | float) or not value > 0:
            raise DeviceError(f"{what}: option {name} must be a positive number of seconds, got {value!r}")
        settings[name] = float(value)
    reject_unknown_options(what, options)
    check_bind_allowed(host, port, allow_remote, what)
    return SlimeVrUdpDevice(host, port, key, sites, settings, name=what)


# --- --list-devices -------------------------------------------------------------------------------------
def _host_prefix(host: str) -> str:
    if host == DEFAULT_HOST:
        return ""
    return f"[{host}]:" if ":" in host else f"{host}:"


def discover_trackers(host: str = DEFAULT_HOST, port: int = DEFAULT_PORT, seconds: float = 2.0,
                      allow_remote: bool = False) -> list[dict[str, Any]]:
    """Listen (nothing is sent) and return the trackers whose handshake arrived within `seconds`.

    A tracker looking for a server repeats its handshake about once a second; a tracker already
    streaming to another server is heard only as an unknown sender (counted in the last entry).
    """
    what = f"{SCHEME}:{host}:{port}"
    check_bind_allowed(host, port, allow_remote, what)
    sock = _bind(host, port, what)
    found: dict[str, dict[str, Any]] = {}
    announced: set[tuple[Any, ...]] = set()
    others: set[tuple[Any, ...]] = set()
    try:
        deadline = time.monotonic() + seconds
        while (left := deadline - time.monotonic()) > 0:
            readable, _, _ = select.select([sock], [], [], left)
            if not readable:
                continue
            try:
                data, addr = sock.recvfrom(4096)
            except (BlockingIOError, ConnectionRefusedError, ConnectionResetError):
                continue
            with contextlib.suppress(MalformedPacket):
                kind, _, packets = split_datagram(data)
                if kind == HANDSHAKE:
                    hs = decode_handshake(packets[0][1])
                    key = hs.mac or f"{addr[0]}:{addr[1]}"
                    found[key] = {"mac": hs.mac, "address": f"{addr[0]}:{addr[1]}",
                                  "board": type_name(BOARD_NAMES, hs.board), "imu": type_name(IMU_NAMES, hs.imu),
                                  "mcu": type_name(MCU_NAMES, hs.mcu), "firmware": hs.firmware,
                                  "firmware_build": hs.firmware_build,
                                  "spec": f"{SCHEME}:{_host_prefix(host)}{port}:{key}"}
                    announced.add(addr)
                    continue
            others.add(addr)
    finally:
        sock.close()
    rows = sorted(found.values(), key=lambda r: r["mac"] or r["address"])
    if others - announced:
        rows.append({"unknown_senders": len(others - announced)})
    return rows


def format_tracker_list(host: str, port: int, rows: list[dict[str, Any]], seconds: float) -> str:
    head = f"SlimeVR trackers announcing on UDP {host}:{port} ({seconds:g} s):"
    trackers = [r for r in rows if "mac" in r]
    lines = [head]
    if not trackers:
        lines.append("  none heard (trackers announce only while looking for a server; on a LAN listen on "
                     "0.0.0.0 with --allow-remote)")
    for r in trackers:
        lines.append(f"  {r['mac'] or r['address']}  {r['address']}  board {r['board']}, IMU {r['imu']}, "
                     f"MCU {r['mcu']}, firmware {r['firmware'] or '?'} (build {r['firmware_build']})  "
                     f"-> SITE={r['spec']}")
    for r in rows:
        if "unknown_senders" in r:
            lines.append(f"  {r['unknown_senders']} other sender(s) streaming without a handshake "
                         "(connected to another server?)")
    return "\n".join(lines)


def list_trackers(specs: list[str], seconds: float, allow_remote: bool = False) -> str:
    """The `--list-devices` section: listen on each slimevr-udp address of `specs` (default 127.0.0.1:6969)."""
    addresses = []
    for spec in specs:
        scheme, _, rest = spec.strip().partition(":")
        if scheme == SCHEME:
            host, port, _ = parse_address(rest)
            if (host, port) not in addresses:
                addresses.append((host, port))
    addresses = addresses or [(DEFAULT_HOST, DEFAULT_PORT)]
    out = []
    for host, port in addresses:
        try:
            rows = discover_trackers(host, port, seconds, allow_remote=allow_remote)
        except DeviceError as exc:
            out.append(f"SlimeVR trackers: {exc}")
            continue
        out.append(format_tracker_list(host, port, rows, seconds))
    return "\n".join(out)
