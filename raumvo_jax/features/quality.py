"""Match quality against known two-view geometry (benchmarks and checks).

``fundamental_from_pose(T_a_b, K_a, K_b)`` and ``sampson_distance`` in float64
numpy. Convention: ``T_a_b`` maps points in camera b to camera a
(``f_a ~ R_a_b f_b + t_a_b``), so ``x_a^T F x_b = 0`` for a true match.
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.geometry import se3, so3

__all__ = ["fundamental_from_pose", "sampson_distance"]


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
