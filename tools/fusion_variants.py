"""Fusion variants measured against the shipped `RootFuser` (docs/RESULTS.md, "Translation": not kept).

    python -m prosip.tools.fusion_variants --cache cache/cmu_eval.npz --split val [--pose-model M.onnx] [--model T.onnx]
    python -m prosip.tools.fusion_variants --cache cache/cmu_eval.npz --split test --subjects 08 --strides
    python -m prosip.tools.fusion_variants --cache cache/cmu_eval.npz --split val --sources
    python -m prosip.tools.fusion_variants --cache cache/cmu_eval.npz --split test --plot cmu/02/02_07 --figure F.png

The networks (pose model online, translation model) run once per sequence; every variant then fuses the same
outputs, so the table compares fusion rules only. Root error after first-frame alignment over 1 / 2 / 5 /
10 s windows and drift per metre are `prosip-eval-translation`'s definitions (`prosip.evaluation.translation`).
`--strides` prints instead how far each root travels along the true path, on sequences that go somewhere in
a nearly straight line: the fused root, the network's velocity integrated, and the fusion on the true pose;
`--sources` the same share pooled, with the fusion's inputs (pose, contact, velocity) replaced by the mocap's.
The variants live here, not in `prosip.translation`, because none of them was better on the validation splits.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from prosip.errors import ProsipError, cli_entry
from prosip.evaluation.translation import (
    MIN_DISTANCE_M,
    WINDOW_STRIDE_S,
    WINDOWS_S,
    path_length,
    window_errors,
)
from prosip.evaluation.translation import network_outputs as evaluation_outputs
from prosip.outputs import check_figure_file, save_figure
from prosip.translation import (
    ANCHOR_JOINTS,
    FOOT_JOINTS,
    RootFuser,
    contact_labels,
    floor_height,
    fuse_sequence,
    integrate_velocity,
)

#: A sequence counts as "nearly straight" when its end-to-end distance is at least this share of its path.
STRAIGHT_SHARE = 0.7


class HysteresisFuser(RootFuser):
    """Keeps the anchor foot while its own contact stays at or above `keep` (no switch to a foot that is
    only a little more probable)."""

    def __init__(self, fps: float, keep: float) -> None:
        super().__init__(fps)
        self.keep = keep
        self._foot: int | None = None

    def reset(self) -> None:
        super().reset()
        self._foot = None

    def anchor_weight(self, contact: np.ndarray) -> tuple[int, float]:
        foot, w = super().anchor_weight(contact)
        if self._foot is not None and foot != self._foot and float(contact[self._foot]) >= self.keep:
            foot = self._foot
            w = self.contact_weight(float(contact[foot]))
        self._foot = foot
        return foot, w


class ComplementaryFuser(RootFuser):
    """Short term the network's velocity, long term the foot-anchored root (time constant `tau` s)."""

    def __init__(self, fps: float, tau: float) -> None:
        super().__init__(fps)
        self.beta = float(np.exp(-1.0 / (tau * fps)))
        self._blend: np.ndarray | None = None

    def reset(self) -> None:
        super().reset()
        self._blend = None

    def step(self, joints: np.ndarray, contact: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        anchored = super().step(joints, contact, velocity)
        if self._blend is None:
            self._blend = anchored.copy()
        else:
            predicted = self._blend + np.asarray(velocity, dtype=np.float64) / self.fps
            self._blend = self.beta * predicted + (1.0 - self.beta) * anchored
            self._blend[1] = anchored[1]
        return self._blend.copy()


class DoubleSupportFuser(RootFuser):
    """With both feet above `both` the network's velocity moves the root, not a foot."""

    def __init__(self, fps: float, both: float) -> None:
        super().__init__(fps)
        self.both = both

    def anchor_weight(self, contact: np.ndarray) -> tuple[int, float]:
        if float(np.min(contact)) > self.both:
            return int(np.argmax(contact)), 0.0
        return super().anchor_weight(contact)


class StillPelvisFuser(RootFuser):
    """Both feet above `both` and the network's horizontal speed below `speed` m/s: no horizontal step."""

    def __init__(self, fps: float, both: float, speed: float) -> None:
        super().__init__(fps)
        self.both, self.speed = both, speed

    def step(self, joints: np.ndarray, contact: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        before = None if self.position is None else self.position.copy()
        position = super().step(joints, contact, velocity)
        if (before is not None and float(np.min(contact)) > self.both
                and float(np.hypot(velocity[0], velocity[2])) < self.speed):
            position[[0, 2]] = before[[0, 2]]
            self.position = position.copy()
        return position


class TwoFootFuser(RootFuser):
    """Both feet anchor the root at once, each by its contact weight: the step is the weighted mean of the two
    toes' displacements (no switch from one anchor foot to the other, and two planted feet average their pose
    noise); the network's velocity fills what the larger weight leaves, as in the shipped rule."""

    def step(self, joints: np.ndarray, contact: np.ndarray, velocity: np.ndarray) -> np.ndarray:
        if self.position is None or self._prev_anchor is None:
            return super().step(joints, contact, velocity)
        joints = np.asarray(joints, dtype=np.float64)
        soles = tuple(float(joints[list(foot), 1].min()) for foot in FOOT_JOINTS)
        toes = tuple(joints[toe] for toe in ANCHOR_JOINTS)
        foot, w = self._flight_fallback(*self.anchor_weight(contact), soles)
        weights = np.array([self.contact_weight(float(contact[0])), self.contact_weight(float(contact[1]))])
        if self.flight > (self.max_flight or np.inf):  # a long flight: the lower foot alone, as shipped
            weights = np.eye(2)[foot]
        moved = [np.asarray(self._prev_anchor[k]) - toes[k] for k in (0, 1)]
        step = (weights[0] * moved[0] + weights[1] * moved[1]) / weights.sum() if weights.sum() > 0 else moved[foot]
        before = self.position.copy()
        position = before + w * step + (1.0 - w) * np.asarray(velocity, dtype=np.float64) / self.fps
        position[1] = max(w * -soles[foot] + (1.0 - w) * position[1], -min(soles))
        self.distance += float(np.hypot(*(position - before)[[0, 2]]))
        self.position = position
        self._prev_anchor = (toes[0].tolist(), toes[1].tolist())
        return self.position.copy()


VARIANTS: dict[str, Callable[[float], RootFuser]] = {
    "shipped": RootFuser,
    "anchor hysteresis, keep >= 0.8": lambda fps: HysteresisFuser(fps, 0.8),
    "anchor hysteresis, keep >= 0.5": lambda fps: HysteresisFuser(fps, 0.5),
    "complementary, tau 0.25 s": lambda fps: ComplementaryFuser(fps, 0.25),
    "complementary, tau 0.5 s": lambda fps: ComplementaryFuser(fps, 0.5),
    "complementary, tau 1 s": lambda fps: ComplementaryFuser(fps, 1.0),
    "double support -> network, both > 0.9": lambda fps: DoubleSupportFuser(fps, 0.9),
    "double support -> network, both > 0.98": lambda fps: DoubleSupportFuser(fps, 0.98),
    "still pelvis, both > 0.8, speed < 0.1": lambda fps: StillPelvisFuser(fps, 0.8, 0.1),
    "still pelvis, both > 0.95, speed < 0.2": lambda fps: StillPelvisFuser(fps, 0.95, 0.2),
    "both feet anchor, by contact weight": TwoFootFuser,
}


@dataclass
class Outputs:
    """One sequence's network outputs and truth, in the evaluation's frame (floor at y = 0)."""

    name: str
    subject: str
    fps: float
    joints: np.ndarray  # (N, 24, 3) root-relative, from the pose model
    true_joints: np.ndarray  # (N, 24, 3) root-relative, from the true pose
    contact: np.ndarray
    velocity: np.ndarray
    truth: np.ndarray  # (N, 3) mocap root


def network_outputs(cache: str, split: str, pose_model: str | None, subjects: tuple[str, ...] = (),
                    translation_model: str | None = None) -> list[Outputs]:
    """The evaluation's network outputs (`prosip.evaluation.translation.network_outputs`), with the joints by
    forward kinematics and the truth on the floor, ready for any number of fusion rules."""
    from prosip.motion.body import builtin_body

    body = builtin_body()
    found, _, _ = evaluation_outputs(cache, split, translation_model, pose_model, subjects=subjects)
    out = []
    for o in found:
        truth = np.array(o.seq.trans, dtype=np.float64)
        pose = np.asarray(o.seq.pose, dtype=np.float64)
        _, true_world = body.forward(pose, truth)
        truth[:, 1] -= floor_height(true_world)
        out.append(Outputs(o.seq.name, o.seq.subject, o.seq.fps, body.forward(np.asarray(o.local_rot, np.float64))[1],
                           body.forward(pose)[1], o.contact, o.velocity, truth))
    return out


def score(outputs: list[Outputs], make: Callable[[float], RootFuser]) -> tuple[list[float | None], float | None]:
    """Mean root error (cm) per window length and drift (%) of one fusion rule."""
    errors: dict[int, list[np.ndarray]] = {s: [] for s in WINDOWS_S}
    end, distance = 0.0, 0.0
    for o in outputs:
        root = fuse_sequence(o.joints, o.contact, o.velocity, o.fps, make(o.fps))
        stride = max(1, round(WINDOW_STRIDE_S * o.fps))
        for s in WINDOWS_S:
            errors[s].append(window_errors(root, o.truth, round(s * o.fps), stride))
        if path_length(o.truth) >= MIN_DISTANCE_M:
            end += float(np.linalg.norm((root[-1] - root[0]) - (o.truth[-1] - o.truth[0])))
            distance += path_length(o.truth)
    means = [100 * float(np.concatenate(e).mean()) if sum(p.size for p in e) else None for e in errors.values()]
    return means, (100 * end / distance if distance else None)


def straight_walks(outputs: list[Outputs]) -> list[tuple[Outputs, float, np.ndarray]]:
    """(sequence, distance from start to end, unit vector along it) of the sequences that go somewhere in a
    nearly straight line."""
    walks = []
    for o in outputs:
        length, ends = path_length(o.truth), (o.truth[-1] - o.truth[0])[[0, 2]]
        if length >= MIN_DISTANCE_M and np.linalg.norm(ends) >= STRAIGHT_SHARE * length:
            walks.append((o, float(np.linalg.norm(ends)), ends / np.linalg.norm(ends)))
    return walks


def _share(root: np.ndarray, distance: float, along: np.ndarray) -> float:
    return float(((root[-1] - root[0])[[0, 2]] @ along) / distance)


def strides(outputs: list[Outputs]) -> list[tuple[str, float, float, float, float]]:
    """(name, true distance, along-track share of: fused, network velocity, fused on the true pose)."""
    rows = []
    for o, distance, along in straight_walks(outputs):
        fused = fuse_sequence(o.joints, o.contact, o.velocity, o.fps, RootFuser(o.fps))
        network = integrate_velocity(o.velocity, fused[0], o.fps)
        true_pose = fuse_sequence(o.true_joints, o.contact, o.velocity, o.fps, RootFuser(o.fps))
        rows.append((o.name, distance, *(_share(p, distance, along) for p in (fused, network, true_pose))))
    return rows


#: What the fusion is given, (pose, contact, velocity): the networks' ("model", "network") or the mocap's own
#: ("true": the true pose, the contact labels the translation network is trained on, the mocap root's velocity).
SOURCES: dict[str, tuple[str, str, str]] = {
    "pose model, network contact, network velocity (shipped)": ("model", "network", "network"),
    "true pose, network contact, network velocity": ("true", "network", "network"),
    "pose model, true contact, network velocity": ("model", "true", "network"),
    "pose model, network contact, true velocity": ("model", "network", "true"),
    "true pose, true contact, network velocity": ("true", "true", "network"),
    "true pose, true contact, true velocity": ("true", "true", "true"),
    "true pose, true contact, zero velocity": ("true", "true", "zero"),
}


def sources(outputs: list[Outputs]) -> dict[str, float | None]:
    """The pooled along-track share of the straight walks for each SOURCES combination: which input of the
    fusion costs the distance."""
    walks = straight_walks(outputs)
    total = sum(distance for _, distance, _ in walks)
    shares: dict[str, float | None] = {}
    for label, (pose, contact, velocity) in SOURCES.items():
        covered = 0.0
        for o, distance, along in walks:
            world = o.true_joints + o.truth[:, None, :]
            given = (o.joints if pose == "model" else o.true_joints,
                     o.contact if contact == "network" else contact_labels(world, o.fps).astype(np.float64),
                     {"network": o.velocity, "zero": np.zeros_like(o.velocity),
                      "true": np.gradient(o.truth, axis=0) * o.fps}[velocity])
            covered += distance * _share(fuse_sequence(*given, o.fps, RootFuser(o.fps)), distance, along)
        shares[label] = covered / total if total else None
    return shares


def plot(outputs: list[Outputs], name: str, path: Path) -> Path:
    """Fused root against the truth and the true-pose fusion, the contacts, and the error of both feet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from prosip.translation import ANCHOR_JOINTS

    found = [o for o in outputs if o.name == name]
    if not found:
        raise ProsipError(f"no sequence {name!r} in the split (names look like {outputs[0].name!r})")
    o = found[0]
    t = np.arange(len(o.truth)) / o.fps
    fused = fuse_sequence(o.joints, o.contact, o.velocity, o.fps, RootFuser(o.fps))
    true_pose = fuse_sequence(o.true_joints, o.contact, o.velocity, o.fps, RootFuser(o.fps))
    fig, axes = plt.subplots(4, 1, figsize=(10, 9), sharex=True)
    for ax, (axis, label) in zip(axes[:2], ((0, "x (m)"), (2, "z (m)")), strict=True):
        for root, style, text in ((o.truth, "k-", "mocap"), (fused, "C0-", "fused (pose model)"),
                                  (true_pose, "C1--", "fused on the true pose")):
            ax.plot(t, root[:, axis] - root[0, axis], style, label=text)
        ax.set_ylabel(label)
    axes[0].legend(loc="upper left", fontsize=8)
    axes[2].plot(t, o.contact[:, 0], label="left")
    axes[2].plot(t, o.contact[:, 1], label="right")
    axes[2].set_ylabel("contact")
    axes[2].legend(loc="lower left", fontsize=8)
    error = o.joints[:, list(ANCHOR_JOINTS)] - o.true_joints[:, list(ANCHOR_JOINTS)]
    for foot, side in enumerate(("left", "right")):
        for axis, letter in ((0, "x"), (2, "z")):
            axes[3].plot(t, error[:, foot, axis], label=f"{side} {letter}")
    axes[3].set_ylabel("foot error,\nroot-relative (m)")
    axes[3].set_xlabel("time (s)")
    axes[3].legend(loc="lower left", fontsize=8, ncol=4)
    fig.suptitle(f"{name}: where the fused root moves and the truth does not")
    fig.tight_layout()
    try:
        return save_figure(fig, path, "a fusion figure", dpi=80)
    finally:
        plt.close(fig)


def excursions(o: Outputs) -> str:
    """The figures quoted with a --plot: how far each root gets from its start, and its 10 s window error."""
    fused = fuse_sequence(o.joints, o.contact, o.velocity, o.fps, RootFuser(o.fps))
    true_pose = fuse_sequence(o.true_joints, o.contact, o.velocity, o.fps, RootFuser(o.fps))

    def reach(p: np.ndarray) -> float:
        return 100 * float(np.hypot(*(p - p[0])[:, [0, 2]].T).max())

    def ten_s(p: np.ndarray) -> str:
        e = window_errors(p, o.truth, round(10 * o.fps), max(1, round(WINDOW_STRIDE_S * o.fps)))
        return f"{100 * e.mean():.1f}" if e.size else "—"

    off = (true_pose - true_pose[0]) - (o.truth - o.truth[0])
    still = np.repeat(fused[:1], len(fused), axis=0)
    return (f"{o.name}: farthest from the start (cm): mocap {reach(o.truth):.1f}, fused {reach(fused):.1f}; "
            f"fused on the true pose at most {100 * float(np.hypot(off[:, 0], off[:, 2]).max()):.1f} from the "
            f"mocap; 10 s window error (cm): fused {ten_s(fused)}, true pose {ten_s(true_pose)}, "
            f"zero velocity {ten_s(still)}")


def _cell(value: float | None) -> str:
    return "—" if value is None else f"{value:.2f}"


@cli_entry("prosip-fusion-variants")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cache", required=True, help="prepared cache file (prosip-prepare)")
    parser.add_argument("--split", default="val", help="split of the cache (default: val)")
    parser.add_argument("--pose-model", help="pose model .onnx (default: the packaged one)")
    parser.add_argument("--model", help="translation model .onnx (default: the packaged one)")
    parser.add_argument("--subjects", default="", help="comma-separated subjects (default: all)")
    parser.add_argument("--strides", action="store_true", help="along-track shares instead of the variants")
    parser.add_argument("--sources", action="store_true",
                        help="along-track shares with the fusion's inputs replaced by the mocap's, one at a time")
    parser.add_argument("--plot", metavar="SEQUENCE", help="plot this sequence (with --figure)")
    parser.add_argument("--figure", type=Path, default=Path("runs/fusion_variants.png"), help="PNG for --plot")
    args = parser.parse_args(argv)
    subjects = tuple(s for s in args.subjects.split(",") if s)
    if args.plot:
        check_figure_file(args.figure, "a fusion figure")  # before the network runs over the split
    outputs = network_outputs(args.cache, args.split, args.pose_model, subjects, args.model)
    if args.plot:
        print(f"wrote {plot(outputs, args.plot, args.figure)}")
        print(excursions(next(o for o in outputs if o.name == args.plot)))
        return 0
    if args.sources:
        print("| the fusion given | along-track share of the straight walks |\n|---|---|")
        for label, share in sources(outputs).items():
            print(f"| {label} | {'—' if share is None else f'{share:.3f}'} |")
        return 0
    if args.strides:
        print("| sequence | true distance (m) | fused | network velocity | fused, true pose |\n|---|---|---|---|---|")
        rows = strides(outputs)
        for name, dist, *shares in rows:
            print(f"| {name} | {dist:.2f} | " + " | ".join(f"{v:.3f}" for v in shares) + " |")
        if rows:
            total = sum(r[1] for r in rows)
            pooled = [sum(r[1] * r[k] for r in rows) / total for k in (2, 3, 4)]
            print("| **all** | " + f"{total:.2f} | " + " | ".join(f"**{v:.3f}**" for v in pooled) + " |")
        return 0
    print(f"{args.cache} {args.split}: {len(outputs)} sequences\n")
    print("| fusion | " + " | ".join(f"{s} s (cm)" for s in WINDOWS_S) + " | drift (%) |\n|---|"
          + "---|" * (len(WINDOWS_S) + 1))
    for label, make in VARIANTS.items():
        means, drift = score(outputs, make)
        print(f"| {label} | " + " | ".join(_cell(m) for m in means) + f" | {_cell(drift)} |", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
