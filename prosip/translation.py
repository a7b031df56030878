"""The translation stage: where the body is in the room, for any pose model (numpy + onnxruntime, no torch).

ProSIP estimates a root-relative pose only. This stage adds the pelvis position the way TransPose and PIP
do it, from two estimates of a small network of its own (prosip-train-translation, models/translation.py):

* per-frame foot-contact probabilities (left, right) and
* a root velocity (m/s, in the pelvis sensor's frame R_5, so it does not depend on the heading),

both read from the same 20/1/5 window of calibrated IMU readings the pose model sees (its own contract,
`TranslationContract`, stored in the ONNX metadata under ``prosip_translation_contract``). `RootFuser` then
combines them with the pose, frame by frame (conventions §1 frame M, y up):

* the foot most likely in contact is the anchor: the root moves by minus that foot's root-relative motion,
  so a planted foot does not slide; with no foot in contact the network's velocity moves the root; between
  the two contact probabilities 0.5 and 0.8 the two are blended linearly (TransPose's rule);
* the pelvis height follows the legs: with a foot in contact its lowest point (ankle or toe joint) is put on
  the floor y = 0; in flight the height follows the network's vertical velocity, never below the floor.

The floor and "lowest point" are the same as everywhere else in prosip: the lowest joint of the standing
body touches y = 0 (prosip.clients.posestream.standing_pelvis_height, prosip.motion.load.ground_offset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import numpy as np

from prosip import skeleton
from prosip.contract import JsonContract, check_stream_field
from prosip.errors import ContractError, InputFileError
from prosip.features import ACC_SCALE, LAYOUTS, FeatureRing, normalize_imu, num_features
from prosip.poser import KeptStateCall, SlidingWindowModel, check_stream_tensors, cpu_session
from prosip.skeleton import FPS, NUM_SENSORS, ROOT_SENSOR
from prosip.types import ImuSequence

TRANSLATION_CONTRACT_VERSION = 1
TRANSLATION_METADATA_KEY = "prosip_translation_contract"

#: Per foot (left, right): the ankle and toe joints. The lower of the two is the point that touches the floor.
FOOT_JOINTS: tuple[tuple[int, int], ...] = ((7, 10), (8, 11))
#: The toe joints anchor the body while a foot is planted (TransPose uses the same joints).
ANCHOR_JOINTS: tuple[int, int] = (10, 11)
_FOOT_ROWS = [FOOT_JOINTS[0][0], ANCHOR_JOINTS[0], FOOT_JOINTS[1][0], ANCHOR_JOINTS[1]]  # ankle, toe; left, right
#: Ground-truth contact: the foot's lowest point within this height of the floor ...
CONTACT_HEIGHT_M = 0.10
#: ... and its toe joint slower than this (TransPose: 0.008 m per 60 Hz frame).
CONTACT_SPEED_M_S = 0.5
#: Contact probability below which the network velocity alone moves the root, and above which the anchor alone.
BLEND_LOW = 0.5
BLEND_HIGH = 0.8
#: No one is off the ground longer than this: after it, the fusion takes the lower foot as planted (the network
#: missed a contact, as on the toes of a ballet dancer), easing in over FLIGHT_RAMP_S. None: never. The
#: shortest of 1.0 / 0.5 / 0.3 s that changed no validation split's root error by more than 0.1 cm
#: (docs/RESULTS.md, "Long flights").
MAX_FLIGHT_S: float | None = 0.5
FLIGHT_RAMP_S = 0.2
#: Per leg (left, right): hip, knee, ankle and toe joints, the chain the foot lock bends.
LEG_CHAINS: tuple[tuple[int, int, int, int], ...] = ((1, 4, 7, 10), (2, 5, 8, 11))
#: The foot lock pins a foot whose contact probability reaches LOCK_ON, and lets it go below LOCK_OFF: the
#: highest pair that kept skating below 5 cm/s on both the CMU and the HDM05 validation splits (0.8/0.5 and
#: 0.6/0.4 did not on CMU; docs/RESULTS.md, "Translation").
LOCK_ON = 0.5
LOCK_OFF = 0.3
#: A pinned foot is never held further than this from where the pose puts it (the pin is dragged along).
LOCK_MAX_OFFSET_M = 0.15
#: After a foot is let go, what is left of its correction fades with this time constant (no pop).
LOCK_FADE_S = 0.1
#: A foot whose sole the pose puts below this height (m) and whose toe moves slower than this (m/s) is pinned
#: too, whatever the network's contact: the network misses contacts on motion it has not seen (a dancer on her
#: toes). It lowered skating on every validation split for at most 0.1° more leg error (docs/RESULTS.md,
#: "The foot lock on the pose's own contacts").
LOCK_POSE_CONTACT: tuple[float, float] = (0.03, 0.4)


# --- geometry shared by training, fusion and evaluation ----------------------------------------------
def sole_heights(joints: np.ndarray) -> np.ndarray:
    """Joint positions (…, 24, 3) -> height of each foot's lowest point (…, 2), left then right."""
    joints = np.asarray(joints)
    return np.stack([np.minimum(joints[..., a, 1], joints[..., t, 1]) for a, t in FOOT_JOINTS], axis=-1)


def floor_height(world_joints: np.ndarray) -> float:
    """Height of the floor under a mocap sequence: the 5th percentile of its lower foot (as ground_offset).

    CMU caches are already grounded (≈ 0); AMASS and other data may stand a few cm off y = 0 on the
    built-in body, so the ground truth is measured from this floor, whatever the cache.
    """
    lowest = sole_heights(world_joints).min(axis=-1)
    return float(np.percentile(lowest, 5)) if lowest.size else 0.0


def contact_labels(world_joints: np.ndarray, fps: float = FPS, height_m: float = CONTACT_HEIGHT_M,
                   speed_m_s: float = CONTACT_SPEED_M_S) -> np.ndarray:
    """Ground-truth contact (N, 2) bool from world joint positions (N, 24, 3): low and slow feet."""
    world_joints = np.asarray(world_joints, dtype=np.float64)
    toes = world_joints[:, list(ANCHOR_JOINTS)]
    speed = np.zeros(toes.shape[:2])
    if len(toes) > 1:
        speed[1:] = np.linalg.norm(np.diff(toes, axis=0), axis=-1) * fps
        speed[0] = speed[1]
    return (sole_heights(world_joints) < height_m) & (speed < speed_m_s)


def has_trajectory(seq: ImuSequence) -> bool:
    """Whether a prepared sequence carries a mocap root trajectory (DIP-IMU's are zeros): the translation
    stage's ground truth."""
    return bool(np.any(np.abs(np.asarray(seq.trans)) > 1e-6))


def root_velocity_targets(trans: np.ndarray, root_ori: np.ndarray, fps: float = FPS) -> np.ndarray:
    """Pelvis positions (N, 3) in M and pelvis sensor orientations R_5 (N, 3, 3) -> R_5ᵀ v (N, 3), m/s."""
    trans = np.asarray(trans, dtype=np.float64)
    vel = np.zeros_like(trans)
    if len(trans) > 1:
        vel[1:] = np.diff(trans, axis=0) * fps
        vel[0] = vel[1]
    return np.einsum("nji,nj->ni", np.asarray(root_ori, dtype=np.float64), vel)


# --- the contract ----------------------------------------------------------------------------------
@dataclass
class TranslationContract(JsonContract):
    """What an exported translation model promises: its input, window and the meaning of its outputs."""

    input_layout: str = "transpose72"
    acc_scale: float = ACC_SCALE
    fps: int = FPS
    window_past: int = skeleton.WINDOW_PAST
    window_future: int = skeleton.WINDOW_FUTURE
    sensor_sites: list[str] = field(default_factory=lambda: list(skeleton.SENSOR_SITES))
    #: ONNX tensor names. Input float32 [batch, time, F]; outputs float32 [batch, out_time, 2] and [.., 3].
    input_name: str = "imu"
    contact_name: str = "contact"
    velocity_name: str = "velocity"
    #: "probability": sigmoid already applied in the graph (left, right foot).
    contact_output: str = "probability"
    #: "root_sensor_mps": the pelvis velocity in the pelvis sensor's frame (R_5ᵀ v), metres per second.
    velocity_output: str = "root_sensor_mps"
    #: None: one output per input step. An int k: only window index k is returned (out_time = 1).
    output_time_index: int | None = skeleton.WINDOW_PAST
    #: How the ground-truth contact of training was defined (documented, not used at run time).
    contact_rule: dict[str, Any] = field(default_factory=lambda: {
        "height_m": CONTACT_HEIGHT_M, "speed_m_s": CONTACT_SPEED_M_S, "joints": [list(f) for f in FOOT_JOINTS]})
    graph: str = "translation_window"
    #: None (a windowed graph), or what a streaming graph ("translation_stream") keeps between frames, in the
    #: pose contract's form (prosip.contract.ModelContract.stream); StreamingTranslation runs it.
    stream: dict[str, Any] | None = None
    model: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)
    contract_version: int = TRANSLATION_CONTRACT_VERSION
    KIND: ClassVar[str] = "translation contract"
    VERSION: ClassVar[int] = TRANSLATION_CONTRACT_VERSION
    STRING_FIELDS: ClassVar[tuple[str, ...]] = ("input_layout", "input_name", "contact_name", "velocity_name",
                                                "contact_output", "velocity_output", "graph")
    OBJECT_FIELDS: ClassVar[tuple[str, ...]] = ("contact_rule", "model", "training")

    def validate(self, source: str = "model") -> None:
        self.check_types(source)
        if self.input_layout not in LAYOUTS:
            raise ContractError(f"{source}: translation contract field input_layout={self.input_layout!r} is unknown")
        if list(self.sensor_sites) != list(skeleton.SENSOR_SITES):
            raise ContractError(f"{source}: translation contract field sensor_sites differs from the canonical order")
        if self.contact_output != "probability":
            raise ContractError(f"{source}: translation contract field contact_output={self.contact_output!r} "
                                "is unknown")
        if self.velocity_output != "root_sensor_mps":
            raise ContractError(f"{source}: translation contract field velocity_output={self.velocity_output!r} "
                                "is unknown")
        if self.stream is not None:
            check_stream_field(self.stream, source, "translation contract")
        if self.output_time_index is not None and not 0 <= self.output_time_index < self.window_length:
            raise ContractError(f"{source}: translation contract field output_time_index="
                                f"{self.output_time_index} is outside the window")


# --- running the network ---------------------------------------------------------------------------
class OnnxTranslator(SlidingWindowModel):
    """An ONNX Runtime session of a prosip translation model, with its validated contract."""

    BATCH_WINDOWS = 64

    def __init__(self, model_path: str | Path, threads: int = 1) -> None:
        self.path = Path(model_path)
        if not self.path.is_file():
            raise InputFileError(self.path, "translation model file not found")
        try:
            self.session = cpu_session(self.path, threads)
        except Exception as exc:  # onnxruntime raises several types for corrupt files
            problem = str(exc).splitlines()[0][:160] if str(exc) else type(exc).__name__
            raise InputFileError(self.path, f"not a loadable ONNX model ({problem})") from None
        meta = self.session.get_modelmeta().custom_metadata_map
        if TRANSLATION_METADATA_KEY not in meta:
            hint = (" (a pose model? give it as --model, or to prosip-eval-translation as --pose-model)"
                    if "prosip_contract" in meta else "")
            raise InputFileError(self.path, f"ONNX metadata has no '{TRANSLATION_METADATA_KEY}' entry{hint}")
        self.contract = TranslationContract.from_json(meta[TRANSLATION_METADATA_KEY], source=str(self.path))
        self.num_features = num_features(self.contract.input_layout)
        self._check_graph()

    def _check_graph(self) -> None:
        c, src = self.contract, str(self.path)
        inputs = {i.name: i for i in self.session.get_inputs()}
        outputs = {o.name: o for o in self.session.get_outputs()}
        if c.input_name not in inputs:
            raise ContractError(f"{src}: translation contract input_name {c.input_name!r} is no graph input")
        for name, width in ((c.contact_name, 2), (c.velocity_name, 3)):
            if name not in outputs:
                raise ContractError(f"{src}: translation contract output {name!r} is not a graph output")
            shape = outputs[name].shape
            if len(shape) != 3 or (isinstance(shape[2], int) and shape[2] != width):
                raise ContractError(f"{src}: graph output {name} has shape {shape}, expected [B, T, {width}]")
        shape = inputs[c.input_name].shape
        if len(shape) != 3 or (isinstance(shape[2], int) and shape[2] != self.num_features):
            raise ContractError(f"{src}: graph input has shape {shape}, expected [batch, time, {self.num_features}]")
        if c.stream is not None:
            check_stream_tensors(c.stream, inputs, outputs, src)
            return
        if isinstance(shape[1], int) and shape[1] != c.window_length:
            raise ContractError(f"{src}: graph input time dimension {shape[1]} differs from the contract window "
                                f"{c.window_length}")

    def summary(self) -> dict[str, Any]:
        c = self.contract
        return {"path": str(self.path), "graph": c.graph, "input_layout": c.input_layout,
                "window": [c.window_past, 1, c.window_future], "output_time_index": c.output_time_index}

    def features(self, ori: np.ndarray, acc: np.ndarray) -> np.ndarray:
        return normalize_imu(ori, acc, self.contract.input_layout, self.contract.acc_scale)

    def run_windows(self, windows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Windows [B, L, F] -> contact probabilities (B, 2) and root-frame velocities (B, 3) at the read index."""
        c = self.contract
        if c.stream is not None:
            raise ContractError(f"{self.path}: a streaming translation graph takes one frame at a time, not windows")
        windows = np.ascontiguousarray(windows, dtype=np.float32)
        pick = 0 if c.output_time_index is not None else self.read_index
        contact = np.empty((len(windows), 2), dtype=np.float32)
        velocity = np.empty((len(windows), 3), dtype=np.float32)
        for start in range(0, len(windows), self.BATCH_WINDOWS):
            sl = slice(start, start + self.BATCH_WINDOWS)
            p, v = self.session.run([c.contact_name, c.velocity_name], {c.input_name: windows[sl]})
            contact[sl], velocity[sl] = p[:, pick], v[:, pick]
        return contact, velocity

    def predict_sequence(self, ori: np.ndarray, acc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Whole sequence (N, 6, 3, 3), (N, 6, 3) -> contact (N, 2) and world velocity (N, 3) m/s, online windows.

        The same windows as the daemon's stream (and as OnnxPoser.predict_reduced): window of frame n is
        frames n − read_index … n + delay, clamped to the sequence (the first frame repeated at the start,
        the last at the end).
        """
        ori = np.asarray(ori)
        n = ori.shape[0]
        if ori.shape[1:] != (NUM_SENSORS, 3, 3) or np.shape(acc) != (n, NUM_SENSORS, 3):
            raise ValueError(f"expected ori (N, 6, 3, 3) and acc (N, 6, 3), got {ori.shape} and {np.shape(acc)}")
        if self.contract.stream is not None:  # frame by frame, as the daemon runs it
            stream = self.stream()
            outputs = [stream.push(o, a) for o, a in zip(ori, np.asarray(acc), strict=True)] + stream.flush()
            outputs = [out for out in outputs if out is not None]
            return np.stack([o.contact for o in outputs]), np.stack([o.velocity for o in outputs])
        feats = self.features(ori, acc)
        offsets = np.arange(self.window_length) - self.read_index
        index = np.clip(np.arange(n)[:, None] + offsets[None, :], 0, max(n - 1, 0))
        contact = np.empty((n, 2), dtype=np.float32)
        velocity = np.empty((n, 3), dtype=np.float32)
        block = 1024  # windows gathered at a time (bounded memory)
        for start in range(0, n, block):
            sl = slice(start, start + block)
            contact[sl], velocity[sl] = self.run_windows(feats[index[sl]])
        world = np.einsum("nij,nj->ni", np.asarray(ori, dtype=np.float64)[:, ROOT_SENSOR], velocity)
        return contact, world

    def stream(self) -> TranslationStream:
        """The per-frame runner: a StreamingTranslation for a streaming graph, else a TranslationStream."""
        return StreamingTranslation(self) if self.contract.stream is not None else TranslationStream(self)


@dataclass(slots=True)
class TranslationOutput:
    contact: np.ndarray  # (2,) probabilities, left then right
    velocity: np.ndarray  # (3,) m/s in M (rotated out of the pelvis sensor frame)


class TranslationStream:
    """The streaming window of the translation network, in lockstep with prosip.poser.OnlineWindow.

    Same rules: the first push fills the window with copies of the first frame, the first `delay` pushes
    return None, `flush()` pads with the last frame for the outputs still owed.
    """

    def __init__(self, translator: OnnxTranslator) -> None:
        self.translator = translator
        self.length = translator.window_length
        self.read_index = translator.read_index
        self.delay = translator.delay
        c = translator.contract
        self.ring = FeatureRing(self.length, c.input_layout, c.acc_scale)
        self.pushed = 0
        self._last: tuple[np.ndarray, np.ndarray] | None = None
        self._outputs = [c.contact_name, c.velocity_name]
        self._pick = 0 if c.output_time_index is not None else self.read_index  # as run_windows

    def reset(self) -> None:
        self.ring.clear()
        self.pushed = 0
        self._last = None

    def _append(self, ori: np.ndarray, acc: np.ndarray) -> None:
        self.ring.push(ori, acc)
        self.pushed += 1
        self._last = (ori, acc)

    def _infer(self) -> TranslationOutput:
        """run_windows for the one window, without its batching (the ring's window is float32 and contiguous)."""
        contact, velocity = self.translator.session.run(self._outputs,
                                                        {self.translator.contract.input_name: self.ring.window()})
        root = self.ring.root(self.read_index)
        return TranslationOutput(contact=contact[0, self._pick].astype(np.float64),
                                 velocity=root @ velocity[0, self._pick].astype(np.float64))

    def push(self, ori: np.ndarray, acc: np.ndarray, infer: bool = True) -> TranslationOutput | None:
        """The output for the frame `delay` back (None before the window is full, or when not `infer`: a frame
        whose pose the daemon skips costs no inference here either)."""
        self._append(ori, acc)
        return None if self.pushed <= self.delay or not infer else self._infer()

    def flush(self) -> list[TranslationOutput]:
        if self._last is None:
            return []
        ori, acc = self._last
        out = [o for o in (self.push(ori, acc) for _ in range(self.delay)) if o is not None]
        self._last = None
        return out


class StreamingTranslation(TranslationStream):
    """The per-frame runner of a streaming translation graph: every push runs the new frame alone, feeding
    the kept state back; the first starts it on `warmup_frames` copies of the first frame and the frame
    itself, in one call (the windowed protocol's fill). Same timing as TranslationStream."""

    def __init__(self, translator: OnnxTranslator) -> None:
        super().__init__(translator)
        c = translator.contract
        self._warmup = int(c.stream["warmup_frames"])
        self._call = KeptStateCall(translator, c.stream, [c.contact_name, c.velocity_name], {},
                                   c.input_name)

    def reset(self) -> None:
        super().reset()
        self._call.forget()

    def _run(self) -> TranslationOutput:
        rows = self.ring.window()[0]
        if not self._call.started:  # the first frame: copies of it before it
            self._call.start(rows[-1])
            frames = np.repeat(rows[-1:], self._warmup + 1, 0)[:, None]
        else:
            frames = rows[-1:, None]
        contact, velocity = self._call.run(frames)
        root = self.ring.root(self.read_index)
        return TranslationOutput(contact=contact[0, 0].astype(np.float64),
                                 velocity=root @ velocity[0, 0].astype(np.float64))

    def push(self, ori: np.ndarray, acc: np.ndarray, infer: bool = True) -> TranslationOutput | None:
        self._append(ori, acc)
        out = self._run()  # every frame, `infer` or not: the state follows the stream
        return None if self.pushed <= self.delay else out


# --- fusion ----------------------------------------------------------------------------------------
class RootFuser:
    """Contacts + network velocity + pose -> pelvis position in M, one frame at a time (module docstring)."""

    def __init__(self, fps: float = FPS, blend_low: float = BLEND_LOW, blend_high: float = BLEND_HIGH,
                 max_flight_s: float | None = MAX_FLIGHT_S) -> None:
        if not 0.0 <= blend_low < blend_high <= 1.0:
            raise ValueError(f"blend thresholds must satisfy 0 <= low < high <= 1, got {blend_low}, {blend_high}")
        if max_flight_s is not None and not max_flight_s > 0.0:
            raise ValueError(f"max_flight_s must be positive or None, got {max_flight_s}")
        self.fps = float(fps)
        self.blend_low = blend_low
        self.blend_high = blend_high
        self.max_flight = None if max_flight_s is None else max_flight_s * self.fps  # frames
        self.flight_ramp = max(1.0, FLIGHT_RAMP_S * self.fps)
        self.flight = 0  # frames in a row with no foot in contact
        self.long_flight_frames = 0  # frames anchored on the lower foot after a flight longer than max_flight
        self.resets = 0
        self.distance = 0.0  # horizontal path length since the last reset, metres
        self.reset()
        self.resets = 0

    def reset(self) -> None:
        """Back to the origin: the next frame stands at x = z = 0 with its lowest foot on the floor."""
        self.position: np.ndarray | None = None
        self._prev_anchor: tuple[list[float], list[float]] | None = None  # the toes' positions of the last frame
        self.distance = 0.0
        self.flight = 0
        self.resets += 1

    def restart(self) -> None:
        """The stream restarted (a clock jump): keep the position, take no step from the old stretch's last frame."""
        self._prev_anchor = None
        self.flight = 0  # a flight does not go on across the gap

    def anchor_weight(self, contact: np.ndarray) -> tuple[int, float]:
        """The anchor foot (0 left, 1 right: the more probable, left on a tie) and how much the root follows it
        (0 … 1)."""
        left, right = float(contact[0]), float(contact[1])
        return (0, self.contact_weight(left)) if left >= right else (1, self.contact_weight(right))

    def contact_weight(self, probability: float) -> float:
        """How much the root follows a foot with this contact probability: 0 below `blend_low`, 1 above
        `blend_high`, linear between."""
        w = (probability - self.blend_low) / (self.blend_high - self.blend_low)
        return min(1.0, max(0.0, w))

    def _flight_fallback(self, foot: int, w: float, soles: tuple[float, float], frames: int = 1) -> tuple[int, float]:
        """Count this step's flight (`frames` frames); after `max_flight` frames with no contact, ease the anchor
        onto the lower foot (and count the frames in `long_flight_frames`)."""
        self.flight = self.flight + frames if w <= 0.0 else 0
        if self.max_flight is None or self.flight <= self.max_flight:
            return foot, w
        self.long_flight_frames += frames
        return 0 if soles[0] <= soles[1] else 1, min(1.0, (self.flight - self.max_flight) / self.flight_ramp)

    def step(self, joints: np.ndarray, contact: np.ndarray, velocity: np.ndarray, frames: int = 1) -> np.ndarray:
        """Root-relative joints (24, 3) in M, contact probabilities (2,), velocity (3,) m/s in M -> position (3,).

        `frames`: how many frames this step covers (the daemon skipped the poses of the others when it was
        behind real time): the velocity, their mean, moves the root that many frames' worth; the anchor foot's
        displacement already spans them. Plain float arithmetic on the four foot joints (the daemon calls it on
        every frame, where a numpy call on a 3-vector costs more than its arithmetic)."""
        ankle_l, toe_l, ankle_r, toe_r = np.asarray(joints, dtype=np.float64)[_FOOT_ROWS].tolist()
        soles = (min(ankle_l[1], toe_l[1]), min(ankle_r[1], toe_r[1]))
        anchors = (toe_l, toe_r)  # ANCHOR_JOINTS
        floor_height = -min(soles)  # pelvis height that puts the lower foot on the floor
        if self.position is None:
            position = [0.0, floor_height, 0.0]
        elif self._prev_anchor is None:  # after restart(): where we were, standing on the floor
            position = [float(self.position[0]), floor_height, float(self.position[2])]
        else:
            foot, w = self._flight_fallback(*self.anchor_weight(contact), soles, frames)
            before, prev = self.position.tolist(), self._prev_anchor[foot]
            now, fps = anchors[foot], self.fps / frames
            position = [before[i] + w * (prev[i] - now[i]) + (1.0 - w) * (float(velocity[i]) / fps) for i in range(3)]
            position[1] = max(w * -soles[foot] + (1.0 - w) * position[1], floor_height)
            self.distance += math.hypot(position[0] - before[0], position[2] - before[2])
        self.position = np.array(position)
        self._prev_anchor = anchors
        return self.position.copy()


class FootLock:
    """Pins a foot in contact where it stands, by bending its leg: the feet of a double support do not slide.

    The root fusion keeps one foot still (the anchor); the other foot of a double support moves with the
    pose model's errors of the legs' relative motion (most of the remaining foot skating, docs/RESULTS.md).
    Each foot whose contact probability reaches LOCK_ON is pinned at its world position; while it stays in
    contact (above LOCK_OFF) its toe is brought back to the pin by two-bone inverse kinematics of the hip
    and knee (the ankle keeps its global orientation, so the whole foot moves rigidly). The pin follows
    the pose when it is more than LOCK_MAX_OFFSET_M away; after the foot is let go the correction fades
    (LOCK_FADE_S), so the foot never jumps. Only hips, knees and ankles change, and only while a correction
    is applied.
    """

    def __init__(self, fps: float = FPS, on: float = LOCK_ON, off: float = LOCK_OFF,
                 max_offset_m: float = LOCK_MAX_OFFSET_M, fade_s: float = LOCK_FADE_S,
                 pose_contact: tuple[float, float] | None = LOCK_POSE_CONTACT) -> None:
        """`pose_contact` (height m, speed m/s; None: the network's contacts only): also treat as in contact a
        foot whose sole the pose puts below that height and whose toe moves slower than that."""
        if not 0.0 <= off <= on <= 1.0:
            raise ValueError(f"foot lock thresholds must satisfy 0 <= off <= on <= 1, got {off}, {on}")
        if pose_contact is not None and not (pose_contact[0] > 0 and pose_contact[1] > 0):
            raise ValueError(f"pose_contact height and speed must be positive, got {pose_contact}")
        self.on, self.off, self.max_offset = on, off, max_offset_m
        self.fps = float(fps)
        self.decay = float(np.exp(-1.0 / (fade_s * fps))) if fade_s > 0 else 0.0
        self.pose_contact = pose_contact
        self.reset()

    def reset(self) -> None:
        """Forget the pins (a reset of the root or a restarted stream: the old positions mean nothing)."""
        self.pins: list[list[float] | None] = [None, None]  # world toe positions, per foot
        self.fade: list[Vec] = [(0.0, 0.0, 0.0), (0.0, 0.0, 0.0)]
        self._prev_toes: list[Vec] | None = None

    def _with_pose_contact(self, rows: list[list[float]], root_y: float, toes: list[Vec],
                           contact: list[float]) -> list[float]:
        """Contact raised to 1 for a foot the pose itself keeps low and slow (`pose_contact`)."""
        height, speed = self.pose_contact  # type: ignore[misc]
        previous, self._prev_toes = self._prev_toes, toes
        if previous is None:
            return contact
        out = []
        for foot in range(2):
            ankle, toe = rows[2 * foot], rows[2 * foot + 1]
            sole = min(ankle[1], toe[1]) + root_y
            moved = math.hypot(toes[foot][0] - previous[foot][0], toes[foot][2] - previous[foot][2]) * self.fps
            out.append(max(contact[foot], 1.0 if sole < height and moved < speed else 0.0))
        return out

    def offsets(self, toes_world: list[Vec], contact: list[float]) -> list[Vec]:
        """World toe positions and contact, per foot -> the correction of each foot; updates the pins."""
        out: list[Vec] = []
        for foot in range(2):
            toe, pin = toes_world[foot], self.pins[foot]
            if pin is None and contact[foot] >= self.on:  # pin the foot where it is drawn now
                pin = self.pins[foot] = list(_add(toe, self.fade[foot]))
                self.fade[foot] = (0.0, 0.0, 0.0)
            if pin is not None:
                offset = (pin[0] - toe[0], pin[1] - toe[1], pin[2] - toe[2])
                distance = math.sqrt(_dot(offset, offset))
                if distance > self.max_offset:  # drag the pin along: never hold a foot far from the pose
                    scale = self.max_offset / distance
                    offset = (offset[0] * scale, offset[1] * scale, offset[2] * scale)
                    self.pins[foot] = list(_add(toe, offset))
                if contact[foot] < self.off:  # let go; the correction fades from here
                    self.pins[foot] = None
                    self.fade[foot] = offset
                out.append(offset)
            else:
                fade, d = self.fade[foot], self.decay
                self.fade[foot] = (fade[0] * d, fade[1] * d, fade[2] * d)
                out.append(self.fade[foot])
        return out

    def _lock(self, local_rot: np.ndarray, joints: np.ndarray, root: np.ndarray, contact: np.ndarray,
              axis_angles: bool = False) -> tuple[np.ndarray, np.ndarray, list[int], list[Vec]]:
        """`step`, and with `axis_angles` the axis-angle vector of each changed joint."""
        rows = np.asarray(joints, dtype=np.float64)[_FOOT_ROWS].tolist()  # ankle, toe; left, right
        rx, ry, rz = (float(v) for v in root)
        toes = [(t[0] + rx, t[1] + ry, t[2] + rz) for t in (rows[1], rows[3])]
        feet = [float(contact[0]), float(contact[1])]
        if self.pose_contact is not None:
            feet = self._with_pose_contact(rows, ry, toes, feet)
        changed: list[int] = []
        vectors: list[Vec] = []
        for chain, offset in zip(LEG_CHAINS, self.offsets(toes, feet), strict=True):
            if _dot(offset, offset) < 1e-8:  # under 0.1 mm: nothing to do
                continue
            if not changed:
                local_rot = np.array(local_rot, dtype=np.float64)
                joints = np.array(joints, dtype=np.float64)
            bent = _reach(local_rot, joints, chain, offset)
            if axis_angles:
                vectors += [_axis_angle(m) for m in bent]
            changed += list(chain[:3])
        return local_rot, joints, changed, vectors

    def step(self, local_rot: np.ndarray, joints: np.ndarray, root: np.ndarray, contact: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, list[int]]:
        """Local rotations (24, 3, 3), root-relative joints (24, 3), root position (3,), contact (2,) ->
        the corrected local rotations and joints (copies when changed) and the joints whose rotation changed."""
        local_rot, joints, changed, _ = self._lock(local_rot, joints, root, contact)
        return local_rot, joints, changed

    def step_with_axis_angle(self, local_rot: np.ndarray, joints: np.ndarray, axis_angle: np.ndarray | None,
                             root: np.ndarray, contact: np.ndarray
                             ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, list[int]]:
        """`step`, and the pose message's axis-angle vectors (72,) to match: only the bent joints' recomputed."""
        local_rot, joints, changed, vectors = self._lock(local_rot, joints, root, contact, axis_angles=True)
        if changed and axis_angle is not None:
            axis_angle = np.array(axis_angle, dtype=np.float64).reshape(-1, 3)
            axis_angle[changed] = vectors
            axis_angle = axis_angle.reshape(-1)
        return local_rot, joints, axis_angle, changed


# Three-vectors as tuples of floats, 3 x 3 matrices as three rows: the foot lock runs on the daemon's hot path,
# where one numpy call on a 3-vector or a 3 x 3 matrix costs more than its arithmetic.
Vec = tuple[float, float, float]
Mat = tuple[Vec, Vec, Vec] | list[list[float]]


def _sub(a: Vec, b: Vec) -> Vec:
    return a[0] - b[0], a[1] - b[1], a[2] - b[2]


def _add(a: Vec, b: Vec) -> Vec:
    return a[0] + b[0], a[1] + b[1], a[2] + b[2]


def _dot(a: Vec, b: Vec) -> float:
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _cross(a: Vec, b: Vec) -> Vec:
    return a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]


def _apply(m: Mat, v: Vec) -> Vec:
    (a, b, c), (d, e, f), (g, h, i) = m
    x, y, z = v
    return a * x + b * y + c * z, d * x + e * y + f * z, g * x + h * y + i * z


def _mul(m: Mat, n: Mat) -> Mat:
    """m @ n, written out (a generator per row costs more than the arithmetic)."""
    (a, b, c), (d, e, f), (g, h, i) = m
    (p, q, r), (s, t, u), (v, w, x) = n
    return ((a * p + b * s + c * v, a * q + b * t + c * w, a * r + b * u + c * x),
            (d * p + e * s + f * v, d * q + e * t + f * w, d * r + e * u + f * x),
            (g * p + h * s + i * v, g * q + h * t + i * w, g * r + h * u + i * x))


def _transpose(m: Mat) -> Mat:
    (a, b, c), (d, e, f), (g, h, i) = m
    return (a, d, g), (b, e, h), (c, f, i)


def _rotation(axis: Vec, sin: float, cos: float) -> Mat:
    """Rodrigues: the rotation about the unit `axis` by the angle with this sine and cosine."""
    x, y, z = axis
    t = 1.0 - cos
    return ((cos + t * x * x, t * x * y - sin * z, t * x * z + sin * y),
            (t * x * y + sin * z, cos + t * y * y, t * y * z - sin * x),
            (t * x * z - sin * y, t * y * z + sin * x, cos + t * z * z))


def _axis_angle(m: Mat) -> Vec:
    """Rotation matrix -> rotation vector with angle in [0, π]: prosip.rotations.matrix_to_axis_angle (the same
    Shepperd row, picked by the largest diagonal entry) for one matrix."""
    (a, b, c), (d, e, f), (g, h, i) = m
    trace = a + e + i
    candidates = (1.0 + trace, 1.0 + 2.0 * a - trace, 1.0 + 2.0 * e - trace, 1.0 + 2.0 * i - trace)
    k = candidates.index(max(candidates))
    if k == 0:
        q = (candidates[0], h - f, c - g, d - b)
    elif k == 1:
        q = (h - f, candidates[1], b + d, c + g)
    elif k == 2:
        q = (c - g, b + d, candidates[2], f + h)
    else:
        q = (d - b, c + g, f + h, candidates[3])
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    w, x, y, z = (v / norm for v in q) if q[0] >= 0.0 else (-v / norm for v in q)
    sin_half = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 if sin_half < 1e-8 else 2.0 * math.atan2(sin_half, w) / sin_half
    return x * scale, y * scale, z * scale


def _reach(local_rot: np.ndarray, joints: np.ndarray, chain: tuple[int, int, int, int], offset: Vec
           ) -> tuple[Mat, Mat, Mat]:
    """Two-bone IK in place: bend the knee and swing the hip so the ankle (and the foot) moves by `offset`.
    Returns the new local rotations of the hip, knee and ankle."""
    hip, knee, ankle, toe = chain
    l_pelvis, l_hip, l_knee, l_ankle = local_rot[[0, hip, knee, ankle]].tolist()
    g_hip = _mul(l_pelvis, l_hip)
    g_knee = _mul(g_hip, l_knee)
    g_ankle = _mul(g_knee, l_ankle)
    h, k, a, t = joints[[hip, knee, ankle, toe]].tolist()
    target = _add(a, offset)
    thigh, shin, to_target = _sub(h, k), _sub(a, k), _sub(target, h)
    la, lb = math.sqrt(_dot(thigh, thigh)), math.sqrt(_dot(shin, shin))
    reach = min(max(math.sqrt(_dot(to_target, to_target)), abs(la - lb) + 1e-6), (la + lb) * (1.0 - 1e-6))
    now = math.acos(min(1.0, max(-1.0, _dot(thigh, shin) / (la * lb))))  # the knee's inner angle
    wanted = math.acos(min(1.0, max(-1.0, (la * la + lb * lb - reach * reach) / (2.0 * la * lb))))
    axis = _cross(thigh, shin)
    norm = math.sqrt(_dot(axis, axis))
    if norm < 1e-6 * la * lb:  # a straight leg: bend about the knee's own axis, the way a knee bends
        axis, norm = (-g_knee[0][0], -g_knee[1][0], -g_knee[2][0]), 1.0
    bend = _rotation((axis[0] / norm, axis[1] / norm, axis[2] / norm), math.sin(wanted - now), math.cos(wanted - now))
    # the swing at the hip: the smallest rotation from where the bent leg points to the target
    leg = _sub(_add(k, _apply(bend, shin)), h)
    lengths = math.sqrt(_dot(leg, leg) * _dot(to_target, to_target))
    axis = _cross(leg, to_target)
    sin = math.sqrt(_dot(axis, axis))
    swing = _rotation((axis[0] / sin, axis[1] / sin, axis[2] / sin), sin / lengths, _dot(leg, to_target) / lengths) \
        if sin > 1e-9 * lengths else ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    g_hip_new = _mul(swing, g_hip)
    g_knee_new = _mul(swing, _mul(bend, g_knee))
    new = (_mul(_transpose(l_pelvis), g_hip_new), _mul(_transpose(g_hip_new), g_knee_new),
           _mul(_transpose(g_knee_new), g_ankle))
    local_rot[[hip, knee, ankle]] = new
    new_ankle = _add(h, _apply(swing, leg))
    joints[[knee, ankle, toe]] = (_add(h, _apply(swing, _sub(k, h))), new_ankle, _add(new_ankle, _sub(t, a)))
    return new


def fuse_sequence(joints: np.ndarray, contact: np.ndarray, velocity: np.ndarray, fps: float = FPS,
                  fuser: RootFuser | None = None) -> np.ndarray:
    """Whole sequence: root-relative joints (N, 24, 3), contact (N, 2), velocity (N, 3) m/s -> positions (N, 3)."""
    fuser = fuser or RootFuser(fps)
    return np.stack([fuser.step(j, c, v) for j, c, v in zip(joints, contact, velocity, strict=True)]) \
        if len(joints) else np.zeros((0, 3))


def lock_feet_sequence(local_rot: np.ndarray, joints: np.ndarray, root: np.ndarray, contact: np.ndarray,
                       fps: float = FPS, lock: FootLock | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Whole sequence through `FootLock`: local rotations (N, 24, 3, 3), root-relative joints (N, 24, 3), root
    positions (N, 3) and contact (N, 2) -> the corrected local rotations and joints."""
    lock = lock or FootLock(fps)
    local_out = np.array(local_rot, dtype=np.float64)
    joints_out = np.array(joints, dtype=np.float64)
    for i in range(len(joints_out)):
        local_out[i], joints_out[i], _ = lock.step(local_out[i], joints_out[i], root[i], contact[i])
    return local_out, joints_out


def integrate_velocity(velocity: np.ndarray, start: np.ndarray, fps: float = FPS) -> np.ndarray:
    """The network velocity alone, integrated from `start` (the "before fusion" reference)."""
    velocity = np.asarray(velocity, dtype=np.float64)
    steps = np.concatenate([np.zeros((1, 3)), velocity[1:] / fps]) if len(velocity) else np.zeros((0, 3))
    return np.asarray(start, dtype=np.float64) + np.cumsum(steps, axis=0)


def default_translation_path() -> Path:
    """The packaged translation model prosip.models/translation.onnx (may be absent)."""
    from importlib import resources

    return Path(str(resources.files("prosip.models") / "translation.onnx"))
