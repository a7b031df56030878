"""The evaluation figures (matplotlib, Agg backend): the paper's Fig. 4, 5 and 7 plus error breakdowns.

Every function takes plain arrays and writes one PNG; none of them computes a metric.
Skeletons are drawn root-relative (root rotation set to identity, as the metrics see them), so the
body faces +z: the front view looks at the body from +z (x to the image right is the body's left),
the side view looks from the body's right (-x side; z, the facing direction, to the image right).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from prosip.outputs import save_figure  # noqa: E402
from prosip.skeleton import JOINT_NAMES, PARENTS  # noqa: E402

_COLOURS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink")
_TRUE_COLOUR = "0.35"


def _save(fig: plt.Figure, path: Path) -> Path:
    """Save atomically (prosip.outputs): a full disk leaves the previous figure, and one line."""
    try:
        save_figure(fig, path, dpi=110, bbox_inches="tight")
    finally:
        plt.close(fig)
    return path


def error_histogram(per_frame: dict[str, np.ndarray], path: Path, metric: str = "JAE (deg)",
                    bins: int = 40, title: str = "") -> Path:
    """Paper Fig. 5: distribution of per-frame errors of several models; y = ratio of samples (0-1)."""
    fig, ax = plt.subplots(figsize=(6.0, 3.6))
    values = [np.asarray(v, dtype=float) for v in per_frame.values()]
    upper = max(float(np.percentile(v, 99.5)) for v in values if v.size) if values else 1.0
    edges = np.linspace(0.0, max(upper, 1e-6), bins + 1)
    for (label, v), colour in zip(per_frame.items(), _COLOURS, strict=False):
        weights = np.full(v.shape, 1.0 / max(v.size, 1))
        ax.hist(np.clip(v, 0, edges[-1]), bins=edges, weights=weights, histtype="stepfilled", alpha=0.35,
                color=colour, edgecolor=colour, linewidth=1.4, label=f"{label} (mean {v.mean():.2f})")
    ax.set_xlabel(f"per-frame {metric}")
    ax.set_ylabel("ratio of samples")
    ax.set_title(title or f"Per-frame {metric} distribution")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    return _save(fig, path)


def per_joint_bars(per_joint: dict[str, dict[str, np.ndarray]], path: Path, title: str = "") -> Path:
    """Per-joint angular (deg) and position (cm) error, one bar per model and joint."""
    labels = list(per_joint)
    fig, axes = plt.subplots(2, 1, figsize=(11.0, 6.0), sharex=True)
    x = np.arange(len(JOINT_NAMES))
    width = 0.8 / max(len(labels), 1)
    panels = ((axes[0], "angle_deg", "angular error (deg)"), (axes[1], "position_cm", "position error (cm)"))
    for ax, key, unit in panels:
        for i, (label, colour) in enumerate(zip(labels, _COLOURS, strict=False)):
            ax.bar(x + (i - (len(labels) - 1) / 2) * width, per_joint[label][key], width, color=colour, label=label)
        ax.set_ylabel(unit)
        ax.grid(axis="y", alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[0].set_title(title or "Per-joint error (ignored joints inherit their parent's rotation)")
    axes[1].set_xticks(x, JOINT_NAMES, rotation=60, ha="right", fontsize=8)
    return _save(fig, path)


def error_over_time(curves: dict[str, dict[str, np.ndarray]], fps: float, path: Path, title: str = "") -> Path:
    """Per-frame JAE and JPE along one sequence for each model."""
    fig, axes = plt.subplots(2, 1, figsize=(10.0, 5.0), sharex=True)
    for (label, c), colour in zip(curves.items(), _COLOURS, strict=False):
        t = np.arange(len(c["jae"])) / fps
        axes[0].plot(t, c["jae"], color=colour, lw=1.0, label=label)
        axes[1].plot(t, c["jpe"], color=colour, lw=1.0, label=label)
    axes[0].set_ylabel("JAE (deg)")
    axes[1].set_ylabel("JPE (cm)")
    axes[1].set_xlabel("time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[0].set_title(title or "Error over time")
    return _save(fig, path)


def _draw_skeleton(ax: plt.Axes, joints: np.ndarray, horizontal: int, sign: float, colour: str,
                   lw: float, alpha: float = 1.0, label: str | None = None) -> None:
    for j in range(1, len(PARENTS)):
        p = PARENTS[j]
        ax.plot([sign * joints[p, horizontal], sign * joints[j, horizontal]], [joints[p, 1], joints[j, 1]],
                color=colour, lw=lw, alpha=alpha, solid_capstyle="round",
                label=label if j == 1 else None)
    ax.scatter(sign * joints[:, horizontal], joints[:, 1], s=6, color=colour, alpha=alpha, zorder=3)


# view name -> (horizontal axis index in M, sign)
_VIEWS = {"front": (0, 1.0), "side": (2, 1.0)}


def skeleton_frames(true_joints: np.ndarray, predicted: dict[str, np.ndarray], frames: Sequence[int],
                    fps: float, path: Path, title: str = "") -> Path:
    """Paper Fig. 4: true (grey) and predicted skeletons for a few frames, front and side views.

    true_joints (N, 24, 3) and each predicted (N, 24, 3) are root-relative joint positions in metres.
    """
    frames = list(frames)
    fig, axes = plt.subplots(2, len(frames), figsize=(2.3 * len(frames), 5.2), squeeze=False)
    lim = float(np.abs(true_joints[frames]).max()) * 1.1 + 0.05
    for col, k in enumerate(frames):
        for row, (view, (axis, sign)) in enumerate(_VIEWS.items()):
            ax = axes[row, col]
            _draw_skeleton(ax, true_joints[k], axis, sign, _TRUE_COLOUR, 3.0, 0.6, "true")
            for (label, joints), colour in zip(predicted.items(), _COLOURS, strict=False):
                _draw_skeleton(ax, joints[k], axis, sign, colour, 1.4, 1.0, label)
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"t = {k / fps:.2f} s", fontsize=9)
            if col == 0:
                ax.set_ylabel(f"{view} view", fontsize=9)
    axes[0, 0].legend(fontsize=7, loc="lower left")
    fig.suptitle(title or "Predicted vs true pose", fontsize=10)
    return _save(fig, path)


def prior_samples(true_joints: np.ndarray, mean_joints: np.ndarray, sample_joints: np.ndarray,
                  path: Path, title: str = "") -> Path:
    """Paper Fig. 7: the true pose, several poses decoded from z ~ p_φ(z|X), and all of them overlaid.

    true_joints (24, 3), mean_joints (24, 3) (decoded from the prior mean), sample_joints (S, 24, 3).
    """
    num = len(sample_joints)
    fig, axes = plt.subplots(2, num + 2, figsize=(1.9 * (num + 2), 4.8), squeeze=False)
    lim = float(np.abs(true_joints).max()) * 1.1 + 0.05
    for row, (view, (axis, sign)) in enumerate(_VIEWS.items()):
        _draw_skeleton(axes[row, 0], true_joints, axis, sign, _TRUE_COLOUR, 2.4)
        for s in range(num):
            _draw_skeleton(axes[row, s + 1], sample_joints[s], axis, sign, _COLOURS[s % len(_COLOURS)], 1.6)
        overlay = axes[row, num + 1]
        _draw_skeleton(overlay, true_joints, axis, sign, _TRUE_COLOUR, 3.0, 0.5)
        _draw_skeleton(overlay, mean_joints, axis, sign, "black", 1.0, 1.0)
        for s in range(num):
            _draw_skeleton(overlay, sample_joints[s], axis, sign, _COLOURS[s % len(_COLOURS)], 1.0, 0.8)
        for ax in axes[row]:
            ax.set_xlim(-lim, lim)
            ax.set_ylim(-lim, lim)
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
        axes[row, 0].set_ylabel(f"{view} view", fontsize=9)
    axes[0, 0].set_title("true", fontsize=9)
    for s in range(num):
        axes[0, s + 1].set_title(f"sample {s + 1}", fontsize=9)
    axes[0, num + 1].set_title("overlay (+ prior mean)", fontsize=9)
    fig.suptitle(title or "Poses sampled from the learned prior", fontsize=10)
    return _save(fig, path)


def metric_sweep(values: Sequence[float], metrics: dict[str, Sequence[float]], path: Path,
                 xlabel: str = "λ_KL", title: str = "") -> Path:
    """Paper Fig. 8 (lower part): each metric against a swept hyper-parameter (log x axis)."""
    fig, axes = plt.subplots(1, len(metrics), figsize=(3.4 * len(metrics), 3.0), squeeze=False)
    order = np.argsort(values)
    x = np.asarray(values, dtype=float)[order]
    for ax, (name, ys), colour in zip(axes[0], metrics.items(), _COLOURS, strict=False):
        ax.plot(x, np.asarray(ys, dtype=float)[order], "o-", color=colour)
        ax.set_xscale("log")
        ax.set_xlabel(xlabel)
        ax.set_title(name, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle(title or f"Effect of {xlabel}", fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def training_curves(logs: Sequence[tuple[str, Path]], path: Path, title: str = "") -> Path:
    """Training loss terms and the validation loss/angle of one or more consecutive runs (prosip-train log.csv).

    The runs are drawn one after the other on a common step axis (stage 2 continues stage 1), so a
    reader sees where the training loss keeps falling while the validation stops.
    """
    import csv

    fig, (ax_loss, ax_angle) = plt.subplots(1, 2, figsize=(10, 3.6))
    offset = 0
    for label, log in logs:
        with Path(log).open(newline="") as handle:
            rows = list(csv.DictReader(handle))
        if not rows:
            continue
        steps = np.array([float(r["step"]) for r in rows]) + offset
        for key, style in (("train_rec", "-"), ("train_prior_rec", "-."), ("val_loss", "--")):
            if key in rows[0]:
                ax_loss.plot(steps, [float(r[key]) for r in rows], style, label=f"{label}: {key}")
        ax_angle.plot(steps, [float(r["val_angle_deg"]) for r in rows], "o-", ms=3, label=label)
        offset = int(steps[-1])
    ax_loss.set_xlabel("training step")
    ax_loss.set_ylabel("reconstruction error (sum of squares per frame)")
    ax_loss.set_yscale("log")
    ax_loss.legend(fontsize=7)
    ax_angle.set_xlabel("training step")
    ax_angle.set_ylabel("validation angle (deg, reduced joints)")
    ax_angle.legend(fontsize=7)
    fig.suptitle(title or "training (posterior path: train_rec) vs inference path (val_loss, train_prior_rec)",
                 fontsize=9)
    fig.tight_layout()
    return _save(fig, path)


if __name__ == "__main__":  # python -m prosip.evaluation.plots OUT.png LABEL=LOG.csv [LABEL=LOG.csv ...]
    import sys

    out, *specs = sys.argv[1:]
    print(training_curves([tuple(s.split("=", 1)) for s in specs], Path(out)))
