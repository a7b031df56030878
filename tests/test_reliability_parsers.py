"""Bad bytes: every protocol parser survives random bytes, damage, garbage and splits, and rejects absurd values.

The properties are the ones `make fuzz` checks a million times (prosip.tools.fuzz); here hypothesis drives
them with bounded, derandomized examples so the suite stays fast and deterministic.
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from prosip.drivers import bno08x, hub, slimevr, witmotion, xsens
from prosip.drivers.base import Transport
from prosip.drivers.sensor_common import SensorStreamDevice
from prosip.tools.fuzz import (
    MUTATIONS,
    TARGETS,
    check_damage,
    check_random,
    check_split,
    feed_all,
    mutate,
)

FUZZ = settings(max_examples=60, deadline=None, derandomize=True, database=None,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
NAMES = sorted(TARGETS)


def units_for(name: str, seed: int, groups: int = 4) -> list[bytes]:
    target = TARGETS[name]
    return target.frames(np.random.default_rng(seed), groups * target.cycle)


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(data=st.binary(max_size=600), chunk=st.integers(1, 80))
def test_random_bytes_never_raise_and_give_only_plausible_samples(name: str, data: bytes, chunk: int) -> None:
    target = TARGETS[name]
    if target.message_oriented:
        chunks = [data[i : i + 64] for i in range(0, len(data), 64)]
    else:
        chunks = [data[i : i + chunk] for i in range(0, len(data), chunk)]
    check_random(target, data, chunks)


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(seed=st.integers(0, 2**16), index=st.integers(0, 1), how=st.sampled_from(MUTATIONS),
       mut_seed=st.integers(0, 2**16))
def test_damaged_frame_gives_no_sample_and_the_stream_resynchronises(name: str, seed: int, index: int, how: str,
                                                                    mut_seed: int) -> None:
    """A frame with a bad checksum yields nothing; every frame from the second after it is decoded."""
    target = TARGETS[name]
    units = units_for(name, seed)
    index = index * target.cycle + mut_seed % target.cycle  # damage in the first two groups, two intact follow
    damaged = mutate(np.random.default_rng(mut_seed), units[index], how)
    check_damage(target, units, index, damaged, rng=np.random.default_rng(mut_seed))


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(seed=st.integers(0, 2**16), garbage=st.binary(min_size=1, max_size=300), chunk_seed=st.integers(0, 2**16))
def test_garbage_between_valid_frames_resynchronises_and_is_counted(name: str, seed: int, garbage: bytes,
                                                                   chunk_seed: int) -> None:
    target = TARGETS[name]
    units = units_for(name, seed)
    out = check_damage(target, units, target.cycle, None, garbage=garbage, rng=np.random.default_rng(chunk_seed))
    if not target.message_oriented:
        assert out.detected or garbage.count(0) == len(garbage)  # hub: bare delimiters are empty frames, no error


@pytest.mark.parametrize("name", NAMES)
@FUZZ
@given(seed=st.integers(0, 2**16), cut=st.integers(1, 10_000))
def test_truncated_frame_before_valid_frames(name: str, seed: int, cut: int) -> None:
    target = TARGETS[name]
    units = units_for(name, seed)
    wire = target.wire(units[0])
    check_damage(target, units, target.cycle, None, garbage=wire[: 1 + cut % (len(wire) - 1)])


@pytest.mark.parametrize("name", [n for n in NAMES if not TARGETS[n].message_oriented])
def test_valid_stream_split_at_every_byte_boundary(name: str) -> None:
    target = TARGETS[name]
    units = units_for(name, 7, groups=2)
    total = sum(len(target.wire(u)) for u in units)
    for cut in range(total + 1):
        check_split(target, units, cut)


def test_short_hid_reports_are_rejected_and_counted() -> None:
    """A short read that cuts a 16-byte record is refused whole; whole records (16, 32, 48 bytes) still decode."""
    target = TARGETS["slimevr"]
    report = units_for("slimevr", 3, groups=1)[0]
    whole = feed_all(target, target.make_parser(), [report])[0]
    parser = target.make_parser()
    for cut in range(len(report)):
        got = feed_all(target, parser, [report[:cut]])[0]
        if cut % slimevr.RECORD_SIZE:
            assert got == []
        else:
            assert len(got) <= len(whole)
    assert parser.stats.framing_errors == len(report) - len(report) // slimevr.RECORD_SIZE + 1  # incl. empty read


# --- values that pass the checksum but are absurd ----------------------------------------------------
GOOD_Q = [1.0, 0.0, 0.0, 0.0]
GOOD_ACC = [0.0, 0.0, 9.81]
NAN, INF = math.nan, math.inf


def _hub(quat, acc, gyro=None, fmt=hub.FORMAT_F32) -> bytes:
    return hub.encode_frame(1, 1000, [hub.HubReading(quat, acc, gyro)], fmt=fmt, gyro=gyro is not None)


def _xsens(quat, acc, gyro=None) -> bytes:
    items = (xsens.mtdata2_item(xsens.QUATERNION, xsens.encode_values(list(quat), 0))
             + xsens.mtdata2_item(xsens.ACCELERATION, xsens.encode_values(list(acc), 0)))
    if gyro is not None:
        items += xsens.mtdata2_item(xsens.RATE_OF_TURN, xsens.encode_values(list(gyro), 0))
    return xsens.build_message(xsens.MTDATA2, items)


def _wit_quat(values) -> bytes:
    return witmotion.build_frame(witmotion.ACC, (0, 0, 2048, 2500)) + witmotion.build_frame(witmotion.QUATERNION,
                                                                                           values)


def _wit_angle(roll, pitch, yaw) -> bytes:
    return witmotion.build_frame(witmotion.ACC, (0, 0, 2048, 2500)) + witmotion.build_frame(witmotion.ANGLE,
                                                                                           (roll, pitch, yaw, 0))


def _slime(quat_xyzw, acc) -> bytes:
    rec = struct.pack("<BB4h3h", slimevr.FULL, 1, *quat_xyzw, *acc)
    return rec + slimevr.registration_record(2, 0x1234) * 3


ABSURD = {
    "hub": [("NaN quaternion", _hub([NAN, 0, 0, 0], GOOD_ACC)), ("Inf acceleration", _hub(GOOD_Q, [INF, 0, 0])),
            ("quaternion norm 2", _hub([2, 0, 0, 0], GOOD_ACC)), ("acceleration 1000 m/s²", _hub(GOOD_Q, [1000, 0, 0])),
            ("rate of turn 500 rad/s", _hub(GOOD_Q, GOOD_ACC, [500, 0, 0])),
            ("NaN rate of turn", _hub(GOOD_Q, GOOD_ACC, [NAN, 0, 0])),
            ("int16 quaternion norm 1.4", _hub([1, 1, 0, 0], GOOD_ACC, fmt=hub.FORMAT_I16))],
    "xsens": [("NaN quaternion", _xsens([NAN, 0, 0, 0], GOOD_ACC)), ("Inf acceleration", _xsens(GOOD_Q, [0, INF, 0])),
              ("quaternion norm 0.5", _xsens([0.5, 0, 0, 0], GOOD_ACC)),
              ("acceleration 1e4 m/s²", _xsens(GOOD_Q, [0, 0, 1e4])),
              ("rate of turn 1e3 rad/s", _xsens(GOOD_Q, GOOD_ACC, [1e3, 0, 0])),
              ("-Inf rate of turn", _xsens(GOOD_Q, GOOD_ACC, [0, -INF, 0]))],
    "witmotion": [("quaternion norm 1.4", _wit_quat((32767, 32767, 0, 0))),
                  ("zero quaternion", _wit_quat((0, 0, 0, 0))),
                  ("pitch 120°", _wit_angle(0, int(120 / 180 * 32768), 0))],
    "bno08x": [("yaw 200°", bno08x.build_frame(0, 20000, 0, 0, (0, 0, 1000))),
               ("pitch 100°", bno08x.build_frame(0, 0, 10000, 0, (0, 0, 1000))),
               ("acceleration 20 g", bno08x.build_frame(0, 0, 0, 0, (20000, 0, 1000)))],
    "slimevr": [("quaternion norm 2", _slime((32767, 32767, 32767, 32767), (0, 0, 0))),
                ("zero quaternion", _slime((0, 0, 0, 0), (0, 0, 1000)))],
}
GOOD = {
    "hub": _hub(GOOD_Q, GOOD_ACC),
    "xsens": _xsens(GOOD_Q, GOOD_ACC),
    "witmotion": _wit_quat((32767, 0, 0, 0)),
    "bno08x": bno08x.build_frame(1, 0, 0, 0, (0, 0, 1000)),
    "slimevr": _slime((0, 0, 0, 32767), (0, 0, 1000)),
}


@pytest.mark.parametrize(("name", "what", "frame"), [(n, w, f) for n, cases in ABSURD.items() for w, f in cases])
def test_absurd_values_with_a_valid_checksum_are_rejected_and_counted(name: str, what: str, frame: bytes) -> None:
    target = TARGETS[name]
    parser = target.make_parser()
    assert feed_all(target, parser, [frame]) == [[]], what
    assert parser.stats.rejected_values == 1
    assert parser.stats.checksum_errors == 0  # it really passed the checksum
    assert len(feed_all(target, parser, [GOOD[name]])[0]) == 1  # and the next good frame is decoded


class _BytesTransport(Transport):
    """A transport that replays fixed byte chunks (the counters' path to `status`, no hardware needed)."""

    def __init__(self, chunks: list[bytes], message_oriented: bool = False) -> None:
        super().__init__("test")
        self.chunks = list(chunks)
        self.message_oriented = message_oriented

    def open(self) -> None: ...

    def read(self, timeout: float) -> bytes:
        return self.chunks.pop(0) if self.chunks else b""

    def write(self, data: bytes) -> None: ...

    def close(self) -> None: ...


@pytest.mark.parametrize("name", NAMES)
def test_errors_are_counted_in_the_device_status(name: str) -> None:
    target = TARGETS[name]
    units = units_for(name, 11)
    bad = bytearray(target.wire(units[1]))
    bad[len(bad) // 2] ^= 0x10
    chunks = [b"\x13\x37garbage", target.wire(units[0]), bytes(bad), ABSURD[name][0][1], target.wire(units[2])]
    device = SensorStreamDevice(_BytesTransport(chunks, target.message_oriented), target.make_parser(), name=name)
    device.open()
    while device.transport.chunks:
        device.read(0.0)
    status = device.status()
    assert status["bytes_skipped"] > 0 and status["rejected_values"] >= 1
    assert status["checksum_errors"] + status["framing_errors"] >= 1
    assert status["frames"] >= 2
