"""The numpy rotation maths: round trips, known values, and agreement between representations."""

from __future__ import annotations

import numpy as np
import pytest

from prosip import rotations as r


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


def test_quaternion_matrix_round_trip(rng):
    mats = r.random_rotations(500, rng)
    assert np.allclose(r.quat_to_matrix(r.matrix_to_quat(mats)), mats, atol=1e-10)
    q = r.matrix_to_quat(mats)
    assert np.all(q[:, 0] >= 0)
    assert np.allclose(np.linalg.norm(q, axis=-1), 1.0, atol=1e-6)


def test_known_values():
    # 90° about z maps x to y (column-vector convention).
    rz = r.axis_angle_to_matrix(np.array([0.0, 0.0, np.pi / 2]))
    assert np.allclose(rz @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], atol=1e-6)
    assert np.allclose(r.rot_z(np.pi / 2), rz, atol=1e-6)
    # quaternion of 180° about x
    assert np.allclose(r.matrix_to_quat(r.rot_x(np.pi)), [0.0, 1.0, 0.0, 0.0], atol=1e-12)
    assert np.allclose(r.quat_to_matrix(np.array([np.cos(0.5), 0, np.sin(0.5), 0])), r.rot_y(1.0), atol=1e-6)
    assert np.isclose(np.degrees(r.geodesic_angle(np.eye(3), r.rot_y(np.radians(37.0)))), 37.0)


def test_axis_angle_round_trip_including_small_and_pi(rng):
    vecs = rng.normal(size=(300, 3))
    vecs *= (rng.uniform(0, np.pi - 1e-3, size=300) / np.linalg.norm(vecs, axis=-1))[:, None]
    vecs[:3] = [[1e-9, 0, 0], [0, 0, 0], [0, -1e-7, 2e-8]]
    back = r.matrix_to_axis_angle(r.axis_angle_to_matrix(vecs))
    assert np.allclose(back, vecs, atol=1e-7)
    at_pi = r.matrix_to_axis_angle(r.rot_x(np.pi))
    assert np.isclose(np.linalg.norm(at_pi), np.pi)


def test_quaternion_product_matches_matrix_product(rng):
    qa = r.quat_normalize(rng.normal(size=(50, 4)))
    qb = r.quat_normalize(rng.normal(size=(50, 4)))
    lhs = r.quat_to_matrix(r.quat_multiply(qa, qb))
    assert np.allclose(lhs, r.quat_to_matrix(qa) @ r.quat_to_matrix(qb), atol=1e-6)
    ident = r.quat_multiply(qa, r.quat_conjugate(qa))
    assert np.allclose(ident, [[1, 0, 0, 0]] * 50, atol=1e-6)


def test_sixd_and_projection(rng):
    mats = r.random_rotations(100, rng)
    assert np.allclose(r.sixd_to_matrix(r.matrix_to_sixd(mats)), mats, atol=1e-6)
    noisy = mats + 0.01 * rng.normal(size=mats.shape)
    for proj in (r.project_to_so3(noisy), r.sixd_to_matrix(r.matrix_to_sixd(noisy))):
        assert np.allclose(proj @ np.swapaxes(proj, -1, -2), np.eye(3), atol=1e-10)
        assert np.allclose(np.linalg.det(proj), 1.0, atol=1e-6)
        assert np.all(np.degrees(r.geodesic_angle(proj, mats)) < 3.0)
    # a reflection projects to a proper rotation
    assert np.isclose(np.linalg.det(r.project_to_so3(np.diag([1.0, 1.0, -1.0]))), 1.0)


def test_slerp_is_constant_speed_and_takes_the_short_arc():
    q0 = np.array([1.0, 0, 0, 0])
    q1 = r.matrix_to_quat(r.rot_y(np.radians(120)))
    ts = np.linspace(0, 1, 7)
    angles = [np.degrees(r.geodesic_angle(np.eye(3), r.quat_to_matrix(r.slerp(q0, q1, t)))) for t in ts]
    assert np.allclose(angles, 120 * ts, atol=1e-9)
    # -q1 is the same rotation: slerp must not go the long way round
    mid = r.quat_to_matrix(r.slerp(q0, -q1, 0.5))
    assert np.isclose(np.degrees(r.geodesic_angle(np.eye(3), mid)), 60.0)


def test_euler_order_is_intrinsic():
    a = np.radians([30.0, 20.0, 10.0])
    assert np.allclose(r.euler_to_matrix(a, "ZYX"), r.rot_z(a[0]) @ r.rot_y(a[1]) @ r.rot_x(a[2]), atol=1e-6)
    assert np.allclose(r.euler_to_matrix(a, "YXZ"), r.rot_y(a[0]) @ r.rot_x(a[1]) @ r.rot_z(a[2]), atol=1e-6)
    with pytest.raises(ValueError):
        r.euler_to_matrix(a, "ZY")


def test_smooth_rotations_filters_noise_keeps_a_still_pose_and_stays_on_so3():
    from prosip.rotations import smooth_rotations, triangular_weights

    np.testing.assert_allclose(triangular_weights(2), np.array([1, 2, 3, 2, 1]) / 9)
    rng = np.random.default_rng(0)
    base = r.axis_angle_to_matrix(np.array([0.4, -0.2, 0.9]))
    noisy = base @ r.axis_angle_to_matrix(rng.normal(scale=0.01, size=(50, 3)))
    smooth = smooth_rotations(noisy, 2)
    assert smooth.shape == noisy.shape and np.array_equal(smooth_rotations(noisy, 0), noisy)
    np.testing.assert_allclose(smooth @ np.swapaxes(smooth, -1, -2), np.broadcast_to(np.eye(3), smooth.shape),
                               atol=1e-9)
    step = lambda r: np.linalg.norm(np.diff(r, axis=0), axis=(-1, -2)).mean()  # noqa: E731
    assert step(smooth) < 0.5 * step(noisy)
    np.testing.assert_allclose(smooth_rotations(np.repeat(base[None], 7, axis=0), 2), np.repeat(base[None], 7, 0),
                               atol=1e-12)
    # frame n sees frames n-2 … n+2, the first/last repeated at the edges (as the online window's padding)
    manual = np.einsum("j,jab->ab", triangular_weights(2), noisy[[0, 0, 0, 1, 2]])
    np.testing.assert_allclose(smooth[0] @ smooth[0].T, np.eye(3), atol=1e-9)
    assert np.allclose(smooth[0][:, 0], manual[:, 0] / np.linalg.norm(manual[:, 0]))
