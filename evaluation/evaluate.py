"""Run a model over prepared sequences and measure it: the engine behind prosip-eval.

Models come in two kinds, both seen through `prosip.evaluation.protocol.WindowModel`:
  * an exported ONNX model (the very file the daemon runs), driven through `prosip.poser.OnnxPoser`;
  * a training checkpoint (.pt), through `prosip.models.export.load_checkpoint` (needs torch).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from prosip.errors import InputFileError, ProsipError, refuse_directory
from prosip.evaluation.metrics import BodyLike, frame_errors, sequence_metrics
from prosip.evaluation.protocol import WindowModel, predict_pose
from prosip.evaluation.report import ModelEvaluation, SequenceResult
from prosip.types import ImuSequence

CHECKPOINT_SUFFIXES = (".pt", ".pth", ".ckpt")


def load_model(path: str | Path, threads: int = 1) -> WindowModel:
    """An ONNX export or a training checkpoint, by suffix; a one-line error for anything else."""
    path = Path(path)
    refuse_directory(path, "model file")
    if not path.is_file():
        raise InputFileError(path, "model file not found")
    if path.suffix == ".onnx":
        from prosip.poser import OnnxPoser

        return OnnxPoser(path, threads=threads)
    if path.suffix in CHECKPOINT_SUFFIXES:
        from prosip.evaluation.adapters import CheckpointWindowModel

        return CheckpointWindowModel(path, threads=threads)
    raise InputFileError(path, f"unknown model kind {path.suffix!r} (expected .onnx or a checkpoint "
                               f"{'/'.join(CHECKPOINT_SUFFIXES)})")


def check_protocol(models: Sequence[WindowModel], paths: Sequence[str | Path], protocol: str) -> None:
    """Refuse --offline for a graph that only serves windows, saying what to type instead."""
    if protocol != "offline":
        return
    for path, model in zip(paths, models, strict=True):
        if not getattr(model, "full_sequence", True):
            raise ProsipError(f"{path}: --offline needs a full-sequence graph, but this is the "
                              f"{model.contract.graph!r} graph (one window at a time): evaluate it online "
                              "(leave out --offline), or export a full-sequence graph with "
                              "prosip-export CHECKPOINT --graph full -o FILE.onnx")


def evaluate_sequences(model: WindowModel, sequences: Sequence[ImuSequence], body: BodyLike, *,
                       protocol: str = "online", label: str = "model", model_path: str = "",
                       split: str = "", cache: str = "", body_name: str = "",
                       keep_poses: Callable[[ImuSequence], bool] | None = None,
                       progress: bool = False) -> tuple[ModelEvaluation, dict[str, np.ndarray]]:
    """Evaluate every sequence; returns the evaluation and the predicted poses of the kept sequences."""
    result = ModelEvaluation(label=label, model_path=model_path, protocol=protocol, split=split, cache=cache,
                             body=body_name, mesh=bool(body.has_mesh))
    kept: dict[str, np.ndarray] = {}
    iterator = sequences
    if progress:
        from prosip.cli import progress_bar

        iterator = progress_bar(sequences, desc=f"eval {label}", unit="seq", leave=False)
    started = time.perf_counter()
    frames = 0
    for seq in iterator:
        pred = predict_pose(model, seq, protocol)
        errors = frame_errors(pred, seq.pose, body, fps=seq.fps)
        frames += len(seq)
        result.sequences.append(SequenceResult(
            name=seq.name, subject=seq.subject or "unknown", frames=len(seq), metrics=sequence_metrics(errors),
            frame_jae=errors.angle_deg.mean(axis=1), frame_jpe=errors.position_cm.mean(axis=1),
            joint_jae=errors.angle_deg.mean(axis=0), joint_jpe=errors.position_cm.mean(axis=0),
        ))
        if keep_poses is not None and keep_poses(seq):
            kept[seq.name] = pred
    elapsed = time.perf_counter() - started
    result.info = {"contract": {"input_layout": model.contract.input_layout, "acc_scale": model.contract.acc_scale,
                                "graph": model.contract.graph, "model": model.contract.model,
                                "training": model.contract.training},
                   "frames": frames, "seconds": round(elapsed, 2),
                   "frames_per_second": round(frames / elapsed, 1) if elapsed > 0 else None}
    return result, kept
