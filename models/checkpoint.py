"""Checkpoint files: everything needed to resume training or rebuild the model, in plain types.

A checkpoint is a dict of tensors, numbers, strings, lists and dicts only, so that
``torch.load(path, weights_only=True)`` reads it (no pickled classes):

    format, format_version, input_layout, model_config (dict), config (the whole training config),
    model_state, optimizer_state, trainer (step, best validation loss, RNG states, …), summary.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from prosip.errors import InputFileError
from prosip.models.network import ModelConfig, ProSIP

CHECKPOINT_FORMAT = "prosip-checkpoint"
CHECKPOINT_VERSION = 1


def save_checkpoint(path: str | Path, model: ProSIP, **extra: Any) -> None:
    """Write atomically (temporary file + rename) so an interrupted run never leaves half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {
        "format": CHECKPOINT_FORMAT,
        "format_version": CHECKPOINT_VERSION,
        "input_layout": model.cfg.input_layout,
        "model_config": model.cfg.to_dict(),
        "model_state": model.state_dict(),
        **extra,
    }
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def read_checkpoint(path: str | Path, fmt: str = CHECKPOINT_FORMAT, version: int = CHECKPOINT_VERSION,
                    kind: str = "prosip") -> dict[str, Any]:
    """Load a checkpoint dict (weights_only=True), with one-line errors for missing or foreign files.

    `fmt`/`version`/`kind` let other networks' checkpoints (the translation stage's) share the checks.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "checkpoint file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises pickle, zip and runtime errors for damaged files
        raise InputFileError(path, f"not a readable checkpoint ({str(exc).splitlines()[0][:160]})") from None
    if not isinstance(state, dict) or state.get("format") != fmt:
        raise InputFileError(path, f"not a {kind} checkpoint (no format={fmt!r} entry)")
    if state.get("format_version") != version:
        raise InputFileError(path, f"checkpoint format_version {state.get('format_version')!r} is not supported")
    return state


def load_checkpoint(path: str | Path) -> tuple[ProSIP, ModelConfig]:
    """Rebuild the model of a checkpoint, in eval mode. Use read_checkpoint for the rest of the file."""
    state = read_checkpoint(path)
    try:
        cfg = ModelConfig.from_dict(dict(state["model_config"]))
        model = ProSIP(cfg)
        model.load_state_dict(state["model_state"])
    except (KeyError, ValueError, RuntimeError) as exc:
        problem = str(exc).splitlines()[0][:160]
        raise InputFileError(path, f"checkpoint does not describe a valid model ({problem})") from None
    return model.eval(), cfg
