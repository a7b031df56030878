"""A deterministic synthetic six-IMU device: raw sensor readings computed from a known motion.

The truth is calibrated bone orientations R_MB and free accelerations a_M (frame M) per slot, from a
motion clip through the numpy IMU synthesis (prosip.motion), or from a built-in analytic motion when
no clip or synthesis is available. The stream starts with a still T-pose (every R_MB = I) so that
T-pose calibration works, blends into the motion, then loops the motion.

Raw readings invert the calibration model of conventions §10.1 with seeded unknowns:
mounting rotations R_SB per sensor and a z-up world frame I with a random heading (R_MI)::

    R_IS = R_MIᵀ R_MB R_SBᵀ            f_S = R_ISᵀ R_MIᵀ (a_M − g_M)       (specific force, m/s²)

`MockDevice.truth` exposes R_SB, R_MI and the truth so tests can check a calibration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from prosip.drivers.base import Device, EndOfStream
from prosip.errors import InputFileError
from prosip.rotations import (
    matrix_to_axis_angle,
    matrix_to_quat,
    quat_to_matrix,
    random_rotations,
    rot_x,
    rot_y,
    rot_z,
    slerp,
)
from prosip.skeleton import FPS, GRAVITY_M, NUM_SENSORS
from prosip.types import AccFrame, MotionClip, Sample

#: Bundled motion (SMPL-24 local rotations as quaternions), see prosip/assets/README.md.
BUNDLED_CLIP = "mock_clip.npz"
#: The CMU trial it is converted from (subject 03, "walk on uneven terrain") and how much of it.
BUNDLED_TRIAL = "03/03_03.amc"
BUNDLED_SECONDS = 16.0

#: z-up ENU world (x east, y north, z up) expressed in M (y up): east -> +x, north -> -z, up -> +y.
_ENU_IN_M = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass
class MockTruth:
    """What the mock's raw readings were made from.

    Rows of `ori`/`acc` are the frames of one pass: `tpose_frames` still T-pose frames, the blend into
    the motion, then the motion up to `len(ori)`; after the last row the stream continues at `loop_start`.
    """

    ori: np.ndarray  # (N, 6, 3, 3) R_MB
    acc: np.ndarray  # (N, 6, 3) free acceleration in M, m/s²
    R_SB: np.ndarray  # (6, 3, 3) sensor -> bone mounting rotations
    R_MI: np.ndarray  # (3, 3) sensor world frame I -> M
    tpose_frames: int
    loop_start: int
    fps: float
    source: str  # "clip:<name>" or "analytic"
    clip: MotionClip | None = None

    def row(self, frame: int, loop: bool = True) -> int:
        """Row of `ori`/`acc` that stream frame `frame` shows (or -1 past the end without looping)."""
        n = len(self.ori)
        if frame < n:
            return frame
        if not loop:
            return -1
        return self.loop_start + (frame - self.loop_start) % (n - self.loop_start)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _second_difference(p: np.ndarray, fps: float) -> np.ndarray:
    """Acceleration from positions (N+2, ...) sampled with one extra frame on each side -> (N, ...)."""
    return (p[2:] - 2.0 * p[1:-1] + p[:-2]) * fps * fps


def analytic_truth(fps: float, tpose_seconds: float, blend_seconds: float = 1.0, period: float = 8.0):
    """A periodic walking-like motion without a body model: limb swings, head turns, pelvis sway.

    Returns (ori (N,6,3,3), acc (N,6,3), tpose_frames, loop_start); the motion after the blend is
    exactly periodic, so looping is seamless.
    """
    tpose = round(tpose_seconds * fps)
    blend = round(blend_seconds * fps)
    loop_len = round(period * fps)
    n = tpose + blend + loop_len
    t = (np.arange(-1, n + 1) - tpose) / fps  # one extra frame each side for the second difference
    env = _smoothstep(t / blend_seconds)[:, None]  # 0 during the T-pose, 1 after the blend
    w = 2.0 * np.pi / period
    step = 8 * w  # one stride per second
    yaw = env[:, 0] * 0.35 * np.sin(w * t)
    swing = env[:, 0] * np.sin(step * t)
    # slot angles (radians) about the listed bone axes: arms (x), legs (x), head (y then x), pelvis (z)
    local = np.stack(
        [
            rot_x(-0.6 * swing) @ rot_z(env[:, 0] * 0.9),  # left forearm: arm lowered, swinging
            rot_x(0.6 * swing) @ rot_z(-env[:, 0] * 0.9),  # right forearm
            rot_x(0.5 * swing + env[:, 0] * 0.2 * (1 + np.sin(step * t + 1.0))),  # left lower leg
            rot_x(-0.5 * swing + env[:, 0] * 0.2 * (1 + np.sin(step * t + 1.0 + np.pi))),  # right lower leg
            rot_y(env[:, 0] * 0.4 * np.sin(2 * w * t)) @ rot_x(env[:, 0] * 0.15 * np.sin(3 * w * t)),  # head
            rot_z(env[:, 0] * 0.08 * np.sin(step * t)),  # pelvis roll
        ],
        axis=1,
    )
    ori = rot_y(yaw)[:, None] @ local
    pelvis = env * np.stack([0.04 * np.sin(step * t / 2), 0.03 * np.sin(step * t), 0.25 * np.sin(w * t)], axis=-1)
    lever = np.array([[0, -0.25, 0], [0, -0.25, 0], [0, -0.3, 0], [0, -0.3, 0], [0, 0.1, 0.05], [0, 0, -0.1]])
    base = np.array([[0.7, 0.3, 0], [-0.7, 0.3, 0], [0.1, -0.6, 0], [-0.1, -0.6, 0], [0, 0.6, 0], [0, 0, 0]])
    pos = pelvis[:, None] + (rot_y(yaw)[:, None] @ base[None, :, :, None])[..., 0] + (ori @ lever[:, :, None])[..., 0]
    acc = _second_difference(pos, fps)
    return ori[1:-1], acc, tpose, tpose + blend


def load_bundled_clip() -> MotionClip:
    """The small bundled motion (prosip/assets/mock_clip.npz: SMPL-24 local quaternions, float32)."""
    path = resources.files("prosip") / "assets" / BUNDLED_CLIP
    if not path.is_file():
        raise FileNotFoundError(f"bundled clip {BUNDLED_CLIP} is not installed")
    with resources.as_file(path) as p:
        return load_clip_npz(p)


def load_clip_npz(path: str | Path) -> MotionClip:
    """Read the compact clip format written by `save_clip_npz`."""
    from prosip.npz_limits import check_npz

    check_npz(path, "prosip clip npz")
    try:
        with np.load(path, allow_pickle=False) as z:
            quat = z["local_quat"].astype(np.float64)
            return MotionClip(
                name=str(z["name"]),
                local_rot=quat_to_matrix(quat),
                trans=z["trans"].astype(np.float64),
                fps=float(z["fps"]),
                subject=str(z["subject"]) if "subject" in z else "",
                source=str(z["source"]) if "source" in z else "npz",
            )
    except (OSError, KeyError, ValueError) as exc:
        raise InputFileError(path, f"not a prosip clip npz ({exc})") from None


def save_clip_npz(clip: MotionClip, path: str | Path) -> None:
    """Store a clip compactly: local rotations as float32 quaternions (N, 24, 4), translation float32."""
    np.savez_compressed(
        path,
        local_quat=matrix_to_quat(clip.local_rot).astype(np.float32),
        trans=np.asarray(clip.trans, dtype=np.float32),
        fps=np.float64(clip.fps),
        name=np.str_(clip.name),
        subject=np.str_(clip.subject),
        source=np.str_(clip.source),
    )


def build_bundled_clip(cmu_dir: str | Path, out: str | Path) -> MotionClip:
    """Regenerate prosip/assets/mock_clip.npz from the shared CMU data (B1's importer, 60 Hz SMPL-24)."""
    from prosip.motion.load import load_motion

    clip = load_motion(Path(cmu_dir) / BUNDLED_TRIAL)
    n = round(BUNDLED_SECONDS * clip.fps)
    clip = MotionClip(
        name=f"cmu_{Path(BUNDLED_TRIAL).stem}", local_rot=clip.local_rot[:n], trans=clip.trans[:n], fps=clip.fps,
        subject=clip.subject, source=f"cmu:{BUNDLED_TRIAL}",
    )  # fmt: skip
    save_clip_npz(clip, out)
    return clip


def _hermite(p0: np.ndarray, v0: np.ndarray, p1: np.ndarray, v1: np.ndarray, n: int, fps: float) -> np.ndarray:
    """n positions strictly between p0 (velocity v0) and p1 (velocity v1), one frame apart (cubic Hermite)."""
    duration = (n + 1) / fps
    u = (np.arange(1, n + 1) / (n + 1))[:, None]
    h00, h10 = 2 * u**3 - 3 * u**2 + 1, u**3 - 2 * u**2 + u
    h01, h11 = -2 * u**3 + 3 * u**2, u**3 - u**2
    return h00 * p0 + h10 * duration * v0 + h01 * p1 + h11 * duration * v1


def loopable_stream_clip(
    clip: MotionClip, tpose_seconds: float, blend_seconds: float = 1.0, loop_seconds: float = 0.5
) -> tuple[MotionClip, int, int, int]:
    """The clip as the mock streams it: still T-pose, blend into the motion, the motion, a blend back.

    * T-pose: every local rotation I (root facing +z), pelvis at the clip's first position.
    * Blend-in: frame j mixes the T-pose with clip frame j (slerp and lerp with smoothstep weights), so
      the body speeds up smoothly instead of jumping to the clip's walking speed.
    * Blend-back: from the last frame to the loop-start frame; the pelvis keeps moving (IMUs cannot see
      absolute position, so each further pass is the same motion shifted).
    * A few frames of the next pass pad the end so accelerations at the seam are right.

    Returns (clip, tpose_frames, loop_start, frames_per_pass); rows >= frames_per_pass are padding.
    """
    fps = clip.fps
    n_still, n_blend, n_back = round(tpose_seconds * fps), round(blend_seconds * fps), round(loop_seconds * fps)
    pad = 8
    if len(clip) < n_blend + pad + 2:
        raise InputFileError(clip.name, f"clip too short for the mock ({len(clip)} frames)")
    quat = matrix_to_quat(clip.local_rot)  # (N, 24, 4)
    trans = np.asarray(clip.trans, dtype=np.float64)
    ident = np.zeros_like(quat[0])
    ident[:, 0] = 1.0
    w = _smoothstep((np.arange(n_blend) + 1) / (n_blend + 1))
    blend_q = slerp(ident[None], quat[:n_blend], w[:, None])
    blend_t = trans[0] + w[:, None] * (trans[:n_blend] - trans[0])
    body_q, body_t = quat[n_blend:], trans[n_blend:]
    # blend back to the loop-start frame (clip frame n_blend), continuing the pelvis path
    v_end = (trans[-1] - trans[-2]) * fps
    v_start = (trans[n_blend + 1] - trans[n_blend]) * fps
    target = trans[-1] + 0.5 * (v_end + v_start) * (n_back + 1) / fps
    target[1] = trans[n_blend, 1]
    shift = target - trans[n_blend]
    wb = _smoothstep((np.arange(n_back) + 1) / (n_back + 1))
    back_q = slerp(np.broadcast_to(quat[-1], (n_back, 24, 4)), quat[n_blend][None], wb[:, None])
    back_t = _hermite(trans[-1], v_end, target, v_start, n_back, fps)
    pad_q, pad_t = quat[n_blend : n_blend + pad], trans[n_blend : n_blend + pad] + shift
    all_q = np.concatenate([np.broadcast_to(ident, (n_still, 24, 4)), blend_q, body_q, back_q, pad_q])
    all_t = np.concatenate([np.broadcast_to(trans[0], (n_still, 3)), blend_t, body_t, back_t, pad_t])
    stream = MotionClip(
        name=f"{clip.name}+tpose+loop", local_rot=quat_to_matrix(all_q), trans=all_t, fps=fps,
        subject=clip.subject, source=clip.source, betas=clip.betas, meta=dict(clip.meta),
    )  # fmt: skip
    return stream, n_still, n_still + n_blend, len(all_q) - pad


def _synthesize(clip: MotionClip) -> tuple[np.ndarray, np.ndarray]:
    """R_MB and free acceleration of the six sites via the project's IMU synthesis."""
    from prosip.motion.body import builtin_body
    from prosip.motion.imu import synthesize

    seq = synthesize(clip, builtin_body())
    return np.asarray(seq.ori, dtype=np.float64), np.asarray(seq.acc, dtype=np.float64)


def clip_truth(clip: MotionClip, tpose_seconds: float, blend_seconds: float = 1.0):
    """Truth from a motion clip: (ori, acc, tpose_frames, loop_start) as `analytic_truth`."""
    stream, tpose, loop_start, n = loopable_stream_clip(clip, tpose_seconds, blend_seconds)
    ori, acc = _synthesize(stream)
    # The finite-difference smoothing reaches a few frames into the still T-pose; it must be exactly
    # still (orientations there are exactly I already).
    acc[:tpose] = 0.0
    return ori[:n], acc[:n], tpose, loop_start


class MockDevice(Device):
    """Six synthetic IMUs ("mock:0".."mock:5", sites 0..5) at `fps`, paced in real time unless fast."""

    def __init__(
        self,
        clip: MotionClip | str | Path | None = None,
        seed: int = 0,
        fast: bool = False,
        fps: float = FPS,
        tpose_seconds: float = 3.0,
        loop: bool = True,
        acc_noise: float = 0.0,
        gyro: bool = True,
        analytic: bool | None = None,
    ) -> None:
        self.name = "mock" if clip is None else f"mock:{clip if not isinstance(clip, MotionClip) else clip.name}"
        self.seed = seed
        self.fast = fast
        self.fps = float(fps)
        self.loop = loop
        self.acc_noise = acc_noise
        self.with_gyro = gyro
        self.truth = self._build_truth(clip, tpose_seconds, analytic)
        self._raw = self._raw_from_truth()
        self.frame = 0  # next stream frame to emit
        self._t0: float | None = None

    # --- truth and raw readings -------------------------------------------------------------------
    def _build_truth(self, clip, tpose_seconds: float, analytic: bool | None) -> MockTruth:
        rng = np.random.default_rng(self.seed)
        r_sb = random_rotations(NUM_SENSORS, rng)
        r_mi = rot_y(rng.uniform(-np.pi, np.pi)) @ _ENU_IN_M
        motion: MotionClip | None = None
        if analytic is not True:
            motion = self._resolve_clip(clip, required=analytic is False or clip is not None)
        if motion is not None:
            if abs(motion.fps - self.fps) > 1e-6:
                raise InputFileError(motion.name, f"clip runs at {motion.fps} fps, the mock at {self.fps}")
            ori, acc, tpose, loop_start = clip_truth(motion, tpose_seconds)
            source = f"clip:{motion.name}"
        else:
            ori, acc, tpose, loop_start = analytic_truth(self.fps, tpose_seconds)
            source = "analytic"
        return MockTruth(ori, acc, r_sb, r_mi, tpose, loop_start, self.fps, source, motion)

    @staticmethod
    def _resolve_clip(clip, required: bool) -> MotionClip | None:
        """A MotionClip from what the caller gave; None (analytic) when the default is unavailable."""
        if isinstance(clip, MotionClip):
            return clip
        try:
            if clip is not None:
                path = Path(clip)
                if path.suffix == ".npz":
                    return load_clip_npz(path)
                from prosip.motion.load import load_motion

                return load_motion(path)
            import prosip.motion.imu  # noqa: F401 - the default clip needs the synthesis too

            return load_bundled_clip()
        except (ImportError, AttributeError, FileNotFoundError):
            if required:
                raise
            return None

    def _raw_from_truth(self) -> dict[str, np.ndarray]:
        tr = self.truth
        r_is = tr.R_MI.T @ tr.ori @ np.swapaxes(tr.R_SB, -1, -2)  # (N, 6, 3, 3)
        free_minus_g = tr.acc - GRAVITY_M
        f_s = (np.swapaxes(r_is, -1, -2) @ (tr.R_MI.T @ free_minus_g[..., None]))[..., 0]
        if self.acc_noise > 0:
            f_s = f_s + np.random.default_rng(self.seed + 1).normal(0.0, self.acc_noise, f_s.shape)
        # body-frame angular velocity from each frame to the next (wrapping to loop_start at the end)
        nxt = np.concatenate([r_is[1:], r_is[tr.loop_start : tr.loop_start + 1]])
        omega = matrix_to_axis_angle(np.swapaxes(r_is, -1, -2) @ nxt) * self.fps
        return {"quat": matrix_to_quat(r_is), "acc": f_s, "gyro": omega}

    def raw_frame(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(quat (6,4) R_IS, specific force (6,3), gyro (6,3)) of stream frame `frame`; None past the end."""
        row = self.truth.row(frame, self.loop)
        if row < 0:
            return None
        return self._raw["quat"][row], self._raw["acc"][row], self._raw["gyro"][row]

    def frame_samples(self, frame: int, host_time: float) -> list[Sample]:
        raw = self.raw_frame(frame)
        if raw is None:
            raise EndOfStream(f"{self.name}: clip ended after {len(self.truth.ori)} frames")
        quat, acc, gyro = raw
        device_time = frame / self.fps
        return [
            Sample(
                sensor_id=f"mock:{slot}",
                site=slot,
                device_time=device_time,
                host_time=host_time,
                quat=quat[slot].copy(),
                acc=acc[slot].copy(),
                acc_frame=AccFrame.SENSOR,
                acc_includes_gravity=True,
                gyro=gyro[slot].copy() if self.with_gyro else None,
            )  # fmt: skip
            for slot in range(NUM_SENSORS)
        ]

    # --- Device interface -------------------------------------------------------------------------
    def open(self) -> None:
        self._t0 = time.monotonic()
        self.frame = 0

    def read(self, timeout: float) -> list[Sample]:
        if self._t0 is None:
            self.open()
        if self.fast:  # one frame per call, host times on a virtual 60 Hz clock
            samples = self.frame_samples(self.frame, self._t0 + self.frame / self.fps)
            self.frame += 1
            return samples
        now = time.monotonic()
        due = int((now - self._t0) * self.fps) + 1  # frames whose time has come
        if due <= self.frame:
            wait = self._t0 + self.frame / self.fps - now
            if wait > timeout:
                time.sleep(max(timeout, 0.0))
                return []
            time.sleep(max(wait, 0.0))
            due = self.frame + 1
        samples: list[Sample] = []
        for frame in range(self.frame, min(due, self.frame + int(self.fps))):  # at most 1 s of backlog
            try:
                samples.extend(self.frame_samples(frame, self._t0 + frame / self.fps))
            except EndOfStream:
                if samples:  # deliver what came before the end; the next read raises
                    return samples
                raise
            self.frame = frame + 1
        return samples

    def close(self) -> None:
        self._t0 = None

    def status(self) -> dict[str, Any]:
        return {"name": self.name, "frames": self.frame, "source": self.truth.source, "fast": self.fast}


def open_mock(address: str = "", **options: Any) -> MockDevice:
    """Factory for the "mock" / "mock:CLIP" device specs; options go to MockDevice."""
    return MockDevice(clip=address or None, **options)


if __name__ == "__main__":  # python -m prosip.drivers.mock CMU_DIR OUT.npz: rebuild the bundled clip
    import sys

    built = build_bundled_clip(sys.argv[1], sys.argv[2])
    print(f"{sys.argv[2]}: {built.name}, {len(built)} frames at {built.fps:g} Hz from {built.source}")
