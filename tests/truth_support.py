"""Helpers for the tests of what the daemon says about its sensors (test_sensors_truth*.py).

`GatedMock` is the real-time mock whose sites can be muted, paused (a stall: the device keeps counting,
nothing arrives) or flagged (as an Xsens StatusWord would flag them); `LivePipeline` runs the pipeline
in-process on a real ZeroMQ socket and collects what a subscriber sees, for tests that act over time.
"""

from __future__ import annotations

import threading
import time
from dataclasses import replace

import msgpack
import numpy as np
import zmq

from prosip.calibration.tpose import Calibration
from prosip.daemon.config import DaemonConfig
from prosip.daemon.pipeline import Pipeline
from prosip.drivers.mock import MockDevice


class GatedMock(MockDevice):
    """MockDevice (real time, analytic) with test controls: `muted` slots, `paused`, `flags` per slot."""

    def __init__(self, **options) -> None:
        super().__init__(analytic=True, **options)
        self.muted: set[int] = set()
        self.paused = False
        self.flags: dict[int, int] = {}

    def read(self, timeout: float):
        samples = super().read(timeout)
        if self.paused:
            return []
        out = [s for s in samples if s.site not in self.muted]
        return [replace(s, flags=self.flags[s.site]) if s.site in self.flags else s for s in out]


GATED: list[GatedMock] = []


def open_gated(address: str = "", **options) -> GatedMock:
    device = GatedMock(**options)
    GATED.append(device)
    return device


def mock_calibration(path) -> None:
    """The calibration the seed-0 analytic mock's hidden mounting implies (no T-pose capture needed)."""
    truth = MockDevice(fast=True, analytic=True).truth
    Calibration(r_mi=np.broadcast_to(truth.R_MI, (6, 3, 3)), r_sb=truth.R_SB, acc_offset=np.zeros((6, 3)),
                sensor_ids=[f"mock:{i}" for i in range(6)]).save(path)


class LivePipeline:
    """The pipeline on a thread, a SUB socket on another; `wait_for(predicate)` polls what arrived."""

    def __init__(self, cfg: DaemonConfig, pipeline: Pipeline | None = None) -> None:
        cfg.endpoint = "tcp://127.0.0.1:*"
        cfg.status_interval = min(cfg.status_interval, 0.1)
        self.pipeline = pipeline or Pipeline(cfg)
        endpoint = self.pipeline.open_sockets().bound_endpoint
        self.ctx = zmq.Context.instance()
        self.sub = self.ctx.socket(zmq.SUB)
        self.sub.setsockopt(zmq.RCVHWM, 100_000)
        self.sub.setsockopt(zmq.SUBSCRIBE, b"")
        self.sub.connect(endpoint)
        self.endpoint = endpoint
        self.poses: list[dict] = []
        self.statuses: list[dict] = []
        self.received_at: list[float] = []
        self.errors: list[BaseException] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._collector = threading.Thread(target=self._collect, daemon=True)

    def __enter__(self) -> LivePipeline:
        self._collector.start()
        time.sleep(0.2)  # let the subscription reach the publisher
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.pipeline.stop()
        self._thread.join(10)
        self._stop.set()
        self._collector.join(5)
        self.sub.close(linger=0)

    def _run(self) -> None:
        try:
            self.pipeline.run()
        except BaseException as exc:  # noqa: BLE001 - surfaced by the tests
            self.errors.append(exc)

    def _collect(self) -> None:
        while not self._stop.is_set():
            if self.sub.poll(50):
                topic, payload = self.sub.recv_multipart()
                msg = msgpack.unpackb(payload)
                if topic == b"pose":
                    self.poses.append(msg)
                    self.received_at.append(time.monotonic())
                else:
                    self.statuses.append(msg)

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def wait_for(self, predicate, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if predicate(self):
                return True
            time.sleep(0.02)
        return predicate(self)

    def status(self) -> dict:
        return self.statuses[-1] if self.statuses else {}
