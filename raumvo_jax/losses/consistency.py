"""Bian et al.'s depth consistency (paper eq. 7) from :func:`raumvo_jax.warping.inverse_warp`."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

__all__ = ["depth_consistency_loss"]


def depth_consistency_loss(computed_depth: Float[Array, "*batch H W 1"], projected_depth: Float[Array, "*batch H W 1"],
                           valid: Bool[Array, "*batch H W 1"]) -> Float[Array, ""]:
    """Mean over valid pixels of ``|D_ab - D_b| / (D_ab + D_b)``.

    computed_depth: (..., H, W, 1) depth of each target point in the source
    camera (``Warp.computed_depth``); projected_depth: same shape, the source
    depth map sampled at the projections (``Warp.projected_depth``); valid:
    same shape, bool (``Warp.valid``). Leading axes (sources, batch) are
    pooled. Returns a scalar in [0, 1) (0 when no pixel is valid).
    """
    if computed_depth.shape != projected_depth.shape or computed_depth.shape != valid.shape:
        raise ValueError(
            "depth_consistency_loss: 'computed_depth', 'projected_depth' and 'valid' must share a shape, got "
            f"{tuple(computed_depth.shape)}, {tuple(projected_depth.shape)}, {tuple(valid.shape)}"
        )
    mask = valid.astype(computed_depth.dtype)
    # Invalid pixels may hold depth clamped near 0: keep the division harmless there.
    denominator = jnp.where(valid, computed_depth + projected_depth, 1.0)
    diff = jnp.abs(computed_depth - projected_depth) / denominator
    return jnp.sum(diff * mask) / jnp.maximum(jnp.sum(mask), 1.0)
