"""Rotation maths for the runtime (numpy only; the torch twins live in prosip.models.rotations).

Conventions: rotations act on column vectors; quaternions are (w, x, y, z), unit norm;
axis-angle is the rotation vector (axis * angle, radians); 6D is the first two *columns* of R.
Every function accepts leading batch dimensions.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-12


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    aw, ax, ay, az = np.moveaxis(np.asarray(a, dtype=np.float64), -1, 0)
    bw, bx, by, bz = np.moveaxis(np.asarray(b, dtype=np.float64), -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.array(q, dtype=np.float64)
    q[..., 1:] *= -1.0
    return q


def _quat_products_to_matrix() -> np.ndarray:
    """(16, 9): the rotation matrix of q as a linear map of the products q_a·q_b (row 4a + b), |q| = 1."""
    w, x, y, z = range(4)
    entries = [
        [(w, w, 1), (x, x, 1), (y, y, -1), (z, z, -1)], [(x, y, 2), (w, z, -2)], [(x, z, 2), (w, y, 2)],
        [(x, y, 2), (w, z, 2)], [(w, w, 1), (x, x, -1), (y, y, 1), (z, z, -1)], [(y, z, 2), (w, x, -2)],
        [(x, z, 2), (w, y, -2)], [(y, z, 2), (w, x, 2)], [(w, w, 1), (x, x, -1), (y, y, -1), (z, z, 1)],
    ]  # fmt: skip
    table = np.zeros((16, 9))
    for column, terms in enumerate(entries):
        for a, b, c in terms:
            table[4 * a + b, column] += c
    return table


_QUAT_PRODUCTS_TO_MATRIX = _quat_products_to_matrix()


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) -> 3x3 rotation matrix (normalised on the way).

    The matrix entries are quadratic forms of q: one outer product and one matrix product, divided by
    |q|² (the normalisation), instead of ~30 element-wise operations (the daemon converts six per frame).
    """
    q = np.asarray(q, dtype=np.float64)
    batch = q.shape[:-1]
    flat = q.reshape(-1, 4)
    products = (flat[:, :, None] * flat[:, None, :]).reshape(-1, 16)
    norm2 = np.maximum(products[:, [0, 5, 10, 15]].sum(axis=1, keepdims=True), _EPS * _EPS)
    return (products @ _QUAT_PRODUCTS_TO_MATRIX / norm2).reshape(*batch, 3, 3)


def _shepperd_rows() -> np.ndarray:
    """(10, 16): [1, m00, m01, …, m22] -> the four candidate rows of `matrix_to_quat`, each entry a sum of ±1
    times these (row c, component k at column 4c + k)."""
    index = {name: 1 + i for i, name in enumerate(("00", "01", "02", "10", "11", "12", "20", "21", "22"))}
    rows = [
        ["1 + 00 + 11 + 22", "21 - 12", "02 - 20", "10 - 01"],
        ["21 - 12", "1 + 00 - 11 - 22", "01 + 10", "02 + 20"],
        ["02 - 20", "01 + 10", "1 + 11 - 00 - 22", "12 + 21"],
        ["10 - 01", "02 + 20", "12 + 21", "1 + 22 - 00 - 11"],
    ]
    table = np.zeros((10, 16))
    for c, row in enumerate(rows):
        for k, entry in enumerate(row):
            sign = 1.0
            for token in entry.split():
                if token in "+-":
                    sign = 1.0 if token == "+" else -1.0
                else:
                    table[0 if token == "1" else index[token], 4 * c + k] += sign
    return table


_SHEPPERD_ROWS = _shepperd_rows()


def matrix_to_quat(r: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0 (Shepperd's method).

    Each of the four candidate rows is the quaternion times 4·q_k (k = w, x, y, z); the row with the largest
    diagonal entry (1 + trace, 1 + 2·m_kk − trace) divides by the largest |q_k|, hence is the stable one.
    All four come from one matrix product (every entry is a signed sum of matrix entries) and one is picked:
    no masks, few numpy calls (the daemon converts the poses the foot lock bends).
    """
    r = np.asarray(r, dtype=np.float64)
    batch = r.shape[:-2]
    flat = r.reshape(-1, 9)
    rows = (np.concatenate([np.ones((len(flat), 1)), flat], axis=1) @ _SHEPPERD_ROWS).reshape(-1, 4, 4)
    choice = np.argmax(rows[:, [0, 1, 2, 3], [0, 1, 2, 3]], axis=1)
    q = rows[np.arange(len(flat)), choice]
    q *= np.where(q[:, :1] < 0, -1.0, 1.0) / np.maximum(np.linalg.norm(q, axis=-1, keepdims=True), _EPS)
    return q.reshape(*batch, 4)


def axis_angle_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation vector -> matrix (Rodrigues), exact near zero."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * angle
    # sin(θ/2)/θ with its series near zero keeps small rotations exact.
    small = angle < 1e-6
    scale = np.where(small, 0.5 - angle**2 / 48.0, np.sin(half) / np.where(small, 1.0, angle))
    q = np.concatenate([np.cos(half), v * scale], axis=-1)
    return quat_to_matrix(q)


def matrix_to_axis_angle(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> rotation vector with angle in [0, π]."""
    q = matrix_to_quat(r)
    return quat_to_axis_angle(q)


def quat_to_axis_angle(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    q = np.where(q[..., :1] < 0, -q, q)
    vec = q[..., 1:]
    sin_half = np.linalg.norm(vec, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(sin_half, q[..., :1])
    small = sin_half < 1e-8
    scale = np.where(small, 2.0, angle / np.where(small, 1.0, sin_half))
    return vec * scale


def axis_angle_to_quat(v: np.ndarray) -> np.ndarray:
    return matrix_to_quat(axis_angle_to_matrix(v))


def sixd_to_matrix(d6: np.ndarray) -> np.ndarray:
    """6D (first two columns, column 0 then column 1) -> rotation matrix by Gram-Schmidt."""
    d6 = np.asarray(d6, dtype=np.float64)
    a, b = d6[..., 0:3], d6[..., 3:6]
    c0 = a / np.maximum(np.sqrt(np.sum(a * a, axis=-1, keepdims=True)), _EPS)
    b = b - np.sum(c0 * b, axis=-1, keepdims=True) * c0
    c1 = b / np.maximum(np.sqrt(np.sum(b * b, axis=-1, keepdims=True)), _EPS)
    out = np.empty(d6.shape[:-1] + (3, 3))
    out[..., :, 0] = c0
    out[..., :, 1] = c1
    # c0 x c1 written out: np.cross and np.stack cost more than the rest together for one matrix (the
    # daemon filters the root this way every frame)
    x0, y0, z0, x1, y1, z1 = c0[..., 0], c0[..., 1], c0[..., 2], c1[..., 0], c1[..., 1], c1[..., 2]
    out[..., 0, 2] = y0 * z1 - z0 * y1
    out[..., 1, 2] = z0 * x1 - x0 * z1
    out[..., 2, 2] = x0 * y1 - y0 * x1
    return out


def matrix_to_sixd(r: np.ndarray) -> np.ndarray:
    r = np.asarray(r, dtype=np.float64)
    return np.concatenate([r[..., :, 0], r[..., :, 1]], axis=-1)


def triangular_weights(k: int) -> np.ndarray:
    """The centred time filter of half-width k: weights k+1-|d| for d = -k … k, summing to 1."""
    w = np.array([k + 1.0 - abs(d) for d in range(-k, k + 1)])
    return w / w.sum()


def smooth_rotations(rot: np.ndarray, k: int) -> np.ndarray:
    """Rotations (N, …, 3, 3) filtered along axis 0 with `triangular_weights(k)` (edges: first/last repeated),
    back onto SO(3) by Gram-Schmidt of the first two columns (as the network's anchor filter)."""
    rot = np.asarray(rot, dtype=np.float64)
    if k == 0 or len(rot) == 0:
        return rot
    n = len(rot)
    index = np.clip(np.arange(n)[:, None] + np.arange(-k, k + 1)[None, :], 0, n - 1)  # (N, 2k + 1)
    mean = np.einsum("j,nj...->n...", triangular_weights(k), rot[index])
    return sixd_to_matrix(matrix_to_sixd(mean))


def project_to_so3(m: np.ndarray) -> np.ndarray:
    """Nearest rotation (Frobenius) to an arbitrary 3x3 matrix, via SVD with det = +1."""
    m = np.asarray(m, dtype=np.float64)
    u, _, vt = np.linalg.svd(m)
    det = np.linalg.det(u @ vt)
    d = np.ones(m.shape[:-1])
    d[..., -1] = np.sign(det) + (det == 0)
    return (u * d[..., None, :]) @ vt


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray | float) -> np.ndarray:
    """Spherical linear interpolation along the shorter arc; t in [0, 1] broadcasts."""
    q0, q1 = quat_normalize(q0), quat_normalize(q1)
    t = np.asarray(t, dtype=np.float64)[..., None] if np.ndim(t) else np.float64(t)
    dot = np.sum(q0 * q1, axis=-1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1.0, 1.0))
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    return quat_normalize(w0 * q0 + w1 * q1)


def geodesic_angle(ra: np.ndarray, rb: np.ndarray) -> np.ndarray:
    """Angle (radians) of the relative rotation Raᵀ Rb, robust near 0 and π."""
    rel = np.swapaxes(np.asarray(ra, dtype=np.float64), -1, -2) @ np.asarray(rb, dtype=np.float64)
    return np.linalg.norm(matrix_to_axis_angle(rel), axis=-1)


def rot_x(angle: np.ndarray | float) -> np.ndarray:
    return axis_angle_to_matrix(np.multiply.outer(np.asarray(angle, float), [1.0, 0.0, 0.0]))


def rot_y(angle: np.ndarray | float) -> np.ndarray:
    return axis_angle_to_matrix(np.multiply.outer(np.asarray(angle, float), [0.0, 1.0, 0.0]))


def rot_z(angle: np.ndarray | float) -> np.ndarray:
    return axis_angle_to_matrix(np.multiply.outer(np.asarray(angle, float), [0.0, 0.0, 1.0]))


_AXIS_FN = {"x": rot_x, "y": rot_y, "z": rot_z}


def euler_to_matrix(angles: np.ndarray, order: str) -> np.ndarray:
    """Intrinsic Euler angles (radians) in the given axis order, e.g. "ZYX" = Rz @ Ry @ Rx.

    This is the BVH/ASF convention: channels listed first are applied outermost.
    """
    angles = np.asarray(angles, dtype=np.float64)
    if len(order) != angles.shape[-1]:
        raise ValueError(f"Euler order {order!r} does not match {angles.shape[-1]} angles")
    out = np.broadcast_to(np.eye(3), (*angles.shape[:-1], 3, 3)).copy()
    for i, axis in enumerate(order.lower()):
        out = out @ _AXIS_FN[axis](angles[..., i])
    return out


def random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    """Uniformly distributed random rotation matrices (n, 3, 3)."""
    return quat_to_matrix(quat_normalize(rng.normal(size=(n, 4))))


def matrix_to_euler(r: np.ndarray, order: str) -> np.ndarray:
    """Inverse of `euler_to_matrix` for Tait-Bryan orders (three distinct axes, e.g. "ZYX", "ZXY").

    Returns intrinsic angles (radians) with the middle angle in [-π/2, π/2]; at gimbal lock (middle
    angle ±π/2) the last angle is set to zero and the first absorbs the rest, so
    euler_to_matrix(matrix_to_euler(r, o), o) == r always holds.
    """
    axes = ["xyz".index(a) for a in order.lower()]
    if len(axes) != 3 or len(set(axes)) != 3:
        raise ValueError(f"Euler order {order!r} must name three distinct axes (Tait-Bryan)")
    i, j, k = axes
    sign = 1.0 if (j - i) % 3 == 1 else -1.0  # even permutation of x, y, z
    r = np.asarray(r, dtype=np.float64)
    cos_middle = np.hypot(r[..., i, i], r[..., i, j])
    middle = np.arctan2(sign * r[..., i, k], cos_middle)  # better conditioned than arcsin near ±π/2
    locked = cos_middle < 1e-9
    first = np.where(locked, np.arctan2(sign * r[..., k, j], r[..., j, j]),
                     np.arctan2(-sign * r[..., j, k], r[..., k, k]))
    last = np.where(locked, 0.0, np.arctan2(-sign * r[..., i, j], r[..., i, i]))
    return np.stack([first, middle, last], axis=-1)
