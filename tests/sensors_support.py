"""Simulated sensors on real pseudo-terminals, for the sensor-driver tests.

Each simulator owns the master side of an `os.openpty()` pair; the driver under test opens the slave
path with pyserial exactly as it would open /dev/ttyUSB0. The simulator thread reads the driver's
commands from the master, answers like the device would, and streams frames at a fixed rate. The
line speed the driver set is visible on the master (termios), so a simulator can refuse to make
sense at the wrong baud rate, as a real UART does.
"""

from __future__ import annotations

import contextlib
import math
import os
import select
import signal
import struct
import subprocess
import termios
import threading
import time
import tty

import numpy as np

from prosip.drivers import bno08x, witmotion, xsens
from prosip.drivers.sensor_common import zyx_euler_to_quat

_SPEEDS = {getattr(termios, f"B{b}"): b for b in (4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600)}


class PtyDevice:
    """A device behind a real pty: override `on_bytes` (commands in) and `tick` (periodic output)."""

    rate_hz = 100.0

    def __init__(self) -> None:
        self.master, self.slave = os.openpty()
        tty.setraw(self.slave)
        os.set_blocking(self.master, False)
        self.path = os.ttyname(self.slave)
        self.received = bytearray()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"sim {self.path}")
        self._lock = threading.Lock()

    # --- harness -------------------------------------------------------------------------------
    def __enter__(self) -> PtyDevice:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=2)
        for fd in (self.master, self.slave):
            with contextlib.suppress(OSError):
                os.close(fd)

    def line_baud(self) -> int:
        """The baud rate the driver configured on its side of the line."""
        return _SPEEDS.get(termios.tcgetattr(self.master)[5], 0)

    def write(self, data: bytes) -> None:
        with contextlib.suppress(OSError):  # nobody reading (driver closed): bytes are lost, as on a wire
            os.write(self.master, data)

    def _run(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            timeout = max(0.0, next_tick - time.monotonic())
            readable, _, _ = select.select([self.master], [], [], timeout)
            if readable:
                try:
                    data = os.read(self.master, 4096)
                except (BlockingIOError, OSError):
                    data = b""
                if data:
                    with self._lock:
                        self.received += data
                    self.on_bytes(data)
            if time.monotonic() >= next_tick:
                self.tick()
                next_tick += 1.0 / self.rate_hz
                if next_tick < time.monotonic() - 0.5:  # fell far behind (loaded CI box): skip ahead
                    next_tick = time.monotonic()

    # --- device behaviour --------------------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        pass

    def tick(self) -> None:
        pass


def truth_euler(k: int, phase: float = 0.0) -> tuple[float, float, float]:
    """A smooth, known (yaw, pitch, roll) in radians for sample k."""
    return 0.6 * math.sin(0.05 * k + phase), 0.3 * math.sin(0.03 * k), 0.4 * math.cos(0.04 * k)


def truth_quat(k: int, phase: float = 0.0) -> np.ndarray:
    """The orientation of sample k as a w-first quaternion (w > 0)."""
    return zyx_euler_to_quat(*truth_euler(k, phase))


def truth_acc(k: int) -> np.ndarray:
    return np.array([0.5 * math.sin(0.1 * k), -0.25, 9.80665 + 0.2 * math.cos(0.1 * k)])


class WitMotionSim(PtyDevice):
    """A WT901 on a UART: registers, unlock window, save, register read-back, 0x55 output frames."""

    def __init__(self, baud: int = 115200, rate_hz: float = 100.0, rsw: int = 0x020E, phase: float = 0.0) -> None:
        super().__init__()
        self.device_baud = baud
        self.rate_hz = rate_hz
        self.phase = phase
        self.saved = {witmotion.REG_RSW: rsw, witmotion.REG_RRATE: witmotion.RATE_CODES[rate_hz],
                      witmotion.REG_BAUD: witmotion.BAUD_CODES[baud], 0x05: 0}  # fmt: skip
        self.pending = dict(self.saved)
        self.unlocked_until = 0.0
        self.commands: list[bytes] = []
        self.k = 0
        self._cmd = bytearray()
        self._rng = np.random.default_rng(7)

    def on_bytes(self, data: bytes) -> None:
        self._cmd += data
        while len(self._cmd) >= 5:
            start = self._cmd.find(b"\xff\xaa")
            if start < 0:
                self._cmd.clear()
                return
            del self._cmd[:start]
            if len(self._cmd) < 5:
                return
            cmd = bytes(self._cmd[:5])
            del self._cmd[:5]
            self.commands.append(cmd)
            self._execute(cmd[2], cmd[3] | (cmd[4] << 8))

    def _execute(self, register: int, value: int) -> None:
        now = time.monotonic()
        if register == witmotion.REG_KEY and value == witmotion.UNLOCK_KEY:
            self.unlocked_until = now + 10.0
        elif register == witmotion.REG_READ:
            regs = [self.saved.get(value + i, 0) for i in range(4)]
            signed = struct.unpack("<4h", struct.pack("<4H", *regs))
            self.write(witmotion.build_frame(witmotion.REGISTER_REPLY, signed))
        elif now < self.unlocked_until:  # writes are ignored while locked
            if register == witmotion.REG_SAVE and value == 0:
                self.saved.update(self.pending)
                rates = {code: hz for hz, code in witmotion.RATE_CODES.items()}
                self.rate_hz = float(rates.get(self.saved[witmotion.REG_RRATE], self.rate_hz))
                bauds = {code: baud for baud, code in witmotion.BAUD_CODES.items()}
                self.device_baud = bauds.get(self.saved[witmotion.REG_BAUD], self.device_baud)
            else:
                self.pending[register] = value

    def output_frames(self, k: int) -> bytes:
        rsw = self.saved[witmotion.REG_RSW]
        q = truth_quat(k, self.phase)
        acc = truth_acc(k)
        out = b""
        if rsw & (1 << 1):
            raw = np.round(acc / (16 * 9.80665) * 32768).astype(int)
            out += witmotion.build_frame(witmotion.ACC, (*raw, 2512))
        if rsw & (1 << 2):
            out += witmotion.build_frame(witmotion.GYRO, (100, -200, 300, 0))
        if rsw & (1 << 3):
            yaw, pitch, roll = (round(math.degrees(v) / 180 * 32768) for v in truth_euler(k, self.phase))
            out += witmotion.build_frame(witmotion.ANGLE, (roll, pitch, yaw, 0))
        if rsw & (1 << 9):
            raw_q = np.clip(np.round(q * 32768), -32768, 32767).astype(int)
            out += witmotion.build_frame(witmotion.QUATERNION, tuple(raw_q))
        return out

    def tick(self) -> None:
        frames = self.output_frames(self.k)
        self.k += 1
        if self.line_baud() != self.device_baud:
            # Wrong line speed: the host sees bit soup, never a valid 0x55 frame.
            soup = self._rng.integers(0, 256, size=len(frames), dtype=np.uint8)
            frames = bytes(soup).replace(b"\x55", b"\x54")
        self.write(frames)


class BnoSim(PtyDevice):
    """A BNO085 in UART-RVC mode: start-up text, then 19-byte frames at 100 Hz."""

    def __init__(self, text: bytes = b"%Hillcrest Labs 10003608\r\n%SW Ver 3.2.x\r\n") -> None:
        super().__init__()
        self.text = text
        self.k = 0

    def tick(self) -> None:
        if self.k == 0 and self.text:
            self.write(self.text)
        yaw, pitch, roll = (round(v) for v in (1000 + 10 * self.k % 30000, -110, 2085))
        self.write(bno08x.build_frame(self.k & 0xFF, yaw, pitch, roll, (-371, -20, 977)))
        self.k += 1


class XsensSim(PtyDevice):
    """An MTi in measurement mode: answers GoToConfig / SetOutputConfiguration / GoToMeasurement.

    Streams MTData2 at 100 Hz in measurement state with the configured items (plus StatusWord and
    Temperature, which the driver must skip). `ignore_first` GoToConfig commands get no answer (as
    when the device is busy), `refuse_config` answers SetOutputConfiguration with error 0x21.
    """

    def __init__(self, ignore_first: int = 0, refuse_config: bool = False, silent: bool = False) -> None:
        super().__init__()
        self.state = "measurement"
        self.config = [(xsens.PACKET_COUNTER, 0xFFFF), (xsens.QUATERNION, 100), (xsens.ACCELERATION, 100)]
        self.ignore_first = ignore_first
        self.refuse_config = refuse_config
        self.silent = silent
        self.framer = xsens.XbusFramer(xsens.ProtocolStats())
        self.mids: list[int] = []
        self.k = 0
        self.sample_time = 2**32 - 150  # SampleTimeFine wraps during the test

    def on_bytes(self, data: bytes) -> None:
        for msg in self.framer.feed(data):
            self.mids.append(msg.mid)
            if self.silent:
                continue
            if msg.mid == xsens.GO_TO_CONFIG:
                if self.ignore_first > 0:
                    self.ignore_first -= 1
                    continue
                self.state = "config"
                self.write(xsens.build_message(xsens.GO_TO_CONFIG + 1))
            elif msg.mid == xsens.SET_OUTPUT_CONFIGURATION:
                if self.state != "config":
                    self.write(xsens.build_message(xsens.ERROR, b"\x04"))
                elif self.refuse_config:
                    self.write(xsens.build_message(xsens.ERROR, b"\x21"))
                else:
                    self.config = xsens.decode_output_configuration(msg.data)
                    self.write(xsens.build_message(xsens.SET_OUTPUT_CONFIGURATION + 1, msg.data))
            elif msg.mid == xsens.GO_TO_MEASUREMENT:
                self.state = "measurement"
                self.write(xsens.build_message(xsens.GO_TO_MEASUREMENT + 1))

    def mtdata2(self, k: int) -> bytes:
        payload = b""
        for xdi, _rate in self.config:
            kind, precision = xdi & 0xFFF0, xdi & 0x3
            if kind == xsens.PACKET_COUNTER:
                payload += xsens.mtdata2_item(xdi, struct.pack(">H", k & 0xFFFF))
            elif kind == xsens.SAMPLE_TIME_FINE:
                payload += xsens.mtdata2_item(xdi, struct.pack(">I", self.sample_time & 0xFFFFFFFF))
            elif kind == xsens.QUATERNION:
                payload += xsens.mtdata2_item(xdi, xsens.encode_values(list(truth_quat(k)), precision))
            elif kind in (xsens.ACCELERATION, xsens.FREE_ACCELERATION):
                acc = truth_acc(k) if kind == xsens.ACCELERATION else truth_acc(k) - [0, 0, 9.80665]
                payload += xsens.mtdata2_item(xdi, xsens.encode_values(list(acc), precision))
            elif kind == xsens.RATE_OF_TURN:
                payload += xsens.mtdata2_item(xdi, xsens.encode_values([0.1, -0.2, 0.3], precision))
        payload += xsens.mtdata2_item(xsens.STATUS_WORD, struct.pack(">I", 0x3))
        payload += xsens.mtdata2_item(0x0810, struct.pack(">f", 31.5))
        return xsens.build_message(xsens.MTDATA2, payload)

    def tick(self) -> None:
        if self.state == "measurement":
            self.write(self.mtdata2(self.k))
            self.k += 1
            self.sample_time += 100  # 10 kHz ticks at 100 Hz


def collect(device, seconds: float, min_samples: int = 0) -> list:
    """Read a driver for `seconds` (or until min_samples arrived), returning the samples."""
    samples: list = []
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline and (not min_samples or len(samples) < min_samples):
        samples.extend(device.read(0.05))
    return samples


def stop_daemon(proc: subprocess.Popen) -> bytes:
    """SIGINT a prosipd started by a test (as a user's Ctrl-C), kill it if it will not end; its stderr."""
    proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=10)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.communicate()[1]
