"""Pose network: ResNet18 on two frames stacked on channels + a small conv decoder.

``PoseNet().apply(variables, image_a, image_b, train=False) -> (B, 6)`` the
pose vector ``[t, omega]`` (metres in the network's scale, rotation vector in
radians) of ``T_a_b`` (maps points in frame b to frame a; see
docs/INTERFACES.md). Images (B, H, W, 3) in [0, 1], a earlier than b.

Decoder (the paper's, as Monodepth2's ``PoseDecoder``): 1x1 conv to 256 + ReLU,
two 3x3 convs of 256 + ReLU, a 1x1 conv to 6 values, spatial mean, times 0.01
(``translation_scale`` / ``rotation_scale``: the same 0.01 by default; a config may
scale the translation up so that it learns as fast as the depth, through
``model.pose_translation_scale``).
"""

from __future__ import annotations

import functools
from typing import Any

import flax.linen as nn
import jax.numpy as jnp

from raumvo_jax.nets.resnet import ConvDef, ResNet18Encoder

__all__ = ["PoseNet", "PoseDecoder", "POSE_OUTPUT_SCALE"]

# Monodepth2 scales the decoder output so that the initial motions are small.
POSE_OUTPUT_SCALE = 0.01


class PoseDecoder(nn.Module):
    """Last encoder feature (B, h, w, 512) -> pose vector (B, 6) ``[t, omega]``.

    ``conv``: :data:`~raumvo_jax.nets.resnet.ConvDef`, builds the four convolutions.
    """

    dtype: Any = jnp.float32
    channels: int = 256
    translation_scale: float = POSE_OUTPUT_SCALE
    rotation_scale: float = POSE_OUTPUT_SCALE
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, feature):
        c = self.channels
        conv = functools.partial(self.conv, dtype=self.dtype)
        x = nn.relu(conv(c, (1, 1), name="squeeze")(feature))
        x = nn.relu(conv(c, (3, 3), padding=((1, 1), (1, 1)), name="pose_0")(x))
        x = nn.relu(conv(c, (3, 3), padding=((1, 1), (1, 1)), name="pose_1")(x))
        x = conv(6, (1, 1), name="pose_2")(x)
        x = jnp.mean(x.astype(jnp.float32), axis=(1, 2))
        scale = jnp.asarray([[self.translation_scale] * 3 + [self.rotation_scale] * 3], jnp.float32)  # (1, 6)
        return x * scale


class PoseNet(nn.Module):
    """(image_a, image_b) each (B, H, W, 3) in [0, 1] -> (B, 6) ``[t, omega]`` of ``T_a_b``.

    ``stage_sizes`` / ``width_divisor``: smaller networks for tests (defaults: the paper's).
    ``conv`` (:data:`~raumvo_jax.nets.resnet.ConvDef`, default ``flax.linen.Conv``): builds every
    convolution of the encoder and the decoder; it picks the library that computes them, not the
    parameters.
    """

    dtype: Any = jnp.float32
    stage_sizes: tuple = (2, 2, 2, 2)
    width_divisor: int = 1
    translation_scale: float = POSE_OUTPUT_SCALE
    rotation_scale: float = POSE_OUTPUT_SCALE
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, image_a, image_b, train: bool = False):
        if image_a.shape != image_b.shape:
            raise ValueError(
                f"PoseNet: 'image_a' {tuple(image_a.shape)} and 'image_b' {tuple(image_b.shape)} must have the same shape"
            )
        x = jnp.concatenate([image_a, image_b], axis=-1)
        features = ResNet18Encoder(6, tuple(self.stage_sizes), self.width_divisor, dtype=self.dtype,
                                   conv=self.conv, name="encoder")(x, train)
        return PoseDecoder(dtype=self.dtype, channels=256 // self.width_divisor, translation_scale=self.translation_scale,
                           rotation_scale=self.rotation_scale, conv=self.conv, name="decoder")(features[-1])
