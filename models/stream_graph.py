"""The streaming deploy graph: one new frame and the kept state in; the pose of the frame 5 back and the new state out.

`prosip-export --graph stream` writes it. The windowed deploy graph (`prosip.models.deploy_graph`) re-runs
both 2-layer BiLSTMs over 26 frames from a zero state for every frame (183 LSTM cell steps). This graph keeps
every forward direction's state from frame to frame and re-runs only the backward directions over the 6
newest frames; for the newest frame h and the output frame t = h - 5:

* prior layer 1: forward one step (frame h, kept), backward over h … t;
* prior layer 2: forward one step at t (kept: its input at t is final once frame t + 5 is in), then five
  steps t+1 … h from there (not kept: their inputs change with the next frame), backward over h … t;
* decoder layer 1 the same on [x, μ] of frames t … h; decoder layer 2: forward one step at t (kept),
  backward over h … t; the MLP at t, the sensor anchoring, and (`pose_outputs`) the daemon's
  post-processing, as in the windowed graph.

38 cell steps instead of 183. It is not the windowed function: the forward states remember more than 20
frames, and the backward pass at an earlier frame saw at most 5 frames ahead; docs/PERFORMANCE.md ("The
streaming graph") measures what that does to the poses. Its state is plain tensors, fed back by the caller
(`prosip.poser.StreamingWindow`); the contract's ``stream`` field lists them (`stream_contract`).

The graph takes n ≥ 1 new frames at once ([n, 1, F]; the daemon gives 1): the kept forward passes then run
over all of them and the output is the pose of the newest minus 5, as if the frames before had been
stepped with the look-ahead of this call (the windowed network's view of them). So a caller that skipped
frames catches up in one call, and a fresh state (zeros, the rings filled with the first frame) started on
the 26 newest frames is the windowed network's 20 frames of past and 5 of future, again in one call.
"""

from __future__ import annotations

import numpy as np
import onnx
import torch
from onnx import TensorProto, helper

from prosip.errors import ProsipError
from prosip.models.deploy_graph import (
    OPSET,
    POSE_TENSORS,
    _anchor_on_sensors,
    _GraphBuilder,
    _np,
    _onnx_gates,
    _pose_outputs,
    _sixd_to_matrix,
)
from prosip.models.network import ProSIP
from prosip.skeleton import WINDOW_FUTURE, WINDOW_PAST

AHEAD = WINDOW_FUTURE  # frames after the output frame t
SPAN = AHEAD + 1  # frames t … h
FRAME_INPUT = "imu_frames"
#: The forward LSTM states kept from frame to frame: prior layers 1, 2 and decoder layers 1, 2 (h and c).
STATE_NAMES = ("p1_h", "p1_c", "p2_h", "p2_c", "d1_h", "d1_c", "d2_h", "d2_c")
RING_NAMES = ("x_ring", "embed_ring", "fwd1_ring")  # the newest frames' inputs, prior embeddings, forward outputs


def state_shapes(model: ProSIP) -> dict[str, list[int]]:
    """Every kept tensor's shape (time-major rings [T, 1, C], states [1, 1, H])."""
    cfg = model.cfg
    k = int(cfg.anchor_smoothing)  # the anchors' filter reads k frames before t
    shapes = {"x_ring": [SPAN - 1 + k, 1, cfg.input_features], "embed_ring": [SPAN - 1, 1, cfg.width],
              "fwd1_ring": [SPAN - 1, 1, cfg.lstm_hidden]}
    shapes.update({name: [1, 1, cfg.lstm_hidden] for name in STATE_NAMES})
    return shapes


def stream_contract(model: ProSIP) -> dict:
    """The contract's `stream` field: the kept tensors (graph input, graph output, shape, start value) and how
    many copies of the first frame start a stream (the windowed protocol's fill: window_past)."""
    return {"states": [{"input": name, "output": f"{name}_out", "shape": shape,
                        "init": "first_frame" if name == "x_ring" else "zeros"}
                       for name, shape in state_shapes(model).items()],
            "warmup_frames": WINDOW_PAST}


def one_direction(g: _GraphBuilder, weights: dict, x: str, module: torch.nn.LSTM, layer: int, reverse: bool,
                  name: str, state: tuple[str, str] | None = None) -> tuple[str, str, str]:
    """One direction of one layer of a torch LSTM as an ONNX LSTM node over time-major x [T, 1, C], from
    `state` (h, c) or zeros: (Y [T, 1, H], Y_h, Y_c). `weights` caches the initialisers per direction, so
    the nodes that run one direction over different spans share them (named by `name`'s first part)."""
    key = (name.split(".")[0], layer, reverse)
    if key not in weights:
        sfx = f"_l{layer}" + ("_reverse" if reverse else "")
        tag = f"{key[0]}.l{layer}{'r' if reverse else 'f'}"
        weights[key] = (
            g.const(f"{tag}.W", _onnx_gates(_np(getattr(module, "weight_ih" + sfx)))[None]),
            g.const(f"{tag}.R", _onnx_gates(_np(getattr(module, "weight_hh" + sfx)))[None]),
            g.const(f"{tag}.B", np.concatenate([_onnx_gates(_np(getattr(module, "bias_ih" + sfx))),
                                                _onnx_gates(_np(getattr(module, "bias_hh" + sfx)))])[None]))
    inputs = [x, *weights[key]] + (["", *state] if state else [])
    y, y_h, y_c = g.op("LSTM", inputs, outputs=3, name=name, hidden_size=module.hidden_size,
                       direction="reverse" if reverse else "forward")
    seq = g.op("Squeeze", [y, g.const(f"{name}.axis", np.array([1], np.int64))])  # [T, 1, H]
    return seq, y_h, y_c


def build_stream_graph(model: ProSIP, pose_outputs: bool = True) -> onnx.ModelProto:
    """The streaming step of `model` written node by node (the LSTM nodes' own reverse direction instead of
    flips, the kept states as LSTM initial states, E_θ's first layer folded with F_φ's μ rows as in the
    windowed graph). Inputs: `imu_frames` [n, 1, F] (time-major), the kept tensors; outputs: `reduced_rot`
    [1, 1, 15, 3, 3], with `pose_outputs` POSE_TENSORS' three, then the kept tensors' new values
    (`<name>_out`)."""
    model = model.eval()
    cfg = model.cfg
    if model.prior_encoder is None or not model.has_latent or cfg.lstm_layers != 2:
        raise ProsipError("the streaming graph needs a ProSIP model with a learned prior and 2-layer LSTMs "
                          f"(this one: arch {cfg.arch}, prior {cfg.prior}, lstm_layers {cfg.lstm_layers})")
    if model.decoder.body.embed.input_is_residual:
        raise ProsipError("the streaming graph does not support a decoder input layer with a residual connection")
    feats, k = cfg.input_features, int(cfg.anchor_smoothing)
    g = _GraphBuilder()
    weights: dict = {}

    def lstm(x: str, module, layer: int, reverse: bool, name: str, state: tuple[str, str] | None = None):
        return one_direction(g, weights, x, module, layer, reverse, name, state)

    def cat(parts: list[str], axis: int, name: str) -> str:
        return g.op("Concat", parts, axis=axis, name=name)

    prior, decoder = model.prior_encoder, model.decoder
    p_lstm, d_lstm = prior.body.lstm, decoder.body.lstm
    end = 1 << 30  # "to the end" of a slice
    # n new frames (usually 1) after the rings' 5: sequences of 5 + n frames, ending at h; t = h - 5 is index -6
    with torch.no_grad():
        e = g.residual_stack(FRAME_INPUT, prior.body.embed, "prior.embed")  # [n, 1, W]
        fwd1_new, p1_h, p1_c = lstm(e, p_lstm, 0, False, "prior.l0f", ("p1_h", "p1_c"))  # up to frame h: kept
        embeds = cat(["embed_ring", e], 0, "prior.embeds")
        fwd1 = cat(["fwd1_ring", fwd1_new], 0, "prior.fwd1")
        bwd1, _, _ = lstm(embeds, p_lstm, 0, True, "prior.l0r")
        in2 = cat([fwd1, bwd1], 2, "prior.in2")
        first, p2_h, p2_c = lstm(g.time_slice(in2, 0, -AHEAD, "prior.in2_t"), p_lstm, 1, False, "prior.l1f",
                                 ("p2_h", "p2_c"))  # up to frame t: kept
        rest, _, _ = lstm(g.time_slice(in2, -AHEAD, end, "prior.in2_ahead"), p_lstm, 1, False, "prior.l1f_ahead",
                          (p2_h, p2_c))  # t+1 … h: from this call's look-ahead only
        bwd2, _, _ = lstm(in2, p_lstm, 1, True, "prior.l1r")
        h2 = cat([cat([first, rest], 0, "prior.fwd2"), bwd2], 2, "prior.out")  # [5 + n, 1, 2H]
        xs = cat(["x_ring", FRAME_INPUT], 0, "x.window")  # k more frames before the sequences
        x_seq = g.time_slice(xs, k, end, "x.sequence")
        w_in, b_in = decoder.body.embed.input.weight, decoder.body.embed.input.bias
        w_mu, b_mu = prior.head.weight[: cfg.latent], prior.head.bias[: cfg.latent]
        w_x, w_z = w_in[:, :feats], w_in[:, feats:]
        first_layer = g.linear(cat([x_seq, h2], 2, "decoder.in"), torch.cat([w_x, w_z @ w_mu], dim=1),
                               b_in + w_z @ b_mu, "decoder.embed.input")
        ed = g.residual_stack(g.op("Relu", [first_layer]), decoder.body.embed, "decoder.embed", skip_input=True)
        first, d1_h, d1_c = lstm(g.time_slice(ed, 0, -AHEAD, "decoder.ed_t"), d_lstm, 0, False, "decoder.l0f",
                                 ("d1_h", "d1_c"))
        rest, _, _ = lstm(g.time_slice(ed, -AHEAD, end, "decoder.ed_ahead"), d_lstm, 0, False, "decoder.l0f_ahead",
                          (d1_h, d1_c))
        bwd1d, _, _ = lstm(ed, d_lstm, 0, True, "decoder.l0r")
        in2d = cat([cat([first, rest], 0, "decoder.fwd1"), bwd1d], 2, "decoder.in2")
        _, d2_h, d2_c = lstm(g.time_slice(in2d, 0, -AHEAD, "decoder.in2_t"), d_lstm, 1, False, "decoder.l1f",
                             ("d2_h", "d2_c"))
        _, back_h, _ = lstm(g.time_slice(in2d, -SPAN, end, "decoder.in2_span"), d_lstm, 1, True,
                            "decoder.l1r")  # h … t: its state after frame t
        d6 = g.residual_stack(cat([d2_h, back_h], 2, "decoder.features"), decoder.mlp, "decoder.mlp")
    x_anchor = g.time_slice(xs, -(SPAN + k), end, "x.anchor")  # frames t-k … h
    rot = "reduced_rot.flat"
    if cfg.anchor_sensors:
        bias = _np(decoder.anchor_bias).reshape(-1)
        _sixd_to_matrix(g, g.op("Add", [d6, g.const("anchor.bias", bias)], name="anchor.identity"), "anchor.delta")
        _anchor_on_sensors(g, x_anchor, "anchor.delta", rot, cfg.input_layout, k, k)
    else:
        _sixd_to_matrix(g, d6, rot)
    g.nodes.append(helper.make_node("Reshape", [rot, g.const("rot.shape", np.array([1, 1, 15, 3, 3], np.int64))],
                                    ["reduced_rot"], name="rot.reshape"))

    def info(name: str, shape: list[int]):
        return helper.make_tensor_value_info(name, TensorProto.FLOAT, shape)

    shapes = state_shapes(model)
    inputs = [info(FRAME_INPUT, ["frames", 1, feats]), *[info(name, shape) for name, shape in shapes.items()]]
    outputs = [info("reduced_rot", [1, 1, 15, 3, 3])]
    if pose_outputs:
        extra_in, extra_out = _pose_outputs(g, "reduced_rot", POSE_TENSORS)
        inputs += extra_in
        outputs += extra_out
    for name, source in zip(RING_NAMES, (xs, embeds, fwd1), strict=True):  # the newest frames only
        length = shapes[name][0]
        bounds = [g.const(f"{name}.{n}", np.array([v], np.int64)) for n, v in (("start", -length), ("end", end),
                                                                                ("axis", 0))]
        g.nodes.append(helper.make_node("Slice", [source, *bounds], [f"{name}_out"], name=f"{name}.slice"))
    for name, source in zip(STATE_NAMES, (p1_h, p1_c, p2_h, p2_c, d1_h, d1_c, d2_h, d2_c), strict=True):
        g.nodes.append(helper.make_node("Identity", [source], [f"{name}_out"], name=f"{name}.keep"))
    outputs += [info(f"{name}_out", shape) for name, shape in shapes.items()]
    graph = helper.make_graph(g.nodes, "prosip_deploy_stream", inputs, outputs, g.initializers)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)], producer_name="prosip-export")
    proto.ir_version = 8
    onnx.checker.check_model(proto)
    return proto
