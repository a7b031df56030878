"""T-pose calibration: raw Frames -> calibrated bone frames (conventions §10, docs/CALIBRATION.md).

Model: R_MB(t) = R_MI · R_IS(t) · R_SB and a_M(t) = R_MI · a_I(t) (+ gravity removal) − offset.

* R_MI (sensor world I -> model M) by one of three methods:
  - ``held``: a sensor is held still in a known orientation R_MS (its axes named in body terms, e.g.
    x left, y up, z forward) before the T-pose: R_MI = R_MS · R̄_ISᵀ. With `held_slot` one sensor
    defines R_MI for all (their world frames must be shared, i.e. 9-axis sensors); with
    `held_slot=None` every sensor is held in that orientation and gets its own R_MI (6-axis sensors).
  - ``gravity_heading``: during the T-pose, the pelvis sensor's mean specific force gives "up" in I
    and a known pelvis-sensor axis (`heading_axis`, in S; the one that points forward out of the
    belly, or backward on a belt clip) gives the facing direction; M's rows are left = up × forward,
    up, forward. One R_MI for all sensors (shared world frame).
  - ``per_sensor_heading``: as gravity_heading, but for every sensor on its own: its up from its own
    gravity (or, for free-acceleration sensors, the +z of its z-up world frame), its forward from its
    own heading axis (default `heading_axis`, per site in `sensor_axes`). One R_MI per sensor, for
    trackers whose world frames have unrelated headings (6-axis fusion: SlimeVR trackers) — what
    SlimeVR's full reset does with each tracker's configured mounting.
* R_SB per sensor from the T-pose, where every bone frame is M: R_SB = (R_MI R̄_IS)ᵀ.
* Acceleration offsets (TransPose): the mean free acceleration in M during the T-pose, subtracted
  every frame.

A capture is refused (CalibrationError, one line naming the site) unless every site sent data,
every sensor was still, and the measured gravity has a sane magnitude.
"""

from __future__ import annotations

import datetime as _dt
import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from prosip.errors import ContractError, InputFileError, ProsipError
from prosip.outputs import write_text
from prosip.rotations import geodesic_angle, project_to_so3, quat_to_matrix
from prosip.skeleton import GRAVITY_M, NUM_SENSORS, ROOT_SENSOR, SENSOR_SITES
from prosip.types import CalibratedFrame, Frame

FORMAT = "prosip-calibration"
VERSION = 1
METHODS = ("gravity_heading", "held", "per_sensor_heading")
GRAVITY = float(np.linalg.norm(GRAVITY_M))

#: Body directions in M (x = body-left, y = up, z = forward) used to name sensor axes.
DIRECTIONS: dict[str, tuple[float, float, float]] = {
    "left": (1, 0, 0), "right": (-1, 0, 0), "up": (0, 1, 0), "down": (0, -1, 0),
    "forward": (0, 0, 1), "back": (0, 0, -1), "backward": (0, 0, -1),
}  # fmt: skip
_AXES = {"x": (1.0, 0.0, 0.0), "y": (0.0, 1.0, 0.0), "z": (0.0, 0.0, 1.0)}


#: Largest calibration file read (they are a few kB; /dev/zero or a log given by mistake is refused).
MAX_CALIBRATION_BYTES = 1 << 20
#: Largest plausible accelerometer offset (m/s²): a bias beyond ±5 g is a broken file, not a sensor.
MAX_ACC_OFFSET = 50.0


class CalibrationError(ProsipError):
    """A capture that cannot give a trustworthy calibration (moving, missing site, bad gravity)."""


def parse_axis(text: str) -> np.ndarray:
    """'+z', '-x', 'y' or '0,0,1' -> unit vector (a sensor axis in its own frame S)."""
    s = text.strip().lower()
    sign = -1.0 if s.startswith("-") else 1.0
    key = s.lstrip("+-")
    if key in _AXES:
        return sign * np.asarray(_AXES[key])
    try:
        vec = np.array([float(v) for v in s.split(",")])
    except ValueError:
        raise ValueError(f"axis {text!r}: expected +x/-y/z or three comma-separated numbers") from None
    if vec.shape != (3,) or not np.linalg.norm(vec) > 0:
        raise ValueError(f"axis {text!r}: expected three numbers, not all zero")
    return vec / np.linalg.norm(vec)


def parse_held_orientation(text: str) -> np.ndarray:
    """'left,up,forward' (where the sensor's x, y, z axes point) -> R_MS (columns = sensor axes in M)."""
    parts = [p.strip().lower() for p in text.split(",")]
    if len(parts) != 3 or any(p not in DIRECTIONS for p in parts):
        raise ValueError(f"held orientation {text!r}: expected three of {', '.join(sorted(DIRECTIONS))} "
                         "for the sensor's x,y,z axes, e.g. left,up,forward")
    r_ms = np.array([DIRECTIONS[p] for p in parts], dtype=np.float64).T
    if not np.isclose(np.linalg.det(r_ms), 1.0):
        raise ValueError(f"held orientation {text!r}: the axes do not form a right-handed frame")
    return r_ms


@dataclass
class CaptureLimits:
    """Thresholds of the quality checks (generous for a person standing still, tight enough for motion)."""

    max_rotation_spread_deg: float = 8.0  # largest angle of any frame from the sensor's mean orientation
    max_acc_std: float = 1.0  # m/s², RMS deviation of the acceleration vector from its mean
    gravity_tolerance: float = 1.0  # m/s², | |f| − 9.81 | for sensors reporting gravity
    max_free_acc: float = 1.0  # m/s², |mean| for sensors reporting free acceleration
    min_frames: int = 30
    min_fresh_fraction: float = 0.8  # of the capture's frames, per sensor


@dataclass
class HeldCapture:
    """Frames recorded while a sensor (or every sensor) is held still in a known orientation."""

    frames: Sequence[Frame]
    r_ms: np.ndarray  # (3, 3) the known sensor orientation in M
    slot: int | None = ROOT_SENSOR  # the held sensor; None: every sensor held (one R_MI each)


@dataclass
class Calibration:
    """Per-slot R_MI, R_SB and acceleration offset; `apply` turns a raw Frame into a CalibratedFrame."""

    r_mi: np.ndarray  # (6, 3, 3)
    r_sb: np.ndarray  # (6, 3, 3)
    acc_offset: np.ndarray  # (6, 3) m/s² in M
    sensor_ids: list[str | None] = field(default_factory=lambda: [None] * NUM_SENSORS)
    method: str = "gravity_heading"
    created: str = ""
    quality: dict[str, Any] = field(default_factory=dict)
    source: str = ""
    apply_acc_offset: bool = True

    def __post_init__(self) -> None:
        self.r_mi = np.asarray(self.r_mi, dtype=np.float64).reshape(NUM_SENSORS, 3, 3)
        self.r_sb = np.asarray(self.r_sb, dtype=np.float64).reshape(NUM_SENSORS, 3, 3)
        self.acc_offset = np.asarray(self.acc_offset, dtype=np.float64).reshape(NUM_SENSORS, 3)
        if not self.created:
            self.created = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        self._offset = self.acc_offset if self.apply_acc_offset else np.zeros_like(self.acc_offset)
        self._gravity_minus_offset = GRAVITY_M - self._offset  # every sensor reporting specific force

    # --- applying -----------------------------------------------------------------------------
    def calibrate_arrays(self, quat: np.ndarray, acc: np.ndarray, acc_world: np.ndarray,
                         acc_gravity: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Raw (…, 6, 4) quaternions R_IS and (…, 6, 3) accelerations -> R_MB (…, 6, 3, 3), a_M (…, 6, 3)."""
        r_is = quat_to_matrix(quat)
        r_ms = self.r_mi @ r_is  # sensor frame -> M: the orientation's first half and the acceleration's rotation
        ori = r_ms @ self.r_sb
        acc = np.asarray(acc, dtype=np.float64)
        acc_world = np.asarray(acc_world)
        if acc_world.any():  # world-frame accelerations (Xsens free acceleration) need R_MI only
            acc_m = np.where(acc_world[..., None], (self.r_mi @ acc[..., None])[..., 0],
                             (r_ms @ acc[..., None])[..., 0])
        else:
            acc_m = (r_ms @ acc[..., None])[..., 0]
        acc_gravity = np.asarray(acc_gravity)
        if acc_gravity.all():
            return ori, acc_m + self._gravity_minus_offset
        return ori, acc_m + np.where(acc_gravity[..., None], GRAVITY_M, 0.0) - self._offset

    def apply(self, frame: Frame) -> CalibratedFrame:
        ori, acc = self.calibrate_arrays(frame.quat, frame.acc, frame.acc_world, frame.acc_gravity)
        return CalibratedFrame(index=frame.index, time=frame.time, ori=ori, acc=acc, stale=frame.stale,
                               arrival=frame.arrival)

    def check_sensor_ids(self, live_ids: Sequence[str | None], source: str = "calibration") -> None:
        """Refuse a calibration made for other sensors than the ones now feeding each slot."""
        for slot, (cal_id, live_id) in enumerate(zip(self.sensor_ids, live_ids, strict=True)):
            if cal_id is not None and live_id is not None and cal_id != live_id:
                raise ContractError(f"{source}: slot {slot} ({SENSOR_SITES[slot]}) was calibrated for sensor "
                                    f"{cal_id!r} but sensor {live_id!r} is connected there; recalibrate")

    def calibrates_like(self, other: Calibration) -> bool:
        """True when `other` turns every frame into the same calibrated frame (when and where it was made aside):
        a recording's calibration record read back is this calibration, not a new one."""
        return (self.method == other.method and self.apply_acc_offset == other.apply_acc_offset
                and np.array_equal(self.r_mi, other.r_mi) and np.array_equal(self.r_sb, other.r_sb)
                and np.array_equal(self.acc_offset, other.acc_offset))

    def summary(self) -> dict[str, Any]:
        return {"method": self.method, "created": self.created, "source": self.source,
                "sensor_ids": list(self.sensor_ids), "apply_acc_offset": self.apply_acc_offset}

    # --- files --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "version": VERSION,
            "created": self.created,
            "method": self.method,
            "source": self.source,
            "apply_acc_offset": self.apply_acc_offset,
            "quality": self.quality,
            "sensors": [
                {
                    "slot": slot,
                    "site": SENSOR_SITES[slot],
                    "sensor_id": self.sensor_ids[slot],
                    "r_mi": self.r_mi[slot].tolist(),
                    "r_sb": self.r_sb[slot].tolist(),
                    "acc_offset": self.acc_offset[slot].tolist(),
                }
                for slot in range(NUM_SENSORS)
            ],
        }

    def save(self, path: str | Path) -> None:
        """Write the JSON atomically (prosip.outputs: a crash or a full disk never leaves half a calibration)."""
        write_text(path, json.dumps(self.to_dict(), indent=2) + "\n", "a calibration")

    @classmethod
    def from_dict(cls, data: Any, source: str = "calibration") -> Calibration:
        def bad(field_name: str, problem: str) -> InputFileError:
            return InputFileError(source, f"field {field_name}: {problem}")

        if not isinstance(data, dict):
            raise InputFileError(source, "not a JSON object")
        if data.get("format") != FORMAT:
            raise bad("format", f"expected {FORMAT!r}, got {data.get('format')!r}")
        if data.get("version") != VERSION:
            raise bad("version", f"{data.get('version')!r} is not supported (expected {VERSION})")
        method = data.get("method")
        if method not in METHODS:
            raise bad("method", f"{method!r} is unknown (expected one of {', '.join(METHODS)})")
        sensors = data.get("sensors")
        if not isinstance(sensors, list) or len(sensors) != NUM_SENSORS:
            raise bad("sensors", f"expected a list of {NUM_SENSORS} entries")
        r_mi = np.zeros((NUM_SENSORS, 3, 3))
        r_sb = np.zeros((NUM_SENSORS, 3, 3))
        offset = np.zeros((NUM_SENSORS, 3))
        ids: list[str | None] = [None] * NUM_SENSORS
        seen: set[int] = set()
        for i, entry in enumerate(sensors):
            where = f"sensors[{i}]"
            if not isinstance(entry, dict):
                raise bad(where, "not an object")
            slot = entry.get("slot")
            if not isinstance(slot, int) or isinstance(slot, bool) or not 0 <= slot < NUM_SENSORS or slot in seen:
                raise bad(f"{where}.slot", f"{slot!r} is not a distinct slot 0..5")
            seen.add(slot)
            if entry.get("site") != SENSOR_SITES[slot]:
                raise bad(f"{where}.site", f"{entry.get('site')!r} does not match slot {slot} ({SENSOR_SITES[slot]})")
            sid = entry.get("sensor_id")
            if sid is not None and not isinstance(sid, str):
                raise bad(f"{where}.sensor_id", "must be a string or null")
            ids[slot] = sid
            for name, out in (("r_mi", r_mi), ("r_sb", r_sb)):
                out[slot] = _rotation(entry.get(name), lambda p, n=f"{where}.{name}": bad(n, p))
            vec = _numbers(entry.get("acc_offset"), (3,))
            if vec is None or not np.all(np.isfinite(vec)):
                raise bad(f"{where}.acc_offset", "expected three finite numbers")
            if np.abs(vec).max() > MAX_ACC_OFFSET:
                raise bad(f"{where}.acc_offset", f"{np.abs(vec).max():.3g} m/s² is beyond ±{MAX_ACC_OFFSET:g} m/s²")
            offset[slot] = vec
        apply_offset = data.get("apply_acc_offset", True)
        if not isinstance(apply_offset, bool):
            raise bad("apply_acc_offset", "must be true or false")
        quality = data.get("quality")
        if quality is not None and not isinstance(quality, dict):
            raise bad("quality", f"expected an object, got {type(quality).__name__}")
        for name in ("created", "source"):
            if data.get(name) is not None and not isinstance(data.get(name), str):
                raise bad(name, "must be a string")
        return cls(r_mi=r_mi, r_sb=r_sb, acc_offset=offset, sensor_ids=ids, method=method,
                   created=str(data.get("created", "")), quality=dict(data.get("quality") or {}),
                   source=str(data.get("source", "")), apply_acc_offset=apply_offset)

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        path = Path(path)
        try:
            with path.open("rb") as f:
                raw = f.read(MAX_CALIBRATION_BYTES + 1)
            if len(raw) > MAX_CALIBRATION_BYTES:
                raise InputFileError(path, f"larger than {MAX_CALIBRATION_BYTES} bytes; not a calibration file")
            text = raw.decode("utf-8")
        except FileNotFoundError:
            raise InputFileError(path, "calibration file not found") from None
        except (OSError, UnicodeDecodeError) as exc:
            raise InputFileError(path, f"cannot read calibration ({exc.__class__.__name__})") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as exc:
            raise InputFileError(path, f"not valid JSON (line {exc.lineno}: {exc.msg})") from None
        except RecursionError:
            raise InputFileError(path, "not a calibration (JSON nested too deeply)") from None
        return cls.from_dict(data, source=str(path))


def _numbers(value: Any, shape: tuple[int, ...]) -> np.ndarray | None:
    """JSON numbers (not strings, not booleans) nested as `shape`, as float64; None when they are not."""
    def ok(v: Any, dims: tuple[int, ...]) -> bool:
        if not dims:
            return isinstance(v, (int, float)) and not isinstance(v, bool)
        return isinstance(v, list) and len(v) == dims[0] and all(ok(x, dims[1:]) for x in v)

    if not ok(value, shape):
        return None
    try:
        return np.asarray(value, dtype=np.float64)
    except OverflowError:  # an integer beyond float64
        return None


def _rotation(value: Any, bad) -> np.ndarray:
    m = _numbers(value, (3, 3))
    if m is None:
        raise bad("expected a 3x3 matrix of numbers")
    if not np.all(np.isfinite(m)):
        raise bad("expected a 3x3 matrix of finite numbers")
    if np.abs(m @ m.T - np.eye(3)).max() > 1e-4 or np.linalg.det(m) < 0:
        raise bad(f"not a rotation matrix (det {np.linalg.det(m):+.3f})")
    return m


# --- capture statistics ---------------------------------------------------------------------------
@dataclass
class _SlotStats:
    r_is: np.ndarray  # (3, 3) mean orientation
    acc: np.ndarray  # (3,) mean raw acceleration, as reported
    force_i: np.ndarray  # (3,) mean acceleration rotated into I
    spread_deg: float
    acc_std: float
    fresh: int
    acc_world: bool
    acc_gravity: bool


def _stack(frames: Sequence[Frame]) -> dict[str, np.ndarray]:
    return {
        "quat": np.stack([f.quat for f in frames]),
        "acc": np.stack([f.acc for f in frames]),
        "stale": np.stack([f.stale for f in frames]),
        "acc_world": np.stack([f.acc_world for f in frames]),
        "acc_gravity": np.stack([f.acc_gravity for f in frames]),
    }


def _slot_stats(data: dict[str, np.ndarray], slot: int) -> _SlotStats | None:
    fresh = ~data["stale"][:, slot]
    if not np.any(fresh):
        return None
    r_is = quat_to_matrix(data["quat"][fresh, slot])  # (n, 3, 3)
    mean_r = project_to_so3(r_is.mean(axis=0))  # chordal L2 mean
    spread = float(np.degrees(geodesic_angle(mean_r[None], r_is).max()))
    acc = data["acc"][fresh, slot]
    world = bool(data["acc_world"][fresh, slot][-1])
    acc_i = acc if world else np.einsum("nij,nj->ni", r_is, acc)
    acc_std = float(np.sqrt(np.mean(np.sum((acc_i - acc_i.mean(axis=0)) ** 2, axis=-1))))
    return _SlotStats(r_is=mean_r, acc=acc.mean(axis=0), force_i=acc_i.mean(axis=0), spread_deg=spread,
                      acc_std=acc_std, fresh=int(fresh.sum()), acc_world=world,
                      acc_gravity=bool(data["acc_gravity"][fresh, slot][-1]))


def _checked_stats(frames: Sequence[Frame], limits: CaptureLimits, what: str,
                   slots: Sequence[int] = tuple(range(NUM_SENSORS))) -> dict[int, _SlotStats]:
    """Per-slot means of a still capture, refusing missing, moving or implausible sensors."""
    if len(frames) < limits.min_frames:
        raise CalibrationError(f"{what}: only {len(frames)} frames captured, need at least {limits.min_frames}")
    data = _stack(frames)
    stats: dict[int, _SlotStats] = {}
    for slot in slots:
        site = f"{SENSOR_SITES[slot]} (slot {slot})"
        st = _slot_stats(data, slot)
        if st is None or st.fresh < limits.min_fresh_fraction * len(frames):
            got = 0 if st is None else st.fresh
            raise CalibrationError(f"{what}: no data from the {site} sensor ({got} of {len(frames)} frames); "
                                   "check that it is on, paired and mapped to that site")
        if st.spread_deg > limits.max_rotation_spread_deg:
            raise CalibrationError(f"{what}: the {site} sensor moved ({st.spread_deg:.1f}° > "
                                   f"{limits.max_rotation_spread_deg:.1f}°); stand still and try again")
        if st.acc_std > limits.max_acc_std:
            raise CalibrationError(f"{what}: the {site} sensor was not still (acceleration varies by "
                                   f"{st.acc_std:.2f} m/s² > {limits.max_acc_std:.2f}); stand still and try again")
        magnitude = float(np.linalg.norm(st.force_i))
        if st.acc_gravity and abs(magnitude - GRAVITY) > limits.gravity_tolerance:
            raise CalibrationError(f"{what}: the {site} sensor measures gravity as {magnitude:.2f} m/s² "
                                   f"(expected {GRAVITY:.2f} ± {limits.gravity_tolerance:.1f}); check its units "
                                   "and acceleration sign")
        if not st.acc_gravity and magnitude > limits.max_free_acc:
            raise CalibrationError(f"{what}: the {site} sensor reports {magnitude:.2f} m/s² of free "
                                   "acceleration while still; check that its gravity flag is right")
        stats[slot] = st
    return stats


def _gravity_heading_r_mi(pelvis: _SlotStats, heading_axis: np.ndarray, max_tilt_deg: float = 70.0,
                          slot: int | None = None) -> np.ndarray:
    """R_MI from one sensor (the pelvis, or `slot` for per_sensor_heading): up = measured specific force,
    forward = its heading axis, levelled."""
    if slot is None and not pelvis.acc_gravity:
        raise CalibrationError("gravity_heading calibration: the pelvis sensor reports free acceleration "
                               "(no gravity to find 'up' from); use the held method")
    # free acceleration: gravity is along the +z of the sensor's (z-up) world frame
    up = pelvis.force_i / np.linalg.norm(pelvis.force_i) if pelvis.acc_gravity else np.array([0.0, 0.0, 1.0])
    forward = pelvis.r_is @ (np.asarray(heading_axis, dtype=np.float64) / np.linalg.norm(heading_axis))
    tilt = math.degrees(math.acos(min(1.0, abs(float(forward @ up)))))
    if 90.0 - tilt > max_tilt_deg:
        if slot is not None:
            axis = ",".join(f"{v:g}" for v in np.round(heading_axis, 3))
            raise CalibrationError(f"per_sensor_heading calibration: the {SENSOR_SITES[slot]} sensor's heading "
                                   f"axis ({axis}) points {90 - tilt:.0f}° away from horizontal in the T-pose, so "
                                   "its heading cannot be found; give the axis of that sensor that points forward "
                                   f"(prosip-calibrate --sensor-axis {SENSOR_SITES[slot]}=AXIS)")
        raise CalibrationError(f"gravity_heading calibration: the pelvis heading axis points {90 - tilt:.0f}° "
                               "away from horizontal; set heading_axis to the sensor axis that points forward")
    forward = forward - (forward @ up) * up
    forward /= np.linalg.norm(forward)
    left = np.cross(up, forward)
    return np.stack([left, up, forward])  # rows: M's axes expressed in I


def calibrate_tpose(tpose: Sequence[Frame], method: str = "gravity_heading",
                    heading_axis: np.ndarray | str = "+z", held: HeldCapture | None = None,
                    limits: CaptureLimits | None = None, sensor_ids: Sequence[str | None] | None = None,
                    source: str = "", apply_acc_offset: bool = True,
                    sensor_axes: Mapping[int, np.ndarray | str] | None = None) -> Calibration:
    """Compute a Calibration from a still T-pose capture (and, for `held`, the held-sensor capture).

    `sensor_axes` (per_sensor_heading): slot -> that sensor's forward axis, overriding `heading_axis`.
    """
    limits = limits or CaptureLimits()
    if method not in METHODS:
        raise CalibrationError(f"unknown calibration method {method!r} (expected one of {', '.join(METHODS)})")
    stats = _checked_stats(tpose, limits, "T-pose capture")
    axis = parse_axis(heading_axis) if isinstance(heading_axis, str) else np.asarray(heading_axis, float)
    if method == "gravity_heading":
        r_mi = np.broadcast_to(_gravity_heading_r_mi(stats[ROOT_SENSOR], axis), (NUM_SENSORS, 3, 3)).copy()
    elif method == "per_sensor_heading":
        axes = {s: parse_axis(a) if isinstance(a, str) else np.asarray(a, float)
                for s, a in (sensor_axes or {}).items()}
        r_mi = np.stack([_gravity_heading_r_mi(stats[s], axes.get(s, axis), slot=s) for s in range(NUM_SENSORS)])
    else:
        if held is None:
            raise CalibrationError("held calibration: no held-sensor capture was given")
        held_slots = tuple(range(NUM_SENSORS)) if held.slot is None else (held.slot,)
        held_stats = _checked_stats(held.frames, limits, "held-sensor capture", held_slots)
        r_ms = np.asarray(held.r_ms, dtype=np.float64)
        if held.slot is None:
            r_mi = np.stack([r_ms @ held_stats[s].r_is.T for s in range(NUM_SENSORS)])
        else:
            r_mi = np.broadcast_to(r_ms @ held_stats[held.slot].r_is.T, (NUM_SENSORS, 3, 3)).copy()
    r_mi = project_to_so3(r_mi)
    r_sb = np.stack([(r_mi[s] @ stats[s].r_is).T for s in range(NUM_SENSORS)])
    ids = list(sensor_ids) if sensor_ids is not None else [None] * NUM_SENSORS
    # Offsets: the mean free acceleration in M that remains during the T-pose (TransPose's offset).
    no_offset = Calibration(r_mi=r_mi, r_sb=r_sb, acc_offset=np.zeros((NUM_SENSORS, 3)), apply_acc_offset=False)
    data = _stack(tpose)
    fresh = ~data["stale"]
    _, acc_m = no_offset.calibrate_arrays(data["quat"], data["acc"], data["acc_world"], data["acc_gravity"])
    offset = np.stack([acc_m[fresh[:, s], s].mean(axis=0) for s in range(NUM_SENSORS)])
    quality = {
        "frames": len(tpose),
        "rotation_spread_deg": [round(stats[s].spread_deg, 3) for s in range(NUM_SENSORS)],
        "acc_std": [round(stats[s].acc_std, 4) for s in range(NUM_SENSORS)],
        "gravity_magnitude": [round(float(np.linalg.norm(stats[s].force_i)), 4) for s in range(NUM_SENSORS)],
        "acc_offset_norm": [round(float(np.linalg.norm(offset[s])), 4) for s in range(NUM_SENSORS)],
    }
    return Calibration(r_mi=r_mi, r_sb=r_sb, acc_offset=offset, sensor_ids=ids, method=method, quality=quality,
                       source=source, apply_acc_offset=apply_acc_offset)


def resolve_method(method: str, independent: Sequence[str] = (), held_all: bool = False) -> str:
    """The method to use with these devices ('auto' picks one); refuse one that cannot calibrate them.

    `independent` names the devices whose sensors each have their own world heading (6-axis trackers):
    methods that take one R_MI for every sensor (gravity_heading, held with one sensor) would leave
    every other tracker turned by an unknown angle, so they are refused with a one-line reason.
    """
    if method == "auto":
        return "per_sensor_heading" if independent else "gravity_heading"
    if method not in METHODS:
        raise CalibrationError(f"unknown calibration method {method!r} (expected auto or one of {', '.join(METHODS)})")
    shared = method == "gravity_heading" or (method == "held" and not held_all)
    if shared and independent:
        raise CalibrationError(f"these sensors cannot be calibrated with {method}: it assumes one world frame for "
                               f"all six, but every tracker of {', '.join(independent)} has its own heading; use "
                               "per_sensor_heading (the default, auto) or held with every sensor held "
                               "(--held-site all)")
    return method
