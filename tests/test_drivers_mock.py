"""The mock device: deterministic, starts in a still T-pose, raw readings invert the calibration model."""

from __future__ import annotations

import time

import numpy as np
import pytest

from prosip.drivers.base import EndOfStream, open_device
from prosip.drivers.mock import MockDevice
from prosip.rotations import geodesic_angle, quat_to_matrix
from prosip.skeleton import GRAVITY_M


def read_frames(dev: MockDevice, n: int) -> list[list]:
    dev.open()
    return [dev.read(0.1) for _ in range(n)]


def test_deterministic_for_a_seed_and_different_across_seeds() -> None:
    a = read_frames(MockDevice(seed=7, fast=True), 300)
    b = read_frames(MockDevice(seed=7, fast=True), 300)
    c = read_frames(MockDevice(seed=8, fast=True), 1)
    for fa, fb in zip(a, b, strict=True):
        for sa, sb in zip(fa, fb, strict=True):
            np.testing.assert_array_equal(sa.quat, sb.quat)
            np.testing.assert_array_equal(sa.acc, sb.acc)
            assert sa.device_time == sb.device_time
    assert not np.allclose(a[0][0].quat, c[0][0].quat, atol=1e-6)
    assert [s.sensor_id for s in a[0]] == [f"mock:{i}" for i in range(6)]
    assert [s.site for s in a[0]] == list(range(6))


def test_starts_with_still_tpose_then_moves() -> None:
    dev = MockDevice(seed=3, fast=True)
    frames = read_frames(dev, dev.truth.tpose_frames + 120)
    tpose = frames[: dev.truth.tpose_frames]
    assert dev.truth.tpose_frames >= 170  # ~3 s at 60 Hz
    q0 = np.array([s.quat for s in tpose[0]])
    for f in tpose:
        np.testing.assert_allclose([s.quat for s in f], q0, atol=1e-12)
        # still: specific force is gravity reversed, magnitude g
        np.testing.assert_allclose(np.linalg.norm([s.acc for s in f], axis=-1), 9.80665, atol=1e-9)
    np.testing.assert_allclose(dev.truth.ori[: dev.truth.tpose_frames], np.broadcast_to(np.eye(3), (180, 6, 3, 3)),
                               atol=1e-6)
    moved = np.array([s.quat for s in frames[-1]])
    assert np.max(np.degrees(geodesic_angle(quat_to_matrix(moved), quat_to_matrix(q0)))) > 5.0


def test_raw_readings_invert_the_calibration_model() -> None:
    """Calibrating with the known R_MI recovers R_SB exactly, and the model maps raw back to truth."""
    dev = MockDevice(seed=11, fast=True)
    tr = dev.truth
    frames = read_frames(dev, tr.tpose_frames + 300)
    r_is = quat_to_matrix(np.array([s.quat for s in frames[0]]))
    r_sb = np.swapaxes(tr.R_MI @ r_is, -1, -2)
    assert np.max(np.degrees(geodesic_angle(r_sb, tr.R_SB))) < 1e-6
    # gravity in M from the still specific force points down
    f_m = (tr.R_MI @ r_is @ np.array([s.acc for s in frames[0]])[..., None])[..., 0]
    np.testing.assert_allclose(f_m, np.broadcast_to(-GRAVITY_M, (6, 3)), atol=1e-9)
    k = len(frames) - 1
    r_is = quat_to_matrix(np.array([s.quat for s in frames[k]]))
    r_mb = tr.R_MI @ r_is @ tr.R_SB
    np.testing.assert_allclose(r_mb, tr.ori[tr.row(k)], atol=1e-9)
    a_m = (tr.R_MI @ r_is @ np.array([s.acc for s in frames[k]])[..., None])[..., 0] + GRAVITY_M
    np.testing.assert_allclose(a_m, tr.acc[tr.row(k)], atol=1e-9)
    # the world frame I is z-up: gravity along -z of I
    np.testing.assert_allclose(tr.R_MI @ np.array([0, 0, 1.0]), [0, 1.0, 0], atol=1e-12)


def test_loops_and_ends_without_loop() -> None:
    dev = MockDevice(seed=0, fast=True)
    n = len(dev.truth.ori)
    dev.open()
    for _ in range(n):
        dev.read(0)
    again = dev.read(0)  # first looped frame shows the loop start
    np.testing.assert_array_equal(again[0].quat, dev.raw_frame(dev.truth.loop_start)[0][0])
    assert again[0].device_time == pytest.approx(n / 60)
    finite = MockDevice(seed=0, fast=True, loop=False)
    finite.open()
    for _ in range(n):
        finite.read(0)
    with pytest.raises(EndOfStream):
        finite.read(0)


def test_real_time_pacing_and_device_spec() -> None:
    dev = open_device("mock", seed=0)
    assert isinstance(dev, MockDevice) and not dev.fast
    dev.open()
    start = time.monotonic()
    samples = []
    while time.monotonic() - start < 0.5:
        samples.extend(dev.read(0.05))
    frames = len(samples) / 6
    assert 25 <= frames <= 35  # 60 Hz for 0.5 s
    times = [s.host_time for s in samples[::6]]
    assert np.allclose(np.diff(times), 1 / 60, atol=1e-6)
    assert max(times) <= time.monotonic()


def test_default_clip_is_the_bundled_cmu_trial_and_loops_smoothly() -> None:
    dev = MockDevice(seed=0, fast=True)
    tr = dev.truth
    assert tr.source == "clip:cmu_03_03" and tr.clip is not None and len(tr.clip) == 960
    rows = [tr.row(k) for k in range(2 * len(tr.ori))]  # two passes, across the loop seam
    ori, acc = tr.ori[rows], tr.acc[rows]
    step = np.degrees(geodesic_angle(ori[1:], ori[:-1]))
    assert step.max() < 15.0  # no orientation jump between consecutive frames (60 Hz)
    assert np.abs(np.diff(acc, axis=0)).max() < 25.0  # no acceleration spikes at blend or seam
    assert np.abs(acc).max() < 60.0


def test_analytic_fallback_and_explicit_clip(tmp_path) -> None:
    from prosip.drivers.mock import load_bundled_clip, save_clip_npz

    analytic = MockDevice(seed=0, fast=True, analytic=True)
    assert analytic.truth.source == "analytic" and analytic.truth.tpose_frames == 180
    clip = load_bundled_clip()
    short = type(clip)(name="short", local_rot=clip.local_rot[:300], trans=clip.trans[:300], fps=60.0)
    path = tmp_path / "short.npz"
    save_clip_npz(short, path)
    dev = open_device(f"mock:{path}", fast=True)
    assert dev.truth.source == "clip:short" and len(dev.truth.ori) < len(analytic.truth.ori) + 300


def test_mock_plays_a_cmu_motion_file(cmu_dir) -> None:
    pytest.importorskip("prosip.motion.load")
    dev = open_device(f"mock:{cmu_dir / '12' / '12_01.bvh'}", fast=True, seed=4)
    assert dev.truth.source.startswith("clip:") and dev.truth.tpose_frames == 180
    frames = read_frames(dev, dev.truth.tpose_frames + 60)
    assert all(len(f) == 6 for f in frames)
    np.testing.assert_allclose(np.linalg.norm([s.acc for s in frames[0]], axis=-1), 9.80665, atol=1e-9)
