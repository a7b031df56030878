"""The daemon's command socket (protocol: prosip.control, docs/PROTOCOL.md "Commands").

A REP socket beside the publisher, in its ZeroMQ context and under its security: the same loopback rule and,
when the stream is encrypted, the same CURVE server keys and authorised clients. The main loop polls it
without blocking (`take`), lets the pipeline act, and answers at once (`reply`): a request never waits for a
frame, and a malformed one is answered with an error without reaching the pipeline.
"""

from __future__ import annotations

import logging
from typing import Any

import msgpack
import zmq

from prosip.control import MAX_REQUEST_BYTES, request_problem
from prosip.daemon.publisher import EndpointError, Publisher, check_endpoint

log = logging.getLogger("prosip.daemon.control")


class ControlServer:
    """Binds the command endpoint; `take()` returns the next valid request (answering bad ones itself)."""

    def __init__(self, endpoint: str, publisher: Publisher, allow_remote: bool = False) -> None:
        check_endpoint(endpoint, allow_remote, publisher.curve, what="command endpoint")
        self.socket = publisher.context.socket(zmq.REP)
        self.socket.setsockopt(zmq.LINGER, 0)
        self.socket.setsockopt(zmq.MAXMSGSIZE, MAX_REQUEST_BYTES)
        publisher.secure(self.socket)
        try:
            self.socket.bind(endpoint)
        except zmq.ZMQError as exc:
            self.socket.close()
            raise EndpointError(f"command endpoint {endpoint}: cannot bind ({exc.strerror}; another prosipd? "
                                "--control ENDPOINT or --no-control)") from None
        self.bound_endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT) or endpoint
        self._packer = msgpack.Packer(use_bin_type=True)
        self.served: dict[str, int] = {}
        self.refused = 0

    def take(self) -> dict[str, Any] | None:
        """The next request waiting (None: none); malformed or unknown ones are answered here and skipped."""
        while True:
            try:
                raw = self.socket.recv(flags=zmq.NOBLOCK)
            except zmq.Again:
                return None
            try:
                request = msgpack.unpackb(raw, raw=False, strict_map_key=False)
            except (ValueError, msgpack.UnpackException) as exc:
                request, problem = None, f"not a msgpack request ({str(exc) or type(exc).__name__})"
            else:
                problem = request_problem(request)
            if problem is None:
                return request
            self.refused += 1
            log.warning("command refused: %s", problem)
            name = request.get("command") if isinstance(request, dict) else None
            self.reply({"ok": False, "command": name if isinstance(name, str) else None, "error": problem})

    def reply(self, answer: dict[str, Any]) -> None:
        """Answer the request taken last (REP: exactly one answer per request)."""
        if answer.get("ok"):
            self.served[answer["command"]] = self.served.get(answer["command"], 0) + 1
        self.socket.send(self._packer.pack(answer))

    def status(self) -> dict[str, Any]:
        return {"endpoint": self.bound_endpoint, "served": dict(self.served), "refused": self.refused}

    def close(self) -> None:
        if not self.socket.closed:
            self.socket.close()
