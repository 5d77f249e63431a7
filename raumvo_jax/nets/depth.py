"""Depth network: ResNet18 encoder + Monodepth2-style decoder, one output scale.

``DepthNet().apply(variables, images (B, H, W, 3), train=False) -> disparity
(B, H, W, 1)`` in (0, 1) (sigmoid); :func:`disparity_to_depth` maps it to
metres between ``min_depth`` and ``max_depth`` (Monodepth2's ``disp_to_depth``).

Decoder (Monodepth2's ``DepthDecoder`` with ``scales=[0]``): for stage i = 4..0,
3x3 conv (reflection padding) + ELU, 2x nearest upsampling, concatenation
with encoder feature i - 1 (when i > 0), 3x3 conv + ELU; channels
16, 32, 64, 128, 256; a final 3x3 conv to one channel and a sigmoid.
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from raumvo_jax.nets.resnet import ConvDef, ResNet18Encoder

__all__ = ["DepthNet", "DepthDecoder", "disparity_to_depth", "Conv3x3Reflect"]

DECODER_CHANNELS = (16, 32, 64, 128, 256)


class Conv3x3Reflect(nn.Module):
    """3x3 convolution after reflection padding by one pixel (Monodepth2's ``Conv3x3``).

    (B, H, W, Ci) -> (B, H, W, ``features``); ``conv``: :data:`~raumvo_jax.nets.resnet.ConvDef`.
    """

    features: int
    dtype: Any = jnp.float32
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, x):
        x = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), mode="reflect")
        return self.conv(self.features, (3, 3), padding="VALID", dtype=self.dtype, name="conv")(x)


def _upsample2(x):
    b, h, w, c = x.shape
    return jnp.broadcast_to(x[:, :, None, :, None, :], (b, h, 2, w, 2, c)).reshape(b, 2 * h, 2 * w, c)


class DepthDecoder(nn.Module):
    """Features [f0..f4] of :class:`ResNet18Encoder` -> disparity (B, H, W, 1) in (0, 1)."""

    channels: tuple = DECODER_CHANNELS
    dtype: Any = jnp.float32
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, features):
        conv = functools.partial(Conv3x3Reflect, dtype=self.dtype, conv=self.conv)
        x = features[-1]
        for i in range(4, -1, -1):
            x = nn.elu(conv(self.channels[i], name=f"upconv_{i}_0")(x))
            x = _upsample2(x)
            if i > 0:
                x = jnp.concatenate([x, features[i - 1].astype(x.dtype)], axis=-1)
            x = nn.elu(conv(self.channels[i], name=f"upconv_{i}_1")(x))
        x = conv(1, name="dispconv_0")(x)
        return nn.sigmoid(x.astype(jnp.float32))


class DepthNet(nn.Module):
    """images (B, H, W, 3) in [0, 1] (H, W multiples of 32) -> disparity (B, H, W, 1) float32 in (0, 1).

    ``stage_sizes`` / ``width_divisor``: smaller networks for tests (defaults: Monodepth2's).
    ``conv`` (:data:`~raumvo_jax.nets.resnet.ConvDef`, default ``flax.linen.Conv``): builds every
    convolution of the encoder and the decoder; it picks the library that computes them, not the
    parameters.
    """

    dtype: Any = jnp.float32
    stage_sizes: tuple = (2, 2, 2, 2)
    width_divisor: int = 1
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, images, train: bool = False):
        features = ResNet18Encoder(3, tuple(self.stage_sizes), self.width_divisor, dtype=self.dtype,
                                   conv=self.conv, name="encoder")(images, train)
        channels = tuple(max(c // self.width_divisor, 1) for c in DECODER_CHANNELS)
        return DepthDecoder(channels, dtype=self.dtype, conv=self.conv, name="decoder")(features)


def disparity_to_depth(disparity, min_depth: float = 0.1, max_depth: float = 100.0):
    """Sigmoid disparity in [0, 1] -> depth in metres in [min_depth, max_depth].

    ``depth = 1 / (1/max_depth + (1/min_depth - 1/max_depth) * disparity)``.
    """
    if not 0 < min_depth < max_depth:
        raise ValueError(f"disparity_to_depth: need 0 < min_depth < max_depth, got {min_depth}, {max_depth}")
    min_disp = 1.0 / max_depth
    max_disp = 1.0 / min_depth
    return 1.0 / (min_disp + (max_disp - min_disp) * disparity)
