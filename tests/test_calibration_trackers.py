"""per_sensor_heading: trackers whose world frames each have their own heading (SlimeVR's 6-axis trackers)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from prosip.calibration.tpose import CalibrationError, calibrate_tpose, resolve_method
from prosip.daemon.assembler import FrameAssembler
from prosip.rotations import geodesic_angle, matrix_to_quat, rot_x, rot_y, rot_z
from prosip.skeleton import GRAVITY_M, NUM_SENSORS
from prosip.tools.slimevr_sim import world_to_model
from prosip.types import Sample

G = float(np.linalg.norm(GRAVITY_M))
UP_I = np.array([0.0, 0.0, 1.0])


class Trackers:
    """Six trackers: each its own world heading; face (+z) forward in the T-pose, rolled and tilted."""

    def __init__(self, seed: int, free_acceleration: bool = False) -> None:
        rng = np.random.default_rng(seed)
        self.rng = rng
        self.headings = rng.uniform(-math.pi, math.pi, NUM_SENSORS)
        self.r_bs = np.stack([rot_x(rng.uniform(-0.3, 0.3)) @ rot_z(rng.uniform(-math.pi, math.pi))
                              for _ in range(NUM_SENSORS)])
        self.free_acceleration = free_acceleration

    def r_is(self, slot: int, r_mb: np.ndarray) -> np.ndarray:
        return world_to_model(self.headings[slot]) @ r_mb @ self.r_bs[slot]

    def samples(self, r_mb: np.ndarray, t: float) -> list[Sample]:
        out = []
        for s in range(NUM_SENSORS):
            r_is = self.r_is(s, r_mb[s])
            noise = self.rng.normal(scale=0.03, size=3)
            acc = noise if self.free_acceleration else r_is.T @ (UP_I * G) + noise
            out.append(Sample(sensor_id=f"trk:{s}", site=s, device_time=t, host_time=t, quat=matrix_to_quat(r_is),
                              acc=acc, acc_includes_gravity=not self.free_acceleration))
        return out


def frames_of(trackers: Trackers, poses: list[np.ndarray]):
    asm = FrameAssembler()
    frames = []
    for k, r_mb in enumerate(poses):
        for sample in trackers.samples(r_mb, k / 60):
            frames += asm.add(sample)
    return frames


def tpose(trackers: Trackers, seconds: float = 1.5):
    return frames_of(trackers, [np.broadcast_to(np.eye(3), (NUM_SENSORS, 3, 3))] * int(seconds * 60))


def moved_pose() -> np.ndarray:
    """Turn left 40°, left arm down 50°, right leg forward 30°, head nod."""
    turn = rot_y(math.radians(40))
    return np.stack([turn @ rot_z(math.radians(-50)), turn, turn @ rot_x(math.radians(-30)), turn,
                     turn @ rot_x(math.radians(15)), turn])


@pytest.mark.parametrize(("seed", "free"), [(0, False), (1, False), (2, True)])
def test_each_tracker_heading_is_solved_from_the_t_pose(seed: int, free: bool) -> None:
    trackers = Trackers(seed, free_acceleration=free)
    cal = calibrate_tpose(tpose(trackers), method="per_sensor_heading", heading_axis="+z")
    assert cal.method == "per_sensor_heading"
    truth_mi = np.stack([world_to_model(h).T for h in trackers.headings])
    assert np.degrees(geodesic_angle(cal.r_mi, truth_mi)).max() < 0.5
    assert np.degrees(geodesic_angle(cal.r_sb, np.transpose(trackers.r_bs, (0, 2, 1)))).max() < 0.5
    # a pose after the T-pose: every bone's orientation in M is recovered, heading included
    pose = moved_pose()
    quat = np.stack([matrix_to_quat(trackers.r_is(s, pose[s])) for s in range(NUM_SENSORS)])
    ori, _ = cal.calibrate_arrays(quat, np.zeros((NUM_SENSORS, 3)), np.zeros(NUM_SENSORS, bool),
                                  np.zeros(NUM_SENSORS, bool))
    assert np.degrees(geodesic_angle(ori, pose)).max() < 0.5
    if not free:
        # one shared world frame (gravity_heading) turns every other tracker's bone by its heading difference
        shared = calibrate_tpose(tpose(trackers), method="gravity_heading", heading_axis="+z")
        wrong, _ = shared.calibrate_arrays(quat, np.zeros((NUM_SENSORS, 3)), np.zeros(NUM_SENSORS, bool),
                                           np.zeros(NUM_SENSORS, bool))
        assert np.degrees(geodesic_angle(wrong, pose))[:5].max() > 10


def test_per_site_axes_and_a_vertical_axis_is_refused_naming_the_site() -> None:
    trackers = Trackers(4)
    trackers.r_bs[0] = rot_x(-math.pi / 2) @ rot_z(0.7)  # left forearm tracker: face up in the T-pose
    with pytest.raises(CalibrationError) as err:
        calibrate_tpose(tpose(trackers), method="per_sensor_heading")
    assert "left_forearm" in str(err.value) and "--sensor-axis left_forearm=" in str(err.value)
    forward_in_s = trackers.r_bs[0].T @ np.array([0.0, 0.0, 1.0])  # the sensor axis that points forward
    cal = calibrate_tpose(tpose(trackers), method="per_sensor_heading", sensor_axes={0: forward_in_s})
    assert np.degrees(geodesic_angle(cal.r_sb[0], trackers.r_bs[0].T)) < 0.5


def test_method_choice_for_trackers_with_their_own_headings() -> None:
    assert resolve_method("auto", ["slimevr-udp:6969"]) == "per_sensor_heading"
    assert resolve_method("auto", []) == "gravity_heading"
    assert resolve_method("held", ["slimevr-udp"], held_all=True) == "held"
    for method, kw in (("gravity_heading", {}), ("held", {"held_all": False})):
        with pytest.raises(CalibrationError) as err:
            resolve_method(method, ["slimevr-udp:6969"], **kw)
        assert f"cannot be calibrated with {method}" in str(err.value) and "slimevr-udp:6969" in str(err.value)
    with pytest.raises(CalibrationError, match="unknown calibration method"):
        resolve_method("magic")
