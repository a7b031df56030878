"""The torch rotation twins agree with the numpy originals (prosip.rotations) on random inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from prosip import rotations as rnp
from prosip.models import rotations as rt


@pytest.fixture()
def rotations() -> np.ndarray:
    rng = np.random.default_rng(1)
    mats = rnp.random_rotations(500, rng)
    # add the awkward cases: identity, angles near π, tiny angles
    extra = rnp.axis_angle_to_matrix(np.array([[0, 0, 0], [np.pi - 1e-4, 0, 0], [0, 1e-7, 0], [0, 0, np.pi]]))
    return np.concatenate([mats, extra])


def t(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(np.asarray(a, dtype=np.float64))


def test_sixd_round_trip_and_numpy_agree(rotations: np.ndarray) -> None:
    rng = np.random.default_rng(2)
    d6 = rng.normal(size=(200, 6))
    assert np.allclose(rt.sixd_to_matrix(t(d6)).numpy(), rnp.sixd_to_matrix(d6), atol=1e-12)
    assert np.allclose(rt.matrix_to_sixd(t(rotations)).numpy(), rnp.matrix_to_sixd(rotations), atol=1e-6)
    assert np.allclose(rt.sixd_to_matrix(rt.matrix_to_sixd(t(rotations))).numpy(), rotations, atol=1e-12)


def test_quaternion_and_axis_angle_agree(rotations: np.ndarray) -> None:
    q_np = rnp.matrix_to_quat(rotations)
    q_t = rt.matrix_to_quat(t(rotations)).numpy()
    # same rotation; sign may differ only where w == 0
    assert np.allclose(np.abs(np.sum(q_np * q_t, axis=-1)), 1.0, atol=1e-9)
    assert np.allclose(rt.quat_to_matrix(t(q_np)).numpy(), rotations, atol=1e-9)
    aa = rnp.matrix_to_axis_angle(rotations[:500])
    assert np.allclose(rt.matrix_to_axis_angle(t(rotations[:500])).numpy(), aa, atol=1e-7)
    assert np.allclose(rt.axis_angle_to_matrix(t(aa)).numpy(), rnp.axis_angle_to_matrix(aa), atol=1e-9)


def test_geodesic_angle_agrees(rotations: np.ndarray) -> None:
    rng = np.random.default_rng(3)
    other = rnp.random_rotations(len(rotations), rng)
    expected = rnp.geodesic_angle(rotations, other)
    got = rt.geodesic_angle(t(rotations), t(other)).numpy()
    assert np.allclose(got, expected, atol=1e-7)
    assert np.allclose(rt.geodesic_angle(t(rotations), t(rotations)).numpy(), 0.0, atol=1e-6)


def test_sixd_decoder_is_differentiable() -> None:
    d6 = torch.randn(4, 15, 6, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(rt.sixd_to_matrix, (d6,))
