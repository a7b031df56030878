"""Load: stuck, slow and many (10) subscribers never block or delay the pipeline (real ZeroMQ, real pipeline)."""

from __future__ import annotations

import threading
import time

import numpy as np
import zmq

from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.daemon.pipeline import Pipeline
from prosip.daemon.publisher import Publisher
from prosip.tools.soak import PoseCollector, free_tcp_endpoint

SNDHWM = 100


class SlowSubscriber:
    """Takes one message, then dawdles (a viewer on a busy laptop)."""

    def __init__(self, endpoint: str, delay: float = 0.01) -> None:
        self.socket = zmq.Context.instance().socket(zmq.SUB)
        self.socket.setsockopt(zmq.RCVHWM, 20)
        self.socket.setsockopt(zmq.SUBSCRIBE, b"pose")
        self.socket.connect(endpoint)
        self.received = 0
        self.delay = delay
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            if self.socket.poll(50):
                self.socket.recv_multipart()
                self.received += 1
                time.sleep(self.delay)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.socket.close(linger=0)


def stuck_subscriber(endpoint: str) -> zmq.Socket:
    """Subscribes and never reads (a hung client)."""
    sock = zmq.Context.instance().socket(zmq.SUB)
    sock.setsockopt(zmq.RCVHWM, 10)
    sock.setsockopt(zmq.SUBSCRIBE, b"")
    sock.connect(endpoint)
    return sock


def run_with_subscribers(model, stuck: int, slow: int, normal: int) -> dict:
    cfg = DaemonConfig(devices=[DeviceConfig("mock", options={"fast": True, "loop": False, "analytic": True})],
                       model=model, capture_seconds=2.0, endpoint=free_tcp_endpoint(), sndhwm=SNDHWM)
    pipeline = Pipeline(cfg)
    endpoint = pipeline.open_sockets().bound_endpoint
    collectors = [PoseCollector(endpoint, rcvhwm=100_000) for _ in range(normal)]
    slows = [SlowSubscriber(endpoint) for _ in range(slow)]
    stucks = [stuck_subscriber(endpoint) for _ in range(stuck)]
    try:
        publisher = pipeline.publisher
        deadline = time.monotonic() + 10
        while publisher.status()["subscriptions"] < stuck + slow + normal and time.monotonic() < deadline:
            time.sleep(0.02)
        subscribers = publisher.status()["subscriptions"]
        started = time.monotonic()
        pipeline.run()
        elapsed = time.monotonic() - started
        for c in collectors:
            c.wait_for(lambda c: len(c.seqs) >= pipeline.seq, 5)
        return {"elapsed": elapsed, "poses": pipeline.seq, "subscribers": subscribers,
                "normal": [(len(c.seqs), c.gaps()) for c in collectors], "slow": [s.received for s in slows],
                "final_status": collectors[0].statuses[-1] if collectors and collectors[0].statuses else None}
    finally:
        pipeline.shutdown()
        for c in collectors:
            c.close()
        for s in slows:
            s.close()
        for sock in stucks:
            sock.close(linger=0)


def test_stuck_and_slow_subscribers_do_not_delay_the_pipeline(tiny_model_path) -> None:
    baseline = run_with_subscribers(tiny_model_path, stuck=0, slow=0, normal=1)
    loaded = run_with_subscribers(tiny_model_path, stuck=4, slow=3, normal=3)
    assert loaded["subscribers"] == 10
    assert loaded["poses"] == baseline["poses"] > 500
    # the healthy subscribers get every pose, gap-free, while the others fall behind
    assert all(n == loaded["poses"] and gaps == 0 for n, gaps in loaded["normal"]), loaded["normal"]
    assert all(r < loaded["poses"] for r in loaded["slow"])  # ZeroMQ dropped for them at the high-water mark
    status = loaded["final_status"]
    assert status["publisher"]["dropped"] == 0 and status["publisher"]["sndhwm"] == SNDHWM
    # no blocking and no measurable slow-down (loose bound: the machine is shared)
    assert loaded["elapsed"] < 2.0 * baseline["elapsed"] + 2.0, (loaded["elapsed"], baseline["elapsed"])


def test_publishing_never_blocks_on_a_stuck_subscriber() -> None:
    """Send 20,000 poses past 10 subscribers that never read: every send returns at once."""
    publisher = Publisher(free_tcp_endpoint(), sndhwm=10)
    socks = [stuck_subscriber(publisher.bound_endpoint) for _ in range(10)]
    try:
        deadline = time.monotonic() + 10
        while publisher.status()["subscriptions"] < 10 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert publisher.status()["subscriptions"] == 10
        payload = {"v": 1, "seq": 0, "t": 0.0, "pose": [0.0] * 72, "joints": [0.0] * 72, "stale": [False] * 6,
                   "latency_ms": 1.0}
        times = np.empty(20_000)
        for k in range(len(times)):
            payload["seq"] = k
            t0 = time.perf_counter()
            publisher.publish_payload(payload)
            times[k] = time.perf_counter() - t0
        assert publisher.sent["pose"] == 20_000 and publisher.dropped == 0
        assert np.median(times) < 1e-3 and np.percentile(times, 99) < 10e-3  # loose: the machine is shared
    finally:
        for s in socks:
            s.close(linger=0)
        publisher.close()
