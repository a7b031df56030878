"""The reference hub firmware's portable C library, compiled with the host's C compiler, against the Python
decoder: every message type, every record format, sequence and clock wrap, CRC, COBS, the spec's examples,
and the BNO08x RVC parser against the Python bno08x driver. Skipped only when no C compiler exists."""

from __future__ import annotations

import ctypes
import os
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from cobs import cobs

from prosip.drivers import bno08x
from prosip.drivers.hub import FORMAT_F32, FORMAT_I16, HubProtocol, HubReading, crc32, encode_frame

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "firmware" / "prosip_hub" / "src"
HUB_DOC = ROOT / "docs" / "HUB_PROTOCOL.md"
CC = shutil.which(os.environ["CC"]) if os.environ.get("CC") else (shutil.which("cc") or shutil.which("gcc")
                                                                  or shutil.which("clang"))

pytestmark = pytest.mark.skipif(CC is None, reason="no C compiler (cc, gcc or clang) on this machine")


class Reading(ctypes.Structure):
    _fields_ = [("quat", ctypes.c_float * 4), ("acc", ctypes.c_float * 3), ("gyro", ctypes.c_float * 3)]


class Hub(ctypes.Structure):
    _fields_ = [("seq", ctypes.c_uint16), ("format", ctypes.c_uint8), ("flags", ctypes.c_uint8)]


class RvcParser(ctypes.Structure):
    _fields_ = [("buf", ctypes.c_uint8 * 19), ("n", ctypes.c_uint8), ("frames", ctypes.c_uint32),
                ("checksum_errors", ctypes.c_uint32), ("rejected", ctypes.c_uint32)]


class RvcReport(ctypes.Structure):
    _fields_ = [("index", ctypes.c_uint8), ("yaw_cdeg", ctypes.c_int16), ("pitch_cdeg", ctypes.c_int16),
                ("roll_cdeg", ctypes.c_int16), ("acc_mg", ctypes.c_int16 * 3)]


@pytest.fixture(scope="module")
def lib(tmp_path_factory: pytest.TempPathFactory):
    out = tmp_path_factory.mktemp("firmware") / "libprosiphub.so"
    cmd = [CC, "-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2", "-shared", "-fPIC", "-o", str(out),
           str(SRC / "prosip_hub.c"), str(SRC / "prosip_rvc.c"), "-lm"]
    result = subprocess.run(cmd, capture_output=True, text=True)
    assert result.returncode == 0, f"{' '.join(cmd)}\n{result.stderr}"  # warnings are errors: portable C99
    so = ctypes.CDLL(str(out))
    u8p, size = ctypes.POINTER(ctypes.c_uint8), ctypes.c_size_t
    so.prosip_crc32.argtypes, so.prosip_crc32.restype = [u8p, size], ctypes.c_uint32
    so.prosip_cobs_encode.argtypes, so.prosip_cobs_encode.restype = [u8p, size, u8p], size
    so.prosip_imu_message.argtypes = [u8p, size, ctypes.c_uint16, ctypes.c_uint32, ctypes.POINTER(Reading),
                                      ctypes.c_uint8, ctypes.c_uint8, ctypes.c_uint8, ctypes.c_uint8]
    so.prosip_imu_message.restype = size
    so.prosip_text_message.argtypes, so.prosip_text_message.restype = [u8p, size, ctypes.c_char_p, size], size
    so.prosip_wire.argtypes, so.prosip_wire.restype = [u8p, size, u8p, size], size
    so.prosip_hub_init.argtypes = [ctypes.POINTER(Hub), ctypes.c_uint8, ctypes.c_uint8]
    so.prosip_hub_init.restype = None
    so.prosip_hub_frame.argtypes = [ctypes.POINTER(Hub), u8p, size, ctypes.c_uint32, ctypes.POINTER(Reading),
                                    ctypes.c_uint8, ctypes.c_uint8]
    so.prosip_hub_frame.restype = size
    so.prosip_hub_text.argtypes, so.prosip_hub_text.restype = [u8p, size, ctypes.c_char_p], size
    so.prosip_rvc_init.argtypes, so.prosip_rvc_init.restype = [ctypes.POINTER(RvcParser)], None
    so.prosip_rvc_feed.argtypes = [ctypes.POINTER(RvcParser), ctypes.c_uint8, ctypes.POINTER(RvcReport)]
    so.prosip_rvc_feed.restype = ctypes.c_int
    so.prosip_rvc_to_reading.argtypes = [ctypes.POINTER(RvcReport), ctypes.POINTER(Reading)]
    so.prosip_rvc_to_reading.restype = None
    return so


def buf(n: int):
    return (ctypes.c_uint8 * n)()


def c_bytes(data: bytes):
    return (ctypes.c_uint8 * max(1, len(data))).from_buffer_copy(data or b"\x00")


def readings_array(readings: list[HubReading | None]):
    arr = (Reading * len(readings))()
    for i, r in enumerate(readings):
        if r is not None:
            arr[i].quat[:] = list(r.quat)
            arr[i].acc[:] = list(r.acc)
            arr[i].gyro[:] = list(r.gyro) if r.gyro is not None else [0.0] * 3
    return arr


def c_message(lib, seq: int, t_us: int, readings: list[HubReading | None], fmt: int, gyro: bool) -> bytes:
    out = buf(400)
    mask = sum(1 << i for i, r in enumerate(readings) if r is not None)
    n = lib.prosip_imu_message(out, 400, seq, t_us, readings_array(readings), len(readings), mask, fmt, int(gyro))
    assert n > 0
    return bytes(out[:n])


def c_wire(lib, message: bytes) -> bytes:
    out = buf(len(message) + len(message) // 254 + 3)
    n = lib.prosip_wire(out, len(out), c_bytes(message), len(message))
    assert n > 0
    return bytes(out[:n])


def doc_hex(name: str) -> bytes:
    match = re.search(rf"```hex {re.escape(name)}\n(.*?)```", HUB_DOC.read_text(), re.S)
    assert match
    return bytes.fromhex(match.group(1))


def random_readings(rng: np.random.Generator, n: int, gyro: bool, invalid: tuple[int, ...] = ()) -> list:
    out: list[HubReading | None] = []
    for slot in range(n):
        q = rng.normal(size=4)
        r = HubReading(q / np.linalg.norm(q), rng.normal(size=3) * 5, rng.normal(size=3) if gyro else None)
        out.append(None if slot in invalid else r)
    return out


def test_crc_and_cobs_check_values(lib) -> None:
    assert lib.prosip_crc32(c_bytes(b"123456789"), 9) == 0xCBF43926
    out = buf(8)
    n = lib.prosip_cobs_encode(c_bytes(bytes.fromhex("11220033")), 4, out)
    assert bytes(out[:n]) == bytes.fromhex("0311220233")
    rng = np.random.default_rng(0)
    for n in (0, 1, 2, 253, 254, 255, 300, 508, 600):
        for zeros in (False, True):
            data = rng.integers(0 if zeros else 1, 256, size=n, dtype=np.uint8).tobytes()
            assert lib.prosip_crc32(c_bytes(data), n) == crc32(data)
            enc = buf(n + n // 254 + 2)
            encoded = bytes(enc[: lib.prosip_cobs_encode(c_bytes(data), n, enc)])
            assert 0 not in encoded and cobs.decode(encoded) == data


def test_spec_examples_byte_for_byte(lib) -> None:
    a = c_message(lib, 1, 1_000_000, [HubReading([1, 0, 0, 0], [0.5, -0.25, 9.81])], FORMAT_I16, False)
    assert a == doc_hex("example-a-message") and c_wire(lib, a) == doc_hex("example-a-wire")
    g = 9.8125
    b_readings = [HubReading([1, 0, 0, 0], [0, 0, g]), HubReading([0.5, 0.5, 0.5, 0.5], [0, g, 0]),
                  HubReading([0, 0, 0, 1], [0, 0, g]), None, HubReading([0.5, -0.5, -0.5, 0.5], [-g, 0, 0]),
                  HubReading([0, 1, 0, 0], [0, 0, -g])]
    b = c_message(lib, 0xFFFF, 0xFFFFFF00, b_readings, FORMAT_F32, False)
    assert b == doc_hex("example-b-message") and c_wire(lib, b) == doc_hex("example-b-wire")


@pytest.mark.parametrize(("fmt", "gyro"), [(FORMAT_F32, False), (FORMAT_F32, True), (FORMAT_I16, False),
                                           (FORMAT_I16, True)])
def test_hub_frames_decode_across_the_sequence_and_clock_wrap(lib, fmt: int, gyro: bool) -> None:
    rng = np.random.default_rng(10 * fmt + gyro)
    hub = Hub()
    lib.prosip_hub_init(ctypes.byref(hub), fmt, int(gyro))
    hub.seq = 65530  # the counter wraps 65535 -> 0 during the stream
    stream, sent, t0 = b"", [], 0xFFFFFFFF - 50_000  # and the µs clock wraps too
    wire = buf(400)
    for k in range(12):
        invalid = (k % 6,) if k % 3 == 0 else ()
        readings = random_readings(rng, 6, gyro, invalid)
        mask = sum(1 << i for i, r in enumerate(readings) if r is not None)
        t_us = (t0 + k * 16_667) & 0xFFFFFFFF
        n = lib.prosip_hub_frame(ctypes.byref(hub), wire, 400, t_us, readings_array(readings), 6, mask)
        frame = bytes(wire[:n])
        if fmt == FORMAT_F32:  # float32 records: the C and Python encoders agree to the byte
            assert frame == encode_frame((65530 + k) & 0xFFFF, t_us, readings, fmt=fmt, gyro=gyro)
        stream += frame
        sent.append((t_us, readings))
    assert hub.seq == (65530 + 12) & 0xFFFF
    proto = HubProtocol()
    samples = proto.feed(stream, 1.0)
    stats = proto.stats
    assert stats.frames == 12 and stats.checksum_errors == stats.framing_errors == 0
    assert stats.dropped_frames == 0 and stats.clock_resets == 0 and stats.rejected_values == 0
    expected = [(t, slot, r) for t, readings in sent for slot, r in enumerate(readings) if r is not None]
    assert len(samples) == len(expected)
    times = [s.device_time for s in samples]
    assert all(b >= a for a, b in zip(times, times[1:], strict=False))  # unwrapped through 2^32 µs
    assert times[-1] - times[0] == pytest.approx(11 * 0.016667, abs=1e-6)
    tol = (1e-6, 1e-6, 1e-6) if fmt == FORMAT_F32 else (1 / 16384, 1 / 256, 1 / 512)
    for s, (_, slot, r) in zip(samples, expected, strict=True):
        assert s.sensor_id == f"hub:{slot}" and s.site == slot
        np.testing.assert_allclose(s.quat, np.asarray(r.quat) / np.linalg.norm(r.quat), atol=2 * tol[0] + 1e-6)
        np.testing.assert_allclose(s.acc, r.acc, atol=tol[1])
        if gyro:
            np.testing.assert_allclose(s.gyro, r.gyro, atol=tol[2])
        else:
            assert s.gyro is None


def test_slot_counts_text_messages_and_corruption(lib) -> None:
    rng = np.random.default_rng(7)
    stream = b""
    for count in range(1, 9):
        stream += c_wire(lib, c_message(lib, count, 1000 * count, random_readings(rng, count, False), FORMAT_I16,
                                        False))
    wire = buf(400)
    banner = lib.prosip_hub_text(wire, 400, b"prosip-hub 1.0 board=rp2040 imu=bno085-rvc x6")
    stream += bytes(wire[:banner])
    long_text = ("\u00e9" * 150).encode()  # 300 bytes: COBS splits it into blocks of 254
    n = lib.prosip_hub_text(wire, 400, long_text)
    stream += bytes(wire[:n])
    corrupt = bytearray(c_wire(lib, c_message(lib, 9, 9000, random_readings(rng, 6, False), FORMAT_F32, False)))
    corrupt[20] ^= 0x01 if corrupt[20] not in (0x00, 0x01) else 0x02  # payload byte flipped (never to 0x00)
    stream += bytes(corrupt)
    proto = HubProtocol()
    samples = proto.feed(stream, 0.0)
    assert len(samples) == sum(range(1, 9)) and proto.stats.frames == 8
    assert {s.sensor_id for s in samples if s.site is None} == {"hub:6", "hub:7"}
    assert proto.stats.text_messages == 2 and proto.last_text == "\u00e9" * 150
    assert proto.stats.checksum_errors == 1 and proto.stats.framing_errors == 0
    # an overlong line is cut to what fits in one message, and still decodes
    n = lib.prosip_hub_text(wire, 400, b"x" * 1000)
    assert proto.feed(bytes(wire[:n]), 0.0) == [] and proto.last_text == "x" * 330
    # invalid arguments are refused instead of writing a bad frame
    out, arr = buf(400), readings_array([None] * 8)
    assert lib.prosip_imu_message(out, 400, 0, 0, arr, 0, 0, FORMAT_F32, 0) == 0
    assert lib.prosip_imu_message(out, 400, 0, 0, arr, 9, 0, FORMAT_F32, 0) == 0
    assert lib.prosip_imu_message(out, 400, 0, 0, arr, 6, 0, 2, 0) == 0
    assert lib.prosip_imu_message(out, 400, 0, 0, arr, 6, 0, FORMAT_F32, 0x02) == 0
    assert lib.prosip_imu_message(out, 100, 0, 0, arr, 6, 0x3F, FORMAT_F32, 0) == 0  # too small
    assert lib.prosip_imu_message(out, 400, 0, 0, arr, 8, 0xFF, FORMAT_F32, 1) == 336  # the longest message


def rvc_stream(rng: np.random.Generator, frames: int) -> bytes:
    out = b"%Hillcrest Labs 10003608\r\n"
    for k in range(frames):
        angles = (int(rng.integers(-18000, 18001)), int(rng.integers(-9000, 9001)), int(rng.integers(-18000, 18001)))
        acc = tuple(int(v) for v in rng.integers(-2000, 2001, size=3))
        frame = bno08x.build_frame(k, *angles, acc)
        if k == 5:
            frame = frame[:-1] + bytes([(frame[-1] + 1) & 0xFF])  # bad checksum
        if k == 8:
            frame = b"\xaa\x13" + frame  # noise that looks like a header
        out += frame
    return out


def test_rvc_parser_matches_the_python_driver(lib) -> None:
    data = rvc_stream(np.random.default_rng(3), 40)
    expected = bno08x.Bno08xRvcProtocol().feed(data, 0.0)
    parser, report, reading = RvcParser(), RvcReport(), Reading()
    lib.prosip_rvc_init(ctypes.byref(parser))
    got = []
    for byte in data:
        if lib.prosip_rvc_feed(ctypes.byref(parser), byte, ctypes.byref(report)):
            lib.prosip_rvc_to_reading(ctypes.byref(report), ctypes.byref(reading))
            got.append((np.array(reading.quat[:]), np.array(reading.acc[:])))
    assert len(got) == len(expected) == 39 and parser.checksum_errors >= 1
    for (quat, acc), sample in zip(got, expected, strict=True):
        np.testing.assert_allclose(quat, sample.quat, atol=1e-5)
        np.testing.assert_allclose(acc, sample.acc, atol=1e-4)


def test_the_sketch_pipeline_six_rvc_sensors_to_hub_frames(lib) -> None:
    """What the board's loop does, on the host: six RVC byte streams -> parsers -> one hub frame per tick."""
    rng = np.random.default_rng(4)
    streams = [rvc_stream(rng, 12) for _ in range(6)]
    truth = [bno08x.Bno08xRvcProtocol().feed(s, 0.0) for s in streams]
    parsers = [RvcParser() for _ in range(6)]
    for p in parsers:
        lib.prosip_rvc_init(ctypes.byref(p))
    latest, report = (Reading * 6)(), RvcReport()
    hub, wire, out = Hub(), buf(400), b""
    lib.prosip_hub_init(ctypes.byref(hub), FORMAT_I16, 0)
    chunk = 19
    for tick in range(len(max(streams, key=len)) // chunk + 2):
        mask = 0
        for i, s in enumerate(streams):
            for byte in s[tick * chunk : (tick + 1) * chunk]:
                if lib.prosip_rvc_feed(ctypes.byref(parsers[i]), byte, ctypes.byref(report)):
                    lib.prosip_rvc_to_reading(ctypes.byref(report), ctypes.byref(latest[i]))
                    mask |= 1 << i
        n = lib.prosip_hub_frame(ctypes.byref(hub), wire, 400, 16_667 * tick, latest, 6, mask)
        out += bytes(wire[:n])
    samples = HubProtocol().feed(out, 0.0)
    for slot in range(6):
        mine = [s for s in samples if s.site == slot]
        assert len(mine) == len(truth[slot]) == 11
        for a, b in zip(mine, truth[slot], strict=True):
            assert np.degrees(2 * np.arccos(min(1.0, abs(float(a.quat @ b.quat))))) < 0.05  # Q14 records
            np.testing.assert_allclose(a.acc, b.acc, atol=1 / 256)
