"""prosipd and prosip-replay: the streaming daemon's command lines.

    prosipd --device /dev/ttyUSB0                       # hub protocol on a serial port
    prosipd --device mock                               # synthetic IMUs, no hardware
    prosipd --device head=witmotion:/dev/ttyUSB3 ...    # one-sensor devices, one per body site
    prosipd --config prosipd.toml --record session.prosiprec
    prosip-replay session.prosiprec [--speed 2 | --fast]

Subscribe to tcp://127.0.0.1:5555 (docs/PROTOCOL.md). SIGINT/SIGTERM stop cleanly: the recording is
flushed and closed, the sockets are closed. Whatever the pipeline is doing, a signal always ends the
process: if the main loop has not stopped `STOP_GRACE_S` after the first signal (or at a second
signal, not the same one repeated within `REPEAT_WINDOW_S`) the main thread is interrupted
(KeyboardInterrupt: shutdown still closes the recording), and
`STOP_GRACE_S` after that the process exits at once (`os._exit`, exit code 128 + signal). Records
reach the kernel as they are written, so even then nothing recorded is lost. SIGUSR1 puts the body back at the
origin (translation stage).
"""

from __future__ import annotations

import _thread
import argparse
import logging
import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING

from prosip.cli import add_version_argument, non_negative_float
from prosip.daemon.config import DaemonConfig, DeviceConfig, add_arguments, build_config, parse_device_arg
from prosip.errors import InputFileError, cli_entry
from prosip.skeleton import NUM_SENSORS

if TYPE_CHECKING:
    from prosip.daemon.pipeline import Pipeline

#: Seconds a stop request waits for the main loop before escalating (interrupt, then exit).
STOP_GRACE_S = 5.0
#: A second delivery of the same signal this soon is the same request: `timeout` (and a shell's job control)
#: signals the process and then its process group, so one `timeout 60 prosipd` stop arrives twice.
REPEAT_WINDOW_S = 0.5


def setup_logging(level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s", force=True)


def run_daemon(cfg: DaemonConfig, report: Callable[[Pipeline], int] | None = None) -> int:
    """Build the pipeline (model + contract check, calibration, devices, sockets) and run it.

    `report` (prosip-replay) looks at the stopped pipeline and gives the exit code.
    """
    from prosip.daemon.pipeline import Pipeline

    setup_logging(cfg.log_level)
    pipeline = Pipeline(cfg)
    pipeline.open_sockets()  # bind errors surface here, before any device is touched

    log = logging.getLogger("prosip.daemon")
    finished = threading.Event()
    signals: list[tuple[int, float]] = []  # (signal, when)

    def watchdog(signum: int) -> None:
        """Escalate when the main loop does not notice the stop request (a bug, a wedged stage)."""
        if finished.wait(STOP_GRACE_S):
            return
        log.error("still running %.1f s after %s: interrupting the main loop", STOP_GRACE_S,
                  signal.Signals(signum).name)
        _thread.interrupt_main()
        if finished.wait(STOP_GRACE_S):
            return
        log.error("still running: exiting now")
        logging.shutdown()
        os._exit(128 + signum)

    def on_signal(signum, _frame) -> None:
        now = time.monotonic()
        if signals and signals[-1][0] == signum and now - signals[-1][1] < REPEAT_WINDOW_S:
            return
        signals.append((signum, now))
        if len(signals) > 1:
            log.warning("signal %s again: interrupting", signal.Signals(signum).name)
            raise KeyboardInterrupt
        log.info("signal %s: stopping", signal.Signals(signum).name)
        pipeline.stop()
        threading.Thread(target=watchdog, args=(signum,), name="stop-watchdog", daemon=True).start()

    def on_reset(signum, _frame) -> None:
        pipeline.reset_translation()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    if hasattr(signal, "SIGUSR1"):  # the documented reset of the translation stage (docs/PROTOCOL.md)
        previous[signal.SIGUSR1] = signal.signal(signal.SIGUSR1, on_reset)
    try:
        pipeline.run()
    finally:
        finished.set()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    _report_replays(pipeline, log, stopped=bool(signals))
    if report is not None:
        return report(pipeline)
    return recording_exit_code(pipeline, "prosipd")


def recording_exit_code(pipeline: Pipeline, prog: str) -> int:
    """1, with one line, when a recording stopped early (a full disk, its folder removed; `--record` or the
    `record` command): the stream went on, but a script or a service manager must see that the recording it
    asked for is incomplete."""
    for path, error in pipeline.incomplete_recordings:
        print(f"{prog}: error: {path} is incomplete: {error}", file=sys.stderr)
    return 1 if pipeline.incomplete_recordings else 0


def replay_report(path: Path, pipeline: Pipeline) -> int:
    """After a replay: say what a damaged recording lost, and fail when nothing could be replayed.

    A recording cut short (a crash, a full disk, a partial copy) is replayed up to its last whole
    record; the rest is named here, on stderr, so a short replay never passes for a complete one.
    Likewise a ``--record`` that stopped early (a full disk) exits 1 once the replay has ended
    (`recording_exit_code`, as prosipd's).
    """
    from prosip.drivers.replay import ReplayDevice

    device = next((d for d in pipeline.devices if isinstance(d, ReplayDevice)), None)
    if device is None:
        return 0
    samples = device.samples_delivered
    seconds = samples / NUM_SENSORS / pipeline.cfg.fps
    torn = device.torn
    if torn is not None:
        print(f"prosip-replay: {path}: the recording is cut short at byte {torn.offset} ({torn.problem}); "
              f"replayed the {samples} samples before it ({pipeline.seq} poses published), "
              f"the last {torn.dropped_bytes} bytes were not replayed",
              file=sys.stderr)
    if pipeline.seq == 0 and pipeline.ended:  # the whole file was read (not stopped by a signal)
        if samples == 0:
            why = "it holds no sensor sample"
        elif pipeline.calibration is None:
            why = (f"its {samples} samples (about {seconds:.1f} s) end before the "
                   f"{pipeline.cfg.capture_seconds:g} s T-pose calibration is complete, and it carries no calibration")
        else:
            why = f"its {samples} samples (about {seconds:.1f} s) are too few for one pose"
        raise InputFileError(path, f"nothing to replay: no pose was published ({why})")
    return recording_exit_code(pipeline, "prosip-replay")


def _report_replays(pipeline, log: logging.Logger, stopped: bool) -> None:
    """Say what a replay had to skip; a recording that gave no valid sample at all is an error (exit 2)."""
    from prosip.drivers.replay import ReplayDevice

    for device in pipeline.devices:
        if not isinstance(device, ReplayDevice):
            continue
        damage = device.damage()
        if damage:
            log.warning("%s: replayed %d samples; %s", device.path, device.samples_delivered, damage)
        if device.samples_delivered == 0 and not stopped:
            raise InputFileError(device.path, f"no valid sample in the recording ({damage or 'it holds none'})")


def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    add_version_argument(parser)
    add_arguments(parser)
    return parser


@cli_entry("prosipd")
def main(argv: list[str] | None = None) -> int:
    parser = _parser("prosipd", "Stream SMPL poses from six IMUs over ZeroMQ (docs/PROTOCOL.md).")
    parser.add_argument("--device", action="append", default=[], metavar="[SITE=]SPEC",
                        help="device spec (repeatable): /dev/ttyUSB0 (hub), hub-usb:VID:PID, mock, replay:FILE, "
                             "witmotion:PORT, xsens:PORT, bno08x:PORT, slimevr-hid:VID:PID, slimevr-udp[:PORT][:MAC]; "
                             "SITE=SPEC maps a one-sensor device (or one SlimeVR tracker) to a body site")
    parser.add_argument("--list-devices", action="store_true",
                        help="list serial ports, HID and USB devices with the protocol each likely speaks, then exit")
    parser.add_argument("--probe", action="store_true",
                        help="with --list-devices: also listen on each serial port (nothing is written)")
    parser.add_argument("--listen", type=non_negative_float, default=2.0, metavar="SECONDS",
                        help="with --list-devices: listen this long for SlimeVR trackers announcing themselves on "
                             "UDP (the --device slimevr-udp addresses, default 127.0.0.1:6969; 0 skips it)")
    args = parser.parse_args(argv)
    if args.list_devices:
        from prosip.drivers.discovery import format_device_list, list_devices

        print(format_device_list(list_devices(probe=args.probe)))
        if args.listen > 0:
            from prosip.drivers.slimevr_udp import list_trackers

            specs = [parse_device_arg(d).spec for d in args.device]
            print(list_trackers(specs, args.listen, allow_remote=args.allow_remote))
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
    return run_daemon(build_config(args, devices), report=lambda pipeline: replay_report(args.recording, pipeline))


if __name__ == "__main__":
    sys.exit(main())
