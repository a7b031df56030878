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
trained weights as they are (no retraining): the online JAE of the streaming form against the windowed one on
a split, and what its cell steps cost against the windowed network's (torch, one thread, paced at 60 Hz).
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from prosip.cli import add_version_argument
from prosip.errors import ProsipError, cli_entry
from prosip.skeleton import FPS, WINDOW_FUTURE, WINDOW_PAST

AHEAD = WINDOW_FUTURE  # 5 frames of look-ahead
SPAN = AHEAD + 1  # frames t … h


STATE_NAMES = ("p1_h", "p1_c", "p2_h", "p2_c", "d1_h", "d1_c", "d2_h", "d2_c")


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
            out.append(rot[0])
    return np.stack(out)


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


class StreamingPoser:
    """The streaming step's ONNX graph behind the evaluator's WindowModel interface (online protocol only)."""

    def __init__(self, windowed, step_path: Path, model) -> None:
        import onnxruntime as ort

        self.contract = windowed.contract
        self.full_sequence = False
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        self.session = ort.InferenceSession(str(step_path), options, providers=["CPUExecutionProvider"])
        self.inputs = [i.name for i in self.session.get_inputs()]
        self.model = model
        self.features = windowed.features

    def run(self, *tensors):
        return self.session.run(None, dict(zip(self.inputs, tensors, strict=True)))

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True) -> np.ndarray:
        feats = self.features(ori, acc).astype(np.float32)
        return stream_sequence(self.run, initial_state(self.model, feats[0]), feats)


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
    import torch

    from prosip.evaluation.cli import load_body, load_split
    from prosip.evaluation.evaluate import evaluate_sequences
    from prosip.models.checkpoint import load_checkpoint
    from prosip.models.export import export_onnx
    from prosip.poser import OnnxPoser

    torch.set_num_threads(1)
    model, _ = load_checkpoint(checkpoint)
    windowed_path, step_path = workdir / "windowed.onnx", workdir / "streaming_step.onnx"
    export_onnx(model, windowed_path, pose_outputs=False)  # the deploy graph, as prosip-export writes it
    export_step(model, step_path)
    windowed = OnnxPoser(windowed_path)
    streaming = StreamingPoser(windowed, step_path, model)
    sequences = load_split(cache, split, limit)
    body, _ = load_body(None)
    result: dict = {"sequences": len(sequences)}
    for name, poser in (("windowed", windowed), ("streaming", streaming)):
        evaluation, _ = evaluate_sequences(poser, sequences, body, label=name)
        pooled = evaluation.pooled()
        result[name] = {k: pooled[k][0] for k in ("jae", "jpe", "jitter")}
    feats = windowed.features(sequences[0].ori, sequences[0].acc).astype(np.float32)
    window = np.ascontiguousarray(feats[None, : windowed.window_length])
    frames = iter(np.resize(feats, (calls, feats.shape[1])))
    state = initial_state(model, feats[0])

    def push() -> None:
        nonlocal state
        _, *state = streaming.run(next(frames).reshape(1, 1, -1), *state)

    # alternating rounds, so that both see the same machine
    costs: dict[str, list[float]] = {"windowed": [], "streaming": []}
    for _ in range(2):
        costs["windowed"].append(paced_cost(lambda: windowed.run(window), calls // 4))
        costs["streaming"].append(paced_cost(push, calls // 4))
    result["windowed_ms"] = float(np.median(costs["windowed"]))
    result["streaming_ms"] = float(np.median(costs["streaming"]))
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
    print(f"ONNX Runtime, one thread, paced at 60 Hz, median thread CPU per frame (no pose outputs in either graph): "
          f"windowed {r['windowed_ms']:.3f} ms, streaming {r['streaming_ms']:.3f} ms "
          f"({r['windowed_ms'] / max(r['streaming_ms'], 1e-9):.2f}x less)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
