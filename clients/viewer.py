"""prosip-view: a local web page that draws the daemon's pose stream live in 3D.

One asyncio process serves the bundled page (clients/static: index.html, app.js, three.js) and a
WebSocket at ``/ws`` on the same port; a bridge task subscribes to the daemon's ZeroMQ ``pose`` and
``status`` topics and forwards each message to every open page as JSON. A page that cannot keep up
skips frames instead of building a backlog, so the view never lags behind the body.
With ``--play FILE`` the bridge replays a captured pose stream (prosip-export-motion --capture)
instead of subscribing, looping, at the rate it was recorded.

The page's **Reset position**, **Calibrate (T-pose)** and **Record** / **Stop recording** buttons send
``{"type": "command", "command": "reset"|"calibrate"|"record"|"stop_recording"}`` over the same WebSocket;
the bridge forwards the command alone (any other field the page sends is dropped: a page never names a
recording, so it cannot choose a path on the daemon's machine) to the daemon's command socket
(prosip.control, ``--control``; beside the stream by default) off the event loop, so a slow daemon never
stalls the stream, and answers that page alone with ``{"type": "command_result", ...}`` (the daemon's
answer, or ``ok: false`` with the reason: no daemon answered, a command the page may not send, or no
daemon at all when a capture file plays).

Privacy: the stream (poses, and a status that names the model and recording paths) is for this
machine's user only. Every HTTP request must name a loopback host in its ``Host`` header (127.0.0.1,
localhost, [::1]; DNS-rebinding pages send their own name and are refused with 403), and a WebSocket
handshake that carries an ``Origin`` (every browser sends one) must come from the viewer's own page,
so another site open in the browser cannot read ``ws://127.0.0.1:8765/ws``. ``--allow-host`` and
``--allow-origin`` add names; serving on anything but loopback needs ``--allow-remote`` (as
``prosipd --allow-remote``) and is logged as a warning.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import ipaddress
import json
import logging
import mimetypes
import subprocess
import sys
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np
import zmq
import zmq.asyncio
from websockets.asyncio.server import ServerConnection, broadcast, serve
from websockets.datastructures import Headers
from websockets.exceptions import ConnectionClosed
from websockets.http11 import Request, Response

from prosip.cli import add_version_argument, positive_float
from prosip.clients.control import send_command
from prosip.clients.posestream import (
    DEFAULT_ENDPOINT,
    CurveKeys,
    add_stream_arguments,
    curve_from_args,
    decode_pose,
    open_subscriber,
    read_capture,
    split_message,
)
from prosip.control import REPLY_TIMEOUT_S, control_endpoint_for
from prosip.errors import ContractError, ProsipError, cli_entry
from prosip.features import local_to_global
from prosip.rotations import matrix_to_quat
from prosip.skeleton import FPS, JOINT_NAMES, PARENTS, SENSOR_JOINTS, SENSOR_SITES

log = logging.getLogger("prosip-view")

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: A page whose socket holds more than this many unsent bytes skips frames until it drains.
MAX_CLIENT_BACKLOG = 256 * 1024
_STATIC_TYPES = {".js": "text/javascript", ".html": "text/html", ".css": "text/css", ".png": "image/png",
                 ".ico": "image/x-icon"}
#: Longest request path served (anything longer is a 414, never a traceback).
MAX_PATH_LENGTH = 1024
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1")
#: The daemon commands the page may send (prosip.control.COMMANDS has more; `status` reaches the page anyway).
#: Each is forwarded without fields: `record` never carries a page's `name` (the daemon names the file).
PAGE_COMMANDS = ("reset", "calibrate", "record", "stop_recording")
#: Why the page's command buttons are off when the viewer plays a capture file.
NO_DAEMON_CAPTURE = "no daemon: this viewer plays a capture file"
NO_CONTROL = "no daemon command socket for this viewer"


@dataclass(frozen=True)
class ControlTarget:
    """The daemon's command socket the page's buttons reach: its endpoint, the stream's CURVE keys, how long
    to wait for an answer."""

    endpoint: str
    curve: CurveKeys | None = None
    timeout_s: float = REPLY_TIMEOUT_S


def is_loopback_host(host: str) -> bool:
    host = host.strip("[]").lower()
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _host_name(value: str) -> str:
    """'127.0.0.1:8765' -> '127.0.0.1', '[::1]:8765' -> '::1', 'LocalHost' -> 'localhost'."""
    value = value.strip().lower()
    if value.startswith("["):
        return value[1:].split("]", 1)[0]
    return value.rsplit(":", 1)[0] if value.count(":") == 1 else value


class AccessPolicy:
    """Which Host headers and Origins may reach the page and the stream (see the module docstring)."""

    def __init__(self, extra_hosts: tuple[str, ...] = (), extra_origins: tuple[str, ...] = ()) -> None:
        self.hosts = {*LOOPBACK_NAMES, *(_host_name(h) for h in extra_hosts)}
        self.extra_origins = {o.rstrip("/").lower() for o in extra_origins}
        self.port: int | None = None
        self.refused = 0

    def bind(self, host: str, port: int) -> None:
        """Called once the server listens: its own address is an allowed name too."""
        self.port = port
        if host not in ("", "0.0.0.0", "::"):
            self.hosts.add(_host_name(f"[{host}]" if ":" in host else host))

    def origins(self) -> set[str]:
        own = set()
        for host in self.hosts:
            shown = f"[{host}]" if ":" in host else host
            own.add(f"http://{shown}:{self.port}")
            if self.port == 80:
                own.add(f"http://{shown}")
        return own | self.extra_origins

    def problem(self, request: Request) -> str | None:
        """Why this request is refused (None: allowed)."""
        host = request.headers.get("Host")
        if host is None or _host_name(host) not in self.hosts:
            return f"Host {str(host)[:80]!r} is not this viewer's"
        origin = request.headers.get("Origin")
        if (origin is not None and request.path.split("?", 1)[0] == "/ws"
                and origin.rstrip("/").lower() not in self.origins()):
            return f"Origin {origin[:80]!r} is not this viewer's page"
        return None


def static_dir() -> Path:
    """The bundled page and JavaScript (package data of prosip.clients)."""
    return Path(str(resources.files("prosip.clients") / "static"))


def pose_to_browser(payload: dict, sent_ms: float) -> dict:
    """A validated pose payload -> what the page draws: joints (metres, M), global quaternions, stale.

    Global joint quaternions (x, y, z, w as three.js wants them) let the page orient sensor markers
    and, with a mesh, skin it; joint positions are rounded to 0.1 mm to keep messages small.
    """
    frame = decode_pose(payload)
    glob = local_to_global(frame.local_rot)
    quat_wxyz = matrix_to_quat(glob)
    return {
        "type": "pose",
        "seq": frame.seq,
        "t": frame.time,
        "joints": np.round(frame.joints, 4).ravel().tolist(),
        "quats": np.round(quat_wxyz[:, [1, 2, 3, 0]], 5).ravel().tolist(),
        "trans": None if frame.root_pos is None else np.round(frame.root_pos, 4).tolist(),
        "contact": None if frame.contact is None else np.round(frame.contact, 3).tolist(),
        "stale": [bool(s) for s in frame.stale],
        "latency_ms": frame.latency_ms if np.isfinite(frame.latency_ms) else None,
        "sent_ms": sent_ms,
    }


def mesh_payload(smpl_path: Path) -> bytes:
    """An SMPL model file -> the JSON the page skins on the GPU (three.js SkinnedMesh).

    Vertices of the mean shape, faces, rest joints, and the four largest skinning weights per vertex
    (renormalised; SMPL's weights are concentrated on at most four joints in practice). Loaded with
    prosip.motion.body.load_smpl (the restricted unpickler for the official .pkl, or an .npz).
    """
    from prosip.motion.body import load_smpl

    body = load_smpl(smpl_path)
    if body.faces is None:
        raise ProsipError(f"{smpl_path}: the SMPL model has no faces ('f'); cannot draw a mesh")
    weights = np.asarray(body.weights, dtype=np.float64)
    top = np.argsort(-weights, axis=1)[:, :4]
    top_w = np.take_along_axis(weights, top, axis=1)
    top_w = top_w / np.maximum(top_w.sum(axis=1, keepdims=True), 1e-12)
    payload = {
        "name": smpl_path.name,
        "vertices": np.round(body.v_shaped, 5).ravel().tolist(),
        "faces": np.asarray(body.faces, dtype=np.int64).ravel().tolist(),
        "rest_joints": np.round(body.rest_joints, 5).ravel().tolist(),
        "skin_index": top.ravel().tolist(),
        "skin_weight": np.round(top_w, 4).ravel().tolist(),
    }
    return json.dumps(payload).encode()


def json_safe(value):
    """A msgpack-decoded value with NaN/inf replaced by None and bytes by text (JSON has neither)."""
    if isinstance(value, float):
        return value if np.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    return value


def hello_message(source: str, mesh: bool = False, control: bool = False, control_note: str | None = None) -> dict:
    """What the page needs to build the body: the skeleton and sensor layout, from prosip.skeleton.

    `control`: whether its command buttons reach a daemon; `control_note` says why not when they do not.
    """
    return {
        "type": "hello",
        "source": source,
        "mesh": mesh,
        "control": control,
        "control_note": None if control else (control_note or NO_CONTROL),
        "joint_names": list(JOINT_NAMES),
        "parents": list(PARENTS),
        "sensor_sites": list(SENSOR_SITES),
        "sensor_joints": list(SENSOR_JOINTS),
    }


class Bridge:
    """Fans messages from one pose source out to every connected page, and forwards the pages' commands.

    `control`: the daemon's command socket (None: the buttons are off, and a command is answered with
    `no_control`, the reason).
    """

    def __init__(self, source: str, mesh: bytes | None = None, control: ControlTarget | None = None,
                 no_control: str = NO_CONTROL) -> None:
        self.source = source
        self.mesh = mesh
        self.control = control
        self.no_control = no_control
        self.clients: set[ServerConnection] = set()
        self.forwarded = 0
        self.rejected = 0
        self.ignored = 0  # page messages that are not commands
        self.commands: dict[str, int] = {}  # commands forwarded to the daemon, by name
        self.last_status: dict | None = None

    def publish(self, topic: str, payload: dict) -> None:
        now_ms = time.time() * 1000.0
        if topic == "pose":
            try:
                message = pose_to_browser(payload, now_ms)
            except ContractError as exc:
                self.rejected += 1
                if self.rejected in (1, 10, 100) or self.rejected % 1000 == 0:
                    log.warning("dropping a malformed pose message (%d so far): %s", self.rejected, exc)
                return
            self.forwarded += 1
        elif topic == "status":
            message = {"type": "status", "status": json_safe(payload), "sent_ms": now_ms}
            self.last_status = message
        else:
            return
        text = json.dumps(message, default=str, allow_nan=False)
        for client in list(self.clients):
            transport = client.transport
            if transport is None or transport.is_closing():
                continue
            if transport.get_write_buffer_size() > MAX_CLIENT_BACKLOG:
                continue  # this page is behind: skip the frame rather than queue it
            with contextlib.suppress(ConnectionClosed, RuntimeError):
                broadcast([client], text)

    async def handle(self, connection: ServerConnection) -> None:
        self.clients.add(connection)
        try:
            hello = hello_message(self.source, mesh=self.mesh is not None, control=self.control is not None,
                                  control_note=self.no_control)
            await connection.send(json.dumps(hello))
            if self.last_status is not None:
                await connection.send(json.dumps(self.last_status, default=str))
            async for raw in connection:  # one command at a time per page; other pages are not held up
                result = await self.page_message(raw)
                if result is not None:
                    await connection.send(json.dumps(result, default=str, allow_nan=False))
        except ConnectionClosed:
            pass
        finally:
            self.clients.discard(connection)

    def _ignore(self, why: str) -> None:
        self.ignored += 1
        (log.warning if self.ignored == 1 else log.debug)(
            "ignoring a page message (%d so far; only commands are read): %s", self.ignored, why)

    async def page_message(self, raw: str | bytes) -> dict | None:
        """A message from the page -> the `command_result` to send it back (None: ignored, not a command).

        Only the command's name is forwarded; every other field of the page's message is dropped.
        """
        if not isinstance(raw, str):
            self._ignore("a binary message")
            return None
        try:
            message = json.loads(raw)
        except ValueError:
            self._ignore(f"not JSON: {raw[:40]!r}")
            return None
        if not isinstance(message, dict) or message.get("type") != "command":
            self._ignore(f"not a command: {raw[:40]!r}")
            return None
        command = message.get("command")
        name = command[:40] if isinstance(command, str) else None
        if command not in PAGE_COMMANDS:
            return {"type": "command_result", "ok": False, "command": name,
                    "error": f"the page may send only these commands: {', '.join(PAGE_COMMANDS)}"}
        extra = sorted(str(k)[:40] for k in message if k not in ("type", "command"))
        if extra:
            log.debug("%s from the page: not forwarding its fields %s", command, ", ".join(extra))
        return {**(await self.forward(command)), "type": "command_result"}

    async def forward(self, command: str) -> dict:
        """The daemon's answer to `command` (sent with no fields), or ok: false with why there is none (never
        raises)."""
        if self.control is None:
            return {"ok": False, "command": command, "error": self.no_control}
        target = self.control
        try:
            answer = await asyncio.to_thread(send_command, target.endpoint, command, target.curve, target.timeout_s)
        except ProsipError as exc:  # NoDaemonError: nobody answered within the timeout
            return {"ok": False, "command": command, "error": str(exc)}
        except Exception as exc:  # an odd answer must not end the page's connection
            log.warning("%s from %s: unreadable answer: %s", command, target.endpoint, exc)
            return {"ok": False, "command": command, "error": f"{target.endpoint}: unreadable answer ({exc})"}
        self.commands[command] = self.commands.get(command, 0) + 1
        answer = json_safe(answer)
        answer.setdefault("command", command)
        return answer


async def zmq_messages(endpoint: str, curve: CurveKeys | None = None) -> AsyncIterator[tuple[str, dict]]:
    """Messages from the daemon, forever (ZeroMQ reconnects by itself when the daemon restarts)."""
    ctx = zmq.asyncio.Context.instance()
    sock = open_subscriber(ctx, endpoint, curve)  # type: ignore[arg-type]
    try:
        while True:
            message = split_message(await sock.recv_multipart())
            if message is not None:
                yield message
    finally:
        sock.close()


async def capture_messages(path: Path, loop_forever: bool = True) -> AsyncIterator[tuple[str, dict]]:
    """Replay a capture file's pose messages at their recorded pace (60 Hz when times are missing)."""
    payloads = read_capture(path).payloads
    times = np.array([p["t"] for p in payloads])
    steps = np.diff(times, prepend=times[0])
    steps = np.where((steps > 0) & (steps < 1.0), steps, 1.0 / FPS)
    seq_offset = 0
    while True:
        started = time.monotonic()
        elapsed = 0.0
        for payload, step in zip(payloads, steps, strict=True):
            elapsed += float(step)
            delay = started + elapsed - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            yield "pose", {**payload, "seq": payload["seq"] + seq_offset}
        if not loop_forever:
            return
        seq_offset += payloads[-1]["seq"] - payloads[0]["seq"] + 1


async def pump(bridge: Bridge, messages: AsyncIterator[tuple[str, dict]]) -> None:
    """Forward every message; one that cannot be forwarded is logged and skipped, never fatal."""
    async for topic, payload in messages:
        try:
            bridge.publish(topic, payload)
        except Exception:  # a viewer must outlive any single odd message
            log.exception("could not forward a %s message", topic)


def _plain(status: int, reason: str, text: str) -> Response:
    return Response(status, reason, Headers([("Content-Type", "text/plain")]), text.encode() + b"\n")


def static_response(request: Request, root: Path, mesh: bytes | None = None) -> Response | None:
    """Serve files of the static folder (and /mesh.json) over plain HTTP; None lets the /ws upgrade go ahead."""
    path = request.path.split("?", 1)[0]
    if len(path) > MAX_PATH_LENGTH:
        return _plain(414, "URI Too Long", "request path too long")
    if path == "/ws":
        return None
    if path == "/mesh.json" and mesh is not None:
        return Response(200, "OK", Headers([("Content-Type", "application/json")]), mesh)
    name = "index.html" if path in ("/", "/index.html") else path.lstrip("/")
    try:
        file = (root / name).resolve()
        found = root.resolve() in file.parents and file.is_file()
    except (OSError, ValueError):  # a name too long for the file system, a NUL byte, …
        found = False
    if not found:
        return _plain(404, "Not Found", "not found")
    kind = _STATIC_TYPES.get(file.suffix) or mimetypes.guess_type(file.name)[0] or "application/octet-stream"
    headers = Headers([("Content-Type", kind), ("Cache-Control", "no-cache")])
    return Response(200, "OK", headers, file.read_bytes())


async def run_viewer(host: str, port: int, messages: AsyncIterator[tuple[str, dict]], source: str,
                     on_ready: Callable[[str], None] | None = None, mesh: bytes | None = None,
                     policy: AccessPolicy | None = None, control: ControlTarget | None = None,
                     no_control: str = NO_CONTROL) -> None:
    """Serve the page and bridge `messages` to it until cancelled; `on_ready` gets the page's URL.

    `mesh` (from `mesh_payload`) makes the page draw the skinned SMPL mesh over the skeleton. `policy`
    decides which Host headers and Origins are served (default: loopback names and the page's own origin).
    `control`: the daemon's command socket for the page's buttons (None: they are off; `no_control` says why).
    """
    bridge = Bridge(source, mesh, control, no_control)
    root = static_dir()
    policy = policy or AccessPolicy()

    def process_request(connection: ServerConnection, request: Request) -> Response | None:
        problem = policy.problem(request)
        if problem is not None:
            policy.refused += 1
            if policy.refused in (1, 10, 100) or policy.refused % 1000 == 0:
                log.warning("refused a request for %s (%d so far): %s", request.path[:80], policy.refused, problem)
            return _plain(403, "Forbidden", f"forbidden: {problem}")
        return static_response(request, root, mesh)

    try:
        server = await serve(bridge.handle, host, port, process_request=process_request,
                             ping_interval=5, ping_timeout=10, max_size=1 << 16)
    except OSError as exc:
        raise ProsipError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    async with server:
        bound = server.sockets[0].getsockname()
        policy.bind(bound[0], bound[1])
        url_host = f"[{bound[0]}]" if ":" in bound[0] else bound[0]
        url = f"http://{url_host}:{bound[1]}/"
        print(f"prosip-view: open {url}  (source: {source})", flush=True)
        if on_ready is not None:
            on_ready(url)
        await pump(bridge, messages)


def launch(endpoint: str = DEFAULT_ENDPOINT, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
           timeout_s: float = 30.0, play: Path | None = None, control: str | None = None,
           commands: bool = True) -> tuple[subprocess.Popen, str]:
    """Start `prosip-view` as a child process (e.g. next to the daemon in `make run`); returns it and its URL.

    `play`: a captured pose stream to play in a loop instead of subscribing to `endpoint`. `control`: the
    daemon's command socket for the page's buttons (default: beside `endpoint`, one port up; pass the
    daemon's bound one when it may be elsewhere); `commands=False`: the daemon has none, the buttons are off.
    The child's output goes to a temporary file (a pipe nobody reads would stall it once full).
    """
    source = ["--play", str(play)] if play is not None else ["--endpoint", endpoint]
    if play is None and not commands:
        source.append("--no-control")
    elif play is None and control is not None:
        source += ["--control", control]
    log_file = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (the child writes to it for its whole life)
    proc = subprocess.Popen([sys.executable, "-m", "prosip.clients.viewer", *source, "--host", host,
                             "--port", str(port)], stdout=log_file, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        log_file.seek(0)
        text = log_file.read()
        for line in text.splitlines():
            if line.startswith("prosip-view: open "):
                return proc, line.split()[2]
        if proc.poll() is not None:
            last = text.strip().splitlines()[-1] if text.strip() else f"exit {proc.returncode}"
            raise ProsipError(f"prosip-view exited: {last}")
        time.sleep(0.05)
    proc.kill()
    raise ProsipError(f"prosip-view did not start within {timeout_s:g} s")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prosip-view", description=__doc__.splitlines()[0])
    add_version_argument(parser)
    add_stream_arguments(parser)
    parser.add_argument("--host", default=DEFAULT_HOST, help="address to serve the page on (loopback by default)")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT, help="HTTP/WebSocket port (0: any free port)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="allow --host other than loopback (the stream becomes reachable from other machines)")
    parser.add_argument("--allow-host", action="append", default=[], metavar="NAME",
                        help="also accept this name in the Host header (repeatable; default: loopback names only)")
    parser.add_argument("--allow-origin", action="append", default=[], metavar="ORIGIN",
                        help="also accept WebSocket connections from this page origin, e.g. http://myhost:8765")
    parser.add_argument("--smpl", type=Path, metavar="MODEL",
                        help="SMPL model file (.pkl or .npz): draw the skinned mesh instead of capsules")
    parser.add_argument("--play", type=Path, metavar="CAPTURE",
                        help="replay a captured pose stream (.posestream) in a loop instead of subscribing")
    parser.add_argument("--control", metavar="ENDPOINT",
                        help="the daemon's command socket, for the page's Reset position, Calibrate and Record "
                             "buttons (default: the --endpoint's port + 1, as prosipd binds it; same CURVE keys)")
    parser.add_argument("--no-control", action="store_true",
                        help="no commands: the page's Reset position, Calibrate and Record buttons are off")
    parser.add_argument("--control-timeout", type=positive_float, default=REPLY_TIMEOUT_S, metavar="SECONDS",
                        help=f"how long a command waits for the daemon's answer (default {REPLY_TIMEOUT_S:g})")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


def control_from_args(args: argparse.Namespace, curve: CurveKeys | None) -> tuple[ControlTarget | None, str]:
    """Where the page's commands go (None: nowhere) and, when nowhere, why."""
    if args.play is not None:
        if args.control is not None:
            log.warning("--control %s: unused, a capture file plays (no daemon to command)", args.control)
        return None, NO_DAEMON_CAPTURE
    if args.no_control:
        return None, "commands are off (prosip-view --no-control)"
    return ControlTarget(args.control or control_endpoint_for(args.endpoint), curve, args.control_timeout), ""


@cli_entry("prosip-view")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(message)s")
    if not args.verbose:
        logging.getLogger("websockets").setLevel(logging.WARNING)  # we print the address ourselves
    if not 0 <= args.port <= 65535:
        raise ProsipError(f"--port {args.port} is not a TCP port (0..65535)")
    if not is_loopback_host(args.host):
        if not args.allow_remote:
            raise ProsipError(f"--host {args.host}: not a loopback address; serving the pose stream to other "
                              "machines needs --allow-remote")
        log.warning("serving on %s: the page and the pose stream are reachable from other machines", args.host)
    for origin in args.allow_origin:
        if not origin.startswith(("http://", "https://")):
            raise ProsipError(f"--allow-origin {origin!r}: expected http://HOST:PORT or https://HOST")
    policy = AccessPolicy(tuple(args.allow_host), tuple(args.allow_origin))
    if args.play is not None:
        damage = read_capture(args.play).damage()  # fail now, with the file's name, not inside the event loop
        if damage:
            log.warning("%s: playing the intact poses; %s", args.play, damage)
        messages, source, curve = capture_messages(args.play), f"capture {args.play}", None
    else:
        curve = curve_from_args(args)  # the stream's keys serve the command socket too
        messages, source = zmq_messages(args.endpoint, curve), args.endpoint
    control, no_control = control_from_args(args, curve)
    mesh = mesh_payload(args.smpl) if args.smpl is not None else None
    asyncio.run(run_viewer(args.host, args.port, messages, source, mesh=mesh, policy=policy, control=control,
                           no_control=no_control or NO_CONTROL))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
