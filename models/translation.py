"""The translation network, its training and its ONNX export (prosip-train-translation, prosip-export-translation).

A separate stage from the pose model (prosip.translation describes the fusion): a BiLSTM on the same
20/1/5 window of IMU readings, ``transpose72`` features (conventions §4: root-relative readings plus the
pelvis sensor's own acceleration and orientation), two heads per time step:

    contact  (2): left/right foot-contact logits (sigmoid in the exported graph)
    velocity (3): the pelvis velocity in the pelvis sensor's frame, R_5ᵀ v, m/s

Ground truth comes from any prepared cache (prosip.motion.cache): the mocap root trajectory ``trans``
gives the velocity, forward kinematics of the true pose on the built-in body (the body the synthetic IMUs
were made with) gives the feet, contact = foot low and slow (prosip.translation.contact_labels).
Sequences without a trajectory (DIP-IMU: all zeros) are left out.

Training is on CPU in minutes: random windows of 26 frames, a random heading per window (a turn about
y changes only R_5 among the features, never the targets), AdamW with a cosine schedule. Batches are a
pure function of (seed, step), ``last.pt`` is written atomically every 250 steps (TrainOptions.checkpoint_every),
at the end, at the wall-time cap (``--minutes``) and on Ctrl-C, and ``--resume`` continues exactly where the
run stopped.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from prosip import skeleton
from prosip.cli import add_version_argument, positive_float, positive_int
from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.features import normalize_imu, num_features
from prosip.models import streaming
from prosip.models.export import checkpoint_training_summary
from prosip.outputs import atomic_output, check_output_file, check_output_folder
from prosip.skeleton import FPS, ROOT_SENSOR
from prosip.translation import (
    TRANSLATION_METADATA_KEY,
    TranslationContract,
    contact_labels,
    floor_height,
    has_trajectory,
    root_velocity_targets,
)
from prosip.types import ImuSequence

CHECKPOINT_FORMAT = "prosip-translation-checkpoint"
CHECKPOINT_VERSION = 1
LAYOUT = "transpose72"
OPSET = 18
#: Weight of the read-index (frame 20) terms relative to the mean over the window.
READ_INDEX_WEIGHT = 1.0
#: Spans (frames ending at the read index) of the accumulated-displacement loss (TransPose's B2 loss).
CUMULATIVE_SPANS = (5, 10, 20)


@dataclass
class TranslationNetConfig:
    width: int = 48
    hidden: int = 48
    layers: int = 2
    input_layout: str = LAYOUT
    #: Past frames in the window (the future is always the pose model's 5, so both read the same frame).
    window_past: int = skeleton.WINDOW_PAST

    @property
    def window(self) -> int:
        return self.window_past + 1 + skeleton.WINDOW_FUTURE

    @property
    def input_features(self) -> int:
        return num_features(self.input_layout)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


TINY_CONFIG = {"width": 16, "hidden": 8, "layers": 1}


class TranslationNet(nn.Module):
    """IMU window [B, T, F] -> contact logits [B, T, 2] and root-frame velocity [B, T, 3] (m/s)."""

    def __init__(self, cfg: TranslationNetConfig):
        super().__init__()
        self.cfg = cfg
        self.embed = nn.Sequential(nn.Linear(cfg.input_features, cfg.width), nn.ReLU())
        self.lstm = nn.LSTM(cfg.width, cfg.hidden, num_layers=cfg.layers, batch_first=True, bidirectional=True)
        self.head = nn.Linear(2 * cfg.hidden, 5)

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.head(self.lstm(self.embed(x))[0])
        return out[..., :2], out[..., 2:]


# --- data ------------------------------------------------------------------------------------------
@dataclass
class TranslationExamples:
    """Per sequence: features (N, F), contact (N, 2), root-frame velocity (N, 3)."""

    features: list[np.ndarray]
    contact: list[np.ndarray]
    velocity: list[np.ndarray]
    skipped: int = 0

    @property
    def frames(self) -> int:
        return int(sum(len(f) for f in self.features))


def build_examples(sequences: list[ImuSequence], window: int = skeleton.WINDOW_LENGTH,
                   body=None) -> TranslationExamples:
    """Network inputs and targets of every sequence with a root trajectory and at least one window."""
    from prosip.motion.body import builtin_body

    body = body or builtin_body()
    out = TranslationExamples([], [], [])
    for seq in sequences:
        if len(seq) < window or not has_trajectory(seq):
            out.skipped += 1
            continue
        _, world = body.forward(seq.pose, seq.trans)
        world[..., 1] -= floor_height(world)
        out.features.append(normalize_imu(seq.ori, seq.acc, LAYOUT))
        out.contact.append(contact_labels(world, seq.fps).astype(np.float32))
        out.velocity.append(root_velocity_targets(seq.trans, seq.ori[:, ROOT_SENSOR], seq.fps).astype(np.float32))
    return out


def _yaw(angles: np.ndarray) -> np.ndarray:
    c, s = np.cos(angles), np.sin(angles)
    rot = np.zeros((len(angles), 3, 3), dtype=np.float32)
    rot[:, 0, 0], rot[:, 0, 2], rot[:, 1, 1], rot[:, 2, 0], rot[:, 2, 2] = c, s, 1.0, -s, c
    return rot


def window_batch(data: TranslationExamples, rng: np.random.Generator, count: int, window: int,
                 turn: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`count` random windows (x [B, L, F], contact [B, L, 2], velocity [B, L, 3]), optionally turned about y."""
    starts = np.array([len(f) - window + 1 for f in data.features])
    cumulative = np.cumsum(starts)
    flat = rng.integers(0, cumulative[-1], size=count)
    seq = np.searchsorted(cumulative, flat, side="right")
    offset = flat - np.concatenate([[0], cumulative[:-1]])[seq]
    span = np.arange(window)
    x = np.stack([data.features[i][o + span] for i, o in zip(seq, offset, strict=True)])
    c = np.stack([data.contact[i][o + span] for i, o in zip(seq, offset, strict=True)])
    v = np.stack([data.velocity[i][o + span] for i, o in zip(seq, offset, strict=True)])
    if turn:  # transpose72's last 9 values are R_5 (row-major); a heading change is Rot_y · R_5
        root = x[..., 63:72].reshape(count, window, 3, 3)
        x = x.copy()
        x[..., 63:72] = np.einsum("bij,btjk->btik", _yaw(rng.uniform(-np.pi, np.pi, count)), root).reshape(
            count, window, 9)
    return x, c, v


def merged(parts: list[TranslationExamples]) -> TranslationExamples:
    out = TranslationExamples([], [], [])
    for part in parts:
        for name in ("features", "contact", "velocity"):
            getattr(out, name).extend(getattr(part, name))
        out.skipped += part.skipped
    return out


def mixed_window_batch(parts: list[TranslationExamples], weights: tuple[float, ...], rng: np.random.Generator,
                       count: int, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`count` windows drawn from the datasets at a fixed ratio (as the pose model's batches), not by size."""
    from prosip.models.data import split_counts

    drawn = [window_batch(part, rng, n, window) for part, n in zip(parts, split_counts(count, weights), strict=True)
             if n > 0]
    return tuple(np.concatenate([d[k] for d in drawn]) for k in range(3))  # type: ignore[return-value]


def tiled_batches(data: TranslationExamples, window: int, max_windows: int = 4096):
    """Deterministic validation windows: non-overlapping, evenly thinned to at most `max_windows`."""
    pairs = [(i, s) for i, f in enumerate(data.features) for s in range(0, len(f) - window + 1, window)]
    if len(pairs) > max_windows:
        keep = np.linspace(0, len(pairs) - 1, max_windows).round().astype(int)
        pairs = [pairs[k] for k in keep]
    span = np.arange(window)
    x = np.stack([data.features[i][s + span] for i, s in pairs])
    c = np.stack([data.contact[i][s + span] for i, s in pairs])
    v = np.stack([data.velocity[i][s + span] for i, s in pairs])
    return x, c, v


# --- loss ------------------------------------------------------------------------------------------
def _cumulative_term(err: torch.Tensor, index: int, span: int) -> torch.Tensor:
    """Squared accumulated-displacement error (m², batch mean) of the `span` frames ending at `index`, over the span.

    A read index with fewer than `span` frames up to it (``--window-past`` under 19) sums the frames
    there are, from the window's first, and divides by their count.
    """
    start = max(0, index + 1 - span)
    return err[:, start : index + 1].sum(dim=1).div(FPS).square().sum(-1).mean() / (index + 1 - start)


def translation_loss(net: TranslationNet, x: torch.Tensor, contact: torch.Tensor, velocity: torch.Tensor,
                     index: int = skeleton.WINDOW_PAST, spans: tuple[int, ...] = CUMULATIVE_SPANS,
                     outputs: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """Contact BCE + velocity MSE (every step, and again at the read index) + the accumulated displacement.
    `outputs`: `net(x)` when the caller has them already."""
    logits, pred = outputs if outputs is not None else net(x)
    bce = nn.functional.binary_cross_entropy_with_logits
    contact_loss = bce(logits, contact) + READ_INDEX_WEIGHT * bce(logits[:, index], contact[:, index])
    err = pred - velocity
    velocity_loss = err.square().mean() + READ_INDEX_WEIGHT * err[:, index].square().mean()
    cumulative = sum(_cumulative_term(err, index, n) for n in spans)
    total = contact_loss + velocity_loss + 10.0 * cumulative
    return {"loss": total, "contact": contact_loss, "velocity": velocity_loss, "cumulative": cumulative}


# --- the streaming graph's schedule, for training -----------------------------------------------------
def stream_outputs(net: TranslationNet, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """What the streaming graph (`build_translation_stream_graph`) outputs for frames 0 … L-6 of sequences x
    [B, L, F] started from a zero state: contact logits [B, L-5, 2] and velocity [B, L-5, 3].

    The windowed network restarts every direction at its window's edge; the streaming graph keeps each
    layer's forward state over the whole stream and runs the backward directions over the 6 frames t … t+5
    of each output frame t (prosip.models.streaming). So layer 1's forward pass runs over the sequence once,
    its backward pass over every 6-frame window; layer 2's kept forward pass over the frames t, each with the
    backward output its own window gave it; layer 2's backward pass over every window again.
    """
    e = net.embed(x)
    batch, outputs = e.shape[0], e.shape[1] - streaming.SPAN + 1
    lstm = net.lstm
    if net.cfg.layers == 1:
        kept = streaming.forward(lstm, 0, e)[:, :outputs]
        ahead = streaming.backward(lstm, 0, streaming.windows(e))[:, 0].reshape(batch, outputs, -1)
    elif net.cfg.layers == 2:
        fwd1 = streaming.forward(lstm, 0, e)
        in2 = torch.cat([streaming.windows(fwd1), streaming.backward(lstm, 0, streaming.windows(e))], dim=-1)
        kept = streaming.forward(lstm, 1, in2[:, 0].reshape(batch, outputs, -1))
        ahead = streaming.backward(lstm, 1, in2)[:, 0].reshape(batch, outputs, -1)
    else:
        raise ProsipError(f"the streaming schedule covers 1 or 2 LSTM layers, not {net.cfg.layers}")
    out = net.head(torch.cat([kept, ahead], dim=-1))
    return out[..., :2], out[..., 2:]


def _span_terms(err: torch.Tensor, span: int) -> torch.Tensor:
    """Squared accumulated-displacement error (m²) of every `span` consecutive outputs, over the span (the
    streaming schedule's consecutive outputs are the stream's own, so every span of them is one the root takes)."""
    total = torch.cat([err.new_zeros(err.shape[0], 1, 3), err.cumsum(dim=1)], dim=1)
    return (total[:, span:] - total[:, :-span]).div(FPS).square().sum(-1).mean() / span


def stream_translation_loss(net: TranslationNet, x: torch.Tensor, contact: torch.Tensor, velocity: torch.Tensor,
                            burn_in: int, spans: tuple[int, ...] = CUMULATIVE_SPANS,
                            outputs: tuple[torch.Tensor, torch.Tensor] | None = None) -> dict[str, torch.Tensor]:
    """`translation_loss` on the streaming schedule: every output frame after the first `burn_in` is a read
    index (so it carries both of the window loss's weights), and the accumulated displacement covers every
    span of consecutive outputs. `outputs`: `stream_outputs(net, x)` when the caller has them already."""
    logits, pred = outputs if outputs is not None else stream_outputs(net, x)
    end = pred.shape[1]
    logits, pred = logits[:, burn_in:], pred[:, burn_in:]
    weight = 1.0 + READ_INDEX_WEIGHT
    contact_loss = weight * nn.functional.binary_cross_entropy_with_logits(logits, contact[:, burn_in:end])
    err = pred - velocity[:, burn_in:end]
    velocity_loss = weight * err.square().mean()
    cumulative = sum(_span_terms(err, n) for n in spans if n <= err.shape[1])
    total = contact_loss + velocity_loss + 10.0 * cumulative
    return {"loss": total, "contact": contact_loss, "velocity": velocity_loss, "cumulative": cumulative}


@torch.no_grad()
def validate(net: TranslationNet, batches: tuple[np.ndarray, np.ndarray, np.ndarray],
             index: int = skeleton.WINDOW_PAST, spans: tuple[int, ...] = CUMULATIVE_SPANS,
             stream: bool = False) -> dict[str, float]:
    """Loss terms, contact accuracy and velocity RMSE at the read index of each window, or (`stream`: the
    streaming schedule) at every output after the first `index` of each sequence."""
    net.eval()
    x, c, v = (torch.from_numpy(a) for a in batches)
    terms: dict[str, float] = {}
    logits_all, pred_all, contact_all, velocity_all = [], [], [], []
    chunk = 32 if stream else 512
    for start in range(0, len(x), chunk):
        sl = slice(start, start + chunk)
        if not stream:
            outputs = net(x[sl])
            parts = translation_loss(net, x[sl], c[sl], v[sl], index, spans, outputs)
            logits, pred = (t[:, index] for t in outputs)
            contact, velocity = c[sl, index], v[sl, index]
        else:
            outputs = stream_outputs(net, x[sl])
            parts = stream_translation_loss(net, x[sl], c[sl], v[sl], index, spans, outputs)
            logits, pred = (t[:, index:].flatten(0, 1) for t in outputs)
            end = index + len(logits) // len(x[sl])
            contact, velocity = c[sl, index:end].flatten(0, 1), v[sl, index:end].flatten(0, 1)
        for k, val in parts.items():
            terms[k] = terms.get(k, 0.0) + float(val) * len(x[sl])
        logits_all.append(logits)
        pred_all.append(pred)
        contact_all.append(contact)
        velocity_all.append(velocity)
    net.train()
    out = {k: val / len(x) for k, val in terms.items()}
    predicted = torch.cat(logits_all) > 0
    truth = torch.cat(contact_all) > 0.5
    out["contact_accuracy"] = float((predicted == truth).float().mean())
    out["velocity_rmse_m_s"] = float((torch.cat(pred_all) - torch.cat(velocity_all)).square().sum(-1).mean().sqrt())
    return out


# --- checkpoints -----------------------------------------------------------------------------------
def save_checkpoint(path: Path, net: TranslationNet, **extra: Any) -> None:
    """Write the network and `extra` atomically (the pose checkpoints' save_state)."""
    from prosip.models.checkpoint import save_state

    state = {"format": CHECKPOINT_FORMAT, "format_version": CHECKPOINT_VERSION, "model_config": net.cfg.to_dict(),
             "model_state": net.state_dict(), **extra}
    save_state(path, state, "a translation checkpoint")


def read_checkpoint(path: Path) -> dict[str, Any]:
    from prosip.models.checkpoint import read_checkpoint as read_any

    return read_any(path, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, kind="translation")


def load_net(path: Path) -> tuple[TranslationNet, dict[str, Any]]:
    state = read_checkpoint(path)
    try:
        net = TranslationNet(TranslationNetConfig(**state["model_config"]))
        net.load_state_dict(state["model_state"])
    except (KeyError, TypeError, RuntimeError) as exc:
        raise InputFileError(path, f"checkpoint does not describe a translation network "
                                   f"({str(exc).splitlines()[0][:160]})") from None
    return net.eval(), state


# --- export ----------------------------------------------------------------------------------------
def export_translation(net: TranslationNet, path: str | Path, training: dict[str, Any] | None = None,
                       graph: str = "window") -> TranslationContract:
    """The deploy graph with its contract: "window" ([batch, 26, 72] -> contact [batch, 1, 2], velocity
    [batch, 1, 3]) or "stream" (`build_translation_stream_graph`: one frame and the kept state)."""
    import onnx

    if graph not in ("window", "stream"):
        raise ProsipError(f"unknown translation graph {graph!r} (expected window or stream)")
    path = Path(path)
    stream = None
    if graph == "stream":
        stream = {"states": [{"input": name, "output": f"{name}_out", "shape": shape, "init": "zeros"}
                             for name, shape in stream_state_shapes(net.cfg).items()],
                  "warmup_frames": net.cfg.window_past}
    contract = TranslationContract(input_layout=net.cfg.input_layout, model=net.cfg.to_dict(), training=training or {},
                                   window_past=net.cfg.window_past, output_time_index=net.cfg.window_past,
                                   graph=f"translation_{graph}", stream=stream,
                                   input_name=STREAM_INPUT if stream else WINDOW_INPUT)
    contract.validate(str(path))
    proto = (build_translation_stream_graph(net) if graph == "stream"
             else build_translation_window_graph(net, contract.output_time_index))
    with atomic_output(path, "an ONNX model") as tmp:  # a full disk keeps the previous export
        entry = proto.metadata_props.add()
        entry.key, entry.value = TRANSLATION_METADATA_KEY, contract.to_json()
        onnx.save(proto, str(tmp))
    return contract


#: The window graph's input ([batch, 26, F]) and the streaming graph's frame input (time-major [n, 1, F]).
WINDOW_INPUT = "imu"
STREAM_INPUT = "imu_frames"


def stream_state_shapes(cfg: TranslationNetConfig) -> dict[str, list[int]]:
    """The streaming graph's kept tensors: the newest 5 frames' embeddings (and, with 2 layers, the first
    layer's forward outputs), and each layer's forward state (h, c)."""
    ahead = skeleton.WINDOW_FUTURE
    shapes = {"embed_ring": [ahead, 1, cfg.width]}
    if cfg.layers == 2:
        shapes["fwd1_ring"] = [ahead, 1, cfg.hidden]
    for layer in range(1, cfg.layers + 1):
        shapes[f"l{layer}_h"] = [1, 1, cfg.hidden]
        shapes[f"l{layer}_c"] = [1, 1, cfg.hidden]
    return shapes


def build_translation_stream_graph(net: TranslationNet):
    """The streaming form of the translation network, node by node (the pose model's, models/stream_graph.py):
    the first layer's forward state kept from frame to frame, its backward pass over the 6 newest frames, the
    last layer forward up to the output frame t = h - 5 (kept) and backward over h … t, the head at t.
    Inputs `imu_frames` [n, 1, F] and the kept tensors; outputs contact [1, 1, 2] (sigmoid), velocity
    [1, 1, 3], then `<name>_out` for every kept tensor. With n > 1 the kept passes run over all n frames
    (a catch-up, or a fresh start on copies of the first frame)."""
    from onnx import TensorProto, helper

    from prosip.models.deploy_graph import _GraphBuilder
    from prosip.models.stream_graph import one_direction

    cfg = net.eval().cfg
    if cfg.layers not in (1, 2):
        raise ProsipError(f"the streaming translation graph covers 1 or 2 LSTM layers, not {cfg.layers}")
    ahead, span, end = skeleton.WINDOW_FUTURE, skeleton.WINDOW_FUTURE + 1, 1 << 30
    g = _GraphBuilder()
    weights: dict = {}
    lstm = net.lstm

    def cat(parts: list[str], axis: int, name: str) -> str:
        return g.op("Concat", parts, axis=axis, name=name)

    with torch.no_grad():
        linear = net.embed[0]
        e = g.op("Relu", [g.linear(STREAM_INPUT, linear.weight, linear.bias, "embed")])  # [n, 1, W]
        seq = cat(["embed_ring", e], 0, "embeds")  # [5 + n, 1, W], ending at frame h
        kept = {"embed_ring_out": seq}
        if cfg.layers == 2:
            fwd1_new, h1, c1 = one_direction(g, weights, e, lstm, 0, False, "l0f", ("l1_h", "l1_c"))
            fwd1 = cat(["fwd1_ring", fwd1_new], 0, "fwd1")
            bwd1, _, _ = one_direction(g, weights, seq, lstm, 0, True, "l0r")
            kept.update({"fwd1_ring_out": fwd1, "l1_h_out": h1, "l1_c_out": c1})
            seq = cat([fwd1, bwd1], 2, "in2")
        top = cfg.layers - 1
        _, top_h, top_c = one_direction(g, weights, g.time_slice(seq, 0, -ahead, "top.to_t"), lstm, top, False,
                                        f"l{top}f", (f"l{cfg.layers}_h", f"l{cfg.layers}_c"))  # up to t: kept
        _, back_h, _ = one_direction(g, weights, g.time_slice(seq, -span, end, "top.span"), lstm, top, True,
                                     f"l{top}r")  # h … t
        kept.update({f"l{cfg.layers}_h_out": top_h, f"l{cfg.layers}_c_out": top_c})
        out = g.linear(cat([top_h, back_h], 2, "features"), net.head.weight, net.head.bias, "head")  # [1, 1, 5]
    shapes = stream_state_shapes(cfg)
    for name, shape in shapes.items():
        source = kept[f"{name}_out"]
        if name.endswith("_ring"):  # the newest frames only
            start, stop = g.const(f"{name}.start", np.array([-shape[0]], np.int64)), g.const(
                f"{name}.end", np.array([end], np.int64))
            g.nodes.append(helper.make_node("Slice", [source, start, stop, g.const(f"{name}.axis",
                                                                                    np.array([0], np.int64))],
                                            [f"{name}_out"], name=f"{name}.slice"))
        else:
            g.nodes.append(helper.make_node("Identity", [source], [f"{name}_out"], name=f"{name}.keep"))

    def info(name: str, shape: list):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)

    inputs = [info(STREAM_INPUT, ["frames", 1, cfg.input_features]), *[info(n, s) for n, s in shapes.items()]]
    outputs = [info("contact", [1, 1, 2]), info("velocity", [1, 1, 3]),
               *[info(f"{n}_out", s) for n, s in shapes.items()]]
    return _with_heads(g, out, "prosip_translation_stream", inputs, outputs)


def build_translation_window_graph(net: TranslationNet, index: int):
    """The exported window graph, node by node (as the pose model's deploy graph, models/deploy_graph.py):
    input `imu` [batch, window, F] -> `contact` [batch, 1, 2] (sigmoid) and `velocity` [batch, 1, 3], the
    network read at window index `index` only. Less work than the whole network: the last BiLSTM layer runs
    forward over steps 0..index and backward over the last step..index (its output is needed at one step), the
    head at that step. The same function as the export traced before, in 18 nodes instead of its 73 (2 layers):
    no shape arithmetic for zero initial states (an ONNX LSTM starts from zeros), the last layer's backward pass
    an LSTM node's own reverse direction instead of a flip. The daemon runs this graph once per frame, and each
    node costs it a fixed overhead whatever it computes (docs/PERFORMANCE.md)."""
    from onnx import TensorProto, helper

    from prosip.models.deploy_graph import _GraphBuilder

    cfg = net.eval().cfg
    g = _GraphBuilder()
    lstm, top = net.lstm, net.cfg.layers - 1
    with torch.no_grad():
        x = g.op("Transpose", [WINDOW_INPUT], perm=[1, 0, 2], name="time_major")  # [T, B, F]
        linear = net.embed[0]
        seq = g.op("Relu", [g.linear(x, linear.weight, linear.bias, "embed")], name="embed.relu")  # [T, B, W]
        for layer in range(top):  # the lower layers, both directions over the whole window
            y, _ = g.lstm(seq, lstm, layer, f"l{layer}")  # [T, 2, B, H]
            seq = g.both_directions(y, 2 * cfg.hidden, f"l{layer}")  # [T, B, 2H]
        _, forward_h = g.lstm(g.time_slice(seq, 0, index + 1, "top.to_t"), lstm, top, f"l{top}f", "forward")
        _, reverse_h = g.lstm(g.time_slice(seq, index, 1 << 30, "top.from_t"), lstm, top, f"l{top}r", "reverse")
        features = g.op("Concat", [forward_h, reverse_h], axis=2, name="features")  # [1, B, 2H]
        out = g.op("Transpose", [g.linear(features, net.head.weight, net.head.bias, "head")], perm=[1, 0, 2],
                   name="batch_major")  # [B, 1, 5]
    inputs = [helper.make_tensor_value_info(WINDOW_INPUT, TensorProto.FLOAT, ["batch", cfg.window, cfg.input_features])]
    outputs = [helper.make_tensor_value_info("contact", TensorProto.FLOAT, ["batch", 1, 2]),
               helper.make_tensor_value_info("velocity", TensorProto.FLOAT, ["batch", 1, 3])]
    return _with_heads(g, out, "prosip_translation_window", inputs, outputs)


def _with_heads(g, out: str, name: str, inputs: list, outputs: list):
    """Both translation graphs' ending: the head's five channels `out` [..., 5] split into `contact` (through a
    sigmoid) and `velocity`, then the checked model."""
    import onnx
    from onnx import helper

    axis = g.const("out.axis", np.array([2], np.int64))

    def channels(start: int, stop: int, tag: str) -> list[str]:
        return [out, g.const(f"{tag}.start", np.array([start], np.int64)),
                g.const(f"{tag}.stop", np.array([stop], np.int64)), axis]

    g.nodes += [helper.make_node("Sigmoid", [g.op("Slice", channels(0, 2, "contact"), name="contact.slice")],
                                 ["contact"], name="contact"),
                helper.make_node("Slice", channels(2, 5, "velocity"), ["velocity"], name="velocity")]
    graph = helper.make_graph(g.nodes, name, inputs, outputs, g.initializers)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="prosip-export-translation")
    proto.ir_version = 8
    onnx.checker.check_model(proto)
    return proto


def build_tiny_translation_onnx(path: str | Path, seed: int = 0, window_past: int = skeleton.WINDOW_PAST,
                                graph: str = "window") -> TranslationContract:
    """A tiny translation network with seeded random weights, exported (pipeline tests)."""
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        net = TranslationNet(TranslationNetConfig(**TINY_CONFIG, window_past=window_past))
    return export_translation(net, path, training={"note": "random weights, not trained", "seed": seed}, graph=graph)


# --- training --------------------------------------------------------------------------------------
@dataclass
class TrainOptions:
    cache: str | tuple[str, ...]  # one prepared cache, or several (their train splits pooled)
    out_dir: str
    steps: int = 10000
    batch: int = 128
    lr: float = 2e-3
    weight_decay: float = 1e-4
    seed: int = 0
    val_subjects: tuple[str, ...] = ()
    val_fraction: float = 0.15
    minutes: float | None = None
    stop_after: int | None = None  # steps of this invocation (then resume), like the wall-time cap but exact
    checkpoint_every: int = 250
    eval_every: int = 250
    window_past: int = skeleton.WINDOW_PAST
    width: int = TranslationNetConfig.width  # the network's input layer and LSTM sizes (TranslationNetConfig)
    hidden: int = TranslationNetConfig.hidden
    threads: int | None = 1  # measured: one thread is ~10x faster than two on a busy 2-core machine
    #: Validation from this split of every cache (e.g. "val", prosip-prepare's per-dataset split) instead
    #: of `val_subjects` / `val_fraction` of the train split.
    val_split: str | None = None
    #: Share of each cache in every batch (one per cache; None: windows drawn in proportion to each cache's size).
    weights: tuple[float, ...] | None = None
    #: Train on sequences of this many frames on the streaming graph's schedule (`stream_outputs`: the forward
    #: states kept over the whole sequence, the loss on every output after the first `window_past`), for a
    #: network exported with ``--graph stream``; None: 26-frame windows for the windowed graph.
    sequence: int | None = None
    #: Spans (frames) of the accumulated-displacement loss.
    spans: tuple[int, ...] = CUMULATIVE_SPANS
    #: Start from this translation checkpoint's weights (same network sizes) instead of a random initialisation.
    init: str | None = None

    @property
    def window(self) -> int:
        """Frames per training example: the sequence, or the network's window."""
        return self.sequence or self.window_past + 1 + skeleton.WINDOW_FUTURE

    @property
    def caches(self) -> tuple[str, ...]:
        return (self.cache,) if isinstance(self.cache, str) else tuple(self.cache)


def _lr(options: TrainOptions, step: int) -> float:
    warmup = min(200, max(1, options.steps // 10))
    if step < warmup:
        return options.lr * (step + 1) / warmup
    progress = (step - warmup) / max(1, options.steps - warmup)
    return options.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * min(1.0, progress))))


def load_training_data(options: TrainOptions) -> tuple[list[TranslationExamples], TranslationExamples, dict[str, Any]]:
    """Train examples per cache; validation (pooled) from each cache's `val_split`, else held-out subjects."""
    from prosip.models.data import split_by_subject
    from prosip.motion.cache import cache_summary, load_sequences

    window = options.window
    if options.sequence is not None and options.sequence < options.window_past + skeleton.WINDOW_FUTURE + 2:
        raise ProsipError(f"sequence {options.sequence}: a streaming sequence needs at least "
                          f"{options.window_past + skeleton.WINDOW_FUTURE + 2} frames ({options.window_past} of "
                          f"burn-in, 2 outputs, {skeleton.WINDOW_FUTURE} of look-ahead)")
    if options.weights is not None and len(options.weights) != len(options.caches):
        raise ProsipError(f"{len(options.weights)} weights for {len(options.caches)} caches: give one per cache")
    train_parts, val_seqs, per_cache = [], [], {}
    if options.val_subjects:  # a typo would validate on a random share instead, without a word
        subjects = {s for cache in options.caches
                    for s in cache_summary(cache)["splits"].get("train", {}).get("subjects", [])}
        unknown = [s for s in options.val_subjects if s not in subjects]
        if unknown:
            raise ProsipError(f"--val-subjects: subject(s) {', '.join(unknown)} not in the train split of "
                              f"{', '.join(options.caches)} (subjects: {', '.join(sorted(subjects)) or 'none'})")
    for cache in options.caches:
        sequences = load_sequences(cache, split="train")
        if options.val_split is not None:
            train_part, val_part = sequences, load_sequences(cache, split=options.val_split)
        else:
            train_part, val_part = split_by_subject(sequences, options.val_subjects, options.val_fraction,
                                                    options.seed)
        examples = build_examples(train_part, window)
        if not examples.features:
            raise ProsipError(f"{cache}: no training sequence has a root trajectory and {window} frames")
        train_parts.append(examples)
        val_seqs += val_part
        per_cache[Path(cache).name] = {"train_sequences": len(train_part), "val_sequences": len(val_part)}
    train, val = merged(train_parts), build_examples(val_seqs, window)
    if not val.features:
        val = train
    summary = {"cache": ", ".join(Path(c).name for c in options.caches), "per_cache": per_cache,
               "train_sequences": len(train.features), "train_frames": train.frames,
               "val_sequences": len(val.features), "val_frames": val.frames,
               "val_split": options.val_split, "weights": list(options.weights) if options.weights else None,
               "val_subjects": sorted({s.subject for s in val_seqs}),
               "skipped_no_trajectory_or_short": train.skipped + val.skipped}
    return train_parts, val, summary


def train(options: TrainOptions, resume: bool = False, progress: bool = True) -> dict[str, Any]:
    """Train (or continue training) the translation network; returns the summary stored in the checkpoints."""
    from tqdm import tqdm

    if options.threads:
        torch.set_num_threads(options.threads)
    torch.use_deterministic_algorithms(True)
    out_dir = Path(options.out_dir)
    last_path, best_path = out_dir / "last.pt", out_dir / "best.pt"
    if resume and not last_path.is_file():  # before loading the data: a mistyped -o fails at once
        raise InputFileError(last_path, "checkpoint file not found (nothing to resume)")
    cfg = TranslationNetConfig(window_past=options.window_past, width=options.width, hidden=options.hidden)
    initial = None
    if options.init is not None and not resume:
        initial = read_checkpoint(Path(options.init))
        if initial.get("model_config") != cfg.to_dict():
            raise InputFileError(options.init, f"checkpoint network {initial.get('model_config')} differs from "
                                               f"this run's {cfg.to_dict()} (give the same --width / --hidden / "
                                               "--window-past)")
    train_parts, val_data, data_summary = load_training_data(options)
    train_data = merged(train_parts)
    window, index = options.window, cfg.window_past
    val_batches = tiled_batches(val_data, window)
    torch.manual_seed(options.seed)
    net = TranslationNet(cfg)
    if initial is not None:
        net.load_state_dict(initial["model_state"])
    optimizer = torch.optim.AdamW(net.parameters(), lr=options.lr, weight_decay=options.weight_decay)
    trainer: dict[str, Any] = {"step": 0, "best_val": math.inf, "best_step": 0, "elapsed_s": 0.0, "best_metrics": {}}
    if resume:
        state = read_checkpoint(last_path)
        if state.get("model_config") != net.cfg.to_dict():
            raise InputFileError(last_path, "checkpoint network differs from this run's")
        net.load_state_dict(state["model_state"])
        optimizer.load_state_dict(state["optimizer_state"])
        trainer.update(state["trainer"])
    started = time.monotonic()
    elapsed_before = float(trainer["elapsed_s"])
    deadline = None if options.minutes is None else started + 60.0 * options.minutes
    params = sum(p.numel() for p in net.parameters())

    def summary(reason: str) -> dict[str, Any]:
        return {"steps": int(trainer["step"]), "best_step": int(trainer["best_step"]),
                "best_val_loss": float(trainer["best_val"]), "best_val": trainer["best_metrics"],
                "parameters": params, "stop_reason": reason, "data": data_summary,
                "options": {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(options).items()
                            if k not in ("cache", "out_dir", "stop_after")},
                "elapsed_s": round(float(trainer["elapsed_s"]), 1),
                "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")}

    def save(path: Path, reason: str) -> None:
        trainer["elapsed_s"] = elapsed_before + time.monotonic() - started
        save_checkpoint(path, net, optimizer_state=optimizer.state_dict(), trainer=dict(trainer),
                        summary=summary(reason))

    bar = tqdm(total=options.steps, initial=int(trainer["step"]), desc="prosip-train-translation", unit="step",
               disable=not progress or None, dynamic_ncols=True)
    reason = "max_steps"
    first_step = int(trainer["step"])
    net.train()
    try:
        while trainer["step"] < options.steps:
            step = int(trainer["step"])
            if deadline is not None and time.monotonic() >= deadline:
                reason = "time_cap"
                break
            if options.stop_after is not None and step - first_step >= options.stop_after:
                reason = "stop_after"
                break
            rng = np.random.default_rng([options.seed, step])
            if options.weights is None:
                arrays = window_batch(train_data, rng, options.batch, window)
            else:
                arrays = mixed_window_batch(train_parts, options.weights, rng, options.batch, window)
            x, c, v = (torch.from_numpy(a) for a in arrays)
            for group in optimizer.param_groups:
                group["lr"] = _lr(options, step)
            if options.sequence:
                loss = stream_translation_loss(net, x, c, v, index, options.spans)["loss"]
            else:
                loss = translation_loss(net, x, c, v, index, options.spans)["loss"]
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            nn.utils.clip_grad_norm_(net.parameters(), 1.0)
            optimizer.step()
            trainer["step"] = step + 1
            bar.update(1)
            if trainer["step"] % options.eval_every == 0 or trainer["step"] == options.steps:
                metrics = validate(net, val_batches, index, options.spans, stream=bool(options.sequence))
                bar.set_postfix(val=f"{metrics['loss']:.4f}", vel=f"{metrics['velocity_rmse_m_s']:.3f}",
                                acc=f"{metrics['contact_accuracy']:.3f}")
                if metrics["loss"] < trainer["best_val"]:
                    trainer.update(best_val=metrics["loss"], best_step=trainer["step"],
                                   best_metrics={k: round(val, 5) for k, val in metrics.items()})
                    save(best_path, "best so far")
                with (out_dir / "log.jsonl").open("a") as log:
                    log.write(json.dumps({"step": trainer["step"], "lr": _lr(options, step),
                                          **{k: round(val, 6) for k, val in metrics.items()}}) + "\n")
            if trainer["step"] % options.checkpoint_every == 0:
                save(last_path, "checkpoint")
    except KeyboardInterrupt:  # keep every step done so far: --resume continues from here
        save(last_path, "interrupted")
        raise
    finally:
        bar.close()
    save(last_path, reason)
    if not best_path.is_file():
        save(best_path, reason)
    return summary(reason)


@cli_entry("prosip-train-translation")
def train_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prosip-train-translation",
                                description="Train the foot-contact + root-velocity network on a prepared cache.")
    add_version_argument(p)
    p.add_argument("cache", nargs="+", help="prepared cache(s) (prosip-prepare); their train splits are pooled")
    p.add_argument("-o", "--out", default="runs/translation", help="run folder (checkpoints, log.jsonl)")
    p.add_argument("--steps", type=positive_int, default=TrainOptions.steps,
                   help=f"training steps in total (default {TrainOptions.steps})")
    p.add_argument("--batch", type=positive_int, default=TrainOptions.batch,
                   help=f"windows per step (default {TrainOptions.batch})")
    p.add_argument("--lr", type=positive_float, default=TrainOptions.lr,
                   help=f"peak learning rate (default {TrainOptions.lr:g})")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--window-past", type=positive_int, default=skeleton.WINDOW_PAST,
                   help="past frames the network sees (default 20, as the pose model; the future is always 5)")
    p.add_argument("--width", type=int, default=TrainOptions.width,
                   help=f"input layer width (default {TrainOptions.width})")
    p.add_argument("--hidden", type=int, default=TrainOptions.hidden,
                   help=f"LSTM hidden size per direction (default {TrainOptions.hidden})")
    p.add_argument("--val-subjects", default="",
                   help="comma-separated validation subjects, each in some cache's train split "
                        "(default: 15 %% of them)")
    p.add_argument("--val-split", default=None,
                   help="validate on this split of every cache instead (e.g. val: prosip-prepare's per-dataset split)")
    p.add_argument("--weights", default=None,
                   help="comma-separated share of each cache in every batch, e.g. 0.45,0.25,0.15,0.15 "
                        "(default: in proportion to their sizes)")
    p.add_argument("--sequence", type=positive_int, default=None, metavar="FRAMES",
                   help="train on sequences of FRAMES frames on the streaming graph's schedule (the forward states "
                        "kept over the sequence), for --graph stream; --export then writes that graph "
                        "(default: 26-frame windows for the windowed graph)")
    p.add_argument("--spans", default=",".join(map(str, CUMULATIVE_SPANS)),
                   help="frames of the accumulated-displacement loss's spans, comma-separated "
                        f"(default {','.join(map(str, CUMULATIVE_SPANS))})")
    p.add_argument("--init", type=Path, default=None,
                   help="start from this translation checkpoint's weights (the same sizes) instead of random ones")
    p.add_argument("--minutes", type=positive_float, default=None,
                   help="wall-time cap of this invocation (resume later; default: none)")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--resume", action="store_true",
                   help="continue from OUT/last.pt (kept every 250 steps, at the end and on Ctrl-C)")
    p.add_argument("--export", type=Path, default=None, help="also export OUT/best.pt to this ONNX file at the end")
    args = p.parse_args(argv)
    if args.width < 1 or args.hidden < 1:
        raise ProsipError(f"--width {args.width} / --hidden {args.hidden}: both must be positive")
    weights = None
    if args.weights is not None:
        try:
            weights = tuple(float(w) for w in args.weights.split(","))
        except ValueError:
            raise ProsipError(f"--weights {args.weights!r}: expected comma-separated numbers") from None
    if args.val_subjects and args.val_split is not None:
        raise ProsipError("--val-subjects and --val-split both choose the validation data: give one of them")
    try:
        spans = tuple(int(n) for n in args.spans.split(","))
    except ValueError:
        raise ProsipError(f"--spans {args.spans!r}: expected comma-separated frame counts") from None
    if not spans or min(spans) < 1:
        raise ProsipError(f"--spans {args.spans!r}: every span must be at least 1 frame")
    if args.init is not None and args.resume:
        raise ProsipError("--init and --resume both choose the starting weights: give one of them")
    if args.init is not None and not args.init.is_file():
        raise InputFileError(args.init, "checkpoint file not found (--init)")
    options = TrainOptions(cache=tuple(args.cache), out_dir=args.out, val_split=args.val_split, weights=weights,
                           steps=args.steps, batch=args.batch, lr=args.lr,
                           seed=args.seed, minutes=args.minutes, threads=args.threads, window_past=args.window_past,
                           width=args.width, hidden=args.hidden, sequence=args.sequence, spans=spans,
                           init=None if args.init is None else str(args.init),
                           val_subjects=tuple(s for s in args.val_subjects.split(",") if s))
    check_output_folder(args.out, "the training run")  # before training, not after it
    if args.export is not None:
        check_output_file(args.export, "an ONNX model")
    try:
        result = train(options, resume=args.resume)
    except KeyboardInterrupt:  # train() kept last.pt
        last = Path(args.out) / "last.pt"
        done = f"at step {read_checkpoint(last)['trainer']['step']}; {last} kept, resume with --resume" \
            if last.is_file() else "before the first step"
        print(f"prosip-train-translation: interrupted {done}", file=sys.stderr)
        return 130
    print(f"{args.out}: {result['steps']} steps ({result['stop_reason']}), best step {result['best_step']}: "
          f"{json.dumps(result['best_val'])}")
    if args.export is not None:
        best = Path(args.out) / "best.pt"
        net, state = load_net(best)
        export_translation(net, args.export, training=checkpoint_training_summary(state, best),
                           graph="stream" if args.sequence else "window")
        print(f"wrote {args.export}")
    return 0


@cli_entry("prosip-export-translation")
def export_main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prosip-export-translation",
                                description="Export a translation checkpoint to ONNX with its contract.")
    add_version_argument(p)
    p.add_argument("checkpoint", type=Path, help="checkpoint written by prosip-train-translation (.pt)")
    p.add_argument("-o", "--output", type=Path, required=True, help="ONNX file to write")
    p.add_argument("--graph", choices=("window", "stream"), default="window",
                   help="window: a 26-frame window per call (default); stream: one frame and the kept LSTM states "
                        "(docs/TRANSLATION.md)")
    args = p.parse_args(argv)
    check_output_file(args.output, "an ONNX model")
    net, state = load_net(args.checkpoint)
    contract = export_translation(net, args.output, training=checkpoint_training_summary(state, args.checkpoint),
                                  graph=args.graph)
    frames = f"frames, 1, {net.cfg.input_features}] and {len(contract.stream['states'])} kept state tensors" \
        if contract.stream else f"batch, {contract.window_length}, {net.cfg.input_features}]"
    print(f"wrote {args.output}: {contract.graph}, input {contract.input_name}[{frames}, outputs "
          f"{contract.contact_name}[batch, 1, 2], {contract.velocity_name}[batch, 1, 3] at window index "
          f"{contract.output_time_index}")
    return 0
