"""A seeded error model that makes synthetic IMUs look like real, calibrated ones.

What a calibrated real sensor delivers (conventions §10.1) differs from the ideal virtual IMU by:

* the sensor sits a little away from the nominal site (placement error, moves with the bone);
* the calibration pose is never exactly the SMPL zero pose and the strap turns a little on the limb
  (a constant mounting rotation E in the bone frame);
* the fusion filter's orientation has jitter Q(t) and, without a reliable magnetometer, a heading
  drift D(t) about the vertical that grows like a random walk after the calibration;
* the accelerometer has a residual bias b and white noise n in the sensor frame, and its free
  acceleration is rotated into M with the *estimated* orientation, so orientation errors leak gravity.

With R the true bone orientation and a the true free acceleration in M (gravity g = GRAVITY_M):

    R_est = D · R · Q · E
    a_est = D · R · Q · Rᵀ · (a − g) + g + R_est · (b + n)

Each parameter is documented below with the datasheet figure it comes from. Zero parameters (or
``SensorNoise.off()``) reproduce the exact virtual IMU.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from prosip.rotations import axis_angle_to_matrix, rot_y
from prosip.skeleton import GRAVITY_M, NUM_SENSORS


@dataclass(frozen=True)
class SensorNoise:
    """Parameters of the error model (standard deviations, per axis unless noted).

    acc_white_std: 0.06 m/s². MPU-6050 datasheet (PS-MPU-6000A-00 rev 3.4, §6.2): accelerometer noise
        power spectral density 400 µg/√Hz; over its widest 260 Hz low-pass bandwidth that is
        400e-6 · 9.81 · √260 ≈ 0.063 m/s² RMS. Better sensors are quieter (Xsens MTi-1: 120 µg/√Hz), so
        this is the cheap-sensor end; against ±30 m/s² of motion it hardly matters either way.
    acc_bias_std: 0.15 m/s² (≈ 15 mg). The same datasheet gives an initial zero-g tolerance of ±50 mg
        (x, y) and ±80 mg (z) and ±35/±60 mg over 0–70 °C; an at-rest offset calibration and the T-pose
        offset subtraction (TransPose, conventions §10.3) remove most of it, leaving tens of mg.
    ori_white_deg: 0.3°. Frame-to-frame jitter of the fusion output; Xsens MTi/MTx user manual:
        repeatability 0.2°, angular resolution 0.05°.
    heading_drift_deg_per_sqrt_s: 0.3°/√s random walk about the vertical (≈ 5° after 5 min). PIP's
        demo needed an Xsens DOT heading reset about every 5 min (conventions §10.3); 6-axis fusion
        (no magnetometer) drifts in heading only, since gravity holds roll and pitch. For scale, the Xsens
        MTi/MTx manual states static accuracy 0.5° roll/pitch and 1.0° heading (homogeneous magnetic
        field) and 2° RMS dynamic accuracy for a magnetometer-aided unit.
    mount_rot_deg: 3°. Constant per-sensor rotation between the calibrated and the true bone frame:
        the user's T-pose differs from the SMPL zero pose by a few degrees per limb, and straps turn.
        This is the largest term: 3° per axis is ≈ 5° in total, more than a good fusion filter's 2° RMS,
        because calibration-pose and strap errors, not the filter, dominate on a body.
    placement_std_m: 0.02 m. Constant offset of the sensor from the nominal site, in the bone frame
        (straps are placed by hand; a forearm strap moves by a couple of centimetres).
    seed: default seed when no generator is passed to ``prosip.motion.imu.synthesize``.

    With all defaults, on three CMU trials × 5 seeds (built-in body): orientation error 5.1° RMS
    (95th percentile 8.6°), acceleration error 0.55 m/s² mean, 1.4 m/s² 95th percentile (docs/DATA.md).
    """

    acc_white_std: float = 0.06
    acc_bias_std: float = 0.15
    ori_white_deg: float = 0.3
    heading_drift_deg_per_sqrt_s: float = 0.3
    mount_rot_deg: float = 3.0
    placement_std_m: float = 0.02
    seed: int | None = None

    @classmethod
    def off(cls) -> SensorNoise:
        """All errors zero: the exact virtual IMU."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def enabled(self) -> bool:
        return any(getattr(self, f.name) for f in fields(self) if f.name != "seed")

    def rng(self, rng: np.random.Generator | None = None) -> np.random.Generator:
        return rng if rng is not None else np.random.default_rng(self.seed)

    def placement_offsets(self, rng: np.random.Generator) -> np.ndarray:
        """(6, 3) constant sensor displacement in each sensor joint's bone frame, metres."""
        return rng.normal(0.0, 1.0, (NUM_SENSORS, 3)) * self.placement_std_m

    def apply(self, ori: np.ndarray, acc: np.ndarray, fps: float, rng: np.random.Generator) -> tuple[
            np.ndarray, np.ndarray]:
        """True R_MB (N, 6, 3, 3) and free acc (N, 6, 3) -> what a calibrated real IMU would report."""
        ori = np.asarray(ori, dtype=np.float64)
        acc = np.asarray(acc, dtype=np.float64)
        n = ori.shape[0]
        deg = np.pi / 180.0
        mount = axis_angle_to_matrix(rng.normal(0.0, 1.0, (NUM_SENSORS, 3)) * self.mount_rot_deg * deg)
        bias = rng.normal(0.0, 1.0, (NUM_SENSORS, 3)) * self.acc_bias_std
        white = rng.normal(0.0, 1.0, (n, NUM_SENSORS, 3)) * self.acc_white_std
        jitter = axis_angle_to_matrix(rng.normal(0.0, 1.0, (n, NUM_SENSORS, 3)) * self.ori_white_deg * deg)
        step = self.heading_drift_deg_per_sqrt_s * deg / np.sqrt(fps)
        walk = np.cumsum(rng.normal(0.0, 1.0, (n, NUM_SENSORS)) * step, axis=0)
        walk -= walk[:1]  # zero right after calibration (frame 0)
        drift = rot_y(walk)

        tilted = drift @ ori @ jitter  # D R Q
        ori_est = tilted @ mount  # D R Q E
        specific = acc - GRAVITY_M  # a − g in M
        rotated = np.einsum("nsij,nskj,nsk->nsi", tilted, ori, specific)  # D R Q Rᵀ (a − g)
        acc_est = rotated + GRAVITY_M + np.einsum("nsij,nsj->nsi", ori_est, bias[None] + white)
        return ori_est, acc_est
