"""prosip-eval-translation: how well the translation stage places the body in the room (docs/RESULTS.md).

    prosip-eval-translation --cache cache/cmu.npz [--split test] [--subjects A,B] [--model models/translation.onnx]
                            [--pose-model models/default.onnx | --true-pose] [--out DIR] [--figure PNG]
                            [--plot-subject 08]

For every sequence of the split that has a root trajectory, the pose model (default: the packaged one,
run online 20/1/5 as the daemon does) gives the root-relative joints and the translation model the
contacts and the velocity; `prosip.translation.fuse_sequence` fuses them and `lock_feet_sequence` pins the
feet in contact (the daemon's default; it bends the legs, not the root). Compared on the same frames:

* fused: the translation stage as the daemon runs it (root positions; skating and floor with and without
  the foot lock);
* network velocity: the network's velocity integrated alone (the stage "before fusion");
* zero velocity: the body stays where it started;
* double integration: the pelvis sensor's free acceleration integrated twice from rest (v0 = 0 at the
  sequence start), the naive inertial answer.

Metrics (all positions in M, metres internally, reported in cm):

* root position error after aligning the first frame, over windows of 1, 2, 5, 10 s: for every window start
  (every 0.25 s) the error ‖(p̂[s+L] − p̂[s]) − (p[s+L] − p[s])‖ at the window's end; mean over all windows of
  the split and per subject;
* drift per metre travelled: the end-point error of each sequence after first-frame alignment, summed, over
  the summed true path length (horizontal), for sequences that travel at least 1 m;
* foot skating: horizontal speed (cm/s) of the toe joint while ground truth says the foot is in contact
  ("fixed height": the body walking on the spot, as before this stage);
* floor: the lower foot's lowest point while some foot is in contact — mean float (above y = 0) and mean
  penetration (below), cm; "fixed height" is what prosip did before this stage (the pelvis held at the
  standing height);
* contact precision / recall of the predicted probability > 0.5 against the height-and-speed ground truth
  (prosip.translation.contact_labels);
* what the foot lock costs the pose: the legs' global angular error (hips, knees, ankles, deg) and the mean
  joint position error (all 24 joints, root-relative, cm) against the true pose, before and after the lock.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from prosip.cli import add_version_argument, positive_int
from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.features import local_to_global
from prosip.outputs import check_figure_file, check_output_folder, make_output_folder, save_figure, write_text
from prosip.rotations import geodesic_angle
from prosip.skeleton import FPS, ROOT_SENSOR
from prosip.translation import (
    ANCHOR_JOINTS,
    LOCK_POSE_CONTACT,
    MAX_FLIGHT_S,
    FootLock,
    OnnxTranslator,
    RootFuser,
    contact_labels,
    default_translation_path,
    floor_height,
    fuse_sequence,
    has_trajectory,
    integrate_velocity,
    lock_feet_sequence,
    sole_heights,
)
from prosip.types import ImuSequence

WINDOWS_S = (1, 2, 5, 10)
WINDOW_STRIDE_S = 0.25
MIN_DISTANCE_M = 1.0
#: "Firmly planted": ground-truth contact frames whose mocap toe moves slower than this (horizontal, m/s).
FIRM_SPEED_M_S = 0.1
METHODS = ("fused", "network velocity", "zero velocity", "double integration")
#: The joints whose rotation the foot lock changes: hips, knees, ankles.
LEG_JOINTS = (1, 2, 4, 5, 7, 8)
FOOT_LOCK = "fused + foot lock"


def window_errors(pred: np.ndarray, true: np.ndarray, length: int, stride: int) -> np.ndarray:
    """End-of-window errors (m) of every window of `length` frames, starts every `stride` frames."""
    starts = np.arange(0, len(true) - length, stride)
    if not starts.size:
        return np.zeros(0)
    drift_pred = pred[starts + length] - pred[starts]
    drift_true = true[starts + length] - true[starts]
    return np.linalg.norm(drift_pred - drift_true, axis=-1)


def path_length(trans: np.ndarray) -> float:
    return float(np.linalg.norm(np.diff(np.asarray(trans)[:, [0, 2]], axis=0), axis=-1).sum())


def double_integration(acc: np.ndarray, start: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Free acceleration (N, 3) of the pelvis sensor integrated twice from rest at `start`."""
    velocity = np.cumsum(np.asarray(acc, dtype=np.float64), axis=0) / fps
    velocity -= velocity[0]
    steps = np.concatenate([np.zeros((1, 3)), velocity[1:] / fps])
    return np.asarray(start, dtype=np.float64) + np.cumsum(steps, axis=0)


def toe_speeds(root: np.ndarray, joints: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Horizontal speed (N, 2) of each toe in the world (frame 0: 0)."""
    toes = np.asarray(root)[:, None] + np.asarray(joints)[:, list(ANCHOR_JOINTS)]
    speed = np.zeros(toes.shape[:2])
    speed[1:] = np.linalg.norm(np.diff(toes[..., [0, 2]], axis=0), axis=-1) * fps
    return speed


def skating_speeds(root: np.ndarray, joints: np.ndarray, contact: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Horizontal toe speeds (m/s) of the frames where `contact` (N, 2) says the foot is planted."""
    planted = contact.copy()
    planted[0] = False
    return toe_speeds(root, joints, fps)[planted]


def floor_heights(root: np.ndarray, joints: np.ndarray, contact: np.ndarray) -> np.ndarray:
    """Height (m) of the lower foot's lowest point above y = 0 in the frames where some foot is in contact."""
    lowest = (np.asarray(root)[:, None, 1] + sole_heights(joints)).min(axis=-1)
    return lowest[contact.any(axis=-1)]


@dataclass
class SequenceResult:
    name: str
    subject: str
    frames: int
    distance_m: float
    positions: dict[str, np.ndarray]  # method -> (N, 3)
    truth: np.ndarray  # (N, 3)
    window_errors: dict[str, dict[int, np.ndarray]] = field(default_factory=dict)  # method -> seconds -> errors
    end_error: dict[str, float] = field(default_factory=dict)
    skating: dict[str, np.ndarray] = field(default_factory=dict)
    floor: dict[str, np.ndarray] = field(default_factory=dict)
    contact_counts: np.ndarray = field(default_factory=lambda: np.zeros(3))  # tp, fp, fn
    #: "pose" / "foot lock" -> per-frame leg angle errors (deg, N x 6) and joint position errors (m, N x 24)
    leg_error_deg: dict[str, np.ndarray] = field(default_factory=dict)
    joint_error_m: dict[str, np.ndarray] = field(default_factory=dict)


def evaluate_sequence(seq: ImuSequence, local_rot: np.ndarray, contact: np.ndarray, velocity: np.ndarray,
                      body, fps: float = FPS, max_flight_s: float | None = MAX_FLIGHT_S,
                      lock_pose_contact: tuple[float, float] | None = LOCK_POSE_CONTACT) -> SequenceResult:
    """All metrics of one sequence; `local_rot` (N, 24, 3, 3) is the pose being evaluated."""
    local_rot = np.asarray(local_rot, dtype=np.float64)
    _, joints = body.forward(local_rot)
    truth = np.array(seq.trans, dtype=np.float64)
    _, true_world = body.forward(seq.pose, truth)
    floor = floor_height(true_world)  # ≈ 0 on CMU caches (grounded at import); other data may stand off y = 0
    truth[:, 1] -= floor
    true_world[..., 1] -= floor
    true_contact = contact_labels(true_world, fps)
    fused = fuse_sequence(joints, contact, velocity, fps, RootFuser(fps, max_flight_s=max_flight_s))
    locked_rot, locked = lock_feet_sequence(local_rot, joints, fused, contact, fps,
                                            FootLock(fps, pose_contact=lock_pose_contact))
    positions = {
        "fused": fused,
        "network velocity": integrate_velocity(velocity, fused[0], fps),
        "zero velocity": np.repeat(fused[:1], len(fused), axis=0),
        "double integration": double_integration(seq.acc[:, ROOT_SENSOR], fused[0], fps),
    }
    res = SequenceResult(seq.name, seq.subject, len(seq), path_length(truth), positions, truth)
    stride = max(1, round(WINDOW_STRIDE_S * fps))
    for method, pred in positions.items():
        res.window_errors[method] = {s: window_errors(pred, truth, round(s * fps), stride) for s in WINDOWS_S}
        res.end_error[method] = float(np.linalg.norm((pred[-1] - pred[0]) - (truth[-1] - truth[0])))
    fixed = np.zeros_like(fused)
    fixed[:, 1] = body.rest_joints[0, 1] - body.rest_joints[:, 1].min()  # the standing pelvis height
    for label, root in (("fused", fused), ("network velocity", positions["network velocity"]),
                        ("fixed height", fixed)):
        res.floor[label] = floor_heights(root, joints, true_contact)
        res.skating[label] = skating_speeds(root, joints, true_contact, fps)
    res.floor[FOOT_LOCK] = floor_heights(fused, locked, true_contact)
    res.skating[FOOT_LOCK] = skating_speeds(fused, locked, true_contact, fps)
    res.skating["mocap (truth)"] = skating_speeds(truth, true_world - truth[:, None], true_contact, fps)
    firm = true_contact & (toe_speeds(truth, true_world - truth[:, None], fps) < FIRM_SPEED_M_S)
    for label, root in (("fused", fused), ("network velocity", positions["network velocity"]), ("fixed height", fixed)):
        res.skating[f"{label}, firm"] = skating_speeds(root, joints, firm, fps)
    res.skating[f"{FOOT_LOCK}, firm"] = skating_speeds(fused, locked, firm, fps)
    res.skating["mocap (truth), firm"] = skating_speeds(truth, true_world - truth[:, None], firm, fps)
    res.floor["mocap (truth)"] = floor_heights(truth, true_world - truth[:, None], true_contact)
    true_global = local_to_global(np.asarray(seq.pose, dtype=np.float64))[:, list(LEG_JOINTS)]
    _, true_joints = body.forward(np.asarray(seq.pose, dtype=np.float64))
    for label, rot, pos in (("pose", local_rot, joints), ("foot lock", locked_rot, locked)):
        res.leg_error_deg[label] = np.degrees(geodesic_angle(local_to_global(rot)[:, list(LEG_JOINTS)], true_global))
        res.joint_error_m[label] = np.linalg.norm(pos - true_joints, axis=-1)
    predicted = contact > 0.5
    res.contact_counts = np.array([(predicted & true_contact).sum(), (predicted & ~true_contact).sum(),
                                   (~predicted & true_contact).sum()], dtype=float)
    return res


def summarise(results: list[SequenceResult]) -> dict[str, Any]:
    """Pooled figures of a list of sequences (see the module docstring for the definitions)."""
    out: dict[str, Any] = {"sequences": len(results), "frames": int(sum(r.frames for r in results)),
                           "distance_m": round(sum(r.distance_m for r in results), 2)}
    out["window_error_cm"] = {
        m: {f"{s}s": _mean_cm([r.window_errors[m][s] for r in results]) for s in WINDOWS_S} for m in METHODS}
    out["windows"] = {f"{s}s": int(sum(r.window_errors["fused"][s].size for r in results)) for s in WINDOWS_S}
    moving = [r for r in results if r.distance_m >= MIN_DISTANCE_M]
    distance = sum(r.distance_m for r in moving)
    out["drift_percent"] = {m: (round(100.0 * sum(r.end_error[m] for r in moving) / distance, 2) if distance else None)
                            for m in METHODS}
    out["drift_sequences"] = len(moving)
    out["skating_cm_s"] = {k: _mean_cm([r.skating[k] for r in results]) for k in results[0].skating} \
        if results else {}
    out["floor_cm"] = {}
    for k in (results[0].floor if results else {}):
        h = np.concatenate([r.floor[k] for r in results])
        out["floor_cm"][k] = {"float": round(100 * float(np.maximum(h, 0).mean()), 2) if h.size else None,
                              "penetration": round(100 * float(np.maximum(-h, 0).mean()), 2) if h.size else None,
                              "mean_abs": round(100 * float(np.abs(h).mean()), 2) if h.size else None}
    out["foot_lock_cost"] = {
        label: {"leg_angle_deg": _mean([r.leg_error_deg[label] for r in results]),
                "joint_position_cm": _mean_cm([r.joint_error_m[label] for r in results])}
        for label in ("pose", "foot lock")} if results else {}
    tp, fp, fn = np.sum([r.contact_counts for r in results], axis=0) if results else (0, 0, 0)
    out["contact"] = {"precision": round(float(tp / (tp + fp)), 3) if tp + fp else None,
                      "recall": round(float(tp / (tp + fn)), 3) if tp + fn else None}
    return out


def _mean(parts: list[np.ndarray], scale: float = 1.0) -> float | None:
    """Mean over every value of every part, times `scale`, to 0.01; None when there are none."""
    values = np.concatenate([np.asarray(p, dtype=np.float64).ravel() for p in parts]) if parts else np.zeros(0)
    return round(scale * float(values.mean()), 2) if values.size else None


def _mean_cm(parts: list[np.ndarray]) -> float | None:
    return _mean(parts, 100.0)


def markdown(report: dict[str, Any]) -> str:
    """The tables of docs/RESULTS.md."""
    lines = []
    overall = report["overall"]
    head = "| method | " + " | ".join(f"{s} s" for s in WINDOWS_S) + " | drift (% of distance) |"
    lines += [f"Root position error after first-frame alignment (cm, mean over {overall['windows']['1s']} / "
              f"{overall['windows']['10s']} windows of 1 / 10 s), {overall['sequences']} sequences, "
              f"{overall['distance_m']} m walked in all:", "", head, "|" + "---|" * (len(WINDOWS_S) + 2)]
    for m in METHODS:
        cells = [_fmt(overall["window_error_cm"][m][f"{s}s"]) for s in WINDOWS_S]
        lines.append(f"| {m} | " + " | ".join(cells) + f" | {_fmt(overall['drift_percent'][m])} |")
    lines += ["", "Per subject (fused; in brackets the better baseline of zero velocity and double integration; "
                  "skating in cm/s with the foot lock, in brackets the mocap's own):", "",
              "| subject | sequences | distance (m) | " + " | ".join(f"{s} s" for s in WINDOWS_S)
              + " | drift (%) | skating |", "|" + "---|" * (len(WINDOWS_S) + 5)]
    for subject, part in report["per_subject"].items():
        cells = []
        for s in WINDOWS_S:
            base = [part["window_error_cm"][b][f"{s}s"] for b in ("zero velocity", "double integration")]
            base = [b for b in base if b is not None]
            cells.append(f"{_fmt(part['window_error_cm']['fused'][f'{s}s'])} ({_fmt(min(base) if base else None)})")
        skating = part["skating_cm_s"]
        lines.append(f"| {subject} | {part['sequences']} | {part['distance_m']} | " + " | ".join(cells)
                     + f" | {_fmt(part['drift_percent']['fused'])} | {_fmt(skating.get(FOOT_LOCK))} "
                       f"({_fmt(skating.get('mocap (truth)'))}) |")
    lines += ["", "Foot skating while in contact (horizontal toe speed, cm/s; \"firm\": the contact frames whose mocap "
              f"toe moves slower than {100 * FIRM_SPEED_M_S:.0f} cm/s) and floor contact (cm):", "",
              "| root from | skating | skating, firm | float | penetration |", "|---|---|---|---|---|"]
    for k in ("fixed height", "network velocity", "fused", FOOT_LOCK, "mocap (truth)"):
        skate, firm = overall["skating_cm_s"].get(k), overall["skating_cm_s"].get(f"{k}, firm")
        floor = overall["floor_cm"].get(k, {})
        lines.append(f"| {k} | {_fmt(skate)} | {_fmt(firm)} | {_fmt(floor.get('float'))} | "
                     f"{_fmt(floor.get('penetration'))} |")
    cost = overall.get("foot_lock_cost", {})
    if cost:
        before, after = cost["pose"], cost["foot lock"]
        lines += ["", "What the foot lock costs the pose (against the true pose): legs' global angular error (hips, "
                      f"knees, ankles) {_fmt(before['leg_angle_deg'])} → {_fmt(after['leg_angle_deg'])}°, mean joint "
                      f"position error {_fmt(before['joint_position_cm'])} → {_fmt(after['joint_position_cm'])} cm."]
    c = overall["contact"]
    lines += ["", f"Contact (probability > 0.5 vs ground truth, both feet pooled): precision {c['precision']}, "
                  f"recall {c['recall']}."]
    return "\n".join(lines)


def _fmt(value: float | None) -> str:
    return "—" if value is None else f"{value:.1f}"


def topdown_plot(results: list[SequenceResult], path: Path, count: int = 4) -> Path:
    """Top-down (x, z) trajectories of predicted vs true root for the longest walks."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chosen = sorted(results, key=lambda r: -r.distance_m)[:count]
    fig, axes = plt.subplots(1, len(chosen), figsize=(3.6 * len(chosen), 3.8), squeeze=False)
    styles = {"fused": ("tab:blue", "-"), "network velocity": ("tab:orange", "--"),
              "double integration": ("tab:red", ":")}
    for ax, r in zip(axes[0], chosen, strict=False):
        truth = r.truth - r.truth[0]
        ax.plot(truth[:, 0], truth[:, 2], color="0.2", lw=2.2, label="truth")
        for method, (colour, style) in styles.items():
            p = r.positions[method] - r.positions[method][0]
            ax.plot(p[:, 0], p[:, 2], color=colour, ls=style, lw=1.4, label=method)
        span = max(np.ptp(truth[:, 0]), np.ptp(truth[:, 2]), 1.0) * 0.75
        centre = (truth[:, [0, 2]].max(axis=0) + truth[:, [0, 2]].min(axis=0)) / 2
        ax.set_xlim(centre[0] - span, centre[0] + span)
        ax.set_ylim(centre[1] - span, centre[1] + span)
        ax.set_aspect("equal")
        ax.set_title(f"{r.name.split('/')[-1]} ({r.distance_m:.1f} m)", fontsize=9)
        ax.set_xlabel("x (m)")
        ax.grid(alpha=0.3)
    axes[0][0].set_ylabel("z (m)")
    axes[0][0].legend(fontsize=7, loc="best")
    try:
        return save_figure(fig, path, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)


@dataclass
class NetworkOutputs:
    """What the two networks say about one sequence: the pose being evaluated and the translation outputs."""

    seq: ImuSequence
    local_rot: np.ndarray  # (N, 24, 3, 3): the pose model's online output, or the true pose
    contact: np.ndarray  # (N, 2)
    velocity: np.ndarray  # (N, 3) m/s in M


def network_outputs(cache: str, split: str = "test", model: str | Path | None = None,
                    pose_model: str | Path | None = None, true_pose: bool = False, threads: int = 1,
                    subjects: tuple[str, ...] = ()) -> tuple[list[NetworkOutputs], str, str]:
    """Run the pose model (online, as the daemon does) and the translation model on every sequence of the
    split that has a root trajectory; also returns the two models' paths for the report."""
    from prosip.motion.cache import load_sequences
    from prosip.poser import OnnxPoser

    translator = OnnxTranslator(model or default_translation_path(), threads=threads)
    poser = None
    if not true_pose:
        from prosip.daemon.pipeline import default_model_path

        poser = OnnxPoser(pose_model or default_model_path(), threads=threads)
    sequences = [s for s in load_sequences(cache, split=split)
                 if has_trajectory(s) and (not subjects or s.subject in subjects)]
    if not sequences:
        chosen = f" of subjects {', '.join(subjects)}" if subjects else ""
        raise ProsipError(f"{cache}: no sequence of split {split!r}{chosen} has a root trajectory")
    outputs = []
    for seq in sequences:
        if poser is None:
            local = np.asarray(seq.pose, dtype=np.float64)
        else:
            local = poser.predict_sequence(seq.ori, seq.acc, online=True)
        contact, velocity = translator.predict_sequence(seq.ori, seq.acc)
        outputs.append(NetworkOutputs(seq, local, contact, velocity))
    return outputs, str(translator.path), "truth" if poser is None else str(poser.path)


def run(cache: str, split: str = "test", model: str | Path | None = None, pose_model: str | Path | None = None,
        true_pose: bool = False, threads: int = 1, subjects: tuple[str, ...] = (),
        max_flight_s: float | None = MAX_FLIGHT_S,
        lock_pose_contact: tuple[float, float] | None = LOCK_POSE_CONTACT, every: int = 1
        ) -> tuple[dict[str, Any], list[SequenceResult]]:
    """`every` > 1, an experiment (docs/PERFORMANCE.md): the translation network's outputs of every `every`-th
    frame only, held over the frames between (what running it at a lower rate would give; the daemon runs it
    on every frame)."""
    from prosip.motion.body import builtin_body

    body = builtin_body()
    outputs, translation_path, pose_path = network_outputs(cache, split, model, pose_model, true_pose, threads,
                                                           subjects)
    if every < 1:
        raise ProsipError(f"every must be a positive number of frames, got {every}")
    results = []
    for o in outputs:
        held = np.arange(len(o.contact)) // every * every
        results.append(evaluate_sequence(o.seq, o.local_rot, o.contact[held], o.velocity[held], body, o.seq.fps,
                                         max_flight_s, lock_pose_contact))
    report: dict[str, Any] = {
        "cache": Path(cache).name, "split": split, "translation_model": translation_path,
        "pose": pose_path, "max_flight_s": max_flight_s, "overall": summarise(results),
        "lock_pose_contact": list(lock_pose_contact) if lock_pose_contact else None,
        **({"translation_every": every} if every > 1 else {}),
        "per_subject": {s: summarise([r for r in results if r.subject == s])
                        for s in sorted({r.subject for r in results})},
    }
    return report, results


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="prosip-eval-translation", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    add_version_argument(p)
    p.add_argument("--cache", required=True, help="prepared cache (prosip-prepare)")
    p.add_argument("--split", default="test", help="split to evaluate (default: test)")
    p.add_argument("--model", type=Path, help="translation ONNX model (default: the packaged one)")
    pose = p.add_mutually_exclusive_group()
    pose.add_argument("--pose-model", type=Path, help="pose ONNX model (default: the packaged one)")
    pose.add_argument("--true-pose", action="store_true", help="fuse with the true pose (isolates this stage)")
    p.add_argument("--out", type=Path, help="folder for translation.md, translation.json and the figure")
    p.add_argument("--subjects", default="", help="only these subjects (comma-separated), e.g. validation ones")
    p.add_argument("--plot-subject", default=None, help="subject whose walks the top-down figure shows (default: all)")
    p.add_argument("--figure", type=Path, help="where the top-down figure goes (default OUT/translation_topdown.png)")
    p.add_argument("--threads", type=positive_int, default=1, help="CPU threads (default 1)")
    p.add_argument("--max-flight", type=_max_flight, default=MAX_FLIGHT_S, metavar="S",
                   help=f"seconds with no contact before the lower foot is taken as planted, or 'none' "
                        f"(default {MAX_FLIGHT_S}, what the daemon uses)")
    p.add_argument("--lock-pose-contact", type=_pose_contact, default=LOCK_POSE_CONTACT, metavar="H,V",
                   help="the foot lock also pins a foot whose sole the pose puts below H m and whose toe moves "
                        "slower than V m/s, or 'none' for the network's contacts only (default "
                        f"{LOCK_POSE_CONTACT[0]:g},{LOCK_POSE_CONTACT[1]:g}, what the daemon uses)")
    p.add_argument("--every", type=positive_int, default=1, metavar="N",
                   help="experiment: the translation network's outputs of every Nth frame only, held between "
                        "(docs/PERFORMANCE.md; the daemon runs it on every frame)")
    return p


def _pose_contact(text: str) -> tuple[float, float] | None:
    if text.strip().lower() == "none":
        return None
    try:
        height, speed = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected HEIGHT_M,SPEED_M_S, e.g. 0.03,0.4") from None
    if not (height > 0 and speed > 0):
        raise argparse.ArgumentTypeError(f"{text!r}: height and speed must be positive")
    return height, speed


def _max_flight(text: str) -> float | None:
    if text.strip().lower() == "none":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number of seconds nor 'none'") from None
    if not value > 0.0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a positive number of seconds")
    return value


def _check_plot_subject(cache: str, split: str, subjects: tuple[str, ...], plot_subject: str) -> None:
    """Refuse a --plot-subject that is not evaluated, before the run (the figure would show nobody)."""
    from prosip.motion.cache import cache_summary

    part = cache_summary(cache)["splits"].get(split)
    if part is None:
        return  # run() names the missing split
    shown = [s for s in part["subjects"] if not subjects or s in subjects]
    if plot_subject not in shown:
        raise ProsipError(f"--plot-subject {plot_subject}: not among the evaluated subjects "
                          f"({', '.join(shown) or 'none'})")


@cli_entry("prosip-eval-translation")
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.model is not None and not args.model.is_file():
        raise InputFileError(args.model, "translation model file not found")
    subjects = tuple(s for s in args.subjects.split(",") if s)
    if args.plot_subject is not None:
        _check_plot_subject(args.cache, args.split, subjects, args.plot_subject)
    if args.out is not None:  # before evaluating, not after it
        check_output_folder(args.out, "the evaluation results")
    if args.figure is not None:
        check_figure_file(args.figure)
    report, results = run(args.cache, args.split, args.model, args.pose_model, args.true_pose, args.threads, subjects,
                          args.max_flight, args.lock_pose_contact, args.every)
    text = markdown(report)
    print(text)
    if args.out is not None:
        make_output_folder(args.out, "the evaluation results")
        write_text(args.out / "translation.md", text + "\n", "an evaluation table")
        write_text(args.out / "translation.json", json.dumps(report, indent=1) + "\n", "evaluation results")
        shown = [r for r in results if args.plot_subject is None or r.subject == args.plot_subject] or results
        figure = topdown_plot(shown, args.figure or args.out / "translation_topdown.png")
        print(f"wrote {args.out}/translation.md, translation.json and {figure}")
    return 0
