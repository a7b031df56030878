"""prosip-calibrate: guide the person through the calibration poses and write calibration.json.

    prosip-calibrate --device /dev/ttyUSB0 --out calibration.json
    prosip-calibrate --device mock --out cal.json --non-interactive
    prosip-calibrate --device /dev/ttyUSB0 --method held --held-site pelvis --held-orientation left,up,forward

See docs/CALIBRATION.md for the three ways of finding the world alignment and what each pose is for.
"""

from __future__ import annotations

import argparse
import logging
import queue
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from prosip.calibration.tpose import (
    Calibration,
    CalibrationError,
    CaptureLimits,
    HeldCapture,
    calibrate_tpose,
    parse_axis,
    parse_held_orientation,
    resolve_method,
)
from prosip.cli import add_version_argument, float_in, non_negative_int
from prosip.daemon.assembler import FrameAssembler, SiteMapping
from prosip.daemon.config import RANGES, DeviceConfig, load_config_file, parse_device_arg, share_device_context
from prosip.errors import ProsipError, cli_entry
from prosip.outputs import OutputPathError, check_output_file
from prosip.skeleton import FPS, SENSOR_SITES, site_index
from prosip.types import Frame


class FrameSource:
    """Devices -> readers -> assembler, as in the daemon; `capture(n)` collects the next n frames."""

    def __init__(self, devices: list[DeviceConfig], fps: float = FPS, wait: bool = True) -> None:
        from prosip.daemon.reader import DeviceReader, missing_path
        from prosip.drivers.base import open_device

        self.devices = [open_device(d.spec, **d.options) for d in devices]
        if not wait:
            for d, device in zip(devices, self.devices, strict=True):
                path = missing_path(device)
                if path is not None:
                    raise ProsipError(f"device {d.spec}: {path} does not exist (plug it in; without --no-wait "
                                      "prosip-calibrate waits for it)")
        device_sites = {i: d.site for i, d in enumerate(devices) if d.site is not None}
        sensor_sites = {k: v for d in devices for k, v in d.sensor_sites.items()}
        clock = "device" if len(devices) == 1 else "aligned"
        # A still capture has no latency to keep: wait longer for late samples (Wi-Fi trackers, a busy
        # host) than the daemon does, so that they count as fresh instead of held.
        self.assembler = FrameAssembler(SiteMapping(device_sites, sensor_sites), fps=fps, clock=clock,
                                        late_tolerance=0.25)
        self.queue: queue.SimpleQueue = queue.SimpleQueue()
        self.stop_event = threading.Event()
        self.readers = [DeviceReader(i, d, dev, self.queue, self.stop_event)
                        for i, (d, dev) in enumerate(zip(devices, self.devices, strict=True))]
        for reader in self.readers:
            reader.start()

    def _frames(self, timeout: float) -> list[Frame]:
        try:
            device, samples = self.queue.get(timeout=timeout)
        except queue.Empty:
            return []
        return self._assemble(device, samples)

    def _assemble(self, device: int, samples) -> list[Frame]:
        """The frames a reader's queue item completes; a ProsipError for its end marker (or its failure)."""
        if not isinstance(samples, list):  # a finite source ended, or its reader stopped on an error
            reader = self.readers[device]
            if reader.failed:
                raise ProsipError(f"device {reader.spec.spec}: {reader.failed}")
            raise ProsipError(f"device {reader.spec.spec} ended before the capture was complete")
        frames: list[Frame] = []
        for sample in samples:
            frames += self.assembler.add(sample, device)
        return frames

    def discard(self) -> None:
        """Drop what arrived while the person was getting ready (interactive runs only: a scripted
        run captures from the first frame, which is where the mock and the bundled recording stand still)."""
        while True:
            try:
                device, samples = self.queue.get_nowait()
            except queue.Empty:
                return
            self._assemble(device, samples)  # a device that ended or failed meanwhile says so now

    def capture(self, n: int, label: str, show: bool, timeout: float = 10.0, settle: float = 5.0) -> list[Frame]:
        """The next n frames, starting at the first one with every site fresh (sensors that connect one by
        one, like Wi-Fi trackers, would otherwise start it with gaps) — waiting at most `settle` seconds,
        after which a missing site is named by the capture checks."""
        frames: list[Frame] = []
        last = started = time.monotonic()
        with tqdm(total=n, desc=label, unit="frame", disable=not show, leave=True, file=sys.stdout) as bar:
            while len(frames) < n:
                new = self._frames(0.1)
                if new and not frames and time.monotonic() - started < settle:
                    while new and new[0].stale.any():
                        new.pop(0)
                    last = time.monotonic()
                if new:
                    last = time.monotonic()
                    take = new[: n - len(frames)]
                    frames += take
                    bar.update(len(take))
                elif any(r.waiting_for for r in self.readers):
                    last = time.monotonic()  # a device not plugged in yet: its reader says so, we wait
                elif time.monotonic() - last > timeout:
                    raise ProsipError(f"no data from the devices for {timeout:.0f} s "
                                      f"({', '.join(r.spec.spec for r in self.readers)})")
        return frames

    def close(self) -> None:
        self.stop_event.set()
        for reader in self.readers:
            reader.join(timeout=2.0)


def _stdin_is_terminal() -> bool:
    try:
        return sys.stdin is not None and sys.stdin.isatty()
    except (AttributeError, ValueError):  # closed or replaced stdin
        return False


def countdown(seconds: int, message: str, interactive: bool) -> None:
    print(message, flush=True)
    if not interactive:
        return
    try:
        input("Press Enter when ready… ")
    except EOFError:  # the terminal went away (or stdin ended) in the middle of the prompts
        raise ProsipError("stdin ended before Enter was pressed: run with --non-interactive") from None
    for k in range(seconds, 0, -1):
        print(f"  {k}…", flush=True)
        time.sleep(1.0)
    print("  hold still", flush=True)


@cli_entry("prosip-calibrate")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prosip-calibrate", description="T-pose calibration (docs/CALIBRATION.md).")
    add_version_argument(parser)
    parser.add_argument("--device", action="append", default=[], metavar="[SITE=]SPEC", help="device spec (repeatable)")
    parser.add_argument("--config", type=Path, help="prosipd TOML config to take the devices from")
    parser.add_argument("--out", type=Path, required=True, help="calibration JSON to write")
    parser.add_argument("--method", choices=("auto", "gravity_heading", "per_sensor_heading", "held"), default="auto",
                        help="how to find the world alignment R_MI (default auto: per_sensor_heading for trackers "
                             "with a heading each, such as SlimeVR's, else gravity_heading)")
    parser.add_argument("--heading-axis", help="gravity_heading: pelvis sensor axis that points forward (default +z)")
    parser.add_argument("--sensor-axis", action="append", default=[], metavar="SITE=AXIS",
                        help="per_sensor_heading: the axis of that site's sensor that points forward in the T-pose "
                             "(repeatable; others use --heading-axis, default +z)")
    parser.add_argument("--allow-remote", action="store_true",
                        help="let network devices (slimevr-udp) listen on addresses other than loopback")
    parser.add_argument("--held-site", default="pelvis",
                        help="held: the sensor held in a known orientation (default pelvis), or 'all': every "
                             "sensor held at once, all aligned the same way (6-axis sensors: one R_MI each)")
    parser.add_argument("--held-orientation", default="left,up,forward",
                        help="held: where the held sensor's x,y,z axes point (default left,up,forward)")
    low, high = RANGES["calibration.capture_seconds"]  # what prosipd accepts for the same capture
    parser.add_argument("--seconds", type=float_in(low, high, "s"), default=2.0,
                        help=f"length of each still capture ({low:g}..{high:g} s, default 2 s)")
    parser.add_argument("--countdown", type=non_negative_int, default=3,
                        help="countdown before each capture (seconds, default 3; 0: none)")
    parser.add_argument("--no-acc-offset", action="store_true", help="do not subtract the T-pose acceleration")
    parser.add_argument("--non-interactive", action="store_true", help="no prompts or countdowns (scripts, tests)")
    parser.add_argument("--no-wait", action="store_true",
                        help="exit with an error when a device path does not exist instead of waiting for it")
    parser.add_argument("--log-level", default="warning", choices=("debug", "info", "warning", "error"))
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(levelname)s %(name)s: %(message)s")

    devices = [parse_device_arg(d) for d in args.device]
    if not devices and args.config:
        devices = load_config_file(args.config).devices
    if not devices:
        raise ProsipError("no device given (use --device SPEC or --config FILE)")
    share_device_context(devices, args.allow_remote, {})
    sensor_axes = {}
    for item in args.sensor_axis:
        site, sep, axis = item.partition("=")
        try:
            if not sep:
                raise ValueError(f"{item!r} is not SITE=AXIS")
            sensor_axes[site_index(site.strip())] = parse_axis(axis)
        except ValueError as exc:
            raise ProsipError(f"--sensor-axis: {exc}") from None
    held_slot: int | None = None
    r_ms = None
    if args.method == "held":
        try:
            r_ms = parse_held_orientation(args.held_orientation)
            held_slot = None if args.held_site == "all" else site_index(args.held_site)
        except ValueError as exc:
            raise ProsipError(str(exc)) from None
    interactive = not args.non_interactive
    if interactive and not _stdin_is_terminal():
        raise ProsipError("stdin is not a terminal, so nobody can press Enter for the prompts: "
                          "run with --non-interactive (the captures then start at once)")
    check_output_file(args.out, "a calibration")  # now: the T-pose the person stands for must not be lost
    n = max(1, round(args.seconds * FPS))
    source = FrameSource(devices, wait=not args.no_wait)
    try:
        independent = [d.name for d in source.devices if getattr(d, "independent_headings", False)]
        try:
            method = resolve_method(args.method, independent, held_all=held_slot is None)
        except CalibrationError as exc:
            raise CalibrationError(f"capture refused: {exc}") from None
        from prosip.daemon.pipeline import heading_hint

        if args.heading_axis is not None:
            try:
                heading = parse_axis(args.heading_axis)
            except ValueError as exc:
                raise ProsipError(f"--heading-axis: {exc}") from None
        else:
            hint = heading_hint(source.devices[0])
            heading = hint if hint is not None else parse_axis("+z")
        held = None
        if args.method == "held":
            what = ("every sensor still, all lying side by side and aligned," if held_slot is None
                    else f"the {SENSOR_SITES[held_slot]} sensor still")
            axes = ", ".join(f"{a} → {d}" for a, d in zip("xyz", args.held_orientation.split(","), strict=True))
            countdown(args.countdown, f"Step 1/2: hold {what} with its axes pointing {axes} (directions as seen "
                                      "by you, facing forward).", interactive)
            if interactive:
                source.discard()
            held = HeldCapture(frames=source.capture(n, "held sensor", interactive), r_ms=r_ms, slot=held_slot)
        step = "Step 2/2" if held else "Step 1/1"
        countdown(args.countdown, f"{step}: stand still in a T-pose — arms straight out to the sides, palms down, "
                                  "feet together, looking forward.", interactive)
        if interactive:
            source.discard()
        frames = source.capture(n, "T-pose", interactive)
        try:
            cal = calibrate_tpose(frames, method=method, heading_axis=np.asarray(heading), held=held,
                                  sensor_axes=sensor_axes,
                                  limits=CaptureLimits(), sensor_ids=source.assembler.sensor_ids(),
                                  source=", ".join(d.spec for d in devices), apply_acc_offset=not args.no_acc_offset)
        except CalibrationError as exc:
            raise CalibrationError(f"capture refused: {exc}") from None
    finally:
        source.close()
    save_or_keep(cal, Path(args.out))
    spread = ", ".join(f"{site} {deg:.1f}°" for site, deg in zip(SENSOR_SITES, cal.quality["rotation_spread_deg"],
                                                                 strict=True))
    print(f"calibration written to {args.out} ({cal.method}; sensor stillness: {spread})")
    return 0


def save_or_keep(cal: Calibration, out: Path) -> None:
    """Save the calibration; when `out` fails now (the disk filled during the capture), keep it in the
    temporary folder and say where, since the person stood for it."""
    try:
        cal.save(out)
    except OutputPathError as exc:
        kept = Path(tempfile.gettempdir()) / f"prosip-calibration-{time.strftime('%Y%m%d-%H%M%S')}.json"
        try:
            cal.save(kept)
        except OutputPathError:
            raise exc from None
        raise ProsipError(f"{exc}; the calibration was kept in {kept} (copy it where you want it)") from None


if __name__ == "__main__":
    sys.exit(main())
