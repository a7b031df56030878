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

With `pose_outputs=True` (the default since the daemon's CPU budget of issue 14) the graph also does
what the daemon did per frame in numpy: from the reduced rotations and the pelvis sensor's orientation
(input ``root_rot`` [batch, 3, 3]) the 24 SMPL local rotations (``local_rot``, conventions §5: ignored
joints identity), their axis-angle vectors (``pose`` [batch, 72], angle in [0, π]) and the root-relative
joint positions (``joints`` [batch, 72]) by forward kinematics over ``bone_offsets`` [24, 3] (the body
model's, so the body height stays a daemon setting). ONNX Runtime runs every node whatever is fetched, so
callers that want only ``reduced_rot`` (the evaluator) feed identity roots (`OnnxPoser.feeds`). Forward
kinematics is one matrix product: each joint's position is the sum of the rotated bone vectors on its path
from the root.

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
from prosip.features import PROSIP60_PREFIX
from prosip.models.network import ANCHORED_OUTPUTS, NUM_OUTPUT_JOINTS, ProSIP, ResidualStack
from prosip.rotations import triangular_weights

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
        self.prefix = ""  # prepended to generated node names ("post." for the pose post-processing)

    def const(self, name: str, array: np.ndarray) -> str:
        self.initializers.append(numpy_helper.from_array(np.asarray(array), name))
        return name

    def op(self, op_type: str, inputs: list[str], outputs: int = 1, name: str | None = None, **attrs):
        self.count += 1
        base = name or f"{self.prefix}{op_type}_{self.count}"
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


def _gram_schmidt(g: _GraphBuilder, pairs: str, output: str, prefix: str) -> None:
    """[B, 1, J, 2, 3] column pairs -> [B, 1, J, 3, 3] rotations, as prosip.models.rotations.sixd_to_matrix."""
    a, b = g.op("Split", [pairs], outputs=2, axis=3, num_outputs=2)  # columns 0 and 1: [B, 1, J, 1, 3]
    axis = g.const(f"{prefix}.axis", np.array([4], np.int64))
    eps = g.const(f"{prefix}.eps", np.array(1e-12, np.float32))

    def normalize(v: str) -> str:
        return g.op("Div", [v, g.op("Max", [g.op("ReduceL2", [v, axis], keepdims=1), eps])])

    c0 = normalize(a)
    along = g.op("ReduceSum", [g.op("Mul", [c0, b]), axis], keepdims=1)
    c1 = normalize(g.op("Sub", [b, g.op("Mul", [along, c0])]))
    yzx = g.const(f"{prefix}.yzx", np.array([1, 2, 0], np.int64))
    zxy = g.const(f"{prefix}.zxy", np.array([2, 0, 1], np.int64))

    def pick(v: str, order: str) -> str:
        return g.op("Gather", [v, order], axis=4)

    c2 = g.op("Sub", [g.op("Mul", [pick(c0, yzx), pick(c1, zxy)]), g.op("Mul", [pick(c0, zxy), pick(c1, yzx)])])
    columns = g.op("Concat", [c0, c1, c2], axis=3)  # [B, 1, J, column, row]
    g.nodes.append(helper.make_node("Transpose", [columns], [output], perm=[0, 1, 2, 4, 3], name=f"{prefix}.rows"))


def _sixd_to_matrix(g: _GraphBuilder, d6: str, output: str) -> None:
    """[1, B, 15·6] -> [B, 1, 15, 3, 3] by Gram-Schmidt, as prosip.models.rotations.sixd_to_matrix."""
    pairs = g.op("Reshape", [d6, g.const("sixd.shape", np.array([-1, 1, NUM_OUTPUT_JOINTS, 2, 3], np.int64))])
    _gram_schmidt(g, pairs, output, "sixd")


def _anchor_on_sensors(g: _GraphBuilder, x: str, delta: str, output: str, layout: str, index: int,
                       smoothing: int = 0) -> None:
    """Sensored bones = R̃_i · ΔR_i, as prosip.models.network.PoseDecoder.head with anchor_sensors.

    x: the time-major input [T, B, F]; delta: [B, 1, 15, 3, 3]. The five R̃_i are read from the input
    at the output's window index (with `smoothing` = k: the triangular filter over frames index-k …
    index+k, back onto SO(3) by Gram-Schmidt, as network.smooth_orientations), multiplied onto their
    corrections, and a Gather over the concatenation [delta (15) | anchored (5)] puts each back in its
    output slot.
    """
    k = smoothing
    step = g.time_slice(x, index - k, index + k + 1, "anchor.step")  # [2k + 1, B, F]
    if layout in PROSIP60_PREFIX:
        if layout != "prosip60":  # the orientations are among the first 60 values
            step = g.op("Slice", [step, g.const("anchor.f0", np.array([0], np.int64)),
                                  g.const("anchor.f1", np.array([60], np.int64)),
                                  g.const("anchor.f2", np.array([2], np.int64))], name="anchor.prosip60")
        per_sensor = g.op("Reshape", [step, g.const("anchor.per_sensor", np.array([0, -1, 5, 12], np.int64))])
        starts, ends = np.array([0], np.int64), np.array([9], np.int64)
        flat = g.op("Slice", [per_sensor, g.const("anchor.s0", starts), g.const("anchor.s1", ends),
                              g.const("anchor.s2", np.array([3], np.int64))], name="anchor.orientations")
    else:  # transpose72: the five orientations follow the 18 acceleration values
        flat = g.op("Slice", [step, g.const("anchor.s0", np.array([18], np.int64)),
                              g.const("anchor.s1", np.array([63], np.int64)),
                              g.const("anchor.s2", np.array([2], np.int64))], name="anchor.orientations")
    if k:
        weights = triangular_weights(k).astype(np.float32).reshape(-1, 1, 1, 1, 1)
        per_sensor_step = g.op("Reshape", [flat, g.const("anchor.steps", np.array([2 * k + 1, -1, 5, 3, 3], np.int64))])
        mean = g.op("ReduceSum", [g.op("Mul", [per_sensor_step, g.const("anchor.weights", weights)]),
                                  g.const("anchor.time_axis", np.array([0], np.int64))], keepdims=1)  # [1, B, 5, 3, 3]
        columns = g.op("Transpose", [mean], perm=[1, 0, 2, 4, 3], name="anchor.columns")  # [B, 1, 5, col, row]
        pairs = g.op("Slice", [columns, g.const("anchor.c0", np.array([0], np.int64)),
                               g.const("anchor.c1", np.array([2], np.int64)),
                               g.const("anchor.c2", np.array([3], np.int64))], name="anchor.pairs")
        sensors = "anchor.smoothed"
        _gram_schmidt(g, pairs, sensors, "anchor.gs")  # [B, 1, 5, 3, 3]
    else:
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


#: Tensor names of the pose post-processing (recorded in the contract's `pose_outputs`).
POSE_TENSORS = {"root_input": "root_rot", "offsets_input": "bone_offsets", "local_rot": "local_rot",
                "axis_angle": "pose", "joints": "joints"}


def _pose_outputs(g: _GraphBuilder, reduced: str, names: dict[str, str]) -> tuple[list, list]:
    """reduced [B, 1, 15, 3, 3] + root_rot [B, 3, 3] -> local_rot [B, 24, 3, 3], pose [B, 72], joints [B, 72].

    Returns the extra graph inputs and outputs.
    """
    g.prefix = "post."  # every node below is named post.*: int8 quantisation leaves them in float32
    n = skeleton.NUM_JOINTS
    parents = skeleton.PARENTS
    reduced_joints = list(skeleton.REDUCED_JOINTS)
    ignored = set(skeleton.IGNORED_JOINTS) - {0}
    # final global rotation of each joint = one of [R, R·G_1 … R·G_15]: its own, or its nearest estimated ancestor's
    source = np.zeros(n, np.int64)
    for j in range(1, n):
        source[j] = reduced_joints.index(j) + 1 if j in reduced_joints else source[parents[j]]
    root, offsets = names["root_input"], names["offsets_input"]
    r4 = g.op("Unsqueeze", [root, g.const("post.axis1", np.array([1], np.int64))], name="post.root")  # [B,1,3,3]
    red = g.op("Reshape", [reduced, g.const("post.red_shape", np.array([-1, 15, 3, 3], np.int64))])
    estimated = g.op("Concat", [r4, g.op("MatMul", [r4, red], name="post.global")], axis=1)  # [B, 16, 3, 3]
    glob = g.op("Gather", [estimated, g.const("post.source", source)], axis=1, name="post.glob24")  # [B, 24, 3, 3]
    par = g.op("Gather", [glob, g.const("post.parents", np.array(parents[1:], np.int64))], axis=1)  # [B, 23, 3, 3]
    par_t = g.op("Transpose", [par], perm=[0, 1, 3, 2])
    child = g.op("Gather", [glob, g.const("post.children", np.arange(1, n, dtype=np.int64))], axis=1)
    rel = g.op("MatMul", [par_t, child], name="post.local")  # [B, 23, 3, 3]
    keep = np.array([0.0 if j in ignored else 1.0 for j in range(1, n)], np.float32).reshape(1, n - 1, 1, 1)
    eye = (np.eye(3, dtype=np.float32)[None, None] * (1.0 - keep)).astype(np.float32)
    rel = g.op("Add", [g.op("Mul", [rel, g.const("post.keep", keep)]), g.const("post.eye", eye)])  # ignored: exact I
    g.nodes.append(helper.make_node("Concat", [r4, rel], [names["local_rot"]], axis=1, name="post.local_rot"))
    local = names["local_rot"]
    # forward kinematics: joint j = Σ over bones a on the path root -> j of (global of a's parent) · offset_a
    bone_rows = g.op("Slice", [offsets, g.const("post.b0", np.array([1], np.int64)),
                               g.const("post.b1", np.array([n], np.int64)),
                               g.const("post.b2", np.array([0], np.int64))])
    bones = g.op("Unsqueeze", [bone_rows, g.const("post.axis_last", np.array([-1], np.int64))])  # [23, 3, 1]
    vectors = g.op("MatMul", [par, bones], name="post.bones")  # [B, 23, 3, 1]
    vectors = g.op("Reshape", [vectors, g.const("post.vec_shape", np.array([-1, n - 1, 3], np.int64))])
    paths = np.zeros((n, n - 1), np.float32)
    for j in range(1, n):
        a = j
        while a > 0:
            paths[j, a - 1] = 1.0
            a = parents[a]
    joints = g.op("MatMul", [g.const("post.paths", paths), vectors], name="post.fk")  # [B, 24, 3]
    g.nodes.append(helper.make_node("Reshape", [joints, g.const("post.flat", np.array([-1, 3 * n], np.int64))],
                                    [names["joints"]], name="post.joints"))
    # axis-angle: Shepperd's four candidate quaternions (each 4·q_k·q) as one linear map of the 9 entries
    weights = np.zeros((9, 16), np.float32)
    bias = np.zeros(16, np.float32)
    m = {(i, j): 3 * i + j for i in range(3) for j in range(3)}
    table = [
        [(1, [(0, 0, 1), (1, 1, 1), (2, 2, 1)]), (0, [(2, 1, 1), (1, 2, -1)]), (0, [(0, 2, 1), (2, 0, -1)]),
         (0, [(1, 0, 1), (0, 1, -1)])],
        [(0, [(2, 1, 1), (1, 2, -1)]), (1, [(0, 0, 1), (1, 1, -1), (2, 2, -1)]), (0, [(0, 1, 1), (1, 0, 1)]),
         (0, [(0, 2, 1), (2, 0, 1)])],
        [(0, [(0, 2, 1), (2, 0, -1)]), (0, [(0, 1, 1), (1, 0, 1)]), (1, [(1, 1, 1), (0, 0, -1), (2, 2, -1)]),
         (0, [(1, 2, 1), (2, 1, 1)])],
        [(0, [(1, 0, 1), (0, 1, -1)]), (0, [(0, 2, 1), (2, 0, 1)]), (0, [(1, 2, 1), (2, 1, 1)]),
         (1, [(2, 2, 1), (0, 0, -1), (1, 1, -1)])],
    ]  # (candidate, component): constant, [(row, column, sign)] — the rows of prosip.rotations.matrix_to_quat
    for c, row in enumerate(table):
        for k, (const, terms) in enumerate(row):
            bias[4 * c + k] = const
            for i, j, sign in terms:
                weights[m[(i, j)], 4 * c + k] += sign
    flat9 = g.op("Reshape", [local, g.const("post.m9", np.array([-1, n, 9], np.int64))])
    cand = g.op("Add", [g.op("MatMul", [flat9, g.const("post.qw", weights)]), g.const("post.qb", bias)])
    diag = g.op("Gather", [cand, g.const("post.diag", np.array([0, 5, 10, 15], np.int64))], axis=2)  # [B, 24, 4]
    choice = g.op("ArgMax", [diag], axis=2, keepdims=0)
    onehot = g.op("OneHot", [choice, g.const("post.depth", np.array(4, np.int64)),
                             g.const("post.onoff", np.array([0.0, 1.0], np.float32))], axis=-1)  # [B, 24, 4]
    cand4 = g.op("Reshape", [cand, g.const("post.c44", np.array([-1, n, 4, 4], np.int64))])
    picked = g.op("Unsqueeze", [onehot, g.const("post.axis3", np.array([3], np.int64))])  # [B, 24, 4, 1]
    q = g.op("ReduceSum", [g.op("Mul", [cand4, picked]), g.const("post.axis2", np.array([2], np.int64))],
             keepdims=0)  # [B, 24, 4]
    w = g.op("Gather", [q, g.const("post.w", np.array([0], np.int64))], axis=2)  # [B, 24, 1]
    vec = g.op("Gather", [q, g.const("post.xyz", np.array([1, 2, 3], np.int64))], axis=2)  # [B, 24, 3]
    zero = g.const("post.zero", np.array(0.0, np.float32))
    sign = g.op("Where", [g.op("Less", [w, zero]), g.const("post.minus", np.array(-1.0, np.float32)),
                          g.const("post.plus", np.array(1.0, np.float32))])
    w = g.op("Mul", [w, sign])
    vec = g.op("Mul", [vec, sign])  # w >= 0; the common factor 4·|q_k| cancels in the angle and the axis
    s = g.op("ReduceL2", [vec, g.const("post.axis_q", np.array([2], np.int64))], keepdims=1)  # [B, 24, 1]
    tiny = g.const("post.tiny", np.array(1e-30, np.float32))
    half_pi = g.const("post.half_pi", np.array(np.pi / 2, np.float32))
    # atan2(s, w) for s, w >= 0, from atan of a ratio <= 1 on either side of the diagonal
    direct = g.op("Atan", [g.op("Div", [s, g.op("Max", [w, tiny])])])
    mirrored = g.op("Sub", [half_pi, g.op("Atan", [g.op("Div", [w, g.op("Max", [s, tiny])])])])
    half_angle = g.op("Where", [g.op("GreaterOrEqual", [w, s]), direct, mirrored])
    norm = g.op("Sqrt", [g.op("Add", [g.op("Mul", [w, w]), g.op("Mul", [s, s])])])  # 4·|q_k| · |q|
    small = g.op("Less", [s, g.op("Mul", [norm, g.const("post.small", np.array(1e-7, np.float32))])])
    two = g.const("post.two", np.array(2.0, np.float32))
    scale = g.op("Where", [small, g.op("Div", [two, g.op("Max", [norm, tiny])]),
                           g.op("Div", [g.op("Mul", [two, half_angle]), g.op("Max", [s, tiny])])])
    g.nodes.append(helper.make_node("Reshape", [g.op("Mul", [vec, scale]), g.const("post.flat_aa",
                                                                                   np.array([-1, 3 * n], np.int64))],
                                    [names["axis_angle"]], name="post.pose"))
    inputs = [helper.make_tensor_value_info(root, TensorProto.FLOAT, ["batch", 3, 3]),
              helper.make_tensor_value_info(offsets, TensorProto.FLOAT, [n, 3])]
    outputs = [helper.make_tensor_value_info(names["local_rot"], TensorProto.FLOAT, ["batch", n, 3, 3]),
               helper.make_tensor_value_info(names["axis_angle"], TensorProto.FLOAT, ["batch", 3 * n]),
               helper.make_tensor_value_info(names["joints"], TensorProto.FLOAT, ["batch", 3 * n])]
    return inputs, outputs


def build_deploy_graph(model: ProSIP, input_name: str = "imu", output_name: str = "reduced_rot",
                       index: int = skeleton.WINDOW_PAST,
                       window: int = skeleton.WINDOW_PAST + 1 + skeleton.WINDOW_FUTURE,
                       pose_outputs: bool = True) -> onnx.ModelProto:
    """The float32 deploy graph of `model`: input [batch, window, F], output [batch, 1, 15, 3, 3] at `index`,
    and with `pose_outputs` the daemon's post-processing (POSE_TENSORS)."""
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
        _anchor_on_sensors(g, x, "anchor.delta", output_name, cfg.input_layout, index, int(cfg.anchor_smoothing))
    else:
        _sixd_to_matrix(g, d6, output_name)
    inputs = [helper.make_tensor_value_info(input_name, TensorProto.FLOAT, ["batch", window, feats])]
    outputs = [helper.make_tensor_value_info(output_name, TensorProto.FLOAT, ["batch", 1, NUM_OUTPUT_JOINTS, 3, 3])]
    if pose_outputs:
        extra_in, extra_out = _pose_outputs(g, output_name, POSE_TENSORS)
        inputs += extra_in
        outputs += extra_out
    graph = helper.make_graph(g.nodes, "prosip_deploy_window", inputs, outputs, g.initializers)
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
            # the pose post-processing (post.*) stays float32: its constants are exact 0/±1 maps, not weights
            post = [node.name for node in proto.graph.node if node.name.startswith("post.")]
            quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8,
                             op_types_to_quantize=["MatMul", "LSTM"], nodes_to_exclude=post)
        finally:
            root.setLevel(level)
        return onnx.load(str(dst))


def quantize_lstms_per_channel(proto: onnx.ModelProto, directions: tuple[str, ...] = ("reverse",)) -> onnx.ModelProto:
    """The LSTM nodes running in `directions` as ONNX Runtime's DynamicQuantizeLSTM with int8 weights, one
    scale per gate row (symmetric, zero point 0); everything else stays float32.

    Written here rather than by `quantize_dynamic(per_channel=True)`, which breaks on LSTM weights shared by
    two nodes (the streaming graph runs one direction over two spans with the same weights). For the
    streaming graph, "reverse" are the backward passes that start from zero on every frame, so their rounding
    does not accumulate in a kept state (docs/PERFORMANCE.md measures what it costs the poses).
    """
    inits = {i.name: i for i in proto.graph.initializer}
    quantised: dict[str, tuple[str, str, str]] = {}

    def per_row(name: str) -> tuple[str, str, str]:
        if name not in quantised:
            w = numpy_helper.to_array(inits[name]).astype(np.float64)  # [directions, 4H, inputs]
            scale = np.abs(w).max(axis=2) / 127.0
            scale[scale == 0.0] = 1.0
            q = np.clip(np.round(w / scale[..., None]), -127, 127).astype(np.int8).transpose(0, 2, 1)
            names = (f"{name}_int8", f"{name}_scale", f"{name}_zero")
            proto.graph.initializer.extend([numpy_helper.from_array(np.ascontiguousarray(q), names[0]),
                                            numpy_helper.from_array(scale.astype(np.float32), names[1]),
                                            numpy_helper.from_array(np.zeros(scale.shape, np.int8), names[2])])
            quantised[name] = names
        return quantised[name]

    nodes = []
    for node in proto.graph.node:
        attrs = {a.name: helper.get_attribute_value(a) for a in node.attribute}
        direction = attrs.get("direction", b"forward")
        direction = direction.decode() if isinstance(direction, bytes) else direction
        if node.op_type != "LSTM" or direction not in directions:
            nodes.append(node)
            continue
        inputs = list(node.input) + [""] * (8 - len(node.input))  # X, W, R, B, lengths, h0, c0, P
        w, r = per_row(inputs[1]), per_row(inputs[2])
        quantised_inputs = [inputs[0], w[0], r[0], *inputs[3:8], w[1], w[2], r[1], r[2]]
        nodes.append(helper.make_node("DynamicQuantizeLSTM", quantised_inputs, list(node.output), f"{node.name}_int8",
                                      domain="com.microsoft", **{k: v for k, v in attrs.items() if k != "layout"}))
    del proto.graph.node[:]
    proto.graph.node.extend(nodes)
    used = {name for node in proto.graph.node for name in node.input}
    kept = [i for i in proto.graph.initializer if i.name in used]
    del proto.graph.initializer[:]
    proto.graph.initializer.extend(kept)
    if not any(o.domain == "com.microsoft" for o in proto.opset_import):
        proto.opset_import.append(helper.make_opsetid("com.microsoft", 1))
    return proto
