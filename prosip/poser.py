"""Run an exported ProSIP ONNX model on calibrated IMU readings (numpy + onnxruntime, no torch).

One class for everyone who runs the network — the daemon (streaming, `OnlineWindow`) and the
evaluator (whole sequences, `OnnxPoser.predict_sequence`) — so both run the same graph with the
same window (conventions §8.3):

* online 20/1/5: a 26-frame window (20 past, current, 5 future); the first call fills the window
  with 26 copies of the first frame, every further call drops the oldest frame and appends the new
  one; the pose is read at window index 20 (or the graph's ``output_time_index``), so the output of
  call k is the estimate for input frame k − 5. A whole sequence is padded with 5 copies of its last
  frame and the first 5 outputs are discarded, leaving one pose per input frame.
* offline: the whole sequence through the graph at once (full-sequence graphs only).
* streaming graphs (contract field `stream`, `prosip-export --graph stream`): one frame per call with the
  network's kept state fed back (`StreamingWindow`), the same timing as the online window; the evaluator
  runs them frame by frame too.

Reconstruction to 24 local rotations is `prosip.features.reduced_to_full_local` with the root taken
from the pelvis sensor's R_5 of the output frame (conventions §5).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from prosip.contract import METADATA_KEY, ModelContract
from prosip.errors import ContractError, InputFileError, refuse_directory
from prosip.features import FeatureRing, normalize_imu, num_features, reduced_to_full_local
from prosip.rotations import matrix_to_sixd, sixd_to_matrix, smooth_rotations, triangular_weights
from prosip.skeleton import NUM_SENSORS, ROOT_SENSOR

NUM_REDUCED = 15


def _dim_is(dim: Any, value: int) -> bool:
    """A static ONNX dimension equal to value, or a symbolic/unknown one (accepts anything)."""
    return not isinstance(dim, int) or dim == value


def cpu_session(model: str | Path | bytes, threads: int = 1):
    """An ONNX Runtime CPU session as the daemon runs its networks: `threads` intra-op threads that do not spin
    between frames (a spinning pool burns the CPU the daemon is budgeted by), sequential execution, all graph
    optimisations (docs/PERFORMANCE.md, "Ideas measured"). `model`: a file or the serialised graph."""
    import onnxruntime as ort

    options = ort.SessionOptions()
    options.intra_op_num_threads = max(1, int(threads))
    options.inter_op_num_threads = 1
    options.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    source = model if isinstance(model, bytes) else str(model)
    return ort.InferenceSession(source, options, providers=["CPUExecutionProvider"])


def check_stream_tensors(stream: dict, inputs: dict, outputs: dict, source: str) -> None:
    """Every kept tensor of a streaming graph's contract (`stream` field) is a graph input and output of its shape."""
    for state in stream["states"]:
        for name, tensors in ((state["input"], inputs), (state["output"], outputs)):
            if name not in tensors:
                raise ContractError(f"{source}: contract stream state {name!r} is not in the graph")
            if list(tensors[name].shape) != list(state["shape"]):
                raise ContractError(f"{source}: stream state {name} has shape {tensors[name].shape} in the graph, "
                                    f"{state['shape']} in the contract")


def initial_stream_state(stream: dict, first_row: np.ndarray) -> dict[str, np.ndarray]:
    """A streaming graph's kept tensors before its first call: zeros, or the first frame's features repeated."""
    return {s["input"]: (np.broadcast_to(first_row, s["shape"]).astype(np.float32) if s["init"] == "first_frame"
                         else np.zeros(s["shape"], np.float32)) for s in stream["states"]}


class KeptStateCall:
    """One streaming graph's calls with its kept state bound in place (ONNX Runtime IOBinding).

    The kept tensors live in two buffer sets that the graph reads from and writes to in turn, and the
    caller's fixed inputs (`fixed`: numpy buffers it updates in place) and the graph's other outputs are
    bound once, so a call converts nothing between numpy and ONNX Runtime but the new frames
    (docs/PERFORMANCE.md measures what that saves). `run` returns views of the output buffers, valid until
    the next call.
    """

    def __init__(self, owner: Any, stream: dict, outputs: list[str], fixed: dict[str, np.ndarray],
                 frame_input: str) -> None:
        self._owner = owner  # its `session` is read at every call (a wrapped session takes effect)
        self._stream = stream
        self._states = stream["states"]
        self._outputs = list(outputs)
        self._frame_input = frame_input
        self._fixed = fixed
        self._buffers = [{s["input"]: np.zeros(s["shape"], np.float32) for s in self._states} for _ in range(2)]
        self._bindings: list[Any] = []
        self._out_buffers: list[np.ndarray] | None = None  # shaped by the first call
        self._parity = 0  # the buffer set the next call reads
        self.started = False

    def start(self, first_row: np.ndarray) -> None:
        """A fresh state (initial_stream_state) for the next call."""
        for name, value in initial_stream_state(self._stream, first_row).items():
            np.copyto(self._buffers[self._parity][name], value)
        self.started = True

    def forget(self) -> None:
        """Drop the state: the next call needs start() first."""
        self.started = False

    def _bind(self, first_outputs: list[np.ndarray]) -> None:
        import onnxruntime as ort

        self._out_buffers = [np.array(v) for v in first_outputs]
        for parity in range(2):
            binding = self._owner.session.io_binding()
            for s in self._states:
                binding.bind_cpu_input(s["input"], self._buffers[parity][s["input"]])
                binding.bind_ortvalue_output(s["output"], ort.OrtValue.ortvalue_from_numpy(
                    self._buffers[1 - parity][s["input"]]))
            for name, buffer in self._fixed.items():
                binding.bind_cpu_input(name, buffer)
            for name, buffer in zip(self._outputs, self._out_buffers, strict=True):
                binding.bind_ortvalue_output(name, ort.OrtValue.ortvalue_from_numpy(buffer))
            self._bindings.append(binding)

    def run(self, frames: np.ndarray) -> list[np.ndarray]:
        """The graph on frames [n, 1, F] from the kept state; the state moves on."""
        frames = np.ascontiguousarray(frames, dtype=np.float32)
        if self._out_buffers is None:  # the first call learns the output shapes, then binds them
            feeds = {self._frame_input: frames, **self._fixed, **self._buffers[self._parity]}
            values = self._owner.session.run(self._outputs + [s["output"] for s in self._states], feeds)
            self._parity = 1 - self._parity
            for s, value in zip(self._states, values[len(self._outputs) :], strict=True):
                np.copyto(self._buffers[self._parity][s["input"]], value)
            self._bind(values[: len(self._outputs)])
            return self._out_buffers  # type: ignore[return-value]
        binding = self._bindings[self._parity]
        binding.bind_cpu_input(self._frame_input, frames)
        self._owner.session.run_with_iobinding(binding)
        self._parity = 1 - self._parity
        return self._out_buffers


class SlidingWindowModel:
    """What a model that reads one output per 20/1/5 window says about its timing (its contract's fields).

    Shared by the pose model and the translation stage (prosip.translation), which run in lockstep.
    """

    contract: Any  # has window_past, window_future, window_length and output_time_index

    @property
    def window_length(self) -> int:
        return self.contract.window_length

    @property
    def read_index(self) -> int:
        """Window index the output is read at: the graph's output_time_index, else window_past (20)."""
        c = self.contract
        return c.window_past if c.output_time_index is None else c.output_time_index

    @property
    def delay(self) -> int:
        """Frames between the newest input and the frame being output (5 for 20/1/5)."""
        return self.window_length - 1 - self.read_index


class OnnxPoser(SlidingWindowModel):
    """An ONNX Runtime session of a prosip-exported model, with its validated contract.

    `threads` sets ONNX Runtime's intra-op thread count (inter-op is 1: the graphs are sequential) for
    single windows (the daemon); whole sequences (`predict_reduced`, the evaluator) instead run `threads`
    batches at a time, each on one thread, which docs/PERFORMANCE.md measured to be faster. Idle pool
    threads sleep instead of spinning (allow_spinning 0): the daemon leaves the machine idle between frames.
    """

    #: Windows per graph call for whole sequences: measured fastest per CPU second (docs/PERFORMANCE.md).
    BATCH_WINDOWS = 16

    def __init__(self, model_path: str | Path, threads: int = 1) -> None:
        self.path = Path(model_path)
        refuse_directory(self.path, "model file")
        if not self.path.is_file():
            raise InputFileError(self.path, "model file not found")
        try:
            self.session = self._new_session(max(1, int(threads)))
        except Exception as exc:  # onnxruntime raises several types for corrupt files
            problem = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
            raise InputFileError(self.path, f"not a loadable ONNX model ({problem})") from None
        self._batch_session = None  # one-thread session for parallel batches, made when first needed
        self._default_offsets: np.ndarray | None = None
        meta = self.session.get_modelmeta().custom_metadata_map
        if METADATA_KEY not in meta:
            from prosip.translation import TRANSLATION_METADATA_KEY  # here: prosip.translation imports this module

            hint = ("a translation model? give it as --translation-model, or to prosip-eval-translation as --model"
                    if TRANSLATION_METADATA_KEY in meta else "not a prosip export?")
            raise InputFileError(self.path, f"ONNX metadata has no '{METADATA_KEY}' entry ({hint})")
        self.contract: ModelContract = ModelContract.from_json(meta[METADATA_KEY], source=str(self.path))
        self.threads = max(1, int(threads))
        self.num_features = num_features(self.contract.input_layout)
        self._check_graph()

    def _new_session(self, threads: int):
        return cpu_session(self.path, threads)

    # --- contract ------------------------------------------------------------------------------
    def _check_graph(self) -> None:
        """The graph's tensors must be what the contract says (names, feature count, output shape)."""
        c, src = self.contract, str(self.path)
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if c.input_name not in inputs:
            raise ContractError(f"{src}: contract input_name {c.input_name!r} is no graph input ({', '.join(inputs)})")
        if c.output_name not in outputs:
            raise ContractError(
                f"{src}: contract output_name {c.output_name!r} is not a graph output ({', '.join(outputs)})"
            )
        in_shape = inputs[c.input_name].shape
        if len(in_shape) != 3 or not _dim_is(in_shape[2], self.num_features):
            raise ContractError(
                f"{src}: graph input {c.input_name} has shape {in_shape}, expected [batch, time, {self.num_features}]"
            )
        out_shape = outputs[c.output_name].shape
        expected_tail = (NUM_REDUCED, 3, 3)
        tail_ok = len(out_shape) == 5 and all(_dim_is(d, v) for d, v in zip(out_shape[2:], expected_tail, strict=True))
        if not tail_ok:
            raise ContractError(f"{src}: graph output {c.output_name} has shape {out_shape}, expected [B, T, 15, 3, 3]")
        if c.output_time_index is not None and not _dim_is(out_shape[1], 1):
            raise ContractError(f"{src}: contract output_time_index is set but the graph outputs {out_shape[1]} steps")
        if c.pose_outputs is not None:
            post = c.pose_outputs
            missing = [post[k] for k in ("root_input", "offsets_input") if post[k] not in inputs]
            missing += [post[k] for k in ("local_rot", "axis_angle", "joints") if post[k] not in outputs]
            if missing:
                raise ContractError(f"{src}: contract pose_outputs names tensors the graph lacks "
                                    f"({', '.join(missing)})")
        if c.stream is not None:
            self._check_stream_graph(inputs, outputs, in_shape)
            self._fixed_time = None
            return
        self._fixed_time = in_shape[1] if isinstance(in_shape[1], int) else None
        if self._fixed_time is not None and self._fixed_time != c.window_length:
            raise ContractError(
                f"{src}: graph input time dimension is {self._fixed_time}, contract window is {c.window_length}"
            )

    def _check_stream_graph(self, inputs: dict, outputs: dict, in_shape: list) -> None:
        """A streaming graph takes one frame, and every kept tensor is an input and an output of its shape."""
        c, src = self.contract, str(self.path)
        if not _dim_is(in_shape[1], 1) or c.output_time_index is None:
            raise ContractError(f"{src}: a streaming graph's input {c.input_name} must be [frames, 1, "
                                f"{self.num_features}] (it is {in_shape}) with output_time_index set")
        check_stream_tensors(c.stream, inputs, outputs, src)

    @property
    def full_sequence(self) -> bool:
        """True when the graph returns one output per input step (usable offline on whole sequences)."""
        return self.contract.output_time_index is None and self._fixed_time is None

    def summary(self) -> dict[str, Any]:
        """What the status topic and logs say about the model."""
        c = self.contract
        return {
            "path": str(self.path),
            "graph": c.graph,
            "input_layout": c.input_layout,
            "acc_scale": c.acc_scale,
            "fps": c.fps,
            "window": [c.window_past, 1, c.window_future],
            "output_time_index": c.output_time_index,
            "threads": self.threads,
        }

    # --- running the graph ---------------------------------------------------------------------
    def features(self, ori: np.ndarray, acc: np.ndarray) -> np.ndarray:
        """Calibrated readings (…, 6, 3, 3), (…, 6, 3) -> network input (…, F) as the contract says."""
        return normalize_imu(ori, acc, self.contract.input_layout, self.contract.acc_scale)

    def feeds(self, windows: np.ndarray, root: np.ndarray | None = None,
              offsets: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """The graph's inputs for windows [B, T, F]: with pose outputs in the graph also the output frames'
        pelvis orientations [B, 3, 3] (identity when not given) and the bone offsets (the built-in body)."""
        feeds = {self.contract.input_name: windows}
        names = self.contract.pose_outputs
        if names is not None:
            if root is None:
                root = np.broadcast_to(np.eye(3, dtype=np.float32), (windows.shape[0], 3, 3))
            if offsets is None:
                offsets = self.default_offsets()
            feeds[names["root_input"]] = np.ascontiguousarray(root, dtype=np.float32)
            feeds[names["offsets_input"]] = np.ascontiguousarray(offsets, dtype=np.float32)
        return feeds

    def default_offsets(self) -> np.ndarray:
        if self._default_offsets is None:
            from prosip.motion.body import builtin_body

            self._default_offsets = builtin_body().bone_offsets.astype(np.float32)
        return self._default_offsets

    def run(self, windows: np.ndarray) -> np.ndarray:
        """Raw graph call: input [B, T, F] float32 -> reduced rotations [B, out_T, 15, 3, 3] float32."""
        if self.contract.stream is not None:
            raise ContractError(f"{self.path}: a streaming graph takes one frame at a time, not windows")
        windows = np.ascontiguousarray(windows, dtype=np.float32)
        return self.session.run([self.contract.output_name], self.feeds(windows))[0]

    def run_windows(self, windows: np.ndarray, batch_size: int = BATCH_WINDOWS) -> np.ndarray:
        """Windows [B, L, F] -> the reduced rotations at the read index [B, 15, 3, 3].

        With threads > 1 the batches run `threads` at a time on a one-thread session (ONNX Runtime
        releases the GIL and allows concurrent runs of one session).
        """
        if self.contract.stream is not None:
            raise ContractError(f"{self.path}: a streaming graph takes one frame at a time, not windows")
        windows = np.ascontiguousarray(windows, dtype=np.float32)
        out = np.empty((windows.shape[0], NUM_REDUCED, 3, 3), dtype=np.float32)
        pick = 0 if self.contract.output_time_index is not None else self.read_index
        names = [self.contract.output_name]
        starts = range(0, windows.shape[0], batch_size)
        parallel = self.threads > 1 and len(starts) > 1
        if parallel and self._batch_session is None:
            self._batch_session = self._new_session(1)
        session = self._batch_session if parallel else self.session

        def run_batch(start: int) -> None:
            batch = windows[start : start + batch_size]
            out[start : start + batch_size] = session.run(names, self.feeds(batch))[0][:, pick]

        if not parallel:
            for start in starts:
                run_batch(start)
            return out
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(self.threads) as pool:
            list(pool.map(run_batch, starts))
        return out

    def predict_reduced(self, ori: np.ndarray, acc: np.ndarray, online: bool = True,
                        batch_size: int = BATCH_WINDOWS) -> np.ndarray:
        """Whole sequence (N, 6, 3, 3), (N, 6, 3) -> reduced rotations (N, 15, 3, 3), one per input frame."""
        ori = np.asarray(ori)
        n = ori.shape[0]
        if ori.shape[1:] != (NUM_SENSORS, 3, 3) or np.shape(acc) != (n, NUM_SENSORS, 3):
            raise ValueError(f"expected ori (N, 6, 3, 3) and acc (N, 6, 3), got {ori.shape} and {np.shape(acc)}")
        if n == 0:
            return np.zeros((0, NUM_REDUCED, 3, 3), dtype=np.float32)
        if self.contract.stream is not None:
            if not online:
                raise ContractError(f"{self.path}: a streaming graph serves the online protocol only")
            window = StreamingWindow(self)
            outputs = [window.push(o, a) for o, a in zip(ori, np.asarray(acc), strict=True)] + window.flush()
            return np.stack([out.reduced for out in outputs if out is not None])
        feats = self.features(ori, acc)
        if not online:
            if not self.full_sequence:
                raise ContractError(f"{self.path}: graph {self.contract.graph!r} only serves windows; use online=True")
            return self.run(feats[None])[0]
        # Window of output frame n: padded frames [n - r, n - r + L); clamping at 0 is the initial fill
        # with copies of the first frame, clamping at N-1 the padding with copies of the last frame.
        offsets = np.arange(self.window_length) - self.read_index
        index = np.clip(np.arange(n)[:, None] + offsets[None, :], 0, n - 1)
        out = np.empty((n, NUM_REDUCED, 3, 3), dtype=np.float32)
        block = 64 * batch_size  # windows gathered at a time (bounded memory), run `threads` batches at once
        for start in range(0, n, block):
            out[start : start + block] = self.run_windows(feats[index[start : start + block]], batch_size)
        return out

    @property
    def anchor_smoothing(self) -> int:
        """Half-width of the time filter on the sensored bones' anchors (contract model field; 0: none)."""
        return int(self.contract.model.get("anchor_smoothing", 0) or 0)

    def predict_sequence(self, ori: np.ndarray, acc: np.ndarray, online: bool = True,
                         batch_size: int = BATCH_WINDOWS) -> np.ndarray:
        """Whole sequence -> 24 SMPL local rotations (N, 24, 3, 3); root = the pelvis sensor's R_5.

        With a model whose anchors are filtered (`anchor_smoothing` k) the root is R_5 through the same filter,
        so that root x root-relative bone stays the filtered bone in the world (the pelvis sensor's own noise
        would otherwise reach every limb).
        """
        reduced = self.predict_reduced(ori, acc, online=online, batch_size=batch_size)
        root = smooth_rotations(np.asarray(ori, dtype=np.float64)[:, ROOT_SENSOR], self.anchor_smoothing)
        return reduced_to_full_local(reduced, root)

    def online_window(self) -> OnlineWindow:
        """The per-frame runner of this graph: a StreamingWindow for a streaming graph, else an OnlineWindow."""
        return StreamingWindow(self) if self.contract.stream is not None else OnlineWindow(self)


@dataclass(slots=True)
class WindowOutput:
    """One pose from the streaming window: for the frame pushed `delay` calls ago."""

    local_rot: np.ndarray  # (24, 3, 3) SMPL local rotations, root = that frame's R_5 (float32 from the graph)
    tag: Any  # what was pushed with that frame (e.g. its CalibratedFrame)
    infer_ms: float  # time spent in the ONNX Runtime call
    axis_angle: np.ndarray | None = None  # (72,) float32 from the graph's pose outputs (None: compute in numpy)
    joints: np.ndarray | None = None  # (72,) float32 root-relative joint positions (m), likewise
    reduced: np.ndarray | None = None  # (15, 3, 3) the graph's root-relative rotations (streaming graphs)


class OnlineWindow:
    """The streaming 20/1/5 window of the pose model, on a `FeatureRing` (no per-frame feature allocation).

    `push(ori, acc, tag)` appends one calibrated frame. The very first push fills the window with
    copies of that frame; while fewer than `delay` further frames have arrived the output would be
    for a frame before the first, so push returns None (exactly the 5 outputs the evaluation
    discards). `flush()` pads with copies of the last frame to emit the remaining `delay` poses.
    """

    def __init__(self, poser: OnnxPoser) -> None:
        self.poser = poser
        c = poser.contract
        self.length = poser.window_length
        self.read_index = poser.read_index
        self.delay = poser.delay
        self.ring = FeatureRing(self.length, c.input_layout, c.acc_scale)
        self.pushed = 0
        self._last: tuple[np.ndarray, np.ndarray, Any] | None = None
        self._pick = 0 if c.output_time_index is not None else self.read_index
        self._smooth = poser.anchor_smoothing
        if not self._smooth <= min(self.read_index, self.length - 1 - self.read_index):
            raise ContractError(f"{poser.path}: anchor_smoothing {self._smooth} reaches outside the window")
        self._smooth_weights = triangular_weights(self._smooth)
        self._input_name = c.input_name
        self._output_names = [c.output_name]
        self._post = c.pose_outputs  # the graph converts to local rotations, axis-angle and joints itself
        self._root32 = np.empty((1, 3, 3), dtype=np.float32)
        self.offsets: np.ndarray | None = None  # bone offsets fed to the graph (set_body; default: built-in)
        if self._post is not None:
            self._output_names += [self._post["local_rot"], self._post["axis_angle"], self._post["joints"]]
            self.offsets = poser.default_offsets()

    def set_body(self, bone_offsets: np.ndarray) -> None:
        """The skeleton whose joint positions the graph computes ((24, 3) bone offsets, metres)."""
        self.offsets = np.ascontiguousarray(bone_offsets, dtype=np.float32)

    def reset(self) -> None:
        self.ring.clear()
        self.pushed = 0
        self._last = None

    def _append(self, ori: np.ndarray, acc: np.ndarray, tag: Any) -> None:
        self.ring.push(ori, acc, tag)
        self.pushed += 1
        self._last = (ori, acc, tag)

    def _output_root(self) -> np.ndarray:
        """The pelvis orientation of the output frame, through the anchors' filter (OnnxPoser.predict_sequence)."""
        ring = self.ring
        k = ring.start + self.read_index
        if not self._smooth:
            return ring.roots[k]
        near = ring.roots[k - self._smooth : k + self._smooth + 1]
        return sixd_to_matrix(matrix_to_sixd((self._smooth_weights[:, None, None] * near).sum(axis=0)))

    def infer(self) -> WindowOutput:
        """The pose of the output frame from the frames pushed so far (push(infer=True) calls it)."""
        import time

        ring = self.ring
        window = ring.window()
        tag = ring.tag(self.read_index)
        root = self._output_root()
        if self._post is not None:
            self._root32[0] = root
            feeds = {self._input_name: window, self._post["root_input"]: self._root32,
                     self._post["offsets_input"]: self.offsets}
            t0 = time.perf_counter()
            _, local, pose, joints = self.poser.session.run(self._output_names, feeds)
            infer_ms = (time.perf_counter() - t0) * 1e3
            return WindowOutput(local_rot=local[0], tag=tag, infer_ms=infer_ms, axis_angle=pose[0], joints=joints[0])
        t0 = time.perf_counter()
        reduced = self.poser.session.run(self._output_names, {self._input_name: window})[0][0, self._pick]
        infer_ms = (time.perf_counter() - t0) * 1e3
        local = reduced_to_full_local(reduced, root)
        return WindowOutput(local_rot=local, tag=tag, infer_ms=infer_ms)

    def push(self, ori: np.ndarray, acc: np.ndarray, tag: Any = None, infer: bool = True) -> WindowOutput | None:
        """Append one calibrated frame (6, 3, 3), (6, 3); the pose for the frame `delay` pushes ago.

        infer=False only appends (the daemon skipping a frame it has no time for): None is returned.
        """
        self._append(ori, acc, tag)
        if self.pushed <= self.delay or not infer:
            return None
        return self.infer()

    def flush(self) -> list[WindowOutput]:
        """End of stream: pad with copies of the last frame, return the poses still owed."""
        if self._last is None:
            return []
        ori, acc, _ = self._last
        outputs = [out for out in (self.push(ori, acc, None) for _ in range(self.delay)) if out is not None]
        self._last = None
        return outputs


class StreamingWindow(OnlineWindow):
    """The per-frame runner of a streaming graph (contract field `stream`, `prosip-export --graph stream`).

    The same interface and timing as OnlineWindow — push one frame, get the pose of the frame `delay` pushes
    ago — but a push runs the graph on the new frame alone and feeds its kept state (forward LSTM states, the
    newest frames' rings) back into the next call. Frames pushed with infer=False (the daemon behind real
    time) wait in the ring and go into the next inference together, in one call (the graph takes n frames).
    A fresh state — the stream's first frame, or more frames waiting than the ring holds — starts on the
    ring: the first frame's `warmup_frames` copies and the frames so far (the windowed protocol's fill), or
    the whole ring, again in one call; `resyncs` counts the second kind.
    """

    def __init__(self, poser: OnnxPoser) -> None:
        super().__init__(poser)
        spec = poser.contract.stream
        self._warmup = int(spec["warmup_frames"])
        fixed = {}
        if self._post is not None:  # bound once: set_body and the root update these buffers in place
            self.offsets = np.array(self.offsets, dtype=np.float32)
            fixed = {self._post["root_input"]: self._root32, self._post["offsets_input"]: self.offsets}
        self._call = KeptStateCall(poser, spec, self._output_names, fixed, self._input_name)
        self._waiting = 0  # frames pushed and not run yet
        self.resyncs = 0

    def set_body(self, bone_offsets: np.ndarray) -> None:
        if self._post is None:
            return super().set_body(bone_offsets)
        offsets = np.asarray(bone_offsets, dtype=np.float32)
        if offsets.shape != self.offsets.shape:
            raise ValueError(f"bone offsets of shape {offsets.shape}, the graph takes {self.offsets.shape}")
        np.copyto(self.offsets, offsets)  # the bound buffer

    def reset(self) -> None:
        super().reset()
        self._call.forget()
        self._waiting = 0

    def _frames_to_run(self) -> np.ndarray:
        """The rows of the next call, time-major [n, 1, F]; a fresh state when there is none to continue."""
        rows = self.ring.window()[0]
        waiting, self._waiting = self._waiting, 0
        if self._call.started and waiting <= self.length:
            return rows[self.length - waiting :, None]
        if self.pushed <= self.length:  # the stream's start: copies of the first frame before it
            first = rows[self.length - self.pushed]
            self._call.start(first)
            return np.concatenate([np.repeat(first[None], self._warmup, 0), rows[self.length - self.pushed :]])[:, None]
        self.resyncs += 1  # more frames waited than the ring holds: start afresh on the ring
        self._call.start(rows[0])
        return rows[:, None]

    def push(self, ori: np.ndarray, acc: np.ndarray, tag: Any = None, infer: bool = True) -> WindowOutput | None:
        self._append(ori, acc, tag)
        self._waiting += 1
        if not infer:
            return None
        return self.infer()

    def infer(self) -> WindowOutput | None:
        """Run the frames pushed since the last call; None while the output frame is before the first."""
        import time

        frames = self._frames_to_run()
        root = self._output_root()
        if self._post is not None:
            self._root32[0] = root
        t0 = time.perf_counter()
        outputs = self._call.run(frames)  # views of the bound buffers: copied below
        infer_ms = (time.perf_counter() - t0) * 1e3
        if self.pushed <= self.delay:  # the output would be for a frame before the first
            return None
        tag = self.ring.tag(self.read_index)
        reduced = outputs[0][0, 0].copy()
        if self._post is not None:
            _, local, pose, joints = outputs
            return WindowOutput(local_rot=local[0].copy(), tag=tag, infer_ms=infer_ms, axis_angle=pose[0].copy(),
                                joints=joints[0].copy(), reduced=reduced)
        return WindowOutput(local_rot=reduced_to_full_local(reduced, root), tag=tag, infer_ms=infer_ms,
                            reduced=reduced)
