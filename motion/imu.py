"""Virtual IMUs: six calibrated orientations and free accelerations synthesised from a motion clip.

Exactly as TransPose/PIP turn AMASS into training data (conventions §6.2, §6.3): the orientation of
slot i is the global rotation of SMPL joint SENSOR_JOINTS[i]; the acceleration is the second finite
difference of the sensor's point (an SMPL vertex, or the built-in body's documented point), with the
n = 4 smoothing, in m/s², frame M, gravity-free, using the clip's own frame rate f.
"""

from __future__ import annotations

import numpy as np

from prosip.motion.body import BodyModel
from prosip.motion.sensor_noise import SensorNoise
from prosip.skeleton import SENSOR_JOINTS
from prosip.types import ImuSequence, MotionClip

ACC_SMOOTHING = 4


def finite_difference_acceleration(points: np.ndarray, fps: float, smooth: int = ACC_SMOOTHING) -> np.ndarray:
    """Positions (N, ..., 3) -> accelerations (N, ..., 3), conventions §6.3.

    a_0 = a_{N−1} = 0; a_t = (p_{t−1} − 2p_t + p_{t+1}) f² inside; then, for n ≤ t ≤ N−1−n,
    overwritten by the step-n difference (p_{t−n} − 2p_t + p_{t+n}) f² / n².
    """
    p = np.asarray(points, dtype=np.float64)
    n_frames = p.shape[0]
    acc = np.zeros_like(p)
    f2 = float(fps) ** 2
    if n_frames >= 3:
        acc[1:-1] = (p[:-2] - 2.0 * p[1:-1] + p[2:]) * f2
    n = int(smooth)
    if n > 1 and n_frames > 2 * n:
        acc[n:-n] = (p[: -2 * n] - 2.0 * p[n:-n] + p[2 * n :]) * f2 / (n * n)
    return acc


def synthesize(clip: MotionClip, body: BodyModel, noise: SensorNoise | None = None,
               rng: np.random.Generator | None = None) -> ImuSequence:
    """A motion clip -> its six virtual IMUs (exact without `noise`; seeded errors with it)."""
    local_rot = np.asarray(clip.local_rot, dtype=np.float64)
    trans = np.asarray(clip.trans, dtype=np.float64)
    glob, joints = body.forward(local_rot, trans)
    ori = glob[:, list(SENSOR_JOINTS)]
    points = body.sensor_points(local_rot, trans)
    use_noise = noise is not None and noise.enabled
    if use_noise:
        assert noise is not None
        rng = noise.rng(rng)
        # A displaced sensor moves rigidly with its bone: p + R_joint · δ.
        points = points + np.einsum("nsij,sj->nsi", ori, noise.placement_offsets(rng))
    acc = finite_difference_acceleration(points, clip.fps)
    if use_noise:
        assert noise is not None and rng is not None
        ori, acc = noise.apply(ori, acc, clip.fps, rng)
    meta = dict(clip.meta)
    meta.update(body=body.name, noise=bool(use_noise))
    return ImuSequence(
        name=clip.name,
        ori=ori,
        acc=acc,
        pose=local_rot,
        trans=trans,
        fps=float(clip.fps),
        subject=clip.subject,
        source=f"synthetic:{clip.source}" if clip.source else "synthetic",
        meta=meta,
    )
