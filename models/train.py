"""`prosip-train --config FILE.toml`: single-stage ProSIP training (paper: Single-stage Training Strategy).

Adamax (lr 1e-3, betas 0.9/0.999, weight decay 1e-4), batch 128 mixing the datasets at a fixed ratio,
early stopping on a validation split kept apart by subject. Seeded and deterministic on CPU: batch and
noise of step k depend only on (seed, rank, k), so `--resume` continues bit-for-bit. The same entry point
runs under ``torchrun --nproc_per_node=N`` with DistributedDataParallel (gloo on CPU, nccl on GPUs);
the global batch is split across the processes and rank 0 validates, logs and writes checkpoints.

Files in the output folder: ``last.pt`` (every validation and at the end, for --resume), ``best.pt``
(lowest validation loss; export this), ``log.csv`` (one row per validation).

Config (TOML; relative paths are relative to the current directory):

    [model]                       # prosip.models.network.ModelConfig fields
    [data]   window, val_fraction | val_subjects, val_max_windows
    [[data.sources]]  name, path (a prosip-prepare cache) + split, or generated = {sequences, frames, seed}
                      weight (share of every batch)
    [[data.validation]]           # optional explicit validation sources (else split the sources by subject)
    [train]  seed, batch_size, lr, betas, weight_decay, max_steps, max_minutes, eval_every, patience, out_dir,
             warmup_steps, keep_checkpoints (also step<N>.pt at every validation),
             device ("cpu" default; "cuda"/"auto" train on the GPU, one per torchrun process)
"""

from __future__ import annotations

import argparse
import csv
import datetime as _dt
import math
import os
import time
import tomllib
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import distributed as dist
from torch import nn

from prosip.cli import add_version_argument, non_negative_float, non_negative_int, positive_int, progress_bar
from prosip.errors import InputFileError, ProsipError, cli_entry, refuse_directory
from prosip.features import PROSIP60_PREFIX
from prosip.models.checkpoint import read_checkpoint, save_checkpoint
from prosip.models.data import (
    DEFAULT_WINDOW,
    MixedBatches,
    WindowSource,
    generate_sequences,
    perturb_sensors,
    split_by_subject,
)
from prosip.models.network import ModelConfig, ProSIP, joint_positions, reconstruction_error
from prosip.models.rotations import geodesic_angle
from prosip.outputs import check_output_folder
from prosip.skeleton import WINDOW_LENGTH, WINDOW_PAST
from prosip.types import ImuSequence


@dataclass
class SourceConfig:
    name: str
    weight: float = 1.0
    path: str | None = None
    split: str | None = "train"
    generated: dict[str, int] | None = None  # generate_sequences(**generated), for tests and bring-up
    name_contains: str = ""  # only the cache's sequences whose name holds this, e.g. "+offsets" (one augmentation)


@dataclass
class DataConfig:
    sources: list[SourceConfig] = field(default_factory=list)
    validation: list[SourceConfig] = field(default_factory=list)
    window: int = DEFAULT_WINDOW
    val_fraction: float = 0.1
    val_subjects: list[str] = field(default_factory=list)
    val_max_windows: int = 2048
    #: Fresh sensor errors on every training batch (prosip.models.data.perturb_sensors): per-axis std of a
    #: per-window mounting rotation of each sensor (degrees) and white acceleration noise (m/s²); 0: off.
    augment_rotation_deg: float = 0.0
    augment_acc_std: float = 0.0


@dataclass
class OptimConfig:
    seed: int = 0
    batch_size: int = 128
    lr: float = 1e-3
    betas: list[float] = field(default_factory=lambda: [0.9, 0.999])
    weight_decay: float = 1e-4
    lr_schedule: str = "constant"  # "constant", or "cosine": from lr down to lr_final_fraction · lr at max_steps
    lr_final_fraction: float = 0.05
    #: Linear warm-up from 0 over the first steps: a fine-tune starts with a fresh optimiser, whose first
    #: Adamax steps are lr-sized whatever the gradient (0: none).
    warmup_steps: int = 0
    max_steps: int = 0  # 0: until early stopping
    stop_at_step: int = 0  # stop here without changing the schedule (a cosine over max_steps cut short); 0: none
    max_minutes: float = 0.0  # wall time of one invocation (0: none); stops cleanly, --resume continues
    eval_every: int = 500
    patience: int = 20  # validations without improvement before stopping
    out_dir: str = "runs/prosip"
    device: str = "cpu"  # "cpu" (bit-for-bit deterministic), "cuda" or "auto" (cuda when available)
    #: The validation figure that picks best.pt and drives early stopping: "val_loss" (every frame of the
    #: validation windows) or "val_online_loss" (only what the online protocol outputs: index 20 of 26).
    select_on: str = "val_loss"
    #: Also keep the weights of every validation as ``step<N>.pt`` (to check them on what the validation
    #: loss does not see, e.g. the static poses of prosip-eval).
    keep_checkpoints: bool = False


@dataclass
class TrainConfig:
    model: ModelConfig
    data: DataConfig
    train: OptimConfig
    source_file: str = ""

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (stored in checkpoints, which must load with weights_only=True)."""
        return {"model": self.model.to_dict(), "data": asdict(self.data), "train": asdict(self.train),
                "source_file": self.source_file}


#: The types of the fields without a default or with None, by annotation: (accepted, as the message names it).
_ANNOTATED_TYPES: dict[Any, tuple[tuple[type, ...], str]] = {
    "str": ((str,), "str"), "str | None": ((str, type(None)), "str"),
    "dict[str, int] | None": ((dict, type(None)), "a table"),
}


def _build(cls: type, data: Any, where: str, path: Path) -> Any:
    if not isinstance(data, dict):
        raise InputFileError(path, f"[{where}] must be a table")
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise InputFileError(path, f"unknown field {where}.{unknown[0]} (known: {', '.join(sorted(known))})")
    try:
        obj = cls(**data)
    except (TypeError, ValueError) as exc:
        raise InputFileError(path, f"[{where}] {str(exc).splitlines()[0]}") from None
    for f in fields(cls):
        value = getattr(obj, f.name)
        expected = {int: int, float: (int, float), str: str}.get(type(f.default)) if not callable(f.default) else None
        if expected is not None and (not isinstance(value, expected) or isinstance(value, bool)):
            raise InputFileError(path, f"field {where}.{f.name}={value!r} must be {type(f.default).__name__}")
        wanted = _ANNOTATED_TYPES.get(f.type) if f.default is None or f.default is MISSING else None
        if wanted is not None and not isinstance(value, wanted[0]):  # no default to take the type from
            raise InputFileError(path, f"field {where}.{f.name}={value!r} must be {wanted[1]}")
        if f.default_factory is list and not isinstance(value, list):
            raise InputFileError(path, f"field {where}.{f.name}={value!r} must be a list")
    return obj


def out_of_range(cfg: TrainConfig) -> str | None:
    """The first field of `cfg` out of range, else None: the config's own checks, and again after the
    command line's --max-steps / --max-minutes changed it (an override must not skip them)."""
    model, data_cfg, train = cfg.model, cfg.data, cfg.train
    checks = [("data.window", data_cfg.window >= 2), ("train.batch_size", train.batch_size >= 1),
              ("train.eval_every", train.eval_every >= 1), ("train.patience", train.patience >= 1),
              ("train.lr", train.lr > 0), ("train.betas", isinstance(train.betas, list) and len(train.betas) == 2
                             and all(isinstance(b, int | float) and 0 <= b < 1 for b in train.betas)),
              ("data.val_fraction", 0 <= data_cfg.val_fraction < 1), ("train.max_steps", train.max_steps >= 0),
              ("train.stop_at_step", train.stop_at_step >= 0), ("train.warmup_steps", train.warmup_steps >= 0),
              ("train.max_minutes", math.isfinite(train.max_minutes) and train.max_minutes >= 0),
              ("train.device (cpu, cuda or auto)", train.device in ("cpu", "cuda", "auto")),
              ("train.lr_schedule (constant or cosine)", train.lr_schedule in ("constant", "cosine")),
              ("train.lr_schedule = cosine needs train.max_steps",
               train.lr_schedule == "constant" or train.max_steps > 0),
              ("train.lr_final_fraction", 0 <= train.lr_final_fraction <= 1),
              ("data.augment_rotation_deg / augment_acc_std (>= 0, prosip60 or prosip63 inputs only)",
               data_cfg.augment_rotation_deg >= 0 and data_cfg.augment_acc_std >= 0
               and (model.input_layout in PROSIP60_PREFIX
                    or data_cfg.augment_rotation_deg == 0 == data_cfg.augment_acc_std)),
              ("train.select_on (val_loss or val_online_loss)", train.select_on in ("val_loss", "val_online_loss")),
              (f"data.window (the online terms and val_online_loss need >= {WINDOW_LENGTH} frames)",
               data_cfg.window >= WINDOW_LENGTH or (train.select_on == "val_loss" and model.lambda_online <= 0
                                                     and model.lambda_online_velocity <= 0))]
    return next((name for name, ok in checks if not ok), None)


def parse_config(data: dict[str, Any], path: Path) -> TrainConfig:
    unknown = sorted(set(data) - {"model", "data", "train"})
    if unknown:
        raise InputFileError(path, f"unknown section [{unknown[0]}] (expected [model], [data], [train])")
    model = _build(ModelConfig, data.get("model", {}), "model", path)
    raw_data = dict(data.get("data", {}))
    sources = [_build(SourceConfig, s, f"data.sources[{i}]", path) for i, s in enumerate(raw_data.pop("sources", []))]
    validation = [_build(SourceConfig, s, f"data.validation[{i}]", path)
                  for i, s in enumerate(raw_data.pop("validation", []))]
    data_cfg = _build(DataConfig, raw_data, "data", path)
    data_cfg.sources, data_cfg.validation = sources, validation
    train = _build(OptimConfig, data.get("train", {}), "train", path)
    if not sources:
        raise InputFileError(path, "no [[data.sources]] given")
    for i, src in enumerate([*sources, *validation]):
        if (src.path is None) == (src.generated is None):
            raise InputFileError(path, f"data source {src.name!r} (#{i}) needs exactly one of path or generated")
    cfg = TrainConfig(model=model, data=data_cfg, train=train, source_file=str(path))
    bad = out_of_range(cfg)
    if bad:
        raise InputFileError(path, f"field {bad} is out of range")
    return cfg


def load_config(path: str | Path) -> TrainConfig:
    path = Path(path)
    refuse_directory(path, "config file")
    if not path.is_file():
        raise InputFileError(path, "config file not found")
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputFileError(path, f"not valid TOML ({exc})") from None
    return parse_config(data, path)


def load_source(src: SourceConfig, config_path: str) -> list[ImuSequence]:
    if src.generated is not None:
        try:
            return generate_sequences(source=f"generated:{src.name}", **src.generated)
        except TypeError as exc:
            raise InputFileError(config_path, f"data source {src.name!r}: bad generated table ({exc})") from None
    path = Path(src.path)  # type: ignore[arg-type]
    if not path.is_file():
        raise InputFileError(path, f"dataset {src.name!r} (from {config_path}): cache file not found")
    try:
        from prosip.motion.cache import load_sequences
    except ImportError:
        raise ProsipError("the dataset cache reader prosip.motion.cache is not installed") from None
    sequences = [s for s in load_sequences(path, split=src.split) if src.name_contains in s.name]
    if not sequences and src.name_contains:
        raise InputFileError(path, f"dataset {src.name!r} (from {config_path}): no sequences in split {src.split!r}"
                                   f" whose name contains {src.name_contains!r}")
    return sequences


@dataclass
class Datasets:
    train: list[WindowSource]
    weights: list[float]
    val: list[WindowSource]
    summary: dict[str, Any]


def prepare_datasets(cfg: TrainConfig) -> Datasets:
    d = cfg.data
    layout, window = cfg.model.input_layout, d.window
    train, val, info = [], [], []
    for src in d.sources:
        sequences = load_source(src, cfg.source_file)
        if d.validation:
            train_seqs, val_seqs = sequences, []
        else:
            train_seqs, val_seqs = split_by_subject(sequences, d.val_subjects, d.val_fraction, cfg.train.seed)
        if not train_seqs:
            raise ProsipError(f"dataset {src.name!r}: no training sequences left after the validation split")
        source = WindowSource(src.name, train_seqs, window, layout)
        train.append(source)
        if val_seqs:
            val.append(WindowSource(f"{src.name}:val", val_seqs, window, layout))
        info.append({"name": src.name, "path": src.path, "split": src.split, "weight": src.weight,
                     "sequences": source.num_sequences, "frames": source.num_frames,
                     "val_subjects": sorted({s.subject for s in val_seqs})})
    for src in d.validation:
        val.append(WindowSource(f"{src.name}:val", load_source(src, cfg.source_file), window, layout))
    if not val:
        raise ProsipError(f"{cfg.source_file}: no validation data (set data.val_fraction, data.val_subjects "
                          "or [[data.validation]])")
    summary = {"sources": info, "val_frames": sum(v.num_frames for v in val)}
    return Datasets(train, [s.weight for s in d.sources], val, summary)


class Objective(nn.Module):
    """The training loss as a module, so DistributedDataParallel can wrap it."""

    def __init__(self, model: ProSIP):
        super().__init__()
        self.model = model

    def forward(self, x: torch.Tensor, y: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.model.loss(x, y)


@torch.no_grad()
def validate(model: ProSIP, val: list[WindowSource], max_windows: int, chunk: int = 256,
             device: torch.device | str = "cpu", online: bool = False) -> dict[str, float]:
    """Inference-path loss (decoded from the prior mean) and mean joint angle error over the reduced joints.

    With `online` (and windows of at least 26 frames) also the same for the online poses (index 20 of every
    26-frame sub-window, `ProSIP.online`, six times the work) and the error of their frame-to-frame change
    (`val_online_vel`).
    """
    model.eval()
    sums: dict[str, float] = {}
    count = 0
    per_source = max(1, max_windows // len(val))
    online_chunk = max(1, chunk // 8)
    for source in val:
        xs, ys = source.tiled_windows(per_source)
        with_online = online and xs.shape[1] >= WINDOW_LENGTH
        step = online_chunk if with_online else chunk
        for start in range(0, len(xs), step):
            x = torch.from_numpy(xs[start : start + step]).to(device)
            y = torch.from_numpy(ys[start : start + step]).to(device)
            pred = model(x)
            n = len(x)
            found = {"val_loss": reconstruction_error(pred, y), "val_angle": geodesic_angle(pred.double(), y.double()),
                     "val_joints_cm": 100.0 * (joint_positions(pred, model.bone_offsets)
                                               - joint_positions(y, model.bone_offsets)).norm(dim=-1).mean()}
            if with_online:
                poses = model.online(x)
                target = y[:, WINDOW_PAST : WINDOW_PAST + poses.shape[1]]
                found["val_online_loss"] = reconstruction_error(poses, target)
                found["val_online_angle"] = geodesic_angle(poses.double(), target.double())
                if poses.shape[1] > 1:
                    found["val_online_vel"] = reconstruction_error(poses.diff(dim=1), target.diff(dim=1))
            for k, v in found.items():
                sums[k] = sums.get(k, 0.0) + float(v.mean()) * n
            count += n
    model.train()
    result = {k: v / count for k, v in sums.items()}
    for k in [k for k in result if k.endswith("_angle")]:
        result[f"{k}_deg"] = math.degrees(result.pop(k))
    return result


def _device(name: str) -> torch.device:
    if name not in ("cpu", "cuda", "auto"):
        raise ProsipError(f"train.device={name!r} must be cpu, cuda or auto")
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name == "cuda":
        if not torch.cuda.is_available():
            raise ProsipError("train.device='cuda' but torch sees no CUDA device")
        return torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
    return torch.device("cpu")


def _distributed(device: torch.device) -> tuple[int, int]:
    """(rank, world size); joins the torchrun process group when there is one (nccl on GPUs, else gloo)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return (dist.get_rank(), world) if world > 1 else (0, 1)


def learning_rate(t: OptimConfig, step: int) -> float:
    """The learning rate of training step `step` (a pure function of the step, so --resume keeps it)."""
    warmup = min(1.0, (step + 1) / t.warmup_steps) if t.warmup_steps > 0 else 1.0
    if t.lr_schedule == "constant" or not t.max_steps:
        return warmup * t.lr
    progress = min(1.0, step / t.max_steps)
    final = t.lr * t.lr_final_fraction
    return warmup * (final + 0.5 * (t.lr - final) * (1.0 + math.cos(math.pi * progress)))


SHAPE_FIELDS = ("arch", "prior", "input_layout", "width", "lstm_hidden", "lstm_layers", "latent", "encoder_blocks",
                "mlp_layers")


def _seed_for(seed: int, rank: int, step: int) -> int:
    return int(np.random.SeedSequence([seed, rank, step, 7]).generate_state(1)[0])


def read_resume_checkpoint(path: Path, cfg: TrainConfig) -> dict[str, Any]:
    """The checkpoint `--resume` continues from, checked: a run's own (optimiser and trainer state), same [model]."""
    state = read_checkpoint(path)
    if "optimizer_state" not in state or not isinstance(state.get("trainer"), dict):
        raise InputFileError(path, "weights only (no optimiser state): use --init to start from it")
    if state.get("model_config") != cfg.model.to_dict():
        raise InputFileError(path, "checkpoint model does not match [model] of the config")
    return state


def read_init_checkpoint(path: Path, cfg: TrainConfig) -> dict[str, Any]:
    """The checkpoint `--init` starts from, checked: its network has the shape of [model] in the config."""
    state = read_checkpoint(path)
    theirs, ours = dict(state.get("model_config") or {}), cfg.model.to_dict()
    if any(theirs.get(k) != ours[k] for k in SHAPE_FIELDS):
        raise InputFileError(path, "checkpoint network does not have the shape of [model] in the config "
                                   f"({', '.join(k for k in SHAPE_FIELDS if theirs.get(k) != ours[k])} differ)")
    return state


def train(cfg: TrainConfig, resume: Path | None = None, progress: bool = True,
          init: Path | None = None) -> dict[str, Any]:
    """Run (or continue) a training; returns the summary also stored in the checkpoints."""
    device = _device(cfg.train.device)
    rank, world = _distributed(device)
    t = cfg.train
    if t.batch_size % world:
        raise ProsipError(f"train.batch_size={t.batch_size} is not divisible by the {world} processes")
    # CPU kernels are deterministic; on CUDA some (LSTM backward) are not, so only warn there.
    torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    out_dir = Path(t.out_dir)
    # the checkpoints are read and checked before the data loads (a wrong file fails at once)
    resumed = read_resume_checkpoint(resume, cfg) if resume is not None else None
    initial = read_init_checkpoint(init, cfg) if init is not None else None
    data = prepare_datasets(cfg)
    torch.manual_seed(t.seed)
    model = ProSIP(cfg.model).to(device)
    optimizer = torch.optim.Adamax(model.parameters(), lr=t.lr, betas=tuple(t.betas), weight_decay=t.weight_decay)
    trainer = {"step": 0, "best_val": math.inf, "best_step": 0, "evals_since_best": 0, "elapsed_s": 0.0,
               "frames": 0}
    if initial is not None:  # fine-tuning: the weights only; optimiser, step count and best-so-far start afresh
        theirs, ours = dict(initial.get("model_config") or {}), cfg.model.to_dict()
        model.load_state_dict(initial["model_state"])
        trainer["init"] = str(init)
        if cfg.model.anchor_sensors and not theirs.get("anchor_sensors", False):
            start_anchored_at_the_sensors(model)
        defaults = ModelConfig().to_dict()  # what a checkpoint from before a field was added trained with
        changed = sorted(k for k in ours if k not in SHAPE_FIELDS and theirs.get(k, defaults[k]) != ours[k])
        if changed and is_main_process():
            print(f"prosip-train: --init {init}: same network, new {', '.join(changed)} from the config")
    if resumed is not None:
        model.load_state_dict(resumed["model_state"])
        optimizer.load_state_dict(resumed["optimizer_state"])
        trainer.update(resumed["trainer"])
    objective: nn.Module = Objective(model)
    if world > 1:
        device_ids = [device] if device.type == "cuda" else None
        objective = nn.parallel.DistributedDataParallel(objective, device_ids=device_ids)
    batches = MixedBatches(data.train, data.weights, t.batch_size // world, seed=t.seed, rank=rank)
    is_main = rank == 0
    log_path = out_dir / "log.csv"
    if is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
    started = time.monotonic()
    elapsed_before = float(trainer["elapsed_s"])
    window_terms: dict[str, float] = {}
    window_steps = 0
    stop_reason = ""
    bar = progress_bar(total=t.max_steps or None, initial=int(trainer["step"]), disable=not (progress and is_main),
                       desc="prosip-train", unit="step", dynamic_ncols=True)

    def make_summary(reason: str) -> dict[str, Any]:
        return {"steps": int(trainer["step"]), "best_val_loss": float(trainer["best_val"]),
                "best_step": int(trainer["best_step"]), "stop_reason": reason, "world_size": world,
                "train_frames_seen": int(trainer["frames"]), "data": data.summary, "config": cfg.source_file,
                "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                "val_angle_deg": float(trainer.get("best_val_angle_deg", math.nan))}

    def save(name: str, reason: str) -> None:
        save_checkpoint(out_dir / name, model, config=cfg.to_dict(), optimizer_state=optimizer.state_dict(),
                        trainer=dict(trainer), summary=make_summary(reason))

    augment = cfg.data.augment_rotation_deg > 0 or cfg.data.augment_acc_std > 0
    # the online validation figures cost six forward passes a window: only for runs that train or select on them
    online_metrics = (t.select_on == "val_online_loss" or cfg.model.lambda_online > 0
                      or cfg.model.lambda_online_velocity > 0)
    model.train()
    while True:
        step = int(trainer["step"])
        if t.max_steps and step >= t.max_steps:
            stop_reason = "max_steps"
        elif t.stop_at_step and step >= t.stop_at_step:
            stop_reason = "stop_at_step"
        elif t.max_minutes and time.monotonic() - started >= 60 * t.max_minutes:  # this invocation's budget
            stop_reason = "max_minutes"
        if world > 1:  # every process must stop at the same step
            flag = torch.tensor([1.0 if stop_reason else 0.0], device=device)
            dist.all_reduce(flag, op=dist.ReduceOp.MAX)
            stop_reason = stop_reason or ("max_minutes" if flag.item() > 0 else "")
        if stop_reason:
            break
        x, y = batches.batch(step)
        x, y = x.to(device, non_blocking=True), y.to(device, non_blocking=True)
        torch.manual_seed(_seed_for(t.seed, rank, step))
        if augment:
            x = perturb_sensors(x, math.radians(cfg.data.augment_rotation_deg), cfg.data.augment_acc_std)
        for group in optimizer.param_groups:
            group["lr"] = learning_rate(t, step)
        terms = objective(x, y)
        optimizer.zero_grad(set_to_none=True)
        terms["total"].backward()
        optimizer.step()
        trainer["step"] = step + 1
        trainer["frames"] = int(trainer["frames"]) + x.shape[0] * x.shape[1] * world
        for k, v in terms.items():
            window_terms[k] = window_terms.get(k, 0.0) + float(v.detach())
        window_steps += 1
        bar.update(1)
        bar.set_postfix({k: f"{v.detach().item():.4g}" for k, v in terms.items()}, refresh=False)
        if trainer["step"] % t.eval_every == 0:
            stop = torch.tensor([0.0], device=device)
            if is_main:
                result = validate(model, data.val, cfg.data.val_max_windows, device=device, online=online_metrics)
                improved = result[t.select_on] < trainer["best_val"]
                if improved:
                    trainer.update(best_val=result[t.select_on], best_step=trainer["step"], evals_since_best=0,
                                   best_val_angle_deg=result["val_angle_deg"])
                else:
                    trainer["evals_since_best"] = int(trainer["evals_since_best"]) + 1
                trainer["elapsed_s"] = elapsed_before + time.monotonic() - started
                row = {"step": trainer["step"], "elapsed_s": round(trainer["elapsed_s"], 2),
                       "lr": learning_rate(t, int(trainer["step"]) - 1),
                       **{f"train_{k}": v / window_steps for k, v in window_terms.items()}, **result,
                       "best_val_loss": trainer["best_val"]}
                _append_csv(log_path, row)
                if improved:
                    save("best.pt", "best_so_far")
                save("last.pt", "running")
                if t.keep_checkpoints:
                    save(f"step{trainer['step']}.pt", "kept")
                bar.write(f"step {trainer['step']}: val_loss {result['val_loss']:.4f}, "
                          f"val angle {result['val_angle_deg']:.2f} deg" + (" (best)" if improved else ""))
                if trainer["evals_since_best"] >= t.patience:
                    stop[0] = 1.0
            window_terms, window_steps = {}, 0
            if world > 1:
                dist.broadcast(stop, src=0)
            if stop.item() > 0:
                stop_reason = "early_stopping"
                break
    bar.close()
    trainer["elapsed_s"] = elapsed_before + time.monotonic() - started
    summary = make_summary(stop_reason)
    if is_main:
        save("last.pt", stop_reason)
        if not (out_dir / "best.pt").exists():
            save("best.pt", stop_reason)  # no validation yet: the last weights are the best we have
    if world > 1:
        dist.barrier()
    return summary


@torch.no_grad()
def start_anchored_at_the_sensors(model: ProSIP) -> None:
    """Zero the output rows of the sensored bones: a network trained without anchoring then starts
    out copying those bones' sensors (its old absolute outputs would be read as corrections)."""
    from prosip.models.network import ANCHORED_OUTPUTS

    out = model.decoder.mlp.output
    for joint in ANCHORED_OUTPUTS:
        out.weight[6 * joint : 6 * joint + 6] = 0.0
        out.bias[6 * joint : 6 * joint + 6] = 0.0


def is_main_process() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def _append_csv(path: Path, row: dict[str, Any]) -> None:
    new = not path.exists()
    with path.open("a", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


@cli_entry("prosip-train")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prosip-train", description="Train ProSIP from a TOML config.")
    add_version_argument(parser)
    parser.add_argument("--config", type=Path, required=True, help="training config (TOML)")
    parser.add_argument("--out", type=Path, help="output folder (overrides train.out_dir)")
    parser.add_argument("--resume", nargs="?", const="last", metavar="CHECKPOINT",
                        help="continue from CHECKPOINT (default: OUT/last.pt)")
    parser.add_argument("--init", type=Path, metavar="CHECKPOINT",
                        help="start from CHECKPOINT's weights (fine-tuning, e.g. on other data): new optimiser, "
                             "step 0, fresh early stopping")
    parser.add_argument("--max-steps", type=non_negative_int,
                        help="stop after this many steps in total (overrides train.max_steps; 0: no limit, "
                             "until early stopping)")
    parser.add_argument("--max-minutes", type=non_negative_float,
                        help="stop cleanly after this wall time of this invocation (overrides train.max_minutes; "
                             "0: no cap)")
    parser.add_argument("--seed", type=int, help="seed of the weights and batches (overrides train.seed)")
    parser.add_argument("--threads", type=positive_int, help="torch CPU threads per process (default: torch's)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    args = parser.parse_args(argv)
    cfg = load_config(args.config)
    if args.out is not None:
        cfg.train.out_dir = str(args.out)
    if args.max_steps is not None:
        cfg.train.max_steps = args.max_steps
    if args.max_minutes is not None:
        cfg.train.max_minutes = args.max_minutes
    bad = out_of_range(cfg)
    if bad:  # e.g. --max-steps 0 (no limit) with a cosine schedule, which needs one
        given = [f"{opt} {value:g}" for opt, value in (("--max-steps", args.max_steps),
                                                      ("--max-minutes", args.max_minutes)) if value is not None]
        raise ProsipError(f"{' '.join(given)} with {args.config}: field {bad} is out of range")
    if args.seed is not None:
        cfg.train.seed = args.seed
    if args.threads:
        torch.set_num_threads(args.threads)
    resume = None
    if args.resume is not None and args.init is not None:
        raise ProsipError("--resume continues a run and --init starts a new one from weights: give one of them")
    if args.resume is not None:
        resume = Path(cfg.train.out_dir) / "last.pt" if args.resume == "last" else Path(args.resume)
    check_output_folder(cfg.train.out_dir, "the training run")  # before training, not after it
    summary = train(cfg, resume=resume, progress=not args.no_progress, init=args.init)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"prosip-train: {summary['stop_reason']} after {summary['steps']} steps; best val_loss "
              f"{summary['best_val_loss']:.4f} at step {summary['best_step']}; checkpoints in {cfg.train.out_dir}")
    if dist.is_initialized():
        dist.destroy_process_group()
    return 0


if __name__ == "__main__":  # torchrun --nproc_per_node=2 -m prosip.models.train --config FILE
    raise SystemExit(main())
