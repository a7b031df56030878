"""Subscribe to the daemon's pose stream, and capture it to a file the export tool can read.

The daemon publishes on a ZeroMQ PUB socket, multipart ``[topic, msgpack payload]``:
``b"pose"`` once per frame (schema version 1 or 2: ``v, seq, t, pose[72], joints[72], stale[6], latency_ms``;
version 2 with a translation stage also ``trans[3]`` and ``contact[2]``) and ``b"status"`` about once a
second (a free-form dict). Every client (viewer, VMC sender, capture) goes through this module so the
schema is checked in one place.

Capture file (``*.posestream``): a plain msgpack stream. The first object is a header
``{"format": "prosip-posestream", "version": 1, "endpoint": ..., "created": ...}``, then one object
per received message ``{"topic": "pose"|"status", "recv": host_time, "msg": payload}`` with the
payload exactly as the daemon sent it.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

import msgpack
import numpy as np
import zmq

from prosip.errors import ContractError, InputFileError
from prosip.features import local_to_global
from prosip.outputs import OutputPathError, check_output_file
from prosip.recording import SkippedRegion, TornTail, damage_summary
from prosip.rotations import axis_angle_to_matrix, matrix_to_quat, quat_to_matrix, slerp
from prosip.skeleton import FPS, NUM_JOINTS, NUM_SENSORS, PARENTS
from prosip.types import MotionClip, PoseFrame

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp://127.0.0.1:5555"
POSE_TOPIC = b"pose"
STATUS_TOPIC = b"status"
SCHEMA_VERSION = 2
#: Version 2 added the translation stage's optional ``trans`` (3) and ``contact`` (2); both read the same.
SCHEMA_VERSIONS = (1, 2)
CAPTURE_FORMAT = "prosip-posestream"
CAPTURE_VERSION = 1
CAPTURE_SUFFIX = ".posestream"
#: How every record of a capture starts (CaptureWriter packs the map {"topic", "recv", "msg"} in this order):
#: where a reader that met damage picks up again, since a msgpack stream has no sync marker of its own.
CAPTURE_RECORD_START = b"\x83\xa5topic"
#: A record larger than this is damage (a pose message is about 2 kB, a status a few kB).
MAX_CAPTURE_RECORD_BYTES = 1 << 20
#: The longest run of missing frames poses_to_clip fills between two received poses (a minute at 60 Hz): a larger
#: jump in `seq` is not a subscriber that fell behind but a damaged record or another stream.
MAX_FILLED_RUN = 3600
_EXISTS = "already exists; refusing to overwrite it (choose another file name or remove it)"


def decode_pose(msg: dict) -> PoseFrame:
    """A decoded ``pose`` payload -> PoseFrame; ContractError naming the bad field otherwise."""
    if not isinstance(msg, dict):
        raise ContractError(f"pose message is a {type(msg).__name__}, expected a map")
    version = msg.get("v")
    if version not in SCHEMA_VERSIONS:
        raise ContractError(f"pose message schema version {version!r}, this client reads "
                            f"{' and '.join(map(str, SCHEMA_VERSIONS))}")

    def floats(name: str, count: int) -> np.ndarray:
        value = msg.get(name)
        try:
            arr = np.asarray(value, dtype=np.float64)
        except (TypeError, ValueError, OverflowError):
            raise ContractError(f"pose message field {name!r} is not numeric") from None
        if arr.shape != (count,):
            raise ContractError(f"pose message field {name!r} has {arr.size} values, expected {count}")
        if not np.all(np.isfinite(arr)):
            raise ContractError(f"pose message field {name!r} holds NaN or infinite values")
        return arr

    pose = floats("pose", NUM_JOINTS * 3).reshape(NUM_JOINTS, 3)
    joints = floats("joints", NUM_JOINTS * 3).reshape(NUM_JOINTS, 3)
    try:
        stale = np.asarray(msg.get("stale"), dtype=bool)
    except (TypeError, ValueError):  # a ragged list
        raise ContractError("pose message field 'stale' is not a list of flags") from None
    if stale.shape != (NUM_SENSORS,):
        raise ContractError(f"pose message field 'stale' has {stale.size} values, expected {NUM_SENSORS}")
    for name in ("seq", "t"):
        value = msg.get(name)
        if not isinstance(value, int | float) or isinstance(value, bool):
            raise ContractError(f"pose message field {name!r} is missing or not a number")
        if isinstance(value, float) and not math.isfinite(value):
            raise ContractError(f"pose message field {name!r} is {value}, expected a finite number")
    if isinstance(msg["seq"], float) and not msg["seq"].is_integer():  # a counter: int() would truncate it
        raise ContractError(f"pose message field 'seq' is {msg['seq']!r}, expected a whole number")
    latency = msg.get("latency_ms")  # None when the daemon could not measure it
    if latency is not None and (not isinstance(latency, int | float) or isinstance(latency, bool)):
        raise ContractError("pose message field 'latency_ms' is not a number")
    contact = msg.get("contact")
    with np.errstate(all="ignore"):  # an axis-angle of 1e300 rad is finite but overflows to NaN rotations
        local_rot = axis_angle_to_matrix(pose)
    if not np.all(np.isfinite(local_rot)):
        raise ContractError("pose message field 'pose' holds axis-angles too large to be rotations")
    return PoseFrame(
        seq=int(msg["seq"]),
        time=float(msg["t"]),
        local_rot=local_rot,
        joints=joints,
        stale=stale,
        latency_ms=float("nan") if latency is None else float(latency),
        root_pos=message_trans(msg),
        contact=None if contact is None else floats("contact", 2),
    )


def message_trans(msg: dict) -> np.ndarray | None:
    """The optional pelvis translation (3,) of a pose message, None when the daemon sends none.

    ContractError for anything else than 3 finite numbers, so that readers skip just that message.
    """
    trans = msg.get("trans")
    if trans is None:
        return None
    try:
        arr = np.asarray(trans, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # "abc", a ragged list, a map, an int beyond float
        raise ContractError("pose message field 'trans' must be 3 finite numbers") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ContractError("pose message field 'trans' must be 3 finite numbers")
    return arr


@dataclass(frozen=True, slots=True)
class CurveKeys:
    """CURVE keys of an encrypted stream (prosip-keys): the daemon's public key and our own pair."""

    server_public: bytes
    client_public: bytes
    client_secret: bytes

    @classmethod
    def load(cls, server_key: str | Path, client_key: str | Path) -> CurveKeys:
        import zmq.auth

        def load(path: str | Path, need_secret: bool) -> tuple[bytes, bytes | None]:
            try:
                public, secret = zmq.auth.load_certificate(str(path))
            except (OSError, ValueError) as exc:
                raise InputFileError(path, f"cannot load CURVE key ({exc})") from None
            if need_secret and secret is None:
                raise InputFileError(path, "holds no secret key (give this client's .key_secret file)")
            return public, secret

        server_public, _ = load(server_key, need_secret=False)
        client_public, client_secret = load(client_key, need_secret=True)
        assert client_secret is not None
        return cls(server_public, client_public, client_secret)

    def secure(self, sock: zmq.Socket) -> None:
        """Make `sock` (before it connects) a CURVE client of the daemon with these keys."""
        sock.curve_serverkey = self.server_public
        sock.curve_publickey = self.client_public
        sock.curve_secretkey = self.client_secret


def add_stream_arguments(parser: argparse.ArgumentParser) -> None:
    """The pose-stream options every client shares: endpoint and the optional CURVE keys."""
    parser.add_argument("--endpoint", default=DEFAULT_ENDPOINT, help="the daemon's pose stream (ZeroMQ PUB)")
    parser.add_argument("--server-key", type=Path, metavar="FILE.key",
                        help="the daemon's CURVE public key, for an encrypted stream (with --client-key)")
    parser.add_argument("--client-key", type=Path, metavar="FILE.key_secret",
                        help="this client's CURVE key pair (prosip-keys), for an encrypted stream")


def curve_from_args(args: argparse.Namespace) -> CurveKeys | None:
    if (args.server_key is None) != (args.client_key is None):
        raise ContractError("an encrypted stream needs both --server-key and --client-key")
    if args.server_key is None:
        return None
    return CurveKeys.load(args.server_key, args.client_key)


def open_subscriber(context: zmq.Context, endpoint: str, curve: CurveKeys | None = None,
                    rcvhwm: int = 120) -> zmq.Socket:
    """A SUB socket connected to the daemon's pose and status topics (the daemon may start later).

    `rcvhwm` (messages, 0 = unlimited): live clients keep two seconds at most, so a stalled client
    drops frames instead of buffering minutes; offline collection of a fast replay keeps everything.
    """
    sock = context.socket(zmq.SUB)
    sock.setsockopt(zmq.LINGER, 0)
    if curve is not None:
        curve.secure(sock)
    sock.setsockopt(zmq.RCVHWM, rcvhwm)
    for topic in (POSE_TOPIC, STATUS_TOPIC):
        sock.setsockopt(zmq.SUBSCRIBE, topic)
    try:
        sock.connect(endpoint)
    except zmq.ZMQError as exc:
        sock.close()
        raise ContractError(f"cannot connect to pose stream {endpoint!r}: {exc}") from None
    return sock


def split_message(parts: list[bytes]) -> tuple[str, dict] | None:
    """Multipart ``[topic, msgpack]`` -> (topic, payload); None (logged) for anything malformed."""
    if len(parts) != 2:
        log.warning("ignoring a %d-part message on the pose stream", len(parts))
        return None
    topic, raw = parts
    try:
        payload = msgpack.unpackb(raw, raw=False)
    except (msgpack.UnpackException, ValueError) as exc:
        log.warning("ignoring an undecodable %r message: %s", topic, exc)
        return None
    return topic.decode("ascii", "replace"), payload


def iter_messages(sock: zmq.Socket, timeout_s: float | None = None) -> Iterator[tuple[str, dict]]:
    """(topic, payload) as they arrive; stops after `timeout_s` of silence (None: never)."""
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    wait_ms = None if timeout_s is None else int(timeout_s * 1000)
    while True:
        if not poller.poll(wait_ms):
            return
        message = split_message(sock.recv_multipart())
        if message is not None:
            yield message


# --- capture files -----------------------------------------------------------------------------


class CaptureWriter:
    """Appends received messages to a new capture file; the header is written on open.

    An existing file is never truncated (an earlier capture, a recording: what the user recorded), as
    ``prosipd --record`` refuses too; a write that fails (a full disk) raises one line and keeps what was
    written before it.
    """

    def __init__(self, path: str | Path, endpoint: str = "") -> None:
        self.path = Path(path)
        try:
            device = self.path.exists() and not self.path.is_file()  # /dev/null, a FIFO: written in place
            self._file = self.path.open("wb" if device else "xb")
        except FileExistsError:
            raise OutputPathError(self.path, _EXISTS) from None
        except OSError as exc:
            raise OutputPathError(self.path, f"cannot write capture ({exc.strerror or exc})") from None
        header = {
            "format": CAPTURE_FORMAT,
            "version": CAPTURE_VERSION,
            "endpoint": endpoint,
            "created": datetime.now(UTC).isoformat(timespec="seconds"),
        }
        self.poses = 0
        self._write(msgpack.packb(header))

    def _write(self, data: bytes) -> None:
        try:
            self._file.write(data)
        except OSError as exc:
            raise OutputPathError(self.path, f"cannot write capture ({exc.strerror or exc}); the {self.poses} "
                                             "poses before it are kept") from None

    def write(self, topic: str, payload: dict, recv_time: float | None = None) -> None:
        recv = time.time() if recv_time is None else recv_time
        self._write(msgpack.packb({"topic": topic, "recv": recv, "msg": payload}))
        self.poses += topic == "pose"

    def close(self) -> None:
        try:
            self._file.close()
        except OSError as exc:
            raise OutputPathError(self.path, f"cannot write capture ({exc.strerror or exc})") from None

    def __enter__(self) -> CaptureWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(slots=True)
class CapturedStream:
    """What a capture file holds: decoded poses (in arrival order, each with its `root_pos`), status dicts."""

    header: dict
    poses: list[PoseFrame] = field(default_factory=list)
    payloads: list[dict] = field(default_factory=list)  # the pose messages as the daemon sent them
    statuses: list[dict] = field(default_factory=list)
    skipped: list[SkippedRegion] = field(default_factory=list)  # damaged records, the intact ones after kept
    torn: TornTail | None = None  # an incomplete last record (a capture killed mid-write, a partial copy)
    size: int = 0  # file size in bytes

    def damage(self) -> str | None:
        """One line on what the reader had to skip, worded as for recordings; None when nothing was."""
        return damage_summary(self.skipped, self.torn, self.size)


def is_capture_file(path: str | Path) -> bool:
    """True when the file starts with a prosip pose-stream capture header."""
    try:
        with Path(path).open("rb") as fh:
            unpacker = msgpack.Unpacker(fh, raw=False, max_buffer_size=1 << 20)
            header = next(unpacker)
    except (OSError, StopIteration, ValueError, msgpack.UnpackException):
        return False
    return isinstance(header, dict) and header.get("format") == CAPTURE_FORMAT


def _unpacker(fh) -> msgpack.Unpacker:
    return msgpack.Unpacker(fh, raw=False, max_buffer_size=MAX_CAPTURE_RECORD_BYTES)


def _find(fh, pattern: bytes, pos: int) -> int:
    """The first offset >= pos where `pattern` starts in the file; -1 if none."""
    chunk = 1 << 20
    while True:
        fh.seek(pos)
        data = fh.read(chunk + len(pattern) - 1)
        k = data.find(pattern)
        if k >= 0:
            return pos + k
        if len(data) < chunk + len(pattern) - 1:
            return -1
        pos += chunk


def read_capture(path: str | Path) -> CapturedStream:
    """Read a capture file; InputFileError naming the file and the problem when it is not one.

    Damage is skipped as prosip.recording's reader skips it, so the intact poses before and after it stay
    usable: a record that does not decode (or is no pose or status record) starts a damaged region that
    ends where the next record starts (CAPTURE_RECORD_START), a pose message that fails its checks is
    skipped alone, and an incomplete last record is a torn tail; `CapturedStream.damage()` says what was
    lost. Only a file without one intact pose is an error.
    """
    path = Path(path)
    try:
        fh = path.open("rb")
    except OSError as exc:
        raise InputFileError(path, f"cannot read: {exc.strerror}") from None
    with fh:
        unpacker = _unpacker(fh)
        try:
            header = next(unpacker)
        except StopIteration:
            raise InputFileError(path, "empty file, not a pose-stream capture") from None
        except (ValueError, msgpack.UnpackException):
            raise InputFileError(path, "not a pose-stream capture (no msgpack header)") from None
        if not isinstance(header, dict) or header.get("format") != CAPTURE_FORMAT:
            raise InputFileError(path, f"not a pose-stream capture (header format is not {CAPTURE_FORMAT!r})")
        if header.get("version") != CAPTURE_VERSION:
            raise InputFileError(path, f"capture version {header.get('version')!r} is not supported")
        stream = CapturedStream(header=header, size=os.fstat(fh.fileno()).st_size)
        base, index = 0, 0  # base: the file offset the current unpacker started at
        while True:
            start = base + unpacker.tell()
            index += 1
            problem = None
            try:
                record = unpacker.unpack()
                if not isinstance(record, dict) or record.get("topic") not in ("pose", "status"):
                    problem = "no topic 'pose' or 'status'"
            except msgpack.OutOfData:
                if start >= stream.size:
                    break
                problem = f"incomplete ({stream.size - start} bytes)"
            except (ValueError, msgpack.UnpackException) as exc:
                problem = f"corrupt ({' '.join(str(exc).split())[:80] or type(exc).__name__})"
            if problem is None:
                try:
                    msg = record.get("msg")
                    if record["topic"] == "pose":
                        pose = decode_pose(msg)
                        stream.poses.append(pose)
                        stream.payloads.append(msg)
                    else:
                        stream.statuses.append(msg)
                except ContractError as exc:  # the framing is intact: skip exactly this record
                    stream.skipped.append(SkippedRegion(offset=start, length=base + unpacker.tell() - start,
                                                        problem=f"record {index}: {exc}"))
                continue
            resume = _find(fh, CAPTURE_RECORD_START, start + 1)
            if resume < 0:
                stream.torn = TornTail(offset=start, dropped_bytes=stream.size - start,
                                       problem=f"record {index} is {problem}")
                break
            stream.skipped.append(SkippedRegion(offset=start, length=resume - start,
                                                problem=f"record {index} is {problem}"))
            fh.seek(resume)
            base, unpacker = resume, _unpacker(fh)
    if not stream.poses:
        damage = stream.damage()
        raise InputFileError(path, "capture holds no pose messages" + (f" ({damage})" if damage else ""))
    return stream


def poses_to_clip(poses: list[PoseFrame], name: str = "capture", fps: float = FPS) -> MotionClip:
    """Poses (any order, possibly with dropped frames) -> a gap-free MotionClip on the `seq` grid.

    Frames missing between two received ones (a subscriber that fell behind) are filled by
    slerp per joint and linear translation (the poses' `root_pos`, when the stream had one); how many were
    filled is kept in `meta["filled"]`.
    Joint positions of received frames are kept in `meta["joints"]` (N, 24, 3; NaN where filled)
    so the exporter can recover the daemon's skeleton.
    """
    if not poses:
        raise ValueError("no poses to convert")
    by_seq: dict[int, tuple[PoseFrame, np.ndarray | None]] = {}
    for pose in poses:
        by_seq.setdefault(pose.seq, (pose, pose.root_pos))
    seqs = sorted(by_seq)
    jumps = np.diff(seqs)
    if jumps.size and jumps.max() > MAX_FILLED_RUN:
        k = int(np.argmax(jumps))
        raise ContractError(f"pose seq jumps from {seqs[k]} to {seqs[k + 1]}: more than {MAX_FILLED_RUN} frames "
                            "missing (not one daemon's stream, or a damaged seq)")
    first, last = seqs[0], seqs[-1]
    n = last - first + 1
    quats = np.zeros((n, NUM_JOINTS, 4))
    positions = np.zeros((n, 3))
    joints = np.full((n, NUM_JOINTS, 3), np.nan)
    stale = np.zeros((n, NUM_SENSORS), dtype=bool)
    have = np.zeros(n, dtype=bool)
    has_trans = any(tr is not None for _, tr in by_seq.values())
    for seq, (pose, tr) in by_seq.items():
        i = seq - first
        quats[i] = matrix_to_quat(pose.local_rot)
        joints[i] = pose.joints
        stale[i] = pose.stale
        positions[i] = tr if tr is not None else 0.0
        have[i] = True
    received = np.flatnonzero(have)
    for a, b in zip(received[:-1], received[1:], strict=True):
        for i in range(a + 1, b):
            w = (i - a) / (b - a)
            quats[i] = slerp(quats[a], quats[b], w)
            positions[i] = (1 - w) * positions[a] + w * positions[b]
            stale[i] = stale[a] | stale[b]
    return MotionClip(
        name=name,
        local_rot=quat_to_matrix(quats),
        trans=positions,
        fps=fps,
        source="posestream",
        meta={
            "filled": int(n - received.size),
            "first_seq": first,
            "has_trans": has_trans,
            "joints": joints,
            "stale": stale,
            "latency_ms": np.array([by_seq[s][0].latency_ms for s in seqs]),
        },
    )


def skeleton_from_joints(local_rot: np.ndarray, joints: np.ndarray) -> np.ndarray:
    """The daemon's rest skeleton from posed frames: offset_j = G_parentᵀ (p_j − p_parent).

    `local_rot` (N, 24, 3, 3) or (24, 3, 3) and root-relative `joints` (N, 24, 3) of the same frames;
    frames whose joints are NaN (filled gaps) are ignored; the median over frames is returned (24, 3)
    with row 0 zero. This is exact for a rigid skeleton, so exports use the body the daemon drew.
    """
    local_rot = np.asarray(local_rot, dtype=np.float64).reshape(-1, NUM_JOINTS, 3, 3)
    joints = np.asarray(joints, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    keep = ~np.isnan(joints).any(axis=(1, 2))
    if not keep.any():
        raise ValueError("no frame with joint positions to recover the skeleton from")
    glob = local_to_global(local_rot[keep])
    parents = np.asarray(PARENTS[1:])
    rel = joints[keep][:, 1:] - joints[keep][:, parents]
    offsets = np.zeros((NUM_JOINTS, 3))
    offsets[1:] = np.median(np.einsum("nkji,nkj->nki", glob[:, parents], rel), axis=0)
    return offsets


def rest_joints(offsets: np.ndarray) -> np.ndarray:
    """Joint positions (24, 3) in the zero pose, pelvis at the origin, from per-joint rest offsets."""
    rest = np.zeros((NUM_JOINTS, 3))
    for j in range(1, NUM_JOINTS):
        rest[j] = rest[PARENTS[j]] + offsets[j]
    return rest


def standing_pelvis_height(offsets: np.ndarray) -> float:
    """Pelvis height above the floor in the T-pose: the lowest rest joint (a foot) touches the floor."""
    return float(-rest_joints(offsets)[:, 1].min())


def capture_to_clip(path: str | Path) -> MotionClip:
    """Read a capture file straight into a MotionClip; what the reader skipped is in `meta["damage"]`."""
    stream = read_capture(path)
    try:
        clip = poses_to_clip(stream.poses, name=Path(path).stem)
    except ContractError as exc:
        raise InputFileError(path, str(exc)) from None
    clip.meta["damage"] = stream.damage()
    return clip


def capture(endpoint: str, path: str | Path, *, frames: int | None = None, duration_s: float | None = None,
            idle_timeout_s: float = 5.0, context: zmq.Context | None = None,
            curve: CurveKeys | None = None) -> int:
    """Subscribe and write everything received to `path` until `frames` poses, `duration_s`, or silence.

    Returns the number of poses written; `idle_timeout_s` without any message ends the capture
    (without error), so a capture of a replay ends by itself when the replay does. `path` must not exist
    (CaptureWriter) and is created only when the first pose arrives: a capture that gets nothing leaves
    no file behind; the status messages before that pose are kept and written first.
    """
    if Path(path).is_file() and is_capture_file(path):  # check_output_file would call it "not a pose-stream capture"
        raise OutputPathError(path, _EXISTS)
    check_output_file(path, "a pose-stream capture")  # before subscribing: a folder, a recording, no write access
    if Path(path).is_file():
        raise OutputPathError(path, _EXISTS)
    ctx = context or zmq.Context.instance()
    sock = open_subscriber(ctx, endpoint, curve, rcvhwm=100_000)  # a capture keeps bursts, not just 2 s
    poller = zmq.Poller()
    poller.register(sock, zmq.POLLIN)
    deadline = None if duration_s is None else time.monotonic() + duration_s
    writer: CaptureWriter | None = None
    early: list[tuple[dict, float]] = []  # status messages before the first pose
    try:
        while frames is None or (0 if writer is None else writer.poses) < frames:
            wait_s = idle_timeout_s if deadline is None else min(idle_timeout_s, deadline - time.monotonic())
            if wait_s <= 0 or not poller.poll(int(wait_s * 1000)):
                break
            message = split_message(sock.recv_multipart())
            if message is None:
                continue
            topic, payload = message
            if topic == "pose":
                try:
                    decode_pose(payload)
                except ContractError as exc:
                    log.warning("skipping a malformed pose message: %s", exc)
                    continue
                if writer is None:
                    writer = CaptureWriter(path, endpoint)
                    for status, recv in early:
                        writer.write("status", status, recv)
                writer.write(topic, payload)
            elif topic == "status":
                if writer is None:
                    early.append((payload, time.time()))
                else:
                    writer.write(topic, payload)
        return 0 if writer is None else writer.poses
    finally:
        sock.close()
        if writer is not None:
            writer.close()
