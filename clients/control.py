"""prosip-control: send the daemon a command (protocol: prosip.control; docs/PROTOCOL.md, "Commands").

    prosip-control reset                 # the body back at the origin (translation stage)
    prosip-control calibrate             # stand in a T-pose: a new calibration from the next seconds (waits
                                         # for the outcome with a progress bar; --no-wait returns at once)
    prosip-control status                # the daemon's status message, as JSON
    prosip-control record [NAME]         # record the raw samples from now on (into the daemon's folder)
    prosip-control stop_recording        # close that recording

The daemon's command socket is beside its pose stream, one port up; `--endpoint` is the pose stream's (as for
every client), `--control` the command socket's when it was moved. Exit 0 when the daemon did it, 1 when it
answered that it cannot, or refused the T-pose it captured (the reason on one line), 2 when no daemon answered.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

import msgpack
import zmq

from prosip.cli import add_version_argument, positive_float, progress_bar
from prosip.clients.posestream import CurveKeys, add_stream_arguments, curve_from_args
from prosip.control import COMMANDS, REPLY_TIMEOUT_S, control_endpoint_for
from prosip.errors import ProsipError, cli_entry


class NoDaemonError(ProsipError):
    """No answer on the command endpoint (no daemon there, or one without a command socket)."""


def send_command(endpoint: str, command: str, curve: CurveKeys | None = None,
                 timeout_s: float = REPLY_TIMEOUT_S, context: zmq.Context | None = None,
                 **fields: Any) -> dict[str, Any]:
    """One request (`fields` beside the command, e.g. a recording's `name`), one answer (the daemon's map:
    `ok`, `command`, `error` or the command's fields)."""
    ctx = context or zmq.Context.instance()
    sock = ctx.socket(zmq.REQ)
    sock.setsockopt(zmq.LINGER, 0)
    if curve is not None:
        curve.secure(sock)
    try:
        sock.connect(endpoint)
        sock.send(msgpack.packb({"command": command, **fields}, use_bin_type=True))
        if not sock.poll(int(timeout_s * 1000), zmq.POLLIN):
            raise NoDaemonError(f"no answer from {endpoint} within {timeout_s:g} s (is prosipd running, with its "
                                "command socket there? see --control)")
        answer = msgpack.unpackb(sock.recv(), raw=False)
    except zmq.ZMQError as exc:
        raise NoDaemonError(f"{endpoint}: {exc}") from None
    finally:
        sock.close()
    if not isinstance(answer, dict) or "ok" not in answer:
        raise ProsipError(f"{endpoint}: the answer is not a prosip command reply")
    return answer


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prosip-control", description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter,
                                     epilog="commands:\n" + "\n".join(f"  {k:10s} {v}" for k, v in COMMANDS.items()))
    add_version_argument(parser)
    parser.add_argument("command", choices=list(COMMANDS), help="what the daemon should do")
    parser.add_argument("name", nargs="?", help="record: the recording's file name (default: from the date and time)")
    add_stream_arguments(parser)
    parser.add_argument("--control", metavar="ENDPOINT",
                        help="the daemon's command socket (default: the --endpoint's port + 1, as prosipd binds it)")
    parser.add_argument("--timeout", type=positive_float, default=REPLY_TIMEOUT_S, metavar="SECONDS",
                        help=f"how long to wait for the answer (default {REPLY_TIMEOUT_S:g})")
    parser.add_argument("--no-wait", action="store_true",
                        help="calibrate: return once the capture has started, not when it has ended")
    return parser


def wait_for_calibration(endpoint: str, curve: CurveKeys | None, before: int, needed: int,
                         timeout_s: float) -> tuple[bool, str]:
    """Follow a T-pose capture through `status` until it ends: (switched to it, what happened), with a
    progress bar of the frames captured. `before` is the daemon's `recalibrations` before the command."""
    deadline = time.monotonic() + max(needed / 20.0, 10.0)  # a capture at 60 Hz, with room for a busy daemon
    with progress_bar(total=needed, desc="T-pose", unit="frame") as bar:
        while time.monotonic() < deadline:
            cal = send_command(endpoint, "status", curve, timeout_s)["status"]["calibration"]
            capturing = cal.get("capturing")
            if capturing is None:
                if cal.get("recalibrations", before) > before:
                    bar.update(needed - bar.n)
                    return True, f"calibrated ({cal.get('from')})"
                return False, f"T-pose refused, the calibration in use is kept: {cal.get('last_error')}"
            bar.update(max(0, int(capturing["frames"]) - bar.n))
            time.sleep(0.1)
    return False, "the T-pose capture did not end in time (is the daemon receiving data?)"


@cli_entry("prosip-control")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    endpoint = args.control or control_endpoint_for(args.endpoint)
    if args.name is not None and args.command != "record":
        raise ProsipError(f"{args.command} takes no name (only record does)")
    fields = {"name": args.name} if args.name is not None else {}
    curve = curve_from_args(args)
    try:
        recalibrations = 0
        if args.command == "calibrate" and not args.no_wait:  # to tell a new calibration from the old one
            recalibrations = send_command(endpoint, "status", curve, args.timeout)["status"]["calibration"].get(
                "recalibrations", 0)
        answer = send_command(endpoint, args.command, curve, args.timeout, **fields)
    except NoDaemonError as exc:
        print(f"prosip-control: error: {exc}", file=sys.stderr)
        return 2
    if not answer.get("ok"):
        print(f"prosip-control: {args.command}: {answer.get('error', 'refused')}", file=sys.stderr)
        return 1
    if args.command == "status":
        print(json.dumps(answer.get("status"), indent=2, default=str))
    elif args.command == "calibrate":
        print(f"calibrating: stand still in a T-pose for {answer.get('seconds', 0):g} s", flush=True)
        if not args.no_wait:
            done, what = wait_for_calibration(endpoint, curve, recalibrations, int(answer["frames_needed"]),
                                              args.timeout)
            print(what if done else f"prosip-control: calibrate: {what}", file=sys.stdout if done else sys.stderr)
            return 0 if done else 1
    elif args.command == "record":
        print(f"recording to {answer.get('path')} (the daemon's machine; prosip-control stop_recording ends it)")
    elif args.command == "stop_recording":
        print(f"recording {answer.get('path')} closed: {answer.get('records')} records")
    else:
        print("reset: the body is back at the origin")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
