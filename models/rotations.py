"""Torch twins of the rotation maths training and export need (numpy originals: prosip.rotations).

Same conventions as prosip.rotations: column vectors, quaternions (w, x, y, z), 6D = first two
*columns* of R (column 0 then column 1), leading batch dimensions everywhere. Everything here is
differentiable and uses only operations that export cleanly to ONNX (no linalg.cross / svd in the
6D decoder, which sits inside the exported graph).
"""

from __future__ import annotations

import torch

_EPS = 1e-12


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(_EPS)


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """a × b written out, so the exported graph needs only elementwise ops."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack([ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx], dim=-1)


def sixd_to_matrix(d6: torch.Tensor) -> torch.Tensor:
    """6D (…, 6) -> rotation matrix (…, 3, 3) by Gram-Schmidt (Zhou et al. 2019)."""
    a, b = d6[..., 0:3], d6[..., 3:6]
    c0 = _normalize(a)
    c1 = _normalize(b - (c0 * b).sum(dim=-1, keepdim=True) * c0)
    c2 = _cross(c0, c1)
    return torch.stack([c0, c1, c2], dim=-1)


def matrix_to_sixd(r: torch.Tensor) -> torch.Tensor:
    return torch.cat([r[..., :, 0], r[..., :, 1]], dim=-1)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Quaternion (w, x, y, z) -> matrix (normalises first)."""
    w, x, y, z = _normalize(q).unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )  # fmt: skip
    return m.reshape(*m.shape[:-1], 3, 3)


def matrix_to_quat(r: torch.Tensor) -> torch.Tensor:
    """Matrix -> unit quaternion with w >= 0 (branch on the largest of trace and diagonal)."""
    m00, m11, m22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    tr = m00 + m11 + m22
    cand = torch.stack([tr, m00, m11, m22], dim=-1)
    choice = cand.argmax(dim=-1)
    r21_12 = r[..., 2, 1] - r[..., 1, 2]
    r02_20 = r[..., 0, 2] - r[..., 2, 0]
    r10_01 = r[..., 1, 0] - r[..., 0, 1]
    r01p = r[..., 0, 1] + r[..., 1, 0]
    r02p = r[..., 0, 2] + r[..., 2, 0]
    r12p = r[..., 1, 2] + r[..., 2, 1]
    t0 = (1 + tr).clamp_min(_EPS).sqrt() * 2
    t1 = (1 + m00 - m11 - m22).clamp_min(_EPS).sqrt() * 2
    t2 = (1 + m11 - m00 - m22).clamp_min(_EPS).sqrt() * 2
    t3 = (1 + m22 - m00 - m11).clamp_min(_EPS).sqrt() * 2
    q0 = torch.stack([0.25 * t0, r21_12 / t0, r02_20 / t0, r10_01 / t0], dim=-1)
    q1 = torch.stack([r21_12 / t1, 0.25 * t1, r01p / t1, r02p / t1], dim=-1)
    q2 = torch.stack([r02_20 / t2, r01p / t2, 0.25 * t2, r12p / t2], dim=-1)
    q3 = torch.stack([r10_01 / t3, r02p / t3, r12p / t3, 0.25 * t3], dim=-1)
    q = torch.stack([q0, q1, q2, q3], dim=-2)
    q = torch.gather(q, -2, choice[..., None, None].expand(*choice.shape, 1, 4)).squeeze(-2)
    q = torch.where(q[..., :1] < 0, -q, q)
    return _normalize(q)


def quat_to_axis_angle(q: torch.Tensor) -> torch.Tensor:
    q = _normalize(q)
    q = torch.where(q[..., :1] < 0, -q, q)
    vec = q[..., 1:]
    sin_half = vec.norm(dim=-1, keepdim=True)
    angle = 2.0 * torch.atan2(sin_half, q[..., :1])
    small = sin_half < 1e-8
    scale = torch.where(small, torch.full_like(angle, 2.0), angle / torch.where(small, 1.0, sin_half))
    return vec * scale


def matrix_to_axis_angle(r: torch.Tensor) -> torch.Tensor:
    return quat_to_axis_angle(matrix_to_quat(r))


def axis_angle_to_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rotation vector -> matrix, exact near zero (series of sin(θ/2)/θ)."""
    angle = v.norm(dim=-1, keepdim=True)
    half = 0.5 * angle
    small = angle < 1e-6
    scale = torch.where(small, 0.5 - angle**2 / 48.0, torch.sin(half) / torch.where(small, 1.0, angle))
    return quat_to_matrix(torch.cat([torch.cos(half), v * scale], dim=-1))


def geodesic_angle(ra: torch.Tensor, rb: torch.Tensor) -> torch.Tensor:
    """Angle (radians) of Raᵀ Rb, robust near 0 and π (via the quaternion, not arccos of the trace)."""
    rel = ra.transpose(-1, -2) @ rb
    return matrix_to_axis_angle(rel).norm(dim=-1)
