"""F2F's input clean-up: argument checks, bad matches to weight 0, starts made rotations."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax.geometry import so3
from raumvo_jax.geometry._checks import check_trailing, is_concrete


def float_dtype(*arrays):
    """The floating result dtype of ``arrays`` (float32 for integer input)."""
    dt = jnp.result_type(*arrays)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.float32


def check_arguments(name, bearings_a, bearings_b, R_init, weights, *, adjoint, adjoints, max_steps, min_matches):
    """ValueError naming the argument unless shapes and options fit.

    bearings_a, bearings_b: (B, N, 3); R_init: (B, 3, 3); weights: (B, N) or None; adjoint one of
    ``adjoints``; max_steps and min_matches integers >= 1.
    """
    if adjoint not in adjoints:
        raise ValueError(f"{name}: argument 'adjoint' must be one of {adjoints}, got {adjoint!r}")
    if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise ValueError(f"{name}: argument 'max_steps' must be an integer >= 1, got {max_steps!r}")
    if not (isinstance(min_matches, (int, np.integer)) and min_matches >= 1):
        raise ValueError(f"{name}: argument 'min_matches' must be an integer >= 1, got {min_matches!r}")
    check_trailing(name, "bearings_a", bearings_a, (-1, 3), batch="B")
    check_trailing(name, "bearings_b", bearings_b, (-1, 3), batch="B")
    check_trailing(name, "R_init", R_init, (3, 3), batch="B")
    B, N = bearings_a.shape[:2]
    if tuple(bearings_b.shape) != (B, N, 3):
        raise ValueError(f"{name}: argument 'bearings_b' must have shape ({B}, {N}, 3) like 'bearings_a', got {tuple(bearings_b.shape)}")
    if R_init.shape[0] != B:
        raise ValueError(f"{name}: argument 'R_init' must have shape ({B}, 3, 3), got {tuple(R_init.shape)}")
    if weights is not None:
        check_trailing(name, "weights", weights, (-1,), batch="B")
        if tuple(weights.shape) != (B, N):
            raise ValueError(f"{name}: argument 'weights' must have shape ({B}, {N}), got {tuple(weights.shape)}")


def warn_not_rotations(name, R_init, stacklevel):
    """Warn (concrete input only) when some of the (B, 3, 3) ``R_init`` are finite but not rotations."""
    if not is_concrete(R_init):
        return
    R_np = np.asarray(R_init, np.float64)
    ortho = np.max(np.abs(np.swapaxes(R_np, -1, -2) @ R_np - np.eye(3)), axis=(-2, -1))
    bad = np.isfinite(ortho) & ((ortho > 1e-4) | (np.linalg.det(R_np) <= 0))
    if np.any(bad):
        warnings.warn(
            f"{name}: 'R_init' holds {int(bad.sum())} matrices that are not rotations; "
            "they are re-orthonormalised (nearest rotation)",
            stacklevel=stacklevel + 1,
        )


def sanitize(fa, fb, w):
    """Unit bearings (N, 3) twice, weights (N,) and valid (N,) bool, bad matches (non-finite, zero length, w <= 0) at weight 0.

    Bad entries are replaced by a harmless bearing before any arithmetic
    (so neither values nor gradients see a NaN), and their inputs get exactly
    zero gradient. Weights enter as ``where(w > 0, w, 0)``: padding (w = 0)
    has zero gradient with respect to its bearings and its weight.
    """
    dtype = fa.dtype
    tiny = jnp.asarray(1e-20, dtype)
    finite = jnp.all(jnp.isfinite(fa), -1) & jnp.all(jnp.isfinite(fb), -1) & jnp.isfinite(w)
    ez = jnp.zeros_like(fa).at[:, 2].set(1.0)
    fa0 = jnp.where(finite[:, None], fa, ez)
    fb0 = jnp.where(finite[:, None], fb, ez)
    na2, nb2 = jnp.sum(fa0 * fa0, -1), jnp.sum(fb0 * fb0, -1)
    valid = finite & (na2 > tiny) & (nb2 > tiny) & (w > 0)
    # One pass: normalise with the norms above (safe 1 where invalid), then select.
    one = jnp.ones_like(na2)
    fa1 = jnp.where(valid[:, None], fa0 / jnp.sqrt(jnp.where(valid, na2, one))[:, None], ez)
    fb1 = jnp.where(valid[:, None], fb0 / jnp.sqrt(jnp.where(valid, nb2, one))[:, None], ez)
    w1 = jnp.where(valid, w, jnp.zeros_like(w))
    return fa1, fb1, w1, valid


def sanitize_start(R):
    """A usable chart origin (3, 3) from any 3x3 start, and whether the start was finite (() bool).

    A rotation (orthonormality error below tolerance, det > 0) is used as is,
    so gradients reach it. Anything else finite is re-orthonormalised with
    ``so3.project_to_so3`` (nearest rotation; no gradient through the
    projection); a non-finite start is replaced by the identity and the solve
    is marked failed.
    """
    dtype = R.dtype
    finite = jnp.all(jnp.isfinite(R))
    eye = jnp.eye(3, dtype=dtype)
    R_f = jnp.where(finite, R, eye)
    tol = 1e-4 if dtype == jnp.float32 else 1e-9
    ortho = jnp.max(jnp.abs(R_f.T @ R_f - eye))
    is_rotation = (ortho < tol) & (jnp.linalg.det(R_f) > 0)
    projected = so3.project_to_so3(jax.lax.stop_gradient(jnp.where(is_rotation, eye, R_f)))
    return jnp.where(is_rotation, R_f, projected), finite
