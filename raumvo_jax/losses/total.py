"""View-synthesis losses of a triplet batch from network outputs, and their weighted total.

:func:`triplet_losses` takes what the networks produced (target disparity,
depths, pose vectors of the pairs (t-1, t) and (t, t+1)) and returns every loss
term; :func:`total_loss` weighs them. Pure functions of arrays: the train step
runs the networks and F2F and passes their outputs here.

Pose convention (docs/INTERFACES.md): ``pose_vectors[:, 0]`` is ``[t, omega]``
of ``T_(t-1)_t`` (used as is to warp source t-1 into t) and
``pose_vectors[:, 1]`` of ``T_t_(t+1)`` (inverted to warp source t+1 into t).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, PRNGKeyArray

from raumvo_jax.geometry import se3
from raumvo_jax.losses.consistency import depth_consistency_loss
from raumvo_jax.losses.photometric import photometric_loss
from raumvo_jax.losses.rotation import rotation_loss
from raumvo_jax.losses.smoothness import smoothness_loss
from raumvo_jax.warping import inverse_warp

__all__ = ["triplet_losses", "total_loss", "source_poses", "LOSS_TERMS"]

LOSS_TERMS = ("photometric", "smoothness", "consistency", "rotation")


def source_poses(pose_vectors: Float[Array, "B 2 6"]) -> Float[Array, "2 B 4 4"]:
    """``T_source_target`` (2, B, 4, 4) for sources (t-1, t+1) from pose vectors (B, 2, 6)."""
    if pose_vectors.ndim != 3 or pose_vectors.shape[1:] != (2, 6):
        raise ValueError(f"source_poses: 'pose_vectors' must have shape (B, 2, 6), got {tuple(pose_vectors.shape)}")
    T_prev_t = se3.from_pose_vector(pose_vectors[:, 0])
    T_next_t = se3.from_pose_vector(pose_vectors[:, 1], invert=True)
    return jnp.stack([T_prev_t, T_next_t])


def triplet_losses(images: Float[Array, "B 3 H W C"], target_disparity: Float[Array, "B H W 1"],
                   target_depth: Float[Array, "B H W 1"], pose_vectors: Float[Array, "B 2 6"],
                   K: Float[Array, "B 3 3"], *, source_depths: Float[Array, "B 2 H W 1"] | None = None,
                   omega_f2f: Float[Array, "B 2 3"] | None = None, f2f_success: Bool[Array, "B 2"] | None = None,
                   stop_f2f: bool = True, ssim_weight: float = 0.85, automask: bool = False,
                   rng: PRNGKeyArray | None = None) -> dict[str, Float[Array, ""]]:
    """Loss terms of B triplets.

    images: (B, 3, H, W, 3) frames (t-1, t, t+1) in [0, 1] (un-augmented);
    target_disparity, target_depth: (B, H, W, 1) of frame t (sigmoid disparity, metres);
    pose_vectors: (B, 2, 6) ``[t, omega]`` of ``T_(t-1)_t`` and ``T_t_(t+1)``;
    K: (B, 3, 3) pixels; source_depths: optional (B, 2, H, W, 1) depths of t-1 and
    t+1 (needed for ``consistency``); omega_f2f: optional (B, 2, 3) F2F
    ``log(R_a_b)`` of both pairs with f2f_success (B, 2) bool (needed for
    ``rotation``).

    Returns a dict with ``photometric``, ``smoothness`` and, when their inputs
    are given, ``consistency`` and ``rotation`` (scalars), plus
    ``automask_fraction`` (fraction of pixels kept).
    """
    if images.ndim != 5 or images.shape[1] != 3:
        raise ValueError(f"triplet_losses: 'images' must have shape (B, 3, H, W, C), got {tuple(images.shape)}")
    b, _, h, w, _ = images.shape
    for name, x in (("target_disparity", target_disparity), ("target_depth", target_depth)):
        if x.shape != (b, h, w, 1):
            raise ValueError(f"triplet_losses: '{name}' must have shape {(b, h, w, 1)}, got {tuple(x.shape)}")
    T_source_target = source_poses(pose_vectors)
    target = images[:, 1]
    sources = jnp.stack([images[:, 0], images[:, 2]])
    warped, computed, projected, valid = [], [], [], []
    for s in range(2):
        warp = inverse_warp(sources[s], target_depth, T_source_target[s], K,
                            source_depth=None if source_depths is None else source_depths[:, s])
        warped.append(warp.image)
        if source_depths is not None:
            computed.append(warp.computed_depth)
            projected.append(warp.projected_depth)
            valid.append(warp.valid)
    photometric, _, mask = photometric_loss(jnp.stack(warped), target, sources, ssim_weight=ssim_weight,
                                            automask=automask, rng=rng)
    terms = {
        "photometric": photometric,
        "smoothness": smoothness_loss(target_disparity, target),
        "automask_fraction": jnp.mean(mask),
    }
    if source_depths is not None:
        terms["consistency"] = depth_consistency_loss(jnp.stack(computed), jnp.stack(projected), jnp.stack(valid))
    if omega_f2f is not None:
        if f2f_success is None:
            raise ValueError("triplet_losses: 'omega_f2f' needs 'f2f_success'")
        terms["rotation"] = rotation_loss(pose_vectors[..., 3:], omega_f2f, f2f_success, stop_target=stop_f2f)
    return terms


def total_loss(terms: Mapping[str, Float[Array, ""]], weights: Mapping[str, float]) -> Float[Array, ""] | float:
    """``sum_k weights[k] * terms[k]`` over the terms with a nonzero weight.

    A weighted term missing from ``terms`` is an error (its inputs were not
    computed); unknown weight names are an error too.
    """
    unknown = set(weights) - set(LOSS_TERMS)
    if unknown:
        raise ValueError(f"total_loss: unknown loss weights {sorted(unknown)} (known: {', '.join(LOSS_TERMS)})")
    total = 0.0
    for name in LOSS_TERMS:
        weight = float(weights.get(name, 0.0))
        if weight == 0.0:
            continue
        if name not in terms:
            raise ValueError(f"total_loss: weight of '{name}' is {weight} but the term was not computed")
        total = total + weight * terms[name]
    return total
