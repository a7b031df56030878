"""The data types that flow through prosip, defined once and passed forward.

    driver ──Sample──▶ assembler ──Frame──▶ calibration ──CalibratedFrame──▶ inference ──PoseFrame──▶ publisher
    importer ──MotionClip──▶ IMU synthesis ──ImuSequence──▶ cache ──▶ training / evaluation

Arrays are numpy; shapes are given in the field comments. Orientations inside a Sample are the
sensor's own quaternion R_IS (sensor frame S -> the sensor's world frame I), w-first.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntFlag, StrEnum

import numpy as np

from prosip.skeleton import FPS, NUM_SENSORS


class AccFrame(StrEnum):
    """Which frame a Sample's acceleration is expressed in."""

    SENSOR = "sensor"  # body frame S (raw accelerometer)
    WORLD = "world"  # the sensor's world frame I (e.g. Xsens free acceleration)


class SampleFlag(IntFlag):
    """What the sensor itself says about a reading (Xsens StatusWord); 0 = nothing to report."""

    FILTER_INVALID = 1  # the orientation filter says its output is not valid (StatusWord bit 1 clear)
    CLIPPED = 2  # an accelerometer or gyroscope axis clipped (StatusWord bits 8-13 or 19)


@dataclass(frozen=True, slots=True)
class Sample:
    """One reading of one sensor, as a driver yields it (before any calibration).

    Acceleration sign convention: when `acc_includes_gravity` is true, `acc` is the specific force a
    standard accelerometer reports (a sensor lying still reads +9.81 m/s² pointing *up*); when false
    it is free (linear) acceleration. Units are always m/s², gyro rad/s in the sensor frame.
    """

    sensor_id: str  # stable device-level id, e.g. "hub:3", "/dev/ttyUSB2", "slimevr:5"
    site: int | None  # canonical sensor slot 0..5 when the device knows it, else None (config maps it)
    device_time: float  # seconds on the device clock (unwrapped, monotonically increasing)
    host_time: float  # time.monotonic() when the bytes arrived
    quat: np.ndarray  # (4,) w, x, y, z: R_IS
    acc: np.ndarray  # (3,) m/s²
    acc_frame: AccFrame = AccFrame.SENSOR
    acc_includes_gravity: bool = True
    gyro: np.ndarray | None = None  # (3,) rad/s, sensor frame
    flags: int = 0  # SampleFlag bits: the sensor's own quality report (0 when it has none)


@dataclass(slots=True)
class Frame:
    """Six sensors aligned on the 60 Hz grid, still in raw sensor terms."""

    index: int  # grid tick number since start
    time: float  # capture time of this tick: device clock seconds (host clock when several devices are aligned)
    quat: np.ndarray  # (6, 4) R_IS per slot
    acc: np.ndarray  # (6, 3) as the sensors report it
    acc_world: np.ndarray  # (6,) bool: acc is in frame I (else sensor frame S)
    acc_gravity: np.ndarray  # (6,) bool: acc includes gravity (specific force)
    stale: np.ndarray  # (6,) bool: no fresh sample for this slot; value held from the last one
    arrival: float  # host time the newest contributing sample arrived (latency reference)
    #: (6,) SampleFlag bits of the samples this frame's value comes from (both, when interpolated between two)
    flags: np.ndarray = field(default_factory=lambda: np.zeros(6, dtype=np.int64))
    epoch: int = 0  # the assembler's grid: counts its resynchronisations (a clock jump) before this frame


@dataclass(slots=True)
class CalibratedFrame:
    """What the model consumes: calibrated bone orientations and free acceleration in frame M."""

    index: int
    time: float
    ori: np.ndarray  # (6, 3, 3) R_MB per slot
    acc: np.ndarray  # (6, 3) free acceleration in M, m/s²
    stale: np.ndarray  # (6,) bool
    arrival: float


@dataclass(slots=True)
class PoseFrame:
    """One estimated SMPL pose, as published on the `pose` topic (docs/PROTOCOL.md)."""

    seq: int  # output counter, no gaps
    time: float  # capture time of the frame this pose is for (s)
    local_rot: np.ndarray  # (24, 3, 3) SMPL local rotations, root in M
    joints: np.ndarray  # (24, 3) root-relative joint positions, metres, M axes
    stale: np.ndarray  # (6,) bool
    latency_ms: float  # from the arrival of the newest sample of the newest frame in the window to publish
    root_pos: np.ndarray | None = None  # (3,) pelvis position in M, metres, floor at y = 0 (translation stage)
    contact: np.ndarray | None = None  # (2,) left/right foot-contact probability (translation stage)


@dataclass(slots=True)
class MotionClip:
    """A motion in SMPL-24 terms: what every importer produces (y up, facing +z, 60 Hz)."""

    name: str
    local_rot: np.ndarray  # (N, 24, 3, 3) local joint rotations, root global in M
    trans: np.ndarray  # (N, 3) pelvis position in M, metres
    fps: float = FPS
    subject: str = ""
    source: str = ""  # format or dataset, e.g. "bvh:daz", "amass", "dip"
    betas: np.ndarray | None = None  # (10,) SMPL shape when known
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.local_rot.shape[0])


@dataclass(slots=True)
class ImuSequence:
    """Six-sensor IMU readings with the true pose: the unit the trainer and evaluator work on.

    `ori` are calibrated bone orientations R_MB of the sensor slots, `acc` global free
    acceleration in M (m/s²), both in canonical slot order; `pose` the true SMPL local rotations.
    """

    name: str
    ori: np.ndarray  # (N, 6, 3, 3)
    acc: np.ndarray  # (N, 6, 3)
    pose: np.ndarray  # (N, 24, 3, 3)
    trans: np.ndarray  # (N, 3); zeros where the dataset has none (DIP-IMU)
    fps: float = FPS
    subject: str = ""
    source: str = ""  # "synthetic:cmu", "real:dip", ...
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.ori.shape[0])

    def __post_init__(self) -> None:
        n = self.ori.shape[0]
        expected = {"ori": (n, NUM_SENSORS, 3, 3), "acc": (n, NUM_SENSORS, 3), "pose": (n, 24, 3, 3), "trans": (n, 3)}
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(f"ImuSequence {self.name!r}: field {name} has shape {got}, expected {shape}")
