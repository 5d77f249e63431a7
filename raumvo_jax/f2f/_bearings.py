"""Pixel matches -> unit bearing vectors and match weights for F2F."""

from __future__ import annotations

from jaxtyping import ArrayLike, Float, Shaped

from raumvo_jax.geometry import camera
from raumvo_jax.geometry._checks import check_trailing, namespace

__all__ = ["bearings_from_matches", "weights_from_confidence"]


def bearings_from_matches(keypoints: Float[ArrayLike, "B N 2"], K: Float[ArrayLike, "B 3 3"]) -> Float[ArrayLike, "B N 3"]:
    """Unit bearing vectors ``normalize(K^-1 [u, v, 1])`` of matched keypoints.

    keypoints: (B, N, 2) pixels ``(u, v)`` (pixel centres at integers, see
    ``raumvo_jax.geometry.camera``); K: (B, 3, 3) intrinsics in pixels of that
    image -> (B, N, 3) unit vectors in the camera frame (x right, y down, z
    forward). Differentiable in both arguments; numpy in, numpy out.
    """
    check_trailing("f2f.bearings_from_matches", "keypoints", keypoints, (-1, 2), batch="B")
    check_trailing("f2f.bearings_from_matches", "K", K, (3, 3), batch="B")
    return camera.bearings_from_pixels(keypoints, K, normalize=True)


def weights_from_confidence(confidence: Shaped[ArrayLike, "*batch N"], threshold: float = 0.9) -> Float[ArrayLike, "*batch N"]:
    """Binary match weights: 1 where ``confidence > threshold`` (the paper's 0.9), else 0.

    confidence: (..., N) in [0, 1], padding given confidence 0 -> weights of
    the same shape and floating dtype (float32 for integer or bool input).
    Non-finite confidences get weight 0.
    """
    if not 0.0 <= float(threshold) <= 1.0:
        raise ValueError(f"f2f.weights_from_confidence: argument 'threshold' must lie in [0, 1], got {threshold}")
    xp = namespace(confidence)
    c = xp.asarray(confidence)
    dtype = c.dtype if xp.issubdtype(c.dtype, xp.floating) else xp.float32
    keep = xp.isfinite(c) & (c > threshold)
    return keep.astype(dtype)
