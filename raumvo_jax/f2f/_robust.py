"""Outlier handling for F2F's robust mode: a batched 8-point consensus and Sampson weights.

Why: with 10-30% uniform outliers and a random translation direction, IRLS
started from the plain least-squares solution converges to a biased fixed
point (the plain solution, and even the translation at the true rotation, is
corrupted; a residual scale from the median stays inflated). A consensus step
finds the inliers first, without any start: K minimal 8-match samples, each
giving an essential-matrix hypothesis (the null vector of its 8 epipolar
rows), scored in one pass over all matches (MSAC: truncated squared Sampson
error), the best one refined on its inliers (local optimisation). The F2F
solve then runs on those inliers and reweights with a kernel of the Sampson
error at a fixed, noise-derived scale.

Everything is a fixed-shape array program (vmap and jit clean); samples are a
constant table (reproducible, no RNG state). All of it is ``stop_gradient``:
the solver differentiates the weighted least-squares problem at the final
weights.

Units: the Sampson error of unit bearings is an angle (radians, to first
order): about pixel error / focal length.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax.geometry import so3

SAMPLE_SIZE = 8


@functools.lru_cache(maxsize=None)
def _sample_keys(num_hypotheses: int, num_matches: int, seed: int) -> np.ndarray:
    """(K, N) constant random keys: hypothesis k uses the 8 valid matches with the largest keys."""
    return np.random.default_rng(seed).random((num_hypotheses, num_matches)).astype(np.float32)


def epipolar_rows(fa, fb):
    """phi_i = vec(f_a f_b^T) (row-major): (..., N, 3), (..., N, 3) -> (..., N, 9); ``phi . vec(E) = f_a^T E f_b``."""
    return (fa[..., :, :, None] * fb[..., :, None, :]).reshape(fa.shape[:-1] + (9,))


def null_vector(rows):
    """Unit null vector of (..., 8, 9) rows by Householder QR of their transpose -> (..., 9).

    The last column of Q in ``rows^T = Q R``. Elementwise ops only (eight
    reflections), so thousands of them vectorise; a batched LAPACK ``eigh``
    costs ~10 us per 9x9 matrix here.
    """
    dtype = rows.dtype
    X = jnp.swapaxes(rows, -1, -2)  # (..., 9, 8)
    lead = rows.shape[:-2]
    index = jnp.broadcast_to(jnp.arange(9), lead + (9,))
    reflectors = []
    for k in range(SAMPLE_SIZE):
        x = jnp.where(index >= k, X[..., :, k], jnp.zeros_like(X[..., :, k]))
        norm = jnp.sqrt(jnp.sum(x * x, -1, keepdims=True))
        sign = jnp.where(x[..., k : k + 1] >= 0, 1.0, -1.0).astype(dtype)
        v = x + (index == k).astype(dtype) * (sign * norm)
        vv = jnp.sum(v * v, -1, keepdims=True)
        scale = jnp.where(vv > 0, 2.0 / jnp.where(vv > 0, vv, 1.0), 0.0).astype(dtype)
        X = X - (scale * v)[..., :, None] * jnp.sum(v[..., :, None] * X, -2, keepdims=True)
        reflectors.append((v, scale))
    q = (index == 8).astype(dtype)
    for v, scale in reversed(reflectors):
        q = q - scale * jnp.sum(v * q, -1, keepdims=True) * v
    return q


def sampson_terms(fa, fb, E):
    """Epipolar residuals and their squared gradient norms for K hypotheses.

    fa, fb: (N, 3) unit bearings; E: (K, 3, 3) -> r, d: (K, N) with
    ``r = f_a^T E f_b`` and ``d = |P_a E f_b|^2 + |P_b E^T f_a|^2``
    (``P = I - f f^T``, the tangent planes of the bearings), i.e.
    ``|E f_b|^2 + |E^T f_a|^2 - 2 r^2``. The Sampson error (radians, to first
    order the angular distance to the epipolar geometry) is ``|r| / sqrt(d)``.
    ``|E f_b|^2 = vec(E^T E) . vec(f_b f_b^T)``: three (K, 9) x (9, N)
    products instead of (K, N, 3) intermediates (5-10x faster on CPU here).
    """
    k = E.shape[0]
    Et = jnp.swapaxes(E, -1, -2)
    r = E.reshape(k, 9) @ epipolar_rows(fa, fb).T
    norm_b = (Et @ E).reshape(k, 9) @ epipolar_rows(fb, fb).T
    norm_a = (E @ Et).reshape(k, 9) @ epipolar_rows(fa, fa).T
    return r, norm_b + norm_a - 2.0 * r * r


def sampson_normalisation(d, valid):
    """Weights ``1 / d`` (N,) that turn F2F's algebraic residual into the Sampson error.

    Without them an outlier at a large disparity (large ``d``) dominates the
    least-squares fit. ``d`` is floored at 1% of its median over the valid
    matches (a match at the epipole has ``d -> 0``).
    """
    floor = jnp.maximum(1e-2 * masked_median(d, valid), jnp.asarray(1e-20, d.dtype))
    return jnp.where(valid, 1.0 / jnp.maximum(d, floor), 0.0)


def masked_median(x, valid):
    """Median of ``x`` (N,) over ``valid`` entries (lower median); 1 if none."""
    n = jnp.sum(valid)
    big = jnp.asarray(jnp.finfo(x.dtype).max, x.dtype)
    s = jnp.sort(jnp.where(valid, x, big))
    k = jnp.clip((n - 1) // 2, 0, x.shape[0] - 1)
    return jnp.where(n > 0, s[k], jnp.ones((), x.dtype))


def sampson_parts(fa, fb, R, t):
    """(r, d) of :func:`sampson_terms` (N,) each for ``E = [t]_x R``: (N, 3), (N, 3), (3, 3), (3,)."""
    r, d = sampson_terms(fa, fb, (so3.hat(t) @ R)[None])
    return r[0], d[0]


def rotation_from_essential(E, fa, fb, inliers):
    """The rotation of ``E`` (3, 3) that puts the inliers in front of both cameras.

    ``E = U diag(1, 1, 0) V^T`` gives two rotations ``U W V^T``, ``U W^T V^T``
    (the "twisted pair") and ``t = +-u_3``; the right rotation has both depths
    of (nearly) every inlier of one sign (the sign of t is fixed later), the
    twisted one splits them. Score: |sum of depth signs| over the inliers.
    """
    U, _, Vt = jnp.linalg.svd(E)
    U = U * jnp.where(jnp.linalg.det(U) < 0, -1.0, 1.0).astype(E.dtype)
    Vt = Vt * jnp.where(jnp.linalg.det(Vt) < 0, -1.0, 1.0).astype(E.dtype)
    W = jnp.asarray([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], E.dtype)
    t = U[:, 2]
    inl = inliers.astype(E.dtype)

    def vote(R):
        rotated = fb @ R.T
        normals = jnp.cross(fa, rotated)
        depth_a = jnp.sum(jnp.cross(t, rotated) * normals, -1)
        depth_b = -jnp.sum(jnp.cross(fa, t) * normals, -1)
        return jnp.abs(jnp.sum(inl * (jnp.sign(depth_a) + jnp.sign(depth_b))))

    R1, R2 = U @ W @ Vt, U @ W.T @ Vt
    return jnp.where(vote(R1) >= vote(R2), R1, R2)


class Consensus(NamedTuple):
    """What :func:`consensus` finds for one pair (all ``stop_gradient``).

    inliers: (N,) bool, Sampson error below the threshold under ``essential``.
    normalisation: (N,) :func:`sampson_normalisation` under ``essential``.
    essential: (3, 3) the best hypothesis after local optimisation (unit Frobenius norm).
    rotation: (3, 3) its rotation (:func:`rotation_from_essential`).
    """

    inliers: jax.Array
    normalisation: jax.Array
    essential: jax.Array
    rotation: jax.Array


def consensus(fa, fb, valid, *, num_hypotheses, threshold, refinements, starts, seed=0) -> Consensus:
    """Inliers and a start rotation of one pair from a batched 8-point consensus.

    MSAC over ``num_hypotheses`` minimal samples (the 8 valid matches with the
    largest constant random keys per hypothesis: distinct, reproducible),
    then ``refinements`` rounds of local optimisation of the ``starts`` best
    (8-point on the current inliers, Sampson-normalised, kept if the score
    improves); the best after that wins.

    fa, fb: (N, 3) unit bearings; valid: (N,) bool (padding False).
    threshold: Sampson error (radians) separating inliers; the score of a
    hypothesis is ``sum_i min(e_i^2, threshold^2)`` over valid matches.
    """
    fa, fb = jax.lax.stop_gradient(fa), jax.lax.stop_gradient(fb)
    dtype = fa.dtype
    n = fa.shape[0]
    thr2 = jnp.asarray(threshold * threshold, dtype)
    phi = epipolar_rows(fa, fb)  # (N, 9)
    keys = jnp.asarray(_sample_keys(num_hypotheses, n, seed))
    keys = jnp.where(valid[None, :], keys, -1.0)
    _, idx = jax.lax.top_k(keys, SAMPLE_SIZE)  # (K, 8) distinct valid matches
    E = null_vector(phi[idx]).reshape(-1, 3, 3)
    tiny = jnp.asarray(1e-30, dtype)

    def errors(E):
        r, d = sampson_terms(fa, fb, E)
        return r * r / jnp.maximum(d, tiny), d

    def score(err2):
        return jnp.sum(jnp.where(valid, jnp.minimum(err2, thr2), 0.0), -1)

    err2, d = errors(E)  # (K, N)
    scores = score(err2)
    # Local optimisation from the best few hypotheses, not only the best: a
    # noisy minimal sample a degree off is a fixed point of its own refit
    # (it keeps only part of the inliers), and one of the next best usually
    # converges to the right one.
    _, top = jax.lax.top_k(-scores, min(starts, num_hypotheses))
    carry = (E[top], err2[top], d[top], scores[top])

    def refine(carry, _):
        E_c, err2_c, d_c, score_c = carry
        weights = (err2_c < thr2) * jax.vmap(sampson_normalisation, (0, None))(d_c, valid)
        A = jnp.einsum("mn,ni,nj->mij", weights, phi, phi)
        E_n = jnp.linalg.eigh(A)[1][:, :, 0].reshape(-1, 3, 3)
        err2_n, d_n = errors(E_n)
        score_n = score(err2_n)
        better = score_n < score_c
        pick = lambda a, b: jnp.where(better.reshape(better.shape + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
        return (pick(E_n, E_c), pick(err2_n, err2_c), pick(d_n, d_c), pick(score_n, score_c)), None

    if refinements > 0:
        carry, _ = jax.lax.scan(refine, carry, None, length=refinements)
    best = jnp.argmin(carry[3])
    E_best, err2_best, d_best = carry[0][best], carry[1][best], carry[2][best]
    inliers = valid & (err2_best < thr2)
    out = Consensus(inliers, sampson_normalisation(d_best, valid), E_best, rotation_from_essential(E_best, fa, fb, inliers))
    return jax.tree_util.tree_map(jax.lax.stop_gradient, out)
