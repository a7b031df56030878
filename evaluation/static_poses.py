"""The static-pose check: still poses held for 3 s, through the same online protocol as any test motion.

A still body is where six IMUs say least (no acceleration, only orientations), and the calibration
T-pose is the first pose a user sees. Each pose here is built from the SMPL rest pose by a few joint
rotations (axes in the frame M: +x body-left, +y up, +z forward), held still, and turned into exact
virtual IMUs (no sensor noise: the check is of the model, not of the sensors). The report gives the
per-joint global angular error of each pose; "a still T-pose must come out as a T-pose".
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from prosip.rotations import axis_angle_to_matrix
from prosip.skeleton import FPS, JOINT_NAMES, NUM_JOINTS
from prosip.types import ImuSequence, MotionClip

HOLD_SECONDS = 3.0

_X, _Y, _Z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])


def _pose(**joints: tuple[np.ndarray, float]) -> np.ndarray:
    """Local rotations (24, 3, 3): identity except the named joints (axis, degrees)."""
    local = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3)).copy()
    for name, (axis, degrees) in joints.items():
        local[JOINT_NAMES.index(name)] = axis_angle_to_matrix(axis * np.radians(degrees))
    return local


def _arms(down_degrees: float) -> dict[str, tuple[np.ndarray, float]]:
    """Both arms lowered from the T-pose by the same angle (about the forward axis)."""
    return {"left_shoulder": (_Z, -down_degrees), "right_shoulder": (_Z, down_degrees)}


def _legs(hip: float, knee: float, ankle: float = 0.0) -> dict[str, tuple[np.ndarray, float]]:
    return {f"{side}_{joint}": (_X, angle) for side in ("left", "right")
            for joint, angle in (("hip", hip), ("knee", knee), ("ankle", ankle))}


#: name -> local pose. About +x: a positive angle tilts the pelvis or the spine forward and bends a knee,
#: a negative one flexes a hip (the thigh swings forward). Sitting: pelvis tilted back 10°, thighs level,
#: shins upright, arms resting. Squat: pelvis tilted forward 30°, thighs level, shins 30° forward of the
#: vertical, feet flat, the trunk leaning 45° and the arms reaching forward for balance.
STATIC_POSES: dict[str, np.ndarray] = {
    "T-pose": _pose(),
    "A-pose": _pose(**_arms(45.0)),
    "arms down": _pose(**_arms(80.0)),
    "sitting": _pose(pelvis=(_X, -10.0), **_legs(-80.0, 90.0), **_arms(75.0)),
    "squat": _pose(pelvis=(_X, 30.0), **_legs(-120.0, 120.0, -30.0), spine1=(_X, 15.0),
                   left_shoulder=(_Y, -90.0), right_shoulder=(_Y, 90.0)),
}


def static_pose_sequences(seconds: float = HOLD_SECONDS, names: Sequence[str] | None = None,
                          transition: float = 0.0) -> list[ImuSequence]:
    """Each static pose held `seconds`, with its exact virtual IMUs on the built-in body.

    `transition` > 0: the body first stands in the T-pose for 1 s and eases into the pose over `transition`
    seconds (the lowest foot kept on the floor), then holds it: a pose reached as a user reaches it, so that a
    model with a memory could know a pose its sensors cannot tell at rest (sitting). `HELD_FROM` in the
    sequence's meta says where the hold begins."""
    from prosip.motion.augment import tpose_height
    from prosip.motion.body import builtin_body
    from prosip.motion.imu import synthesize
    from prosip.rotations import matrix_to_quat, quat_to_matrix, slerp

    body, standing = builtin_body(), tpose_height()
    frames = max(2, int(round(seconds * FPS)))
    lead, ease = (int(round(FPS)), max(2, int(round(transition * FPS)))) if transition > 0 else (0, 0)
    out = []
    for name in names or STATIC_POSES:
        target = STATIC_POSES[name]
        rest = np.broadcast_to(np.eye(3), (NUM_JOINTS, 3, 3))
        weights = 0.5 - 0.5 * np.cos(np.pi * np.arange(ease) / max(ease - 1, 1))
        eased = [quat_to_matrix(slerp(matrix_to_quat(rest), matrix_to_quat(target), float(w))) for w in weights]
        local = np.concatenate([np.broadcast_to(rest, (lead, NUM_JOINTS, 3, 3)),
                                np.array(eased).reshape(-1, NUM_JOINTS, 3, 3),
                                np.broadcast_to(target, (frames, NUM_JOINTS, 3, 3))])
        _, joints = body.forward(local)
        lowest = joints[:, [7, 8, 10, 11], 1].min(axis=1)
        trans = np.zeros((len(local), 3))
        trans[:, 1] = standing - (lowest - lowest[0])  # the held pose of a cold start stands where the T-pose does
        prefix = "transition" if transition > 0 else "static"
        clip = MotionClip(name=f"{prefix}/{name}", local_rot=local, trans=trans, subject="static", source="static")
        seq = synthesize(clip, body, None)
        seq.meta["split"] = "static"
        seq.meta[HELD_FROM] = lead + ease
        out.append(seq)
    return out


#: Meta key of a static-pose sequence: the first frame of the hold.
HELD_FROM = "held_from"


@dataclass
class StaticPoseResult:
    pose: str
    joint_error_deg: np.ndarray  # (24,) mean over the held frames of each joint's global angular error

    @property
    def worst_joint(self) -> str:
        return JOINT_NAMES[int(np.argmax(self.joint_error_deg))]

    @property
    def max_error(self) -> float:
        return float(self.joint_error_deg.max())

    def error_of(self, *joints: str) -> float:
        return float(max(self.joint_error_deg[JOINT_NAMES.index(j)] for j in joints))


def render_static_poses(out: str = "docs/figures/static_poses.png") -> None:
    """Draw the five poses (front and side), the figure in docs/RESULTS.md."""
    from pathlib import Path

    from prosip.motion.augment import tpose_height
    from prosip.tools.render_clip import render

    local = np.stack(list(STATIC_POSES.values()))
    clip = MotionClip(name="static poses", local_rot=local, trans=np.tile([0.0, tpose_height(), 0.0], (len(local), 1)))
    render(clip, Path(out), frames=list(range(len(local))), title="the static-pose check: " + ", ".join(STATIC_POSES))


def main(argv: list[str] | None = None) -> int:
    """`python -m prosip.evaluation.static_poses`: draw the figure, or (--model) print a model's errors."""
    import argparse

    from prosip.cli import non_negative_float
    from prosip.errors import cli_entry

    parser = argparse.ArgumentParser(prog="python -m prosip.evaluation.static_poses", description=main.__doc__)
    parser.add_argument("--model", help="print this model's per-joint errors on the held poses instead of drawing")
    parser.add_argument("--transition", type=non_negative_float, default=0.0, metavar="SECONDS",
                        help="reach each pose from a standing T-pose over SECONDS instead of holding it cold")
    parser.add_argument("--out", default="docs/figures/static_poses.png", help="the figure (without --model)")

    @cli_entry("static_poses")
    def run(args: argparse.Namespace) -> int:
        if args.model is None:
            render_static_poses(args.out)
            return 0
        from prosip.evaluation.evaluate import load_model
        from prosip.evaluation.metrics import frame_errors
        from prosip.evaluation.protocol import predict_pose
        from prosip.motion.body import builtin_body

        model, body = load_model(args.model), builtin_body()
        how = f"reached over {args.transition:g} s from a standing T-pose" if args.transition else "held from the start"
        print(f"{args.model}: still poses {how}; global angular error per joint over the second half of the "
              f"{HOLD_SECONDS:g} s hold (deg)\n\n| pose | worst joint | next | mean of 24 |\n|---|---|---|---|")
        for seq in static_pose_sequences(transition=args.transition):
            angles = frame_errors(predict_pose(model, seq, "online"), seq.pose, body, fps=seq.fps,
                                  with_mesh=False).angle_deg
            held = angles[seq.meta[HELD_FROM] + int(HOLD_SECONDS * FPS) // 2:].mean(axis=0)
            worst = np.argsort(-held)[:2]
            print(f"| {seq.name.split('/')[1]} | {JOINT_NAMES[worst[0]]} {held[worst[0]]:.1f} | "
                  f"{JOINT_NAMES[worst[1]]} {held[worst[1]]:.1f} | {held.mean():.1f} |")
        return 0

    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
