"""Session recordings: raw Samples, calibration and events, append-only, crash-safe and resynchronisable.

File layout (all integers little-endian)::

    magic    8 bytes   b"PROSIPR\\x00"
    version  u16       FORMAT_VERSION (readers refuse newer versions)
    records  repeated: sync b"\\xc1PRS" | length u32 | crc32 u32 | payload (msgpack array)

The CRC-32 (zlib) covers the four length bytes and the payload. The sync marker starts with 0xC1, a
byte msgpack never uses as a type, so a reader that meets damage (a flipped bit, a run of zeros, a
cut-out or inserted block) searches for the next marker whose record checks out and goes on from
there. Version 1 files (written before 2026-12; the bundled demo recording is one) have no marker —
``length u32 | crc32 u32 (of the payload) | payload`` — and are read the same way: after damage the
reader tries every later offset whose bytes look like the start of a record and takes the first
whose checksum holds.

The first record is the header ``["h", metadata]``; then, in any order and any number:
``["s", sensor_id, site, device_time, host_time, quat[4], acc[3], acc_frame, acc_includes_gravity, gyro[3]|nil,
flags]`` (every field of `prosip.types.Sample`; format 3 added `flags`, the sensor's own quality bits, which
readers take as 0 from the 10-field records of formats 1 and 2), ``["c", host_time, calibration]`` and
``["e", host_time, event]``.

Why it survives a crash: every record goes to the kernel in one `write()` as soon as it is produced (no
user-space buffer), so `kill -9` can at most tear the record being written; `fsync` runs every
`fsync_interval` seconds against power loss. Why it survives damage after the fact: readers skip the
damaged bytes (reported as ``("skipped", SkippedRegion)``, with offset, length and reason), keep every
intact record after them, and report a torn tail only for what follows the last intact record. A
header that is damaged while later records are intact gives empty metadata and a skipped region; a
file with neither a readable header nor any intact record is an InputFileError. Resynchronisation
checks at most ``RESYNC_BUDGET_FACTOR`` x the file size of candidate bytes (a crafted file cannot
make it quadratic); past that the rest is reported as a torn tail.
"""

from __future__ import annotations

import datetime as _dt
import os
import re
import stat
import struct
import time
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import msgpack
import numpy as np

from prosip.errors import InputFileError, ProsipError
from prosip.types import AccFrame, Sample

MAGIC = b"PROSIPR\x00"
FORMAT_VERSION = 3  # 3: sample records carry Sample.flags (2: sync markers; 1: neither)
SYNC = b"\xc1PRS"
_PREAMBLE = struct.Struct("<8sH")
_RECORD_HEAD = struct.Struct("<II")  # version 1: length, crc32(payload)
_RECORD_HEAD_V2 = struct.Struct("<4sII")  # sync, length, crc32(length bytes + payload)
#: Records larger than this are treated as corruption (a sample is ~120 bytes, calibrations a few kB).
MAX_RECORD_BYTES = 16 * 1024 * 1024
#: Resynchronising checks candidate records worth at most this many times the file size (plus 64 MiB).
RESYNC_BUDGET_FACTOR = 4
#: A file that is not a regular one (a pipe) is read into memory up to this size.
MAX_STREAM_BYTES = 1 << 30
#: Where a version-1 record may start: a msgpack array header then the one-letter kind string.
_V1_START = re.compile(rb"[\x91-\x9f]\xa1[hsce]", re.DOTALL)

KIND_HEADER, KIND_SAMPLE, KIND_CALIBRATION, KIND_EVENT = "h", "s", "c", "e"
_KINDS = (KIND_HEADER, KIND_SAMPLE, KIND_CALIBRATION, KIND_EVENT)


class RecordingError(ProsipError):
    """Writing the recording failed (disk full, directory vanished): stop recording, keep streaming."""


def _to_plain(obj: Any) -> Any:
    """msgpack `default` hook: numpy arrays and scalars become lists and Python numbers."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, Path):
        return str(obj)
    if isinstance(obj, (set, tuple)):
        return list(obj)
    raise TypeError(f"cannot record a value of type {type(obj).__name__}")


def _pack(payload: list) -> bytes:
    return msgpack.packb(payload, default=_to_plain, use_bin_type=True)


def _frame(payload: bytes) -> bytes:
    length = struct.pack("<I", len(payload))
    return SYNC + length + struct.pack("<I", zlib.crc32(payload, zlib.crc32(length))) + payload


def sample_to_record(s: Sample) -> list:
    """A Sample as the msgpack array stored in the file (floats kept as float64: lossless)."""
    gyro = None if s.gyro is None else [float(v) for v in np.asarray(s.gyro, dtype=np.float64)]
    return [
        KIND_SAMPLE,
        s.sensor_id,
        s.site,
        float(s.device_time),
        float(s.host_time),
        [float(v) for v in np.asarray(s.quat, dtype=np.float64)],
        [float(v) for v in np.asarray(s.acc, dtype=np.float64)],
        AccFrame(s.acc_frame).value,
        bool(s.acc_includes_gravity),
        gyro,
        int(s.flags),
    ]


def record_to_sample(rec: list) -> Sample:
    """A stored sample record (10 fields up to format 2, 11 with `flags` since format 3) as a Sample."""
    _, sensor_id, site, device_time, host_time, quat, acc, acc_frame, gravity, gyro = rec[:10]
    flags = int(rec[10]) if len(rec) > 10 else 0
    return Sample(
        sensor_id=str(sensor_id),
        site=None if site is None else int(site),
        device_time=float(device_time),
        host_time=float(host_time),
        quat=np.asarray(quat, dtype=np.float64),
        acc=np.asarray(acc, dtype=np.float64),
        acc_frame=AccFrame(acc_frame),
        acc_includes_gravity=bool(gravity),
        gyro=None if gyro is None else np.asarray(gyro, dtype=np.float64),
        flags=flags,
    )


class RecordingWriter:
    """Appends records to a new recording file; see the module docstring for the guarantees.

    An existing regular file is never overwritten: the writer refuses (RecordingError) unless
    `overwrite=True`. A recording whose file is deleted while it is written (the folder removed, the
    disk unmounted) is noticed at the next fsync and raises RecordingError instead of writing on
    into an unlinked file that would vanish at close.
    """

    def __init__(self, path: str | Path, metadata: dict[str, Any] | None = None, fsync_interval: float = 1.0,
                 overwrite: bool = False):
        self.path = Path(path)
        self.fsync_interval = fsync_interval
        self.records_written = 0
        self._last_fsync = time.monotonic()
        meta = dict(metadata or {})
        meta.setdefault("format_version", FORMAT_VERSION)
        meta.setdefault("start_time", _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"))
        meta.setdefault("start_monotonic", time.monotonic())
        self.metadata = meta
        try:
            # Exclusive create (never truncate someone's recording); unbuffered: each record is one write().
            self._file = open(self.path, "wb" if overwrite else "xb", buffering=0)  # noqa: SIM115 - see close()
        except FileExistsError:
            if self.path.is_file():
                raise RecordingError(f"recording {self.path} already exists; refusing to overwrite it "
                                     "(choose another file name or remove it)") from None
            self._file = self._open_existing_special()
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc.strerror or exc}") from None
        self._write_bytes(_PREAMBLE.pack(MAGIC, FORMAT_VERSION) + _frame(_pack([KIND_HEADER, meta])))
        self.flush()

    def _open_existing_special(self):
        """An existing path that is not a regular file (a FIFO, /dev/full): open it for writing as it is."""
        try:
            return open(self.path, "wb", buffering=0)  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise RecordingError(f"cannot create recording {self.path}: {exc.strerror or exc}") from None

    @property
    def closed(self) -> bool:
        return self._file is None

    def _write_bytes(self, data: bytes) -> None:
        if self._file is None:
            raise RecordingError(f"recording {self.path} is closed")
        try:
            view = memoryview(data)
            while view:  # a raw file may write partially (rare on regular files); finish the record
                n = self._file.write(view)
                view = view[n:]
        except OSError as exc:
            self._abandon()
            raise RecordingError(f"writing recording {self.path} failed: {exc.strerror or exc}") from None

    def _write_record(self, payload: list) -> None:
        self._write_bytes(_frame(_pack(payload)))
        self.records_written += 1
        if self.fsync_interval >= 0 and time.monotonic() - self._last_fsync >= self.fsync_interval:
            self.flush()

    def write_sample(self, sample: Sample) -> None:
        self._write_record(sample_to_record(sample))

    def write_calibration(self, calibration: dict[str, Any]) -> None:
        self._write_record([KIND_CALIBRATION, time.monotonic(), calibration])

    def write_event(self, event: dict[str, Any]) -> None:
        self._write_record([KIND_EVENT, time.monotonic(), event])

    def flush(self) -> None:
        """Push the file to stable storage (records already reach the kernel on every write)."""
        if self._file is None:
            return
        try:
            os.fsync(self._file.fileno())
            deleted = os.fstat(self._file.fileno()).st_nlink == 0
        except OSError as exc:
            self._abandon()
            raise RecordingError(f"flushing recording {self.path} failed: {exc.strerror or exc}") from None
        self._last_fsync = time.monotonic()
        if deleted:
            self._abandon()
            raise RecordingError(f"recording {self.path} vanished (deleted or its folder removed) while recording")

    def _abandon(self) -> None:
        try:
            if self._file is not None:
                self._file.close()
        except OSError:
            pass
        self._file = None

    def close(self) -> None:
        if self._file is None:
            return
        try:
            self.flush()
        finally:
            self._abandon()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass
class TornTail:
    """Where reading stopped early and why (a crash mid-write leaves one)."""

    offset: int  # byte offset of the first unusable record
    dropped_bytes: int
    problem: str


@dataclass
class SkippedRegion:
    """Damaged bytes the reader skipped before it found intact records again."""

    offset: int
    length: int
    problem: str


@dataclass
class Recording:
    """A whole recording in memory."""

    path: Path
    metadata: dict[str, Any]
    samples: list[Sample] = field(default_factory=list)
    calibration: dict[str, Any] | None = None  # the last calibration written, if any
    calibrations: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)  # each with "host_time" added
    torn: TornTail | None = None
    skipped: list[SkippedRegion] = field(default_factory=list)  # damage in the middle, records after it kept
    size: int = 0  # file size in bytes

    @property
    def torn_tail(self) -> bool:
        return self.torn is not None

    @property
    def skipped_bytes(self) -> int:
        """Bytes lost to damage: skipped regions plus the torn tail."""
        return sum(r.length for r in self.skipped) + (self.torn.dropped_bytes if self.torn else 0)


def _open_for_reading(path: Path):
    try:
        f = open(path, "rb")  # noqa: SIM115 - returned to the caller, closed there
    except FileNotFoundError:
        raise InputFileError(path, "recording not found") from None
    except IsADirectoryError:
        raise InputFileError(path, "is a directory, not a recording") from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read recording ({exc.strerror or exc})") from None
    if path.is_dir():
        f.close()
        raise InputFileError(path, "is a directory, not a recording")
    return f


class _Source:
    """The file's bytes through a moving window of positional reads (`os.pread`): memory stays at one
    window however large the file, and a file that shrinks or a medium that vanishes while it is read
    gives an OSError (a torn tail), never the SIGBUS an mmap would raise. Pipes are read into memory."""

    WINDOW = 1 << 22

    def __init__(self, f, path: Path) -> None:
        st = os.fstat(f.fileno())
        self.fd = f.fileno()
        self.data: bytes | None = None
        if not stat.S_ISREG(st.st_mode):
            data = f.read(MAX_STREAM_BYTES + 1)
            if len(data) > MAX_STREAM_BYTES:
                raise InputFileError(path, f"not a regular file and larger than {MAX_STREAM_BYTES} bytes")
            self.data = b"\0" * _PREAMBLE.size + data
            self.size = len(self.data)
        else:
            self.size = st.st_size
        self._start = 0
        self._buf = b""

    def get(self, pos: int, n: int) -> bytes:
        """Up to n bytes at pos (fewer at the end of the file)."""
        if self.data is not None:
            return self.data[pos:pos + n]
        off = pos - self._start
        if off < 0 or off + n > len(self._buf):
            if pos >= self.size:
                return b""
            self._buf = os.pread(self.fd, max(n, self.WINDOW), pos)
            self._start, off = pos, 0
        return self._buf[off:off + n]

    def find(self, pattern: re.Pattern | bytes, pos: int) -> int:
        """First offset >= pos where `pattern` (bytes or a compiled regex) starts; -1 if none."""
        overlap = 16
        while pos < self.size:
            chunk = self.get(pos, self.WINDOW + overlap)
            if isinstance(pattern, bytes):
                k = chunk.find(pattern)
            else:
                m = pattern.search(chunk)
                k = -1 if m is None else m.start()
            if k >= 0:
                return pos + k
            if len(chunk) <= overlap:
                return -1
            pos += len(chunk) - overlap
        return -1


class _Reader:
    """Parses records out of a recording's bytes, resynchronising after damage."""

    def __init__(self, src: _Source, version: int) -> None:
        self.src = src
        self.size = src.size
        self.version = version
        self.budget = RESYNC_BUDGET_FACTOR * self.size + (64 << 20)

    def parse_at(self, pos: int) -> tuple[list | None, int, str | None]:
        """(record, end offset, problem) for a record starting at pos."""
        size = self.size
        head_size = _RECORD_HEAD_V2.size if self.version >= 2 else _RECORD_HEAD.size
        head = self.src.get(pos, head_size)
        if len(head) < head_size:
            return None, size, "incomplete record header"
        if self.version >= 2:
            sync, length, crc = _RECORD_HEAD_V2.unpack(head)
            if sync != SYNC:
                return None, pos, "no sync marker where a record should start"
        else:
            length, crc = _RECORD_HEAD.unpack(head)
        if length > MAX_RECORD_BYTES:
            return None, pos, f"record length {length} is implausible"
        end = pos + head_size + length
        if end > size:
            return None, size, f"incomplete record ({size - pos - head_size} of {length} bytes)"
        payload = self.src.get(pos + head_size, length)
        if len(payload) < length:
            return None, size, f"incomplete record ({len(payload)} of {length} bytes)"
        self.budget -= length
        check = zlib.crc32(payload, zlib.crc32(head[4:8])) if self.version >= 2 else zlib.crc32(payload)
        if check != crc:
            return None, end, "record checksum mismatch"
        try:
            rec = msgpack.unpackb(payload, raw=False, strict_map_key=False)
        except (ValueError, msgpack.UnpackException) as exc:
            return None, end, f"undecodable record ({' '.join(str(exc).split())[:80]})"
        if not isinstance(rec, list) or not rec or not isinstance(rec[0], str) or rec[0] not in _KINDS:
            return None, end, "unknown record kind"
        return rec, end, None

    def resync(self, start: int) -> tuple[int, list, int] | None:
        """The next offset >= start where an intact record begins: (offset, record, end); None if none."""
        pos = start
        while self.budget > 0:
            if self.version >= 2:
                k = self.src.find(SYNC, pos)
            else:
                k = self.src.find(_V1_START, pos + _RECORD_HEAD.size)
                k = -1 if k < 0 else k - _RECORD_HEAD.size
            if k < 0:
                return None
            rec, end, problem = self.parse_at(k)
            if problem is None:
                return k, rec, end
            pos = k + 1
        return None


def iter_records(path: str | Path) -> Iterator[tuple[str, Any]]:
    """Stream a recording: yields ("metadata", dict) first, then ("sample", Sample),
    ("calibration", dict) and ("event", dict) in file order, ("skipped", SkippedRegion) where damaged
    bytes were skipped, and finally ("torn_tail", TornTail) if the file ends in an incomplete or corrupt
    record. A file that is not a recording raises InputFileError."""
    path = Path(path)
    f = _open_for_reading(path)
    with f:
        try:
            head = f.read(_PREAMBLE.size)
        except OSError as exc:
            raise InputFileError(path, f"cannot read recording ({exc.strerror or exc})") from None
        if len(head) < _PREAMBLE.size:
            raise InputFileError(path, f"not a prosip recording (only {len(head)} bytes)")
        magic, version = _PREAMBLE.unpack(head)
        if magic != MAGIC:
            raise InputFileError(path, "not a prosip recording (bad magic bytes)")
        if version > FORMAT_VERSION:
            raise InputFileError(path, f"recording format version {version} is newer than supported {FORMAT_VERSION}")
        if version < 1:
            raise InputFileError(path, f"recording format version {version} is not a prosip version")
        try:
            yield from _records(_Reader(_Source(f, path), version), path)
        except OSError as exc:  # only the header's read can get here (later ones end in a torn tail)
            raise InputFileError(path, f"cannot read recording ({exc.strerror or exc})") from None


def _records(reader: _Reader, path: Path) -> Iterator[tuple[str, Any]]:
    pos = _PREAMBLE.size
    rec, end, problem = reader.parse_at(pos)
    if problem is None and (rec[0] != KIND_HEADER or len(rec) < 2 or not isinstance(rec[1], dict)):
        problem = "first record is not a header"
    if problem is None:
        yield "metadata", rec[1]
        pos = end
    else:
        found = reader.resync(pos + 1)
        if found is None:
            raise InputFileError(path, f"recording header is missing or damaged ({problem}) and no intact record "
                                       "follows")
        yield "metadata", {"damaged_header": problem}
        yield "skipped", SkippedRegion(offset=pos, length=found[0] - pos, problem=f"header: {problem}")
        pos = found[0]
    while pos < reader.size:
        try:
            rec, end, problem = reader.parse_at(pos)
        except OSError as exc:  # the medium vanished or the file shrank while it was read
            yield "torn_tail", TornTail(offset=pos, dropped_bytes=reader.size - pos,
                                        problem=f"read error ({exc.strerror or exc})")
            return
        item = None
        if problem is None:
            try:
                item = _decode(rec)
            except (ValueError, TypeError, IndexError, OverflowError) as exc:
                problem = f"malformed {rec[0]!r} record ({' '.join(str(exc).split())[:80]})"
                # the framing is intact: skip exactly this record
                yield "skipped", SkippedRegion(offset=pos, length=end - pos, problem=problem)
                pos = end
                continue
            yield item
            pos = end
            continue
        try:
            found = reader.resync(pos + 1)
        except OSError as exc:
            found, problem = None, f"{problem}; read error ({exc.strerror or exc})"
        if found is None:
            if reader.budget <= 0:
                problem = f"{problem}; damage too extensive to resynchronise"
            yield "torn_tail", TornTail(offset=pos, dropped_bytes=reader.size - pos, problem=problem)
            return
        yield "skipped", SkippedRegion(offset=pos, length=found[0] - pos, problem=problem)
        pos = found[0]


def _decode(rec: list) -> tuple[str, Any]:
    kind = rec[0]
    if kind == KIND_SAMPLE:
        if len(rec) not in (10, 11):
            raise ValueError(f"{len(rec)} fields, expected 10 or 11")
        return "sample", record_to_sample(rec)
    if kind == KIND_HEADER:
        raise ValueError("second header")
    if len(rec) != 3:
        raise ValueError(f"{len(rec)} fields, expected 3")
    host_time, body = rec[1], rec[2]
    if not isinstance(body, dict):
        raise TypeError("body is not a map")
    if kind == KIND_CALIBRATION:
        return "calibration", body
    return "event", {**body, "host_time": float(host_time)}


def read_recording(path: str | Path) -> Recording:
    """Load a whole recording; a torn tail is reported in `.torn`, not raised."""
    rec: Recording | None = None
    for kind, item in iter_records(path):
        if kind == "metadata":
            rec = Recording(path=Path(path), metadata=item, size=_file_size(path))
        elif kind == "sample":
            rec.samples.append(item)
        elif kind == "calibration":
            rec.calibrations.append(item)
            rec.calibration = item
        elif kind == "event":
            rec.events.append(item)
        elif kind == "skipped":
            rec.skipped.append(item)
        else:
            rec.torn = item
    if rec is None:  # pragma: no cover - iter_records raises before yielding nothing
        raise InputFileError(path, "empty recording")
    return rec


def _file_size(path: str | Path) -> int:
    try:
        return os.stat(path).st_size
    except OSError:
        return 0


def damage_summary(skipped: list[SkippedRegion], torn: TornTail | None, size: int) -> str | None:
    """One line on what a reader had to skip (None when nothing was): regions, bytes, share of the file."""
    if not skipped and torn is None:
        return None
    lost = sum(r.length for r in skipped) + (torn.dropped_bytes if torn else 0)
    parts = []
    if skipped:
        parts.append(f"{len(skipped)} damaged region(s) skipped (first at byte {skipped[0].offset}: "
                     f"{skipped[0].problem})")
    if torn is not None:
        parts.append(f"torn tail at byte {torn.offset} ({torn.problem})")
    share = f" = {100.0 * lost / size:.2f} % of the file" if size else ""
    return f"{'; '.join(parts)}; {lost} bytes lost{share}"
