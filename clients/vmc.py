"""prosip-vmc: the daemon's pose stream as VMC protocol (OSC over UDP) for VTuber and Unity tools.

Receivers such as EVMC4U, VSeeFace or VirtualMotionCapture apply each ``/VMC/Ext/Bone/Pos`` as the
local rotation of a Unity humanoid bone. That matches SMPL's convention for a normalized avatar
(VRM): in the T-pose every bone frame is the world frame and every local rotation is identity.

Frame change, M (prosip, right-handed: x = body left, y up, z = body front) -> Unity (left-handed:
x = right, y up, z = forward, the avatar facing +z): the two frames share y and z and differ in the
sign of x, so a position maps to (−x, y, z) and a rotation R to S·R·S with S = diag(−1, 1, 1), which
for a quaternion (w, x, y, z) is (w, x, −y, −z); Unity's wire order is (x, y, z, w). Bone positions
are the rest offsets of the daemon's skeleton (recovered from the stream's joints) in Unity axes;
``/VMC/Ext/Root/Pos`` carries the horizontal position of the daemon's translation stage (the body walks
over the floor) and Hips the pelvis height above it; without a translation the root stays at the origin and
Hips at the standing height.

Every frame is ``/VMC/Ext/Root/Pos``, one ``/VMC/Ext/Bone/Pos`` per mapped bone, ``/VMC/Ext/OK`` (loaded,
calibration state, calibration mode, tracking state) and ``/VMC/Ext/T``, in that order, packed into as few
OSC bundles as keep every UDP datagram within MAX_DATAGRAM_BYTES (all in one would be 1,844 bytes, over a
1,500-byte Ethernet MTU once IP/UDP headers are added, so it would be fragmented or dropped on a real
network); VMC senders split a frame into several bundles the same way, and receivers apply each message
as it comes.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import socket
import time

import numpy as np
import zmq
from pythonosc.osc_bundle_builder import IMMEDIATELY, OscBundleBuilder
from pythonosc.osc_message_builder import OscMessageBuilder
from pythonosc.udp_client import UDPClient

from prosip.cli import add_version_argument, positive_float, positive_int
from prosip.clients.posestream import (
    CurveKeys,
    add_stream_arguments,
    curve_from_args,
    decode_pose,
    iter_messages,
    open_subscriber,
    skeleton_from_joints,
    standing_pelvis_height,
)
from prosip.errors import ContractError, ProsipError, cli_entry
from prosip.rotations import matrix_to_quat
from prosip.skeleton import JOINT_NAMES
from prosip.types import PoseFrame

log = logging.getLogger("prosip-vmc")

DEFAULT_TARGET = "127.0.0.1:39539"
#: Largest datagram sent: below a 1,500-byte Ethernet MTU with room for IPv4/IPv6 + UDP headers and tunnels.
MAX_DATAGRAM_BYTES = 1400
_BUNDLE_HEADER_BYTES = 16  # "#bundle\0" + 8-byte time tag; each element adds a 4-byte size

#: SMPL joint -> Unity HumanBodyBones name. SMPL's hand joints (22, 23: the finger bases) have no
#: humanoid bone of their own and are identity in prosip's output, so they are not sent.
UNITY_BONES: dict[str, str] = {
    "pelvis": "Hips", "left_hip": "LeftUpperLeg", "right_hip": "RightUpperLeg", "spine1": "Spine",
    "left_knee": "LeftLowerLeg", "right_knee": "RightLowerLeg", "spine2": "Chest",
    "left_ankle": "LeftFoot", "right_ankle": "RightFoot", "spine3": "UpperChest",
    "left_foot": "LeftToes", "right_foot": "RightToes", "neck": "Neck", "left_collar": "LeftShoulder",
    "right_collar": "RightShoulder", "head": "Head", "left_shoulder": "LeftUpperArm",
    "right_shoulder": "RightUpperArm", "left_elbow": "LeftLowerArm", "right_elbow": "RightLowerArm",
    "left_wrist": "LeftHand", "right_wrist": "RightHand",
}  # fmt: skip
_BONE_JOINTS = [(JOINT_NAMES.index(smpl), unity) for smpl, unity in UNITY_BONES.items()]


def to_unity_position(p: np.ndarray) -> np.ndarray:
    """Position(s) (..., 3) in M -> Unity axes."""
    return np.asarray(p, dtype=np.float64) * np.array([-1.0, 1.0, 1.0])


def to_unity_quaternion(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) in M -> Unity quaternions (..., 4) in Unity's order (x, y, z, w)."""
    w, x, y, z = np.moveaxis(matrix_to_quat(rot), -1, 0)
    return np.stack([x, -y, -z, w], axis=-1)


def parse_target(text: str) -> tuple[str, int]:
    """"host:port" (or "[v6]:port") -> (host, port); ProsipError with the bad part otherwise."""
    host, sep, port_text = text.rpartition(":")
    if not sep or not host:
        raise ProsipError(f"--target {text!r}: expected HOST:PORT, e.g. {DEFAULT_TARGET}")
    host = host.strip("[]")
    try:
        port = int(port_text)
    except ValueError:
        raise ProsipError(f"--target {text!r}: port {port_text!r} is not a number") from None
    if not 0 < port < 65536:
        raise ProsipError(f"--target {text!r}: port {port} is out of range")
    return host, port


class VmcSender:
    """Turns PoseFrames into VMC bundles and sends them to one receiver over UDP."""

    def __init__(self, host: str, port: int) -> None:
        try:
            family = socket.AF_INET6 if ipaddress.ip_address(host).version == 6 else socket.AF_INET
        except ValueError:
            family = 0  # a host name: let python-osc resolve it
        try:
            self._client = UDPClient(host, port, family=family)
        except OSError as exc:
            raise ProsipError(f"cannot send VMC to {host}:{port}: {exc.strerror or exc}") from None
        self._offsets: np.ndarray | None = None
        self._pelvis_height = 0.0
        self.started = time.monotonic()
        self.sent = 0

    def bundles(self, frame: PoseFrame, trans: np.ndarray | None = None) -> list:
        """The OSC bundles for one frame (built, not sent), each datagram at most MAX_DATAGRAM_BYTES."""
        if self._offsets is None:
            self._offsets = skeleton_from_joints(frame.local_rot, frame.joints)
            self._pelvis_height = standing_pelvis_height(self._offsets)
        # With a translation (the daemon's translation stage) the avatar's root walks over the floor
        # (x, 0, z) and Hips keeps the pelvis height above it; without one the root stays at the origin.
        hips = np.array([0.0, self._pelvis_height, 0.0]) if trans is None else np.asarray(trans, float)
        root = np.zeros(3) if trans is None else np.array([hips[0], 0.0, hips[2]])
        positions = to_unity_position(self._offsets)
        positions[0] = to_unity_position(hips - root)
        quats = to_unity_quaternion(frame.local_rot)
        messages = [_message("/VMC/Ext/Root/Pos", "root", *to_unity_position(root), 0.0, 0.0, 0.0, 1.0)]
        for joint, unity_name in _BONE_JOINTS:
            messages.append(_message("/VMC/Ext/Bone/Pos", unity_name, *positions[joint], *quats[joint]))
        tracking = 0 if bool(np.any(frame.stale)) else 1
        messages.append(_message("/VMC/Ext/OK", 1, 3, 0, tracking))
        messages.append(_message("/VMC/Ext/T", float(time.monotonic() - self.started)))
        return pack_bundles(messages)

    def send(self, frame: PoseFrame, trans: np.ndarray | None = None) -> None:
        try:
            for bundle in self.bundles(frame, trans):
                self._client.send(bundle)
        except OSError as exc:  # e.g. ICMP port unreachable bounced back: the receiver is not up yet
            log.debug("VMC send failed: %s", exc)
            return
        self.sent += 1


def pack_bundles(messages: list, limit: int = MAX_DATAGRAM_BYTES) -> list:
    """Messages, in order, into consecutive bundles of at most `limit` bytes each (one message never splits)."""
    bundles, builder, size = [], None, 0
    for message in messages:
        grow = 4 + message.size
        if builder is not None and size + grow > limit:
            bundles.append(builder.build())
            builder = None
        if builder is None:
            builder, size = OscBundleBuilder(IMMEDIATELY), _BUNDLE_HEADER_BYTES
        builder.add_content(message)
        size += grow
    if builder is not None:
        bundles.append(builder.build())
    return bundles


def _message(address: str, *args):
    builder = OscMessageBuilder(address=address)
    for arg in args:
        if isinstance(arg, str):
            builder.add_arg(arg, OscMessageBuilder.ARG_TYPE_STRING)
        elif isinstance(arg, int | np.integer):
            builder.add_arg(int(arg), OscMessageBuilder.ARG_TYPE_INT)
        else:
            builder.add_arg(float(arg), OscMessageBuilder.ARG_TYPE_FLOAT)
    return builder.build()


def relay(endpoint: str, sender: VmcSender, max_frames: int | None = None, idle_timeout_s: float | None = None,
          context: zmq.Context | None = None, curve: CurveKeys | None = None) -> int:
    """Forward poses from the daemon to the VMC receiver; returns how many frames were sent."""
    sock = open_subscriber(context or zmq.Context.instance(), endpoint, curve)
    rejected = 0
    try:
        for topic, payload in iter_messages(sock, timeout_s=idle_timeout_s):
            if topic != "pose":
                continue
            try:
                frame = decode_pose(payload)  # the pelvis translation, if any, is frame.root_pos
            except ContractError as exc:
                rejected += 1
                if rejected in (1, 10, 100) or rejected % 1000 == 0:
                    log.warning("dropping a malformed pose message (%d so far): %s", rejected, exc)
                continue
            sender.send(frame, frame.root_pos)
            if max_frames is not None and sender.sent >= max_frames:
                break
    finally:
        sock.close()
    return sender.sent


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prosip-vmc", description=__doc__.splitlines()[0])
    add_version_argument(parser)
    add_stream_arguments(parser)
    parser.add_argument("--target", default=DEFAULT_TARGET, help="VMC receiver HOST:PORT (UDP)")
    parser.add_argument("--frames", type=positive_int, default=None, help="stop after this many frames (default: run)")
    parser.add_argument("--idle-timeout", type=positive_float, default=None, metavar="S",
                        help="stop after S seconds without a pose (default: wait for the daemon forever)")
    parser.add_argument("-v", "--verbose", action="store_true")
    return parser


@cli_entry("prosip-vmc")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(name)s: %(message)s")
    host, port = parse_target(args.target)
    curve = curve_from_args(args)
    sender = VmcSender(host, port)
    log.info("relaying %s -> VMC %s:%d", args.endpoint, host, port)
    sent = relay(args.endpoint, sender, max_frames=args.frames, idle_timeout_s=args.idle_timeout,
                 curve=curve)
    if sent == 0 and args.idle_timeout is not None:  # as prosip-export-motion: a script must see the failure
        raise ProsipError(f"no pose arrived from {args.endpoint} within {args.idle_timeout:g} s (is prosipd running?)")
    log.info("sent %d frames", sent)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
