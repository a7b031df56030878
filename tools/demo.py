"""`make run`: the daemon streaming poses from the bundled recording, no hardware needed.

    python -m prosip.tools.demo                      # default model, loops the recording until Ctrl-C
    python -m prosip.tools.demo --model tiny.onnx --duration 10 --no-viewer
    python -m prosip.tools.demo --make-recording prosip/assets/demo_recording.prosiprec

It starts the real pipeline (replay device -> assembler -> recorded calibration -> OnnxPoser ->
ZeroMQ PUB) at real time, starts the browser viewer next to it (prosip-view; its address is printed),
prints where to subscribe, and runs a tiny subscriber that prints a few
poses and then one summary line per second. Any other subscriber (docs/PROTOCOL.md, prosip-view)
can connect at the same time.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
import time
from importlib import resources
from pathlib import Path

import msgpack
import numpy as np
import zmq

from prosip.errors import InputFileError, cli_entry

DEMO_RECORDING = "demo_recording.prosiprec"


def demo_recording_path() -> Path:
    return Path(str(resources.files("prosip") / "assets" / DEMO_RECORDING))


def make_demo_recording(path: Path, seed: int = 0) -> dict:
    """Record the mock device (still T-pose, then the bundled CMU walk) with the real recorder.

    The calibration is captured from the first 2 s of T-pose through the assembler, exactly as
    prosipd does at start, and stored in the recording at the point it was made.
    """
    from prosip.calibration.tpose import calibrate_tpose
    from prosip.daemon.assembler import FrameAssembler
    from prosip.daemon.pipeline import heading_hint
    from prosip.drivers.base import EndOfStream
    from prosip.drivers.mock import MockDevice
    from prosip.recording import RecordingWriter

    mock = MockDevice(seed=seed, fast=True, loop=False)
    assembler = FrameAssembler()
    capture, calibrated = [], False
    meta = {"created_by": "prosip.tools.demo --make-recording", "device": mock.name, "motion": mock.truth.source,
            "seed": seed, "fps": mock.fps, "note": "mock IMUs: 3 s still T-pose, 1 s blend, CMU 03_03 walk",
            "heading_axis": [float(v) for v in heading_hint(mock)]}
    with RecordingWriter(path, meta) as writer:
        mock.open()
        while True:
            try:
                samples = mock.read(0.1)
            except EndOfStream:
                break
            for sample in samples:
                writer.write_sample(sample)
                for frame in assembler.add(sample):
                    if calibrated:
                        continue
                    capture.append(frame)
                    if len(capture) == 120:
                        cal = calibrate_tpose(capture, heading_axis=heading_hint(mock),
                                              sensor_ids=assembler.sensor_ids(), source=f"{mock.name} T-pose")
                        writer.write_calibration(cal.to_dict())
                        calibrated = True
    return {"frames": mock.frame, "bytes": path.stat().st_size}


def print_poses(endpoint: str, stop: threading.Event, show: int, duration: float) -> int:
    """The tiny subscriber: a few poses in full, then one line per second, until `stop` or `duration`."""
    sub = zmq.Context.instance().socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"pose")
    sub.connect(endpoint)
    received, last_seq, latency, shown = 0, None, 0.0, 0
    started = time.monotonic()
    next_line = started + 1.0
    try:
        while not stop.is_set() and (duration <= 0 or time.monotonic() - started < duration):
            if not sub.poll(100):
                continue
            _, payload = sub.recv_multipart()
            msg = msgpack.unpackb(payload)
            received += 1
            last_seq = msg["seq"]
            latency = max(latency, msg["latency_ms"] or 0.0)
            if shown < show:
                shown += 1
                root = np.round(msg["pose"][:3], 3).tolist()
                head = np.round(msg["joints"][15 * 3 : 15 * 3 + 3], 3).tolist()
                print(f"pose seq={msg['seq']} t={msg['t']:.3f}s root axis-angle={root} head={head} m "
                      f"stale={sum(msg['stale'])} latency={msg['latency_ms']} ms", flush=True)
            now = time.monotonic()
            if now >= next_line:
                where = f", pelvis at {np.round(msg['trans'], 2).tolist()} m" if msg.get("trans") else ""
                print(f"  {received} poses received, last seq {last_seq}, max added latency {latency:.2f} ms{where}",
                      flush=True)
                next_line = now + 1.0
    finally:
        sub.close(linger=0)
    return received


#: How long the stop may take (the pipeline's shutdown joins its readers and publishes a last status).
STOP_WAIT_S = 10.0


def stop_on_signals(stop: threading.Event) -> dict[int, object]:
    """SIGINT and SIGTERM only ask for the stop; the main thread then stops everything in order.

    An exception raised by a signal handler can land anywhere, also in the middle of the stop: `timeout`
    delivers its SIGTERM twice (to the child and to its process group), a user presses Ctrl-C twice. Had
    that interrupted the join below, Python would have finalised with the pipeline thread inside an ONNX
    Runtime call, which aborts the process ("terminate called without an active exception").
    Returns the previous handlers.
    """
    def request_stop(signum: int, _frame) -> None:
        stop.set()

    return {sig: signal.signal(sig, request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}


@cli_entry("prosip-demo")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m prosip.tools.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, help="ONNX model (default: packaged models/default.onnx)")
    parser.add_argument("--recording", type=Path, help=f"recording to play (default: bundled {DEMO_RECORDING})")
    parser.add_argument("--endpoint", default="tcp://127.0.0.1:5555", help="where to publish")
    parser.add_argument("--duration", type=float, default=0.0, help="seconds to run (default: until Ctrl-C)")
    parser.add_argument("--poses", type=int, default=5, help="poses to print in full")
    parser.add_argument("--viewer-port", type=int, default=8765, help="port of the browser viewer (0: any free)")
    parser.add_argument("--no-viewer", action="store_true", help="do not start the browser viewer next to it")
    parser.add_argument("--make-recording", type=Path, metavar="PATH",
                        help="(maintainers) re-create the bundled recording from the mock device and exit")
    args = parser.parse_args(argv)
    if args.make_recording:
        info = make_demo_recording(args.make_recording)
        print(f"wrote {args.make_recording}: {info['frames']} frames, {info['bytes'] / 1e6:.2f} MB")
        return 0

    from prosip.daemon.config import DaemonConfig, DeviceConfig
    from prosip.daemon.main import setup_logging
    from prosip.daemon.pipeline import Pipeline

    recording = args.recording or demo_recording_path()
    if not recording.is_file():
        raise InputFileError(recording, "demo recording not found")
    setup_logging("warning")
    cfg = DaemonConfig(devices=[DeviceConfig(f"replay:{recording}", options={"speed": 1.0, "loop": True})],
                       model=args.model, endpoint=args.endpoint)
    pipeline = Pipeline(cfg)
    endpoint = pipeline.open_sockets().bound_endpoint
    print(f"prosip demo: streaming {recording.name} at real time with {pipeline.poser.path.name} "
          f"({pipeline.poser.contract.graph})")
    print(f"subscribe to {endpoint} (topics 'pose' and 'status', docs/PROTOCOL.md); Ctrl-C stops")
    errors: list[BaseException] = []

    def run() -> None:
        try:
            pipeline.run()
        except BaseException as exc:  # reported by the main thread
            errors.append(exc)

    viewer = None
    if not args.no_viewer:
        from prosip.clients.viewer import launch

        control = pipeline.control  # the page's Reset/Calibrate buttons reach it where it is bound (or are off)
        viewer, url = launch(endpoint, port=args.viewer_port, control=control.bound_endpoint if control else None,
                             commands=control is not None)
        print(f"prosip demo: live 3D view at {url} (prosip-view)")
    thread = threading.Thread(target=run, name="prosipd", daemon=True)
    previous = stop_on_signals(pipeline.stop_event)  # Ctrl-C, `timeout 60 make run`, systemd: the viewer too
    received = None  # stays None when the subscriber itself failed
    try:
        thread.start()
        received = print_poses(endpoint, pipeline.stop_event, args.poses, args.duration)
    finally:
        pipeline.stop()
        thread.join(STOP_WAIT_S)
        if viewer is not None:
            viewer.terminate()
            viewer.wait(STOP_WAIT_S)
        if thread.is_alive():  # wedged in a stage: leave without finalising under its feet (see stop_on_signals)
            print(f"prosip demo: error: the pipeline did not stop within {STOP_WAIT_S:g} s; exiting",
                  file=sys.stderr)
            sys.stdout.flush()
            os._exit(1)
        if received is not None and not errors:
            print(f"prosip demo: {received} poses received; stopped")
        for sig, handler in previous.items():  # last: a signal after this finds everything stopped
            signal.signal(sig, handler)
    if errors:
        raise errors[0]
    return 0


if __name__ == "__main__":
    sys.exit(main())
