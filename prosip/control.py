"""The daemon's command protocol, shared by `prosipd` (the server) and its clients (docs/PROTOCOL.md, "Commands").

Beside its pose stream the daemon binds a command socket that answers as a ZeroMQ REP (a ROUTER,
prosip.daemon.control). A client (REQ) sends one msgpack map per request, ``{"command": NAME, ...}``, in one
message frame, and gets one map back: ``{"ok": true, "command": NAME, ...}`` or ``{"ok": false,
"command": NAME, "error": "one line"}``. The commands:

* ``reset``: the translation stage puts the body back at the origin with the next pose (as SIGUSR1 does, but
  from any client and on every platform);
* ``calibrate``: capture a new T-pose now (the user stands in it for `capture_seconds`) and switch to it; the
  poses go on with the old calibration meanwhile, and a refused capture keeps the old one;
* ``status``: the daemon's status message, as the `status` topic carries it;
* ``record`` (optional ``"name"``: a plain file name) and ``stop_recording``: a recording of the raw samples
  from now on, into the daemon's recordings folder (never over an existing file), and its end.

The socket is bound where the pose stream is, one port up (`control_endpoint_for`), with the same rules: loopback
only unless remote access is allowed, and the same CURVE keys when the stream is encrypted.
"""

from __future__ import annotations

from typing import Any

#: The commands a daemon answers, with what each does (the error for an unknown one lists them).
COMMANDS: dict[str, str] = {
    "reset": "put the body back at the origin (translation stage)",
    "calibrate": "capture a new T-pose now and switch to it",
    "status": "the daemon's status message",
    "record": "record from now on into the recordings folder (optional 'name': a file name)",
    "stop_recording": "close the recording being written",
}
#: How long a client waits for the daemon's answer before it says the daemon is not there.
REPLY_TIMEOUT_S = 3.0
#: Largest request a daemon reads (a command is a few bytes; anything larger is not a request).
MAX_REQUEST_BYTES = 4096


def control_endpoint_for(pose_endpoint: str) -> str:
    """Where the command socket of a daemon publishing on `pose_endpoint` is: one tcp port up, or a sibling
    ipc/inproc name (``tcp://127.0.0.1:5555`` -> ``tcp://127.0.0.1:5556``; a wildcard port stays a wildcard)."""
    scheme, _, rest = pose_endpoint.partition("://")
    if scheme == "tcp":
        host, _, port = rest.rpartition(":")
        if port.isdigit() and 0 < int(port) < 65535:
            return f"tcp://{host}:{int(port) + 1}"
        return f"tcp://{host}:*"
    return f"{pose_endpoint}.control" if scheme == "ipc" else f"{pose_endpoint}-control"


def request_problem(request: Any) -> str | None:
    """Why `request` (an unpacked msgpack value) is not a command this protocol knows; None when it is one."""
    if not isinstance(request, dict):
        return f"a request is a map with a 'command' key, got {type(request).__name__}"
    command = request.get("command")
    if not isinstance(command, str):
        return "a request is a map with a 'command' key naming the command"
    if command not in COMMANDS:
        return f"unknown command {command[:40]!r} (the commands: {', '.join(COMMANDS)})"
    return None
