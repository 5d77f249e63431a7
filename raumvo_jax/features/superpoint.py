"""SuperPoint (DeTone, Malisiewicz, Rabinovich, CVPRW 2018) as a Flax Linen module.

A port of the published architecture that reproduces the official PyTorch model
(magicleap/SuperGluePretrainedNetwork, ``models/superpoint.py``) given the same
weights (``raumvo_jax.features.convert.superpoint_variables``):

- shared VGG-style encoder: 8 3x3 convolutions (64, 64, 64, 64, 128, 128, 128,
  128 channels, ReLU) with 2x2 max pooling after the 2nd, 4th and 6th, so the
  features are at 1/8 resolution ``(h, w) = (H // 8, W // 8)``;
- detector head: 3x3 conv (256) + 1x1 conv (65), softmax over the 65 bins, the
  "no keypoint" dustbin dropped, depth-to-space to an ``(8h, 8w)`` heatmap;
  non-maximum suppression (the official max-pool NMS with two refinement
  rounds), keypoints closer than ``remove_borders`` to the heatmap border
  dropped, scores above ``keypoint_threshold`` kept;
- descriptor head: 3x3 conv (256) + 1x1 conv (``descriptor_dim``),
  L2-normalised, bilinearly sampled at the keypoints and normalised again.

For jit the keypoint set has a fixed budget ``max_keypoints``: the strongest
candidates are kept (the official ``top_k``), sorted by score, and padding is
marked by ``mask``. Layout is NHWC; the official code is NCHW (the converter
transposes kernels OIHW -> HWIO).

Descriptor sampling (why it is not plain pixel sampling): the official code maps
a keypoint ``x`` (pixels of the full image) to ``g = 2 (x - s/2 + 0.5) /
(w s - s/2 - 0.5) - 1`` and calls ``grid_sample(align_corners=True)``, i.e. it
samples the ``w``-wide descriptor map at column ``(x - s/2 + 0.5) (w - 1) /
(w s - s/2 - 0.5)`` with zero padding, s = 8. We sample exactly there with
``raumvo_jax.warping.bilinear_sample(padding="zeros")`` (pixel centres at
integers, the align_corners=True convention).
"""

from __future__ import annotations

from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from raumvo_jax.warping import bilinear_sample

__all__ = ["SuperPoint", "SuperPointOutput", "simple_nms", "CELL"]

CELL = 8  # pixels per heatmap cell (three 2x2 poolings)


class SuperPointOutput(NamedTuple):
    """keypoints (B, K, 2) float32 pixels (x, y) = (col, row), zero where padded;
    scores (B, K) heatmap values (0 where padded); descriptors (B, K, D)
    unit vectors (0 where padded); mask (B, K) bool, true for real keypoints;
    heatmap (B, 8h, 8w) detector probabilities before NMS;
    dense_descriptors (B, h, w, D) L2-normalised descriptor map."""

    keypoints: jax.Array
    scores: jax.Array
    descriptors: jax.Array
    mask: jax.Array
    heatmap: jax.Array
    dense_descriptors: jax.Array


def _max_pool_same(x, radius: int):
    """Max over a (2r+1)^2 window, stride 1, padded with -inf (torch's max_pool2d padding)."""
    window = 2 * radius + 1
    return jax.lax.reduce_window(x, -jnp.inf, jax.lax.max, (1, window, window), (1, 1, 1),
                                 ((0, 0), (radius, radius), (radius, radius)))


def simple_nms(scores, nms_radius: int):
    """The official max-pool non-maximum suppression. scores: (B, H, W) -> (B, H, W).

    A pixel survives if it is the maximum of its window; two rounds then let
    maxima that were only suppressed by already-suppressed pixels come back.
    """
    if nms_radius < 0:
        raise ValueError(f"simple_nms: nms_radius must be >= 0, got {nms_radius}")
    zeros = jnp.zeros_like(scores)
    max_mask = scores == _max_pool_same(scores, nms_radius)
    for _ in range(2):
        supp_mask = _max_pool_same(max_mask.astype(scores.dtype), nms_radius) > 0
        supp_scores = jnp.where(supp_mask, zeros, scores)
        new_max_mask = supp_scores == _max_pool_same(supp_scores, nms_radius)
        max_mask = max_mask | (new_max_mask & ~supp_mask)
    return jnp.where(max_mask, scores, zeros)


def _conv(features: int, size: int, name: str):
    pad = size // 2
    return nn.Conv(features, (size, size), padding=((pad, pad), (pad, pad)), name=name)


def _normalize(x, axis=-1, eps=1e-12):
    # torch.nn.functional.normalize: x / max(|x|, eps)
    return x / jnp.maximum(jnp.linalg.norm(x, axis=axis, keepdims=True), eps)


class SuperPoint(nn.Module):
    """SuperPoint detector and descriptor (module docstring).

    ``apply(variables, images)`` with images (B, H, W, 1) float32 grey in [0, 1],
    H and W at least 8; returns :class:`SuperPointOutput`. Defaults are the
    official ones, with the budget of the official demo (``max_keypoints=1024``).
    """

    descriptor_dim: int = 256
    nms_radius: int = 4
    keypoint_threshold: float = 0.005
    max_keypoints: int = 1024
    remove_borders: int = 4

    @nn.compact
    def __call__(self, images) -> SuperPointOutput:
        if images.ndim != 4 or images.shape[-1] != 1:
            raise ValueError(f"SuperPoint: 'images' must be (B, H, W, 1), got {tuple(images.shape)}")
        if images.shape[1] < CELL or images.shape[2] < CELL:
            raise ValueError(f"SuperPoint: images must be at least {CELL}x{CELL} pixels, got {tuple(images.shape)}")
        if self.max_keypoints < 1:
            raise ValueError(f"SuperPoint: max_keypoints must be >= 1, got {self.max_keypoints}")
        x = images
        channels = [("conv1a", 64), ("conv1b", 64), ("conv2a", 64), ("conv2b", 64),
                    ("conv3a", 128), ("conv3b", 128), ("conv4a", 128), ("conv4b", 128)]
        for i, (name, c) in enumerate(channels):
            x = nn.relu(_conv(c, 3, name)(x))
            if i in (1, 3, 5):
                x = nn.max_pool(x, (2, 2), strides=(2, 2), padding="VALID")

        logits = _conv(65, 1, "convPb")(nn.relu(_conv(256, 3, "convPa")(x)))
        probs = jax.nn.softmax(logits, axis=-1)[..., :-1]
        b, h, w, _ = probs.shape
        heatmap = probs.reshape(b, h, w, CELL, CELL).transpose(0, 1, 3, 2, 4).reshape(b, h * CELL, w * CELL)

        dense = _conv(self.descriptor_dim, 1, "convDb")(nn.relu(_conv(256, 3, "convDa")(x)))
        dense = _normalize(dense)

        keypoints, scores, mask = self._select(heatmap)
        descriptors = self._sample(dense, keypoints)
        descriptors = jnp.where(mask[..., None], descriptors, 0.0)
        return SuperPointOutput(keypoints, scores, descriptors, mask, heatmap, dense)

    def _select(self, heatmap):
        b, hh, ww = heatmap.shape
        nms = simple_nms(heatmap, self.nms_radius)
        border = self.remove_borders
        rows = jnp.arange(hh)[:, None]
        cols = jnp.arange(ww)[None, :]
        inside = (rows >= border) & (rows < hh - border) & (cols >= border) & (cols < ww - border)
        candidate = (nms > self.keypoint_threshold) & inside[None]
        flat = jnp.where(candidate, nms, -1.0).reshape(b, hh * ww)
        k = min(self.max_keypoints, hh * ww)
        top, index = jax.lax.top_k(flat, k)
        mask = top > -1.0
        xy = jnp.stack([index % ww, index // ww], axis=-1).astype(heatmap.dtype)
        keypoints = jnp.where(mask[..., None], xy, 0.0)
        scores = jnp.where(mask, top, 0.0)
        if k < self.max_keypoints:  # tiny images: pad to the promised budget
            pad = self.max_keypoints - k
            keypoints = jnp.pad(keypoints, ((0, 0), (0, pad), (0, 0)))
            scores = jnp.pad(scores, ((0, 0), (0, pad)))
            mask = jnp.pad(mask, ((0, 0), (0, pad)))
        return keypoints, scores, mask

    @staticmethod
    def _sample(dense, keypoints):
        """Descriptors at keypoints (B, K, 2) with the official coordinate map (module docstring)."""
        _, h, w, _ = dense.shape
        s = CELL
        scale = jnp.array([(w - 1) / (w * s - s / 2 - 0.5), (h - 1) / (h * s - s / 2 - 0.5)], dense.dtype)
        pixels = (keypoints - (s / 2 - 0.5)) * scale[None, None, :]
        values, _ = bilinear_sample(dense, pixels[:, None, :, :], padding="zeros")
        return _normalize(values[:, 0])
