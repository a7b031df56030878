"""Session recordings: round trip, torn tails, kill -9, bad files, write failures."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from prosip.errors import InputFileError, ProsipError
from prosip.recording import RecordingError, RecordingWriter, iter_records, read_recording
from prosip.types import AccFrame, Sample


def make_samples(n: int, seed: int = 0) -> list[Sample]:
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        q = rng.normal(size=4)
        out.append(
            Sample(
                sensor_id=f"hub:{i % 6}" if i % 7 else "/dev/ttyUSB2",
                site=(i % 6) if i % 5 else None,
                device_time=i / 60 + 1e-9 * i,
                host_time=1000.0 + i / 60 + rng.normal() * 1e-3,
                quat=q / np.linalg.norm(q),
                acc=rng.normal(size=3) * 9.8,
                acc_frame=AccFrame.WORLD if i % 3 == 0 else AccFrame.SENSOR,
                acc_includes_gravity=bool(i % 2),
                gyro=None if i % 4 == 0 else rng.normal(size=3),
                flags=i % 4,  # SampleFlag bits (an Xsens StatusWord's filter-invalid / clipped)
            )
        )
    return out


def assert_same_sample(a: Sample, b: Sample) -> None:
    assert (a.sensor_id, a.site, a.device_time, a.host_time) == (b.sensor_id, b.site, b.device_time, b.host_time)
    assert a.acc_frame == b.acc_frame and a.acc_includes_gravity == b.acc_includes_gravity and a.flags == b.flags
    np.testing.assert_array_equal(a.quat, b.quat)
    np.testing.assert_array_equal(a.acc, b.acc)
    if a.gyro is None:
        assert b.gyro is None
    else:
        np.testing.assert_array_equal(a.gyro, b.gyro)


def test_round_trip_all_fields(tmp_path: Path) -> None:
    path = tmp_path / "s.prec"
    samples = make_samples(50)
    calib = {"version": 1, "R_SB": np.eye(3)[None].repeat(6, 0), "sites": ["a", "b"], "ok": True}
    with RecordingWriter(path, {"devices": ["hub:/dev/ttyUSB0"], "config": {"fps": 60}}) as w:
        for s in samples[:20]:
            w.write_sample(s)
        w.write_calibration(calib)
        w.write_event({"type": "calibrated", "note": "T-pose"})
        for s in samples[20:]:
            w.write_sample(s)
    rec = read_recording(path)
    assert not rec.torn_tail
    assert rec.metadata["devices"] == ["hub:/dev/ttyUSB0"] and rec.metadata["config"] == {"fps": 60}
    assert rec.metadata["format_version"] == 3 and "start_time" in rec.metadata
    assert len(rec.samples) == 50
    for a, b in zip(samples, rec.samples, strict=True):
        assert_same_sample(a, b)
    assert rec.calibration["R_SB"] == np.eye(3)[None].repeat(6, 0).tolist()
    assert rec.events[0]["type"] == "calibrated" and "host_time" in rec.events[0]
    kinds = [k for k, _ in iter_records(path)]
    assert kinds[0] == "metadata" and kinds[21] == "calibration" and kinds[22] == "event"


def test_a_format_2_recording_reads_with_no_sensor_flags(tmp_path: Path) -> None:
    """Format 2 (before Sample.flags was recorded) stored 10-field sample records: they read as flags 0."""
    import struct
    import zlib

    import msgpack

    def record(payload: list) -> bytes:  # the documented layout: sync | length | crc32(length + payload) | payload
        body = msgpack.packb(payload, use_bin_type=True)
        length = struct.pack("<I", len(body))
        return b"\xc1PRS" + length + struct.pack("<I", zlib.crc32(body, zlib.crc32(length))) + body

    path = tmp_path / "v2.prosiprec"
    sample = ["s", "hub:0", 0, 1.5, 1000.0, [1.0, 0.0, 0.0, 0.0], [0.0, 9.81, 0.0], "sensor", True, None]
    path.write_bytes(b"PROSIPR\x00" + struct.pack("<H", 2) + record(["h", {"format_version": 2}]) + record(sample))
    rec = read_recording(path)
    assert rec.skipped == [] and len(rec.samples) == 1
    assert rec.samples[0].flags == 0 and rec.samples[0].device_time == 1.5 and rec.samples[0].site == 0


def test_torn_tail_at_every_cut_reads_back_complete_records(tmp_path: Path) -> None:
    path = tmp_path / "full.prec"
    samples = make_samples(12, seed=1)
    ends = []
    with RecordingWriter(path, {"k": 1}) as w:
        ends.append(path.stat().st_size)
        for s in samples:
            w.write_sample(s)
            ends.append(path.stat().st_size)
    data = path.read_bytes()
    rng = np.random.default_rng(3)
    cuts = sorted(set(rng.integers(ends[0], len(data), size=40).tolist()) | set(ends))
    for cut in cuts:
        torn = tmp_path / "torn.prec"
        torn.write_bytes(data[:cut])
        rec = read_recording(torn)
        complete = sum(1 for e in ends[1:] if e <= cut)
        assert len(rec.samples) == complete, cut
        assert rec.torn_tail == (cut not in ends), cut
        if rec.torn_tail:
            assert rec.torn.offset == ends[complete] and rec.torn.dropped_bytes == cut - ends[complete]
    # a flipped byte inside the last record is a checksum failure, reported as a torn tail
    bad = bytearray(data)
    bad[-3] ^= 0xFF
    torn.write_bytes(bytes(bad))
    rec = read_recording(torn)
    assert len(rec.samples) == 11 and "checksum" in rec.torn.problem


WRITER = """
import sys, time
import numpy as np
from prosip.recording import RecordingWriter
from prosip.types import Sample
with RecordingWriter(sys.argv[1], {"who": "child"}) as w:
    i = 0
    while True:
        w.write_sample(Sample("hub:0", 0, i / 60, float(i), np.array([1.0, 0, 0, 0]), np.zeros(3)))
        if i == 200:
            print("ready", flush=True)
        i += 1
"""


def test_kill_9_loses_at_most_the_last_record(tmp_path: Path) -> None:
    path = tmp_path / "killed.prec"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait(10)
    rec = read_recording(path)
    assert rec.metadata["who"] == "child"
    n = len(rec.samples)
    assert n > 200
    # every record that was started is complete except possibly the one being written
    assert [s.host_time for s in rec.samples] == [float(i) for i in range(n)]
    if rec.torn_tail:
        assert rec.torn.dropped_bytes < 200


@pytest.mark.parametrize(
    ("content", "problem"),
    [
        (b"", "not a prosip recording"),
        (b"hello world, this is text\n", "bad magic"),
        (b"PROSIPR\x00\x09\x00", "newer than supported"),
        (b"PROSIPR\x00\x01\x00\x05\x00\x00\x00\x00\x00\x00\x00abc", "header is missing or damaged"),
    ],
)
def test_bad_file_is_one_line_input_error(tmp_path: Path, content: bytes, problem: str) -> None:
    path = tmp_path / "bad.prec"
    path.write_bytes(content)
    with pytest.raises(InputFileError) as err:
        read_recording(path)
    msg = str(err.value)
    assert problem in msg and str(path) in msg and "\n" not in msg


def test_missing_file_and_directory(tmp_path: Path) -> None:
    with pytest.raises(InputFileError, match="not found"):
        read_recording(tmp_path / "nope.prec")
    with pytest.raises(InputFileError, match="directory"):
        read_recording(tmp_path)


def test_write_failures_raise_recording_error(tmp_path: Path) -> None:
    with pytest.raises(RecordingError, match="cannot create recording"):
        RecordingWriter(tmp_path / "no" / "such" / "dir.prec", {})
    assert issubclass(RecordingError, ProsipError)
    if not Path("/dev/full").exists():
        pytest.skip("/dev/full not available")
    with pytest.raises(RecordingError, match="failed"):
        w = RecordingWriter("/dev/full", {})
        for s in make_samples(10):
            w.write_sample(s)


@settings(max_examples=60, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.binary(max_size=600))
def test_arbitrary_bytes_after_the_header_are_a_torn_tail_or_records(tmp_path: Path, tail: bytes) -> None:
    path = tmp_path / "fuzz.prec"
    path.unlink(missing_ok=True)  # one tmp_path for all examples; the writer never overwrites a recording
    with RecordingWriter(path, {"k": 1}) as w:
        w.write_sample(make_samples(1)[0])
    with open(path, "ab") as f:
        f.write(tail)
    rec = read_recording(path)  # never raises for a good header
    assert len(rec.samples) >= 1
    assert rec.torn_tail == bool(tail)
