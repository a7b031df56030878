"""Checkpoint files: everything needed to resume training or rebuild the model, in plain types.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only, so that
``torch.load(path, weights_only=True)`` reads it (no pickled classes):

    format, format_version, input_layout, model_config (dict), config (the whole training config),
    model_state, optimizer_state, trainer (step, best validation loss, …; no RNG states: batches and noise
    are rebuilt from (seed, step)), summary.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import torch

from prosip.errors import InputFileError, refuse_directory
from prosip.models.network import ModelConfig, ProSIP
from prosip.outputs import write_bytes

CHECKPOINT_FORMAT = "prosip-checkpoint"
CHECKPOINT_VERSION = 1


def save_state(path: str | Path, state: dict[str, Any], what: str = "a checkpoint") -> None:
    """torch.save `state` atomically (prosip.outputs): a full disk or Ctrl-C never leaves half a file.

    Serialised in memory first: torch reports a failed write as a RuntimeError, the file write as an OSError.
    """
    buffer = io.BytesIO()
    torch.save(state, buffer)
    write_bytes(path, buffer.getbuffer(), what)


def save_checkpoint(path: str | Path, model: ProSIP, **extra: Any) -> None:
    """Write the model and `extra` atomically (save_state)."""
    state = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "input_layout": model.cfg.input_layout,
        "model_config": model.cfg.to_dict(),
        "model_state": model.state_dict(),
        **extra,
    }
    save_state(path, state)


def _looks_like_onnx(path: Path) -> bool:
    """An ONNX file (a protobuf ModelProto: ir_version then producer_name), not a torch zip: a hint, not a check."""
    with path.open("rb") as handle:
        head = handle.read(4)
    return path.suffix.lower() == ".onnx" or (len(head) >= 3 and head[0] == 0x08 and head[2] == 0x12)


def read_checkpoint(path: str | Path, fmt: str = CHECKPOINT_FORMAT, version: int = CHECKPOINT_VERSION,
                    kind: str = "prosip") -> dict[str, Any]:
    """Load a checkpoint dict (weights_only=True), with one-line errors for missing or foreign files.

    `fmt`/`version`/`kind` let other networks' checkpoints (the translation stage's) share the checks.
    """
    path = Path(path)
    refuse_directory(path, "checkpoint file")
    if not path.is_file():
        raise InputFileError(path, "checkpoint file not found")
    if path.stat().st_size == 0:
        raise InputFileError(path, "empty file, not a checkpoint")
    if _looks_like_onnx(path):
        raise InputFileError(path, "an ONNX export, not a training checkpoint (.pt)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors for damaged files
        problem = (str(exc).strip().splitlines() or [type(exc).__name__])[0][:160]
        raise InputFileError(path, f"not a readable checkpoint ({problem})") from None
    if not isinstance(state, dict) or state.get("format") != fmt:
        raise InputFileError(path, f"not a {kind} checkpoint (no format={fmt!r} entry)")
    if state.get("format_version") != version:
        raise InputFileError(path, f"checkpoint format_version {state.get('format_version')!r} is not supported")
    return state


def load_checkpoint(path: str | Path) -> tuple[ProSIP, ModelConfig]:
    """Rebuild the model of a checkpoint, in eval mode. Use read_checkpoint for the rest of the file."""
    return model_from_state(read_checkpoint(path), path)


def model_from_state(state: dict[str, Any], path: str | Path) -> tuple[ProSIP, ModelConfig]:
    """The model (eval mode) of a checkpoint already read with read_checkpoint (`path` names it in errors)."""
    try:
        cfg = ModelConfig.from_dict(dict(state["model_config"]))
        model = ProSIP(cfg)
        model.load_state_dict(state["model_state"])
    except (KeyError, ValueError, RuntimeError) as exc:
        problem = str(exc).splitlines()[0][:160]
        raise InputFileError(path, f"checkpoint does not describe a valid model ({problem})") from None
    return model.eval(), cfg
