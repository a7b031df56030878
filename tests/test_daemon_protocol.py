"""docs/PROTOCOL.md against the running pipeline: the documented subscriber works, the security rules hold."""

from __future__ import annotations

import contextlib
import io
import re
import threading
import time
from pathlib import Path

import msgpack
import pytest
import zmq
import zmq.auth
from pipeline_support import curve_keys

from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.daemon.pipeline import Pipeline
from prosip.daemon.publisher import EndpointError, Publisher, is_loopback_endpoint

DOC = Path(__file__).resolve().parents[1] / "docs" / "PROTOCOL.md"


@contextlib.contextmanager
def running(cfg: DaemonConfig):
    cfg.endpoint = "tcp://127.0.0.1:*"
    pipeline = Pipeline(cfg)
    endpoint = pipeline.open_sockets().bound_endpoint
    thread = threading.Thread(target=pipeline.run, daemon=True)
    thread.start()
    try:
        yield endpoint
    finally:
        pipeline.stop()
        thread.join(10)


def mock_cfg(model) -> DaemonConfig:
    return DaemonConfig(devices=[DeviceConfig("mock", options={"fast": False, "analytic": True})], model=model,
                        capture_seconds=0.5)


@pytest.mark.timeout(60)
def test_documented_subscriber_runs(tiny_model_path):
    code = re.search(r"```python\n(.*?)```", DOC.read_text(), re.S).group(1)
    assert len(code.strip().splitlines()) <= 12
    with running(mock_cfg(tiny_model_path)) as endpoint:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(code.replace("tcp://127.0.0.1:5555", endpoint), {})
    lines = out.getvalue().splitlines()
    assert len(lines) == 10
    seqs = [int(line.split()[0]) for line in lines]
    assert seqs == list(range(seqs[0], seqs[0] + 10))


@pytest.mark.timeout(60)
def test_documented_newest_pose_recipe_runs(tiny_model_path):
    """docs/PROTOCOL.md "Only the newest pose": a slow client gets fresh poses, skipping the queued ones."""
    text = DOC.read_text()
    section = text[text.index("### Only the newest pose"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert "CONFLATE" not in code
    with running(mock_cfg(tiny_model_path)) as endpoint:
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            exec(code.replace("tcp://127.0.0.1:5555", endpoint), {})
    seqs = [int(line.split()[0]) for line in out.getvalue().splitlines()]
    assert len(seqs) == 5
    steps = [b - a for a, b in zip(seqs, seqs[1:], strict=False)]
    assert all(step > 0 for step in steps)
    # 0.2 s of work per pose at 60 Hz: about 12 poses go by each time; the recipe jumps over them
    assert sum(steps) / len(steps) >= 6, f"stale poses were delivered: {seqs}"


@pytest.mark.timeout(60)
def test_conflate_breaks_two_frame_messages_as_the_doc_says(tiny_model_path):
    """Why the doc warns against zmq.CONFLATE: no whole [topic, payload] message reaches such a subscriber. A
    CONFLATE subscriber to `pose` receives nothing, one to everything only bare payloads, while a plain
    subscriber in the same window gets the whole pose messages (so the stream was there to be received)."""
    with running(mock_cfg(tiny_model_path)) as endpoint:
        ctx = zmq.Context.instance()
        plain = ctx.socket(zmq.SUB)
        conflated_pose = ctx.socket(zmq.SUB)
        conflated_all = ctx.socket(zmq.SUB)
        for sock, topic in ((plain, b"pose"), (conflated_pose, b"pose"), (conflated_all, b"")):
            sock.setsockopt(zmq.LINGER, 0)
            if sock is not plain:
                sock.setsockopt(zmq.CONFLATE, 1)
            sock.connect(endpoint)
            sock.setsockopt(zmq.SUBSCRIBE, topic)
        received: dict[zmq.Socket, list[list[bytes]]] = {plain: [], conflated_pose: [], conflated_all: []}
        poller = zmq.Poller()
        for sock in received:
            poller.register(sock, zmq.POLLIN)
        start = time.monotonic()
        deadline = start + 30  # generous: a busy machine is slow to start streaming
        while time.monotonic() < deadline and (len(received[plain]) < 30 or time.monotonic() < start + 1.5):
            for sock, _ in poller.poll(50):
                received[sock].append(sock.recv_multipart())
        for sock in received:
            sock.close()
    poses = [parts for parts in received[plain] if len(parts) == 2 and parts[0] == b"pose"]
    assert len(poses) >= 30 and len(poses) == len(received[plain]), len(received[plain])
    assert all(isinstance(msgpack.unpackb(parts[1]), dict) for parts in poses)
    for sock in (conflated_pose, conflated_all):
        assert not any(len(parts) == 2 for parts in received[sock]), "a whole message reached a CONFLATE socket"
    assert received[conflated_pose] == []  # the doc: "a subscriber to `pose` receives nothing"
    bare = received[conflated_all]  # the doc: "a subscriber to everything receives bare payloads"
    assert bare and all(len(parts) == 1 and parts[0] not in (b"pose", b"status") for parts in bare), bare[:3]
    assert all(isinstance(msgpack.unpackb(parts[0]), dict) for parts in bare)


def test_only_loopback_without_allow_remote():
    assert is_loopback_endpoint("tcp://127.0.0.1:5555") and is_loopback_endpoint("tcp://localhost:1")
    assert is_loopback_endpoint("ipc:///tmp/x") and is_loopback_endpoint("tcp://[::1]:5555")
    assert not is_loopback_endpoint("tcp://0.0.0.0:5555") and not is_loopback_endpoint("tcp://*:5555")
    assert not is_loopback_endpoint("tcp://eth0:5555") and not is_loopback_endpoint("tcp://192.168.1.4:5555")
    with pytest.raises(EndpointError, match="allow-remote"):
        Publisher("tcp://0.0.0.0:5555")


@pytest.mark.timeout(60)
def test_curve_allows_a_known_client_and_refuses_others(tiny_model_path, tmp_path):
    keys = curve_keys(tmp_path)
    server_public_key, _ = zmq.auth.load_certificate(str(keys.server_public))
    cfg = mock_cfg(tiny_model_path)
    cfg.curve_secret_key = keys.server_secret
    cfg.curve_clients = keys.authorised
    ctx = zmq.Context.instance()
    secrets = {"good": keys.client_secret, "bad": keys.stranger_secret}

    def client(name: str) -> zmq.Socket:
        public, secret = zmq.auth.load_certificate(str(secrets[name]))
        sub = ctx.socket(zmq.SUB)
        sub.curve_publickey, sub.curve_secretkey, sub.curve_serverkey = public, secret, server_public_key
        sub.setsockopt(zmq.SUBSCRIBE, b"pose")
        return sub

    with running(cfg) as endpoint:
        good, bad, plain = client("good"), client("bad"), ctx.socket(zmq.SUB)
        plain.setsockopt(zmq.SUBSCRIBE, b"pose")
        for sock in (good, bad, plain):
            sock.connect(endpoint)
        received = {"good": 0, "bad": 0, "plain": 0}
        deadline = time.monotonic() + 8
        while time.monotonic() < deadline and received["good"] < 30:
            for name, sock in (("good", good), ("bad", bad), ("plain", plain)):
                while sock.poll(0):
                    msgpack.unpackb(sock.recv_multipart()[1])
                    received[name] += 1
            time.sleep(0.02)
        for sock in (good, bad, plain):
            sock.close(linger=0)
    assert received["good"] >= 30 and received["bad"] == 0 and received["plain"] == 0
