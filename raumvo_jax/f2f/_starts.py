"""F2F's start rotations: identity, the pose network's, the previous pair's (constant motion)."""

from __future__ import annotations

import jax.numpy as jnp

from raumvo_jax.geometry import so3
from raumvo_jax.geometry._checks import check_trailing

__all__ = ["identity_start", "rotation_start", "constant_motion_start"]


def identity_start(batch_size: int, dtype=jnp.float32):
    """(B, 3, 3) identity rotations: the "no prior" start."""
    return jnp.broadcast_to(jnp.eye(3, dtype=dtype), (int(batch_size), 3, 3))


def rotation_start(rotation_or_vector):
    """Start rotations from the pose network (or any given rotation).

    Accepts (B, 3, 3) rotation matrices, (B, 3) rotation vectors, or (B, 6)
    pose vectors ``[t, omega]`` (the pose network's output, docs/INTERFACES.md)
    -> (B, 3, 3).
    """
    x = jnp.asarray(rotation_or_vector)
    if x.ndim == 3 and x.shape[1:] == (3, 3):
        return x
    if x.ndim == 2 and x.shape[1] == 3:
        return so3.exp(x)
    if x.ndim == 2 and x.shape[1] == 6:
        return so3.exp(x[:, 3:])
    raise ValueError(
        f"f2f.rotation_start: argument 'rotation_or_vector' must have shape (B, 3, 3), (B, 3) or (B, 6), got {tuple(x.shape)}"
    )


def constant_motion_start(previous_rotation, previous_valid=None, fallback=None):
    """Constant-motion start: the previous pair's rotation where it was valid.

    previous_rotation: (B, 3, 3) (e.g. ``F2FResult.rotation`` of the pair
    before); previous_valid: (B,) bool or None (all valid); fallback: (B, 3, 3)
    used where the previous one is not valid (default identity) -> (B, 3, 3).
    """
    prev = jnp.asarray(previous_rotation)
    check_trailing("f2f.constant_motion_start", "previous_rotation", prev, (3, 3), batch="B")
    if fallback is None:
        fallback = identity_start(prev.shape[0], prev.dtype)
    if previous_valid is None:
        return prev
    return jnp.where(jnp.asarray(previous_valid)[:, None, None], prev, jnp.asarray(fallback, prev.dtype))
