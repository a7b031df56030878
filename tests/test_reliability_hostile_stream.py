"""Hostile samples and damaged recordings (issue 15): nothing wedges the daemon, SIGTERM always works, a
damaged recording replays everything that is intact and says how much was skipped, no NaN is published."""

from __future__ import annotations

import math
import os
import signal
import struct
import subprocess
import sys
import textwrap
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from prosip.daemon.assembler import FrameAssembler
from prosip.daemon.config import DaemonConfig, DeviceConfig
from prosip.daemon.pipeline import Pipeline
from prosip.drivers.base import EndOfStream
from prosip.drivers.mock import MockDevice
from prosip.drivers.replay import open_replay
from prosip.errors import InputFileError
from prosip.recording import SYNC, RecordingWriter, iter_records, read_recording
from prosip.skeleton import FPS, NUM_SENSORS
from prosip.tools.soak import PoseCollector, console_script, free_tcp_endpoint, mock_calibration_dict
from prosip.types import Sample

DEMO = Path(__file__).resolve().parents[1] / "prosip" / "assets" / "demo_recording.prosiprec"
ABSURD = [1e20, -1e20, 1e300, math.inf, -math.inf, math.nan, 2e10]


def _frame_samples(k: int, t: float | None = None) -> list[Sample]:
    q = np.array([1.0, 0.0, 0.0, 0.0])
    t = k / FPS if t is None else t
    return [Sample(f"s{slot}", slot, t, 1000.0 + t, q, np.array([0.0, 9.81, 0.0])) for slot in range(NUM_SENSORS)]


# --- the assembler -------------------------------------------------------------------------------------
@pytest.mark.parametrize("clock", ["device", "aligned"])
@pytest.mark.parametrize("field", ["device_time", "host_time"])
def test_absurd_sample_times_are_rejected_and_never_wedge_the_assembler(clock: str, field: str) -> None:
    asm = FrameAssembler(clock=clock)
    frames = 0
    for k in range(120):
        for s in _frame_samples(k):
            frames += len(asm.add(s))
        if k == 60:  # CRC-valid samples with absurd times, as a driver or a recording could deliver them
            for value in ABSURD:
                started = time.thread_time()  # this thread's CPU time: a preemption does not count, a wedge does
                out = asm.add(replace(_frame_samples(k)[0], **{field: value}))
                assert time.thread_time() - started < 0.5 and out == []
    assert int(asm.rejected.sum()) == len(ABSURD)
    assert frames >= 110 and asm.resyncs == 0  # the grid went on as if they had never come


def test_one_sample_emits_at_most_the_ticks_it_covers() -> None:
    asm = FrameAssembler()
    for k in range(10):
        for s in _frame_samples(k):
            asm.add(s)
    ahead = replace(_frame_samples(9)[0], device_time=9 / FPS + 0.9)  # within the resync window: no re-anchor
    out = asm.add(ahead)
    assert 0 < len(out) <= int((0.9 + asm.late_tolerance) * FPS) + 4


# --- replay: unusable times, absurd host-time jumps -----------------------------------------------------
def _write(path: Path, samples: list[Sample], calibration: dict | None = None) -> Path:
    with RecordingWriter(path, {"created_by": "test"}, fsync_interval=-1) as w:
        if calibration is not None:
            w.write_calibration(calibration)
        for s in samples:
            w.write_sample(s)
    return path


def test_real_time_replay_never_stalls_on_inf_or_absurd_host_times(tmp_path: Path) -> None:
    samples = [s for k in range(30) for s in _frame_samples(k)]
    samples[7] = replace(samples[7], host_time=math.inf)  # stalled a real-time replay forever before
    samples[8] = replace(samples[8], device_time=1e20)
    for i in range(60, len(samples)):  # a host clock that jumps 11 days ahead, then one that jumps back
        samples[i] = replace(samples[i], host_time=samples[i].host_time + 1e6 - (2e6 if i >= 120 else 0))
    dev = open_replay(str(_write(tmp_path / "r.prosiprec", samples)), speed=1.0)
    dev.open()
    got, started = [], time.monotonic()
    with pytest.raises(EndOfStream, match="2 sample.s. with unusable times skipped"):
        while time.monotonic() - started < 10:
            got += dev.read(0.05)
    assert time.monotonic() - started < 4.0  # 30 frames = 0.5 s of recording (a stall would be forever)
    assert len(got) == len(samples) - 2 and dev.status()["rejected_samples"] == 2
    assert dev.status()["time_jumps"] == 2
    host = np.array([s.host_time for s in got])
    assert np.all(np.isfinite(host)) and host.max() - host.min() < 2.0


def _tiny_pipeline(recording: Path, model: Path, **cfg) -> tuple[Pipeline, PoseCollector]:
    config = DaemonConfig(devices=[DeviceConfig(f"replay:{recording}", options={"speed": 0})], model=model,
                          endpoint=free_tcp_endpoint(), sndhwm=100_000, wait_subscriber=10.0, **cfg)
    pipeline = Pipeline(config)
    return pipeline, PoseCollector(pipeline.open_sockets().bound_endpoint, keep_payloads=True)


def _run(pipeline: Pipeline, collector: PoseCollector, timeout: float = 60.0) -> None:
    thread = threading.Thread(target=pipeline.run, daemon=True)
    thread.start()
    thread.join(timeout)
    assert not thread.is_alive(), "the pipeline did not finish"
    collector.wait_for(lambda c: c.statuses and c.statuses[-1].get("state") == "ended", 3.0)
    collector.close()


def _mock_recording(path: Path, frames: int, damage=None) -> int:
    device = MockDevice(seed=0, fast=True, loop=True)
    written = 0
    with RecordingWriter(path, {"created_by": "test"}, fsync_interval=-1) as w:
        w.write_calibration(mock_calibration_dict(device))
        for k in range(frames):
            for sample in device.frame_samples(k, 1000.0 + k / FPS):
                w.write_sample(damage(k, sample) if damage else sample)
                written += 1
    return written


def test_a_replay_with_absurd_sample_times_finishes_and_publishes_every_frame(tmp_path: Path,
                                                                              tiny_model_path: Path) -> None:
    bad = {(200, 0): {"device_time": 1e20}, (201, 1): {"host_time": math.inf}, (202, 2): {"device_time": math.nan}}
    rec = tmp_path / "absurd.prosiprec"
    _mock_recording(rec, 300, lambda k, s: replace(s, **bad[(k, s.site)]) if (k, s.site) in bad else s)
    pipeline, collector = _tiny_pipeline(rec, tiny_model_path)
    _run(pipeline, collector)
    assert pipeline.ended and collector.seqs == list(range(300))
    assert all(np.all(np.isfinite(p["pose"])) and np.all(np.isfinite(p["joints"])) for p in collector.payloads)
    assert collector.statuses[-1]["devices"][0]["device"]["rejected_samples"] == 3


def test_a_non_finite_pose_is_never_published_and_is_counted(tmp_path: Path, tiny_model_path: Path) -> None:
    rec = tmp_path / "ok.prosiprec"
    _mock_recording(rec, 120)
    pipeline, collector = _tiny_pipeline(rec, tiny_model_path)
    push = pipeline.window.push

    def poisoned(ori, acc, tag=None, **options):  # a model (or a calibration) that lets NaN through every 10th frame
        out = push(ori, acc, tag, **options)
        if out is not None and out.tag.index % 10 == 0:
            out.local_rot[3] = np.nan
            if out.axis_angle is not None:  # a model with its post-processing in the graph
                out.axis_angle[9] = np.nan
        return out

    pipeline.window.push = poisoned
    _run(pipeline, collector)
    assert collector.payloads and all(np.all(np.isfinite(p["pose"])) for p in collector.payloads)
    dropped = collector.statuses[-1]["nonfinite_dropped"]
    assert dropped >= 9 and len(collector.seqs) == 120 - dropped and collector.seqs == list(range(len(collector.seqs)))


# --- SIGTERM always works ----------------------------------------------------------------------------------
WEDGED = textwrap.dedent("""
    import sys, threading
    import prosip.daemon.main as main
    import prosip.daemon.pipeline as pipeline
    from prosip.daemon.config import DaemonConfig
    from prosip.errors import cli_entry

    main.STOP_GRACE_S = 0.5
    HOW = sys.argv[1]

    class Wedged:  # a stage that never returns to the main loop and ignores stop()
        def __init__(self, cfg): self.devices = []
        def open_sockets(self): pass
        def stop(self): pass
        def run(self):
            print("ready", flush=True)
            if HOW == "python":
                while True:
                    pass
            threading.Event().wait()  # blocked in C: only the last resort ends it

    pipeline.Pipeline = Wedged
    sys.exit(cli_entry("prosipd")(lambda: main.run_daemon(DaemonConfig()))())
""")


@pytest.mark.parametrize(("how", "code"), [("python", 130), ("blocked", 128 + signal.SIGTERM)])
def test_sigterm_ends_a_wedged_daemon(tmp_path: Path, how: str, code: int) -> None:
    proc = subprocess.Popen([sys.executable, "-c", WEDGED, how], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        sent = time.monotonic()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert time.monotonic() - sent < 5.0
    assert "interrupting the main loop" in err
    if how == "blocked":
        assert "exiting now" in err


# --- recordings damaged after the fact ---------------------------------------------------------------------
@pytest.fixture(scope="module")
def v2_recording(tmp_path_factory) -> tuple[Path, int]:
    path = tmp_path_factory.mktemp("rec") / "session.prosiprec"
    return path, _mock_recording(path, 300)


def _damaged(src: Path, dst: Path, edit) -> Path:
    data = bytearray(src.read_bytes())
    dst.write_bytes(bytes(edit(data)))
    return dst


def _first_sample_offset(data: bytes) -> int:
    """Offset of the first sample record (after the header and calibration records)."""
    pos = 10
    for _ in range(2):
        if data[pos:pos + 4] == SYNC:
            pos += 12 + struct.unpack_from("<I", data, pos + 4)[0]
        else:
            pos += 8 + struct.unpack_from("<I", data, pos)[0]
    return pos


def _flip(at: float):
    def edit(data: bytearray) -> bytearray:
        data[int(len(data) * at)] ^= 0x10
        return data
    return edit


def _bad_first_length(data: bytearray) -> bytearray:
    first = _first_sample_offset(data)
    length_at = first + 4 if data[first:first + 4] == SYNC else first
    data[length_at + 3] = 0x7F
    return data


def _zeros(data: bytearray) -> bytearray:
    n = len(data)
    data[n // 3:n // 3 + 5000] = bytes(5000)
    return data


def _insert(data: bytearray) -> bytearray:
    return data[: len(data) // 2] + bytearray(os.urandom(777)) + data[len(data) // 2:]


def _delete(data: bytearray) -> bytearray:
    return data[: len(data) // 2] + data[len(data) // 2 + 999:]


@pytest.mark.parametrize(("edit", "max_lost"), [
    (_flip(0.22), 1), (_bad_first_length, 1), (_zeros, 5000 // 100 + 2), (_insert, 1), (_delete, 999 // 100 + 2),
])
@pytest.mark.parametrize("which", ["v2", "v1-demo"])
def test_a_damaged_recording_keeps_every_intact_record(tmp_path: Path, v2_recording, which: str, edit,
                                                       max_lost: int) -> None:
    src, total = (v2_recording if which == "v2" else (DEMO, 7020))
    original = read_recording(src)
    assert len(original.samples) == total and not original.skipped and original.torn is None
    rec = read_recording(_damaged(src, tmp_path / "damaged.prosiprec", edit))
    lost = total - len(rec.samples)
    assert 0 <= lost <= max_lost, (which, lost)
    assert len(rec.skipped) == 1 and rec.torn is None and 0 < rec.skipped_bytes < 6000
    kept = {(s.sensor_id, s.device_time) for s in original.samples}
    assert all((s.sensor_id, s.device_time) in kept for s in rec.samples)  # nothing invented
    times = [(s.device_time, s.sensor_id) for s in rec.samples]
    assert times == sorted(times, key=lambda t: t[0]) or which == "v1-demo"
    assert rec.calibration is not None


def test_a_damaged_header_keeps_the_records_after_it(tmp_path: Path, v2_recording) -> None:
    src, total = v2_recording

    def edit(data: bytearray) -> bytearray:
        data[30] ^= 0xFF
        return data

    rec = read_recording(_damaged(src, tmp_path / "h.prosiprec", edit))
    assert "damaged_header" in rec.metadata and len(rec.samples) == total
    assert rec.skipped[0].offset == 10 and "header" in rec.skipped[0].problem


def test_resynchronising_a_crafted_file_is_bounded(tmp_path: Path, v2_recording) -> None:
    src, _ = v2_recording
    fake = (SYNC + struct.pack("<II", 1 << 20, 0)) * 200_000  # 2.4 MB of markers that each claim 1 MB
    path = tmp_path / "crafted.prosiprec"
    path.write_bytes(src.read_bytes()[:2000] + fake)
    started = time.monotonic()
    rec = read_recording(path)
    assert time.monotonic() - started < 5.0
    assert rec.torn is not None and "too extensive" in rec.torn.problem


def test_nothing_but_damage_is_still_a_one_line_error(tmp_path: Path) -> None:
    path = tmp_path / "junk.prosiprec"
    path.write_bytes(b"PROSIPR\x00\x02\x00" + bytes(5000))
    with pytest.raises(InputFileError, match="header is missing or damaged"):
        list(iter_records(path))


def _replay(path: Path, model: Path) -> subprocess.CompletedProcess:
    return subprocess.run([console_script("prosip-replay"), str(path), "--fast", "--model", str(model),
                           "--endpoint", free_tcp_endpoint()], capture_output=True, text=True, timeout=120)


def test_prosip_replay_reports_what_it_skipped_and_fails_when_nothing_is_valid(tmp_path: Path, v2_recording,
                                                                               tiny_model_path: Path) -> None:
    src, total = v2_recording
    damaged = _damaged(src, tmp_path / "damaged.prosiprec", _flip(0.5))
    empty = tmp_path / "empty.prosiprec"
    with RecordingWriter(empty, {"created_by": "test"}) as w:
        w.write_calibration(mock_calibration_dict(MockDevice(seed=0, fast=True)))
    only_bad = _damaged(src, tmp_path / "only_bad.prosiprec",
                        lambda d: d[: _first_sample_offset(d)] + bytes(len(d) - _first_sample_offset(d)))
    results = {}
    threads = [threading.Thread(target=lambda p=p: results.__setitem__(p, _replay(p, tiny_model_path)))
               for p in (damaged, empty, only_bad)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    ok = results[damaged]
    assert ok.returncode == 0, ok.stderr
    assert f"replayed {total - 1} samples" in ok.stderr and "1 damaged region(s) skipped" in ok.stderr
    for path in (empty, only_bad):
        res = results[path]
        errors = [line for line in res.stderr.splitlines() if line.startswith("prosip-replay: error:")]
        assert res.returncode == 2 and len(errors) == 1 and "Traceback" not in res.stderr, res.stderr
        assert str(path) in errors[0] and "no valid sample in the recording" in errors[0]
