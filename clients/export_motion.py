"""prosip-export-motion: a captured pose stream or a recorded session -> BVH and AMASS-style .npz.

Inputs
  * a pose-stream capture (``*.posestream``, written by ``prosip-export-motion --capture``): the
    poses the daemon published, gaps filled by slerp on the 60 Hz ``seq`` grid;
  * a recorded session (prosip.recording, raw sensor samples): run through the daemon's own pipeline
    offline (``prosip-replay --fast`` on a private socket), with ``--model`` (default: the daemon's)
    and the recording's own calibration (or ``--calibration``).

Outputs (by the suffix of each ``-o``)
  * ``.bvh``: the SMPL-24 skeleton (joint names as prosip.skeleton.JOINT_NAMES), 60 fps, root with
    6 channels, every joint with 3 rotation channels (``--order``, default ZYX), angles in degrees.
    Rest offsets are the daemon's own skeleton, recovered from the stream's joint positions (the
    built-in body for recordings), except that collars on the neck point are moved towards their
    shoulders (``bvh_skeleton``: no two joints coincide). All bone frames are aligned with the world
    in the rest pose (a T-pose, y up, facing +z), so each joint's BVH rotation *is* its SMPL local
    rotation (collars and shoulders: swung to the moved collar point, global orientations kept).
  * ``.npz``: the layout of an AMASS SMPL+H file, so AMASS loaders (TransPose/PIP's ``view(-1, 52, 3)``,
    smplx, prosip.motion.amass) read it as they read AMASS: ``poses`` (N, 156) axis-angle of the 52
    SMPL+H joints (body 0–21 from the stream; the hand joints 22–51 zero, except that SMPL's two hand
    joints go where AMASS loaders take them from, 22 and 37 — identity in prosip's output anyway),
    ``trans`` (N, 3), ``betas`` (16,), ``dmpls`` (N, 8) zero, ``gender``, ``mocap_framerate``, and
    ``surface_model_type`` "smplh". ``--npz-layout smpl`` writes the 72-wide SMPL layout instead
    (``poses`` (N, 72), ``betas`` (10,), no ``dmpls``; ``surface_model_type`` "smpl"). Like AMASS, in
    a z-up world (root rotation and translation multiplied by Aᵀ, A = [[1,0,0],[0,0,1],[0,−1,0]]).
    ``trans`` is the **pelvis joint position** (the convention of TransPose/PIP/articulate and of
    prosip.motion.amass), which the file states in ``trans_convention`` = "pelvis". smplx instead
    places the pelvis at ``J_0(β) + transl``: to pose an smplx body, pass
    ``transl = trans − J_0(β)``, J_0 the pelvis joint the SMPL(+H) model regresses for those betas.
"""

from __future__ import annotations

import argparse
import logging
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zmq

from prosip.cli import add_version_argument, positive_float, positive_int
from prosip.clients.posestream import (
    CAPTURE_SUFFIX,
    CaptureWriter,
    add_stream_arguments,
    capture,
    capture_to_clip,
    curve_from_args,
    is_capture_file,
    open_subscriber,
    skeleton_from_joints,
    split_message,
    standing_pelvis_height,
)
from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.outputs import atomic_output, check_output_file, write_text
from prosip.rotations import matrix_to_axis_angle, matrix_to_euler
from prosip.skeleton import FPS, JOINT_NAMES, NUM_JOINTS, PARENTS
from prosip.types import MotionClip

log = logging.getLogger("prosip-export-motion")

UNITS = {"m": 1.0, "cm": 100.0}
BVH_ORDERS = ("ZYX", "ZXY", "XYZ", "XZY", "YXZ", "YZX")
#: The output types by suffix, as error messages name them.
OUTPUT_KINDS = {".bvh": "a BVH file", ".npz": "a motion .npz"}
#: A replay stopped as hung after this long without a message (it sends a status every second at least) ...
REPLAY_IDLE_S = 60.0
#: ... or, before its first message, this long (start-up: imports, the model, the recording).
REPLAY_START_S = 120.0
#: .npz layouts: AMASS's SMPL+H files (the default) or plain SMPL.
NPZ_LAYOUTS = ("smplh", "smpl")
SMPLH_JOINTS = 52
SMPLH_LEFT_INDEX1, SMPLH_RIGHT_INDEX1 = 22, 37
#: AMASS's z-up world -> prosip's y-up frame M (prosip.motion.amass uses the same matrix).
AMASS_TO_Y_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
#: A collar sitting on the neck point (the built-in body: CMU skeletons have no separate collar point) is
#: exported this fraction of the way from the neck base to its shoulder, so that no two joints coincide
#: (retargeting tools find LeftShoulder/RightShoulder by position; SMPL's own collars sit ~45 % of the way).
COLLAR_FRACTION = 0.3
_NECK, _COLLARS, _SHOULDERS = 12, (13, 14), (16, 17)
#: End Sites of the leaf joints, as a fraction of the joint's own bone continued (head: straight up).
_END_SITE_FRACTION = 0.5
_HEAD_END = np.array([0.0, 0.18, 0.0])


def builtin_offsets() -> np.ndarray:
    """Rest offsets (24, 3) of prosip's built-in body (prosip.motion.body), pelvis row zero."""
    from prosip.motion.body import builtin_body

    return builtin_body().bone_offsets


def clip_offsets(clip: MotionClip) -> np.ndarray:
    """The skeleton to export with: the daemon's own (from the stream's joints) or the built-in body."""
    joints = clip.meta.get("joints")
    if joints is not None and not np.isnan(joints).all():
        return skeleton_from_joints(clip.local_rot, joints)
    return builtin_offsets()


def pelvis_path(clip: MotionClip, offsets: np.ndarray) -> np.ndarray:
    """Pelvis positions (N, 3) in M: the daemon's translation, else standing still at pelvis height."""
    if clip.meta.get("has_trans", True) and np.any(clip.trans):
        return np.asarray(clip.trans, dtype=np.float64)
    path = np.zeros((len(clip), 3))
    path[:, 1] = standing_pelvis_height(offsets)
    return path + clip.trans


# --- BVH -----------------------------------------------------------------------------------------


def _children(joint: int) -> list[int]:
    return [j for j in range(NUM_JOINTS) if PARENTS[j] == joint]


def bvh_joint_order() -> list[int]:
    """SMPL joints in the depth-first order a BVH hierarchy (and each MOTION line) lists them."""
    order: list[int] = []

    def visit(j: int) -> None:
        order.append(j)
        for c in _children(j):
            visit(c)

    visit(0)
    return order


def bvh_skeleton(local_rot: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The rest offsets (24, 3) and local rotations (N, 24, 3, 3) the BVH gets.

    As given, except a collar on the neck point: it moves COLLAR_FRACTION of the way to its shoulder,
    and its rotation swings (minimally) so that the shoulder stays where the stream had it; the
    shoulder's local rotation absorbs the swing, so the arm's global orientations are unchanged. The
    shoulder keeps its position up to the change of the collar bone's length under that swing:
    COLLAR_FRACTION/(2(1−COLLAR_FRACTION)) · |collar→shoulder| · θ² for a collar turned by θ (about
    1.3 mm at 10°, 5 mm at 20° for the built-in body). Every other joint is exact.
    """
    from prosip.motion.retarget import minimal_rotations

    offsets = np.array(offsets, dtype=np.float64, copy=True)
    local = np.array(local_rot, dtype=np.float64, copy=True)
    for collar, shoulder in zip(_COLLARS, _SHOULDERS, strict=True):
        if np.linalg.norm(offsets[collar] - offsets[_NECK]) > 1e-4:
            continue  # a body with collars of its own: keep them
        shift = COLLAR_FRACTION * offsets[shoulder]
        bone = offsets[shoulder] - shift
        turned = local[:, collar]
        target = turned @ offsets[shoulder] - shift  # the stream's shoulder, seen from the moved collar point
        swung = minimal_rotations(turned @ bone, target) @ turned
        local[:, shoulder] = np.swapaxes(swung, -1, -2) @ turned @ local[:, shoulder]
        local[:, collar] = swung
        offsets[collar] = offsets[collar] + shift
        offsets[shoulder] = bone
    return offsets, local


def write_bvh(clip: MotionClip, path: str | Path, offsets: np.ndarray, units: str = "m",
              order: str = "ZYX") -> None:
    """Write `clip` as a BVH of the SMPL-24 skeleton with the given rest offsets (metres, M)."""
    if units not in UNITS:
        raise ProsipError(f"unknown BVH units {units!r} (expected {', '.join(UNITS)})")
    if order.upper() not in BVH_ORDERS:
        raise ProsipError(f"BVH channel order {order!r} must be one of {', '.join(BVH_ORDERS)}")
    order = order.upper()
    scale = UNITS[units]
    root = pelvis_path(clip, offsets) * scale
    offsets, local_rot = bvh_skeleton(clip.local_rot, offsets)
    rot_channels = " ".join(f"{axis}rotation" for axis in order)
    lines = ["HIERARCHY"]

    def fmt(v: np.ndarray) -> str:
        return " ".join(f"{x:.6f}" for x in np.round(v, 6) + 0.0)  # + 0.0: no "-0.000000"

    def emit(j: int, depth: int) -> None:
        pad = "\t" * depth
        if j == 0:
            lines.append(f"ROOT {JOINT_NAMES[0]}")
            lines.append("{")
            lines.append(f"\tOFFSET {fmt(np.zeros(3))}")
            lines.append(f"\tCHANNELS 6 Xposition Yposition Zposition {rot_channels}")
        else:
            lines.append(f"{pad}JOINT {JOINT_NAMES[j]}")
            lines.append(f"{pad}{{")
            lines.append(f"{pad}\tOFFSET {fmt(offsets[j] * scale)}")
            lines.append(f"{pad}\tCHANNELS 3 {rot_channels}")
        kids = _children(j)
        for c in kids:
            emit(c, depth + 1)
        if not kids:
            end = _HEAD_END if JOINT_NAMES[j] == "head" else offsets[j] * _END_SITE_FRACTION
            lines.append(f"{pad}\tEnd Site")
            lines.append(f"{pad}\t{{")
            lines.append(f"{pad}\t\tOFFSET {fmt(end * scale)}")
            lines.append(f"{pad}\t}}")
        lines.append(f"{pad}}}")

    emit(0, 0)
    joint_order = bvh_joint_order()
    euler = np.degrees(matrix_to_euler(local_rot[:, joint_order], order))  # (N, 24, 3)
    lines += ["MOTION", f"Frames: {len(clip)}", f"Frame Time: {1.0 / clip.fps:.9f}"]
    for i in range(len(clip)):
        lines.append(fmt(root[i]) + " " + fmt(euler[i].ravel()))
    write_text(path, "\n".join(lines) + "\n", OUTPUT_KINDS[".bvh"])


# --- AMASS-style npz -------------------------------------------------------------------------------


def write_amass_npz(clip: MotionClip, path: str | Path, offsets: np.ndarray, gender: str = "neutral",
                    layout: str = "smplh") -> None:
    """Write `clip` as an AMASS .npz: SMPL+H layout (156-wide poses, the default) or SMPL (72), z-up world."""
    if layout not in NPZ_LAYOUTS:
        raise ProsipError(f"unknown .npz layout {layout!r} (expected {', '.join(NPZ_LAYOUTS)})")
    local = np.array(clip.local_rot, dtype=np.float64, copy=True)
    local[:, 0] = AMASS_TO_Y_UP.T @ local[:, 0]
    smpl = matrix_to_axis_angle(local)  # (N, 24, 3)
    trans = pelvis_path(clip, offsets) @ AMASS_TO_Y_UP  # row-vector form of Aᵀ·t
    n = len(clip)
    arrays: dict[str, np.ndarray] = {}
    if layout == "smplh":
        poses = np.zeros((n, SMPLH_JOINTS, 3))
        poses[:, :SMPLH_LEFT_INDEX1] = smpl[:, :SMPLH_LEFT_INDEX1]  # body joints 0-21
        poses[:, SMPLH_LEFT_INDEX1] = smpl[:, 22]  # SMPL left_hand  <- SMPL+H left_index1 (AMASS loaders)
        poses[:, SMPLH_RIGHT_INDEX1] = smpl[:, 23]  # SMPL right_hand <- SMPL+H right_index1
        poses = poses.reshape(n, SMPLH_JOINTS * 3)
        betas = np.zeros(16)
        arrays["dmpls"] = np.zeros((n, 8))
    else:
        poses = smpl.reshape(n, NUM_JOINTS * 3)
        betas = np.zeros(10)
    if clip.betas is not None:
        given = np.asarray(clip.betas, dtype=np.float64).ravel()[: betas.size]
        betas[: given.size] = given
    with atomic_output(path, OUTPUT_KINDS[".npz"]) as tmp, tmp.open("wb") as fh:
        np.savez(fh, poses=poses, trans=trans, betas=betas, mocap_framerate=np.float64(clip.fps),
                 gender=np.str_(gender), surface_model_type=np.str_(layout),
                 trans_convention=np.str_("pelvis"), **arrays)


# --- inputs ----------------------------------------------------------------------------------------


def load_input(path: Path, model: Path | None = None, calibration: Path | None = None,
               translation: Path | None = None) -> MotionClip:
    """A capture or a recording as a MotionClip on the 60 Hz grid."""
    if not path.is_file():
        raise InputFileError(path, "no such file")
    if is_capture_file(path):
        return capture_to_clip(path)
    return recording_to_clip(path, model, calibration, translation=translation)


def is_recording_file(path: Path) -> bool:
    """True when the file starts with prosip's recording magic (prosip.recording)."""
    from prosip.recording import MAGIC

    try:
        with path.open("rb") as fh:
            return fh.read(len(MAGIC)) == MAGIC
    except OSError:
        return False


def recording_to_clip(path: Path, model: Path | None, calibration: Path | None,
                      idle_timeout_s: float = REPLAY_IDLE_S, translation: Path | None = None,
                      start_timeout_s: float = REPLAY_START_S) -> MotionClip:
    """Run a raw recording through the daemon's own pipeline, as fast as it goes, and collect the poses.

    This is `prosip-replay --fast` publishing on a private ipc:// socket that only this process
    subscribes to (the daemon waits for the subscriber and holds every message: no frame is lost),
    so the poses are exactly those the live daemon would have produced from the same samples.
    Only silence is limited, not the whole replay (an hour of recording replays in ~20 minutes): a replay
    that sends nothing for `idle_timeout_s` (`start_timeout_s` before its first message) is stopped.
    """
    if not is_recording_file(path):
        raise InputFileError(path, "neither a pose-stream capture nor a prosip recording")
    from prosip.recording import damage_summary, read_recording

    recording = read_recording(path)  # a damaged file fails here, with its name, before the daemon starts
    with tempfile.TemporaryDirectory(prefix="prosip-export-") as tmp:
        endpoint = f"ipc://{tmp}/poses"
        capture_path = Path(tmp) / "poses.posestream"
        command = [sys.executable, "-c", "from prosip.daemon.main import replay_main; raise SystemExit(replay_main())",
                   str(path), "--fast", "--endpoint", endpoint, "--wait-subscriber", "30",
                   "--sndhwm", "10000000", "--log-level", "warning"]
        if model is not None:
            command += ["--model", str(model)]
        if calibration is not None:
            command += ["--calibration", str(calibration)]
        if translation is not None:  # the translation stage (default: the packaged one with the packaged model)
            command += ["--translation-model", str(translation)]
        ctx = zmq.Context.instance()
        sock = open_subscriber(ctx, endpoint, rcvhwm=0)
        daemon = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
        try:
            count = _drain(path, sock, daemon, capture_path, idle_timeout_s, start_timeout_s)
        finally:
            sock.close()
            if daemon.poll() is None:
                daemon.kill()
            _, err = daemon.communicate()
        if daemon.returncode != 0:
            lines = [line for line in (err or "").splitlines() if line.strip()]
            raise ProsipError(f"{path}: replay failed: {lines[-1] if lines else f'exit {daemon.returncode}'}")
        if count == 0:
            raise InputFileError(path, "the replay produced no pose (too short for calibration and one window?)")
        clip = capture_to_clip(capture_path)
    clip.name = path.stem
    clip.source = f"recording:{path.name}"
    clip.meta["damage"] = damage_summary(recording.skipped, recording.torn, recording.size)
    return clip


def _drain(recording: Path, sock: zmq.Socket, daemon: subprocess.Popen, capture_path: Path, idle_timeout_s: float,
           start_timeout_s: float) -> int:
    """Write the replay's messages to a capture until the daemon has exited and the socket is empty.

    A working replay sends a status every second at least, so silence (not the total time) means it hung.
    """
    with CaptureWriter(capture_path, "replay") as writer:
        heard, limit, started = time.monotonic(), start_timeout_s, False
        while True:
            exited = daemon.poll() is not None
            if sock.poll(200 if not exited else 100):
                heard, limit, started = time.monotonic(), idle_timeout_s, True
                message = split_message(sock.recv_multipart())
                if message is not None and message[0] in ("pose", "status"):
                    writer.write(*message)
            elif exited:
                return writer.poses
            elif time.monotonic() - heard > limit:
                when = "after its last message" if started else "after it started"
                raise ProsipError(f"{recording}: the replay sent nothing for {limit:g} s {when}; stopped")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prosip-export-motion", description=__doc__.splitlines()[0])
    add_version_argument(parser)
    parser.add_argument("input", type=Path, nargs="?",
                        help="a pose-stream capture (.posestream) or a recorded session")
    parser.add_argument("-o", "--output", type=Path, action="append", default=[],
                        help="output file, .bvh or .npz (repeat for both)")
    parser.add_argument("--model", type=Path, help="ONNX model for recordings (default: the daemon's)")
    parser.add_argument("--calibration", type=Path, help="calibration for recordings (default: the recording's)")
    parser.add_argument("--translation-model", type=Path,
                        help="translation model for recordings (default: the daemon's; root translation in the export)")
    parser.add_argument("--units", choices=sorted(UNITS), default="m", help="BVH length unit (default m)")
    parser.add_argument("--order", type=str.upper, choices=BVH_ORDERS, default="ZYX",
                        help="BVH rotation channel order, any case (default ZYX)")
    parser.add_argument("--gender", choices=("female", "male", "neutral"), default="neutral",
                        help="gender field of the .npz (the SMPL body models'; default neutral)")
    parser.add_argument("--npz-layout", choices=NPZ_LAYOUTS, default="smplh",
                        help="smplh: AMASS's SMPL+H layout, poses (N, 156), hands zero (default); "
                             "smpl: poses (N, 72)")
    grab = parser.add_argument_group("capturing the live stream")
    grab.add_argument("--capture", type=Path, metavar="FILE",
                      help=f"subscribe to the daemon and write its pose stream to FILE ({CAPTURE_SUFFIX})")
    add_stream_arguments(grab)
    grab.add_argument("--frames", type=positive_int, help="stop the capture after this many poses")
    grab.add_argument("--duration", type=positive_float, help="stop the capture after this many seconds")
    grab.add_argument("--idle-timeout", type=positive_float, default=5.0,
                      help="stop after this many silent seconds (default 5)")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


@cli_entry("prosip-export-motion")
def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(message)s")
    if args.capture is not None and args.input is not None:
        raise ProsipError("give either --capture FILE or an INPUT to export, not both")
    for out in args.output:  # before the capture or the replay, not after them
        if out.suffix.lower() not in OUTPUT_KINDS:
            raise ProsipError(f"{out}: unknown output type {out.suffix or '(none)'!r} (expected .bvh or .npz)")
        check_output_file(out, OUTPUT_KINDS[out.suffix.lower()])
    if args.capture is not None:
        count = capture(args.endpoint, args.capture, frames=args.frames, duration_s=args.duration,
                        idle_timeout_s=args.idle_timeout, curve=curve_from_args(args))
        if count == 0:
            raise ProsipError(f"no pose arrived from {args.endpoint} within {args.idle_timeout:g} s "
                              "(is prosipd running?)")
        print(f"captured {count} poses to {args.capture}")
        if not args.output:
            return 0
        args.input = args.capture
    if args.input is None:
        raise ProsipError("nothing to export: give INPUT (or --capture FILE)")
    if not args.output:
        raise ProsipError("give at least one output with -o FILE.bvh or -o FILE.npz")
    clip = load_input(args.input, args.model, args.calibration, args.translation_model)
    if abs(clip.fps - FPS) > 1e-6:
        raise ProsipError(f"{args.input}: {clip.fps:g} fps, the exporter expects prosip's {FPS} fps")
    offsets = clip_offsets(clip)
    for out in args.output:
        if out.suffix.lower() == ".bvh":
            write_bvh(clip, out, offsets, units=args.units, order=args.order)
        else:
            write_amass_npz(clip, out, offsets, gender=args.gender, layout=args.npz_layout)
        print(f"wrote {out} ({len(clip)} frames, {clip.fps:g} fps)")
    damage = clip.meta.get("damage")
    if damage:  # as prosip-replay reports it: a damaged input must not pass for a complete one
        log.warning("%s: exported the intact part; %s", args.input, damage)
    filled = clip.meta.get("filled", 0)
    if filled:
        log.info("%d dropped frames were filled by interpolation", filled)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
