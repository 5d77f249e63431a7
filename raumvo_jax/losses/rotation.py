"""Residual rotation loss (paper eq. 10): L1 between F2F's and the pose network's so(3) vectors."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

__all__ = ["rotation_loss"]


def rotation_loss(omega_network: Float[Array, "*pairs 3"], omega_f2f: Float[Array, "*pairs 3"],
                  success: Bool[Array, "*pairs"], *, stop_target: bool = True) -> Float[Array, ""]:
    """``sum_pairs success * |omega_f2f - omega_network|_1 / max(sum success, 1)``.

    omega_network: (..., 3) the pose network's rotation vectors (radians);
    omega_f2f: (..., 3) ``log(R_F2F)`` of the same pairs; success: (...,) bool
    (the pairs to supervise: the train step passes F2F's ``rotation_valid``). ``stop_target`` treats F2F as a fixed
    target (the adjoint ``stop``); with ``False`` gradients reach F2F's
    inputs through its solve. Returns a scalar (0 when no pair succeeded).
    """
    if omega_network.shape != omega_f2f.shape or omega_network.shape[-1] != 3:
        raise ValueError(
            f"rotation_loss: 'omega_network' {tuple(omega_network.shape)} and 'omega_f2f' {tuple(omega_f2f.shape)} "
            "must share a shape (..., 3)"
        )
    if success.shape != omega_network.shape[:-1]:
        raise ValueError(f"rotation_loss: 'success' must have shape {omega_network.shape[:-1]}, got {success.shape}")
    target = jax.lax.stop_gradient(omega_f2f) if stop_target else omega_f2f
    # Failed solves may hold NaN: select, do not multiply (0 * NaN = NaN, also in the gradient).
    target = jnp.where(success[..., None], target, omega_network)
    per_pair = jnp.sum(jnp.abs(target - omega_network), axis=-1)
    mask = success.astype(per_pair.dtype)
    return jnp.sum(per_pair * mask) / jnp.maximum(jnp.sum(mask), 1.0)
