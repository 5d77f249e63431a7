"""Photometric reprojection loss (paper eq. 5, Monodepth2's SSIM + L1, per-pixel minimum).

All images NHWC float32 in [0, 1]. Per-pixel error
``alpha * clip((1 - SSIM) / 2, 0, 1) + (1 - alpha) * |x - y|`` averaged over
channels, with Monodepth2's SSIM: reflection padding by 1, 3x3 mean windows,
C1 = 0.01^2, C2 = 0.03^2.

The SSIM runs channels-first inside (W innermost: with C = 3 innermost the
shifted-slice box sums vectorise poorly on the CPU) and has a hand-written
reverse-mode derivative (``jax.custom_vjp``): autodiff of the box means and
the reflection pad builds one pad-and-add per shifted slice in the backward
pass, where the hand-written transposes are one zero pad and the same
separable box mean (:func:`_mean3x3_transpose`) and a fold of the border rows
and columns (:func:`_reflect_pad_transpose`). Both are for the CPU training
step's speed (``benchmarks/bench_custom_grads.py`` times the SSIM alone; the
measured speed-up is in docs/notes/issue-14-docs.md).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float, PRNGKeyArray

__all__ = ["ssim_dissimilarity", "reprojection_error", "photometric_loss"]

_C1 = 0.01**2
_C2 = 0.03**2
# Reflection pad by 1 of the two trailing (H, W) axes of a (B, C, H, W) map.
_REFLECT_HW = ((0, 0), (0, 0), (1, 1), (1, 1))


def _mean3x3(a):
    """3x3 box mean over the trailing two axes: (..., H+2, W+2) -> (..., H, W).

    Separable sums of shifted slices: two passes of 3 adds, cheaper on the CPU
    than ``reduce_window``.
    """
    rows = a[..., :-2, :] + a[..., 1:-1, :] + a[..., 2:, :]
    return (rows[..., :-2] + rows[..., 1:-1] + rows[..., 2:]) * (1.0 / 9.0)


def _mean3x3_transpose(g):
    """Transpose of :func:`_mean3x3`: (..., H, W) -> (..., H+2, W+2).

    ``out[p] = sum_{d=0..2} g[p - d] / 9`` per axis (g zero outside), i.e. the
    box mean of ``g`` zero-padded by 2.
    """
    return _mean3x3(jnp.pad(g, ((0, 0),) * (g.ndim - 2) + ((2, 2), (2, 2))))


def _reflect_pad_transpose(gp):
    """Transpose of the reflection pad by 1: (B, C, H+2, W+2) -> (B, C, H, W).

    Padded row 0 is row 1 and padded row H+1 is row H-2: their cotangents fold
    back onto those rows; then the same for the columns (corners included).
    """
    rows = gp[:, :, 1:-1]
    rows = rows.at[:, :, 1].add(gp[:, :, 0]).at[:, :, -2].add(gp[:, :, -1])
    cols = rows[..., 1:-1]
    return cols.at[..., 1].add(rows[..., 0]).at[..., -2].add(rows[..., -1])


def _window_statistics(x, y):
    """Reflection-padded maps and the 3x3 window statistics of two (B, C, H, W) maps.

    Returns ``(xp, yp, mu_x, mu_y, E[x^2], E[y^2], E[xy])``: padded (B, C, H+2, W+2), the rest (B, C, H, W).
    """
    xp = jnp.pad(x, _REFLECT_HW, mode="reflect")
    yp = jnp.pad(y, _REFLECT_HW, mode="reflect")
    return xp, yp, _mean3x3(xp), _mean3x3(yp), _mean3x3(xp * xp), _mean3x3(yp * yp), _mean3x3(xp * yp)


def _ssim_factors(mu_x, mu_y, mean_xx, mean_yy, mean_xy):
    """SSIM = n1 * n2 / (d1 * d2): returns ``(n1, n2, d1, d2)``, each (B, C, H, W)."""
    sigma_x = mean_xx - mu_x * mu_x
    sigma_y = mean_yy - mu_y * mu_y
    sigma_xy = mean_xy - mu_x * mu_y
    n1 = 2 * mu_x * mu_y + _C1
    n2 = 2 * sigma_xy + _C2
    d1 = mu_x * mu_x + mu_y * mu_y + _C1
    d2 = sigma_x + sigma_y + _C2
    return n1, n2, d1, d2


def _dissimilarity_channels_first(x, y):
    """``clip((1 - SSIM) / 2, 0, 1)`` of two (B, C, H, W) maps -> (B, C, H, W)."""
    n1, n2, d1, d2 = _ssim_factors(*_window_statistics(x, y)[2:])
    return jnp.clip((1 - n1 * n2 / (d1 * d2)) / 2, 0.0, 1.0)


def _clip_derivative(v):
    """d clip(v, 0, 1) / dv exactly as autodiff of ``jnp.clip`` gives it.

    ``jnp.clip`` is ``minimum(max, maximum(min, v))`` and JAX splits a tie of
    max/min evenly: 1 strictly inside, 1/2 at either bound, 0 outside.
    """
    inside = (v > 0) & (v < 1)
    at_bound = (v == 0) | (v == 1)
    return jnp.where(inside, 1.0, jnp.where(at_bound, 0.5, 0.0)).astype(v.dtype)


def _dissimilarity_cotangents(x, y, g):
    """Cotangents of ``x`` and ``y`` (B, C, H, W) given the output's cotangent ``g`` (B, C, H, W)."""
    xp, yp, mu_x, mu_y, mean_xx, mean_yy, mean_xy = _window_statistics(x, y)
    n1, n2, d1, d2 = _ssim_factors(mu_x, mu_y, mean_xx, mean_yy, mean_xy)
    denominator = d1 * d2
    ssim = n1 * n2 / denominator
    g_ssim = -0.5 * g * _clip_derivative((1 - ssim) / 2)
    g_n1 = g_ssim * n2 / denominator
    g_n2 = g_ssim * n1 / denominator
    g_d1 = -g_ssim * ssim / d1
    g_d2 = -g_ssim * ssim / d2
    # Through sigma = E[.] - mu*mu: the window means get d(n1, d1)/d mu and -2 mu (or -mu_other) times
    # the sigma cotangents; E[x^2] and E[y^2] both enter only d2, E[xy] only n2 (times 2).
    g_mu_x = 2 * (mu_y * (g_n1 - g_n2) + mu_x * (g_d1 - g_d2))
    g_mu_y = 2 * (mu_x * (g_n1 - g_n2) + mu_y * (g_d1 - g_d2))
    back_mu_x, back_mu_y, back_squares, back_cross = (
        _mean3x3_transpose(t) for t in (g_mu_x, g_mu_y, g_d2, 2 * g_n2))
    g_xp = back_mu_x + 2 * xp * back_squares + yp * back_cross
    g_yp = back_mu_y + 2 * yp * back_squares + xp * back_cross
    return _reflect_pad_transpose(g_xp), _reflect_pad_transpose(g_yp)


def _to_channels_first(a):
    return jnp.transpose(a, (0, 3, 1, 2))


def _to_channels_last(a):
    return jnp.transpose(a, (0, 2, 3, 1))


@jax.custom_vjp
def _ssim_dissimilarity_nhwc(x, y):
    return _to_channels_last(_dissimilarity_channels_first(_to_channels_first(x), _to_channels_first(y)))


def _ssim_dissimilarity_fwd(x, y):
    # Only the inputs are kept: the backward pass recomputes the window statistics (cheap, fused)
    # rather than holding seven full-size maps per call until the backward pass.
    return _ssim_dissimilarity_nhwc(x, y), (x, y)


def _ssim_dissimilarity_bwd(inputs, g):
    x, y = inputs
    g_x, g_y = _dissimilarity_cotangents(_to_channels_first(x), _to_channels_first(y), _to_channels_first(g))
    return _to_channels_last(g_x).astype(x.dtype), _to_channels_last(g_y).astype(y.dtype)


_ssim_dissimilarity_nhwc.defvjp(_ssim_dissimilarity_fwd, _ssim_dissimilarity_bwd)
# One compiled program per shape when called outside jit (inlined inside jit).
_ssim_dissimilarity_nhwc = jax.jit(_ssim_dissimilarity_nhwc)


def ssim_dissimilarity(x: Float[Array, "B H W C"], y: Float[Array, "B H W C"]) -> Float[Array, "B H W C"]:
    """Monodepth2's ``SSIM`` module: ``clip((1 - SSIM(x, y)) / 2, 0, 1)`` per pixel and channel.

    x, y: (B, H, W, C) with H, W >= 2 -> (B, H, W, C). Differentiable in both
    arguments in reverse mode (``jax.grad``/``jax.vjp``, under ``jit`` and
    ``vmap``); forward mode (``jax.jvp``, ``jacfwd``) is not defined
    (``custom_vjp``). At the clip bounds the derivative is that of
    ``jnp.clip`` (half of the inside value).
    """
    if x.shape != y.shape or x.ndim != 4:
        raise ValueError(f"ssim_dissimilarity: 'x' {tuple(x.shape)} and 'y' {tuple(y.shape)} must be equal (B, H, W, C)")
    if x.shape[1] < 2 or x.shape[2] < 2:
        raise ValueError(f"ssim_dissimilarity: reflection padding needs H, W >= 2, got {tuple(x.shape)}")
    return _ssim_dissimilarity_nhwc(x, y)


def reprojection_error(predicted: Float[Array, "B H W C"], target: Float[Array, "B H W C"],
                       ssim_weight: float = 0.85) -> Float[Array, "B H W 1"]:
    """Per-pixel photometric error (B, H, W, 1) between two (B, H, W, C) images."""
    l1 = jnp.mean(jnp.abs(target - predicted), axis=-1, keepdims=True)
    ssim = jnp.mean(ssim_dissimilarity(predicted, target), axis=-1, keepdims=True)
    return ssim_weight * ssim + (1 - ssim_weight) * l1


def photometric_loss(warped_sources: Float[Array, "S B H W C"], target: Float[Array, "B H W C"],
                     sources: Float[Array, "S B H W C"] | None = None, *, ssim_weight: float = 0.85,
                     automask: bool = False, rng: PRNGKeyArray | None = None,
                     ) -> tuple[Float[Array, ""], Float[Array, "B H W 1"], Float[Array, "B H W 1"]]:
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
