"""F2F's outputs: :class:`F2FResult` and its flags, computed at the solution of one pair."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from raumvo_jax.f2f import _cost
from raumvo_jax.geometry import so3

__all__ = ["F2FResult"]


class F2FResult(NamedTuple):
    """Batched result of :func:`solve_f2f` (every field has the batch axis B first).

    rotation: (B, 3, 3) ``R_a_b`` with ``f_a ~ R_a_b f_b + t_a_b``.
    log_rotation: (B, 3) its rotation vector (radians).
    translation: (B, 3) unit ``t_a_b`` direction (the eigenvector of the
        smallest eigenvalue), sign fixed by cheirality over all matches.
    min_eigenvalue: (B,) smallest eigenvalue of ``M(R)`` at the solution
        (``sum_i w_i (t . n_i)^2``, with the final robust weights if any).
    eigenvalue_ratio: (B,) smallest / middle eigenvalue of ``M(R)``: near 0
        for a well-posed translation, large (order 0.1-1) without translation
        (pure rotation) or in degenerate scenes.
    num_steps: (B,) int32 LM steps (summed over robust rounds).
    success: (B,) bool, strict: ``rotation_valid`` and ``translation_valid``.
    rotation_valid: (B,) bool: at least ``min_matches`` valid matches, the
        solver converged, all outputs and the start finite. A pure rotation
        (no translation) has a valid rotation but no valid translation.
    translation_valid: (B,) bool: ``rotation_valid`` and
        ``eigenvalue_ratio < max_eigenvalue_ratio``.
    num_valid: (B,) int32 matches with finite, non-zero bearings and weight > 0.
    """

    rotation: jax.Array
    log_rotation: jax.Array
    translation: jax.Array
    min_eigenvalue: jax.Array
    eigenvalue_ratio: jax.Array
    num_steps: jax.Array
    success: jax.Array
    rotation_valid: jax.Array
    translation_valid: jax.Array
    num_valid: jax.Array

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
    ratio = jnp.where(lam_mid > 0, evals[0] / jnp.where(lam_mid > 0, lam_mid, 1.0), jnp.ones_like(lam_mid))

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
    rotation_valid = ok & finite & start_finite & (num_valid >= min_matches)
    translation_valid = rotation_valid & (ratio < max_ratio) & (lam_mid > 0)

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
