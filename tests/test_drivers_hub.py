"""The hub protocol: encoder/decoder round trip, the spec's examples, resynchronisation, rejection."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import numpy as np
import pytest
from cobs import cobs
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from prosip.drivers.hub import (
    FORMAT_F32,
    FORMAT_I16,
    HubProtocol,
    HubReading,
    crc32,
    encode_frame,
    encode_message,
    encode_payload,
    encode_text,
)
from prosip.types import AccFrame

DOC = Path(__file__).resolve().parents[1] / "docs" / "HUB_PROTOCOL.md"


def random_readings(rng: np.random.Generator, n: int = 6, gyro: bool = True) -> list[HubReading]:
    out = []
    for _ in range(n):
        q = rng.normal(size=4)
        out.append(HubReading(q / np.linalg.norm(q), rng.normal(size=3) * 5, rng.normal(size=3) if gyro else None))
    return out


def doc_hex(name: str) -> bytes:
    text = DOC.read_text()
    match = re.search(rf"```hex {re.escape(name)}\n(.*?)```", text, re.S)
    assert match, f"example {name} missing from {DOC}"
    return bytes.fromhex(match.group(1))


def example_b_readings() -> list[HubReading | None]:
    g = 9.8125
    return [
        HubReading([1, 0, 0, 0], [0, 0, g]),
        HubReading([0.5, 0.5, 0.5, 0.5], [0, g, 0]),
        HubReading([0, 0, 0, 1], [0, 0, g]),
        None,
        HubReading([0.5, -0.5, -0.5, 0.5], [-g, 0, 0]),
        HubReading([0, 1, 0, 0], [0, 0, -g]),
    ]


def test_spec_examples_match_the_encoder() -> None:
    a = encode_payload(1, 1_000_000, [HubReading([1, 0, 0, 0], [0.5, -0.25, 9.81])], fmt=FORMAT_I16)
    assert a == doc_hex("example-a-message")
    assert encode_message(a) == doc_hex("example-a-wire")
    b = encode_payload(0xFFFF, 0xFFFFFF00, example_b_readings())
    assert b == doc_hex("example-b-message") and len(b) == 184
    assert encode_frame(0xFFFF, 0xFFFFFF00, example_b_readings()) == doc_hex("example-b-wire")
    # the spec's check values
    assert crc32(b"123456789") == 0xCBF43926
    assert cobs.encode(bytes.fromhex("11220033")) == bytes.fromhex("0311220233")
    assert struct.unpack("<I", a[-4:])[0] == crc32(a[:-4]) == 0x52613268


def test_decode_spec_example_b() -> None:
    proto = HubProtocol()
    samples = proto.feed(doc_hex("example-b-wire"), host_time=12.5)
    assert [s.sensor_id for s in samples] == ["hub:0", "hub:1", "hub:2", "hub:4", "hub:5"]
    assert [s.site for s in samples] == [0, 1, 2, 4, 5]
    np.testing.assert_array_equal(samples[1].quat, [0.5, 0.5, 0.5, 0.5])
    np.testing.assert_array_equal(samples[3].acc, [-9.8125, 0, 0])
    s = samples[0]
    assert s.host_time == 12.5 and s.device_time == pytest.approx(0xFFFFFF00 * 1e-6)
    assert s.acc_frame == AccFrame.SENSOR and s.acc_includes_gravity and s.gyro is None
    assert proto.stats.frames == 1 and proto.stats.rejected_values == 0


@pytest.mark.parametrize(
    ("fmt", "gyro"), [(FORMAT_F32, False), (FORMAT_F32, True), (FORMAT_I16, False), (FORMAT_I16, True)]
)
def test_round_trip(fmt: int, gyro: bool) -> None:
    rng = np.random.default_rng(fmt * 2 + gyro)
    proto = HubProtocol()
    sent = []
    stream = b""
    for k in range(20):
        readings = random_readings(rng, gyro=gyro)
        sent.append(readings)
        stream += encode_frame(k, 1000 + k * 16667, readings, fmt=fmt, gyro=gyro)
    samples = proto.feed(stream, 1.0)
    assert len(samples) == 120 and proto.stats.frames == 20
    tol = 1e-6 if fmt == FORMAT_F32 else 1 / 256
    for k in range(20):
        for slot in range(6):
            s, r = samples[k * 6 + slot], sent[k][slot]
            assert s.sensor_id == f"hub:{slot}" and s.site == slot
            assert s.device_time == pytest.approx((1000 + k * 16667) * 1e-6)
            np.testing.assert_allclose(s.quat, r.quat, atol=1e-4 if fmt else 1e-6)
            np.testing.assert_allclose(s.acc, r.acc, atol=tol)
            if gyro:
                np.testing.assert_allclose(s.gyro, r.gyro, atol=1e-6 if fmt == FORMAT_F32 else 1 / 512)


def test_split_at_every_byte_boundary() -> None:
    rng = np.random.default_rng(1)
    stream = b"".join(encode_frame(k, k * 16667, random_readings(rng), gyro=True) for k in range(3))
    whole = HubProtocol().feed(stream, 0.0)
    for cut in range(1, len(stream)):
        proto = HubProtocol()
        got = proto.feed(stream[:cut], 0.0) + proto.feed(stream[cut:], 0.0)
        assert len(got) == 18, cut
        np.testing.assert_array_equal([s.acc for s in got], [s.acc for s in whole])
        assert proto.stats.checksum_errors == proto.stats.framing_errors == 0
    # and one byte at a time
    proto = HubProtocol()
    got = [s for b in stream for s in proto.feed(bytes([b]), 0.0)]
    assert len(got) == 18


def test_garbage_between_frames_and_resync() -> None:
    rng = np.random.default_rng(2)
    proto = HubProtocol()
    stream = rng.integers(0, 256, 500, dtype=np.uint8).tobytes()  # starts mid-nowhere
    for k in range(30):
        stream += encode_frame(k, k * 16667, random_readings(rng))
        stream += rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8).tobytes()
    samples = proto.feed(stream, 0.0)
    assert proto.stats.frames == 30 and len(samples) == 180
    assert proto.stats.bytes_skipped > 0
    # a long run without any delimiter is dropped, and decoding continues afterwards
    proto = HubProtocol()
    assert proto.feed(b"\x55" * 5000, 0.0) == []
    assert proto.stats.framing_errors >= 1
    assert len(proto.feed(encode_frame(0, 0, random_readings(rng)), 0.0)) == 6


def test_bad_crc_and_bad_headers_rejected() -> None:
    rng = np.random.default_rng(3)
    payload = bytearray(encode_payload(5, 5000, random_readings(rng)))
    payload[20] ^= 0x01  # flip one bit of a record
    proto = HubProtocol()
    assert proto.feed(encode_message(bytes(payload)), 0.0) == []
    assert proto.stats.checksum_errors == 1 and proto.stats.frames == 0

    def resealed(mutate) -> bytes:
        body = bytearray(encode_payload(6, 6000, random_readings(rng))[:-4])
        mutate(body)
        return encode_message(bytes(body) + struct.pack("<I", crc32(bytes(body))))

    bad = [
        resealed(lambda b: b.__setitem__(0, 2)),  # unknown version
        resealed(lambda b: b.__setitem__(10, 7)),  # unknown format
        resealed(lambda b: b.__setitem__(11, 0x80)),  # unknown flag
        resealed(lambda b: b.__setitem__(8, 5)),  # slot count does not match the length
        resealed(lambda b: b.__delitem__(slice(-3, None))),  # truncated record
    ]
    proto = HubProtocol()
    assert proto.feed(b"".join(bad), 0.0) == []
    assert proto.stats.framing_errors == len(bad) and proto.stats.frames == 0
    # unknown message types and text messages are counted, not samples
    proto = HubProtocol()
    other = bytes([1, 0x42, 9, 9])
    assert proto.feed(encode_message(other + struct.pack("<I", crc32(other))) + encode_text("fw 1.0"), 0.0) == []
    assert proto.stats.unknown_messages == 1 and proto.stats.text_messages == 1 and proto.last_text == "fw 1.0"


def test_absurd_values_rejected_and_counted() -> None:
    good = HubReading([1, 0, 0, 0], [0, 0, 9.81], [0, 0, 0])
    absurd = [
        HubReading([float("nan"), 0, 0, 0], [0, 0, 9.81], [0, 0, 0]),
        HubReading([1, 0, 0, 0], [float("inf"), 0, 9.81], [0, 0, 0]),
        HubReading([2.0, 0, 0, 0], [0, 0, 9.81], [0, 0, 0]),  # |q| far from 1
        HubReading([0, 0, 0, 0], [0, 0, 9.81], [0, 0, 0]),
        HubReading([1, 0, 0, 0], [0, 0, 400.0], [0, 0, 0]),  # beyond any accelerometer range
        HubReading([1, 0, 0, 0], [0, 0, 9.81], [0, 200.0, 0]),
    ]
    proto = HubProtocol()
    samples = proto.feed(encode_frame(1, 0, [good, *absurd[:5]], gyro=True), 0.0)
    samples += proto.feed(encode_frame(2, 1, [absurd[5], good], gyro=True), 0.0)
    assert [s.sensor_id for s in samples] == ["hub:0", "hub:1"]
    assert proto.stats.rejected_values == 6 and proto.stats.frames == 2


def test_sequence_gaps_and_clock_unwrap() -> None:
    r = [HubReading([1, 0, 0, 0], [0, 0, 9.81])]
    proto = HubProtocol()
    times = []
    # t_us wraps at 2**32 and seq at 2**16; frames 65535 -> 0 -> 3 lose 2 frames
    for seq, t in [(65534, 2**32 - 20000), (65535, 2**32 - 3333), (0, 13334), (3, 63334)]:
        times += [s.device_time for s in proto.feed(encode_frame(seq, t, r), 0.0)]
    assert np.allclose(np.diff(times), [16667e-6, 16667e-6, 50000e-6], atol=1e-6)
    assert proto.stats.dropped_frames == 2
    # a backwards jump is a hub restart: device time stays monotonic
    times += [s.device_time for s in proto.feed(encode_frame(4, 100, r), 0.0)]
    assert times[-1] >= times[-2] and proto.stats.clock_resets == 1


def test_status_reports_counters_and_the_firmware_text() -> None:
    """The hub device's status: the protocol's counters and the firmware's last text line (docs/HUB_FIRMWARE.md)."""
    import os
    import tty

    from prosip.drivers.base import open_device

    master, slave = os.openpty()
    tty.setraw(slave)
    device = open_device(f"hub:{os.ttyname(slave)}")
    try:
        with device:
            os.write(master, encode_text("prosip-hub 1.0") + b"\x01\x02\x00"
                     + encode_frame(0, 0, [HubReading([1, 0, 0, 0], [0, 0, 9.81])]))
            for _ in range(20):
                device.read(0.05)
            status = device.status()
    finally:
        os.close(master)
        os.close(slave)
    assert status["frames"] == 1 and status["framing_errors"] == 1 and "dropped_frames" in status
    assert status["last_text"] == "prosip-hub 1.0" and status["text_messages"] == 1


@settings(max_examples=150, deadline=None, derandomize=True, database=None,
          suppress_health_check=[HealthCheck.too_slow])
@given(st.binary(max_size=2000), st.integers(min_value=1, max_value=64))
def test_arbitrary_bytes_never_raise(data: bytes, chunk: int) -> None:
    proto = HubProtocol()
    for i in range(0, len(data), chunk):
        for s in proto.feed(data[i : i + chunk], 0.0):
            assert np.all(np.isfinite(s.quat)) and abs(np.linalg.norm(s.quat) - 1) < 1e-9
    # after any garbage, a delimiter-led frame decodes
    good = encode_frame(9, 9, [HubReading([1, 0, 0, 0], [0, 0, 9.81])] * 6)
    assert len(proto.feed(good, 0.0)) == 6
