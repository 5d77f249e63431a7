"""Bilinear sampling and view synthesis (the paper's equations 1-4).

Coordinates are pixels with centres at integers (``raumvo_jax.geometry.camera``):
sampling an image at ``(u, v) = (col, row)`` returns exactly that pixel. This is
PyTorch's ``grid_sample(..., align_corners=True)`` after mapping ``u`` to
``2 u / (W - 1) - 1``, and it is the convention the intrinsics use, so no
``align_corners`` question arises.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float

from raumvo_jax.geometry import camera, se3
from raumvo_jax.geometry._checks import check_trailing

__all__ = ["bilinear_sample", "inverse_warp", "Warp", "view_synthesis_error"]


def bilinear_sample(image: Float[Array, "B H W C"], pixels: Float[Array, "B h w 2"], padding: str = "border",
                    ) -> tuple[Float[Array, "B h w C"], Bool[Array, "B h w 1"]]:
    """Sample an NHWC image at continuous pixel coordinates.

    image: (B, H, W, C); pixels: (B, h, w, 2) as ``(u, v)`` = (column, row).
    Returns ``(values (B, h, w, C), inside (B, h, w, 1) bool)``; ``inside`` is
    true where ``0 <= u <= W - 1`` and ``0 <= v <= H - 1`` (all four
    neighbours exist). ``padding``: ``"border"`` clamps coordinates to the
    image (Monodepth2's choice), ``"zeros"`` treats pixels outside as 0.
    Differentiable with respect to the image and the coordinates.
    """
    check_trailing("bilinear_sample", "image", image, (-1, -1, -1), batch="B")
    check_trailing("bilinear_sample", "pixels", pixels, (-1, -1, 2), batch="B")
    if image.shape[0] != pixels.shape[0]:
        raise ValueError(
            f"bilinear_sample: batch sizes differ: 'image' has {image.shape[0]}, 'pixels' has {pixels.shape[0]}"
        )
    if padding not in ("border", "zeros"):
        raise ValueError(f"bilinear_sample: padding must be 'border' or 'zeros', got {padding!r}")
    b, h_img, w_img, c = image.shape
    _, h, w, _ = pixels.shape
    u = pixels[..., 0]
    v = pixels[..., 1]
    inside = (u >= 0) & (u <= w_img - 1) & (v >= 0) & (v <= h_img - 1)
    if padding == "border":
        u = jnp.clip(u, 0.0, w_img - 1.0)
        v = jnp.clip(v, 0.0, h_img - 1.0)
    u0 = jnp.floor(u)
    v0 = jnp.floor(v)
    du = u - u0
    dv = v - v0
    u0i = u0.astype(jnp.int32)
    v0i = v0.astype(jnp.int32)
    flat = image.reshape(b, h_img * w_img, c)

    def tap(ui, vi, weight):
        ok = (ui >= 0) & (ui <= w_img - 1) & (vi >= 0) & (vi <= h_img - 1)
        index = jnp.clip(vi, 0, h_img - 1) * w_img + jnp.clip(ui, 0, w_img - 1)
        values = jnp.take_along_axis(flat, index.reshape(b, h * w, 1), axis=1).reshape(b, h, w, c)
        return values * jnp.where(ok, weight, 0.0)[..., None]

    out = (
        tap(u0i, v0i, (1 - du) * (1 - dv))
        + tap(u0i + 1, v0i, du * (1 - dv))
        + tap(u0i, v0i + 1, (1 - du) * dv)
        + tap(u0i + 1, v0i + 1, du * dv)
    )
    return out, inside[..., None]


class Warp(NamedTuple):
    """Result of :func:`inverse_warp`; every field is (B, H, W, ·) in the target view.

    image: (B, H, W, C) source image resampled into the target view.
    valid: (B, H, W, 1) bool; the target point projects inside the source
        image and lies in front of the source camera.
    computed_depth: (B, H, W, 1) metres; depth of each target pixel's 3D point
        in the source camera (Bian's ``D_a->b``).
    projected_depth: (B, H, W, 1) metres or None; the source depth map sampled
        at the projections (Bian's interpolated ``D_b``).
    pixels: (B, H, W, 2) where each target pixel lands in the source image.
    """

    image: Float[Array, "B H W C"]
    valid: Bool[Array, "B H W 1"]
    computed_depth: Float[Array, "B H W 1"]
    projected_depth: Float[Array, "B H W 1"] | None
    pixels: Float[Array, "B H W 2"]


def inverse_warp(source_image: Float[Array, "B H W C"], target_depth: Float[Array, "B H W 1"],
                 T_source_target: Float[Array, "B 4 4"], K: Float[Array, "B 3 3"],
                 source_depth: Float[Array, "B H W 1"] | None = None, padding: str = "border",
                 min_depth: float = 1e-3) -> Warp:
    """Synthesize the target view from a source image.

    source_image: (B, H, W, C); target_depth: (B, H, W, 1) metres;
    T_source_target: (B, 4, 4) maps target-camera points to the source camera;
    K: (B, 3, 3) intrinsics of both images (same camera, same size);
    source_depth: optional (B, H, W, 1) source depth map, sampled for
    :attr:`Warp.projected_depth`.

    ``p_s = pi(K T_source_target K^-1 H(p_t, D_t(p_t)))``,
    ``I_t->s = S(I_s, p_s)`` (paper eq. 1-4). Gradients flow to the depth,
    the pose, the intrinsics and the image.
    """
    fn = "inverse_warp"
    check_trailing(fn, "source_image", source_image, (-1, -1, -1), batch="B")
    check_trailing(fn, "target_depth", target_depth, (-1, -1, 1), batch="B")
    check_trailing(fn, "T_source_target", T_source_target, (4, 4), batch="B")
    check_trailing(fn, "K", K, (3, 3), batch="B")
    if source_image.shape[:3] != target_depth.shape[:3]:
        raise ValueError(
            f"{fn}: 'source_image' {tuple(source_image.shape)} and 'target_depth' {tuple(target_depth.shape)} "
            "must share (B, H, W)"
        )
    if source_depth is not None and source_depth.shape != target_depth.shape:
        raise ValueError(
            f"{fn}: 'source_depth' must have shape {tuple(target_depth.shape)}, got {tuple(source_depth.shape)}"
        )
    b, h, w, _ = target_depth.shape
    points_t = camera.backproject(target_depth, K).reshape(b, h * w, 3)
    points_s = se3.transform_points(T_source_target, points_t)
    pixels, z = camera.project(points_s, K, min_depth=min_depth)
    pixels = pixels.reshape(b, h, w, 2)
    computed_depth = z.reshape(b, h, w, 1)
    image, inside = bilinear_sample(source_image, pixels, padding=padding)
    valid = inside & (computed_depth > min_depth)
    projected = None
    if source_depth is not None:
        projected, _ = bilinear_sample(source_depth, pixels, padding=padding)
    return Warp(image=image, valid=valid, computed_depth=computed_depth, projected_depth=projected, pixels=pixels)


def view_synthesis_error(target_image: Float[np.ndarray, "H W 3"], target_depth: Float[np.ndarray, "H W"],
                         source_image: Float[np.ndarray, "H W 3"], source_depth: Float[np.ndarray, "H W"],
                         T_source_target: Float[np.ndarray, "4 4"], K: Float[np.ndarray, "3 3"],
                         ) -> tuple[Float[np.ndarray, "H W"], Bool[np.ndarray, "H W"], Bool[np.ndarray, "H W"]]:
    """Warp a source frame into the target with exact depth and pose, and compare.

    The synthetic world's correctness check: with ground truth everything, the synthesized
    target must reproduce the rendered one. target_image / source_image: (H, W, 3) float in [0, 1];
    target_depth / source_depth: (H, W) metres (0 = sky); T_source_target: (4, 4); K: (3, 3).
    Returns ``(error, valid, visible)``, each (H, W): the per-pixel mean absolute colour error,
    pixels that project inside the source onto a surface, and those of them not occluded in the
    source (projected and computed source depth within 2 %).
    """
    warp = inverse_warp(jnp.asarray(source_image[None]), jnp.asarray(target_depth[None, ..., None]),
                        jnp.asarray(T_source_target[None]), jnp.asarray(K[None]),
                        source_depth=jnp.asarray(source_depth[None, ..., None]), padding="zeros")
    valid = np.asarray(warp.valid[0, ..., 0]) & (target_depth > 0)
    projected = np.asarray(warp.projected_depth[0, ..., 0])
    computed = np.asarray(warp.computed_depth[0, ..., 0])
    visible = valid & (np.abs(projected - computed) < 0.02 * computed)
    error = np.abs(np.asarray(warp.image[0]) - target_image).mean(-1)
    return error, valid, visible
