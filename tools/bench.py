"""`make bench` / prosip-bench: how fast the windowed ProSIP runs on this CPU, measured in one run.

    prosip-bench                                    # the shipped default model (models/default.pt), CMU test split
    prosip-bench --paper-size --skip daemon         # the paper-size network (random weights): timings only
    prosip-bench --checkpoint best.pt --cache cache/cmu_eval.npz --out bench.json
    prosip-bench --tiny --out /tmp/bench.json       # a tiny model and short runs (the smoke test)

Sections (docs/PERFORMANCE.md explains each and records a run):
  1. inference per output frame, batch 1, one 26-frame window, p50/p99 at 1 and 2 threads, for
     (a) the straightforward export of the full paper graph (`prosip-export --graph full`, read at
     index 20), the traced per-frame graph, and (b) the deploy graph the daemon runs (float32 and
     int8); the headline is (a)/(b);
  2. end-to-end added latency in the real daemon: hub frames at 60 Hz into a pty, `prosipd` reading
     it; per pose the daemon's own `latency_ms` (host arrival of the frame's last sample -> the
     publish call); the 5-frame look-ahead is reported separately;
  3. offline throughput of `prosip-eval` (frames/s) at 1 and 2 threads;
  4. the daemon's resident memory after `--rss-after` seconds and start -> first published pose;
  5. accuracy of every graph: JAE/JPE of each ONNX graph and of the float32 torch model on the split.

Every timing also records CPU time and the load average: on a shared machine the wall-clock
percentiles include time other processes took from us.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as _dt
import json
import math
import os
import platform
import signal
import socket
import subprocess
import sys
import tempfile
import termios
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from prosip import skeleton
from prosip.cli import add_version_argument, non_negative_int, positive_float, positive_int
from prosip.errors import InputFileError, ProsipError, cli_entry
from prosip.outputs import check_output_file, write_text
from prosip.translation import default_translation_path

#: Graph variants, in table order; "deploy_fp32" is what prosip-export writes for the daemon by default.
VARIANTS = {
    "full": "(a) full paper graph, every step (prosip-export --graph full), read at index 20",
    "deploy_traced": "per-frame graph traced through torch (--graph deploy --exporter torchscript)",
    "deploy_fp32": "(b) deploy graph, float32 (prosip-export --graph deploy), the daemon's",
    "deploy_int8": "deploy graph, int8 dynamic quantisation (prosip-export --graph deploy --precision int8)",
}
DAEMON_VARIANT = "deploy_fp32"
#: The same deploy graph without the pose outputs (the daemon then converts in numpy): the CPU baseline.
NUMPY_POST = "deploy_fp32_numpy_post"
HEADLINE_BASE = "full"
#: The same network as the streaming graph (prosip-export --graph stream: kept forward states, one frame a call).
STREAM = "deploy_stream"
#: The daemon runs of section 2 (results key -> what differs).
DAEMON_RUNS = {"daemon": "graph post-processing", "daemon_numpy_post": "numpy post-processing (baseline)",
               "daemon_translation": "graph post-processing + the packaged translation stage (prosipd's default)",
               "daemon_stream": "the streaming graph",
               "daemon_stream_translation": "the streaming graph + the packaged translation stage"}


# --- machine ------------------------------------------------------------------------------------------
def machine_info() -> dict[str, Any]:
    import onnxruntime

    model = platform.processor() or "unknown"
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    flags = ""
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as f:
        for line in f:
            if line.startswith("flags"):
                flags = line
                break
    isa = [name for name in ("avx2", "avx512f", "avx512_vnni", "avx_vnni", "amx_int8") if f" {name}" in flags]
    return {
        "cpu_model": model,
        "cpu_count": os.cpu_count(),
        "cpus_usable": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count(),
        "isa": isa,
        "platform": platform.platform(),
        "python": platform.python_version(),
        "onnxruntime": onnxruntime.__version__,
        "numpy": np.__version__,
        "load_average_start": list(os.getloadavg()),
        "niceness": os.nice(0),
    }


def percentiles(values_ms: list[float] | np.ndarray) -> dict[str, float]:
    v = np.asarray(values_ms, dtype=float)
    if v.size == 0:
        return {"n": 0}
    return {"n": int(v.size), "p50": round(float(np.percentile(v, 50)), 4),
            "p99": round(float(np.percentile(v, 99)), 4), "mean": round(float(v.mean()), 4),
            "min": round(float(v.min()), 4), "max": round(float(v.max()), 4)}


# --- models -------------------------------------------------------------------------------------------
def build_model(checkpoint: Path | None, tiny: bool, seed: int = 0):
    """The torch model: a trained checkpoint, else paper-size (or tiny) random weights."""
    import torch

    from prosip.models.checkpoint import load_checkpoint
    from prosip.models.export import TINY_MODEL_CONFIG
    from prosip.models.network import ModelConfig, ProSIP

    if checkpoint is not None:
        model, _ = load_checkpoint(checkpoint)
        return model, f"checkpoint {display_path(checkpoint)}"
    cfg = ModelConfig(**TINY_MODEL_CONFIG) if tiny else ModelConfig()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = ProSIP(cfg).eval()
    return model, f"{'tiny' if tiny else 'paper-size'} ProSIP, random weights (seed {seed}), not trained"


def export_variants(model, folder: Path, checkpoint: Path | None) -> dict[str, Path]:
    """Every graph variant as an ONNX file with its contract, plus a checkpoint for the torch reference."""
    from prosip.models.checkpoint import save_checkpoint
    from prosip.models.export import export_onnx

    folder.mkdir(parents=True, exist_ok=True)
    paths = {name: folder / f"{name}.onnx" for name in VARIANTS}
    training = {"note": "prosip-bench export"}
    export_onnx(model, paths["full"], graph="full", training=training)
    export_onnx(model, paths["deploy_traced"], graph="deploy", exporter="torchscript", training=training)
    export_onnx(model, paths["deploy_fp32"], graph="deploy", precision="fp32", training=training)
    export_onnx(model, paths["deploy_int8"], graph="deploy", precision="int8", training=training)
    paths[NUMPY_POST] = folder / f"{NUMPY_POST}.onnx"  # the daemon's graph before issue 14: post-processing in numpy
    export_onnx(model, paths[NUMPY_POST], graph="deploy", precision="fp32", training=training, pose_outputs=False)
    try:
        paths[STREAM] = folder / f"{STREAM}.onnx"
        export_onnx(model, paths[STREAM], graph="stream", training=training)
    except ProsipError:  # a network the streaming graph does not cover (the regressor, one LSTM layer)
        paths.pop(STREAM)
    if checkpoint is None:
        checkpoint = folder / "reference.pt"
        save_checkpoint(checkpoint, model)
    paths["torch_fp32"] = checkpoint
    return paths


# --- 1. inference per output frame --------------------------------------------------------------------
def sample_windows(cache: Path | None, layout: str, count: int, seed: int = 0) -> np.ndarray:
    """Real input windows in the model's input `layout` from the cache's test split when there is one, else
    seeded noise."""
    from prosip.features import normalize_imu, num_features

    rng = np.random.default_rng(seed)
    window = skeleton.WINDOW_PAST + 1 + skeleton.WINDOW_FUTURE
    features = num_features(layout)
    if cache is not None:
        from prosip.motion.cache import load_sequences

        seqs = [s for s in load_sequences(cache, "test") if len(s) >= window]
        if seqs:
            out = np.empty((count, window, features), np.float32)
            for k in range(count):
                s = seqs[rng.integers(len(seqs))]
                start = int(rng.integers(len(s) - window + 1))
                out[k] = normalize_imu(s.ori[start : start + window], s.acc[start : start + window], layout)
            return out
    return rng.standard_normal((count, window, features)).astype(np.float32)


def bench_inference(paths: dict[str, Path], windows: np.ndarray, iterations: int, warmup: int,
                    rounds: int = 4) -> dict[str, Any]:
    """Batch-1 calls of the session the daemon builds (OnnxPoser), one window per call.

    Per call: wall time (what the daemon waits) and process CPU time (the work, without the time other
    processes held the core; on a shared machine the wall p99 mostly measures them).

    The graphs take turns in `rounds` blocks so that a change in the machine's load hits all of them.
    """
    from prosip.poser import OnnxPoser

    sessions = {(name, threads): OnnxPoser(paths[name], threads=threads) for name in VARIANTS for threads in (1, 2)}
    times = {key: [] for key in sessions}
    cpu_times = {key: [] for key in sessions}
    cpu = dict.fromkeys(sessions, 0.0)
    wall = dict.fromkeys(sessions, 0.0)
    per_round = max(1, iterations // rounds)
    for r in range(rounds):
        for key, poser in sessions.items():
            run, names = poser.session.run, [poser.contract.output_name]
            feeds = [poser.feeds(w[None]) for w in windows]  # + root and bone offsets for pose-output graphs
            if r == 0:
                for k in range(warmup):
                    run(names, feeds[k % len(windows)])
            cpu0, wall0 = time.process_time(), time.perf_counter()
            for k in range(per_round):
                feed = feeds[(r * per_round + k) % len(windows)]
                c0, t0 = time.process_time(), time.perf_counter()
                run(names, feed)
                times[key].append(time.perf_counter() - t0)
                cpu_times[key].append(time.process_time() - c0)
            cpu[key] += time.process_time() - cpu0
            wall[key] += time.perf_counter() - wall0
    result: dict[str, Any] = {}
    for (name, threads), values in times.items():
        entry = result.setdefault(name, {"what": VARIANTS[name], "file_bytes": paths[name].stat().st_size})
        n = len(values)
        call_cpu = percentiles(np.asarray(cpu_times[(name, threads)]) * 1e3)
        entry[f"threads_{threads}"] = {**percentiles(np.asarray(values) * 1e3),
                                       "cpu_p50": call_cpu["p50"], "cpu_p99": call_cpu["p99"],
                                       "cpu_ms_per_frame": round(cpu[(name, threads)] / n * 1e3, 4),
                                       "cpu_per_wall": round(cpu[(name, threads)] / wall[(name, threads)], 3)}
    for threads in (1, 2):
        key = f"threads_{threads}"
        base = result[HEADLINE_BASE][key]
        result[f"speedup_{key}"] = {
            name: {"p50": round(base["p50"] / result[name][key]["p50"], 2),
                   "p99": round(base["p99"] / result[name][key]["p99"], 2),
                   "cpu": round(base["cpu_ms_per_frame"] / result[name][key]["cpu_ms_per_frame"], 2)}
            for name in VARIANTS}
    return result


def bench_session_options(path: Path, windows: np.ndarray, iterations: int) -> dict[str, Any]:
    """The daemon graph under other ONNX Runtime settings (1 thread unless named), same inputs."""
    import onnxruntime as ort

    def session(level, threads=1, spinning=True, parallel=False):
        o = ort.SessionOptions()
        o.graph_optimization_level = level
        o.intra_op_num_threads = threads
        o.inter_op_num_threads = 1
        o.execution_mode = ort.ExecutionMode.ORT_PARALLEL if parallel else ort.ExecutionMode.ORT_SEQUENTIAL
        o.add_session_config_entry("session.intra_op.allow_spinning", "1" if spinning else "0")
        return ort.InferenceSession(str(path), o, providers=["CPUExecutionProvider"])

    level = ort.GraphOptimizationLevel
    cases = {
        "opt_disabled": session(level.ORT_DISABLE_ALL),
        "opt_basic": session(level.ORT_ENABLE_BASIC),
        "opt_all": session(level.ORT_ENABLE_ALL),
        "opt_all_2threads_spinning": session(level.ORT_ENABLE_ALL, 2, spinning=True),
        "opt_all_2threads_no_spinning": session(level.ORT_ENABLE_ALL, 2, spinning=False),
        "opt_all_parallel_mode_2threads": session(level.ORT_ENABLE_ALL, 2, spinning=False, parallel=True),
    }
    from prosip.poser import OnnxPoser

    feeds = [OnnxPoser(path).feeds(w[None]) for w in windows]
    out = {}
    for name, sess in cases.items():
        for k in range(20):
            sess.run(None, feeds[k % len(windows)])
        times = np.empty(iterations)
        cpu0 = time.process_time()
        for k in range(iterations):
            t0 = time.perf_counter()
            sess.run(None, feeds[k % len(windows)])
            times[k] = time.perf_counter() - t0
        out[name] = {**percentiles(times * 1e3),
                     "cpu_ms_per_frame": round((time.process_time() - cpu0) / iterations * 1e3, 4)}
    return out


# --- 1b. the daemon's stages, per frame ---------------------------------------------------------------------
STAGES = ("assemble", "calibrate", "features", "inference", "post_processing", "translation", "fusion", "publish")


def bench_stages(model: Path, baseline: Path, frames: int, translation: Path | None = None,
                 stream: Path | None = None) -> dict[str, Any]:
    """What the daemon's main thread spends per frame in each stage, in-process, on the mock's 60 Hz stream.

    The same code the pipeline runs, stage by stage, timed with this thread's CPU clock (time.thread_time:
    the work, not the time other processes held the core) and the wall clock: assemble (six Samples ->
    Frame), calibrate (Frame -> CalibratedFrame), features (the window's ring buffer), inference (the ONNX
    Runtime call), post-processing (local rotations, forward kinematics, axis-angle: inside the graph for
    `model` — its share of the call is in `inference` then, only unpacking is left — in numpy for
    `baseline`, the same network exported without pose outputs), with a `translation` model (prosipd's
    default) translation (its window and ONNX Runtime call) and fusion (the root fusion, the foot lock and
    the axis-angle of the joints it bent), and publish (payload, msgpack, a ZeroMQ send to a connected
    subscriber). Reader threads (serial read, byte parsing) come on top: the daemon section measures the
    whole process. With `stream` (the same network as the streaming graph) a third run: its inference is the
    StreamingWindow's call, which feeds the kept state.

    The frames are paced at 60 Hz (the thread sleeps until the next frame is due, as the daemon waits for
    its data): a call after 16 ms of sleep runs on cold caches and costs measured 1.7x the same call in a
    tight loop, so an unpaced loop would understate the daemon's cost.
    """
    from prosip.drivers.mock import MockDevice

    mock = MockDevice(seed=0, fast=True, loop=True)
    sample_lists = [mock.read(0.0) for _ in range(frames + 40)]
    results: dict[str, Any] = {"frames": frames}
    results["translation_model"] = str(translation) if translation is not None else None
    runs = [("graph", model), ("numpy", baseline)] + ([("stream", stream)] if stream is not None else [])
    for label, path in runs:
        results[label] = _stage_costs(path, label != "numpy", sample_lists, mock.truth, translation)
    graph, numpy_ = results["graph"], results["numpy"]
    results["post_processing_speedup"] = round(numpy_["stages"]["post_processing"]["cpu_ms_per_frame"]
                                               / max(graph["stages"]["post_processing"]["cpu_ms_per_frame"], 1e-6), 2)
    results["inference_plus_post_speedup"] = round(
        (numpy_["stages"]["inference"]["cpu_ms_per_frame"] + numpy_["stages"]["post_processing"]["cpu_ms_per_frame"])
        / max(graph["stages"]["inference"]["cpu_ms_per_frame"] + graph["stages"]["post_processing"]
              ["cpu_ms_per_frame"], 1e-6), 2)
    results["main_thread_speedup"] = round(numpy_["cpu_ms_per_frame"] / max(graph["cpu_ms_per_frame"], 1e-6), 2)
    return results


def _stage_costs(path: Path, in_graph: bool, sample_lists: list, truth, translation: Path | None = None
                 ) -> dict[str, Any]:
    import zmq

    from prosip.calibration.tpose import Calibration
    from prosip.daemon.assembler import FrameAssembler
    from prosip.daemon.publisher import Publisher, pose_payload_from_graph
    from prosip.features import reduced_to_full_local
    from prosip.motion.body import builtin_body
    from prosip.poser import OnnxPoser
    from prosip.rotations import matrix_to_axis_angle
    from prosip.translation import FootLock, OnnxTranslator, RootFuser

    cal = Calibration(r_mi=np.broadcast_to(truth.R_MI, (6, 3, 3)), r_sb=truth.R_SB, acc_offset=np.zeros((6, 3)),
                      sensor_ids=[f"mock:{i}" for i in range(6)])
    body = builtin_body()
    poser = OnnxPoser(path)
    post_names = poser.contract.pose_outputs
    if in_graph != (post_names is not None):
        raise ProsipError(f"{path}: pose outputs {'missing' if in_graph else 'present'} in the graph")
    names = [poser.contract.output_name] + ([post_names[k] for k in ("local_rot", "axis_angle", "joints")]
                                            if post_names else [])
    window = poser.online_window()
    window.set_body(body.bone_offsets)
    stream = OnnxTranslator(translation).stream() if translation is not None else None
    fuser, lock = RootFuser(), FootLock()
    assembler = FrameAssembler()
    ctx = zmq.Context.instance()
    endpoint = f"inproc://prosip-bench-stages-{path.stem}"
    publisher = Publisher(endpoint, sndhwm=100_000, context=ctx)
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.connect(endpoint)
    time.sleep(0.05)
    cpu: dict[str, list[int]] = {k: [] for k in STAGES}
    wall: dict[str, list[int]] = {k: [] for k in STAGES}

    def timed(stage: str, fn, *args):
        c0, t0 = time.thread_time_ns(), time.perf_counter_ns()
        out = fn(*args)
        cpu[stage].append(time.thread_time_ns() - c0)
        wall[stage].append(time.perf_counter_ns() - t0)
        return out

    def assemble(samples):
        out = []
        for sample in samples:
            out += assembler.add(sample)
        return out

    def numpy_post(outs, root):
        local = reduced_to_full_local(outs[0][0, 0], root)
        _, joints = body.forward(local)
        return matrix_to_axis_angle(local).reshape(72), joints.reshape(72), local

    def fuse(result, moved):  # as Pipeline._publish: root fusion, foot lock, the bent joints' axis-angle
        axis_angle, joints, local = result
        joints = np.asarray(joints, dtype=np.float64).reshape(-1, 3)
        root = fuser.step(joints, moved.contact, moved.velocity)
        local, joints, axis_angle, _ = lock.step_with_axis_angle(local, joints, axis_angle, root, moved.contact)
        return axis_angle, joints.reshape(-1), local

    def publish(result, tag, seq):
        payload = pose_payload_from_graph(seq, tag.time, result[0], result[1], tag.stale)
        payload["latency_ms"] = 0.0
        return publisher.publish_payload(payload)

    seq = 0
    due = time.monotonic()
    for k, samples in enumerate(sample_lists):
        due += 1.0 / skeleton.FPS
        pause = due - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        if k == 40:  # warm-up done: the first frames fill the window
            for v in (*cpu.values(), *wall.values()):
                v.clear()
        for frame in timed("assemble", assemble, samples):
            c = timed("calibrate", cal.apply, frame)
            timed("features", window.push, c.ori, c.acc, c, False)
            moved = timed("translation", stream.push, c.ori, c.acc) if stream is not None else None
            if window.pushed <= window.delay:
                continue
            if poser.contract.stream is not None:  # the streaming graph: its runner feeds the kept state
                out = timed("inference", window.infer)
                result = timed("post_processing", lambda o: (o.axis_angle, o.joints, o.local_rot), out)
            else:
                root = window.ring.root(window.read_index)
                feeds = poser.feeds(window.ring.window(), root[None], window.offsets)
                outs = timed("inference", poser.session.run, names, feeds)
                if in_graph:
                    result = timed("post_processing", lambda o: (o[2][0], o[3][0], o[1][0]), outs)
                else:
                    result = timed("post_processing", numpy_post, outs, root)
            if moved is not None:
                result = timed("fusion", fuse, result, moved)
            timed("publish", publish, result, window.ring.tag(window.read_index), seq)
            seq += 1
            with contextlib.suppress(zmq.Again):
                while True:
                    sub.recv_multipart(zmq.NOBLOCK)
    sub.close(linger=0)
    publisher.close()
    frames = max(1, len(cpu["calibrate"]))  # assembly is timed per read, the others per frame
    stages = {stage: {"cpu_ms_per_frame": round(float(np.sum(cpu[stage]) / 1e6 / frames), 4),
                      **percentiles(np.asarray(wall[stage]) / 1e6)} for stage in STAGES}  # 0 for a stage not run
    total = sum(v["cpu_ms_per_frame"] for v in stages.values())
    return {"model": str(path), "stages": stages, "cpu_ms_per_frame": round(total, 4),
            "fraction_of_a_core_at_60hz": round(total * skeleton.FPS / 1e3, 4)}


# --- 2 + 4. the daemon --------------------------------------------------------------------------------
def bench_state_binding(path: Path, calls: int, rounds: int = 6) -> dict[str, Any]:
    """The streaming graph's kept state bound in place (the daemon's `KeptStateCall`) against the same graph
    with its state fed through `session.run` on every call (the daemon until 2026-12-24): thread CPU per call,
    one frame a call, paced at 60 Hz, the two in alternating rounds (separate sessions of the same file)."""
    from prosip.poser import KeptStateCall, OnnxPoser, initial_stream_state

    posers = {"bound": OnnxPoser(path), "fed": OnnxPoser(path)}
    c = posers["bound"].contract
    post = c.pose_outputs
    outputs = [c.output_name] + ([post["local_rot"], post["axis_angle"], post["joints"]] if post else [])
    fixed = {} if not post else {post["root_input"]: np.eye(3, dtype=np.float32)[None],
                                 post["offsets_input"]: posers["bound"].default_offsets()}
    rows = np.random.default_rng(0).standard_normal((calls + 1, 1, 1, posers["bound"].num_features)).astype(np.float32)
    bound = KeptStateCall(posers["bound"], c.stream, outputs, dict(fixed), c.input_name)
    bound.start(rows[0, 0, 0])
    state = initial_stream_state(c.stream, rows[0, 0, 0])
    session, names = posers["fed"].session, outputs + [st["output"] for st in c.stream["states"]]

    last: list[np.ndarray] = []

    def fed(frame: np.ndarray) -> None:
        values = session.run(names, {c.input_name: frame, **fixed, **state})
        for st, value in zip(c.stream["states"], values[len(outputs) :], strict=True):
            state[st["input"]] = value
        last[:] = values[: len(outputs)]

    bound_out: list[np.ndarray] = []

    def bound_run(frame: np.ndarray) -> None:
        bound_out[:] = bound.run(frame)

    runs = {"bound": bound_run, "fed": fed}
    cpu: dict[str, list[float]] = {k: [] for k in runs}
    per_round = max(1, calls // rounds)
    for r in range(rounds):
        for key, run in runs.items():
            for k in range(per_round):
                frame = rows[1 + (r * per_round + k) % calls]
                c0 = time.thread_time()
                run(frame)
                cpu[key].append((time.thread_time() - c0) * 1e3)
                time.sleep(1 / skeleton.FPS)
    result: dict[str, Any] = {"what": "streaming graph, one frame a call paced at 60 Hz, thread CPU ms per call",
                              "calls": per_round * rounds}
    for key, values in cpu.items():
        result[key] = {"cpu_p50": round(float(np.median(values)), 4), "cpu_mean": round(float(np.mean(values)), 4)}
    result["saved_ms_p50"] = round(result["fed"]["cpu_p50"] - result["bound"]["cpu_p50"], 4)
    # the same frames in the same order through both: the same outputs
    result["max_output_difference"] = float(max(np.abs(a - b).max() for a, b in zip(bound_out, last, strict=True)))
    return result


def bench_call_floor(calls: int, rounds: int = 6) -> dict[str, Any]:
    """What one ONNX Runtime call costs before it does any work, on this machine: a one-node graph (Identity of
    one frame's features) through `session.run` and through a bound call, paced at 60 Hz as the daemon calls
    (the thread sleeps between frames, so the code and data of the call go cold) and back to back (warm);
    thread CPU per call, the four in alternating rounds. The paced figures are a floor under every per-frame
    stage that calls into ONNX Runtime; their distance from the warm ones is the machine, not the graph."""
    import onnx
    import onnxruntime as ort
    from onnx import TensorProto, helper

    from prosip.poser import cpu_session

    width = 72
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "floor",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 1, width])],
                              [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 1, width])])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    onnx.checker.check_model(model)
    session = cpu_session(model.SerializeToString())  # the daemon's session options
    frame = np.zeros((1, 1, width), np.float32)
    binding = session.io_binding()
    binding.bind_cpu_input("x", frame)
    binding.bind_ortvalue_output("y", ort.OrtValue.ortvalue_from_numpy(np.zeros_like(frame)))
    calls_by_kind = {"run": lambda: session.run(None, {"x": frame}),
                     "bound": lambda: session.run_with_iobinding(binding)}
    cpu: dict[str, list[float]] = {f"{kind}_{pace}": [] for kind in calls_by_kind for pace in ("paced", "warm")}
    per_round = max(1, calls // rounds)
    for _ in range(rounds):
        for kind, call in calls_by_kind.items():
            for pace in ("paced", "warm"):
                for _ in range(per_round):
                    c0 = time.thread_time()
                    call()
                    cpu[f"{kind}_{pace}"].append((time.thread_time() - c0) * 1e3)
                    if pace == "paced":
                        time.sleep(1 / skeleton.FPS)
    result: dict[str, Any] = {"what": "one-node ONNX Runtime graph, thread CPU ms per call, paced at 60 Hz or "
                                      "back to back", "calls": per_round * rounds}
    for key, values in cpu.items():
        result[key] = {"cpu_p50": round(float(np.median(values)), 4), "cpu_mean": round(float(np.mean(values)), 4)}
    return result


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def _proc_status(pid: int) -> dict[str, float]:
    """VmRSS / VmHWM in MB and CPU seconds (utime + stime) of a process, from /proc."""
    out: dict[str, float] = {}
    with contextlib.suppress(OSError):
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            key, _, value = line.partition(":")
            if key in ("VmRSS", "VmHWM"):
                out[key] = round(int(value.split()[0]) / 1024, 1)
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        out["cpu_s"] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def _calibrate_over_pty(port: str, heading: str, out: Path, master: int, slave: int) -> None:
    """prosip-calibrate against the hub pty while the mock stands in its T-pose (the user's first step).

    The mock starts (in its T-pose) only once prosip-calibrate holds the port: on a busy machine its start-up
    can take longer than the T-pose lasts.
    """
    from prosip.tools.hub_sim import mock_frames, start_background

    cmd = [sys.executable, "-m", "prosip.calibration.cli", "--device", port, "--out", str(out), "--non-interactive",
           "--seconds", "1", "--heading-axis", heading]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sim = None
    try:
        deadline = time.monotonic() + 60
        while proc.poll() is None and not _holds_file(proc.pid, port) and time.monotonic() < deadline:
            time.sleep(0.01)
        termios.tcflush(slave, termios.TCIFLUSH)
        writer = GatedWriter(master)
        writer.open.set()
        sim = start_background(mock_frames(seed=0, loop=True), writer, rate=skeleton.FPS)
        _, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if sim is not None:
            sim.stop.set()
            sim.thread.join(timeout=2)  # type: ignore[attr-defined]
    if proc.returncode != 0 or not out.is_file():
        raise ProsipError(f"prosip-calibrate over {port} failed: {stderr.strip().splitlines()[-1:]}")


class GatedWriter:
    """Writes to the pty master only while open: a UART loses what arrives while no one has the port open.

    (A pty instead buffers it, and the daemon would start on a backlog that no real hub produces.)
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        self.open = threading.Event()
        self.dropped = 0
        self.last_write = math.nan
        self.late_writes = 0  # writes more than 50 ms after the previous one: the simulator itself stalled

    def __call__(self, data: bytes) -> int:
        if not self.open.is_set():
            self.dropped += 1
            return len(data)
        now = time.monotonic()
        if now - self.last_write > 0.05:
            self.late_writes += 1
        self.last_write = now
        return os.write(self.fd, data)


def _holds_file(pid: int, path: str) -> bool:
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                if os.readlink(f"/proc/{pid}/fd/{fd}") == path:
                    return True
    return False


#: How long prosipd may take from its start to its first pose before the daemon section gives up.
DAEMON_START_LIMIT_S = 120.0


def bench_daemon(model: Path, seconds: float, rss_after: float, threads: int = 1,
                 translation: Path | None = None) -> dict[str, Any]:
    """Hub frames at 60 Hz into a pty -> the real prosipd; latency from its pose messages, RSS from /proc.

    `translation`: also run that translation stage, as prosipd does with its packaged models (a daemon
    given its pose model by --model runs none unless told).
    """
    import msgpack
    import zmq

    from prosip.drivers.mock import MockDevice
    from prosip.tools.hub_sim import mock_frames, open_pty, start_background

    heading = ",".join(f"{v:.9f}" for v in MockDevice(seed=0, fast=True).truth.R_SB[skeleton.ROOT_SENSOR][:, 2])
    master, slave, port = open_pty()
    ctx = zmq.Context.instance()
    sub = ctx.socket(zmq.SUB)
    proc = None
    sim = None
    with tempfile.TemporaryDirectory(prefix="prosip-bench-") as tmp:
        try:
            calibration = Path(tmp) / "calibration.json"
            _calibrate_over_pty(port, heading, calibration, master, slave)
            writer = GatedWriter(master)
            sim = start_background(mock_frames(seed=0, loop=True), writer, rate=skeleton.FPS)
            endpoint = _free_endpoint()
            config = Path(tmp) / "prosipd.toml"
            config.write_text("[publisher]\nstatus_interval = 1.0\n")
            sub.setsockopt(zmq.SUBSCRIBE, b"pose")
            sub.setsockopt(zmq.SUBSCRIBE, b"status")
            sub.setsockopt(zmq.RCVHWM, 1_000_000)
            sub.connect(endpoint)
            termios.tcflush(slave, termios.TCIFLUSH)
            cmd = [sys.executable, "-m", "prosip.daemon.main", "--device", port, "--model", str(model),
                   "--calibration", str(calibration), "--endpoint", endpoint, "--config", str(config),
                   "--threads", str(threads), "--log-level", "warning"]
            if translation is not None:
                cmd += ["--translation-model", str(translation)]
            started = time.monotonic()
            proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            latencies, received, first_pose, rss, cpu_marks, port_open = [], [], None, None, [], None
            with_root = 0  # poses that carry a root position (the translation stage ran)
            last_status: dict[str, Any] = {}
            deadline = started + max(seconds, rss_after) + 0.5
            # `seconds` of streaming from the first pose on: a loaded machine may take seconds to start prosipd
            while time.monotonic() < (deadline if first_pose is not None else started + DAEMON_START_LIMIT_S):
                if port_open is None and _holds_file(proc.pid, port):
                    port_open = time.monotonic() - started
                    termios.tcflush(slave, termios.TCIFLUSH)
                    writer.open.set()
                if proc.poll() is not None:
                    raise ProsipError(f"prosipd exited with {proc.returncode}: {proc.stderr.read().strip()[-300:]}")
                if sub.poll(5 if port_open is None else 50):
                    topic, payload = sub.recv_multipart()
                    now = time.monotonic()
                    msg = msgpack.unpackb(payload)
                    if topic == b"status":
                        last_status = msg
                        continue
                    if first_pose is None:
                        first_pose = now - started
                        deadline = max(deadline, now + seconds)
                        cpu_marks.append((now, _proc_status(proc.pid).get("cpu_s", 0.0)))
                    with_root += "trans" in msg
                    if msg.get("latency_ms") is not None:
                        latencies.append(float(msg["latency_ms"]))
                        received.append(now - started)
                if rss is None and time.monotonic() - started >= rss_after:
                    rss = _proc_status(proc.pid)
                    cpu_marks.append((time.monotonic(), rss.get("cpu_s", 0.0)))
            end_status = _proc_status(proc.pid)
            cpu_marks.append((time.monotonic(), end_status.get("cpu_s", 0.0)))
        finally:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
                try:
                    proc.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
            if sim is not None:
                sim.stop.set()
                sim.thread.join(timeout=2)  # type: ignore[attr-defined]
            sub.close(linger=0)
            os.close(master)
            os.close(slave)
    if first_pose is None:
        raise ProsipError("prosipd published no pose during the benchmark")
    streaming_s = cpu_marks[-1][0] - cpu_marks[0][0]
    # A frame read in the same chunk as the one before it (host arrival within 1 ms, instead of 16.7 ms
    # later) comes from a backlog: the daemon or the simulator was not running for a while (a busy
    # machine) and the poses of the backlog are computed one after the other.
    lat = np.asarray(latencies)
    arrival = np.asarray(received) - lat / 1e3
    backlog = np.zeros(len(lat), bool)
    backlog[1:] = np.diff(arrival) < 1e-3
    bursts = int(np.count_nonzero(backlog[1:] & ~backlog[:-1])) if len(lat) > 1 else 0
    daemon_cpu = (cpu_marks[-1][1] - cpu_marks[0][1]) / streaming_s if streaming_s > 0 else None
    return {
        "what": "hub protocol at 60 Hz (mock motion) -> pty -> prosipd (calibration file from prosip-calibrate "
                "over the same pty); latency_ms = daemon's host arrival of a frame's last sample -> publish call",
        "model": str(model),
        "threads": threads,
        "seconds": seconds,
        "poses": len(latencies),
        "poses_with_root_position": with_root,
        "added_latency_ms": percentiles(latencies),
        "added_latency_ms_frames_not_in_a_backlog": percentiles(lat[~backlog]),
        "backlog_poses": int(backlog.sum()),
        "backlog_bursts": bursts,
        "simulator_stalls_over_50ms": max(0, writer.late_writes - 1),
        "lookahead_ms": round(skeleton.WINDOW_FUTURE / skeleton.FPS * 1e3, 1),
        "start_to_first_pose_s": round(first_pose, 3),
        "start_to_port_open_s": round(port_open, 3) if port_open is not None else None,
        "rss_after_s": rss_after,
        "rss_mb": rss.get("VmRSS") if rss else None,
        "rss_peak_mb": end_status.get("VmHWM"),
        "slowest_poses": [{"at_s": round(received[i], 3), "latency_ms": latencies[i]}
                          for i in sorted(np.argsort(latencies)[-10:])] if latencies else [],
        "daemon_cpu_fraction_of_a_core": round(daemon_cpu, 4) if daemon_cpu is not None else None,
        "frames_assembled": last_status.get("frames"),
        "frames_skipped": last_status.get("skipped"),  # poses skipped to stay real-time (a starved machine)
        "daemon_cpu_ms_per_pose": round((cpu_marks[-1][1] - cpu_marks[0][1]) * 1e3 / max(1, len(latencies)), 4),
    }


# --- 3 + 5. prosip-eval ---------------------------------------------------------------------------------
def run_eval(model: Path, cache: Path, threads: int, limit: int, folder: Path) -> dict[str, Any]:
    """prosip-eval's own main, as a user runs it; frames/s is its timing of the evaluation loop."""
    import io

    from prosip.evaluation.cli import main as eval_main

    out = folder / f"{model.stem}_t{threads}"
    argv = [str(model), "--cache", str(cache), "--split", "test", "--threads", str(threads), "--no-plots",
            "--quiet", "--out", str(out)]
    if limit:
        argv += ["--limit", str(limit)]
    started, cpu0 = time.perf_counter(), time.process_time()
    with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()) as err:
        code = eval_main(argv)
    wall, cpu = time.perf_counter() - started, time.process_time() - cpu0
    if code != 0:
        raise ProsipError(f"prosip-eval {model.name} failed: {err.getvalue().strip()[-300:]}")
    data = json.loads((out / "results.json").read_text())["models"][0]
    pooled = data["pooled"]
    return {"threads": threads, "frames": pooled["frames"], "sequences": pooled["sequences"],
            "frames_per_second": data["info"]["frames_per_second"], "eval_seconds": data["info"]["seconds"],
            "call_wall_s": round(wall, 2), "call_cpu_s": round(cpu, 2),
            "frames_per_cpu_second": round(pooled["frames"] / cpu, 1) if cpu > 0 else None,
            "cpu_per_wall": round(cpu / wall, 3) if wall > 0 else None,
            "jae_deg": pooled["jae"]["mean"], "jpe_cm": pooled["jpe"]["mean"],
            "frame_jae": np.concatenate([np.asarray(s["frame_jae"]) for s in data["per_sequence"]])}


def bench_eval(paths: dict[str, Path], cache: Path, limit: int, folder: Path) -> tuple[dict, dict]:
    throughput: dict[str, Any] = {"model": str(paths[DAEMON_VARIANT])}
    runs = {}
    for threads in (1, 2):
        runs[threads] = run_eval(paths[DAEMON_VARIANT], cache, threads, limit, folder)
        throughput[f"threads_{threads}"] = {k: v for k, v in runs[threads].items() if k != "frame_jae"}
    reference = run_eval(paths["torch_fp32"], cache, 1, limit, folder)
    accuracy: dict[str, Any] = {"reference": "float32 torch model (prosip-eval on the checkpoint)",
                                "torch_fp32": {"jae_deg": reference["jae_deg"], "jpe_cm": reference["jpe_cm"],
                                               "frames_per_second": reference["frames_per_second"]}}
    for name in VARIANTS:
        result = runs[1] if name == DAEMON_VARIANT else run_eval(paths[name], cache, 1, limit, folder)
        accuracy[name] = {
            "jae_deg": result["jae_deg"], "jpe_cm": result["jpe_cm"],
            "jae_minus_fp32_deg": round(result["jae_deg"] - reference["jae_deg"], 4),
            "jpe_minus_fp32_cm": round(result["jpe_cm"] - reference["jpe_cm"], 4),
            "mean_abs_frame_jae_change_deg": round(float(np.abs(result["frame_jae"] - reference["frame_jae"]).mean()),
                                                   4),
            "frames_per_second": result["frames_per_second"],
        }
    return throughput, accuracy


# --- report -------------------------------------------------------------------------------------------
def table(results: dict[str, Any]) -> str:
    lines = [f"prosip-bench — {results['machine']['cpu_model']}, {results['machine']['cpu_count']} CPUs, "
             f"load {results['machine']['load_average_start'][0]:.1f} at start; model: {results['model']}", ""]
    inf = results.get("inference")
    if inf:
        lines += ["1. inference per output frame, batch 1, 26-frame window (ms; wall p50/p99, CPU p50/p99 per call)",
                  f"   {'graph':15s} {'1 thread: p50':>13s} {'p99':>7s} {'cpu50':>7s} {'cpu99':>7s}   "
                  f"{'2 threads: p50':>14s} {'p99':>7s} {'cpu50':>7s} {'cpu99':>7s}   {'(a)/x p50':>9s}"]
        for name in VARIANTS:
            cells = [f"{t[k]:{w}.3f}" for t in (inf[name]["threads_1"], inf[name]["threads_2"])
                     for k, w in (("p50", 13), ("p99", 7), ("cpu_p50", 7), ("cpu_p99", 7))]
            lines.append(f"   {name:15s} {' '.join(cells[:4])}   {' '.join(cells[4:])}   "
                         f"{inf['speedup_threads_1'][name]['p50']:9.2f}")
    st = results.get("stages")
    if st:
        with_stage = f"; translation stage {st['translation_model']}" if st.get("translation_model") else ""
        lines += ["", f"1b. daemon main thread per frame, CPU ms ({st['frames']} frames of the mock paced at 60 Hz, "
                      f"in-process{with_stage})",
                  f"   {'stage':16s} {'graph post':>10s} {'numpy post':>10s}"
                  + (f" {'streaming':>10s}" if "stream" in st else "")]
        runs = [r for r in ("graph", "numpy", "stream") if r in st]
        for stage in STAGES:
            lines.append(f"   {stage:16s} " + " ".join(f"{st[r]['stages'][stage]['cpu_ms_per_frame']:10.4f}"
                                                    for r in runs))
        lines.append(f"   {'all':16s} " + " ".join(f"{st[r]['cpu_ms_per_frame']:10.4f}" for r in runs)
                     + "   (= " + " / ".join(f"{100 * st[r]['fraction_of_a_core_at_60hz']:.1f} %" for r in runs)
                     + f" of a core at 60 Hz; inference + post {st['inference_plus_post_speedup']:.2f}x)")
    sb = results.get("stream_state")
    if sb:
        lines += ["", f"1c. streaming graph call, thread CPU per call paced at 60 Hz ({sb['calls']} calls each): "
                      f"state bound in place {sb['bound']['cpu_p50']:.3f} ms p50, fed through session.run "
                      f"{sb['fed']['cpu_p50']:.3f} ms (saves {sb['saved_ms_p50']:.3f} ms)"]
    fl = results.get("call_floor")
    if fl:
        lines += ["", f"1d. an empty ONNX Runtime call (one Identity node), thread CPU p50 ({fl['calls']} calls "
                      f"each): session.run {fl['run_paced']['cpu_p50']:.3f} ms paced at 60 Hz, "
                      f"{fl['run_warm']['cpu_p50']:.3f} ms back to back; bound {fl['bound_paced']['cpu_p50']:.3f} / "
                      f"{fl['bound_warm']['cpu_p50']:.3f} ms (the machine's floor under each per-frame call)"]
    for key, label in DAEMON_RUNS.items():
        d = results.get(key)
        if not d:
            continue
        lat = d["added_latency_ms"]
        lines += ["", f"2. [{label}] end-to-end added latency at 60 Hz over a pty ({d['poses']} poses): "
                      f"p50 {lat['p50']:.3f} ms, "
                  f"p99 {lat['p99']:.3f} ms, max {lat['max']:.3f} ms; look-ahead {d['lookahead_ms']} ms (inherent)",
                  f"   frames not read in a backlog ({d['added_latency_ms_frames_not_in_a_backlog']['n']}): p50 "
                  f"{d['added_latency_ms_frames_not_in_a_backlog']['p50']:.3f} ms, p99 "
                  f"{d['added_latency_ms_frames_not_in_a_backlog']['p99']:.3f} ms; {d['backlog_poses']} poses in "
                  f"{d['backlog_bursts']} backlog bursts, simulator stalls > 50 ms: {d['simulator_stalls_over_50ms']}",
                  f"4. daemon RSS after {d['rss_after_s']:g} s: {d['rss_mb']} MB (peak {d['rss_peak_mb']} MB); "
                  f"start -> first pose {d['start_to_first_pose_s']:.3f} s; daemon CPU "
                  f"{100 * (d['daemon_cpu_fraction_of_a_core'] or 0):.1f} % of a core (target <= 10 %), "
                  f"{d.get('daemon_cpu_ms_per_pose')} ms per pose; frames skipped {d.get('frames_skipped')} of "
                  f"{d.get('frames_assembled')}"]
    t = results.get("throughput")
    if t:
        lines += ["", f"3. prosip-eval throughput ({t['threads_1']['frames']} frames): "
                  f"{t['threads_1']['frames_per_second']:.0f} frames/s at 1 thread, "
                  f"{t['threads_2']['frames_per_second']:.0f} frames/s at 2 threads "
                  f"(per CPU second of the whole call: {t['threads_1']['frames_per_cpu_second']:.0f} and "
                  f"{t['threads_2']['frames_per_cpu_second']:.0f}; CPU/wall {t['threads_1']['cpu_per_wall']:.2f} and "
                  f"{t['threads_2']['cpu_per_wall']:.2f})"]
    a = results.get("accuracy")
    if a:
        lines += ["", "5. accuracy on the test split (JAE deg / JPE cm; change vs the float32 torch model)",
                  f"   {'torch_fp32':15s} {a['torch_fp32']['jae_deg']:8.3f} {a['torch_fp32']['jpe_cm']:8.3f}"]
        for name in VARIANTS:
            r = a[name]
            lines.append(f"   {name:15s} {r['jae_deg']:8.3f} {r['jpe_cm']:8.3f}   ΔJAE {r['jae_minus_fp32_deg']:+.4f}"
                         f"  ΔJPE {r['jpe_minus_fp32_cm']:+.4f}  mean |Δ frame JAE| "
                         f"{r['mean_abs_frame_jae_change_deg']:.4f}")
    return "\n".join(lines) + "\n"


def markdown(results: dict[str, Any]) -> str:
    """The same figures as markdown tables (docs/PERFORMANCE.md embeds them)."""
    m = results["machine"]
    out = [f"Run {results['created']}: `{results['command']}`  ",
           f"Machine: {m['cpu_model']}, {m['cpu_count']} CPUs ({', '.join(m['isa'])}), onnxruntime {m['onnxruntime']}, "
           f"load average {m['load_average_start'][0]:.1f} at start, {m['load_average_end'][0]:.1f} at end, "
           f"niceness {m['niceness']}  ",
           f"Model: {results['model']}", ""]
    inf = results.get("inference")
    if inf:
        out += ["| graph | 1 thread p50 | p99 | CPU p50 | CPU p99 | 2 threads p50 | p99 | CPU p50 | CPU p99 | "
                "(a)/x p50, 1 thread | file |", "|---|" + "---:|" * 10]
        for name in VARIANTS:
            cells = [f"{t[k]:.3f}" for t in (inf[name]["threads_1"], inf[name]["threads_2"])
                     for k in ("p50", "p99", "cpu_p50", "cpu_p99")]
            out.append(f"| `{name}` | {' | '.join(cells)} | {inf['speedup_threads_1'][name]['p50']:.2f}× | "
                       f"{inf[name]['file_bytes'] / 1e6:.1f} MB |")
        out.append("")
    opts = results.get("session_options")
    if opts:
        out += ["| daemon graph, session options | p50 | p99 | CPU ms/frame |", "|---|---:|---:|---:|"]
        out += [f"| {k} | {v['p50']:.3f} | {v['p99']:.3f} | {v['cpu_ms_per_frame']:.3f} |" for k, v in opts.items()]
        out.append("")
    st = results.get("stages")
    if st:
        title = "daemon main thread, CPU ms per frame" + (" (with the translation stage)" if st.get("translation_model")
                                                           else "")
        runs = [r for r in ("graph", "numpy", "stream") if r in st]
        heads = {"graph": "graph post-processing", "numpy": "numpy post-processing", "stream": "streaming graph"}
        out += [f"| {title} | " + " | ".join(heads[r] for r in runs) + " |", "|---|" + "---:|" * len(runs)]
        out += [f"| {stage.replace('_', '-')} | " + " | ".join(f"{st[r]['stages'][stage]['cpu_ms_per_frame']:.4f}"
                                                           for r in runs) + " |" for stage in STAGES]
        out += ["| all | " + " | ".join(f"{st[r]['cpu_ms_per_frame']:.4f}" for r in runs) + " |",
                "| = share of a core at 60 Hz | " + " | ".join(f"{100 * st[r]['fraction_of_a_core_at_60hz']:.1f} %"
                                                             for r in runs) + " |", ""]
    sb = results.get("stream_state")
    if sb:
        out += ["| streaming graph call, paced at 60 Hz | thread CPU p50 | mean |", "|---|---:|---:|",
                f"| kept state bound in place (the daemon) | {sb['bound']['cpu_p50']:.3f} ms | "
                f"{sb['bound']['cpu_mean']:.3f} ms |",
                f"| kept state fed through session.run | {sb['fed']['cpu_p50']:.3f} ms | "
                f"{sb['fed']['cpu_mean']:.3f} ms |",
                ""]
    fl = results.get("call_floor")
    if fl:
        out += ["| an empty ONNX Runtime call (one Identity node) | paced at 60 Hz, p50 | back to back, p50 |",
                "|---|---:|---:|"]
        out += [f"| {label} | {fl[kind + '_paced']['cpu_p50']:.3f} ms | {fl[kind + '_warm']['cpu_p50']:.3f} ms |"
                for kind, label in (("run", "session.run"), ("bound", "bound (IOBinding)"))]
        out.append("")
    for key, title in DAEMON_RUNS.items():
        d = results.get(key)
        if not d:
            continue
        a, b = d["added_latency_ms"], d["added_latency_ms_frames_not_in_a_backlog"]
        out += [f"| daemon (hub at 60 Hz over a pty), {title} | value |", "|---|---:|",
                f"| poses | {d['poses']} |",
                f"| added latency p50 / p99 / max, all poses | {a['p50']:.3f} / {a['p99']:.3f} / {a['max']:.3f} ms |",
                f"| added latency p50 / p99, frames not in a backlog ({b['n']}) | {b['p50']:.3f} / {b['p99']:.3f} ms |",
                f"| backlog bursts (poses) ; simulator stalls > 50 ms | {d['backlog_bursts']} "
                f"({d['backlog_poses']}) ; {d['simulator_stalls_over_50ms']} |",
                f"| look-ahead (inherent) | {d['lookahead_ms']} ms |",
                f"| RSS after {d['rss_after_s']:g} s (peak) | {d['rss_mb']} MB ({d['rss_peak_mb']} MB) |",
                f"| start -> port open / first pose | {d['start_to_port_open_s']} s / {d['start_to_first_pose_s']} s |",
                f"| daemon CPU while streaming | {100 * (d['daemon_cpu_fraction_of_a_core'] or 0):.1f} % of a core |",
                f"| daemon CPU per published pose | {d.get('daemon_cpu_ms_per_pose')} ms |",
                f"| frames skipped to stay real-time (of those assembled) | {d.get('frames_skipped')} "
                f"({d.get('frames_assembled')}) |",
                ""]
    t = results.get("throughput")
    if t:
        out += ["| prosip-eval, test split | frames | frames/s | frames per CPU s | CPU/wall |",
                "|---|---:|---:|---:|---:|"]
        for k in ("threads_1", "threads_2"):
            r = t[k]
            out.append(f"| {r['threads']} thread(s) | {r['frames']} | {r['frames_per_second']:.0f} | "
                       f"{r['frames_per_cpu_second']:.0f} | {r['cpu_per_wall']:.2f} |")
        out.append("")
    acc = results.get("accuracy")
    if acc:
        out += ["| graph | JAE (deg) | JPE (cm) | ΔJAE vs fp32 torch | ΔJPE | mean abs Δ frame JAE |",
                "|---|---:|---:|---:|---:|---:|",
                f"| torch fp32 | {acc['torch_fp32']['jae_deg']:.3f} | {acc['torch_fp32']['jpe_cm']:.3f} | | | |"]
        for name in VARIANTS:
            r = acc[name]
            out.append(f"| `{name}` | {r['jae_deg']:.3f} | {r['jpe_cm']:.3f} | {r['jae_minus_fp32_deg']:+.4f} | "
                       f"{r['jpe_minus_fp32_cm']:+.4f} | {r['mean_abs_frame_jae_change_deg']:.4f} |")
        out.append("")
    return "\n".join(out)


def display_path(path: Path) -> str:
    """A path as the report shows it: relative to the working directory or to the installed package
    (``models/default.pt``), never this machine's absolute path."""
    path = Path(path).resolve()
    import prosip

    package_root = Path(prosip.__file__).resolve().parents[1]  # the checkout (editable) or site-packages
    for base in (Path.cwd().resolve(), package_root):
        if path.is_relative_to(base):
            return str(path.relative_to(base))
    return path.name


def default_checkpoint() -> Path | None:
    """The weights of the packaged default model (models/default.pt beside models/default.onnx)."""
    from prosip.daemon.pipeline import default_model_path

    path = default_model_path().with_suffix(".pt")
    return path if path.is_file() else None


def default_cache() -> Path | None:
    for candidate in (Path("cache/cmu_eval.npz"), Path("cache/cmu.npz")):
        if candidate.is_file():
            return candidate
    return None


@cli_entry("prosip-bench")
def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="prosip-bench", description=__doc__.split("\n\n")[0])
    add_version_argument(p)
    p.add_argument("--checkpoint", type=Path, help="trained checkpoint (default: the packaged models/default.pt)")
    p.add_argument("--paper-size", action="store_true", help="the paper-size network with random weights instead")
    p.add_argument("--cache", type=Path, help="prepared cache with a test split (default: cache/cmu_eval.npz; "
                                              "build with prosip-prepare ../shared/data/cmu -o FILE)")
    p.add_argument("--out", type=Path, default=Path("runs/bench/bench.json"), help="JSON file to write")
    p.add_argument("--tiny", action="store_true", help="tiny model and short runs (smoke test)")
    p.add_argument("--iterations", type=positive_int,
                   help="timed calls per graph and thread count (default 2000; --tiny: 50)")
    p.add_argument("--seconds", type=positive_float, help="daemon streaming time (default 60; --tiny: 3)")
    p.add_argument("--rss-after", type=positive_float,
                   help="seconds after start to read the daemon's RSS (default: --seconds, at most 60)")
    p.add_argument("--limit", type=non_negative_int, default=0,
                   help="evaluate only the first N test sequences (default 0: all)")
    p.add_argument("--skip", default="",
                   help="comma list of sections to skip: inference,options,stages,daemon,baseline,translation,"
                        "stream,eval (baseline: the daemon run with numpy post-processing; translation: the runs "
                        "with the packaged translation stage; stream: those with the streaming graph)")
    args = p.parse_args(argv)
    skip = {s.strip() for s in args.skip.split(",") if s.strip()}
    unknown = skip - {"inference", "options", "stages", "daemon", "baseline", "translation", "stream", "eval"}
    if unknown:
        raise ProsipError(f"--skip: unknown section(s) {', '.join(sorted(unknown))}")
    iterations = args.iterations if args.iterations is not None else (50 if args.tiny else 2000)
    seconds = args.seconds if args.seconds is not None else (3.0 if args.tiny else 60.0)
    rss_after = args.rss_after if args.rss_after is not None else min(seconds, 60.0)
    cache = args.cache or default_cache()
    if cache is not None and not cache.is_file():
        raise InputFileError(cache, "cache file not found (build one with prosip-prepare)")
    if "eval" not in skip and cache is None:
        raise ProsipError("no cache for the evaluation sections: pass --cache FILE (prosip-prepare) or --skip eval")
    if args.checkpoint is None and not (args.paper_size or args.tiny):
        args.checkpoint = default_checkpoint()
    if args.checkpoint is not None and not args.checkpoint.is_file():
        raise InputFileError(args.checkpoint, "checkpoint file not found")
    report = args.out.with_suffix(".md")
    check_output_file(args.out, "a benchmark result")  # before the benchmark (minutes to hours), not after it
    check_output_file(report, "a benchmark report")

    results: dict[str, Any] = {"created": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
                               "command": " ".join(["prosip-bench", *(argv if argv is not None else sys.argv[1:])]),
                               "machine": machine_info()}
    model, description = build_model(args.checkpoint, args.tiny)
    results["model"] = description
    results["model_config"] = model.cfg.to_dict()
    with tempfile.TemporaryDirectory(prefix="prosip-bench-") as tmp:
        folder = Path(tmp)
        paths = export_variants(model, folder / "models", args.checkpoint)
        results["daemon_graph"] = DAEMON_VARIANT
        windows = sample_windows(cache, model.cfg.input_layout, 256)
        if "inference" not in skip:
            print("1. inference ...", file=sys.stderr, flush=True)
            results["inference"] = bench_inference(paths, windows, iterations, warmup=min(100, iterations),
                                                   rounds=2 if args.tiny else 4)
        if "options" not in skip:
            print("   session options ...", file=sys.stderr, flush=True)
            results["session_options"] = bench_session_options(paths[DAEMON_VARIANT], windows, iterations // 2)
        if "stages" not in skip:
            print("   daemon stages ...", file=sys.stderr, flush=True)
            translation = default_translation_path()
            results["stages"] = bench_stages(paths[DAEMON_VARIANT], paths[NUMPY_POST], 120 if args.tiny else 1800,
                                             translation if "translation" not in skip and translation.is_file()
                                             else None, None if "stream" in skip else paths.get(STREAM))
        if "stages" not in skip and "stream" not in skip and STREAM in paths:
            print("   streaming graph: state bound vs fed ...", file=sys.stderr, flush=True)
            results["stream_state"] = bench_state_binding(paths[STREAM], 120 if args.tiny else 1200)
        if "stages" not in skip:
            print("   the floor of an ONNX Runtime call ...", file=sys.stderr, flush=True)
            results["call_floor"] = bench_call_floor(120 if args.tiny else 1200)
        if "daemon" not in skip:
            print("2/4. daemon over a pty ...", file=sys.stderr, flush=True)
            results["daemon"] = bench_daemon(paths[DAEMON_VARIANT], seconds, rss_after)
            if "baseline" not in skip:
                print("     and with numpy post-processing (the baseline) ...", file=sys.stderr, flush=True)
                results["daemon_numpy_post"] = bench_daemon(paths[NUMPY_POST], seconds, rss_after)
            translation = default_translation_path()
            if "translation" not in skip and translation.is_file():
                print("     and with the packaged translation stage (prosipd's default) ...", file=sys.stderr,
                      flush=True)
                results["daemon_translation"] = bench_daemon(paths[DAEMON_VARIANT], seconds, rss_after,
                                                             translation=translation)
            if "stream" not in skip and STREAM in paths:
                print("     and with the streaming graph ...", file=sys.stderr, flush=True)
                results["daemon_stream"] = bench_daemon(paths[STREAM], seconds, rss_after)
                if "translation" not in skip and translation.is_file():
                    results["daemon_stream_translation"] = bench_daemon(paths[STREAM], seconds, rss_after,
                                                                        translation=translation)
        if "eval" not in skip:
            print("3/5. prosip-eval ...", file=sys.stderr, flush=True)
            results["cache"] = str(cache)
            results["throughput"], results["accuracy"] = bench_eval(paths, cache, args.limit, folder / "eval")
    results["machine"]["load_average_end"] = list(os.getloadavg())
    print(table(results), end="")  # first: a disk that filled up during the run still leaves the table
    write_text(args.out, json.dumps(results, indent=2) + "\n", "a benchmark result")
    write_text(report, markdown(results), "a benchmark report")
    print(f"wrote {args.out} and {report}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
