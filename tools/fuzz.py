"""Fuzz every protocol parser (hub, WitMotion, Xsens, BNO08x, SlimeVR HID) with bad bytes, and the file
readers (restricted unpickler, recording reader: `prosip.tools.fuzz_files`) with hostile files; `make fuzz`.

    python -m prosip.tools.fuzz                  # >= 1,000,000 inputs over the five parsers + 2 x 20,000 files
    python -m prosip.tools.fuzz --inputs 50000 --seed 3 --parser hub
    python -m prosip.tools.fuzz --parser pickle --parser recording --file-inputs 5000

Each parser is a `FuzzTarget`: how to build valid frames with distinct values, how to put them on the
wire and how to recompute a frame's checksum. Inputs come from a seeded numpy RNG in four kinds:

* random    - random bytes (uniform, or rich in the protocol's header bytes), fed in random chunks;
* mutation  - a valid stream with one frame damaged (bit flips, byte changes, truncation, insertion);
* garbage   - random bytes or a truncated frame between valid frames;
* split     - a valid stream cut at one byte boundary (all boundaries in the tests).

What is checked (a `Violation` is raised otherwise; the CLI counts and prints them):

* no exception ever leaves `Protocol.feed`;
* every sample is finite, has a unit quaternion and an acceleration within range (absurd values are
  rejected before a Sample exists);
* no sample comes from a frame with a bad checksum: the damaged frame is also parsed once with its
  checksum recomputed; any sample that only that repaired frame would give must not appear;
* resynchronisation within one frame: every sample the intact stream gives from the second frame
  after the damage (or after the garbage) on is delivered; the first one may be lost (it is counted);
* the damage is counted in `ProtocolStats` (checksum, framing or skipped bytes).

SlimeVR HID reports carry no checksum (USB protects them with its CRC); its target checks lengths,
record types and values, and the per-report resynchronisation.
"""

from __future__ import annotations

import argparse
import math
import struct
import sys
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from prosip.drivers import bno08x, hub, slimevr, witmotion, xsens
from prosip.drivers.base import Protocol
from prosip.drivers.sensor_common import MAX_ACC, MAX_GYRO
from prosip.types import Sample


class Violation(AssertionError):
    """A parser broke one of the guarantees above (the message says which and how)."""


# --- targets --------------------------------------------------------------------------------------
@dataclass
class FuzzTarget:
    """One protocol parser and what the fuzzer needs to know about its frames."""

    name: str
    make_parser: Callable[[], Protocol]
    #: `frames(rng, n)` -> n frame units (raw, before wire encoding), values distinct per frame
    frames: Callable[[np.random.Generator, int], list[bytes]]
    #: a unit as it travels (hub: COBS + delimiters; others: as is)
    wire: Callable[[bytes], bytes] = lambda unit: unit
    #: the unit with its checksum recomputed (None: no checksum, or not repairable)
    repair: Callable[[bytes], bytes | None] = lambda unit: None
    #: does the unit's checksum verify?
    checksum_ok: Callable[[bytes], bool] = lambda unit: True
    header_bytes: bytes = b""  # bytes that start frames (random inputs are made rich in them)
    cycle: int = 1  # units per sample group (WitMotion: acc, gyro, quaternion)
    message_oriented: bool = False  # each feed() is one report (HID)
    has_checksum: bool = True


def _unit_quats(rng: np.random.Generator, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


# hub ----------------------------------------------------------------------------------------------
def _hub_frames(rng: np.random.Generator, n: int) -> list[bytes]:
    out = []
    fmt = int(rng.integers(0, 2))
    gyro = bool(rng.integers(0, 2))
    t_us = int(rng.integers(0, 2**32))
    seq = int(rng.integers(0, 2**16))
    slots = int(rng.integers(1, 7))
    for k in range(n):
        quats = _unit_quats(rng, slots)
        readings = [hub.HubReading(quats[i], rng.uniform(-30, 30, 3), rng.uniform(-5, 5, 3) if gyro else None)
                    if rng.random() < 0.9 else None for i in range(slots)]
        out.append(hub.encode_payload(seq + k, t_us + 16_667 * k, readings, fmt=fmt, gyro=gyro))
    return out


def _hub_repair(payload: bytes) -> bytes | None:
    if len(payload) < 4:
        return None
    body = payload[:-4]
    return body + struct.pack("<I", hub.crc32(body))


def _hub_checksum_ok(payload: bytes) -> bool:
    return len(payload) >= 4 and hub.crc32(payload[:-4]) == struct.unpack("<I", payload[-4:])[0]


# WitMotion ----------------------------------------------------------------------------------------
def _wit_frames(rng: np.random.Generator, n: int) -> list[bytes]:
    out = []
    for _ in range((n + 2) // 3):
        acc = tuple(int(v) for v in rng.integers(-3000, 3000, 3)) + (int(rng.integers(2000, 4000)),)
        gyro = tuple(int(v) for v in rng.integers(-3000, 3000, 3)) + (0,)
        q = np.clip(np.round(_unit_quats(rng, 1)[0] * 32767), -32768, 32767).astype(int)
        out += [witmotion.build_frame(witmotion.ACC, acc), witmotion.build_frame(witmotion.GYRO, gyro),
                witmotion.build_frame(witmotion.QUATERNION, tuple(int(v) for v in q))]
    return out[:n]


def _wit_repair(frame: bytes) -> bytes | None:
    if len(frame) != witmotion.FRAME_LENGTH:
        return None
    return frame[:10] + bytes([witmotion.checksum(frame[:10])])


def _wit_checksum_ok(frame: bytes) -> bool:
    return len(frame) == witmotion.FRAME_LENGTH and witmotion.checksum(frame[:10]) == frame[10]


# Xsens --------------------------------------------------------------------------------------------
def _xsens_frames(rng: np.random.Generator, n: int) -> list[bytes]:
    out = []
    counter = int(rng.integers(0, 2**16))
    stf = int(rng.integers(0, 2**32))
    for k in range(n):
        q = _unit_quats(rng, 1)[0]
        items = (xsens.mtdata2_item(xsens.PACKET_COUNTER, struct.pack(">H", (counter + k) & 0xFFFF))
                 + xsens.mtdata2_item(xsens.SAMPLE_TIME_FINE, struct.pack(">I", (stf + 100 * k) & 0xFFFFFFFF))
                 + xsens.mtdata2_item(xsens.QUATERNION, xsens.encode_values(list(q), 0))
                 + xsens.mtdata2_item(xsens.ACCELERATION, xsens.encode_values(list(rng.uniform(-30, 30, 3)), 0))
                 + xsens.mtdata2_item(xsens.RATE_OF_TURN, xsens.encode_values(list(rng.uniform(-5, 5, 3)), 0)))
        out.append(xsens.build_message(xsens.MTDATA2, items))
    return out


def _xsens_repair(msg: bytes) -> bytes | None:
    if len(msg) < 5:
        return None
    return msg[:-1] + bytes([(-sum(msg[1:-1])) & 0xFF])


def _xsens_checksum_ok(msg: bytes) -> bool:
    return len(msg) >= 5 and sum(msg[1:]) & 0xFF == 0


# BNO08x -------------------------------------------------------------------------------------------
def _bno_frames(rng: np.random.Generator, n: int) -> list[bytes]:
    start = int(rng.integers(0, 256))
    return [bno08x.build_frame(start + k, int(rng.integers(-18000, 18000)), int(rng.integers(-8900, 8900)),
                               int(rng.integers(-18000, 18000)), tuple(int(v) for v in rng.integers(-3000, 3000, 3)))
            for k in range(n)]


def _bno_repair(frame: bytes) -> bytes | None:
    if len(frame) != bno08x.FRAME_LENGTH:
        return None
    return frame[:18] + bytes([bno08x.checksum(frame)])


def _bno_checksum_ok(frame: bytes) -> bool:
    return len(frame) == bno08x.FRAME_LENGTH and bno08x.checksum(frame) == frame[18]


# SlimeVR HID --------------------------------------------------------------------------------------
def _slime_frames(rng: np.random.Generator, n: int) -> list[bytes]:
    out = []
    for _ in range(n):
        records = b""
        for r in range(4):
            tracker = int(rng.integers(0, 8)) * 4 + r  # four distinct trackers per report
            kind = int(rng.integers(0, 3))
            q = _unit_quats(rng, 1)[0]
            acc = rng.uniform(-30, 30, 3)
            if kind == 0:
                records += slimevr.full_record(tracker, q, acc)
            elif kind == 1:
                a = [int(round(v * 128)) for v in acc]
                records += struct.pack("<BBBBBI3hB", slimevr.PACKED, tracker, 80, 0, 0,
                                       slimevr.encode_packed_quaternion(q), *a, 40)
            else:
                records += slimevr.registration_record(tracker, int(rng.integers(0, 2**48)))
        out.append(records)
    return out


TARGETS: dict[str, FuzzTarget] = {
    "hub": FuzzTarget("hub", hub.HubProtocol, _hub_frames, wire=hub.encode_message, repair=_hub_repair,
                      checksum_ok=_hub_checksum_ok, header_bytes=b"\x00\x01"),
    "witmotion": FuzzTarget("witmotion", witmotion.WitMotionProtocol, _wit_frames, repair=_wit_repair,
                            checksum_ok=_wit_checksum_ok, header_bytes=b"\x55\x51\x52\x53\x59", cycle=3),
    "xsens": FuzzTarget("xsens", lambda: xsens.XsensProtocol(configure=False), _xsens_frames, repair=_xsens_repair,
                        checksum_ok=_xsens_checksum_ok, header_bytes=b"\xfa\xff\x36"),
    "bno08x": FuzzTarget("bno08x", bno08x.Bno08xRvcProtocol, _bno_frames, repair=_bno_repair,
                         checksum_ok=_bno_checksum_ok, header_bytes=b"\xaa"),
    "slimevr": FuzzTarget("slimevr", slimevr.SlimeVrHidProtocol, _slime_frames, header_bytes=b"\x01\x02\xff",
                          message_oriented=True, has_checksum=False),
}


# --- running a parser -----------------------------------------------------------------------------
def sample_key(s: Sample) -> tuple:
    """What identifies a sample's content (device times may legitimately differ between runs)."""
    gyro = b"" if s.gyro is None else np.asarray(s.gyro, np.float64).tobytes()
    return (s.sensor_id, np.asarray(s.quat, np.float64).tobytes(), np.asarray(s.acc, np.float64).tobytes(), gyro)


def check_plausible(target: FuzzTarget, s: Sample) -> None:
    """Plain-float checks (this runs for every sample of every input)."""
    quat = [float(v) for v in s.quat]
    acc = [float(v) for v in s.acc]
    gyro = [] if s.gyro is None else [float(v) for v in s.gyro]
    if not all(math.isfinite(v) for v in (*quat, *acc, *gyro, float(s.device_time))):
        raise Violation(f"{target.name}: non-finite value in a sample")
    norm = math.sqrt(sum(v * v for v in quat))
    if abs(norm - 1.0) > 1e-6:
        raise Violation(f"{target.name}: sample quaternion norm {norm}")
    if max(abs(v) for v in acc) > MAX_ACC:
        raise Violation(f"{target.name}: sample acceleration {max(abs(v) for v in acc)} m/s² beyond range")
    if gyro and max(abs(v) for v in gyro) > MAX_GYRO:
        raise Violation(f"{target.name}: sample rate of turn {max(abs(v) for v in gyro)} rad/s beyond range")


def feed_all(target: FuzzTarget, parser: Protocol, chunks: Sequence[bytes]) -> list[list[Sample]]:
    """Feed chunks one by one (an exception is a Violation); the samples each feed returned."""
    out = []
    for k, chunk in enumerate(chunks):
        try:
            samples = parser.feed(chunk, 1000.0 + 0.001 * k)
        except Exception as exc:  # the guarantee under test: nothing escapes feed()
            raise Violation(f"{target.name}: feed() raised {type(exc).__name__}: {exc}") from exc
        for s in samples:
            check_plausible(target, s)
        out.append(samples)
    return out


def _errors(parser: Protocol) -> int:
    st = parser.stats
    return st.checksum_errors + st.framing_errors + st.bytes_skipped + st.rejected_values


def random_chunks(rng: np.random.Generator, data: bytes, max_chunk: int = 64) -> list[bytes]:
    chunks, i = [], 0
    while i < len(data):
        n = int(rng.integers(1, max_chunk + 1))
        chunks.append(data[i : i + n])
        i += n
    return chunks


# --- the checks -----------------------------------------------------------------------------------
def check_random(target: FuzzTarget, data: bytes, chunks: list[bytes] | None = None) -> int:
    """Random bytes: no exception, only plausible samples. Returns the number of samples (coincidences)."""
    parser = target.make_parser()
    if target.message_oriented:
        chunks = chunks if chunks is not None else [data]
    else:
        chunks = chunks if chunks is not None else [data]
    return sum(len(s) for s in feed_all(target, parser, chunks))


@dataclass
class DamageOutcome:
    """What one damaged stream did."""

    next_frame_lost: bool = False  # the first sample group after the damage did not come out
    detected: bool = True  # the damage showed in the parser's error counters
    undetectable: bool = False  # the damaged frame still passed its checksum (not a parser fault)
    foreign: int = 0  # samples the intact stream does not have (stale acc combined, coincidences)


def _per_unit_samples(target: FuzzTarget, units: list[bytes]) -> list[list[tuple]]:
    parser = target.make_parser()
    return [[sample_key(s) for s in group] for group in feed_all(target, parser, [target.wire(u) for u in units])]


def _group_of(unit_index: int, cycle: int) -> int:
    return unit_index // cycle


def check_damage(target: FuzzTarget, units: list[bytes], index: int, damaged: bytes | None,
                 garbage: bytes = b"", rng: np.random.Generator | None = None,
                 intact: list[list[tuple]] | None = None, damaged_wire: bytes | None = None) -> DamageOutcome:
    """Replace units[index] by `damaged` (None: keep it) and/or insert `garbage` before it; check the guarantees.

    `damaged_wire` replaces the unit's wire bytes instead (hub: damage to the COBS framing itself; no
    checksum to recompute then). `intact` (the per-unit sample keys of the undamaged stream) may be
    passed in to save work.
    """
    outcome = DamageOutcome()
    intact = intact if intact is not None else _per_unit_samples(target, units)
    intact_keys = {k for group in intact for k in group}
    repairable = damaged is not None and target.has_checksum and len(damaged) == len(units[index])
    wire_of_damaged = damaged_wire if damaged_wire is not None else (
        target.wire(damaged) if damaged is not None else target.wire(units[index]))
    if repairable and target.checksum_ok(damaged):
        outcome.undetectable = True  # e.g. two compensating flips under an additive checksum
        return outcome
    if target.message_oriented:
        wires = [target.wire(u) for u in units[:index]]
        if garbage:
            wires.append(garbage)
        wires.append(wire_of_damaged)
        chunks = wires + [target.wire(u) for u in units[index + 1 :]]
    else:
        before = b"".join(target.wire(u) for u in units[:index])
        middle = garbage + wire_of_damaged
        stream = before + middle + b"".join(target.wire(u) for u in units[index + 1 :])
        chunks = random_chunks(rng, stream) if rng is not None else [stream]
    parser = target.make_parser()
    got = {sample_key(s) for group in feed_all(target, parser, chunks) for s in group}
    foreign = got - intact_keys
    if foreign and repairable:
        # A sample from the bad frame is one that only the frame with its checksum recomputed gives: not in
        # the intact stream, nor in the stream without that frame (ignoring a damaged frame may legitimately
        # change later samples, e.g. a held acceleration). Computed only when there is a candidate.
        repaired = target.repair(damaged)
        if repaired is not None:
            fixed = list(units)
            fixed[index] = repaired
            suspects = foreign & {k for group in _per_unit_samples(target, fixed) for k in group}
            if suspects:
                rest = units[:index] + units[index + 1 :]
                suspects -= {k for group in _per_unit_samples(target, rest) for k in group}
            if suspects:
                raise Violation(f"{target.name}: {len(suspects)} sample(s) from frame {index} whose checksum is bad")
    damaged_group = _group_of(index, target.cycle)
    last_group = _group_of(len(units) - 1, target.cycle)
    missing = sum(1 for u, group in enumerate(intact) if _group_of(u, target.cycle) >= damaged_group + 2
                  for k in group if k not in got)
    if missing:
        raise Violation(f"{target.name}: not resynchronised: {missing} sample(s) of frames more than one "
                        f"frame after the damage at frame {index} were lost")
    if damaged_group + 1 <= last_group:
        outcome.next_frame_lost = any(k not in got for u, group in enumerate(intact)
                                      if _group_of(u, target.cycle) == damaged_group + 1 for k in group)
    outcome.foreign = len(foreign)
    outcome.detected = _errors(parser) > 0
    return outcome


def check_split(target: FuzzTarget, units: list[bytes], cut: int) -> None:
    """The stream cut in two at byte `cut` gives exactly the samples of the whole stream."""
    stream = b"".join(target.wire(u) for u in units)
    whole = [sample_key(s) for g in feed_all(target, target.make_parser(), [stream]) for s in g]
    parts = [sample_key(s) for g in feed_all(target, target.make_parser(), [stream[:cut], stream[cut:]]) for s in g]
    if parts != whole:
        raise Violation(f"{target.name}: splitting the stream at byte {cut} changed the samples "
                        f"({len(parts)} vs {len(whole)})")
    if len(whole) == 0:
        raise Violation(f"{target.name}: a valid stream gave no samples")


# --- input generators -----------------------------------------------------------------------------
def random_bytes(rng: np.random.Generator, target: FuzzTarget, max_len: int = 400) -> bytes:
    n = int(rng.integers(0, max_len + 1))
    data = rng.integers(0, 256, n, dtype=np.uint8)
    if target.header_bytes and rng.random() < 0.5:  # header-rich: get past the first parser check
        hdr = np.frombuffer(target.header_bytes, dtype=np.uint8)
        mask = rng.random(n) < 0.3
        data[mask] = rng.choice(hdr, int(mask.sum()))
    return data.tobytes()


#: sample groups per valid stream in the CLI: damage lands in the first two, two more follow
GROUPS = 4

MUTATIONS = ("flip1", "flip2", "flip4", "byte", "truncate", "insert", "swap")


def mutate(rng: np.random.Generator, unit: bytes, kind: str) -> bytes:
    b = bytearray(unit)
    if not b:
        return bytes(b)
    if kind.startswith("flip"):
        for pos in rng.choice(len(b) * 8, size=min(int(kind[4:]), len(b) * 8), replace=False):
            b[int(pos) // 8] ^= 1 << (int(pos) % 8)
    elif kind == "byte":
        pos = int(rng.integers(0, len(b)))
        b[pos] = (b[pos] + int(rng.integers(1, 256))) & 0xFF
    elif kind == "truncate":
        del b[int(rng.integers(0, len(b))) :]
    elif kind == "insert":
        pos = int(rng.integers(0, len(b) + 1))
        b[pos:pos] = rng.integers(0, 256, int(rng.integers(1, 8)), dtype=np.uint8).tobytes()
    elif kind == "swap" and len(b) > 1:
        i, j = (int(v) for v in rng.choice(len(b), 2, replace=False))
        b[i], b[j] = b[j], b[i]
    return bytes(b)


# --- the CLI ------------------------------------------------------------------------------------------
@dataclass
class TargetReport:
    inputs: Counter = field(default_factory=Counter)
    violations: Counter = field(default_factory=Counter)
    first_violation: str = ""
    samples_from_random: int = 0
    next_frame_lost: int = 0
    undetected: int = 0
    undetectable: int = 0
    foreign: int = 0


def fuzz_target(target: FuzzTarget, inputs: int, rng: np.random.Generator, progress: Callable[[int], None]) -> \
        TargetReport:
    """Run `inputs` inputs on one parser: 60 % random, 25 % mutation, 10 % garbage, 5 % split."""
    report = TargetReport()
    done = 0
    base_units: list[bytes] = []
    intact: list[list[tuple]] = []
    while done < inputs:
        if done % 200 == 0:  # a fresh valid stream every 200 inputs (intact samples computed once)
            base_units = target.frames(rng, GROUPS * target.cycle)
            intact = _per_unit_samples(target, base_units)
        r = rng.random()
        kind = "random" if r < 0.6 else "mutation" if r < 0.85 else "garbage" if r < 0.95 else "split"
        try:
            if kind == "random":
                data = random_bytes(rng, target)
                if target.message_oriented:
                    chunks = [data[i : i + 64] for i in range(0, len(data), 64)] or [b""]
                    if rng.random() < 0.5:  # mostly whole reports of garbage
                        chunks = [rng.integers(0, 256, 64, dtype=np.uint8).tobytes() for _ in range(4)]
                else:
                    chunks = random_chunks(rng, data)
                report.samples_from_random += check_random(target, data, chunks)
            elif kind == "mutation":
                index = int(rng.integers(0, (GROUPS - 2) * target.cycle))  # two intact frames follow
                how = MUTATIONS[int(rng.integers(0, len(MUTATIONS)))]
                damaged = mutate(rng, base_units[index], how)
                if damaged == base_units[index]:  # a no-op mutation (swapped equal bytes): flip a bit instead
                    how, damaged = "flip1", mutate(rng, base_units[index], "flip1")
                kind = f"mutation:{how}"
                wire = target.wire(base_units[index])
                if wire != base_units[index] and rng.random() < 0.3:  # damage the framing (COBS) itself
                    damaged_wire = mutate(rng, wire, how)
                    out = check_damage(target, base_units, index, None, rng=rng, intact=intact,
                                       damaged_wire=damaged_wire)
                else:
                    out = check_damage(target, base_units, index, damaged, rng=rng, intact=intact)
                report.next_frame_lost += out.next_frame_lost
                report.undetectable += out.undetectable
                report.undetected += not out.detected and not out.undetectable
                report.foreign += out.foreign
            elif kind == "garbage":
                index = int(rng.integers(1, GROUPS - 1)) * target.cycle  # at a frame start, two follow
                if rng.random() < 0.3:  # a truncated frame is garbage too
                    src = base_units[int(rng.integers(0, len(base_units)))]
                    wire = target.wire(src)
                    garbage = wire[: int(rng.integers(1, len(wire)))]
                else:
                    garbage = random_bytes(rng, target, 200) or b"\x13"
                out = check_damage(target, base_units, index, None, garbage=garbage, rng=rng, intact=intact)
                report.next_frame_lost += out.next_frame_lost
                report.foreign += out.foreign
            else:
                if target.message_oriented:  # HID reports arrive whole: a short read is a truncation
                    unit = base_units[int(rng.integers(0, len(base_units)))]
                    check_random(target, unit, [unit[: int(rng.integers(0, len(unit)))]])
                else:
                    total = sum(len(target.wire(u)) for u in base_units)
                    check_split(target, base_units, int(rng.integers(0, total + 1)))
        except Violation as exc:
            report.violations[kind] += 1
            if not report.first_violation:
                report.first_violation = f"{kind}: {exc}"
        report.inputs[kind.split(":")[0]] += 1
        done += 1
        if done % 1000 == 0:
            progress(1000)
    progress(done % 1000)
    return report


def _run_chunk(name: str, inputs: int, seed: int, target_index: int, chunk: int) -> tuple[str, TargetReport]:
    rng = np.random.default_rng([seed, target_index, chunk])
    return name, fuzz_target(TARGETS[name], inputs, rng, lambda n: None)


def _merge(into: TargetReport, part: TargetReport) -> None:
    into.inputs.update(part.inputs)
    into.violations.update(part.violations)
    into.first_violation = into.first_violation or part.first_violation
    for name in ("samples_from_random", "next_frame_lost", "undetected", "undetectable", "foreign"):
        setattr(into, name, getattr(into, name) + getattr(part, name))


CHUNK = 10_000  # inputs per work item (each with its own seeded RNG: results do not depend on --jobs)


def main(argv: list[str] | None = None) -> int:
    import os
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from prosip.cli import progress_bar

    parser = argparse.ArgumentParser(prog="prosip-fuzz", description="Fuzz the protocol parsers with bad bytes.")
    parser.add_argument("--inputs", type=int, default=1_000_000, help="inputs in total (default 1,000,000)")
    parser.add_argument("--seed", type=int, default=0, help="numpy RNG seed (default 0)")
    from prosip.tools.fuzz_files import FILE_TARGETS

    parser.add_argument("--parser", action="append", choices=sorted([*TARGETS, *FILE_TARGETS]),
                        help="only these parsers / file readers (pickle, recording)")
    parser.add_argument("--file-inputs", type=int, default=20_000,
                        help="inputs per file reader (pickle, recording; default 20,000)")
    parser.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1), help="worker processes (default 2)")
    args = parser.parse_args(argv)
    chosen = args.parser or [*TARGETS, *FILE_TARGETS]
    file_names = [n for n in chosen if n in FILE_TARGETS]
    names = [n for n in chosen if n in TARGETS]
    file_failed = _fuzz_files(file_names, args.file_inputs, args.seed, args.jobs) if file_names else 0
    if not names:
        return 1 if file_failed else 0
    per_target = -(-args.inputs // len(names))
    work = []
    for k, name in enumerate(names):
        for c, start in enumerate(range(0, per_target, CHUNK)):
            work.append((name, min(CHUNK, per_target - start), args.seed, k, c))
    print(f"fuzzing {', '.join(names)}: {per_target:,} inputs each, seed {args.seed}, {args.jobs} process(es)",
          flush=True)
    reports = {name: TargetReport() for name in names}
    started = time.monotonic()
    with progress_bar(total=per_target * len(names), unit="input", mininterval=2.0, file=sys.stderr) as bar:
        if args.jobs <= 1:
            for item in work:
                name, part = _run_chunk(*item)
                _merge(reports[name], part)
                bar.update(item[1])
        else:
            with ProcessPoolExecutor(max_workers=args.jobs) as pool:
                futures = {pool.submit(_run_chunk, *item): item for item in work}
                for future in as_completed(futures):
                    name, part = future.result()
                    _merge(reports[name], part)
                    bar.update(futures[future][1])
    elapsed = time.monotonic() - started
    total = sum(sum(r.inputs.values()) for r in reports.values())
    failed = sum(sum(r.violations.values()) for r in reports.values())
    print(f"\n{'parser':<10} {'inputs':>9} {'random':>8} {'mutation':>9} {'garbage':>8} {'split':>6} "
          f"{'violations':>10} {'next lost':>9} {'undetect.':>9} {'foreign':>8} {'rand.samples':>12}")
    for name, r in reports.items():
        print(f"{name:<10} {sum(r.inputs.values()):>9,} {r.inputs['random']:>8,} {r.inputs['mutation']:>9,} "
              f"{r.inputs['garbage']:>8,} {r.inputs['split']:>6,} {sum(r.violations.values()):>10,} "
              f"{r.next_frame_lost:>9,} {r.undetectable:>9,} {r.foreign:>8,} {r.samples_from_random:>12,}")
    print(f"\ntotal {total:,} inputs in {elapsed:.1f} s ({total / max(elapsed, 1e-9):,.0f}/s), seed {args.seed}: "
          f"{'OK, no violation' if failed == 0 else f'{failed:,} VIOLATIONS'}")
    print("columns: violations = exception, implausible sample, sample from a bad-checksum frame, or not "
          "resynchronised by the second frame after the damage; next lost = the first frame after the damage "
          "was lost (allowed); undetect. = damaged frame still passed its checksum (not a parser fault); "
          "foreign = samples the intact stream lacks (held acceleration, coincidental valid frames); "
          "rand.samples = samples decoded from random bytes (coincidental valid frames, all plausible)")
    for name, r in reports.items():
        if r.first_violation:
            print(f"{name}: first violation: {r.first_violation}")
    return 1 if failed or file_failed else 0


FILE_CHUNK = 2_000  # file inputs per work item (own seeded RNG each: results do not depend on --jobs)


def _fuzz_files(names: list[str], inputs: int, seed: int, jobs: int) -> int:
    """Run the file-reader fuzzers; print their table; return the number of violations (a crash counts)."""
    from concurrent.futures import ProcessPoolExecutor, as_completed
    from concurrent.futures.process import BrokenProcessPool

    from prosip.tools.fuzz_files import FileReport, format_reports, run_file_target

    work = [(name, min(FILE_CHUNK, inputs - start), seed, c) for name in names
            for c, start in enumerate(range(0, inputs, FILE_CHUNK))]
    print(f"fuzzing file readers {', '.join(names)}: {inputs:,} inputs each, seed {seed}, {jobs} process(es)",
          flush=True)
    reports = {name: FileReport() for name in names}
    started = time.monotonic()
    try:
        with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
            futures = [pool.submit(run_file_target, *item) for item in work]
            for future in as_completed(futures):
                name, part = future.result()
                reports[name].merge(part)
    except BrokenProcessPool:  # a reader crashed its process (a segfault): the worst violation there is
        for report in reports.values():
            report.violation("crash", "a fuzzing worker died (segfault or out of memory)")
    print(format_reports(reports, time.monotonic() - started, seed), flush=True)
    return sum(sum(r.violations.values()) for r in reports.values())


if __name__ == "__main__":
    sys.exit(main())
