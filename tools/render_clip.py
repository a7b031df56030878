"""prosip-render: draw a motion clip's SMPL-24 skeleton from the front and the side, a few frames, as PNG.

The visual proof that an importer got the rest pose, the facing direction and left/right right:
the front view looks at the body from +z (so the body's left, +x, is on the viewer's right), the
side view looks from the body's right (forward, +z, to the right). Left limbs are blue, right limbs
red, the spine black; a short grey stick from the head shows where the head's +z (the face) points,
the line at y = 0 is the floor.

    prosip-render ../shared/data/cmu/05/05_01.bvh -o walk.png --frames 0 30 60 90
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prosip.cli import add_version_argument, positive_float
from prosip.errors import ProsipError, cli_entry
from prosip.outputs import check_figure_file, save_figure
from prosip.skeleton import JOINT_NAMES, PARENTS
from prosip.types import MotionClip

_LEFT = "#1f5fd6"
_RIGHT = "#d62728"
_MID = "#222222"


def joint_positions(clip: MotionClip) -> tuple[np.ndarray, np.ndarray]:
    """Global rotations (N, 24, 3, 3) and joint positions (N, 24, 3) on the built-in body."""
    from prosip.motion.body import builtin_body

    return builtin_body().forward(clip.local_rot, clip.trans)


def _colour(joint: int) -> str:
    name = JOINT_NAMES[joint]
    return _LEFT if name.startswith("left_") else _RIGHT if name.startswith("right_") else _MID


@dataclass
class SourceSkeletonView:
    """The file's own skeleton, as its rig draws it (metres, turned to face +z like the retarget)."""

    positions: np.ndarray  # (F, J, 3) joint positions at the source frame rate
    parents: np.ndarray  # (J,)
    fps: float
    rig: str


def source_view(path: Path, rig: str | None = None, skeleton: Path | None = None) -> SourceSkeletonView:
    from prosip.motion.load import read_source
    from prosip.motion.retarget import facing_rotation, rebase

    motion, rig_map, unit, row = read_source(path, rig=rig, skeleton=skeleton)
    names = [n.lower() for n in motion.skeleton.names]
    rest = (rebase(motion, rig_map.reference_pose) if rig_map.reference_pose else motion).skeleton.rest_positions()
    hips = [names.index(rig_map.joints[JOINT_NAMES.index(f"{s}_hip")].location.lower()) for s in ("left", "right")]
    facing = facing_rotation(rest[hips[0]] - rest[hips[1]])
    positions = motion.global_positions() * unit @ facing.T
    positions[..., 1] -= np.percentile(positions[..., 1].min(axis=1), 5)  # feet on the floor
    fps = float(row["fps"]) if row else motion.fps
    return SourceSkeletonView(positions, motion.skeleton.parents, fps, rig_map.name)


def render(clip: MotionClip, out: Path, frames: list[int] | None = None, title: str | None = None,
           source: SourceSkeletonView | None = None) -> Path:
    """Write the front/side PNG for the given frame indices (default: four spread over the clip).

    With `source`, a first row draws the file's own skeleton at the same instants (front view), so a
    reader can compare the rig with its SMPL-24 retarget below it.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(clip)
    if frames is None:
        frames = sorted({int(round(k)) for k in np.linspace(0, n - 1, 4)})
    bad = [f for f in frames if not 0 <= f < n]
    if bad:
        raise ProsipError(f"frame {bad[0]} is outside the clip ({n} frames)")
    glob, pos = joint_positions(clip)
    face = pos[:, 15] + glob[:, 15] @ np.array([0.0, 0.0, 0.12])
    top = 1 if source is not None else 0
    fig, axes = plt.subplots(2 + top, len(frames), figsize=(2.3 * len(frames), 2.7 * (2 + top)), squeeze=False)
    for col, f in enumerate(frames):
        if source is not None:
            ax = axes[0, col]
            k = min(len(source.positions) - 1, int(round(f * source.fps / clip.fps)))
            p = source.positions[k]
            centre_src = p[0]
            for j, parent in enumerate(source.parents):
                if parent >= 0:
                    ax.plot([p[parent, 0] - centre_src[0], p[j, 0] - centre_src[0]], [p[parent, 1], p[j, 1]],
                            color="#2a9d8f", lw=2.0, solid_capstyle="round")
            ax.plot(p[:, 0] - centre_src[0], p[:, 1], "o", color="#555555", ms=2.0)
            ax.axhline(0.0, color="#999999", lw=1)
            ax.set_xlim(-1.0, 1.0)
            ax.set_ylim(-0.1, 2.0)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            ax.set_xlabel(f"the file's {source.rig} rig, front", fontsize=7)
            ax.set_title(f"frame {f}  t={f / clip.fps:.2f}s", fontsize=8)
        centre = pos[f, 0]
        for row, (h_axis, label) in enumerate(((0, "SMPL-24 front: x (body left) →"), (2, "side: z (forward) →"))):
            row += top
            ax = axes[row, col]
            for j in range(1, len(PARENTS)):
                p = PARENTS[j]
                ax.plot([pos[f, p, h_axis] - centre[h_axis], pos[f, j, h_axis] - centre[h_axis]],
                        [pos[f, p, 1], pos[f, j, 1]], color=_colour(j), lw=2.2, solid_capstyle="round")
            ax.plot(pos[f, :, h_axis] - centre[h_axis], pos[f, :, 1], "o", color="#555555", ms=2.2)
            ax.plot([pos[f, 15, h_axis] - centre[h_axis], face[f, h_axis] - centre[h_axis]],
                    [pos[f, 15, 1], face[f, 1]], color="#888888", lw=3)
            ax.axhline(0.0, color="#999999", lw=1)
            ax.set_xlim(-1.0, 1.0)
            ax.set_ylim(-0.1, 2.0)
            ax.set_aspect("equal")
            ax.tick_params(labelsize=6)
            ax.set_xlabel(label, fontsize=7)
            if row == 0:
                ax.set_title(f"frame {f}  t={f / clip.fps:.2f}s", fontsize=8)
    fig.suptitle(title or f"{clip.name}  ({clip.source}, {n} frames @ {clip.fps:g} Hz)", fontsize=9)
    fig.tight_layout()
    try:
        return save_figure(fig, out, "a picture", dpi=72)
    finally:
        plt.close(fig)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prosip-render", description=__doc__.split("\n\n")[0])
    add_version_argument(parser)
    parser.add_argument("clip", type=Path, help="motion file (.bvh or .amc)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="PNG to write")
    parser.add_argument("--frames", type=int, nargs="+", help="frame indices at 60 Hz (default: four spread out)")
    parser.add_argument("--rig", help="rig table name (default: detected from the joint names)")
    parser.add_argument("--skeleton", type=Path, help="ASF skeleton of an AMC file")
    parser.add_argument("--fps", type=positive_float,
                        help="true capture rate in frames per second, if the header is wrong (default: the header's)")
    parser.add_argument("--source", action="store_true",
                        help="also draw the file's own skeleton above its SMPL-24 retarget")
    parser.add_argument("--keep-rest-frame", action="store_true",
                        help="keep a converter's rest-pose first frame (to see the rig's T-pose)")
    return parser


@cli_entry("prosip-render")
def main(argv: list[str] | None = None) -> int:
    from prosip.motion.load import load_motion

    args = build_parser().parse_args(argv)
    check_figure_file(args.output, "a picture")  # before loading and drawing
    clip = load_motion(args.clip, rig=args.rig, skeleton=args.skeleton, fps=args.fps,
                       drop_rest_frame=False if args.keep_rest_frame else None)
    source = source_view(args.clip, args.rig, args.skeleton) if args.source else None
    out = render(clip, args.output, args.frames, source=source)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
