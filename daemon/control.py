"""The daemon's command socket (protocol: prosip.control, docs/PROTOCOL.md "Commands").

A ROUTER socket beside the publisher, in its ZeroMQ context and under its security: the same loopback rule and,
when the stream is encrypted, the same CURVE server keys and authorised clients. The main loop polls it
without blocking (`take`), lets the pipeline act, and answers at once (`reply`): a request never waits for a
frame, and a malformed one is answered with an error without reaching the pipeline. ROUTER, not REP: a reply
to a client that does not read them is dropped instead of blocking the main loop (or, sent without blocking,
leaving a REP socket unable to take the next request), and a request of several frames is refused, not read
one frame at a time. Clients are REQ sockets (prosip-control) or DEALERs that send the empty delimiter frame.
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
        self.socket = publisher.context.socket(zmq.ROUTER)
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
        self._envelope: list[bytes] = []  # the routing frames of the request taken last

    def take(self) -> dict[str, Any] | None:
        """The next request waiting (None: none, or a run of malformed ones that waits for the next pass);
        malformed or unknown ones are answered here and skipped."""
        for _ in range(16):  # a flood of bad requests is served a few at a time, like good ones
            try:
                parts = self.socket.recv_multipart(flags=zmq.NOBLOCK)
            except zmq.Again:
                return None
            split = parts.index(b"") + 1 if b"" in parts else 1  # identity (and REQ's empty delimiter)
            self._envelope, body = parts[:split], parts[split:]
            request, problem = None, None
            if len(body) != 1:
                problem = f"a request is one message frame, not {len(body)}"
            else:
                try:
                    request = msgpack.unpackb(body[0], raw=False, strict_map_key=False)
                except Exception as exc:  # msgpack raises ValueError, TypeError (a list as a map key), …
                    problem = f"not a msgpack request ({str(exc) or type(exc).__name__})"
                else:
                    problem = request_problem(request)
            if problem is None:
                return request
            self.refused += 1
            if self.refused <= 10 or self.refused % 1000 == 0:  # a flood is logged, not written out line by line
                log.warning("command refused (%d so far): %s", self.refused, problem)
            name = request.get("command") if isinstance(request, dict) else None
            self.reply({"ok": False, "command": name if isinstance(name, str) else None, "error": problem})
        return None

    def reply(self, answer: dict[str, Any]) -> None:
        """Answer the request taken last (exactly one answer per request)."""
        if answer.get("ok"):
            self.served[answer["command"]] = self.served.get(answer["command"], 0) + 1
        try:  # ROUTER drops a reply to a client that is gone or whose queue is full; it never blocks
            self.socket.send_multipart([*self._envelope, self._packer.pack(answer)], flags=zmq.NOBLOCK)
        except zmq.ZMQError as exc:
            log.warning("command reply not sent (%s)", exc.strerror)

    def status(self) -> dict[str, Any]:
        return {"endpoint": self.bound_endpoint, "served": dict(self.served), "refused": self.refused}

    def close(self) -> None:
        if not self.socket.closed:
            self.socket.close()
