"""Fuzz the file readers a user hands hostile files to: the restricted unpickler and the recording reader.

    python -m prosip.tools.fuzz --parser pickle --parser recording --file-inputs 20000   (part of `make fuzz`)

* pickle: real-format pickles (DIP-IMU and TotalCapture dicts of arrays at protocols 0, 2, 4 and 5, an
  SMPL-style file with chumpy and scipy.sparse stand-ins) mutated *structurally*: the opcode stream is
  decoded with pickletools and one opcode is re-encoded with a hostile argument (dtype descriptors
  such as 'O', 'V8', '<U999999'; globals such as os.system or numpy.frombuffer; boundary integers as
  shapes, lengths or memo indices), deleted, duplicated or swapped, or a bomb fragment (huge memo
  index, huge BINBYTES8 length, an object-flag dtype state, deep nesting) is spliced in at an opcode
  boundary; plus plain bit flips and truncations. Checked: `safe_load_pickle` returns or raises
  InputFileError with one line, within `MAX_SECONDS`; what it returns holds only plain containers,
  numbers, text and numpy arrays of numeric/text dtypes (never an object array or a foreign object); the
  worker's peak memory stays under `MAX_RSS_MB`. A crash (segfault) of a worker is a violation.
* recording: a real recording (format 2, and the same records framed as format 1) damaged by bit flips,
  overwritten, zeroed, inserted or deleted runs, truncation, or a crafted sync marker with a huge
  length. Checked: `read_recording` never raises for a file whose header survived (and raises only
  InputFileError otherwise); every sample it returns is one that was written (nothing invented); every
  record whose bytes lie wholly outside the damage is recovered (resynchronisation), in order; a loss is
  always reported (skipped region or torn tail) — unless the damaged file is itself a clean sequence of
  checksummed records (whole records cut out at record boundaries, a cut that rejoins into a valid
  record), which no reader can tell from records never written; each read finishes within `MAX_SECONDS`.
"""

from __future__ import annotations

import io
import pickle
import pickletools
import resource
import struct
import sys
import tempfile
import time
import types
import zlib
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

MAX_SECONDS = 2.0  # per input
MAX_RSS_MB = 1024  # peak resident memory of one fuzzing worker


@dataclass
class FileReport:
    inputs: Counter = field(default_factory=Counter)
    outcomes: Counter = field(default_factory=Counter)  # loaded / refused (pickle); clean / resynced / torn / error
    violations: Counter = field(default_factory=Counter)
    first_violation: str = ""
    records_lost_outside_damage: int = 0
    slowest_s: float = 0.0
    peak_rss_mb: float = 0.0

    def violation(self, kind: str, text: str) -> None:
        self.violations[kind] += 1
        if not self.first_violation:
            self.first_violation = f"{kind}: {text}"

    def merge(self, other: FileReport) -> None:
        self.inputs.update(other.inputs)
        self.outcomes.update(other.outcomes)
        self.violations.update(other.violations)
        self.first_violation = self.first_violation or other.first_violation
        self.records_lost_outside_damage += other.records_lost_outside_damage
        self.slowest_s = max(self.slowest_s, other.slowest_s)
        self.peak_rss_mb = max(self.peak_rss_mb, other.peak_rss_mb)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


# --- pickle seeds --------------------------------------------------------------------------------------
class _FakeCh:
    __module__ = "chumpy.ch"
    __qualname__ = "Ch"

    def __init__(self, x: np.ndarray) -> None:
        self.x = x
        self._dirty_vars = {"x"}


class _FakeCsc:
    __module__ = "scipy.sparse.csc"
    __qualname__ = "csc_matrix"

    def __init__(self, dense: np.ndarray) -> None:
        rows, cols = np.nonzero(dense.T)
        self.data = dense.T[rows, cols]
        self.indices = cols.astype(np.int32)
        self.indptr = np.concatenate([[0], np.cumsum(np.bincount(rows, minlength=dense.shape[1]))]).astype(np.int32)
        self._shape = dense.shape


def pickle_seeds(rng: np.random.Generator) -> list[bytes]:
    """Real-format pickles, small enough to load thousands per second."""
    n = 4
    dip = {"imu_acc": rng.normal(size=(n, 17, 3)), "imu_ori": rng.normal(size=(n, 17, 3, 3)),
           "gt": rng.normal(size=(n, 72)).astype(np.float32)}
    tc = {"ori": rng.normal(size=(n, 6, 3, 3)), "acc": rng.normal(size=(n, 6, 3)), "gt": rng.normal(size=(n, 72))}
    regressor = np.zeros((4, 6))
    regressor[[0, 1, 2, 3], [0, 2, 4, 5]] = 0.5
    saved = {name: sys.modules.get(name) for name in ("chumpy", "chumpy.ch", "scipy", "scipy.sparse",
                                                      "scipy.sparse.csc")}
    try:  # the pickler looks the stand-in classes up by module name
        for name in saved:
            sys.modules[name] = types.ModuleType(name)
        sys.modules["chumpy.ch"].Ch = _FakeCh
        sys.modules["scipy.sparse.csc"].csc_matrix = _FakeCsc
        smpl = {"v_template": _FakeCh(rng.normal(size=(6, 3))), "J_regressor": _FakeCsc(regressor),
                "weights": np.eye(6, 4), "kintree_table": np.array([[4294967295, 0, 1, 2], [0, 1, 2, 3]]),
                "bs_style": "lbs", "f": np.array([[0, 1, 2]], dtype=np.uint32)}
        smpl_bytes = [pickle.dumps(smpl, protocol=p) for p in (0, 2)]
    finally:
        for name, module in saved.items():
            if module is None:
                sys.modules.pop(name, None)
            else:
                sys.modules[name] = module
    return [pickle.dumps(obj, protocol=p) for obj in (dip, tc) for p in (0, 2, 4, 5)] + smpl_bytes


HOSTILE_STRINGS = ["O", "O8", "|O", "V8", "V16", "<U999999", "S0", "f16", "M8[s]", "m8", ">f8", "b1", "i16",
                   "posix system", "os system", "builtins eval", "builtins getattr", "subprocess Popen",
                   "numpy frombuffer", "numpy.lib.format read_array", "numpy.core.multiarray _reconstruct",
                   "numpy ndarray", "numpy dtype", "copyreg _reconstructor", "_codecs encode", "rot13",
                   "", "x" * 300]
HOSTILE_INTS = [0, 1, -1, 2, 3, 63, 255, 256, 2**15, 2**31 - 1, -(2**31), 2**32, 2**40, 2**63, 10**30]
BOMBS = [
    b"Nr\xff\xff\xff\x0f",  # LONG_BINPUT 268435455 (memo bomb)
    b"\x8e" + struct.pack("<Q", 2**40),  # BINBYTES8 claiming 1 TB
    b"B" + struct.pack("<I", 2**31 - 1),  # BINBYTES claiming 2 GB
    b"]" * 2000,  # deep nesting (closed or not)
    b"(K\x03X\x01\x00\x00\x00<NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK?tb",  # a dtype state with object flags
    b"cos\nsystem\n",
    b"c__builtin__\neval\n",
    b"\x8c\x05numpy\x8c\x0bfrombuffer\x93",
]


def _encode_op(name: str, arg: Any) -> bytes | None:
    """Re-encode one opcode with a new argument (None when this opcode is not re-encodable)."""
    text = arg if isinstance(arg, str) else str(arg)
    raw = text.encode("utf-8", "surrogatepass")
    if name == "BINUNICODE":
        return b"X" + struct.pack("<I", len(raw)) + raw
    if name == "SHORT_BINUNICODE" and len(raw) < 256:
        return b"\x8c" + bytes([len(raw)]) + raw
    if name in ("SHORT_BINSTRING", "BINSTRING"):
        latin = text.encode("latin1", "replace")
        return b"U" + bytes([len(latin)]) + latin if len(latin) < 256 else b"T" + struct.pack("<i", len(latin)) + latin
    if name in ("GLOBAL", "INST") and " " in text:
        module, _, qual = text.partition(" ")
        return (b"c" if name == "GLOBAL" else b"i") + module.encode() + b"\n" + qual.encode() + b"\n"
    if name == "UNICODE":
        return b"V" + raw.replace(b"\\", b"\\u005c").replace(b"\n", b"\\u000a") + b"\n"
    if name in ("BININT1", "BININT2", "BININT", "LONG1", "INT", "LONG", "BINPUT", "LONG_BINPUT", "BINGET",
                "LONG_BINGET", "PUT", "GET"):
        value = int(arg) if isinstance(arg, int) else 0
        if name in ("PUT", "GET"):
            return (b"p" if name == "PUT" else b"g") + str(abs(value)).encode() + b"\n"
        if name in ("BINPUT", "BINGET") and 0 <= value < 256:
            return (b"q" if name == "BINPUT" else b"h") + bytes([value])
        if name in ("BINPUT", "LONG_BINPUT") and 0 <= value < 2**32:
            return b"r" + struct.pack("<I", value)
        if name in ("BINGET", "LONG_BINGET") and 0 <= value < 2**32:
            return b"j" + struct.pack("<I", value)
        if -(2**31) <= value < 2**31:
            return b"J" + struct.pack("<i", value)
        data = pickle.encode_long(value)
        return b"\x8a" + bytes([len(data)]) + data if len(data) < 256 else None
    return None


def mutate_pickle(rng: np.random.Generator, data: bytes) -> tuple[str, bytes]:
    """One structure-aware (or byte-level) mutation of a real pickle."""
    ops = list(pickletools.genops(io.BytesIO(data)))
    bounds = [pos for _, _, pos in ops] + [len(data)]
    pick = int(rng.integers(0, len(ops)))
    start, end = bounds[pick], bounds[pick + 1]
    op, arg, _ = ops[pick]
    r = rng.random()
    if r < 0.3:  # a hostile argument for an opcode that carries one
        candidates = [i for i, (o, a, _) in enumerate(ops) if a is not None and o.name not in ("PROTO", "FRAME")]
        if candidates:
            pick = candidates[int(rng.integers(0, len(candidates)))]
            start, end = bounds[pick], bounds[pick + 1]
            op, arg, _ = ops[pick]
            if isinstance(arg, int):
                value: Any = HOSTILE_INTS[int(rng.integers(0, len(HOSTILE_INTS)))]
            else:
                value = HOSTILE_STRINGS[int(rng.integers(0, len(HOSTILE_STRINGS)))]
            new = _encode_op(op.name, value)
            if new is not None:
                return f"arg:{op.name}", data[:start] + new + data[end:]
    if r < 0.45:
        return "splice-bomb", data[:start] + BOMBS[int(rng.integers(0, len(BOMBS)))] + data[start:]
    if r < 0.55:
        return "delete-op", data[:start] + data[end:]
    if r < 0.65:
        return "duplicate-op", data[:end] + data[start:end] + data[end:]
    if r < 0.75:
        other = int(rng.integers(0, len(ops)))
        a, b = sorted((pick, other))
        if a == b:
            return "delete-op", data[:start] + data[end:]
        sa, ea, sb, eb = bounds[a], bounds[a + 1], bounds[b], bounds[b + 1]
        return "swap-ops", data[:sa] + data[sb:eb] + data[ea:sb] + data[sa:ea] + data[eb:]
    if r < 0.9:
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 5))):
            b[int(rng.integers(0, len(b)))] ^= 1 << int(rng.integers(0, 8))
        return "bit-flips", bytes(b)
    return "truncate", data[: int(rng.integers(0, len(data)))]


_PLAIN = (str, bytes, int, float, bool, complex, type(None), np.generic, slice)


def check_loaded(value: Any, depth: int = 0) -> str | None:
    """Why a loaded value is not plain data (None when it is)."""
    if depth > 100:
        return "nested beyond 100 levels"
    if isinstance(value, np.ndarray):
        return None if value.dtype.kind in "biufcSU" else f"array of dtype {value.dtype}"
    if isinstance(value, np.generic):
        return None if value.dtype.kind in "biufcSU" else f"scalar of dtype {value.dtype}"
    if isinstance(value, _PLAIN) or type(value) is object:
        return None
    if isinstance(value, dict):
        items = list(value.keys()) + list(value.values())
    elif isinstance(value, (list, tuple, set, frozenset)):
        items = list(value)
    else:
        return f"foreign object {type(value).__name__}"
    for item in items:
        problem = check_loaded(item, depth + 1)
        if problem:
            return problem
    return None


def fuzz_pickles(inputs: int, rng: np.random.Generator) -> FileReport:
    from prosip.errors import InputFileError
    from prosip.motion.smpl_file import safe_load_pickle

    report = FileReport()
    seeds = pickle_seeds(rng)
    with tempfile.TemporaryDirectory(prefix="prosip-fuzz-pickle-") as tmp:
        path = Path(tmp) / "input.pkl"
        for _ in range(inputs):
            kind, data = mutate_pickle(rng, seeds[int(rng.integers(0, len(seeds)))])
            report.inputs[kind.split(":")[0]] += 1
            path.write_bytes(data)
            started = time.perf_counter()
            try:
                loaded = safe_load_pickle(path)
                report.outcomes["loaded"] += 1
                problem = check_loaded(loaded)
                if problem:
                    report.violation(kind, f"loaded {problem}")
            except InputFileError as exc:
                report.outcomes["refused"] += 1
                if "\n" in str(exc):
                    report.violation(kind, f"multi-line error {str(exc)[:120]!r}")
            except Exception as exc:  # noqa: BLE001 - anything else is what the fuzzer looks for
                report.violation(kind, f"{type(exc).__name__}: {str(exc)[:160]}")
            elapsed = time.perf_counter() - started
            report.slowest_s = max(report.slowest_s, elapsed)
            if elapsed > MAX_SECONDS:
                report.violation(kind, f"took {elapsed:.1f} s")
    report.peak_rss_mb = _peak_rss_mb()
    if report.peak_rss_mb > MAX_RSS_MB:
        report.violation("memory", f"peak RSS {report.peak_rss_mb:.0f} MB")
    return report


# --- recordings ----------------------------------------------------------------------------------------
@dataclass
class RecordingSeed:
    data: bytes
    spans: list[tuple[int, int]]  # byte range of every record (header first)
    keys: list[tuple | None]  # per record: the sample key, None for non-sample records


def _sample_key(s: Any) -> tuple:
    return (s.sensor_id, s.site, s.device_time, s.host_time, tuple(np.asarray(s.quat).tolist()))


def recording_seeds(rng: np.random.Generator, frames: int = 30) -> list[RecordingSeed]:
    """One real recording (format 2) and the same records framed as format 1."""
    from prosip.recording import _PREAMBLE, MAGIC, RecordingWriter, _pack, sample_to_record
    from prosip.types import AccFrame, Sample

    samples = []
    for k in range(frames):
        for slot in range(6):
            q = rng.normal(size=4)
            samples.append(Sample(f"hub:{slot}", slot, k / 60, 1000.0 + k / 60, q / np.linalg.norm(q),
                                  rng.normal(size=3) * 9.8, AccFrame.SENSOR, True,
                                  None if slot % 2 else rng.normal(size=3)))
    with tempfile.TemporaryDirectory(prefix="prosip-fuzz-rec-") as tmp:
        path = Path(tmp) / "seed.prosiprec"
        with RecordingWriter(path, {"created_by": "prosip.tools.fuzz"}, fsync_interval=-1) as w:
            w.write_calibration({"format": "prosip-calibration", "note": "seed"})
            for i, s in enumerate(samples):
                w.write_sample(s)
                if i == len(samples) // 2:
                    w.write_event({"type": "mark"})
        v2 = path.read_bytes()
    payloads = [_pack(["h", {"created_by": "prosip.tools.fuzz"}]), _pack(["c", 0.0, {"note": "seed"}])]
    keys: list[tuple | None] = [None, None]
    for i, s in enumerate(samples):
        payloads.append(_pack(sample_to_record(s)))
        keys.append(_sample_key(s))
        if i == len(samples) // 2:
            payloads.append(_pack(["e", 0.0, {"type": "mark"}]))
            keys.append(None)
    v1 = bytearray(_PREAMBLE.pack(MAGIC, 1))
    spans1 = []
    for p in payloads:
        spans1.append((len(v1), len(v1) + 8 + len(p)))
        v1 += struct.pack("<II", len(p), zlib.crc32(p)) + p
    spans2, pos = [], _PREAMBLE.size
    while pos < len(v2):
        length = struct.unpack_from("<I", v2, pos + 4)[0]
        spans2.append((pos, pos + 12 + length))
        pos += 12 + length
    assert len(spans2) == len(payloads)
    return [RecordingSeed(v2, spans2, keys), RecordingSeed(bytes(v1), spans1, keys)]


def mutate_recording(rng: np.random.Generator, data: bytes) -> tuple[str, bytes, int, int, int]:
    """(kind, damaged bytes, damage start, damage end in the original, shift of what follows)."""
    n = len(data)
    at = int(rng.integers(10, n))
    r = rng.random()
    if r < 0.3:
        b = bytearray(data)
        flips = int(rng.integers(1, 9))
        spots = sorted(int(at + rng.integers(0, 64)) % n for _ in range(flips))
        spots = [max(s, 10) for s in spots]
        for s in spots:
            b[s] ^= 1 << int(rng.integers(0, 8))
        return "bit-flips", bytes(b), min(spots), max(spots) + 1, 0
    length = int(rng.integers(1, 600))
    end = min(n, at + length)
    if r < 0.45:
        junk = rng.integers(0, 256, end - at, dtype=np.uint8).tobytes()
        return "overwrite", data[:at] + junk + data[end:], at, end, 0
    if r < 0.55:
        return "zeros", data[:at] + bytes(end - at) + data[end:], at, end, 0
    if r < 0.7:
        junk = rng.integers(0, 256, length, dtype=np.uint8).tobytes()
        return "insert", data[:at] + junk + data[at:], at, at, length
    if r < 0.85:
        return "delete", data[:at] + data[end:], at, end, -(end - at)
    if r < 0.93:
        return "truncate", data[:at], at, n, 0
    from prosip.recording import SYNC

    fake = SYNC + struct.pack("<II", int(rng.integers(0, 1 << 24)), int(rng.integers(0, 1 << 32)))
    return "fake-marker", data[:at] + fake + data[at:], at, at, len(fake)


def _well_framed(data: bytes, version: str) -> bool:
    """Is the damaged file still a clean sequence of checksummed records? Then no reader can see the loss
    (whole records cut out at record boundaries, or a cut that happens to rejoin into a valid record)."""
    from prosip.recording import SYNC

    pos = 10
    while pos < len(data):
        head = 12 if version == "v2" else 8
        if pos + head > len(data) or (version == "v2" and data[pos:pos + 4] != SYNC):
            return False
        length, crc = struct.unpack_from("<II", data, pos + head - 8)
        payload = data[pos + head:pos + head + length]
        check = zlib.crc32(payload, zlib.crc32(data[pos + 4:pos + 8])) if version == "v2" else zlib.crc32(payload)
        if len(payload) != length or check != crc:
            return False
        pos += head + length
    return True


def fuzz_recordings(inputs: int, rng: np.random.Generator) -> FileReport:
    from prosip.errors import InputFileError
    from prosip.recording import read_recording

    report = FileReport()
    seeds = recording_seeds(rng)
    with tempfile.TemporaryDirectory(prefix="prosip-fuzz-rec-") as tmp:
        path = Path(tmp) / "input.prosiprec"
        for i in range(inputs):
            seed = seeds[i % len(seeds)]
            kind, data, lo, hi, shift = mutate_recording(rng, seed.data)
            version = "v2" if seed is seeds[0] else "v1"
            report.inputs[f"{kind}"] += 1
            path.write_bytes(data)
            started = time.perf_counter()
            try:
                rec = read_recording(path)
            except InputFileError as exc:
                header_hit = lo < seed.spans[0][1]
                report.outcomes["error"] += 1
                if not header_hit:
                    report.violation(kind, f"{version}: {exc}")
                continue
            except Exception as exc:  # noqa: BLE001
                report.violation(kind, f"{version}: {type(exc).__name__}: {str(exc)[:160]}")
                continue
            finally:
                elapsed = time.perf_counter() - started
                report.slowest_s = max(report.slowest_s, elapsed)
                if elapsed > MAX_SECONDS:
                    report.violation(kind, f"{version}: took {elapsed:.1f} s")
            written = {k for k in seed.keys if k is not None}
            got = [_sample_key(s) for s in rec.samples]
            if any(k not in written for k in got):
                report.violation(kind, f"{version}: a sample that was never written")
            intact = [k for (a, b), k in zip(seed.spans, seed.keys, strict=True)
                      if k is not None and (b <= lo or a >= hi)]
            if kind == "truncate":
                intact = [k for (a, b), k in zip(seed.spans, seed.keys, strict=True) if k is not None and b <= lo]
            missing = len(set(intact) - set(got))
            report.records_lost_outside_damage += missing
            if missing:
                report.violation(kind, f"{version}: {missing} intact record(s) not recovered (damage {lo}..{hi})")
            if got != sorted(got, key=lambda k: (k[2], k[0])):
                report.violation(kind, f"{version}: samples out of order")
            if not rec.skipped and rec.torn is None and len(got) < len(written) and not _well_framed(data, version):
                report.violation(kind, f"{version}: records lost without a report (damage {lo}..{hi}, shift {shift})")
            report.outcomes["resynced" if rec.skipped else "torn" if rec.torn else "clean"] += 1
    report.peak_rss_mb = _peak_rss_mb()
    return report


FILE_TARGETS = {"pickle": fuzz_pickles, "recording": fuzz_recordings}


def run_file_target(name: str, inputs: int, seed: int, chunk: int) -> tuple[str, FileReport]:
    rng = np.random.default_rng([seed, 100 + list(FILE_TARGETS).index(name), chunk])
    return name, FILE_TARGETS[name](inputs, rng)


def format_reports(reports: dict[str, FileReport], elapsed: float, seed: int) -> str:
    lines = [f"{'reader':<10} {'inputs':>8} {'violations':>10} {'outcomes':<44} {'lost':>5} {'slowest':>8} "
             f"{'peak RSS':>9}"]
    for name, r in reports.items():
        outcomes = ", ".join(f"{k} {v:,}" for k, v in sorted(r.outcomes.items()))
        lines.append(f"{name:<10} {sum(r.inputs.values()):>8,} {sum(r.violations.values()):>10,} {outcomes:<44} "
                     f"{r.records_lost_outside_damage:>5} {r.slowest_s * 1000:>6.1f}ms {r.peak_rss_mb:>6.0f} MB")
    for name, r in reports.items():
        kinds = ", ".join(f"{k} {v:,}" for k, v in sorted(r.inputs.items()))
        lines.append(f"  {name} mutations: {kinds}")
        if r.first_violation:
            lines.append(f"  {name}: first violation: {r.first_violation}")
    total = sum(sum(r.inputs.values()) for r in reports.values())
    failed = sum(sum(r.violations.values()) for r in reports.values())
    lines.append(f"file readers: {total:,} inputs in {elapsed:.1f} s, seed {seed}: "
                 f"{'OK, no violation' if failed == 0 else f'{failed:,} VIOLATIONS'}")
    lines.append("lost = intact records (wholly outside the damage) that a recording read did not recover; "
                 "pickle outcomes: loaded = a (mutated) file that is still plain data, refused = one-line error")
    return "\n".join(lines)
