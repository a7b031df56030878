"""What a stateful, streaming form of the shipped network would cost and lose (a design study for issue 14).

    python -m prosip.tools.streaming_study --cache cache/cmu_eval.npz --split val [--checkpoint models/default.pt]

The daemon runs the windowed network: for every frame, both 2-layer BiLSTMs over 26 frames from a zero
state — about 180 LSTM cell steps, which is most of its CPU (docs/PERFORMANCE.md). The streaming form
keeps every forward direction's state from frame to frame and re-runs only the backward directions over the
6 newest frames (20/1/5 → all of the past / 1 / 5): for the newest frame h and the output frame t = h - 5,

* prior layer 1: forward one step (frame h, kept), backward over h … t;
* prior layer 2: forward one step at t (kept: its input at t is final once frame t + 5 is in), then five
  steps t+1 … h from there (not kept: their inputs change with the next frame), backward over h … t;
* decoder layer 1 the same on [x, μ] of frames t … h; decoder layer 2: forward one step at t (kept),
  backward over h … t; the MLP at t.

That is 38 cell steps instead of 183. It is not the same function: the forward states remember more than
20 frames, and the backward pass at an earlier frame saw at most 5 frames ahead. This tool measures, with the
trained weights as they are (no retraining), both through ONNX Runtime: `prosip-eval`'s online metrics of the
streaming step (`build_step_graph`, written node by node) against the windowed deploy graph on a split, and
the CPU of one call of each, paced at 60 Hz as in the daemon (also of the step as torch's tracer exports it).
Results: docs/PERFORMANCE.md, "A streaming form of the same network".
"""

from __future__ import annotations

import argparse
import itertools
import time
from pathlib import Path

import numpy as np

from prosip.cli import add_version_argument
from prosip.errors import ProsipError, cli_entry
from prosip.models.stream_graph import SPAN, STATE_NAMES
from prosip.skeleton import FPS, WINDOW_FUTURE, WINDOW_PAST

AHEAD = WINDOW_FUTURE  # 5 frames of look-ahead


def streaming_step(model):
    """The per-frame step of the streaming form as a torch module (module docstring), exportable to ONNX.

    forward(x_new [1, 1, F], x_ring [1, SPAN-1+k, F], embed_ring [1, SPAN-1, W], fwd1_ring [1, SPAN-1, H],
    8 forward states [1, 1, H]) -> (rotations of frame t [1, 15, 3, 3], the three rings and 8 states, updated).
    k is the anchors' filter half-width: the sensored bones of frame t are filtered over t-k … t+k.
    """
    import torch
    from torch import nn

    from prosip.models.export import _unidirectional_copy

    if model.prior_encoder is None or model.decoder.body.lstm.num_layers != 2:
        raise ProsipError("the streaming study needs a ProSIP model with a learned prior and 2-layer LSTMs")

    class Step(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.model = model.eval()
            lstm_p, lstm_d = model.prior_encoder.body.lstm, model.decoder.body.lstm
            self.p1f, self.p1b = _unidirectional_copy(lstm_p, 0, False), _unidirectional_copy(lstm_p, 0, True)
            self.p2f, self.p2b = _unidirectional_copy(lstm_p, 1, False), _unidirectional_copy(lstm_p, 1, True)
            self.d1f, self.d1b = _unidirectional_copy(lstm_d, 0, False), _unidirectional_copy(lstm_d, 0, True)
            self.d2f, self.d2b = _unidirectional_copy(lstm_d, 1, False), _unidirectional_copy(lstm_d, 1, True)
            latent = model.cfg.latent
            self.mu_weight = nn.Parameter(model.prior_encoder.head.weight[:latent].detach().clone())
            self.mu_bias = nn.Parameter(model.prior_encoder.head.bias[:latent].detach().clone())

        def forward(self, x_new, x_ring, embed_ring, fwd1_ring, p1_h, p1_c, p2_h, p2_c, d1_h, d1_c, d2_h, d2_c):
            m = self.model
            e = m.prior_encoder.body.embed(x_new)
            fwd1_new, (p1_h, p1_c) = self.p1f(e, (p1_h, p1_c))  # frame h: final
            embeds = torch.cat([embed_ring, e], dim=1)  # frames t … h
            fwd1 = torch.cat([fwd1_ring, fwd1_new], dim=1)
            bwd1 = torch.flip(self.p1b(torch.flip(embeds, [1]))[0], [1])
            in2 = torch.cat([fwd1, bwd1], dim=-1)
            first, (p2_h, p2_c) = self.p2f(in2[:, :1], (p2_h, p2_c))  # frame t: final
            rest = self.p2f(in2[:, 1:], (p2_h, p2_c))[0]  # t+1 … h: from this frame's look-ahead only
            bwd2 = torch.flip(self.p2b(torch.flip(in2, [1]))[0], [1])
            mu = nn.functional.linear(torch.cat([torch.cat([first, rest], dim=1), bwd2], dim=-1),
                                      self.mu_weight, self.mu_bias)
            xs = torch.cat([x_ring, x_new], dim=1)  # frames t-k … h
            ed = m.decoder.body.embed(m.decoder_input(xs[:, -SPAN:], mu))
            first, (d1_h, d1_c) = self.d1f(ed[:, :1], (d1_h, d1_c))
            rest = self.d1f(ed[:, 1:], (d1_h, d1_c))[0]
            bwd1 = torch.flip(self.d1b(torch.flip(ed, [1]))[0], [1])
            in2 = torch.cat([torch.cat([first, rest], dim=1), bwd1], dim=-1)
            forward, (d2_h, d2_c) = self.d2f(in2[:, :1], (d2_h, d2_c))
            backward = self.d2b(torch.flip(in2, [1]))[0][:, -1:]
            rot = m.decoder.head(torch.cat([forward, backward], dim=-1), xs, index=xs.shape[1] - SPAN)[:, 0]
            return (rot, xs[:, 1:], embeds[:, 1:], fwd1[:, 1:], p1_h, p1_c, p2_h, p2_c, d1_h, d1_c, d2_h, d2_c)

    return Step().eval()


def initial_state(model, x0: np.ndarray) -> list[np.ndarray]:
    """Rings and states before the first frame: the rings hold the first frame (x) or zeros, the states zeros."""
    cfg = model.cfg
    smooth = int(cfg.anchor_smoothing)
    zeros = np.zeros((1, 1, cfg.lstm_hidden), np.float32)
    return [np.repeat(x0.reshape(1, 1, -1), SPAN - 1 + smooth, axis=1).astype(np.float32),
            np.zeros((1, SPAN - 1, cfg.width), np.float32), np.zeros((1, SPAN - 1, cfg.lstm_hidden), np.float32),
            *[zeros] * len(STATE_NAMES)]


def stream_sequence(run, state: list[np.ndarray], features: np.ndarray) -> np.ndarray:
    """A sequence's inputs (N, F) through a step function `run(x_new, *state) -> (rot, *state)`, padded like the
    online protocol (20 copies of the first frame before, 5 of the last after) -> (N, 15, 3, 3)."""
    padded = np.concatenate([np.repeat(features[:1], WINDOW_PAST, 0), features, np.repeat(features[-1:], AHEAD, 0)])
    out = []
    for k, frame in enumerate(padded.astype(np.float32)):
        rot, *state = run(frame.reshape(1, 1, -1), *state)
        if k >= WINDOW_PAST + AHEAD:  # the output of padded frame k - 5, a real frame from here on
            out.append(np.reshape(rot, (15, 3, 3)))
    return np.stack(out)


def loop_cost(fn, calls: int) -> float:
    """Median thread CPU ms of `fn()` called back to back (warm caches), after 20 calls of warm-up."""
    for _ in range(20):
        fn()
    times = []
    for _ in range(calls):
        c0 = time.thread_time_ns()
        fn()
        times.append(time.thread_time_ns() - c0)
    return float(np.median(times)) / 1e6


def paced_cost(fn, calls: int) -> float:
    """Median thread CPU ms of `fn()` called once every 1/60 s (as the daemon does; cold caches included)."""
    times = []
    due = time.monotonic()
    for _ in range(calls):
        due += 1.0 / FPS
        pause = due - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        c0 = time.thread_time_ns()
        fn()
        times.append(time.thread_time_ns() - c0)
    return float(np.median(times[calls // 10 :])) / 1e6


def build_step_graph(model):
    """The streaming step as `prosip-export --graph stream` writes it, without the pose post-processing (the
    windowed graph it is compared with has none either). Inputs and outputs as `streaming_step`'s, time-major."""
    from prosip.models.stream_graph import build_stream_graph

    return build_stream_graph(model, pose_outputs=False)


def time_major_state(state: list[np.ndarray]) -> list[np.ndarray]:
    """initial_state's rings ([1, T, C], batch-major as the torch step takes them) as [T, 1, C]."""
    return [np.ascontiguousarray(np.swapaxes(a, 0, 1)) for a in state[:3]] + list(state[3:])


class StreamingPoser:
    """A streaming step graph behind the evaluator's WindowModel interface (online protocol only).

    `step`: the node-by-node graph (time-major rings, `build_step_graph`) or the traced one (`export_step`,
    batch-major), as bytes or a path."""

    def __init__(self, windowed, step, model, time_major: bool = True) -> None:
        from prosip.poser import cpu_session

        self.contract = windowed.contract
        self.full_sequence = False
        self.session = cpu_session(step)
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.model = model
        self.features = windowed.features
        self.time_major = time_major

    def run(self, *tensors):
        return self.session.run(None, dict(zip(self.inputs, tensors, strict=True)))

    def initial_state(self, x0: np.ndarray) -> list[np.ndarray]:
        state = initial_state(self.model, x0)
        return time_major_state(state) if self.time_major else state

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        feats = self.features(ori, acc).astype(np.float32)
        return stream_sequence(self.run, self.initial_state(feats[0]), feats)


def export_step(model, path: Path) -> None:
    import warnings

    import torch

    from prosip.models.deploy_graph import OPSET

    step = streaming_step(model)
    example = [torch.from_numpy(a) for a in initial_state(model, np.zeros(model.cfg.input_features, np.float32))]
    names = ["x_new", "x_ring", "embed_ring", "fwd1_ring", *STATE_NAMES]
    outputs = ["reduced_rot", "x_ring_out", "embed_ring_out", "fwd1_ring_out", *[f"{n}_out" for n in STATE_NAMES]]
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")
        torch.onnx.export(step, (torch.zeros(1, 1, model.cfg.input_features), *example), str(path),
                          opset_version=OPSET, dynamo=False, input_names=names, output_names=outputs)


def study(checkpoint: Path, cache: str, split: str, limit: int, calls: int, workdir: Path) -> dict:
    import onnx
    import torch

    from prosip.evaluation.cli import load_body, load_split, static_pose_errors
    from prosip.evaluation.evaluate import evaluate_sequences
    from prosip.models.checkpoint import load_checkpoint
    from prosip.models.export import export_onnx
    from prosip.poser import OnnxPoser

    torch.set_num_threads(1)
    model, _ = load_checkpoint(checkpoint)
    windowed_path, traced_path = workdir / "windowed.onnx", workdir / "streaming_traced.onnx"
    export_onnx(model, windowed_path, pose_outputs=False)  # the deploy graph, as prosip-export writes it
    export_step(model, traced_path)
    windowed = OnnxPoser(windowed_path)
    step_graph = build_step_graph(model)
    nodes = StreamingPoser(windowed, step_graph.SerializeToString(), model)
    traced = StreamingPoser(windowed, str(traced_path), model, time_major=False)
    sequences = load_split(cache, split, limit)
    body, _ = load_body(None)
    result: dict = {"sequences": len(sequences), "node_counts": {
        "windowed": len(onnx.load(windowed_path).graph.node), "streaming": len(step_graph.graph.node),
        "traced": len(onnx.load(traced_path).graph.node)}}
    for name, poser in (("windowed", windowed), ("streaming", nodes)):
        evaluation, _ = evaluate_sequences(poser, sequences, body, label=name)
        pooled = evaluation.pooled()
        result[name] = {key: pooled[key][0] for key in ("jae", "jpe", "jitter")}
    result["static"] = {name: {pose: float(err.max()) for pose, err in static_pose_errors(poser, body).items()}
                        for name, poser in (("windowed", windowed), ("streaming", nodes))}
    feats = windowed.features(sequences[0].ori, sequences[0].acc).astype(np.float32)
    window = np.ascontiguousarray(feats[None, : windowed.window_length])

    def pusher(poser: StreamingPoser):
        frames = itertools.cycle(feats.reshape(-1, 1, 1, feats.shape[1]))
        state = poser.initial_state(feats[0])

        def push() -> None:
            nonlocal state
            _, *state = poser.run(next(frames), *state)

        return push

    catch_up = np.ascontiguousarray(feats[: windowed.window_length, None])  # 26 frames in one call [26, 1, F]
    catch_up_state = nodes.initial_state(feats[0])

    def catch_up_26() -> None:  # what the daemon's StreamingWindow runs after skipped frames, or a fresh start
        nodes.run(catch_up, *catch_up_state)

    forms = {"windowed": lambda: windowed.run(window), "streaming": pusher(nodes), "traced": pusher(traced),
             "catch_up": catch_up_26}
    costs: dict[str, list[float]] = {name: [] for name in forms}
    for _ in range(2):  # alternating rounds, so that every form sees the same machine
        for name, call in forms.items():
            costs[name].append(paced_cost(call, calls // 6))
    for name, call in forms.items():
        result[f"{name}_ms"] = float(np.median(costs[name]))
        result[f"{name}_loop_ms"] = loop_cost(call, max(calls, 20))
    return result


@cli_entry("streaming_study")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m prosip.tools.streaming_study", description=__doc__.splitlines()[0])
    add_version_argument(parser)
    parser.add_argument("--checkpoint", type=Path, default=Path("models/default.pt"), help="trained weights")
    parser.add_argument("--cache", required=True, help="prepared cache (prosip-prepare)")
    parser.add_argument("--split", default="val", help="split to measure (default: val)")
    parser.add_argument("--limit", type=int, default=0, help="only the first N sequences")
    parser.add_argument("--calls", type=int, default=600, help="paced calls per timing (default 600: 10 s)")
    args = parser.parse_args(argv)
    import tempfile

    with tempfile.TemporaryDirectory(prefix="prosip-streaming-") as tmp:
        r = study(args.checkpoint, args.cache, args.split, args.limit, args.calls, Path(tmp))
    print(f"{args.checkpoint} on {args.cache} split {args.split} ({r['sequences']} sequences), online protocol, "
          "prosip-eval's metrics:")
    print("| form | JAE (deg) | JPE (cm) | jitter (10² m/s³) |\n|---|---|---|---|")
    forms = (("windowed", "windowed (what the daemon runs)"), ("streaming", "streaming, weights as trained"))
    for name, label in forms:
        m = r[name]
        print(f"| {label} | {m['jae']:.2f} | {m['jpe']:.2f} | {m['jitter']:.2f} |")
    print("still poses, worst joint (deg): " + "; ".join(
        f"{name} " + ", ".join(f"{pose} {err:.1f}" for pose, err in r["static"][name].items()) for name, _ in forms))
    print("ONNX Runtime, one thread, median thread CPU per call (no pose outputs in any graph):")
    print("| graph | nodes | paced at 60 Hz (ms) | back to back (ms) |\n|---|---|---|---|")
    for name, label in (("windowed", "windowed deploy graph"), ("streaming", "streaming node by node"),
                        ("traced", "streaming traced by torch"),
                        ("catch_up", "streaming node by node, 26 frames in one call")):
        nodes = r["node_counts"]["streaming" if name == "catch_up" else name]
        print(f"| {label} | {nodes} | {r[name + '_ms']:.3f} | {r[name + '_loop_ms']:.3f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
