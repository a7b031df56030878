"""`prosip-export`: a checkpoint -> an ONNX model carrying its contract (prosip.contract).

Three graphs, all "prior-encoder mean -> dynamic decoder" (the paper's inference rule):
  * ``full``  : input [batch, time, F] of any length, output [batch, time, 15, 3, 3] (offline use).
  * ``deploy``: input one online window [batch, 26, F], output [batch, 1, 15, 3, 3] for window index
    20 only (conventions §8.3). It computes only what that frame needs: the μ half of F_φ (no
    log-variance, no posterior), the decoder's last BiLSTM layer only towards frame 20 from each side,
    and the decoder MLP + 6D decoding at one time step.
  * ``stream``: input the newest frames [n, 1, F] and the kept state, output the pose 5 frames back and
    the new state (prosip.models.stream_graph; the forward states carry over from frame to frame).

The node-by-node deploy graph also carries what the daemon did per frame in numpy (the contract's
``pose_outputs``): SMPL local rotations, their axis-angle vectors and the joint positions by forward
kinematics, from an extra input with the pelvis orientation and one with the bone offsets
(prosip.models.deploy_graph; ``--no-pose-outputs`` writes the graph without them).

The deploy graph is written node by node (``--exporter nodes``, the default for it; see
prosip.models.deploy_graph): the same function as `DeployGraph` with the prior's μ head folded into the
decoder's first layer, float32 by default, optionally int8 (``--precision int8``, ONNX Runtime dynamic
quantisation; docs/PERFORMANCE.md measures speed and accuracy of both). The contract's ``graph`` says which:
"deploy_window" (float32) or "deploy_window_int8". The streaming graph can have int8 LSTM weights with one
scale per gate row, for its backward passes (``int8-reverse``) or for every LSTM node (``int8-lstm``); both
cost jitter (docs/PERFORMANCE.md), so the shipped graph is float32.

The full graph's exporter is torch's TorchScript-based one (``dynamo=False``): on torch 2.13 it emits native ONNX
LSTM nodes like the dynamo exporter does, but in about a second instead of fifteen. The dynamo
exporter stays available with ``--exporter dynamo`` for the deploy graph (fixed 26-frame window): for
the full graph torch 2.13's torch.export specialises the LSTMs' time axis to the example's length.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys
import warnings
from pathlib import Path
from typing import Any

import torch
from torch import nn

from prosip import skeleton
from prosip.cli import add_version_argument
from prosip.contract import METADATA_KEY, ModelContract
from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.features import ACC_SCALE
from prosip.models.checkpoint import load_checkpoint, model_from_state, read_checkpoint, save_checkpoint
from prosip.models.network import ANCHORED_OUTPUTS, ModelConfig, ProSIP
from prosip.outputs import atomic_output, check_output_file

__all__ = ["build_tiny_onnx", "export_onnx", "load_checkpoint", "main", "TINY_MODEL_CONFIG"]

OPSET = 18
GRAPHS = {"deploy": "deploy_window", "full": "prior_mean_decoder", "stream": "deploy_stream"}
EXPORTERS = ("nodes", "torchscript", "dynamo")
PRECISIONS = ("fp32", "int8", "int8-reverse", "int8-lstm")
#: What `prosip-export --graph deploy` writes unless told otherwise: float32. int8 dynamic quantisation is a
#: third faster and keeps the mean errors, but nearly doubles the jitter of the pose stream (docs/RESULTS.md).
DEFAULT_DEPLOY_PRECISION = "fp32"

#: The tiny random-weight model the pipeline tests run (fast to build, fast to run).
TINY_MODEL_CONFIG = {"width": 32, "lstm_hidden": 16, "latent": 16, "encoder_blocks": 1}


class FullGraph(nn.Module):
    """Every time step: decode the prior mean."""

    def __init__(self, model: ProSIP):
        super().__init__()
        self.model = model

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        return self.model(imu)


def _unidirectional_copy(lstm: nn.LSTM, layer: int, reverse: bool) -> nn.LSTM:
    """One direction of one layer of a (bidirectional) nn.LSTM as its own 1-layer LSTM, same weights."""
    suffix = f"_l{layer}" + ("_reverse" if reverse else "")
    in_features = lstm.input_size if layer == 0 else 2 * lstm.hidden_size
    single = nn.LSTM(in_features, lstm.hidden_size, num_layers=1, batch_first=True)
    with torch.no_grad():
        for name in ("weight_ih", "weight_hh", "bias_ih", "bias_hh"):
            getattr(single, f"{name}_l0").copy_(getattr(lstm, name + suffix))
    return single


def _lower_layers_copy(lstm: nn.LSTM) -> nn.LSTM | None:
    """Layers 0 … L-2 of a bidirectional nn.LSTM as their own module (None for a 1-layer LSTM)."""
    if lstm.num_layers == 1:
        return None
    lower = nn.LSTM(lstm.input_size, lstm.hidden_size, num_layers=lstm.num_layers - 1, bidirectional=True,
                    batch_first=True)
    with torch.no_grad():
        for name, param in lower.named_parameters():
            param.copy_(getattr(lstm, name))
    return lower


class DeployGraph(nn.Module):
    """One online window -> the pose at window index `index` only.

    Everything a single output frame does not need is left out: the log-variance half of F_φ and the
    posterior; the decoder's last BiLSTM layer runs forwards over frames 0…index and backwards over
    frames T-1…index only (the two halves of its output at `index`), and the MLP and 6D decoding run at
    that one frame. Same weights, same arithmetic as the full graph at `index`.
    """

    def __init__(self, model: ProSIP, index: int = skeleton.WINDOW_PAST):
        super().__init__()
        self.model = model
        self.index = index
        lstm = model.decoder.body.lstm
        self.lower = _lower_layers_copy(lstm)
        self.last_forward = _unidirectional_copy(lstm, lstm.num_layers - 1, reverse=False)
        self.last_backward = _unidirectional_copy(lstm, lstm.num_layers - 1, reverse=True)

    def forward(self, imu: torch.Tensor) -> torch.Tensor:
        m = self.model
        z = m.prior_mean(imu) if m.has_latent else None
        h = m.decoder.body.embed(m.decoder_input(imu, z))
        if self.lower is not None:
            h = self.lower(h)[0]
        k = self.index
        forward = self.last_forward(h[:, : k + 1])[0][:, k : k + 1]
        backward = self.last_backward(torch.flip(h[:, k:], dims=[1]))[0][:, -1:]
        return m.decoder.head(torch.cat([forward, backward], dim=-1), imu, index=k)


def make_contract(cfg: ModelConfig, graph: str, training: dict[str, Any] | None = None,
                  exporter: str = "torchscript", precision: str = "fp32",
                  pose_outputs: dict[str, str] | None = None, stream: dict[str, Any] | None = None) -> ModelContract:
    """The contract of `graph`; a streaming one (`stream` given) reads frames from stream_graph.FRAME_INPUT."""
    input_name = "imu"
    if stream is not None:
        from prosip.models.stream_graph import FRAME_INPUT

        input_name = FRAME_INPUT
    model_info = {**cfg.to_dict(), "output_representation": "6d_gram_schmidt", "exporter": exporter,
                  "opset": OPSET, "precision": precision}
    return ModelContract(
        input_layout=cfg.input_layout,
        acc_scale=ACC_SCALE,
        fps=skeleton.FPS,
        window_past=skeleton.WINDOW_PAST,
        window_future=skeleton.WINDOW_FUTURE,
        output_time_index=skeleton.WINDOW_PAST if graph in ("deploy", "stream") else None,
        graph=GRAPHS[graph] + ("" if precision == "fp32" else "_" + precision.replace("-", "_")),
        pose_outputs=dict(pose_outputs) if pose_outputs else None,
        input_name=input_name,
        stream=stream,
        model=model_info,
        training=dict(training or {}),
    )


def _torch_export(wrapper: nn.Module, path: Path, contract: ModelContract, exporter: str, graph: str,
                  features: int) -> None:
    window = contract.window_length
    example = torch.zeros(1, window, features)
    names = {"input_names": [contract.input_name], "output_names": [contract.output_name]}
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")  # the LSTM batch-size note does not apply: h0/c0 are zeros per batch
        if exporter == "torchscript":
            axes = {contract.input_name: {0: "batch"}, contract.output_name: {0: "batch"}}
            if graph == "full":
                axes = {contract.input_name: {0: "batch", 1: "time"}, contract.output_name: {0: "batch", 1: "time"}}
            torch.onnx.export(wrapper, (example,), str(path), opset_version=OPSET, dynamo=False,
                              dynamic_axes=axes, **names)
        else:
            example = torch.zeros(2, window, features)  # torch.export specialises size-1 dims
            torch.onnx.export(wrapper, (example,), str(path), opset_version=OPSET, dynamo=True,
                              dynamic_shapes={"imu": {0: torch.export.Dim("batch")}}, external_data=False, **names)


def export_onnx(model: ProSIP, path: str | Path, graph: str = "deploy", training: dict[str, Any] | None = None,
                exporter: str | None = None, precision: str = "fp32", pose_outputs: bool = True) -> ModelContract:
    """Export `model` to `path` with its contract in the metadata; returns the contract written.

    exporter None: "nodes" (prosip.models.deploy_graph) for the deploy graph, "torchscript" for the full one.
    pose_outputs: the nodes exporter's graph also computes local rotations, axis-angle and joint positions
    (what the daemon publishes); False writes the graph as before (the benchmark's baseline).
    """
    import onnx

    if graph not in GRAPHS:
        raise ProsipError(f"unknown graph {graph!r} (expected one of {', '.join(GRAPHS)})")
    exporter = exporter or ("nodes" if graph in ("deploy", "stream") else "torchscript")
    if exporter not in EXPORTERS:
        raise ProsipError(f"unknown exporter {exporter!r} (expected one of {', '.join(EXPORTERS)})")
    if precision not in PRECISIONS:
        raise ProsipError(f"unknown precision {precision!r} (expected one of {', '.join(PRECISIONS)})")
    if precision == "int8-reverse" and graph != "stream":
        raise ProsipError("int8-reverse quantises the streaming graph's backward passes: use --graph stream")
    if graph == "stream" and exporter != "nodes":
        raise ProsipError(f"the streaming graph is written node by node: --exporter nodes, not {exporter}")
    if exporter == "nodes" and graph == "full":
        raise ProsipError("the nodes exporter writes only --graph deploy or stream; use torchscript for --graph full")
    if exporter == "dynamo" and graph == "full":
        # Measured on torch 2.13: torch.export specialises the LSTMs' time axis to the example length.
        raise ProsipError("the dynamo exporter cannot export --graph full (it fixes the time axis); use torchscript")
    path = Path(path)
    tensors = None
    if exporter == "nodes" and pose_outputs:  # (the streaming graph is written node by node too)
        from prosip.models.deploy_graph import POSE_TENSORS

        tensors = POSE_TENSORS  # the node-by-node deploy graph carries the daemon's post-processing
    stream = None
    if graph == "stream":
        from prosip.models.stream_graph import stream_contract

        stream = stream_contract(model)
    contract = make_contract(model.cfg, graph, training, exporter, precision, tensors, stream)
    contract.validate(str(path))
    model = model.eval()
    window = contract.window_length
    with atomic_output(path, "an ONNX model") as tmp:  # a full disk keeps the previous export
        if graph == "stream":
            from prosip.models.stream_graph import build_stream_graph

            proto = build_stream_graph(model, pose_outputs=tensors is not None)
        elif exporter == "nodes":
            from prosip.models.deploy_graph import build_deploy_graph

            proto = build_deploy_graph(model, contract.input_name, contract.output_name, contract.output_time_index,
                                       window, pose_outputs=tensors is not None)
        else:
            _torch_export(DeployGraph(model) if graph == "deploy" else FullGraph(model), tmp, contract, exporter,
                          graph, model.cfg.input_features)
            proto = onnx.load(str(tmp))
        if precision == "int8":
            from prosip.models.deploy_graph import quantize_int8

            proto = quantize_int8(proto)
        elif precision in ("int8-reverse", "int8-lstm"):
            from prosip.models.deploy_graph import quantize_lstms_per_channel

            directions = ("reverse",) if precision == "int8-reverse" else ("forward", "reverse")
            proto = quantize_lstms_per_channel(proto, directions)
        del proto.metadata_props[:]
        entry = proto.metadata_props.add()
        entry.key, entry.value = METADATA_KEY, contract.to_json()
        proto.producer_name = "prosip-export"
        onnx.save(proto, str(tmp))
    return contract


def build_tiny_onnx(path: str | Path, layout: str = "prosip60", seed: int = 0, graph: str = "deploy",
                    **model_overrides: Any) -> ModelContract:
    """A tiny ProSIP with seeded random weights, exported (tests and pipeline bring-up use this)."""
    cfg = ModelConfig(**{**TINY_MODEL_CONFIG, "input_layout": layout, **model_overrides})
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ProSIP(cfg)
    training = {"note": "random weights (build_tiny_onnx), not trained", "seed": seed}
    return export_onnx(model, path, graph=graph, training=training)


def set_anchor_smoothing(model: ProSIP, k: int, source: Path) -> None:
    """Change the anchor's time filter of a trained model (it has no weights, so no retraining is needed)."""
    if not model.cfg.anchor_sensors:
        raise InputFileError(source, "--anchor-smoothing needs a sensor-anchored model (anchor_sensors = true)")
    if not 0 <= k <= 5:
        raise ProsipError(f"--anchor-smoothing {k}: must be 0 … 5 (the online window's future frames)")
    model.cfg.anchor_smoothing = k
    model.decoder.anchor_smoothing = k


def scale_anchor_corrections(model: ProSIP, scale: float, source: Path) -> None:
    """Shrink each sensored bone's predicted correction ΔR towards the identity (its 6D offset times `scale`).

    The correction is the decoder MLP's last, linear layer, so this scales that layer's rows of the five
    sensored bones: exact, free at run time, and no retraining. 0 outputs the (filtered) sensor itself.
    """
    if not model.cfg.anchor_sensors:
        raise InputFileError(source, "--anchor-correction-scale needs a sensor-anchored model (anchor_sensors = true)")
    if not 0.0 <= scale <= 1.0:
        raise ProsipError(f"--anchor-correction-scale {scale:g}: must be within 0 … 1")
    rows = [6 * joint + k for joint in ANCHORED_OUTPUTS for k in range(6)]
    output = model.decoder.mlp.output
    with torch.no_grad():
        output.weight[rows] *= scale
        output.bias[rows] *= scale


def checkpoint_training_summary(state: dict[str, Any], checkpoint: Path) -> dict[str, Any]:
    summary = dict(state.get("summary") or {})
    summary["checkpoint"] = checkpoint.name
    summary["exported"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    return summary


@cli_entry("prosip-export")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="prosip-export", description="Export a ProSIP checkpoint to ONNX.")
    add_version_argument(parser)
    parser.add_argument("checkpoint", type=Path, help="checkpoint written by prosip-train (.pt)")
    parser.add_argument("-o", "--output", type=Path, required=True, help="ONNX file to write")
    parser.add_argument("--graph", choices=sorted(GRAPHS), default="deploy",
                        help="deploy: 26-frame window -> pose at index 20 (default); full: pose at every step; "
                             "stream: one frame and the kept LSTM states -> the pose 5 frames back "
                             "(docs/PERFORMANCE.md)")
    parser.add_argument("--exporter", choices=EXPORTERS, default=None,
                        help="default: nodes for --graph deploy (written node by node), torchscript for full")
    parser.add_argument("--precision", choices=PRECISIONS, default=None,
                        help=f"deploy default {DEFAULT_DEPLOY_PRECISION}; int8 is ONNX Runtime dynamic quantisation "
                             "(docs/PERFORMANCE.md); int8-reverse (--graph stream): int8 weights, one scale per "
                             "row, for the backward LSTM passes only; int8-lstm: the same for every LSTM node")
    parser.add_argument("--no-pose-outputs", action="store_true",
                        help="deploy graph without the pose post-processing (local rotations, axis-angle, joints)")
    parser.add_argument("--weights", type=Path, metavar="PT",
                        help="also write the model's weights alone (no optimiser state) as a checkpoint, e.g. "
                             "models/default.pt beside models/default.onnx, for prosip-eval, prosip-bench and "
                             "fine-tuning")
    parser.add_argument("--anchor-smoothing", type=int, metavar="K",
                        help="anchor the sensored bones on their orientation filtered over frames t-K … t+K "
                             "(model field anchor_smoothing, 0-5; a fixed filter with no weights of its own, "
                             "docs/RESULTS.md \"Jitter\"); default: the checkpoint's")
    parser.add_argument("--anchor-correction-scale", type=float, metavar="S",
                        help="multiply the sensored bones' predicted corrections (6D offsets from the identity) by "
                             "S in 0 … 1, folded into the weights (docs/RESULTS.md); default 1: as trained")
    args = parser.parse_args(argv)
    check_output_file(args.output, "an ONNX model")
    if args.weights is not None:
        check_output_file(args.weights, "a checkpoint")
    state = read_checkpoint(args.checkpoint)
    model, _ = model_from_state(state, args.checkpoint)
    summary = checkpoint_training_summary(state, args.checkpoint)
    if args.anchor_smoothing is not None:
        set_anchor_smoothing(model, args.anchor_smoothing, args.checkpoint)
        summary["anchor_smoothing_set_at_export"] = args.anchor_smoothing
        state.setdefault("config", {}).setdefault("model", {})["anchor_smoothing"] = args.anchor_smoothing
    if args.anchor_correction_scale is not None:
        scale_anchor_corrections(model, args.anchor_correction_scale, args.checkpoint)
        summary["anchor_correction_scale_at_export"] = args.anchor_correction_scale
    precision = args.precision or (DEFAULT_DEPLOY_PRECISION if args.graph != "full" else "fp32")
    contract = export_onnx(model, args.output, graph=args.graph, exporter=args.exporter, precision=precision,
                           training=summary, pose_outputs=not args.no_pose_outputs)
    if precision == "int8" and args.graph == "stream":
        print("warning: int8 with the streaming graph is not recommended: for the shipped network it cost 3° of "
              "JAE on the CMU validation split and 10° on HDM05's (docs/PERFORMANCE.md)", file=sys.stderr)
    if args.weights is not None:
        kept = ("step", "frames", "elapsed_s", "best_val", "best_step", "best_val_angle_deg")
        save_checkpoint(args.weights, model, config=state.get("config", {}), summary=summary,
                        trainer={k: v for k, v in (state.get("trainer") or {}).items() if k in kept})
        print(f"wrote {args.weights}: model weights of {args.checkpoint} (no optimiser state)")
    index = contract.output_time_index
    out_time = "time" if index is None else f"1 (window index {index})"
    frames = {"deploy": "batch, 26", "full": "batch, time", "stream": "frames, 1"}[args.graph]
    print(f"wrote {args.output}: graph={contract.graph}, layout={contract.input_layout}, "
          f"input {contract.input_name}[{frames}, {model.cfg.input_features}]"
          + (f" and {len(contract.stream['states'])} kept state tensors" if contract.stream else "")
          + f", output {contract.output_name}[batch, {out_time}, 15, 3, 3]"
          + (", pose outputs local_rot/pose/joints (inputs root_rot, bone_offsets)" if contract.pose_outputs else ""))
    return 0
