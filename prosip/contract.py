"""The versioned model contract: what an exported ONNX model promises to its consumers.

`prosip-export` writes it as JSON into the ONNX metadata under the key ``prosip_contract``; the
daemon and the evaluator read *only* this to know how to feed the model and read its output.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from prosip import skeleton
from prosip.errors import ContractError, InputFileError
from prosip.features import ACC_SCALE, DEFAULT_LAYOUT, LAYOUTS

CONTRACT_VERSION = 1
METADATA_KEY = "prosip_contract"


def contract_fields(text: str, source: str, what: str, version: int, known: set[str]) -> dict[str, Any]:
    """The fields of a contract's JSON text, checked for syntax, depth, version and unknown names.

    Shared by the pose model's contract and the translation stage's (prosip.translation); `what` names
    the kind in every message ("contract", "translation contract").
    """
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ContractError(f"{source}: {what} is not valid JSON ({exc.msg})") from None
    except RecursionError:
        raise ContractError(f"{source}: {what} JSON is nested too deeply") from None
    if not isinstance(data, dict):
        raise ContractError(f"{source}: {what} is not a JSON object")
    found = data.get("contract_version")
    if found != version:
        raise ContractError(f"{source}: {what}_version {found!r} is not supported (expected {version})")
    unknown = sorted(set(data) - known)
    if unknown:
        raise ContractError(f"{source}: unknown {what} field(s) {', '.join(unknown)}")
    return data


def check_stream_field(stream: Any, source: str, what: str) -> None:
    """A streaming graph's `stream` field (ModelContract.stream; the translation contract's too): one-line errors."""
    problem = None
    if not isinstance(stream, dict) or set(stream) != {"states", "warmup_frames"}:
        problem = "must hold states and warmup_frames"
    elif (not isinstance(stream["warmup_frames"], int) or isinstance(stream["warmup_frames"], bool)
          or not 0 <= stream["warmup_frames"] <= 10_000):
        problem = "warmup_frames must be an integer in 0..10000"
    elif not isinstance(stream["states"], list) or not stream["states"]:
        problem = "states must be a non-empty list"
    else:
        for state in stream["states"]:
            if (not isinstance(state, dict) or set(state) != {"input", "output", "shape", "init"}
                    or not isinstance(state["input"], str) or not isinstance(state["output"], str)):
                problem = "every state must name its input and output, shape and init"
            elif (not isinstance(state["shape"], list) or not state["shape"]
                  or not all(isinstance(d, int) and not isinstance(d, bool) and 0 < d <= 1 << 20
                             for d in state["shape"])):
                problem = f"state {state['input']}: shape must be a list of positive integers"
            elif state["init"] not in ("zeros", "first_frame"):
                problem = f"state {state['input']}: init must be 'zeros' or 'first_frame'"
            if problem:
                break
    if problem:
        raise ContractError(f"{source}: {what} field stream {problem}")


class JsonContract:
    """What the pose model's contract and the translation stage's share: a window, JSON text in the ONNX
    metadata, and a strict reading of it (contract_fields, then the subclass's `validate`). Subclasses are
    dataclasses with window_past / window_future fields; KIND names them in messages."""

    KIND: ClassVar[str]
    VERSION: ClassVar[int]
    window_past: int
    window_future: int

    @property
    def window_length(self) -> int:
        return self.window_past + 1 + self.window_future

    def to_json(self) -> str:
        return json.dumps(asdict(self), sort_keys=True)

    @classmethod
    def from_json(cls, text: str, source: str = "model"):
        contract = cls(**contract_fields(text, source, cls.KIND, cls.VERSION, set(cls.__dataclass_fields__)))
        contract.validate(source)
        return contract

    #: The fields whose JSON type `check_types` checks, beyond the window and the numbers every contract has.
    STRING_FIELDS: ClassVar[tuple[str, ...]]
    INT_LIST_FIELDS: ClassVar[tuple[str, ...]] = ()
    OBJECT_FIELDS: ClassVar[tuple[str, ...]] = ("model", "training")

    def validate(self, source: str = "model") -> None:
        raise NotImplementedError

    def check_types(self, source: str) -> None:
        """Every field of the type and range the daemon relies on (a string fps, acc_scale 0, …): a contract is
        read from a file, and a wrong type must be a one-line ContractError, not a TypeError further on."""
        def is_int(v: Any) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        def fail(name: str, expected: str) -> ContractError:
            value = repr(getattr(self, name))
            return ContractError(f"{source}: {self.KIND} field {name}={value[:60]} is not {expected}")

        for name in self.STRING_FIELDS:
            if not isinstance(getattr(self, name), str):
                raise fail(name, "a string")
        fps = self.fps
        if not isinstance(fps, (int, float)) or isinstance(fps, bool) or not math.isfinite(fps) or not 1 <= fps <= 1000:
            raise fail("fps", "a number in 1..1000")
        for name in ("window_past", "window_future"):
            if not is_int(getattr(self, name)) or not 0 <= getattr(self, name) <= 10_000:
                raise fail(name, "an integer in 0..10000")
        scale = self.acc_scale
        if not isinstance(scale, (int, float)) or isinstance(scale, bool) or not math.isfinite(scale) or scale <= 0:
            raise fail("acc_scale", "a finite positive number")
        if not isinstance(self.sensor_sites, list) or not all(isinstance(v, str) for v in self.sensor_sites):
            raise fail("sensor_sites", "a list of strings")
        for name in self.INT_LIST_FIELDS:
            if not isinstance(getattr(self, name), list) or not all(is_int(v) for v in getattr(self, name)):
                raise fail(name, "a list of integers")
        if self.output_time_index is not None and not is_int(self.output_time_index):
            raise fail("output_time_index", "an integer or null")
        for name in self.OBJECT_FIELDS:
            if not isinstance(getattr(self, name), dict):
                raise fail(name, "an object")


@dataclass
class ModelContract(JsonContract):
    input_layout: str = DEFAULT_LAYOUT
    acc_scale: float = ACC_SCALE
    fps: int = skeleton.FPS
    window_past: int = skeleton.WINDOW_PAST
    window_future: int = skeleton.WINDOW_FUTURE
    sensor_sites: list[str] = field(default_factory=lambda: list(skeleton.SENSOR_SITES))
    sensor_joints: list[int] = field(default_factory=lambda: list(skeleton.SENSOR_JOINTS))
    reduced_joints: list[int] = field(default_factory=lambda: list(skeleton.REDUCED_JOINTS))
    ignored_joints: list[int] = field(default_factory=lambda: list(skeleton.IGNORED_JOINTS))
    #: ONNX tensor names. Input: float32 [batch, time, features]. Output: float32 [batch, out_time, 15, 3, 3].
    input_name: str = "imu"
    output_name: str = "reduced_rot"
    #: "root_relative_global_rotmat": reduced joints' global rotations relative to the root (conventions §5).
    output_convention: str = "root_relative_global_rotmat"
    #: None: one output per input time step. An int k: the graph returns only window index k (out_time = 1).
    output_time_index: int | None = None
    #: Which graph this is, e.g. "prior_mean_decoder" (full sequence) or "deploy_window" (current frame only).
    graph: str = "prior_mean_decoder"
    #: None, or the tensor names of the pose post-processing inside the graph (deploy graphs since issue 14):
    #: inputs root_input [B, 3, 3] (pelvis sensor orientation of the output frame) and offsets_input [24, 3]
    #: (bone offsets), both with defaults in the graph; outputs local_rot [B, 24, 3, 3], axis_angle [B, 72],
    #: joints [B, 72] (root-relative, metres). Without it the consumer does this in numpy.
    pose_outputs: dict[str, str] | None = None
    #: None (a windowed graph), or the state a streaming graph ("deploy_stream") keeps between frames: it takes
    #: one frame [1, 1, F] as `input_name` and returns the pose of the frame `window_future` back. "states":
    #: [{"input", "output", "shape", "init"}] — each kept tensor's graph input, the graph output that is its next
    #: value, its float32 shape and its start value ("zeros", or "first_frame": the first frame's features
    #: repeated along axis 0); "warmup_frames": copies of the first frame run before it (the windowed
    #: protocol's fill). prosip.poser.StreamingWindow runs it.
    stream: dict[str, Any] | None = None
    model: dict[str, Any] = field(default_factory=dict)  # architecture hyper-parameters
    training: dict[str, Any] = field(default_factory=dict)  # data, steps, validation loss, date, …
    contract_version: int = CONTRACT_VERSION
    KIND: ClassVar[str] = "contract"
    VERSION: ClassVar[int] = CONTRACT_VERSION
    STRING_FIELDS: ClassVar[tuple[str, ...]] = ("input_layout", "input_name", "output_name", "output_convention",
                                                "graph")
    INT_LIST_FIELDS: ClassVar[tuple[str, ...]] = ("sensor_joints", "reduced_joints", "ignored_joints")

    def validate(self, source: str = "model") -> None:
        """Reject contracts this build of prosip cannot serve, naming the field."""
        self.check_types(source)
        if self.input_layout not in LAYOUTS:
            raise ContractError(f"{source}: contract field input_layout={self.input_layout!r} is unknown")
        if list(self.sensor_sites) != list(skeleton.SENSOR_SITES):
            raise ContractError(
                f"{source}: contract field sensor_sites {self.sensor_sites} differs from the canonical order"
            )
        if list(self.reduced_joints) != list(skeleton.REDUCED_JOINTS):
            raise ContractError(f"{source}: contract field reduced_joints does not match SMPL-24 reduced set")
        if self.output_convention != "root_relative_global_rotmat":
            raise ContractError(f"{source}: contract field output_convention={self.output_convention!r} is unknown")
        if self.fps <= 0 or self.window_past < 0 or self.window_future < 0:
            raise ContractError(f"{source}: contract fields fps/window_past/window_future are out of range")
        keys = {"root_input", "offsets_input", "local_rot", "axis_angle", "joints"}
        if self.pose_outputs is not None and (not isinstance(self.pose_outputs, dict)
                                              or set(self.pose_outputs) != keys
                                              or not all(isinstance(v, str) for v in self.pose_outputs.values())):
            raise ContractError(f"{source}: contract field pose_outputs must name {', '.join(sorted(keys))}")
        if self.stream is not None:
            check_stream_field(self.stream, source, "contract")
        if self.output_time_index is not None and not 0 <= self.output_time_index < self.window_length:
            raise ContractError(
                f"{source}: contract field output_time_index={self.output_time_index} is outside the window"
            )


def read_onnx_contract(path: str | Path) -> ModelContract:
    """Read the contract of an ONNX file without torch (via onnxruntime's metadata reader)."""
    import onnxruntime as ort

    path = Path(path)
    if not path.is_file():
        raise InputFileError(path, "model file not found")
    try:
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:  # onnxruntime raises several types for corrupt files
        raise InputFileError(path, f"not a loadable ONNX model ({str(exc).splitlines()[0][:160]})") from None
    meta = session.get_modelmeta().custom_metadata_map
    if METADATA_KEY not in meta:
        raise InputFileError(path, f"ONNX metadata has no '{METADATA_KEY}' entry (not exported by prosip-export?)")
    return ModelContract.from_json(meta[METADATA_KEY], source=str(path))
