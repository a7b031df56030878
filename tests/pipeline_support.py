"""Running the daemon pipeline in-process on a real ZeroMQ socket (shared by the pipeline and translation tests)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import msgpack
import zmq

from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.daemon.pipeline import Pipeline


def run_pipeline(cfg: DaemonConfig, timeout: float = 60.0, want: int | None = None,
                 prepare: Callable[[Pipeline], None] | None = None) -> tuple[list[dict], list[dict], Pipeline]:
    """Run the pipeline until its finite source ends (or `want` poses came); return the payloads.

    `prepare` sees the pipeline before it runs (e.g. to hook a reset request into it).
    """
    cfg.endpoint = "tcp://127.0.0.1:*"
    cfg.sndhwm = 100_000
    cfg.wait_subscriber = 10.0
    pipeline = Pipeline(cfg)
    if prepare is not None:
        prepare(pipeline)
    endpoint = pipeline.open_sockets().bound_endpoint
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.RCVHWM, 100_000)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    errors: list[BaseException] = []

    def target() -> None:
        try:
            pipeline.run()
        except BaseException as exc:  # surfaced to the caller below
            errors.append(exc)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    poses, statuses = [], []
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline and (want is None or len(poses) < want):
            if sub.poll(200):
                topic, payload = sub.recv_multipart()
                msg = msgpack.unpackb(payload)
                (poses if topic == b"pose" else statuses).append(msg)
            elif not thread.is_alive():
                break
    finally:
        pipeline.stop()
        thread.join(10)
        sub.close(linger=0)
    if errors:
        raise errors[0]
    return poses, statuses, pipeline


def mock_config(model, translation=None, device_options: dict | None = None, **extra) -> DaemonConfig:
    """The fast mock clip (no loop) into `model`, calibrated from its opening T-pose."""
    options = {"fast": True, "loop": False, **(device_options or {})}
    return DaemonConfig(devices=[DeviceConfig("mock", options=options)], model=model, translation=translation,
                        capture_seconds=2.0, **extra)


@dataclass
class CurveSetup:
    """CURVE key files for a daemon and two clients: `client` authorised (its public key in `authorised`),
    `stranger` with valid keys of its own that are not."""

    server_public: Path
    server_secret: Path
    authorised: Path
    client_secret: Path
    stranger_secret: Path


def curve_keys(folder: Path) -> CurveSetup:
    import zmq.auth

    keys, authorised = folder / "keys", folder / "authorised"
    keys.mkdir()
    authorised.mkdir()
    server_public, server_secret = zmq.auth.create_certificates(str(keys), "server")
    client_public, client_secret = zmq.auth.create_certificates(str(keys), "client")
    _, stranger_secret = zmq.auth.create_certificates(str(keys), "stranger")
    (authorised / "client.key").write_text(Path(client_public).read_text())
    return CurveSetup(Path(server_public), Path(server_secret), authorised, Path(client_secret), Path(stranger_secret))
