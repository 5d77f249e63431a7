"""F2F's cost and chart: Kneip and Lynen's eigenvalue cost as 9 compact residuals in 5 unknowns.

The cost (paper, section F2F) is the smallest eigenvalue of
``M(R) = sum_i w_i n_i n_i^T`` with ``n_i = f_a,i x (R f_b,i)``. Since
``lambda_min(M) = min_{|t| = 1} t^T M t`` and
``t . n_i = -f_a,i^T [t]_x R f_b,i`` (the epipolar residual of ``E = [t]_x R``),
the cost is a least-squares problem in (R, t) whose residuals are linear in
``vec(E)``::

    sum_i w_i (t . n_i)^2 = vec(E)^T A vec(E),   A = sum_i w_i phi_i phi_i^T,
    phi_i = vec(f_a,i f_b,i^T)  (row-major, 9-vector).

``A`` (9x9) is built once per pair in O(81 N). With ``A + mu I = L L^T``
(Cholesky; ``mu`` a tiny ridge) the 9-vector ``r = L^T vec(E)`` has
``|r|^2 = cost + 2 mu`` (``|E|_F^2 = 2 |t|^2 = 2`` for unit t, so the ridge only
adds a constant) and ``J_r^T J_r`` equals the Gauss-Newton matrix of the N
per-match residuals exactly: Levenberg-Marquardt on these 9 residuals *is* LM
on the per-match problem, at O(1) cost per iteration. The ridge keeps the
Cholesky factor and its derivative finite when ``A`` is singular (noise-free
data, fewer than 9 matches, all weights zero).

Chart (5 unknowns, no gauge freedom): ``R = R_0 exp(delta)``,
``t = exp_{t_0}(B dt)`` (the sphere's exponential map) around a translation
origin ``t_0`` (:func:`epipolar_translation` or the smallest eigenvector of
``M(R_0)``, see ``raumvo_jax.f2f._solver.lm_solve``), with ``B`` (3x2) an
orthonormal basis of its tangent plane. ``t`` and ``-t`` give the same cost.

Conventions: ``f_a ~ R_a_b f_b + t_a_b`` (``T_a_b`` maps points of frame b to
frame a, see docs/INTERFACES.md); bearings in camera coordinates (unit vectors).
The public helpers (:func:`epipolar_moment`, :func:`moment_matrix`,
:func:`eigenvalue_cost`) are the cost in closed form, for checks.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax.geometry import so3

__all__ = ["epipolar_moment", "moment_matrix", "eigenvalue_cost"]

# Ridges ``mu`` of ``A + mu I`` relative to the mean eigenvalue ``trace(A) / 9``.
# The small one is used wherever its Cholesky factor is finite; it must exceed the
# rounding error of A's eigenvalues (in float32 a noise-free, rank-8 A's null
# eigenvalue comes out slightly negative, about -3e-8 at trace 1, so such pairs take
# the large ridge). Not the large one everywhere: the ridge adds the constant 2 mu
# to the cost, but to the Gauss-Newton model it adds curvature mu along the
# translation too, which on a pure rotation (no curvature of its own along t)
# slows LM down. Measurements: docs/notes/issue-14-f2f.md.
RIDGE_SMALL = 1e-7
RIDGE_LARGE_FLOAT32 = 1e-5

# Inverse-iteration steps of the epipolar translation origin (see epipolar_translation).
EPIPOLAR_ITERATIONS = 4

_LEVI_CIVITA = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[_i, _j, _k] = 1.0
    _LEVI_CIVITA[_i, _k, _j] = -1.0


def normal_map(rotation):
    """C (3, 9) with ``n = f_a x R f_b = C vec(f_a f_b^T)``: ``C[j, 3k+q] = sum_l eps_jkl R_lq``."""
    eps = jnp.asarray(_LEVI_CIVITA, rotation.dtype)
    return jnp.einsum("jkl,lq->jkq", eps, rotation).reshape(3, 9)


def epipolar_moment(bearings_a, bearings_b, weights):
    """``A = sum_i w_i vec(f_a f_b^T) vec(f_a f_b^T)^T``: (..., N, 3), (..., N, 3), (..., N) -> (..., 9, 9).

    The cost of any (R, t) is ``vec([t]_x R)^T A vec([t]_x R)`` (row-major vec).
    """
    phi = (bearings_a[..., :, :, None] * bearings_b[..., :, None, :]).reshape(bearings_a.shape[:-1] + (9,))
    return jnp.einsum("...n,...ni,...nj->...ij", weights, phi, phi)


def moment_matrix(bearings_a, bearings_b, rotation, weights):
    """``M(R) = sum_i w_i n_i n_i^T``, ``n_i = f_a,i x R f_b,i`` (direct, O(N)).

    (..., N, 3), (..., N, 3), (..., 3, 3), (..., N) -> (..., 3, 3). An
    independent reference for the compact form used by the solver.
    """
    rotated = jnp.einsum("...ij,...nj->...ni", rotation, bearings_b)
    normals = jnp.cross(bearings_a, rotated)
    return jnp.einsum("...n,...ni,...nj->...ij", weights, normals, normals)


def eigenvalue_cost(bearings_a, bearings_b, rotation, weights):
    """Kneip and Lynen's cost ``lambda_min(M(R))`` (direct, O(N)): (...) array."""
    return jnp.linalg.eigvalsh(moment_matrix(bearings_a, bearings_b, rotation, weights))[..., 0]


def moment_from_epipolar(A, rotation):
    """``M(R) = C A C^T`` (3, 3), symmetrised, from the epipolar moment A (9, 9) and R (3, 3)."""
    C = normal_map(rotation)
    M = C @ A @ C.T
    return 0.5 * (M + M.T)


def match_residuals(fa, fb, R, t):
    """Per-match residuals ``t . (f_a x R f_b)`` (N,) (weights not applied): (N, 3), (N, 3), (3, 3), (3,)."""
    return jnp.cross(fa, fb @ R.T) @ t


def tangent_basis(t):
    """Orthonormal (3, 2) basis of the plane orthogonal to unit ``t`` (3,)."""
    # Cross with the coordinate axis least aligned with t (never parallel).
    k = jnp.argmin(jnp.abs(t))
    axis = (jnp.arange(3) == k).astype(t.dtype)
    b1 = jnp.cross(t, axis)
    b1 = b1 / jnp.linalg.norm(b1)
    b2 = jnp.cross(t, b1)
    return jnp.stack([b1, b2], axis=-1)


def chart(y, R0, t0, basis):
    """Chart coordinates y (5,) -> (R (3, 3), unit t (3,)): ``R0 exp(y[:3])``, sphere exp map at t0.

    ``t = cos|v| t0 + sin|v|/|v| v`` with ``v = basis @ y[3:]``: every direction
    up to sign lies within pi/2 of t0, where this map is well conditioned (a
    gnomonic chart ``normalize(t0 + v)`` needs |v| -> inf for a start 90 degrees
    off and LM crawls there).
    """
    R = R0 @ so3.exp(y[:3])
    v = basis @ y[3:]
    theta2 = jnp.sum(v * v)
    small = theta2 < (1e-6 if v.dtype == jnp.float32 else 1e-12)
    theta2_safe = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(theta2_safe)
    cos = jnp.where(small, 1.0 - theta2 / 2.0 + theta2 * theta2 / 24.0, jnp.cos(theta))
    sinc = jnp.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, jnp.sin(theta) / theta)
    return R, cos * t0 + sinc * v


def residuals(y, args):
    """The 9 compact residuals ``L^T vec([t]_x R)`` of chart coordinates y (5,); args = (L, R0, t0, basis)."""
    L, R0, t0, basis = args
    R, t = chart(y, R0, t0, basis)
    E = so3.hat(t) @ R
    return L.T @ E.reshape(9)


def ridged_cholesky(A, setup):
    """Cholesky factor (9, 9) of ``A + mu I``: the small ridge where its factor is finite, else the large one.

    A: (9, 9) epipolar moment (normalised by the total weight). setup: identity or
    ``stop_gradient``, applied to ``mu``. The choice is probed on ``stop_gradient(A)``
    and the factor computed once with the chosen ridge, so that no NaN of a
    rejected factor can reach a gradient.
    """
    dtype = A.dtype
    eye9 = jnp.eye(9, dtype=dtype)
    mean = jnp.trace(A) / 9.0
    tiny = jnp.asarray(1e-12, dtype)
    mu = RIDGE_SMALL * mean + tiny
    if dtype == jnp.float32:
        probe = jnp.linalg.cholesky(jax.lax.stop_gradient(A + mu * eye9))
        mu = jnp.where(jnp.all(jnp.isfinite(probe)), mu, RIDGE_LARGE_FLOAT32 * mean + tiny)
    return jnp.linalg.cholesky(A + setup(mu) * eye9)


def epipolar_translation(L, E_start, fallback):
    """Translation direction (3,) of the linear (8-point) essential matrix, near ``E_start``.

    The unit ``vec(E)`` minimising ``vec(E)^T A vec(E)`` without the
    constraint ``E = [t]_x R`` is the smallest eigenvector of ``A``; it is
    approached by ``EPIPOLAR_ITERATIONS`` steps of inverse iteration with the
    Cholesky factor ``L`` (9, 9) of ``A + mu I`` from ``E_start`` (3, 3) (the
    best essential matrix at the start rotation; in a degenerate scene, e.g. a
    pure rotation with its 3-dimensional null space, the iteration stays near
    it). ``t`` is the left null vector of that ``E`` (``E^T t = 0``): the
    largest cross product of two of its columns. Falls back to ``fallback``
    (3,) if the result is not finite or ``E`` has rank < 2. Unit, sign arbitrary.
    """
    x = E_start.reshape(9)
    for _ in range(EPIPOLAR_ITERATIONS):
        x = jax.scipy.linalg.cho_solve((L, True), x)
        x = x / jnp.linalg.norm(x)
    # Columns of E = [t]_x R are orthogonal to t (the rows to R^T t).
    Et = x.reshape(3, 3).T
    crosses = jnp.stack([jnp.cross(Et[0], Et[1]), jnp.cross(Et[1], Et[2]), jnp.cross(Et[2], Et[0])])
    norms2 = jnp.sum(crosses * crosses, -1)
    k = jnp.argmax(norms2)
    n2 = norms2[k]
    usable = jnp.isfinite(n2) & (n2 > jnp.finfo(x.dtype).tiny / jnp.finfo(x.dtype).eps)
    t = crosses[k] / jnp.sqrt(jnp.where(usable, n2, jnp.ones_like(n2)))
    return jnp.where(usable, t, fallback)


def normalised_moment(A, weights):
    """The epipolar moment A (9, 9) divided by the total weight (``weights`` (N,), no gradient).

    A pair without weight gets a stand-in moment with distinct eigenvalues (trace 1),
    so that no derivative (eigh, Cholesky) meets a degenerate matrix.
    """
    dtype = A.dtype
    total = jnp.sum(weights)
    A = A / jnp.maximum(jax.lax.stop_gradient(total), jnp.asarray(1e-30, dtype))
    stand_in = jnp.diag(jnp.arange(1.0, 10.0, dtype=dtype)) / 45.0
    return jnp.where(total > 0, A, stand_in)
