"""ZeroMQ publishing of poses and status (schema: docs/PROTOCOL.md).

One XPUB socket (a PUB that also tells us when subscribers come and go), multipart
[topic, msgpack payload], topics b"pose" and b"status". Sends never block the pipeline: each
subscriber has a send high-water mark (`sndhwm` messages); ZeroMQ drops messages for a subscriber
whose queue is full, and that subscriber sees the gap in `seq`. Sends that fail outright (EAGAIN)
are counted in `dropped`.

Security: the endpoint must be loopback (127.0.0.0/8, ::1, localhost, ipc://, inproc://) unless
`allow_remote` is set, and then the bind is logged as a warning. Optional CURVE encryption: give the
server secret key file (from `prosip-keys` or pyzmq's `zmq.auth.create_certificates`) and optionally
a directory of allowed client public keys (any client with a valid CURVE handshake otherwise, which is
logged as a warning).
"""

from __future__ import annotations

import ipaddress
import logging
import math
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from prosip.errors import ProsipError
from prosip.rotations import matrix_to_axis_angle
from prosip.types import PoseFrame

#: 2 added the translation stage's optional `trans` and `contact`; `publisher.schema_version = 1` sends v1.
SCHEMA_VERSION = 2
SCHEMA_VERSIONS = (1, 2)
TOPIC_POSE = b"pose"
TOPIC_STATUS = b"status"

log = logging.getLogger("prosip.daemon.publisher")


class EndpointError(ProsipError):
    """The endpoint cannot be bound (in use, refused as non-loopback, malformed)."""


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for endpoints only this machine can reach."""
    scheme, _, rest = endpoint.partition("://")
    if scheme in ("ipc", "inproc"):
        return True
    if scheme != "tcp":
        return False
    host = rest.rsplit(":", 1)[0].strip("[]")
    if host.lower() == "localhost":
        return True
    if "*" in host:
        return False
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # an interface name or hostname: may be reachable from outside


def pose_payload(pose: PoseFrame, version: int = SCHEMA_VERSION) -> dict[str, Any]:
    """The `pose` message body (docs/PROTOCOL.md); version 1 leaves out what version 2 added."""
    payload = {
        "v": version,
        "seq": int(pose.seq),
        "t": float(pose.time),
        "pose": matrix_to_axis_angle(pose.local_rot).reshape(72).tolist(),
        "joints": np.asarray(pose.joints, dtype=np.float64).reshape(72).tolist(),
        "stale": [bool(s) for s in pose.stale],
        "latency_ms": round(float(pose.latency_ms), 4) if math.isfinite(pose.latency_ms) else None,
    }
    if version >= 2 and pose.root_pos is not None:
        payload["trans"] = [round(float(v), 5) for v in pose.root_pos]
        payload["contact"] = [round(float(v), 4) for v in (pose.contact if pose.contact is not None else (0.0, 0.0))]
    return payload


def pose_payload_from_graph(seq: int, t: float, axis_angle: np.ndarray, joints: np.ndarray,
                            stale: np.ndarray, version: int = SCHEMA_VERSION, root_pos: np.ndarray | None = None,
                            contact: np.ndarray | None = None) -> dict[str, Any]:
    """The same `pose` message body from the graph's own outputs (axis-angle and joints computed in ONNX)."""
    payload = {"v": version, "seq": int(seq), "t": float(t), "pose": axis_angle.tolist(),
               "joints": joints.tolist(), "stale": stale.tolist(), "latency_ms": None}
    if version >= 2 and root_pos is not None:
        payload["trans"] = [round(float(v), 5) for v in root_pos]
        payload["contact"] = [round(float(v), 4) for v in (contact if contact is not None else (0.0, 0.0))]
    return payload


def check_client_keys(folder: Path) -> int:
    """The number of client public keys in `folder`; a one-line EndpointError for a missing folder, one
    without keys (every subscriber would be refused) or a `.key` file that is not a CURVE public key
    (ZeroMQ's authenticator would only log it and refuse that client)."""
    import zmq.auth

    if not folder.is_dir():
        raise EndpointError(f"{folder}: CURVE client key directory not found")
    keys = sorted(folder.glob("*.key"))
    if not keys:
        raise EndpointError(f"{folder}: no client .key files (make them with prosip-keys and copy the public "
                            "halves here); every subscriber would be refused")
    for key in keys:
        try:
            public, _ = zmq.auth.load_certificate(str(key))
        except (OSError, ValueError) as exc:
            raise EndpointError(f"{key}: not a CURVE public key ({' '.join(str(exc).split())}; make keys with "
                                "prosip-keys)") from None
        if not public:
            raise EndpointError(f"{key}: not a CURVE public key (make keys with prosip-keys)")
    return len(keys)


def check_endpoint(endpoint: str, allow_remote: bool, encrypted: bool, what: str = "endpoint") -> None:
    """Refuse (EndpointError, one line) a malformed endpoint, or one other machines reach without
    `allow_remote`; warn when another machine may reach it."""
    from prosip.daemon.config import endpoint_problem

    problem = endpoint_problem(endpoint)
    if problem:
        raise EndpointError(f"{what} {endpoint[:200]}: {problem}")
    if not is_loopback_endpoint(endpoint):
        if not allow_remote:
            raise EndpointError(f"{what} {endpoint}: not a loopback address; binding other interfaces "
                                "needs --allow-remote (or publisher.allow_remote = true)")
        log.warning("binding %s: reachable from other machines%s", endpoint,
                    "" if encrypted else " without encryption (set publisher.curve_secret_key)")


class Publisher:
    """Binds the endpoint and sends pose/status messages without ever blocking."""

    def __init__(self, endpoint: str, sndhwm: int = 1000, allow_remote: bool = False,
                 curve_secret_key: Path | None = None, curve_clients: Path | None = None,
                 context: zmq.Context | None = None) -> None:
        check_endpoint(endpoint, allow_remote, curve_secret_key is not None)
        self.endpoint = endpoint
        self.sndhwm = int(sndhwm)
        self._own_context = context is None
        self.context = context or zmq.Context()
        self._auth = None
        self._keys: tuple[bytes, bytes] | None = None  # CURVE (public, secret) of the server, when encrypted
        self.socket = self.context.socket(zmq.XPUB)
        self.socket.setsockopt(zmq.SNDHWM, self.sndhwm)
        self.socket.setsockopt(zmq.LINGER, 200)  # ms: flush briefly on close, never hang at exit
        self.socket.setsockopt(zmq.XPUB_VERBOSE, 1)  # see every subscription (counted in status)
        if curve_secret_key is not None:
            try:
                self._setup_curve(Path(curve_secret_key), curve_clients)
            except BaseException:  # a bad key or folder: leave no socket, context or authenticator thread behind
                self.close()
                raise
        try:
            self.socket.bind(endpoint)
        except zmq.ZMQError as exc:
            self.close()
            hint = ("; another prosipd may publish there, or use it for its command socket, which is its own "
                    "port + 1 unless --control moves it" if exc.errno == zmq.EADDRINUSE else "")
            raise EndpointError(f"endpoint {endpoint}: cannot bind ({exc.strerror}{hint})") from None
        # the endpoint actually bound (resolves tcp://127.0.0.1:* to a port)
        self.bound_endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT) or endpoint
        self._packer = msgpack.Packer(use_bin_type=True)
        self.sent = {"pose": 0, "status": 0}
        self.dropped = 0
        self.subscriptions = 0
        self.unsubscriptions = 0

    def _setup_curve(self, secret_file: Path, clients: Path | None) -> None:
        import zmq.auth
        from zmq.auth.thread import ThreadAuthenticator

        try:
            public, secret = zmq.auth.load_certificate(str(secret_file))
        except (OSError, ValueError) as exc:
            raise EndpointError(f"{secret_file}: cannot load CURVE secret key ({exc})") from None
        if secret is None:
            raise EndpointError(f"{secret_file}: holds no secret key (give the .key_secret file)")
        self._auth = ThreadAuthenticator(self.context)
        self._auth.start()
        if clients is not None:
            count = check_client_keys(Path(clients))
            self._auth.configure_curve(domain="*", location=str(clients))
            log.info("CURVE on: %d authorised client key(s) from %s", count, clients)
        else:
            log.warning("CURVE without an authorised-keys folder (publisher.curve_clients / --curve-clients): the "
                        "stream is encrypted, but any client that knows this server's public key can subscribe")
            self._auth.configure_curve(domain="*", location=zmq.auth.CURVE_ALLOW_ANY)
        self._keys = (public, secret)
        self.secure(self.socket)

    @property
    def curve(self) -> bool:
        """Whether the stream (and the command socket) is encrypted."""
        return self._keys is not None

    def secure(self, socket: zmq.Socket) -> None:
        """Put `socket` (this publisher's or the command socket) under the stream's CURVE keys, if any."""
        if self._keys is None:
            return
        socket.curve_publickey, socket.curve_secretkey = self._keys
        socket.curve_server = True

    def _send(self, topic: bytes, payload: dict[str, Any], name: str) -> bool:
        try:
            self.socket.send_multipart([topic, self._packer.pack(payload)], flags=zmq.NOBLOCK, copy=True)
        except zmq.Again:
            self.dropped += 1
            return False
        self.sent[name] += 1
        return True

    def publish_payload(self, payload: dict[str, Any]) -> bool:
        """Send an already built pose payload (lets the caller time the publish call itself)."""
        return self._send(TOPIC_POSE, payload, "pose")

    def publish_status(self, status: dict[str, Any]) -> bool:
        return self._send(TOPIC_STATUS, {"v": SCHEMA_VERSION, **status}, "status")

    def poll_subscriptions(self) -> int:
        """Drain subscribe/unsubscribe notices; returns the number of new subscriptions seen."""
        new = 0
        while True:
            try:
                msg = self.socket.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return new
            if msg[:1] == b"\x01":
                self.subscriptions += 1
                new += 1
            elif msg[:1] == b"\x00":
                self.unsubscriptions += 1

    def wait_for_subscriber(self, timeout: float) -> bool:
        """Block up to `timeout` s until someone subscribes (tests, soak runs: lose no first frame)."""
        if self.subscriptions - self.unsubscriptions > 0:
            return True
        if self.socket.poll(int(timeout * 1000), zmq.POLLIN):
            self.poll_subscriptions()
        return self.subscriptions > 0

    def status(self) -> dict[str, Any]:
        self.poll_subscriptions()
        return {"endpoint": self.bound_endpoint, "sndhwm": self.sndhwm, "sent": dict(self.sent),
                "dropped": self.dropped, "subscriptions": max(0, self.subscriptions - self.unsubscriptions),
                "curve": self.curve}

    def close(self) -> None:
        if self.socket is not None and not self.socket.closed:
            self.socket.close()
        if self._auth is not None:
            self._auth.stop()
            self._auth = None
        if self._own_context:
            self.context.term()
