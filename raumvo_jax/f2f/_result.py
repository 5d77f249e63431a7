"""F2F's outputs: :class:`F2FResult` and its flags, computed at the solution of one pair."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int

from raumvo_jax.f2f import _cost
from raumvo_jax.geometry import so3

__all__ = ["F2FResult"]

# Rounding floors of the moments, in units of eps * (total weight). The computed
# eigenvalues of a moment that is exactly zero (M(R) of a noise-free pure rotation) or
# exactly singular (A of a plane) come out within about 1 eps * total weight of zero
# (measured: docs/notes/issue-17-f2f.md): ZERO_FLOOR, with a margin, tells "exactly zero".
# It is applied to the moment of whitened bearings (:func:`_conditioned_spectrum`), whose
# small eigenvalues are not crushed by a narrow field of view: in A itself, accurate matches
# of a near-pure rotation can sit at the rounding level of an exact degeneracy
# (docs/notes/issue-23-f2f-flags.md). A translation direction whose
# eigenvalue gap is k times the rounding error is uncertain by about 1/k radians:
# DIRECTION_FLOOR = 64 keeps that below 1 degree.
ZERO_FLOOR = 8.0
DIRECTION_FLOOR = 64.0


class F2FResult(NamedTuple):
    """Batched result of :func:`solve_f2f` (every field has the batch axis B first).

    rotation: (B, 3, 3) ``R_a_b`` with ``f_a ~ R_a_b f_b + t_a_b``.
    log_rotation: (B, 3) its rotation vector (radians).
    translation: (B, 3) unit ``t_a_b`` direction (the eigenvector of the
        smallest eigenvalue), sign fixed by cheirality over all matches.
    min_eigenvalue: (B,) smallest eigenvalue of ``M(R)`` at the solution
        (``sum_i w_i (t . n_i)^2``, with the final robust weights if any).
    eigenvalue_ratio: (B,) smallest / middle eigenvalue of ``M(R)``, in [0, 1]:
        near 0 for a well-posed translation, large (order 0.1-1) without
        translation (pure rotation) or in degenerate scenes; 1 when the middle
        eigenvalue is not positive.
    num_steps: (B,) int32 LM steps (summed over robust rounds).
    success: (B,) bool, strict: ``rotation_valid`` and ``translation_valid``.
    rotation_valid: (B,) bool: at least ``min_matches`` valid matches, all
        outputs and the start finite, and the rotation determined: the solver
        converged, or, in a degenerate scene (``A`` with three zero eigenvalues:
        a plane or a pure rotation without noise, or fewer than 7 independent
        matches), the data fit a pure rotation (then it is valid even where LM
        ran to ``max_steps``; a plane seen with translation, where two motions
        fit exactly, is not valid).
    translation_valid: (B,) bool: ``rotation_valid``, the scene not degenerate,
        the middle eigenvalue of ``M(R)`` above the rounding floor (a pure
        rotation's translation is undefined) and
        ``eigenvalue_ratio < max_eigenvalue_ratio``.
    num_valid: (B,) int32 matches with finite, non-zero bearings and weight > 0.
    """

    rotation: Float[Array, "B 3 3"]
    log_rotation: Float[Array, "B 3"]
    translation: Float[Array, "B 3"]
    min_eigenvalue: Float[Array, " B"]
    eigenvalue_ratio: Float[Array, " B"]
    num_steps: Int[Array, " B"]
    success: Bool[Array, " B"]
    rotation_valid: Bool[Array, " B"]
    translation_valid: Bool[Array, " B"]
    num_valid: Int[Array, " B"]


def pair_result(fa, fb, A_final, w_final, R, t, ok, steps, *, num_valid, start_finite, min_matches, max_ratio):
    """The :class:`F2FResult` fields of one pair (no batch axis) at the solution ``(R, t)``.

    fa, fb: (N, 3) unit bearings; A_final: (9, 9) epipolar moment with the final
    weights w_final (N,) (not normalised); R: (3, 3), t: (3,) unit, from the last LM
    solve; ok: () bool, the solve converged; steps: () int LM steps; num_valid: ()
    int32 valid matches; start_finite: () bool; min_matches, max_ratio: see ``solve_f2f``.
    The translation's sign is fixed here by a cheirality vote. Failed solves come
    back with finite values and no gradient (a zero-weighted loss must not see NaN).
    """
    dtype = fa.dtype
    M = _cost.moment_from_epipolar(A_final, R)
    evals = jnp.linalg.eigvalsh(jax.lax.stop_gradient(M))
    lam_min = t @ M @ t  # = evals[0] at the optimum, differentiable
    lam_mid = evals[1]
    # The ratio of the two smallest eigenvalues, in [0, 1]: a rounding-negative
    # smallest eigenvalue counts as 0, and a pair whose middle one is not positive
    # (no translation information at all) gets 1.
    ratio = jnp.where(lam_mid > 0, jnp.maximum(evals[0], 0.0) / jnp.where(lam_mid > 0, lam_mid, 1.0), jnp.ones_like(lam_mid))
    ratio = jnp.clip(ratio, 0.0, 1.0)

    # Degenerate scenes: A with three zero eigenvalues (at the rounding level, ZERO_FLOOR),
    # as for a plane or a pure rotation (every E = [t]_x H fits, H the homography), or
    # too few independent matches. There the rotation is known only if the data are a
    # pure rotation. The three E_k = [e_k]_x R are orthogonal with |E_k|_F^2 = 2, so
    # trace M(R) = sum_k vec(E_k)^T A vec(E_k) >= 2 (a_1 + a_2 + a_3) (Ky Fan), with
    # equality when they span A's null space: within a factor 2 of that bound, R
    # explains the data as a pure rotation. Otherwise (a plane seen with translation)
    # two motions fit exactly and neither is flagged. In a degenerate scene this
    # replaces LM's convergence flag (on a pure rotation its translation coordinates
    # have no curvature and may wander until max_steps).
    # Whether A has three zero eigenvalues is asked of the whitened bearings' moment: the
    # rank is the same, but the rounding error is no longer of the order of the signal.
    unit = jnp.finfo(dtype).eps * jax.lax.stop_gradient(jnp.sum(w_final))
    a = jnp.maximum(jnp.linalg.eigvalsh(jax.lax.stop_gradient(A_final)), 0.0)
    degenerate = _conditioned_spectrum(fa, fb, w_final)[2] <= ZERO_FLOOR * unit
    pure_rotation = jnp.trace(jax.lax.stop_gradient(M)) <= 4.0 * jnp.sum(a[:3]) + ZERO_FLOOR * unit
    # The translation needs lam_mid above the rounding floor: below it the direction
    # of the smallest eigenvector is rounding noise (DIRECTION_FLOOR).
    observable = lam_mid > DIRECTION_FLOOR * unit

    # Cheirality: majority (weighted) vote over all matches on the sign of both depths.
    # With n = f_a x R f_b the depths' signs are those of (t x R f_b) . n and
    # -(f_a x t) . n; for unit bearings (Lagrange's identity) these are
    # t.f_a - c t.R f_b and c t.f_a - t.R f_b with c = f_a . R f_b: three dot
    # products per match instead of three cross products.
    Rs, ts = jax.lax.stop_gradient(R), jax.lax.stop_gradient(t)
    cos_ab = jnp.einsum("ni,ij,nj->n", fa, Rs, fb)
    t_fa = fa @ ts
    t_rfb = fb @ (Rs.T @ ts)
    depth_a = t_fa - cos_ab * t_rfb
    depth_b = cos_ab * t_fa - t_rfb
    vote = jnp.sum(w_final * (jnp.sign(depth_a) + jnp.sign(depth_b)))
    t = jnp.where(vote < 0, -t, t)

    finite = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t)) & jnp.isfinite(lam_min) & jnp.isfinite(ratio)
    rotation_valid = jnp.where(degenerate, pure_rotation, ok) & finite & start_finite & (num_valid >= min_matches)
    translation_valid = rotation_valid & ~degenerate & observable & (ratio < max_ratio)

    eye = jnp.eye(3, dtype=dtype)
    R = jnp.where(finite, R, eye)
    t = jnp.where(finite, t, jnp.zeros_like(t).at[2].set(1.0))
    R = jnp.where(rotation_valid, R, jax.lax.stop_gradient(R))
    t = jnp.where(translation_valid, t, jax.lax.stop_gradient(t))
    lam_min = jnp.where(jnp.isfinite(lam_min), lam_min, jnp.zeros_like(lam_min))
    lam_min = jnp.where(rotation_valid, lam_min, jax.lax.stop_gradient(lam_min))
    ratio = jnp.where(jnp.isfinite(ratio), ratio, jnp.ones_like(ratio))
    return F2FResult(
        rotation=R,
        log_rotation=so3.log(R),
        translation=t,
        min_eigenvalue=lam_min,
        eigenvalue_ratio=jax.lax.stop_gradient(ratio),
        num_steps=steps.astype(jnp.int32),
        success=translation_valid,
        rotation_valid=rotation_valid,
        translation_valid=translation_valid,
        num_valid=num_valid,
    )


def _whiten(bearings, weights):
    """(N, 3) unit bearings -> (N, 3) unit bearings ``C^{-1/2} f / |C^{-1/2} f|``, C their weighted second moment.

    For a camera's narrow field of view this is Hartley's normalisation of the image
    coordinates (the spread across the image scaled up to that along the axis), written
    without dividing by ``f_z``, so bearings of any direction are fine. A linear map of
    each view's bearings and a positive scale of each match leave the rank of the epipolar
    moment unchanged. C's eigenvalues are floored at a small fraction of its largest
    (bearings on one plane through the centre: rank-deficient A anyway).
    """
    C = jnp.einsum("n,ni,nj->ij", weights, bearings, bearings) / jnp.maximum(jnp.sum(weights), jnp.finfo(bearings.dtype).tiny)
    lam, V = jnp.linalg.eigh(C)
    lam = jnp.maximum(lam, jnp.finfo(bearings.dtype).eps * jnp.maximum(lam[-1], jnp.finfo(bearings.dtype).tiny))
    whitened = bearings @ (V / jnp.sqrt(lam)[None, :])
    norm = jnp.linalg.norm(whitened, axis=-1, keepdims=True)
    return whitened / jnp.where(norm > 0, norm, 1.0)


def _conditioned_spectrum(fa, fb, weights):
    """Eigenvalues (9,), ascending, of the epipolar moment of the whitened bearings (no gradient).

    fa, fb: (N, 3) unit bearings (zero rows for invalid matches, which have weight 0);
    weights: (N,). Their sum is the moment's trace, as for ``A`` itself.
    """
    fa, fb, weights = (jax.lax.stop_gradient(x) for x in (fa, fb, weights))
    moment = _cost.epipolar_moment(_whiten(fa, weights), _whiten(fb, weights), weights)
    return jnp.linalg.eigvalsh(moment)
