"""One thread per device: open it, read Samples into the daemon's queue, reopen it when it vanishes.

No reader dies silently. A device that is not there yet (a serial path that does not exist) is waited
for with one line that says so (hot-plug); one that fails to open or read is logged with its spec and
the reason, counted (`errors`), and reopened with exponential backoff; an unexpected exception (a driver
bug) is logged once with its traceback and treated the same way. Should the thread still end for a
reason of its own, it hands `FAILED` to the main loop, which stops the daemon with that device's error.
Every `diagnose_interval` the device is asked what it has to say about its input (wrong baud or protocol,
unusable outputs: `Device.diagnose`), which is logged as a warning.
"""

from __future__ import annotations

import errno
import logging
import os
import queue
import threading
import time
from typing import Any

from prosip.drivers.base import Device, DeviceRefused, EndOfStream
from prosip.errors import DeviceError

log = logging.getLogger("prosip.daemon")

END = object()  # queue marker: a finite device delivered its last sample
FAILED = object()  # queue marker: the reader thread stopped on an error it could not recover from


def device_path(device: Device) -> str | None:
    """The filesystem path a device opens (a serial port, a hidraw node), when it has one."""
    transport = getattr(device, "transport", None)
    for attr in ("port_name", "path"):
        path = getattr(transport, attr, None)
        if isinstance(path, str) and path.startswith("/") and "://" not in path:
            return path
    return None


def missing_path(device: Device) -> str | None:
    """The device's path when it does not exist (not plugged in yet), else None."""
    path = device_path(device)
    return path if path is not None and not os.path.exists(path) else None


class DeviceReader(threading.Thread):
    """Reads one device into the shared queue; a vanished device is reopened with backoff."""

    def __init__(self, index: int, spec: Any, device: Device, out: queue.Queue,
                 stop: threading.Event, backoff_initial: float = 0.25, backoff_max: float = 5.0,
                 diagnose_interval: float = 0.25) -> None:
        super().__init__(name=f"device-{index}", daemon=True)
        self.index = index
        self.spec = spec
        self.device = device
        self.out = out
        self.stop_event = stop
        self.backoff_initial = backoff_initial
        self.backoff_max = backoff_max
        self.diagnose_interval = diagnose_interval
        self.connected = False
        self.ended = False
        self.failed: str | None = None
        self.opens = 0
        self.reconnects = 0
        self.errors = 0  # failed opens and lost connections, any cause
        self.last_error: str | None = None
        self.last_problem: str | None = None  # the latest diagnosis of its input the device gave
        self.waiting_for: str | None = None  # a path that does not exist (yet)
        self.samples = 0
        self.queue_full = 0  # times this reader waited because the main loop was behind
        self._reported: set[str] = set()  # unexpected errors already logged with a traceback
        self._next_diagnosis = 0.0

    def _put(self, item: Any) -> None:
        """Hand a read to the main loop; wait while the queue is full (never grow without bound)."""
        while not self.stop_event.is_set():
            try:
                self.out.put(item, timeout=0.1)
                return
            except queue.Full:
                self.queue_full += 1

    def _fail(self, what: str, exc: BaseException) -> None:
        """Count and log one failure; a driver bug (not a DeviceError/OSError) once with its traceback."""
        self.errors += 1
        expected = isinstance(exc, (DeviceError, OSError))
        self.last_error = str(exc) if expected else f"{type(exc).__name__}: {exc}"
        key = f"{what}:{type(exc).__name__}:{exc}"
        if expected:
            if what == "lost":  # failed opens are logged with their retry delay by the caller
                log.warning("device %s %s: %s", self.spec.spec, what, self.last_error)
        elif key not in self._reported:
            self._reported.add(key)
            log.error("device %s %s (error %d, retrying): %s", self.spec.spec, what, self.errors, self.last_error,
                      exc_info=exc)
        else:
            log.warning("device %s %s again (error %d): %s", self.spec.spec, what, self.errors, self.last_error)

    def _open(self) -> bool:
        path = missing_path(self.device)
        if path is not None:
            if self.waiting_for != path:
                self.waiting_for = path
                log.warning("device %s: %s does not exist; waiting for it to be plugged in", self.spec.spec, path)
            self.last_error = f"{path}: {os.strerror(errno.ENOENT)} (waiting for it)"
            return False
        if self.waiting_for is not None:
            log.info("device %s: %s appeared", self.spec.spec, self.waiting_for)
            self.waiting_for = None
        try:
            self.device.open()
        except DeviceRefused:
            raise  # not the device the spec names: never retried
        except Exception as exc:  # noqa: BLE001 - whatever the driver raises, the daemon keeps running
            self._fail("cannot be opened", exc)
            self._close()
            return False
        self.opens += 1
        if self.opens > 1:
            self.reconnects += 1
            log.warning("device %s reopened (reconnect %d)", self.spec.spec, self.reconnects)
        self.connected = True
        return True

    def run(self) -> None:
        try:
            self._run()
        except BaseException as exc:  # noqa: BLE001 - the thread must say why it ends, whatever happened
            refused = isinstance(exc, DeviceRefused)
            self.failed = str(exc) if refused else f"{type(exc).__name__}: {exc}"
            self.last_error = self.failed
            log.error("device %s: reader stopped: %s", self.spec.spec, self.failed, exc_info=None if refused else exc)
            self.connected = False
            self._put((self.index, FAILED))
        finally:
            self._close()

    def _run(self) -> None:
        delay = self.backoff_initial
        while not self.stop_event.is_set():
            if not self.connected and not self._open():
                if self.waiting_for is not None:  # hot-plug: looking for a path is cheap, look often
                    self.stop_event.wait(self.backoff_initial)
                    continue
                log.warning("device %s unavailable (%s); retrying in %.2g s", self.spec.spec, self.last_error, delay)
                self.stop_event.wait(delay)
                delay = min(delay * 2.0, self.backoff_max)
                continue
            try:
                samples = self.device.read(0.05)
            except EndOfStream as exc:
                log.info("%s", exc)
                self.ended = True
                self.connected = False
                self._put((self.index, END))
                return
            except DeviceRefused:
                raise
            except Exception as exc:  # noqa: BLE001 - lost device or driver bug: count, log, reopen
                self.connected = False  # first: a status read never shows the new error on a connected device
                self._fail("lost", exc)
                self._close()
                # A device that opens but fails every read would otherwise be reopened in a busy loop: the
                # backoff grows until a read delivers samples again.
                self.stop_event.wait(delay)
                delay = min(delay * 2.0, self.backoff_max)
                continue
            if samples:
                delay = self.backoff_initial
                self.samples += len(samples)
                self._put((self.index, samples))
            now = time.monotonic()
            if now >= self._next_diagnosis:
                self._next_diagnosis = now + self.diagnose_interval
                self._diagnose(now)

    def _diagnose(self, now: float) -> None:
        try:
            message = self.device.diagnose(now)
        except Exception as exc:  # noqa: BLE001 - a diagnosis must never stop the reader
            log.debug("device %s: diagnosis failed: %s", self.spec.spec, exc)
            return
        if message:
            self.last_problem = message
            log.warning("device %s: %s", self.spec.spec, message)

    def _close(self) -> None:
        self.connected = False
        try:
            self.device.close()
        except Exception:  # noqa: BLE001 - closing a vanished device may fail in many ways
            log.debug("closing %s failed", self.spec.spec, exc_info=True)

    def status(self) -> dict[str, Any]:
        try:
            dev = self.device.status()
        except Exception as exc:  # noqa: BLE001 - status must never break the status topic
            dev = {"error": str(exc)}
        return {"spec": self.spec.spec, "connected": self.connected, "ended": self.ended,
                "reconnects": self.reconnects, "errors": self.errors, "last_error": self.last_error,
                "waiting_for": self.waiting_for, "last_problem": self.last_problem, "failed": self.failed,
                "samples": self.samples, "queue_full": self.queue_full, "device": dev}
