"""SO(3): rotation vectors, matrices and quaternions.

Every function is batched over any leading axes, works on numpy arrays
(float64 reference and evaluation code) and on JAX arrays (jit, vmap, grad),
and keeps the input dtype.

Conventions
-----------
- A rotation vector ``omega`` (..., 3) is ``theta * axis`` with
  ``theta = |omega|`` in radians, right-handed.
- ``exp(omega)`` is Rodrigues' formula; ``log`` returns ``theta`` in [0, pi].
- Quaternions are ``(x, y, z, w)`` (scalar last, as TUM files and jaxlie's
  ``wxyz`` reversed), normalised, with ``w >= 0`` on output.

Gradients: near angle 0 both ``exp`` and ``log`` switch to Taylor series with a
"safe where" (the branch not taken is evaluated at a harmless value), so
values and reverse-mode gradients are finite at exactly 0. Near pi, ``log``
reads the axis from the symmetric part of ``R`` where the antisymmetric part
vanishes.
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.geometry._checks import check_trailing, namespace

__all__ = [
    "hat",
    "vee",
    "exp",
    "log",
    "angle",
    "from_quaternion",
    "to_quaternion",
    "project_to_so3",
    "orthonormality_error",
]


def _eps(dtype) -> float:
    # theta**2 below which the Taylor branches are used; the truncation error
    # there (theta**6 / 5040) is far below the dtype's resolution.
    return 1e-12 if np.dtype(dtype) == np.float64 else 1e-6


def _float(x, xp):
    x = xp.asarray(x)
    if not xp.issubdtype(x.dtype, xp.floating):
        x = x.astype(xp.float32 if xp is not np else np.float64)
    return x


def hat(omega):
    """Skew-symmetric matrix: ``hat(a) @ b == cross(a, b)``.

    omega: (..., 3) -> (..., 3, 3)
    """
    xp = namespace(omega)
    omega = _float(omega, xp)
    check_trailing("so3.hat", "omega", omega, (3,))
    x, y, z = omega[..., 0], omega[..., 1], omega[..., 2]
    o = xp.zeros_like(x)
    return xp.stack(
        [xp.stack([o, -z, y], -1), xp.stack([z, o, -x], -1), xp.stack([-y, x, o], -1)], -2
    )


def vee(matrix):
    """Inverse of :func:`hat` for the antisymmetric part: (..., 3, 3) -> (..., 3)."""
    xp = namespace(matrix)
    matrix = _float(matrix, xp)
    check_trailing("so3.vee", "matrix", matrix, (3, 3))
    return 0.5 * xp.stack(
        [
            matrix[..., 2, 1] - matrix[..., 1, 2],
            matrix[..., 0, 2] - matrix[..., 2, 0],
            matrix[..., 1, 0] - matrix[..., 0, 1],
        ],
        -1,
    )


def exp(omega):
    """Rotation matrix of a rotation vector (Rodrigues).

    omega: (..., 3) radians -> R: (..., 3, 3)
    """
    xp = namespace(omega)
    omega = _float(omega, xp)
    check_trailing("so3.exp", "omega", omega, (3,))
    theta2 = xp.sum(omega * omega, axis=-1)
    small = theta2 < _eps(omega.dtype)
    theta2_safe = xp.where(small, xp.ones_like(theta2), theta2)
    theta = xp.sqrt(theta2_safe)
    half_sin = xp.sin(0.5 * theta)
    # sin(t)/t and (1 - cos t)/t^2 = 2 sin^2(t/2)/t^2 (no cancellation).
    a = xp.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, xp.sin(theta) / theta)
    b = xp.where(small, 0.5 - theta2 / 24.0 + theta2 * theta2 / 720.0, 2.0 * half_sin * half_sin / theta2_safe)
    k = hat(omega)
    k2 = k @ k
    eye = xp.broadcast_to(xp.eye(3, dtype=omega.dtype), k.shape)
    return eye + a[..., None, None] * k + b[..., None, None] * k2


def _safe_norm(v, xp):
    sq = xp.sum(v * v, axis=-1)
    pos = sq > 0
    return xp.where(pos, xp.sqrt(xp.where(pos, sq, xp.ones_like(sq))), xp.zeros_like(sq))


def log(rotation):
    """Rotation vector of a rotation matrix; angle in [0, pi].

    rotation: (..., 3, 3) -> omega: (..., 3) radians.

    Three branches, all evaluated and selected with safe ``where``s:
    Taylor series near 0, ``theta / sin(theta) * vee(R)`` in between, and the
    axis from the symmetric part ``(R + R^T)/2 - cos(theta) I = (1 - cos) a a^T``
    for angles above pi/2, where ``vee(R)`` loses precision.
    """
    xp = namespace(rotation)
    rotation = _float(rotation, xp)
    check_trailing("so3.log", "rotation", rotation, (3, 3))
    dtype = rotation.dtype
    v = vee(rotation)  # sin(theta) * axis
    trace = rotation[..., 0, 0] + rotation[..., 1, 1] + rotation[..., 2, 2]
    cos = xp.clip(0.5 * (trace - 1.0), -1.0, 1.0)
    sin = _safe_norm(v, xp)
    theta = xp.arctan2(sin, cos)

    # Near 0: theta / sin(theta) as a series in s = sin(theta).
    s2 = sin * sin
    small = (s2 < _eps(dtype)) & (cos > 0)
    taylor = 1.0 + s2 / 6.0 + 3.0 * s2 * s2 / 40.0

    # Generic: theta / sin(theta), with sin kept away from 0 in the unused branch.
    obtuse = cos < 0
    generic_ok = ~small & ~obtuse
    sin_safe = xp.where(generic_ok, sin, xp.ones_like(sin))
    factor = xp.where(small, taylor, theta / sin_safe)
    omega_generic = factor[..., None] * v

    # Obtuse angles: axis from the symmetric part, sign from vee(R).
    one_minus_cos = xp.where(obtuse, 1.0 - cos, xp.ones_like(cos))
    sym = 0.5 * (rotation + xp.swapaxes(rotation, -1, -2))
    eye = xp.broadcast_to(xp.eye(3, dtype=dtype), sym.shape)
    outer = (sym - cos[..., None, None] * eye) / one_minus_cos[..., None, None]  # = a a^T
    diag = xp.stack([outer[..., 0, 0], outer[..., 1, 1], outer[..., 2, 2]], -1)
    k = xp.argmax(diag, axis=-1)
    column = _row(outer, k, xp)  # a_k * a, since outer is symmetric
    diag_k = xp.sum(column * _onehot(k, 3, dtype, xp), axis=-1)  # a_k^2 >= 1/3 when obtuse
    diag_k = xp.where(obtuse, xp.maximum(diag_k, 1e-30), xp.ones_like(diag_k))
    axis = column / xp.sqrt(diag_k)[..., None]
    sign = xp.where(xp.sum(axis * v, axis=-1) < 0, -xp.ones_like(cos), xp.ones_like(cos))
    omega_obtuse = (sign * theta)[..., None] * axis

    return xp.where(obtuse[..., None], omega_obtuse, omega_generic)


def _onehot(index, n, dtype, xp):
    """(...,) integers -> (..., n) one-hot rows, without rank promotion."""
    grid = xp.reshape(xp.arange(n), (1,) * index.ndim + (n,))
    return (index[..., None] == grid).astype(dtype)


def _row(matrix, index, xp):
    """``matrix[..., index, :]`` for a batched integer ``index`` (...,)."""
    return xp.sum(_onehot(index, matrix.shape[-2], matrix.dtype, xp)[..., :, None] * matrix, axis=-2)


def angle(rotation):
    """Rotation angle in [0, pi] radians, gradient-safe at 0: (..., 3, 3) -> (...).

    Uses ``atan2(|vee(R)|, (tr R - 1)/2)``, accurate at every angle (``arccos``
    of the trace loses half the digits near 0 and pi).
    """
    xp = namespace(rotation)
    rotation = _float(rotation, xp)
    check_trailing("so3.angle", "rotation", rotation, (3, 3))
    trace = rotation[..., 0, 0] + rotation[..., 1, 1] + rotation[..., 2, 2]
    cos = xp.clip(0.5 * (trace - 1.0), -1.0, 1.0)
    return xp.arctan2(_safe_norm(vee(rotation), xp), cos)


def from_quaternion(quaternion):
    """Rotation matrix of a quaternion ``(x, y, z, w)``; normalised first.

    quaternion: (..., 4) -> (..., 3, 3)
    """
    xp = namespace(quaternion)
    q = _float(quaternion, xp)
    check_trailing("so3.from_quaternion", "quaternion", q, (4,))
    q = q / xp.sqrt(xp.sum(q * q, axis=-1, keepdims=True))
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return xp.stack(
        [
            xp.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
            xp.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
            xp.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
        ],
        -2,
    )


def to_quaternion(rotation):
    """Unit quaternion ``(x, y, z, w)`` with ``w >= 0`` of a rotation matrix.

    rotation: (..., 3, 3) -> (..., 4). Shepperd's method: the largest of the
    four squared components is computed directly, the others from it.
    """
    xp = namespace(rotation)
    r = _float(rotation, xp)
    check_trailing("so3.to_quaternion", "rotation", r, (3, 3))
    r00, r11, r22 = r[..., 0, 0], r[..., 1, 1], r[..., 2, 2]
    # 4 * (w^2, x^2, y^2, z^2)
    cand = xp.stack([1 + r00 + r11 + r22, 1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22], -1)
    k = xp.argmax(cand, axis=-1)
    big = xp.sqrt(xp.maximum(xp.take_along_axis(cand, k[..., None], axis=-1)[..., 0], 1e-30))  # 2|q_k|
    d21, d02, d10 = r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]
    s21, s02, s10 = r[..., 2, 1] + r[..., 1, 2], r[..., 0, 2] + r[..., 2, 0], r[..., 1, 0] + r[..., 0, 1]
    # rows: (x, y, z, w) * 4|q_k| for k = w, x, y, z
    by_w = xp.stack([d21, d02, d10, big * big], -1)
    by_x = xp.stack([big * big, s10, s02, d21], -1)
    by_y = xp.stack([s10, big * big, s21, d02], -1)
    by_z = xp.stack([s02, s21, big * big, d10], -1)
    options = xp.stack([by_w, by_x, by_y, by_z], -2)  # (..., 4, 4)
    q = _row(options, k, xp) / (2.0 * big)[..., None]
    q = q / xp.sqrt(xp.sum(q * q, axis=-1, keepdims=True))
    return xp.where(q[..., 3:4] < 0, -q, q)


def project_to_so3(matrix):
    """Nearest rotation (Frobenius norm) of a 3x3 matrix via SVD; (..., 3, 3)."""
    xp = namespace(matrix)
    m = _float(matrix, xp)
    check_trailing("so3.project_to_so3", "matrix", m, (3, 3))
    u, _, vt = xp.linalg.svd(m)
    det = xp.linalg.det(u @ vt)
    ones = xp.ones_like(det)
    d = xp.stack([ones, ones, det], -1)
    return (u * d[..., None, :]) @ vt


def orthonormality_error(matrix):
    """``max |R^T R - I|`` and ``|det R - 1|`` of (..., 3, 3) matrices, each (...)."""
    xp = namespace(matrix)
    m = _float(matrix, xp)
    check_trailing("so3.orthonormality_error", "matrix", m, (3, 3))
    eye = xp.broadcast_to(xp.eye(3, dtype=m.dtype), m.shape)
    ortho = xp.max(xp.abs(xp.swapaxes(m, -1, -2) @ m - eye), axis=(-2, -1))
    return ortho, xp.abs(xp.linalg.det(m) - 1.0)
