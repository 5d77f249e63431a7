"""Match quality against known two-view geometry (benchmarks and checks).

``fundamental_from_pose(T_a_b, K_a, K_b)`` and ``sampson_distance`` in float64
numpy. Convention: ``T_a_b`` maps points in camera b to camera a
(``f_a ~ R_a_b f_b + t_a_b``), so ``x_a^T F x_b = 0`` for a true match.

``match_quality(matches, T_a_b, K) -> dict``: confident matches, their fraction within 1 px
Sampson distance, and plain F2F's rotation error on them (the matcher tests, benchmarks and
experiments score real pairs read by ``data.read_frame_pair`` with it).
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.geometry import se3, so3

__all__ = ["fundamental_from_pose", "sampson_distance", "match_quality"]


def fundamental_from_pose(T_a_b, K_a, K_b) -> np.ndarray:
    """(3, 3) fundamental matrix ``K_a^-T [t]x R K_b^-1`` of ``T_a_b`` (4, 4)."""
    T_a_b = np.asarray(T_a_b, np.float64)
    essential = so3.hat(se3.translation(T_a_b)) @ se3.rotation(T_a_b)
    return np.linalg.inv(np.asarray(K_a, np.float64)).T @ essential @ np.linalg.inv(np.asarray(K_b, np.float64))


def sampson_distance(keypoints_a, keypoints_b, F) -> np.ndarray:
    """Sampson (first-order geometric) distance in pixels, (N,).

    keypoints_a, keypoints_b: (N, 2) pixels; F: (3, 3) with ``x_a^T F x_b = 0``.
    Returns ``|x_a^T F x_b| / sqrt((F x_b)_1^2 + (F x_b)_2^2 + (F^T x_a)_1^2 + (F^T x_a)_2^2)``.
    """
    a = np.asarray(keypoints_a, np.float64)
    b = np.asarray(keypoints_b, np.float64)
    if a.ndim != 2 or a.shape[1] != 2 or b.shape != a.shape:
        raise ValueError(f"sampson_distance: keypoints must both be (N, 2), got {a.shape} and {b.shape}")
    xa = np.concatenate([a, np.ones_like(a[:, :1])], 1)
    xb = np.concatenate([b, np.ones_like(b[:, :1])], 1)
    F = np.asarray(F, np.float64)
    Fxb = xb @ F.T
    Ftxa = xa @ F
    numerator = np.abs(np.sum(xa * Fxb, 1))
    denominator = np.sqrt(Fxb[:, 0] ** 2 + Fxb[:, 1] ** 2 + Ftxa[:, 0] ** 2 + Ftxa[:, 1] ** 2)
    return numerator / np.maximum(denominator, 1e-300)


def match_quality(matches, T_a_b, K, *, confidence: float = 0.9, max_sampson_px: float = 1.0) -> dict:
    """How well ``matches`` (a ``features.Matches``, pixels of the images K belongs to) fit the
    true two-view geometry ``T_a_b``.

    Returns a dict: ``matches`` (all), ``confident`` (confidence >= ``confidence``),
    ``inlier_fraction`` (of the confident ones, Sampson distance < ``max_sampson_px``; NaN with
    none), ``f2f_rotation_error_deg``: the angle between plain F2F's rotation (``robust=None``, the
    paper's; identity start, float32, unweighted confident matches) and ``T_a_b``'s, NaN with
    fewer than 8 confident matches.
    """
    import jax.numpy as jnp

    from raumvo_jax import f2f
    from raumvo_jax.f2f.synthetic import rotation_error_deg
    from raumvo_jax.geometry import camera

    keep = np.asarray(matches.confidence) >= confidence
    pa = np.asarray(matches.keypoints_a, np.float64)[keep]
    pb = np.asarray(matches.keypoints_b, np.float64)[keep]
    d = sampson_distance(pa, pb, fundamental_from_pose(T_a_b, K, K))
    n = int(keep.sum())
    rotation_error = float("nan")
    if n >= 8:
        fa = camera.bearings_from_pixels(pa[None], np.asarray(K)[None])
        fb = camera.bearings_from_pixels(pb[None], np.asarray(K)[None])
        result = f2f.solve_f2f(jnp.asarray(fa, jnp.float32), jnp.asarray(fb, jnp.float32),
                               jnp.eye(3, dtype=jnp.float32)[None], adjoint="stop")
        rotation_error = float(rotation_error_deg(np.asarray(result.rotation[0], np.float64),
                                                  se3.rotation(np.asarray(T_a_b, np.float64))))
    return {"matches": int(matches.confidence.shape[0]), "confident": n,
            "inlier_fraction": float(np.mean(d < max_sampson_px)) if n else float("nan"),
            "f2f_rotation_error_deg": rotation_error}
