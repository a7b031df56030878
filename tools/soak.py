"""`make soak`: an hour of 60 Hz input through the real daemon as fast as it goes; print what was lost and grew.

    python -m prosip.tools.soak                      # 60 minutes = 216,000 frames (default)
    python -m prosip.tools.soak --minutes 2          # a quick check
    python -m prosip.tools.soak --model my.onnx --keep /tmp/soak

The input is a recording of the mock device (bundled clip, looped; six sensors, 60 Hz, its calibration
stored in the file). The real `prosip-replay --fast` process plays it; one ZeroMQ subscriber takes every
message while the daemon's resident memory is sampled from /proc. Figures printed: frames in, poses out,
sequence gaps, publisher drops, the daemon's own frame/pose counters, throughput, RSS after warm-up and at
the end (growth), inference and latency from the final status. Exit status 1 when a frame was lost or RSS
grew by 5 MB or more.

`PoseCollector` (a SUB socket on a thread) is used by the reliability tests too.
"""

from __future__ import annotations

import argparse
import contextlib
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zmq

from prosip.errors import cli_entry
from prosip.outputs import make_output_folder
from prosip.skeleton import FPS, NUM_SENSORS

RSS_LIMIT_MB = 5.0
WARM_UP = 0.02  # RSS growth is measured from when 2 % of the frames are through (allocations settled)


# --- receiving ------------------------------------------------------------------------------------
@dataclass
class PoseCollector:
    """Subscribes to a daemon and keeps compact facts about every message (seq, time, stale flags).

    `keep_payloads` keeps the full pose messages too (tests with few frames).
    """

    endpoint: str
    rcvhwm: int = 1_000_000
    keep_payloads: bool = False
    curve: dict[str, bytes] | None = None  # {"serverkey", "publickey", "secretkey"} for CURVE
    seqs: list[int] = field(default_factory=list)
    times: list[float] = field(default_factory=list)
    stale: list[tuple[bool, ...]] = field(default_factory=list)
    payloads: list[dict[str, Any]] = field(default_factory=list)
    statuses: list[dict[str, Any]] = field(default_factory=list)
    received_at: list[float] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._ctx = zmq.Context.instance()
        self.socket = self._ctx.socket(zmq.SUB)
        self.socket.setsockopt(zmq.RCVHWM, self.rcvhwm)
        self.socket.setsockopt(zmq.LINGER, 0)
        if self.curve:
            self.socket.curve_serverkey = self.curve["serverkey"]
            self.socket.curve_publickey = self.curve["publickey"]
            self.socket.curve_secretkey = self.curve["secretkey"]
        self.socket.setsockopt(zmq.SUBSCRIBE, b"")
        self.socket.connect(self.endpoint)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="pose-collector")
        self._thread.start()

    def _run(self) -> None:
        unpack = msgpack.unpackb
        while not self._stop.is_set():
            if not self.socket.poll(100):
                continue
            while True:
                try:
                    topic, payload = self.socket.recv_multipart(flags=zmq.NOBLOCK)
                except zmq.Again:
                    break
                msg = unpack(payload)
                if topic == b"pose":
                    self.seqs.append(msg["seq"])
                    self.times.append(msg["t"])
                    self.stale.append(tuple(msg["stale"]))
                    self.received_at.append(time.monotonic())
                    if self.keep_payloads:
                        self.payloads.append(msg)
                else:
                    self.statuses.append(msg)
                    del self.statuses[:-50]

    def wait_for(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition(self):
                return True
            time.sleep(0.02)
        return condition(self)

    def gaps(self) -> int:
        """Poses missing between the first and last received sequence numbers."""
        if not self.seqs:
            return 0
        return (self.seqs[-1] - self.seqs[0] + 1) - len(set(self.seqs))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.socket.close(linger=0)


def free_tcp_endpoint() -> str:
    """A loopback endpoint with a port nobody uses right now."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def console_script(name: str) -> str:
    """The path of one of prosip's console scripts (next to this Python, else on PATH)."""
    beside = Path(sys.executable).with_name(name)
    if beside.exists():
        return str(beside)
    found = shutil.which(name)
    if not found:
        raise FileNotFoundError(f"console script {name} not found (pip install -e .)")
    return found


def rss_mb(pid: int) -> float | None:
    """Resident set size of a process in MB (Linux /proc), None when it is gone."""
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


# --- the input ------------------------------------------------------------------------------------
def mock_calibration_dict(device) -> dict[str, Any]:
    """The exact calibration of a MockDevice (its hidden mounting), as stored in a recording."""
    from prosip.calibration.tpose import Calibration

    truth = device.truth
    cal = Calibration(r_mi=np.broadcast_to(truth.R_MI, (NUM_SENSORS, 3, 3)), r_sb=truth.R_SB,
                      acc_offset=np.zeros((NUM_SENSORS, 3)), sensor_ids=[f"mock:{i}" for i in range(NUM_SENSORS)])
    return cal.to_dict()


def write_mock_recording(path: Path, frames: int, seed: int = 0, drop: Any = None, device_time: Any = None) -> int:
    """A recording of `frames` mock frames (six samples each, 60 Hz) with the mock's calibration.

    `drop(frame, slot) -> bool` leaves samples out (a silent sensor); `device_time(frame) -> float`
    replaces the device clock (jumps, repeats). Returns the samples written.
    """
    from prosip.drivers.mock import MockDevice
    from prosip.recording import RecordingWriter

    device = MockDevice(seed=seed, fast=True, loop=True)
    written = 0
    with RecordingWriter(path, {"created_by": "prosip.tools.soak", "frames": frames}, fsync_interval=-1) as rec:
        rec.write_calibration(mock_calibration_dict(device))
        for k in range(frames):
            for sample in device.frame_samples(k, 1000.0 + k / FPS):
                if device_time is not None:
                    sample = replace(sample, device_time=float(device_time(k)))
                if drop is None or not drop(k, sample.site):
                    rec.write_sample(sample)
                    written += 1
    return written


# --- the run ----------------------------------------------------------------------------------------
@dataclass
class SoakResult:
    frames_in: int
    poses_out: int
    gaps: int
    duration_s: float
    rss_first_mb: float | None  # when the first pose arrived
    rss_warm_mb: float | None  # after WARM_UP of the frames
    rss_end_mb: float | None
    rss_max_mb: float | None
    exit_code: int | None
    status: dict[str, Any] | None

    @property
    def rss_growth_mb(self) -> float | None:
        if self.rss_warm_mb is None or self.rss_end_mb is None:
            return None
        return self.rss_end_mb - self.rss_warm_mb

    @property
    def lost(self) -> int:
        return self.frames_in - self.poses_out + self.gaps

    @property
    def ok(self) -> bool:
        growth = self.rss_growth_mb
        return self.lost == 0 and self.exit_code == 0 and growth is not None and growth < RSS_LIMIT_MB


def run_soak(minutes: float, workdir: Path, model: Path | None = None, progress: bool = True) -> SoakResult:
    frames = round(minutes * 60 * FPS)
    rec_path = workdir / "soak.prosiprec"
    t0 = time.monotonic()
    if progress:
        print(f"writing {frames:,} frames ({frames * NUM_SENSORS:,} samples) to {rec_path} ...", flush=True)
    write_mock_recording(rec_path, frames)
    if progress:
        size = rec_path.stat().st_size / 1e6
        print(f"  {size:.0f} MB in {time.monotonic() - t0:.1f} s", flush=True)
    if model is None:
        from prosip.daemon.pipeline import default_model_path

        model = default_model_path()
        if not model.is_file():
            from prosip.models.export import build_tiny_onnx

            model = workdir / "tiny.onnx"
            build_tiny_onnx(model, layout="prosip60", seed=0)
            if progress:
                print(f"no packaged default model: using a tiny random-weight model {model}", flush=True)
    endpoint = free_tcp_endpoint()
    collector = PoseCollector(endpoint)
    cmd = [console_script("prosip-replay"), str(rec_path), "--fast", "--model", str(model), "--endpoint", endpoint,
           "--sndhwm", "1000000", "--wait-subscriber", "30", "--log-level", "warning"]
    log_path = workdir / "daemon.log"
    rss: list[tuple[int, float]] = []  # (poses received so far, RSS MB)
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        started = time.monotonic()
        last_print = started
        try:
            while proc.poll() is None:
                value = rss_mb(proc.pid)
                if value is not None:
                    rss.append((len(collector.seqs), value))
                now = time.monotonic()
                if progress and now - last_print >= 10:
                    last_print = now
                    print(f"  {now - started:6.0f} s: {len(collector.seqs):>9,} / {frames:,} poses, "
                          f"RSS {value or 0:.1f} MB", flush=True)
                time.sleep(0.25)
        finally:
            if proc.poll() is None:
                proc.terminate()
                with contextlib.suppress(subprocess.TimeoutExpired):
                    proc.wait(10)
    duration = time.monotonic() - started
    collector.wait_for(lambda c: len(c.seqs) >= frames, 5.0)
    collector.close()
    warm = [v for n, v in rss if n >= WARM_UP * frames]
    first = [v for n, v in rss if n > 0]
    result = SoakResult(frames_in=frames, poses_out=len(collector.seqs), gaps=collector.gaps(), duration_s=duration,
                        rss_first_mb=first[0] if first else None,
                        rss_warm_mb=warm[0] if warm else None, rss_end_mb=warm[-1] if warm else None,
                        rss_max_mb=max((v for _, v in rss), default=None), exit_code=proc.returncode,
                        status=collector.statuses[-1] if collector.statuses else None)
    if result.exit_code != 0 and progress:
        print(log_path.read_text()[-2000:])
    return result


def report(result: SoakResult, minutes: float) -> str:
    st = result.status or {}
    pub = st.get("publisher") or {}
    lines = [
        f"soak: {minutes:g} min of 60 Hz input = {result.frames_in:,} frames through prosip-replay --fast",
        f"  frames in          {result.frames_in:,}",
        f"  poses out          {result.poses_out:,}  (daemon counted frames {st.get('frames')}, "
        f"poses {st.get('poses')})",
        f"  sequence gaps      {result.gaps}",
        f"  frames lost        {result.lost}",
        f"  publisher dropped  {pub.get('dropped')}",
        f"  wall time          {result.duration_s:.1f} s ({result.poses_out / max(result.duration_s, 1e-9):,.0f} "
        f"poses/s, {result.duration_s / max(minutes * 60, 1e-9) * 100:.1f} % of real time)",
        f"  RSS at first pose  {_mb(result.rss_first_mb)}",
        f"  RSS after warm-up  {_mb(result.rss_warm_mb)} (at {WARM_UP:.0%} of the frames)",
        f"  RSS at the end     {_mb(result.rss_end_mb)}  (max {_mb(result.rss_max_mb)})",
        f"  RSS growth         {_mb(result.rss_growth_mb)}  (limit {RSS_LIMIT_MB:g} MB)",
        f"  inference ms       {st.get('inference_ms')}",
        "  latency            not measured: --fast replays run on a virtual arrival clock",
        f"  exit code          {result.exit_code}",
        f"  result             {'OK' if result.ok else 'FAILED'}",
    ]
    return "\n".join(lines)


def _mb(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f} MB"


@cli_entry("prosip-soak")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prosip-soak", description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=60.0, help="minutes of 60 Hz input (default 60)")
    parser.add_argument("--model", type=Path, help="ONNX model (default: the packaged one, else a tiny one)")
    parser.add_argument("--keep", type=Path, help="keep the recording and the daemon log in this folder")
    args = parser.parse_args(argv)
    if not args.minutes > 0:
        parser.error("--minutes must be positive")
    if args.keep:
        make_output_folder(args.keep, "the soak's recording and log")
        result = run_soak(args.minutes, args.keep, args.model)
    else:
        with tempfile.TemporaryDirectory(prefix="prosip-soak-") as tmp:
            result = run_soak(args.minutes, Path(tmp), args.model)
    print(report(result, args.minutes), flush=True)
    return 0 if result.ok else 1


if __name__ == "__main__":
    sys.exit(main())
