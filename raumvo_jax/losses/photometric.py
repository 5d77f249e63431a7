"""Photometric reprojection loss (paper eq. 5, Monodepth2's SSIM + L1, per-pixel minimum).

All images NHWC float32 in [0, 1]. Per-pixel error
``alpha * clip((1 - SSIM) / 2, 0, 1) + (1 - alpha) * |x - y|`` averaged over
channels, with Monodepth2's SSIM: reflection padding by 1, 3x3 mean windows,
C1 = 0.01^2, C2 = 0.03^2.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

__all__ = ["ssim_dissimilarity", "reprojection_error", "photometric_loss"]

_C1 = 0.01**2
_C2 = 0.03**2


def _mean3x3(x):
    """3x3 box mean of an already padded (B, H+2, W+2, C) map -> (B, H, W, C).

    Separable sums of shifted slices: two passes of 3 adds, cheaper on the CPU
    than ``reduce_window`` and with a simple backward pass.
    """
    rows = x[:, :-2] + x[:, 1:-1] + x[:, 2:]
    return (rows[:, :, :-2] + rows[:, :, 1:-1] + rows[:, :, 2:]) * (1.0 / 9.0)


def ssim_dissimilarity(x, y):
    """Monodepth2's ``SSIM`` module: ``clip((1 - SSIM(x, y)) / 2, 0, 1)`` per pixel and channel.

    x, y: (B, H, W, C) -> (B, H, W, C).
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ssim_dissimilarity: 'x' {tuple(x.shape)} and 'y' {tuple(y.shape)} must be equal (B, H, W, C)")
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    xp = jnp.pad(x, pad, mode="reflect")
    yp = jnp.pad(y, pad, mode="reflect")
    mu_x = _mean3x3(xp)
    mu_y = _mean3x3(yp)
    sigma_x = _mean3x3(xp * xp) - mu_x * mu_x
    sigma_y = _mean3x3(yp * yp) - mu_y * mu_y
    sigma_xy = _mean3x3(xp * yp) - mu_x * mu_y
    numerator = (2 * mu_x * mu_y + _C1) * (2 * sigma_xy + _C2)
    denominator = (mu_x * mu_x + mu_y * mu_y + _C1) * (sigma_x + sigma_y + _C2)
    return jnp.clip((1 - numerator / denominator) / 2, 0.0, 1.0)


def reprojection_error(predicted, target, ssim_weight: float = 0.85):
    """Per-pixel photometric error (B, H, W, 1) between two (B, H, W, C) images."""
    l1 = jnp.mean(jnp.abs(target - predicted), axis=-1, keepdims=True)
    ssim = jnp.mean(ssim_dissimilarity(predicted, target), axis=-1, keepdims=True)
    return ssim_weight * ssim + (1 - ssim_weight) * l1


def photometric_loss(warped_sources, target, sources=None, *, ssim_weight: float = 0.85, automask: bool = False,
                     rng=None):
    """Minimum reprojection loss over source views.

    warped_sources: (S, B, H, W, C) each source view synthesised into the
    target (``inverse_warp(...).image``); target: (B, H, W, C).
    ``automask`` (Monodepth2's auto-masking) also needs the unwarped
    ``sources`` (S, B, H, W, C): a pixel whose identity error (source as is)
    is below every warped error is left out. ``rng`` adds Monodepth2's 1e-5
    noise to the identity errors to break ties (optional).

    Returns ``(loss scalar, per-pixel minimum error (B, H, W, 1), mask (B, H, W, 1) float)``;
    the loss is the mean of the minimum over the pixels the mask keeps.
    """
    if warped_sources.ndim != 5 or warped_sources.shape[1:] != target.shape:
        raise ValueError(
            f"photometric_loss: 'warped_sources' must have shape (S, {', '.join(map(str, target.shape))}), "
            f"got {tuple(warped_sources.shape)}"
        )
    errors = jnp.stack([reprojection_error(w, target, ssim_weight) for w in warped_sources])  # (S, B, H, W, 1)
    minimum = jnp.min(errors, axis=0)
    if automask:
        if sources is None or sources.shape != warped_sources.shape:
            raise ValueError("photometric_loss: automask needs 'sources' with the shape of 'warped_sources'")
        identity = jnp.stack([reprojection_error(s, target, ssim_weight) for s in sources])
        if rng is not None:
            identity = identity + 1e-5 * jax.random.normal(rng, identity.shape, identity.dtype)
        mask = (minimum < jnp.min(identity, axis=0)).astype(minimum.dtype)
        loss = jnp.sum(minimum * mask) / jnp.maximum(jnp.sum(mask), 1.0)
    else:
        mask = jnp.ones_like(minimum)
        loss = jnp.mean(minimum)
    return loss, minimum, mask
