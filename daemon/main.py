"""prosipd and prosip-replay: the streaming daemon's command lines.

    prosipd --device /dev/ttyUSB0                       # hub protocol on a serial port
    prosipd --device mock                               # synthetic IMUs, no hardware
    prosipd --device head=witmotion:/dev/ttyUSB3 ...    # one-sensor devices, one per body site
    prosipd --config prosipd.toml --record session.prosiprec
    prosip-replay session.prosiprec [--speed 2 | --fast]

Subscribe to tcp://127.0.0.1:5555 (docs/PROTOCOL.md). SIGINT/SIGTERM stop cleanly: the recording is
flushed and closed, the sockets are closed. SIGUSR1 puts the body back at the origin (translation stage).
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from prosip.daemon.config import DaemonConfig, DeviceConfig, add_arguments, build_config, parse_device_arg
from prosip.errors import cli_entry


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


def run_daemon(cfg: DaemonConfig) -> int:
    """Build the pipeline (model + contract check, calibration, devices, sockets) and run it."""
    from prosip.daemon.pipeline import Pipeline

    setup_logging(cfg.log_level)
    pipeline = Pipeline(cfg)
    pipeline.open_sockets()  # bind errors surface here, before any device is touched

    def on_signal(signum, _frame) -> None:
        logging.getLogger("prosip.daemon").info("signal %s: stopping", signal.Signals(signum).name)
        pipeline.stop()

    def on_reset(signum, _frame) -> None:
        pipeline.reset_translation()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if hasattr(signal, "SIGUSR1"):  # the documented reset of the translation stage (docs/PROTOCOL.md)
        previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, on_reset)
    try:
        pipeline.run()
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_arguments(parser)
    return parser


@cli_entry("prosipd")
def main(argv: list[str] | None = None) -> int:
    parser = _parser("prosipd", "Stream SMPL poses from six IMUs over ZeroMQ (docs/PROTOCOL.md).")
    parser.add_argument("--device", action="append", default=[], metavar="[SITE=]SPEC",
                        help="device spec (repeatable): /dev/ttyUSB0 (hub), hub-usb:VID:PID, mock, replay:FILE, "
                             "witmotion:PORT, xsens:PORT, bno08x:PORT, slimevr-hid:VID:PID; SITE=SPEC maps a "
                             "one-sensor device to a body site")
    parser.add_argument("--list-devices", action="store_true",
                        help="list serial ports, HID and USB devices with the protocol each likely speaks, then exit")
    parser.add_argument("--probe", action="store_true",
                        help="with --list-devices: also listen on each serial port (nothing is written)")
    args = parser.parse_args(argv)
    if args.list_devices:
        from prosip.drivers.discovery import format_device_list, list_devices

        print(format_device_list(list_devices(probe=args.probe)))
        return 0
    devices = [parse_device_arg(d) for d in args.device]
    return run_daemon(build_config(args, devices))


@cli_entry("prosip-replay")
def replay_main(argv: list[str] | None = None) -> int:
    parser = _parser("prosip-replay", "Play a prosipd recording through the same pipeline as live data.")
    parser.add_argument("recording", type=Path, help="a recording made with prosipd --record")
    speed = parser.add_mutually_exclusive_group()
    speed.add_argument("--speed", type=float, default=1.0, help="playback speed (1 = real time)")
    speed.add_argument("--fast", action="store_true", help="as fast as possible")
    parser.add_argument("--loop", action="store_true", help="play the recording again and again")
    args = parser.parse_args(argv)
    options = {"speed": 0.0 if args.fast else args.speed, "loop": args.loop}
    devices = [DeviceConfig(spec=f"replay:{args.recording}", options=options)]
    return run_daemon(build_config(args, devices))


if __name__ == "__main__":
    sys.exit(main())
