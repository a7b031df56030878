"""Session recordings: raw Samples, calibration and events, append-only and crash-safe.

File layout (all integers little-endian)::

    magic    8 bytes   b"PROSIPR\\x00"
    version  u16       FORMAT_VERSION (readers refuse newer versions)
    records  repeated: length u32 | crc32 u32 (zlib CRC-32 of the payload) | payload (msgpack array)

The first record is the header ``["h", metadata]``; then, in any order and any number:
``["s", sensor_id, site, device_time, host_time, quat[4], acc[3], acc_frame, acc_includes_gravity, gyro[3]|nil]``
(every field of `prosip.types.Sample`), ``["c", host_time, calibration]`` and ``["e", host_time, event]``.

Why it survives a crash: every record goes to the kernel in one `write()` as soon as it is produced (no
user-space buffer), so `kill -9` can at most tear the record being written; `fsync` runs every
`fsync_interval` seconds against power loss. Readers stop at the first incomplete or corrupt record and
report a torn tail instead of failing.
"""

from __future__ import annotations

import datetime as _dt
import os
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
FORMAT_VERSION = 1
_PREAMBLE = struct.Struct("<8sH")
_RECORD_HEAD = struct.Struct("<II")
#: Records larger than this are treated as corruption (a sample is ~120 bytes, calibrations a few kB).
MAX_RECORD_BYTES = 16 * 1024 * 1024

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
    return _RECORD_HEAD.pack(len(payload), zlib.crc32(payload)) + payload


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
    ]


def record_to_sample(rec: list) -> Sample:
    _, sensor_id, site, device_time, host_time, quat, acc, acc_frame, gravity, gyro = rec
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
class Recording:
    """A whole recording in memory."""

    path: Path
    metadata: dict[str, Any]
    samples: list[Sample] = field(default_factory=list)
    calibration: dict[str, Any] | None = None  # the last calibration written, if any
    calibrations: list[dict[str, Any]] = field(default_factory=list)
    events: list[dict[str, Any]] = field(default_factory=list)  # each with "host_time" added
    torn: TornTail | None = None

    @property
    def torn_tail(self) -> bool:
        return self.torn is not None


def _open_for_reading(path: Path):
    try:
        f = open(path, "rb")  # noqa: SIM115 - returned to the caller, closed there
    except FileNotFoundError:
        raise InputFileError(path, "recording not found") from None
    except OSError as exc:
        raise InputFileError(path, f"cannot read recording ({exc.strerror or exc})") from None
    if path.is_dir():
        f.close()
        raise InputFileError(path, "is a directory, not a recording")
    return f


def iter_records(path: str | Path) -> Iterator[tuple[str, Any]]:
    """Stream a recording: yields ("metadata", dict) first, then ("sample", Sample),
    ("calibration", dict) and ("event", dict) in file order, and finally ("torn_tail", TornTail)
    if the file ends in an incomplete or corrupt record. Bad files raise InputFileError."""
    path = Path(path)
    f = _open_for_reading(path)
    with f:
        size = os.fstat(f.fileno()).st_size
        head = f.read(_PREAMBLE.size)
        if len(head) < _PREAMBLE.size:
            raise InputFileError(path, f"not a prosip recording (only {len(head)} bytes)")
        magic, version = _PREAMBLE.unpack(head)
        if magic != MAGIC:
            raise InputFileError(path, "not a prosip recording (bad magic bytes)")
        if version > FORMAT_VERSION:
            raise InputFileError(path, f"recording format version {version} is newer than supported {FORMAT_VERSION}")
        offset = _PREAMBLE.size
        first = True
        while True:
            head = f.read(_RECORD_HEAD.size)
            if not head:
                return
            problem = None
            payload = b""
            if len(head) < _RECORD_HEAD.size:
                problem = "incomplete record header"
            else:
                length, crc = _RECORD_HEAD.unpack(head)
                if length > MAX_RECORD_BYTES:
                    problem = f"record length {length} is implausible"
                else:
                    payload = f.read(length)
                    if len(payload) < length:
                        problem = f"incomplete record ({len(payload)} of {length} bytes)"
                    elif zlib.crc32(payload) != crc:
                        problem = "record checksum mismatch"
            rec = None
            if problem is None:
                try:
                    rec = msgpack.unpackb(payload, raw=False, strict_map_key=False)
                    if not isinstance(rec, list) or not rec or rec[0] not in _KINDS:
                        problem = "unknown record kind"
                except (ValueError, msgpack.UnpackException) as exc:
                    problem = f"undecodable record ({exc})"
            if first:
                if problem is not None or rec[0] != KIND_HEADER or not isinstance(rec[1], dict):
                    raise InputFileError(path, f"recording header is missing or damaged ({problem or 'no header'})")
                first = False
                offset += _RECORD_HEAD.size + len(payload)
                yield "metadata", rec[1]
                continue
            if problem is None:
                try:
                    item = _decode(rec)
                except (ValueError, TypeError) as exc:
                    problem = f"malformed {rec[0]!r} record ({exc})"
            if problem is not None:
                yield "torn_tail", TornTail(offset=offset, dropped_bytes=size - offset, problem=problem)
                return
            offset += _RECORD_HEAD.size + len(payload)
            yield item


def _decode(rec: list) -> tuple[str, Any]:
    kind = rec[0]
    if kind == KIND_SAMPLE:
        return "sample", record_to_sample(rec)
    if kind == KIND_HEADER:
        raise ValueError("second header")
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
            rec = Recording(path=Path(path), metadata=item)
        elif kind == "sample":
            rec.samples.append(item)
        elif kind == "calibration":
            rec.calibrations.append(item)
            rec.calibration = item
        elif kind == "event":
            rec.events.append(item)
        else:
            rec.torn = item
    if rec is None:  # pragma: no cover - iter_records raises before yielding nothing
        raise InputFileError(path, "empty recording")
    return rec
