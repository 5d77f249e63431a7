"""Edge-aware first-order smoothness of mean-normalised disparity (paper eq. 6, Monodepth2)."""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

__all__ = ["smoothness_loss"]


def smoothness_loss(disparity: Float[Array, "B H W 1"], image: Float[Array, "B H W C"]) -> Float[Array, ""]:
    """``mean |dx d*| exp(-|dx I|) + mean |dy d*| exp(-|dy I|)`` with ``d* = d / mean(d)``.

    disparity: (B, H, W, 1); image: (B, H, W, C) the target frame in [0, 1];
    image gradients are averaged over channels; the mean of ``d`` is per image
    (Monodepth2 adds 1e-7 to it). Returns a scalar.
    """
    if disparity.ndim != 4 or disparity.shape[-1] != 1 or disparity.shape[:3] != image.shape[:3]:
        raise ValueError(
            f"smoothness_loss: 'disparity' must have shape (B, H, W, 1) matching 'image' {tuple(image.shape)}, "
            f"got {tuple(disparity.shape)}"
        )
    d = disparity / (jnp.mean(disparity, axis=(1, 2, 3), keepdims=True) + 1e-7)
    grad_d_x = jnp.abs(d[:, :, :-1] - d[:, :, 1:])
    grad_d_y = jnp.abs(d[:, :-1] - d[:, 1:])
    grad_i_x = jnp.mean(jnp.abs(image[:, :, :-1] - image[:, :, 1:]), axis=-1, keepdims=True)
    grad_i_y = jnp.mean(jnp.abs(image[:, :-1] - image[:, 1:]), axis=-1, keepdims=True)
    return jnp.mean(grad_d_x * jnp.exp(-grad_i_x)) + jnp.mean(grad_d_y * jnp.exp(-grad_i_y))
