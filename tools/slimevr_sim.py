"""Simulated SlimeVR Wi-Fi trackers: six ESP trackers on a body, speaking SlimeVR's UDP protocol.

Written from the packet format (docs/SENSORS.md, "SlimeVR Wi-Fi trackers"), independently of prosip's
decoder: each tracker has its own UDP socket (its own source port, as separate boards have), a MAC
address, board/IMU/firmware identity, and behaves like SlimeVR-Tracker-ESP's network code — it repeats
its handshake until a server answers "Hey OVR =D", sends sensor info, answers heartbeats and echoes
pings, streams rotation + linear acceleration, and goes back to searching after 3 s without a word from
the server. The network can lose, reorder and duplicate datagrams; a tracker can reboot mid-stream
(new socket, packet numbers from 1, a new random heading).

Every tracker fuses in its own z-up world frame with its own arbitrary heading and is strapped with its
face (+z) pointing forward in the T-pose, rolled about that axis by a random angle and tilted a little:
what a per-tracker heading calibration must undo. The body stands in a T-pose for `still_seconds`,
then sways, turns and moves its arms and legs (kinematics only; accelerations are a simple body bob).

    python -m prosip.tools.slimevr_sim --port 6969            # then: prosipd --device slimevr-udp (…[sites])

Python API (tests): `TrackerSim` (a thread), `bone_rotations`, `TrackerSim.sites_toml()`.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import socket
import struct
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from prosip.errors import cli_entry
from prosip.rotations import matrix_to_quat, rot_x, rot_y, rot_z
from prosip.skeleton import NUM_SENSORS, SENSOR_SITES

GRAVITY = 9.80665
STYLES = ("bundle", "compact", "separate", "bundle", "compact", "legacy")
TRACKER_TIMEOUT = 3.0  # s without a server packet before a tracker searches again (firmware's TIMEOUT)


# --- tracker-side encoding (big-endian; i32 type, u64 packet number, payload) -------------------------
def packet(kind: int, number: int, payload: bytes = b"") -> bytes:
    return struct.pack(">iQ", kind, number) + payload


def handshake(board: int, imu: int, mcu: int, build: int, firmware: str, mac: bytes) -> bytes:
    fw = firmware.encode("ascii")
    return packet(3, 0, struct.pack(">7i", board, imu, mcu, 0, 0, 0, build) + bytes([len(fw)]) + fw + mac)


def rotation_payload(sensor: int, q_wxyz: np.ndarray, accuracy: int = 0) -> bytes:
    w, x, y, z = (float(v) for v in q_wxyz)
    return bytes([sensor, 1]) + struct.pack(">4f", x, y, z, w) + bytes([accuracy])


def accel_payload(acc: np.ndarray, sensor: int | None) -> bytes:
    body = struct.pack(">3f", *(float(v) for v in acc))
    return body if sensor is None else body + bytes([sensor])


def compact_payload(sensor: int, q_wxyz: np.ndarray, acc: np.ndarray) -> bytes:
    w, x, y, z = q_wxyz

    def q15(v: float) -> int:
        return max(-32768, min(32767, round(v * 32768)))

    def q7(v: float) -> int:
        return max(-32768, min(32767, round(v * 128)))

    return bytes([sensor]) + struct.pack(">7h", q15(x), q15(y), q15(z), q15(w), *(q7(a) for a in acc))


def bundle(number: int, inner: list[tuple[int, bytes]]) -> bytes:
    body = b"".join(struct.pack(">Hi", 4 + len(p), kind) + p for kind, p in inner)
    return packet(100, number, body)


# --- the body --------------------------------------------------------------------------------------------
def bone_rotations(t: float, still_seconds: float) -> np.ndarray:
    """(6, 3, 3) R_MB per site: the T-pose (identity) until `still_seconds`, then a slow, smooth motion."""
    out = np.broadcast_to(np.eye(3), (NUM_SENSORS, 3, 3)).copy()
    s = t - still_seconds
    if s <= 0:
        return out
    ramp = min(1.0, s / 0.5)  # ease out of the T-pose
    turn = rot_y(ramp * 0.5 * math.sin(2 * math.pi * 0.2 * s))
    arm = ramp * 0.6 * (1 - math.cos(2 * math.pi * 0.4 * s)) / 2
    leg = ramp * 0.4 * math.sin(2 * math.pi * 0.5 * s)
    out[0] = turn @ rot_z(-arm)  # left arm down (x is body-left)
    out[1] = turn @ rot_z(arm)
    out[2] = turn @ rot_x(leg)
    out[3] = turn @ rot_x(-leg)
    out[4] = turn @ rot_x(ramp * 0.2 * math.sin(2 * math.pi * 0.5 * s))
    out[5] = turn
    return out


def body_acceleration(t: float, still_seconds: float) -> np.ndarray:
    """Linear acceleration in M shared by all sensors (a 3 cm vertical bob at 1 Hz once moving)."""
    s = t - still_seconds
    if s <= 0:
        return np.zeros(3)
    omega = 2 * math.pi
    return np.array([0.0, -0.03 * omega * omega * math.sin(omega * s), 0.0])


def world_to_model(heading: float) -> np.ndarray:
    """R_IM (columns: M's left, up, forward in the tracker's z-up world I, rotated by its heading)."""
    left = np.array([math.cos(heading), math.sin(heading), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    return np.stack([left, up, np.cross(left, up)], axis=1)


@dataclass
class SimTracker:
    index: int
    site: int
    mac: bytes
    style: str
    heading: float  # radians: its world frame's arbitrary heading
    r_bs: np.ndarray  # (3, 3) mounting: sensor axes in bone terms
    board: int = 9
    imu: int = 4
    mcu: int = 2
    firmware: str = "0.5.3"
    build: int = 17
    sock: socket.socket | None = None
    number: int = 0
    connected: bool = False
    last_server: float = 0.0
    handshake_due: float = 0.0
    reboot_at: float | None = None
    reboots: int = 0
    sent: int = 0
    dropped: int = 0
    reordered: int = 0
    duplicated: int = 0
    pings: int = 0
    heartbeats: int = 0
    handshakes_sent: int = 0
    paused_until: float = 0.0
    held: bytes | None = None
    rng: np.random.Generator = field(default_factory=np.random.default_rng)

    @property
    def mac_text(self) -> str:
        return self.mac.hex(":")

    def r_is(self, r_mb: np.ndarray) -> np.ndarray:
        return world_to_model(self.heading) @ r_mb @ self.r_bs


class TrackerSim(threading.Thread):
    """`count` trackers streaming to host:port at `rate_hz` until `stop()`."""

    def __init__(self, port: int, host: str = "127.0.0.1", count: int = NUM_SENSORS, rate_hz: float = 100.0,
                 still_seconds: float = 2.0, loss: float = 0.0, reorder: float = 0.0, duplicate: float = 0.0,
                 reboot: dict[int, float] | None = None, seed: int = 0, face_up: tuple[int, ...] = (),
                 handshake_interval: float = 0.2, styles: tuple[str, ...] = STYLES,
                 tracker_timeout: float = TRACKER_TIMEOUT) -> None:
        super().__init__(name="slimevr-sim", daemon=True)
        self.server = (host, port)
        self.rate_hz = rate_hz
        self.still_seconds = still_seconds
        self.loss, self.reorder, self.duplicate = loss, reorder, duplicate
        self.handshake_interval = handshake_interval
        self.tracker_timeout = tracker_timeout
        rng = np.random.default_rng(seed)
        self.trackers: list[SimTracker] = []
        for i in range(count):
            roll = rng.uniform(-math.pi, math.pi)
            tilt = rng.uniform(-0.25, 0.25)
            r_bs = rot_x(tilt) @ rot_z(roll)  # face (+z) forward, rolled about it, tilted about left-right
            if i in face_up:
                r_bs = rot_x(-math.pi / 2) @ rot_z(roll)  # face (+z) pointing up: no heading in a T-pose
            tracker = SimTracker(index=i, site=i % NUM_SENSORS, mac=bytes([0x02, 0x5E, 0x10, 0x00, 0x00, 0x10 + i]),
                                 style=styles[i % len(styles)], heading=rng.uniform(-math.pi, math.pi), r_bs=r_bs,
                                 imu=(4, 8, 10, 11, 4, 2)[i % 6], rng=np.random.default_rng(seed * 100 + i + 1))
            if reboot and i in reboot:
                tracker.reboot_at = reboot[i]
            self.trackers.append(tracker)
        self._stop_event = threading.Event()
        self._lock = threading.Lock()
        self.t0 = 0.0

    # --- control ------------------------------------------------------------------------------------
    def stop(self) -> None:
        self._stop_event.set()
        if self.is_alive():
            self.join(timeout=2.0)
        for tracker in self.trackers:
            self._close(tracker)

    def pause(self, index: int, seconds: float) -> None:
        """Make one tracker go quiet (no data, no answers) for `seconds` — Wi-Fi trouble."""
        self.trackers[index].paused_until = time.monotonic() + seconds

    def elapsed(self) -> float:
        return time.monotonic() - self.t0

    def sites_toml(self) -> str:
        lines = ["[sites]"] + [f'"{t.mac_text}" = "{SENSOR_SITES[t.site]}"' for t in self.trackers]
        return "\n".join(lines) + "\n"

    # --- the loop -----------------------------------------------------------------------------------
    def run(self) -> None:
        self.t0 = time.monotonic()
        for tracker in self.trackers:
            self._open(tracker)
        period = 1.0 / self.rate_hz
        next_tick = time.monotonic()
        k = 0
        while not self._stop_event.is_set():
            now = time.monotonic()
            for tracker in self.trackers:
                self._tick(tracker, now, k)
            k += 1
            next_tick += period
            delay = next_tick - time.monotonic()
            if delay > 0:
                self._stop_event.wait(delay)
            elif delay < -0.5:  # far behind (busy machine): skip ahead instead of bursting
                next_tick = time.monotonic()

    def _open(self, tracker: SimTracker) -> None:
        tracker.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        tracker.sock.bind(("127.0.0.1", 0))
        tracker.sock.setblocking(False)

    def _close(self, tracker: SimTracker) -> None:
        if tracker.sock is not None:
            with contextlib.suppress(OSError):
                tracker.sock.close()
            tracker.sock = None

    def _send(self, tracker: SimTracker, data: bytes) -> None:
        if tracker.sock is None:
            return
        with contextlib.suppress(OSError):  # nobody listening yet: lost, as on a real network
            tracker.sock.sendto(data, self.server)

    def _send_data(self, tracker: SimTracker, data: bytes) -> None:
        """Through the imperfect network: loss, reordering (held until the next one), duplicates."""
        tracker.sent += 1
        r = tracker.rng.random()
        if r < self.loss:
            tracker.dropped += 1
            return
        if r < self.loss + self.reorder and tracker.held is None:
            tracker.held = data
            tracker.reordered += 1
            return
        self._send(tracker, data)
        if r > 1.0 - self.duplicate:
            tracker.duplicated += 1
            self._send(tracker, data)
        if tracker.held is not None:
            self._send(tracker, tracker.held)
            tracker.held = None

    def _receive(self, tracker: SimTracker, now: float) -> None:
        while tracker.sock is not None:
            try:
                data, _ = tracker.sock.recvfrom(2048)
            except (BlockingIOError, ConnectionRefusedError, ConnectionResetError):
                return
            except OSError:
                return
            tracker.last_server = now
            if data[:1] == b"\x03" and b"Hey OVR =D" in data[:32]:
                if not tracker.connected:
                    tracker.connected = True
                    tracker.number += 1  # sensor info: status ok, IMU type
                    self._send(tracker, packet(15, tracker.number, bytes([0, 1, tracker.imu])))
                continue
            if len(data) < 12:
                continue
            (kind,) = struct.unpack_from(">i", data)
            if kind in (0, 1):  # server heartbeat
                tracker.heartbeats += 1
                tracker.number += 1
                self._send(tracker, packet(0, tracker.number))
            elif kind == 10:  # ping: echo the packet as it came
                tracker.pings += 1
                self._send(tracker, data)

    def _tick(self, tracker: SimTracker, now: float, k: int) -> None:
        if now < tracker.paused_until:
            return
        t = now - self.t0
        if tracker.reboot_at is not None and t >= tracker.reboot_at:
            tracker.reboot_at = None
            tracker.reboots += 1
            self._close(tracker)
            self._open(tracker)  # a new socket: a new source port, as after a real reboot
            tracker.number = 0
            tracker.connected = False
            tracker.heading = float(tracker.rng.uniform(-math.pi, math.pi))  # fusion restarts: a new heading
            tracker.handshake_due = now + 0.2  # boot time
        self._receive(tracker, now)
        if tracker.connected and now - tracker.last_server > self.tracker_timeout:
            tracker.connected = False  # "connection to server timed out": search again
        if not tracker.connected:
            if now >= tracker.handshake_due:
                tracker.handshakes_sent += 1
                self._send(tracker, handshake(tracker.board, tracker.imu, tracker.mcu, tracker.build,
                                              tracker.firmware, tracker.mac))
                tracker.handshake_due = now + self.handshake_interval
            return
        r_is = tracker.r_is(bone_rotations(t, self.still_seconds)[tracker.site])
        q = matrix_to_quat(r_is)
        acc = r_is.T @ (world_to_model(tracker.heading) @ body_acceleration(t, self.still_seconds))
        tracker.number += 1
        n = tracker.number
        if tracker.style == "bundle":
            self._send_data(tracker, bundle(n, [(17, rotation_payload(0, q, 3)), (4, accel_payload(acc, 0))]))
        elif tracker.style == "compact":
            self._send_data(tracker, packet(23, n, compact_payload(0, q, acc)))
        elif tracker.style == "separate":
            self._send_data(tracker, packet(4, n, accel_payload(acc, 0)))
            tracker.number += 1
            self._send_data(tracker, packet(17, tracker.number, rotation_payload(0, q, 3)))
        else:  # legacy: rotation type 1 (sensor 0) and acceleration without a sensor id
            self._send_data(tracker, packet(4, n, accel_payload(acc, None)))
            tracker.number += 1
            w, x, y, z = q
            self._send_data(tracker, packet(1, tracker.number, struct.pack(">4f", x, y, z, w)))
        if k % 100 == 0:  # battery level once a second: a packet prosip ignores
            tracker.number += 1
            self._send(tracker, packet(12, tracker.number, struct.pack(">2f", 4.1, 0.9)))


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m prosip.tools.slimevr_sim",
                                     description="Simulated SlimeVR Wi-Fi trackers on a body (UDP).")
    parser.add_argument("--host", default="127.0.0.1", help="server address (default 127.0.0.1)")
    parser.add_argument("--port", type=int, default=6969, help="server UDP port (default 6969)")
    parser.add_argument("--count", type=int, default=NUM_SENSORS, help="number of trackers (default 6)")
    parser.add_argument("--rate", type=float, default=100.0, help="packets per second per tracker")
    parser.add_argument("--still", type=float, default=3.0, help="seconds of T-pose before moving")
    parser.add_argument("--loss", type=float, default=0.0, help="fraction of data datagrams lost")
    parser.add_argument("--reorder", type=float, default=0.0, help="fraction of data datagrams delayed by one")
    parser.add_argument("--duplicate", type=float, default=0.0, help="fraction of data datagrams sent twice")
    parser.add_argument("--reboot", action="append", default=[], metavar="INDEX:SECONDS",
                        help="tracker INDEX reboots SECONDS after the start (repeatable)")
    parser.add_argument("--face-up", action="append", type=int, default=[], metavar="INDEX",
                        help="tracker INDEX is worn face up (no heading from its +z in a T-pose)")
    parser.add_argument("--handshake-interval", type=float, default=0.2, help="seconds between handshakes")
    parser.add_argument("--tracker-timeout", type=float, default=TRACKER_TIMEOUT,
                        help="seconds without a server packet before a tracker searches again")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (default: until Ctrl-C)")
    return parser


def simulator(argv: list[str]) -> tuple[TrackerSim, argparse.Namespace]:
    """The (not yet started) simulator a command line describes: tests build it for the truth of a run."""
    args = build_parser().parse_args(argv)
    reboot = {}
    for item in args.reboot:
        index, _, seconds = item.partition(":")
        reboot[int(index)] = float(seconds)
    sim = TrackerSim(args.port, host=args.host, count=args.count, rate_hz=args.rate, still_seconds=args.still,
                     loss=args.loss, reorder=args.reorder, duplicate=args.duplicate, reboot=reboot, seed=args.seed,
                     face_up=tuple(args.face_up), handshake_interval=args.handshake_interval,
                     tracker_timeout=args.tracker_timeout)
    return sim, args


@cli_entry("prosip-slimevr-sim")
def main(argv: list[str] | None = None) -> int:
    sim, args = simulator(sys.argv[1:] if argv is None else argv)
    print(f"# {args.count} simulated trackers -> {args.host}:{args.port}; map them with this config table:")
    print(sim.sites_toml(), flush=True)
    sim.start()
    try:
        end = time.monotonic() + args.seconds if args.seconds > 0 else float("inf")
        while sim.is_alive() and time.monotonic() < end:
            time.sleep(min(0.1, max(0.0, end - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        sim.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
