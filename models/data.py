"""The one dataset interface of training: ImuSequences in, seeded batches of windows out.

    list[ImuSequence] ──WindowSource──▶ features X (N, F) and targets Y (N, 15, 3, 3) per sequence
    several WindowSources ──MixedBatches──▶ (x [B, T, F], y [B, T, 15, 3, 3]) at a fixed mix ratio

X is prosip.features.normalize_imu of the calibrated orientations and accelerations; Y is
prosip.features.pose_targets of the true pose. Batches are a pure function of (seed, rank, step), so
a resumed run draws exactly the batches the uninterrupted run would have drawn.

Window length: the default of 60 frames (1 s at 60 Hz) is longer than the 26-frame online window, so
every window holds complete 20/1/5 contexts, and the BiLSTMs also learn the longer context they see
in offline (whole-sequence) evaluation; it is short enough that a batch of 128 stays cheap.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from prosip.errors import ProsipError
from prosip.features import ACC_SCALE, DEFAULT_LAYOUT, normalize_imu, pose_targets
from prosip.features import local_to_global as chain_local_to_global
from prosip.models.rotations import axis_angle_to_matrix as torch_axis_angle_to_matrix
from prosip.rotations import axis_angle_to_matrix
from prosip.skeleton import FPS, NUM_JOINTS, SENSOR_JOINTS
from prosip.types import ImuSequence

DEFAULT_WINDOW = 60


class WindowSource:
    """One dataset (e.g. synthetic CMU or real DIP-IMU) as network inputs and targets, ready to window."""

    def __init__(self, name: str, sequences: Sequence[ImuSequence], window: int = DEFAULT_WINDOW,
                 layout: str = DEFAULT_LAYOUT):
        self.name = name
        self.window = int(window)
        self.inputs: list[np.ndarray] = []
        self.targets: list[np.ndarray] = []
        self.skipped = 0
        for seq in sequences:
            if len(seq) < self.window:
                self.skipped += 1  # too short for one window
                continue
            self.inputs.append(normalize_imu(seq.ori, seq.acc, layout))
            self.targets.append(pose_targets(seq.pose))
        if not self.inputs:
            raise ProsipError(f"dataset {name!r}: no sequence has at least {self.window} frames "
                              f"({len(sequences)} sequences given)")
        starts = np.array([len(x) - self.window + 1 for x in self.inputs])
        self._cumulative_starts = np.cumsum(starts)

    @property
    def num_sequences(self) -> int:
        return len(self.inputs)

    @property
    def num_frames(self) -> int:
        return int(sum(len(x) for x in self.inputs))

    def random_windows(self, rng: np.random.Generator, count: int) -> tuple[np.ndarray, np.ndarray]:
        """`count` windows drawn uniformly over all window positions of all sequences."""
        flat = rng.integers(0, self._cumulative_starts[-1], size=count)
        seq_index = np.searchsorted(self._cumulative_starts, flat, side="right")
        offset = flat - np.concatenate([[0], self._cumulative_starts[:-1]])[seq_index]
        return self._gather(seq_index, offset)

    def tiled_windows(self, max_windows: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Non-overlapping windows covering every sequence (the deterministic validation set)."""
        pairs = [(i, s) for i, x in enumerate(self.inputs) for s in range(0, len(x) - self.window + 1, self.window)]
        if max_windows is not None and len(pairs) > max_windows:
            keep = np.linspace(0, len(pairs) - 1, max_windows).round().astype(int)
            pairs = [pairs[k] for k in keep]
        seq_index = np.array([p[0] for p in pairs])
        offset = np.array([p[1] for p in pairs])
        return self._gather(seq_index, offset)

    def _gather(self, seq_index: np.ndarray, offset: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        span = np.arange(self.window)
        x = np.stack([self.inputs[i][o + span] for i, o in zip(seq_index, offset, strict=True)])
        y = np.stack([self.targets[i][o + span] for i, o in zip(seq_index, offset, strict=True)])
        return x, y


def split_counts(batch_size: int, weights: Sequence[float]) -> list[int]:
    """Per-source share of a batch at a fixed ratio (largest remainder, so they sum to batch_size)."""
    w = np.asarray(weights, dtype=np.float64)
    if len(w) == 0 or np.any(w < 0) or w.sum() <= 0:
        raise ProsipError(f"dataset weights {list(weights)} must be non-negative and not all zero")
    exact = batch_size * w / w.sum()
    counts = np.floor(exact).astype(int)
    for k in np.argsort(-(exact - counts), kind="stable")[: batch_size - counts.sum()]:
        counts[k] += 1
    return counts.tolist()


@dataclass
class MixedBatches:
    """Batches mixing several sources at a fixed ratio (the paper: 80 % synthetic, 20 % real)."""

    sources: Sequence[WindowSource]
    weights: Sequence[float]
    batch_size: int
    seed: int = 0
    rank: int = 0

    def __post_init__(self) -> None:
        if len(self.sources) != len(self.weights):
            raise ValueError("one weight per source")
        self.counts = split_counts(self.batch_size, self.weights)

    def batch(self, step: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The batch of training step `step` on this rank (deterministic in seed, rank and step)."""
        rng = np.random.default_rng([self.seed, self.rank, step])
        xs, ys = [], []
        for source, count in zip(self.sources, self.counts, strict=True):
            if count:
                x, y = source.random_windows(rng, count)
                xs.append(x)
                ys.append(y)
        return torch.from_numpy(np.concatenate(xs)), torch.from_numpy(np.concatenate(ys))


def split_by_subject(sequences: Sequence[ImuSequence], val_subjects: Sequence[str] = (), val_fraction: float = 0.0,
                     seed: int = 0) -> tuple[list[ImuSequence], list[ImuSequence]]:
    """Train/validation split keeping each subject on one side.

    Explicit `val_subjects` win; otherwise round(val_fraction × subjects) subjects, chosen by a seeded
    shuffle (at least one when the fraction is positive, never all of them).
    """
    subjects = sorted({s.subject for s in sequences})
    if val_subjects:
        chosen = set(val_subjects)
    else:
        count = round(val_fraction * len(subjects))
        if val_fraction > 0:
            count = max(1, count)
        count = min(count, len(subjects) - 1)
        order = np.random.default_rng(seed).permutation(len(subjects))
        chosen = {subjects[i] for i in order[:count]} if count > 0 else set()
    train = [s for s in sequences if s.subject not in chosen]
    val = [s for s in sequences if s.subject in chosen]
    return train, val


def generate_sequences(num_sequences: int = 8, frames: int = 240, seed: int = 0, subjects: int = 4,
                       source: str = "generated") -> list[ImuSequence]:
    """Smooth random motions with consistent virtual IMUs, for tests and bring-up (no files needed).

    Every joint's local rotation is a sum of slow sinusoids (axis-angle, up to about 0.6 rad), the
    root turns slowly about y; sensor orientations are the global rotations of the sensor joints and
    accelerations the second difference of a point 0.25 m along each sensor bone. The mapping from
    IMUs to pose is therefore learnable, which is all a test of training needs.
    """
    rng = np.random.default_rng(seed)
    t = np.arange(frames)[:, None, None] / FPS
    offset = np.array([0.0, -0.25, 0.0])
    out = []
    for k in range(num_sequences):
        freq = rng.uniform(0.2, 1.5, size=(1, NUM_JOINTS, 3))
        phase = rng.uniform(0, 2 * np.pi, size=(1, NUM_JOINTS, 3))
        amp = rng.uniform(0.0, 0.6, size=(1, NUM_JOINTS, 3))
        aa = amp * np.sin(2 * np.pi * freq * t + phase)
        aa[:, 0] = 0.0
        aa[:, 0, 1] = rng.uniform(-np.pi, np.pi) + rng.uniform(-0.5, 0.5) * t[:, 0, 0]
        local = axis_angle_to_matrix(aa)
        glob = chain_local_to_global(local)
        ori = glob[:, list(SENSOR_JOINTS)]
        points = ori @ offset
        acc = np.zeros_like(points)
        acc[1:-1] = (points[2:] - 2 * points[1:-1] + points[:-2]) * FPS**2
        out.append(ImuSequence(
            name=f"{source}_{k:03d}", ori=ori, acc=acc, pose=local, trans=np.zeros((frames, 3)),
            subject=f"s{k % subjects}", source=source,
        ))
    return out


def perturb_sensors(x: torch.Tensor, rotation_std_rad: float, acc_std: float,
                    generator: torch.Generator | None = None) -> torch.Tensor:
    """Fresh sensor errors for normalised ``prosip60`` (or ``prosip63``) windows (B, T, 60 | 63), drawn anew
    every batch.

    The prepared caches hold one draw of the sensor error model per sequence, which a network can learn by
    heart over many epochs. Here each window gets its own mounting rotation E_i per sensor (per-axis normal,
    `rotation_std_rad`, constant over the window, as a strap that sits differently): with the pelvis sensor's
    E_5 the root-relative orientation becomes E_5ᵀ R̃_i E_i, the relative acceleration E_5ᵀ ã_i and
    ``prosip63``'s up direction E_5ᵀ R_5ᵀ ŷ; then white noise of `acc_std` (m/s², before the ACC_SCALE
    normalisation) is added to every acceleration value. The targets are untouched: a strap's error does not
    move the body.
    """
    if x.shape[-1] not in (60, 63):
        raise ValueError(f"perturb_sensors needs prosip60 or prosip63 inputs (60 or 63 features), got {x.shape[-1]}")
    batch, frames = x.shape[:2]
    per_sensor = x[..., :60].reshape(batch, frames, 5, 12)
    ori = per_sensor[..., :9].reshape(batch, frames, 5, 3, 3)
    acc = per_sensor[..., 9:]  # rows (R_5ᵀ (a_i − a_5))ᵀ / ACC_SCALE
    up = x[..., 60:]  # prosip63: the row (R_5ᵀ ŷ)ᵀ; empty for prosip60
    if rotation_std_rad > 0:
        axis_angle = torch.randn(batch, 6, 3, generator=generator, dtype=x.dtype) * rotation_std_rad
        mount = torch_axis_angle_to_matrix(axis_angle)  # (B, 6, 3, 3)
        root = mount[:, None, 5:6]  # E_5, (B, 1, 1, 3, 3)
        ori = root.transpose(-1, -2) @ ori @ mount[:, None, :5]
        acc = (acc.unsqueeze(-2) @ root).squeeze(-2)  # row form of E_5ᵀ ã
        if up.shape[-1]:
            up = (up.unsqueeze(-2) @ mount[:, None, 5]).squeeze(-2)  # row form of E_5ᵀ (R_5ᵀ ŷ)
    if acc_std > 0:
        acc = acc + torch.randn(acc.shape, generator=generator, dtype=x.dtype) * (acc_std / ACC_SCALE)
    return torch.cat([torch.cat([ori.reshape(batch, frames, 5, 9), acc], dim=-1).reshape(batch, frames, 60), up],
                     dim=-1)
