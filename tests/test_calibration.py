"""T-pose calibration on synthetic captures with known mounting rotations, through the real assembler."""

from __future__ import annotations

import json

import numpy as np
import pytest

from prosip.calibration.tpose import (
    Calibration,
    CalibrationError,
    HeldCapture,
    calibrate_tpose,
    parse_axis,
    parse_held_orientation,
)
from prosip.daemon.assembler import FrameAssembler
from prosip.errors import ContractError, InputFileError
from prosip.rotations import axis_angle_to_matrix, geodesic_angle, matrix_to_quat, random_rotations, rot_y
from prosip.skeleton import GRAVITY_M, NUM_SENSORS, ROOT_SENSOR
from prosip.types import Sample

G = float(np.linalg.norm(GRAVITY_M))
UP_I = np.array([0.0, 0.0, 1.0])  # the sensors' world frame I is z-up (ENU-like)


def true_r_mi(heading: float) -> np.ndarray:
    """M's axes in a z-up frame I for a person facing `heading` (rad from I's x axis)."""
    forward = np.array([np.cos(heading), np.sin(heading), 0.0])
    left = np.cross(UP_I, forward)
    return np.stack([left, UP_I, forward])


class Rig:
    """Six sensors with random mountings R_SB on a body whose bone rotations R_MB we choose."""

    def __init__(self, seed: int) -> None:
        self.rng = np.random.default_rng(seed)
        self.r_sb = random_rotations(NUM_SENSORS, self.rng)
        self.r_mi = true_r_mi(self.rng.uniform(-np.pi, np.pi))

    def samples(self, r_mb: np.ndarray, t: float, sway_deg: float = 0.3, acc_noise: float = 0.05,
                gravity_scale: float = 1.0, slots=range(NUM_SENSORS)) -> list[Sample]:
        out = []
        for s in slots:
            sway = axis_angle_to_matrix(self.rng.normal(scale=np.radians(sway_deg), size=3))
            r_is = self.r_mi.T @ (sway @ r_mb[s]) @ self.r_sb[s].T
            force_s = r_is.T @ (UP_I * G * gravity_scale) + self.rng.normal(scale=acc_noise, size=3)
            out.append(Sample(sensor_id=f"syn:{s}", site=s, device_time=t, host_time=t,
                              quat=matrix_to_quat(r_is), acc=force_s))
        return out


def assemble(batches: list[list[Sample]]):
    asm = FrameAssembler()
    frames = []
    for batch in batches:
        for sample in batch:
            frames += asm.add(sample)
    return frames


def tpose_frames(rig: Rig, seconds: float = 2.0, **kw):
    eye = np.broadcast_to(np.eye(3), (NUM_SENSORS, 3, 3))
    return assemble([rig.samples(eye, k / 60, **kw) for k in range(int(seconds * 60))])


def angle_deg(a, b) -> np.ndarray:
    return np.degrees(geodesic_angle(a, b))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gravity_heading_recovers_mounting(seed):
    rig = Rig(seed)
    frames = tpose_frames(rig)
    pelvis_forward_s = rig.r_sb[ROOT_SENSOR][:, 2]  # the pelvis sensor axis that points forward
    cal = calibrate_tpose(frames, method="gravity_heading", heading_axis=pelvis_forward_s)
    assert angle_deg(cal.r_sb, rig.r_sb).max() < 0.5
    assert angle_deg(cal.r_mi, rig.r_mi).max() < 0.5
    # §10.5 check: in the T-pose every R_MB ≈ I and a_M ≈ 0; turning left 90° shows as Rot_y(+90°)
    out = cal.apply(frames[-1])
    assert angle_deg(out.ori, np.eye(3)).max() < 1.5 and np.abs(out.acc).max() < 0.3
    turned = np.broadcast_to(rot_y(np.pi / 2), (NUM_SENSORS, 3, 3))
    frame = assemble([rig.samples(turned, 0.0, sway_deg=0), rig.samples(turned, 1 / 60, sway_deg=0)])[0]
    assert angle_deg(cal.apply(frame).ori[ROOT_SENSOR], rot_y(np.pi / 2)) < 0.5


@pytest.mark.parametrize("seed", [3, 4])
def test_held_sensor_recovers_mounting(seed):
    rig = Rig(seed)
    r_ms = parse_held_orientation("left,up,forward")
    # pelvis sensor held with x left, y up, z forward: R_IS = R_MIᵀ R_MS
    held_batches = []
    for k in range(90):
        sway = axis_angle_to_matrix(rig.rng.normal(scale=np.radians(0.3), size=3))
        r_is = rig.r_mi.T @ sway @ r_ms
        held_batches.append([Sample("syn:5", ROOT_SENSOR, k / 60, k / 60, matrix_to_quat(r_is),
                                    r_is.T @ UP_I * G)])
    held = HeldCapture(frames=assemble(held_batches), r_ms=r_ms, slot=ROOT_SENSOR)
    cal = calibrate_tpose(tpose_frames(rig), method="held", held=held)
    assert angle_deg(cal.r_sb, rig.r_sb).max() < 0.5
    assert cal.method == "held"


def test_moving_capture_is_refused():
    rig = Rig(5)
    batches = []
    for k in range(120):
        r_mb = np.broadcast_to(np.eye(3), (NUM_SENSORS, 3, 3)).copy()
        r_mb[1] = axis_angle_to_matrix(np.array([0.0, 0.0, np.radians(40) * k / 120]))  # right arm lifts
        batches.append(rig.samples(r_mb, k / 60))
    with pytest.raises(CalibrationError, match="right_forearm.*moved"):
        calibrate_tpose(assemble(batches), heading_axis=rig.r_sb[ROOT_SENSOR][:, 2])


def test_incomplete_capture_is_refused():
    rig = Rig(6)
    eye = np.broadcast_to(np.eye(3), (NUM_SENSORS, 3, 3))
    frames = assemble([rig.samples(eye, k / 60, slots=[0, 1, 3, 4, 5]) for k in range(120)])
    with pytest.raises(CalibrationError, match="left_lower_leg"):
        calibrate_tpose(frames, heading_axis=rig.r_sb[ROOT_SENSOR][:, 2])


def test_bad_gravity_is_refused():
    rig = Rig(7)
    with pytest.raises(CalibrationError, match="gravity"):
        calibrate_tpose(tpose_frames(rig, gravity_scale=0.5), heading_axis="+z")


def test_too_short_capture_is_refused():
    rig = Rig(8)
    with pytest.raises(CalibrationError, match="frames"):
        calibrate_tpose(tpose_frames(rig, seconds=0.2), heading_axis="+z")


def test_json_round_trip_and_strict_loading(tmp_path):
    rig = Rig(9)
    cal = calibrate_tpose(tpose_frames(rig), heading_axis=rig.r_sb[ROOT_SENSOR][:, 2],
                          sensor_ids=[f"syn:{s}" for s in range(NUM_SENSORS)])
    path = tmp_path / "calibration.json"
    cal.save(path)
    loaded = Calibration.load(path)
    assert np.allclose(loaded.r_sb, cal.r_sb, atol=1e-9) and np.allclose(loaded.acc_offset, cal.acc_offset, atol=1e-6)
    assert loaded.sensor_ids == cal.sensor_ids and loaded.created == cal.created

    data = json.loads(path.read_text())
    data["sensors"][2]["r_sb"] = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]
    path.write_text(json.dumps(data))
    with pytest.raises(InputFileError, match=r"calibration\.json: field sensors\[2\]\.r_sb: not a rotation"):
        Calibration.load(path)
    data["version"] = 7
    path.write_text(json.dumps(data))
    with pytest.raises(InputFileError, match="field version"):
        Calibration.load(path)
    path.write_text('{"format": "prosip-calibration", ')
    with pytest.raises(InputFileError, match="not valid JSON"):
        Calibration.load(path)
    with pytest.raises(InputFileError, match="not found"):
        Calibration.load(tmp_path / "missing.json")
    with pytest.raises(ContractError, match="slot 0"):
        cal.check_sensor_ids(["other:0"] + [None] * 5, "calibration.json")


def test_axis_parsing():
    assert np.allclose(parse_axis("-x"), [-1, 0, 0], atol=1e-6)
    assert np.allclose(parse_axis("0,0,2"), [0, 0, 1], atol=1e-6)
    assert np.allclose(parse_held_orientation("left,up,forward"), np.eye(3), atol=1e-6)
    with pytest.raises(ValueError, match="right-handed"):
        parse_held_orientation("left,up,back")
