"""The deploy graph, written node by node: one 26-frame window -> the pose at window index 20 only.

`prosip-export --graph deploy` builds this instead of tracing `DeployGraph` through torch. It computes
exactly the same function (float32, to rounding) with less work, which docs/PERFORMANCE.md measures:

  * only the μ half of F_φ, and not even that: F_φ's μ rows are linear and feed only the first,
    linear layer of E_θ, so the two are folded into one matrix, W_z · W_μ (256 × 256 instead of
    1024 × 256 followed by 256 × 1024; exact algebra, the latent z is never formed);
  * the decoder's last BiLSTM layer runs forward over window steps 0..20 and backward over 25..20
    only (27 cell steps instead of 52): its output is needed at step 20 alone;
  * the decoder MLP and the 6D -> matrix decoding at that one step;
  * time-major tensors throughout (one transpose at the input), no initial-state or shape
    plumbing (ONNX LSTM's optional inputs are left out: zeros), 6D decoding in ~20 plain ops.

`quantize_int8` then applies ONNX Runtime's dynamic int8 quantisation (weights int8 per tensor,
activations quantised at run time; MLAS's VNNI kernels), which docs/PERFORMANCE.md checks for
accuracy against the float32 torch model.
"""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper, numpy_helper

from prosip import skeleton
from prosip.models.network import ANCHORED_OUTPUTS, NUM_OUTPUT_JOINTS, ProSIP, ResidualStack

OPSET = 18


def _np(t: torch.Tensor) -> np.ndarray:
    return t.detach().cpu().numpy().astype(np.float32)


def _onnx_gates(w: np.ndarray) -> np.ndarray:
    """torch's gate order (i, f, g, o) -> ONNX's (i, o, f, c), along axis 0."""
    i, f, g, o = np.split(w, 4, axis=0)
    return np.concatenate([i, o, f, g], axis=0)


class _GraphBuilder:
    """Collects nodes and initialisers with unique names."""

    def __init__(self) -> None:
        self.nodes: list[onnx.NodeProto] = []
        self.initializers: list[onnx.TensorProto] = []
        self.count = 0

    def const(self, name: str, array: np.ndarray) -> str:
        self.initializers.append(numpy_helper.from_array(np.asarray(array), name))
        return name

    def op(self, op_type: str, inputs: list[str], outputs: int = 1, name: str | None = None, **attrs):
        self.count += 1
        base = name or f"{op_type}_{self.count}"
        outs = [f"{base}:{k}" for k in range(outputs)]
        self.nodes.append(helper.make_node(op_type, inputs, outs, name=base, **attrs))
        return outs[0] if outputs == 1 else outs

    def linear(self, x: str, weight: torch.Tensor, bias: torch.Tensor, name: str) -> str:
        w = self.const(f"{name}.weight", _np(weight).T.copy())
        b = self.const(f"{name}.bias", _np(bias))
        return self.op("Add", [self.op("MatMul", [x, w], name=f"{name}.matmul"), b], name=f"{name}.add")

    def residual_stack(self, x: str, stack: ResidualStack, name: str, skip_input: bool = False) -> str:
        """ResidualStack.forward; skip_input=True starts after its input layer (already applied to x)."""
        h = x
        if not skip_input:
            h = self.op("Relu", [self.linear(x, stack.input.weight, stack.input.bias, f"{name}.input")])
            if stack.input_is_residual:
                h = self.op("Add", [h, x])
        for k, layer in enumerate(stack.residual):
            h = self.op("Add", [h, self.op("Relu", [self.linear(h, layer.weight, layer.bias, f"{name}.residual{k}")])])
        if stack.output is not None:
            h = self.linear(h, stack.output.weight, stack.output.bias, f"{name}.output")
        return h

    def lstm(self, x: str, lstm: torch.nn.LSTM, layer: int, name: str, direction: str = "bidirectional"):
        """One layer of a torch LSTM as an ONNX LSTM node: returns (Y [T, dirs, B, H], Y_h [dirs, B, H])."""
        suffixes = {"bidirectional": ["", "_reverse"], "forward": [""], "reverse": ["_reverse"]}[direction]
        ws, rs, bs = [], [], []
        for sfx in suffixes:
            key = f"_l{layer}{sfx}"
            ws.append(_onnx_gates(_np(getattr(lstm, "weight_ih" + key))))
            rs.append(_onnx_gates(_np(getattr(lstm, "weight_hh" + key))))
            bs.append(np.concatenate([_onnx_gates(_np(getattr(lstm, "bias_ih" + key))),
                                      _onnx_gates(_np(getattr(lstm, "bias_hh" + key)))]))
        w = self.const(f"{name}.W", np.stack(ws))
        r = self.const(f"{name}.R", np.stack(rs))
        b = self.const(f"{name}.B", np.stack(bs))
        y, y_h = self.op("LSTM", [x, w, r, b], outputs=2, name=name, hidden_size=lstm.hidden_size, direction=direction)
        return y, y_h

    def both_directions(self, y: str, width: int, name: str) -> str:
        """LSTM Y [T, 2, B, H] -> [T, B, 2H] (forward features first, as torch concatenates them)."""
        t = self.op("Transpose", [y], perm=[0, 2, 1, 3], name=f"{name}.transpose")
        shape = self.const(f"{name}.shape", np.array([0, 0, width], dtype=np.int64))
        return self.op("Reshape", [t, shape], name=f"{name}.reshape")

    def time_slice(self, x: str, start: int, end: int, name: str) -> str:
        starts = self.const(f"{name}.starts", np.array([start], np.int64))
        ends = self.const(f"{name}.ends", np.array([end], np.int64))
        axes = self.const(f"{name}.axes", np.array([0], np.int64))
        return self.op("Slice", [x, starts, ends, axes], name=name)


def _sixd_to_matrix(g: _GraphBuilder, d6: str, output: str) -> None:
    """[1, B, 15·6] -> [B, 1, 15, 3, 3] by Gram-Schmidt, as prosip.models.rotations.sixd_to_matrix."""
    pairs = g.op("Reshape", [d6, g.const("sixd.shape", np.array([-1, 1, NUM_OUTPUT_JOINTS, 2, 3], np.int64))])
    a, b = g.op("Split", [pairs], outputs=2, axis=3, num_outputs=2)  # columns 0 and 1: [B, 1, 15, 1, 3]
    axis = g.const("sixd.axis", np.array([4], np.int64))
    eps = g.const("sixd.eps", np.array(1e-12, np.float32))

    def normalize(v: str) -> str:
        return g.op("Div", [v, g.op("Max", [g.op("ReduceL2", [v, axis], keepdims=1), eps])])

    c0 = normalize(a)
    along = g.op("ReduceSum", [g.op("Mul", [c0, b]), axis], keepdims=1)
    c1 = normalize(g.op("Sub", [b, g.op("Mul", [along, c0])]))
    yzx = g.const("sixd.yzx", np.array([1, 2, 0], np.int64))
    zxy = g.const("sixd.zxy", np.array([2, 0, 1], np.int64))

    def pick(v: str, order: str) -> str:
        return g.op("Gather", [v, order], axis=4)

    c2 = g.op("Sub", [g.op("Mul", [pick(c0, yzx), pick(c1, zxy)]), g.op("Mul", [pick(c0, zxy), pick(c1, yzx)])])
    columns = g.op("Concat", [c0, c1, c2], axis=3)  # [B, 1, 15, column, row]
    g.nodes.append(helper.make_node("Transpose", [columns], [output], perm=[0, 1, 2, 4, 3], name="sixd.rows"))


def _anchor_on_sensors(g: _GraphBuilder, x: str, delta: str, output: str, layout: str, index: int) -> None:
    """Sensored bones = R̃_i · ΔR_i, as prosip.models.network.PoseDecoder.head with anchor_sensors.

    x: the time-major input [T, B, F]; delta: [B, 1, 15, 3, 3]. The five R̃_i are read from the input
    at the output's window index, multiplied onto their corrections, and a Gather over the
    concatenation [delta (15) | anchored (5)] puts each back in its output slot.
    """
    step = g.time_slice(x, index, index + 1, "anchor.step")  # [1, B, F]
    if layout == "prosip60":
        per_sensor = g.op("Reshape", [step, g.const("anchor.per_sensor", np.array([1, -1, 5, 12], np.int64))])
        starts, ends = np.array([0], np.int64), np.array([9], np.int64)
        flat = g.op("Slice", [per_sensor, g.const("anchor.s0", starts), g.const("anchor.s1", ends),
                              g.const("anchor.s2", np.array([3], np.int64))], name="anchor.orientations")
    else:  # transpose72: the five orientations follow the 18 acceleration values
        flat = g.op("Slice", [step, g.const("anchor.s0", np.array([18], np.int64)),
                              g.const("anchor.s1", np.array([63], np.int64)),
                              g.const("anchor.s2", np.array([2], np.int64))], name="anchor.orientations")
    sensors = g.op("Reshape", [flat, g.const("anchor.shape", np.array([1, -1, 5, 3, 3], np.int64))])
    sensors = g.op("Transpose", [sensors], perm=[1, 0, 2, 3, 4], name="anchor.batch_major")  # [B, 1, 5, 3, 3]
    picked = g.op("Gather", [delta, g.const("anchor.slots", np.array(ANCHORED_OUTPUTS, np.int64))], axis=2)
    anchored = g.op("MatMul", [sensors, picked], name="anchor.matmul")
    both = g.op("Concat", [delta, anchored], axis=2, name="anchor.concat")  # [B, 1, 20, 3, 3]
    order = np.arange(NUM_OUTPUT_JOINTS)
    for slot, out in enumerate(ANCHORED_OUTPUTS):
        order[out] = NUM_OUTPUT_JOINTS + slot
    g.nodes.append(helper.make_node("Gather", [both, g.const("anchor.order", order.astype(np.int64))], [output],
                                    axis=2, name="anchor.place"))


def build_deploy_graph(model: ProSIP, input_name: str = "imu", output_name: str = "reduced_rot",
                       index: int = skeleton.WINDOW_PAST,
                       window: int = skeleton.WINDOW_PAST + 1 + skeleton.WINDOW_FUTURE) -> onnx.ModelProto:
    """The float32 deploy graph of `model`: input [batch, window, F], output [batch, 1, 15, 3, 3] at `index`."""
    model = model.eval()
    cfg = model.cfg
    feats = cfg.input_features
    g = _GraphBuilder()
    x = g.op("Transpose", [input_name], perm=[1, 0, 2], name="time_major")  # [T, B, F]
    width = 2 * cfg.lstm_hidden
    decoder = model.decoder
    w_in, b_in = decoder.body.embed.input.weight, decoder.body.embed.input.bias
    with torch.no_grad():
        if model.has_latent and model.prior_encoder is not None:
            prior = model.prior_encoder
            h = g.residual_stack(x, prior.body.embed, "prior.embed")
            for layer in range(cfg.lstm_layers):
                y, _ = g.lstm(h, prior.body.lstm, layer, f"prior.lstm{layer}")
                h = g.both_directions(y, width, f"prior.lstm{layer}")
            # E_θ's first layer on [x, μ] with μ = W_μ h + b_μ  ==  [W_x | W_z W_μ] [x, h] + (b + W_z b_μ)
            w_mu, b_mu = prior.head.weight[: cfg.latent], prior.head.bias[: cfg.latent]
            w_x, w_z = w_in[:, :feats], w_in[:, feats:]
            first = g.linear(g.op("Concat", [x, h], axis=2), torch.cat([w_x, w_z @ w_mu], dim=1),
                             b_in + w_z @ b_mu, "decoder.embed.input")
        elif model.has_latent:  # fixed prior: z = 0, so only the x columns of E_θ's first layer matter
            first = g.linear(x, w_in[:, :feats], b_in, "decoder.embed.input")
        else:  # the regressor: E_θ sees x alone
            first = g.linear(x, w_in, b_in, "decoder.embed.input")
        e = g.op("Relu", [first])
        if decoder.body.embed.input_is_residual:
            raise ValueError("build_deploy_graph: a decoder input layer with a residual connection is not supported")
        e = g.residual_stack(e, decoder.body.embed, "decoder.embed", skip_input=True)
        lstm = decoder.body.lstm
        for layer in range(lstm.num_layers - 1):
            y, _ = g.lstm(e, lstm, layer, f"decoder.lstm{layer}")
            e = g.both_directions(y, width, f"decoder.lstm{layer}")
        last = lstm.num_layers - 1
        past = g.time_slice(e, 0, index + 1, "decoder.past")
        future = g.time_slice(e, index, window, "decoder.future")
        _, forward_h = g.lstm(past, lstm, last, f"decoder.lstm{last}.forward", direction="forward")
        _, backward_h = g.lstm(future, lstm, last, f"decoder.lstm{last}.reverse", direction="reverse")
        features = g.op("Concat", [forward_h, backward_h], axis=2, name="decoder.step_features")  # [1, B, 2H]
        d6 = g.residual_stack(features, decoder.mlp, "decoder.mlp")
    if cfg.anchor_sensors:
        bias = _np(decoder.anchor_bias).reshape(-1)
        _sixd_to_matrix(g, g.op("Add", [d6, g.const("anchor.bias", bias)], name="anchor.identity"), "anchor.delta")
        _anchor_on_sensors(g, x, "anchor.delta", output_name, cfg.input_layout, index)
    else:
        _sixd_to_matrix(g, d6, output_name)
    graph = helper.make_graph(
        g.nodes, "prosip_deploy_window",
        [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["batch", window, feats])],
        [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["batch", 1, NUM_OUTPUT_JOINTS, 3, 3])],
        g.initializers,
    )
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="prosip-export")
    proto.ir_version = 8
    onnx.checker.check_model(proto)
    return proto


def quantize_int8(proto: onnx.ModelProto) -> onnx.ModelProto:
    """ONNX Runtime dynamic int8 quantisation of every MatMul and LSTM (weights per tensor, signed)."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    root = logging.getLogger()
    level = root.level
    with tempfile.TemporaryDirectory() as tmp:
        src, dst = Path(tmp) / "fp32.onnx", Path(tmp) / "int8.onnx"
        onnx.save(proto, str(src))
        root.setLevel(logging.ERROR)  # its "consider pre-processing" advice is for image models' shape inference
        try:
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8,
                             op_types_to_quantize=["MatMul", "LSTM"])
        finally:
            root.setLevel(level)
        return onnx.load(str(dst))
