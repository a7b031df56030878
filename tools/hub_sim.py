"""prosip-hub-sim: pretend to be a hub microcontroller, streaming the hub protocol into a serial port.

Sources: the mock device's raw readings (its bundled clip, or any motion file via --clip) or the samples
of a recording. PORT is a serial device, or `pty` to create a pseudo-terminal pair whose path is
printed on stdout (point `prosipd --device <that path>` at it).

Python API (for tests): `mock_frames`, `recording_frames`, `play`, `start_background`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import threading
import time
import tty
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from prosip.cli import add_version_argument, non_negative_float, positive_int
from prosip.drivers.hub import FORMAT_F32, FORMAT_I16, HubReading, encode_frame
from prosip.drivers.mock import MockDevice
from prosip.errors import DeviceError, ProsipError, cli_entry
from prosip.recording import iter_records
from prosip.rotations import quat_to_matrix
from prosip.skeleton import FPS, NUM_SENSORS
from prosip.types import AccFrame, Sample

#: The hub spec's world frame is z-up; gravity there, for converting gravity-free recorded samples.
GRAVITY_I = np.array([0.0, 0.0, -9.80665])

FORMATS = {"float32": FORMAT_F32, "int16": FORMAT_I16}


def mock_frames(
    clip: str | Path | None = None,
    seed: int = 0,
    loop: bool = False,
    rate: float = FPS,
    fmt: int = FORMAT_F32,
    gyro: bool = True,
    max_frames: int | None = None,
) -> Iterator[bytes]:
    """Hub frames of the mock device's raw readings (one pass: T-pose, motion, blend back; or looped)."""
    device = MockDevice(clip=clip, seed=seed, fast=True, loop=loop)
    k = 0
    while max_frames is None or k < max_frames:
        raw = device.raw_frame(k)
        if raw is None:
            return
        quat, acc, omega = raw
        readings = [HubReading(quat[i], acc[i], omega[i]) for i in range(NUM_SENSORS)]
        yield encode_frame(k, round(k * 1e6 / rate), readings, fmt=fmt, gyro=gyro)
        k += 1


def _hub_reading(sample: Sample) -> HubReading:
    """A recorded sample as the hub would send it: specific force in the sensor frame."""
    acc = np.asarray(sample.acc, dtype=np.float64)
    r_is = quat_to_matrix(sample.quat)
    if AccFrame(sample.acc_frame) == AccFrame.WORLD:
        if not sample.acc_includes_gravity:
            acc = acc - GRAVITY_I
        acc = r_is.T @ acc
    elif not sample.acc_includes_gravity:
        acc = acc - r_is.T @ GRAVITY_I
    return HubReading(sample.quat, acc, sample.gyro)


def _slot(sample: Sample) -> int | None:
    if sample.site is not None:
        return sample.site
    _, _, tail = sample.sensor_id.rpartition(":")
    return int(tail) if tail.isdigit() and int(tail) < NUM_SENSORS else None


def recording_frames(
    path: str | Path,
    loop: bool = False,
    fmt: int = FORMAT_F32,
    gyro: bool = True,
    max_frames: int | None = None,
) -> Iterator[bytes]:
    """Hub frames of a recording: the samples that arrived together (same host time) form one frame."""
    seq = 0
    offset_us = 0
    while True:
        group: list[Sample] = []
        last_t_us = None
        sent_this_pass = 0
        for kind, item in iter_records(path):
            if kind != "sample":
                continue
            if group and item.host_time != group[0].host_time:
                frame, last_t_us = _group_frame(group, seq, offset_us, fmt, gyro)
                if frame is not None:
                    yield frame
                    seq += 1
                    sent_this_pass += 1
                    if max_frames is not None and seq >= max_frames:
                        return
                group = []
            group.append(item)
        if group:
            frame, last_t_us = _group_frame(group, seq, offset_us, fmt, gyro)
            if frame is not None:
                yield frame
                seq += 1
                sent_this_pass += 1
        if not loop or not sent_this_pass or (max_frames is not None and seq >= max_frames):
            return
        offset_us = (last_t_us or 0) + round(1e6 / FPS)


def _group_frame(group: list[Sample], seq: int, offset_us: int, fmt: int, gyro: bool) -> tuple[bytes | None, int]:
    readings: list[HubReading | None] = [None] * NUM_SENSORS
    for sample in group:
        slot = _slot(sample)
        if slot is not None:
            readings[slot] = _hub_reading(sample)
    t_us = offset_us + round(group[0].device_time * 1e6)
    if all(r is None for r in readings):
        return None, t_us
    return encode_frame(seq, t_us, readings, fmt=fmt, gyro=gyro), t_us


@dataclass
class PlayStats:
    frames: int = 0
    dropped: int = 0  # frames the port could not take (no flow control: a real UART loses them too)
    stop: threading.Event = field(default_factory=threading.Event)


def play(
    frames: Iterator[bytes], write: Callable[[bytes], int | None], rate: float = FPS, stats: PlayStats | None = None
) -> PlayStats:
    """Write frames on a fixed schedule (rate 0: as fast as possible) until they end or stats.stop is set."""
    stats = stats or PlayStats()
    start = time.monotonic()
    for k, frame in enumerate(frames):
        if stats.stop.is_set():
            break
        if rate > 0:
            delay = start + k / rate - time.monotonic()
            if delay > 0 and stats.stop.wait(delay):
                break
        try:
            write(frame)
            stats.frames += 1
        except BlockingIOError:
            stats.dropped += 1
    return stats


def open_pty() -> tuple[int, int, str]:
    """A raw pseudo-terminal pair: (master fd, slave fd kept open so readers can come and go, slave path)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    tty.setraw(master)
    os.set_blocking(master, False)
    return master, slave, os.ttyname(slave)


def fd_writer(fd: int) -> Callable[[bytes], int]:
    def write(data: bytes) -> int:
        return os.write(fd, data)

    return write


def start_background(frames: Iterator[bytes], write: Callable[[bytes], int | None], rate: float = FPS) -> PlayStats:
    """Run `play` in a daemon thread; call `.stop.set()` on the result to end it."""
    stats = PlayStats()
    thread = threading.Thread(target=play, args=(frames, write, rate, stats), daemon=True, name="hub-sim")
    thread.start()
    stats.thread = thread  # type: ignore[attr-defined]
    return stats


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prosip-hub-sim", description=__doc__.split("\n\n")[0])
    add_version_argument(p)
    p.add_argument("port", help="serial port to write to (e.g. /dev/ttyUSB1), or 'pty' to create one")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--mock", action="store_true", help="the mock device's bundled motion")
    src.add_argument("--clip", type=Path, help="a motion file (BVH/AMC or clip .npz) through the mock's IMU synthesis")
    src.add_argument("--recording", type=Path, help="a prosip recording")
    p.add_argument("--rate", type=non_negative_float, default=float(FPS),
                   help="frames per second (0 = as fast as possible)")
    p.add_argument("--loop", action="store_true", help="start over at the end")
    p.add_argument("--format", choices=sorted(FORMATS), default="float32", help="record format (default float32)")
    p.add_argument("--no-gyro", action="store_true", help="leave the gyro out of the records")
    p.add_argument("--seed", type=int, default=0, help="mock seed (mounting rotations, heading)")
    p.add_argument("--frames", type=positive_int, default=None, help="stop after this many frames (default: all)")
    p.add_argument("--baud", type=positive_int, default=None,
                   help="baud rate when PORT is a serial device (default 115200; not for pty)")
    return p


@cli_entry("prosip-hub-sim")
def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.port == "pty" and args.baud is not None:
        raise ProsipError("--baud is for a serial device; a pty has no baud rate")
    fmt, gyro = FORMATS[args.format], not args.no_gyro
    if args.recording is not None:
        header = iter_records(args.recording)
        next(header)  # a bad file fails now, with its one-line error
        header.close()
        frames = recording_frames(args.recording, args.loop, fmt, gyro, args.frames)
        what = str(args.recording)
    else:
        clip = str(args.clip) if args.clip is not None else None
        if clip is not None and not Path(clip).is_file():
            raise ProsipError(f"{clip}: motion file not found")
        frames = mock_frames(clip, args.seed, args.loop, args.rate or FPS, fmt, gyro, args.frames)
        what = clip or "the mock's bundled clip"
    with contextlib.ExitStack() as stack:
        if args.port == "pty":
            master, slave, path = open_pty()
            stack.callback(os.close, master)
            stack.callback(os.close, slave)
            write = fd_writer(master)
            print(path, flush=True)
        else:
            import serial

            try:
                port = serial.Serial(args.port, args.baud or 115200, write_timeout=1.0)
            except (serial.SerialException, OSError, ValueError) as exc:
                raise DeviceError(f"serial port {args.port}: cannot open ({exc})") from None
            stack.callback(port.close)
            path = args.port

            def write(data: bytes, port=port) -> None:
                try:
                    port.write(data)
                except serial.SerialTimeoutException:
                    raise BlockingIOError("serial port full") from None

        rate_text = f"{args.rate:g} Hz" if args.rate else "full speed"
        print(f"prosip-hub-sim: {what} -> {path} at {rate_text} (Ctrl-C stops)", file=sys.stderr, flush=True)
        stats = play(frames, write, args.rate)
        print(f"prosip-hub-sim: sent {stats.frames} frames, dropped {stats.dropped}", file=sys.stderr, flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
