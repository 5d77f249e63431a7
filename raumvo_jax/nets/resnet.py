"""ResNet18 encoder (torchvision layout) in Flax Linen, NHWC.

Padding is explicit and symmetric (((1, 1), (1, 1)) for 3x3 convs and the
max-pool, ((3, 3), (3, 3)) for the 7x7 stem) so that torchvision weights give
the same features (``'SAME'`` pads (0, 1) on even sizes with stride 2).
BatchNorm follows torchvision: eps 1e-5, momentum 0.1 (Flax momentum 0.9).
Every module takes its convolution as a field ``conv`` (:data:`ConvDef`, flax's
examples/imagenet ResNet convention), ``flax.linen.Conv`` (XLA's) by default, and passes it
down to its submodules, so that whoever builds a network chooses once which library computes
all its convolutions (:data:`raumvo_jax.nets.onednn.OneDNNConv`: oneDNN on CPU). The
parameters do not depend on that choice.

``ResNet18Encoder(num_input_channels)(x, train) -> [f0, ..., f4]`` returns
Monodepth2's five feature maps: after the stem ReLU (64 ch, 1/2), after each
of the four stages (64 ch 1/4, 128 ch 1/8, 256 ch 1/16, 512 ch 1/32).
Parameter names follow torchvision's (``conv1``, ``bn1``, ``layer1_0`` ...)
so that :mod:`raumvo_jax.nets.convert` is a rename plus transposes.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["ResNet18Encoder", "BasicBlock", "ENCODER_CHANNELS", "normalize_input", "max_pool_3x3_stride2", "ConvDef"]

ENCODER_CHANNELS = (64, 64, 128, 256, 512)

# The convolution a network builds its layers with: ``flax.linen.Conv`` or anything called like
# it, ``conv(features, kernel_size, strides=, padding=, use_bias=, dtype=, name=)`` returning a
# module with Conv's parameters (``kernel`` (KH, KW, Ci, Co) HWIO, ``bias`` (Co,)), such as
# ``functools.partial(flax.linen.Conv, conv_general_dilated=...)``.
ConvDef = Callable[..., nn.Module]

# Monodepth2's fixed normalisation of [0, 1] images.
_MEAN = 0.45
_STD = 0.225


def normalize_input(images):
    """``(x - 0.45) / 0.225`` for images in [0, 1] (any shape)."""
    return (images - _MEAN) / _STD


# The nine taps (row, column) of a 3x3 window, in torchvision's scan order: a tie goes to the first.
_POOL_TAPS = tuple((di, dj) for di in range(3) for dj in range(3))


def _pool_planes(x, fill):
    """``x`` (B, H, W, C) padded by 1 (and to an even size) with ``fill``, as (B, Ho+1, 2, Wo+1, 2, C).

    Element [b, r, a, s, c2, ch] is padded[b, 2r + a, 2s + c2, ch]: the stride-2 windows' taps become
    plain shifted slices of four parity planes, whose transposes are pads (no strided scatter).
    """
    b, h, w, c = x.shape
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    padded = jnp.pad(x, ((0, 0), (1, 2 * ho + 1 - h), (1, 2 * wo + 1 - w), (0, 0)), constant_values=fill)
    return padded.reshape(b, ho + 1, 2, wo + 1, 2, c), ho, wo


def _pool_tap(planes, di, dj, ho, wo):
    """Tap (di, dj) of every window: (B, Ho, Wo, C), padded[b, 2i + di, 2j + dj, ch]."""
    r0, a = divmod(di, 2)
    s0, c2 = divmod(dj, 2)
    return planes[:, r0:r0 + ho, a, s0:s0 + wo, c2, :]


def _max_and_tap(x):
    """Window maxima (B, Ho, Wo, C) and the int8 index (0-8, ``_POOL_TAPS``) of the tap that holds each."""
    planes, ho, wo = _pool_planes(x, -jnp.inf)
    out, index = None, None
    for k, (di, dj) in enumerate(_POOL_TAPS):
        view = _pool_tap(planes, di, dj, ho, wo)
        if out is None:
            out, index = view, jnp.zeros(view.shape, jnp.int8)
        else:
            take = (view > out) | jnp.isnan(view)  # torch's rule: a NaN wins, so it reaches the loss
            out = jnp.where(take, view, out)
            index = jnp.where(take, jnp.int8(k), index)
    return out, index


@jax.custom_jvp
def max_pool_3x3_stride2(x):
    """torchvision's stem max-pool (3x3, stride 2, padding 1): (B, H, W, C) -> (B, ceil(H/2), ceil(W/2), C).

    Values equal ``nn.max_pool(x, (3, 3), (2, 2), ((1, 1), (1, 1)))`` (padding is -inf). The
    derivative (forward and reverse mode) goes, per window, to the one tap that holds its
    maximum, the first in row-major order when several tie (torch's rule; a NaN counts as the
    maximum and propagates). Why not reduce_window or a chain of ``jnp.maximum``: on XLA CPU
    their gradients (select-and-scatter over s32 index arrays; the max chain's selects,
    recomputed per input element) are several times slower than this rule on four parity
    planes (``benchmarks/bench_custom_grads.py``; figures in docs/notes/issue-14-nets.md).
    """
    return _max_and_tap(x)[0]


@max_pool_3x3_stride2.defjvp
def _max_pool_3x3_stride2_jvp(primals, tangents):
    (x,), (x_dot,) = primals, tangents
    out, index = _max_and_tap(x)
    planes, ho, wo = _pool_planes(x_dot, 0.0)
    out_dot = None
    for k, (di, dj) in enumerate(_POOL_TAPS):
        term = jnp.where(index == k, _pool_tap(planes, di, dj, ho, wo), jnp.zeros((), x_dot.dtype))
        out_dot = term if out_dot is None else out_dot + term
    return out, out_dot


def _batch_norm(train: bool, name: str, dtype: Any):
    return nn.BatchNorm(use_running_average=not train, momentum=0.9, epsilon=1e-5, dtype=dtype, name=name)


class BasicBlock(nn.Module):
    """torchvision's BasicBlock: two 3x3 convs with BN, identity or 1x1 projection shortcut.

    (B, H, W, Ci) -> (B, H / strides, W / strides, ``features``); ``conv``: :data:`ConvDef`.
    """

    features: int
    strides: int = 1
    dtype: Any = jnp.float32
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, x, train: bool):
        conv = lambda f, k, s, p, name: self.conv(  # noqa: E731
            f, (k, k), strides=(s, s), padding=p, use_bias=False, dtype=self.dtype, name=name
        )
        residual = x
        y = conv(self.features, 3, self.strides, ((1, 1), (1, 1)), "conv1")(x)
        y = nn.relu(_batch_norm(train, "bn1", self.dtype)(y))
        y = conv(self.features, 3, 1, ((1, 1), (1, 1)), "conv2")(y)
        y = _batch_norm(train, "bn2", self.dtype)(y)
        if self.strides != 1 or x.shape[-1] != self.features:
            residual = conv(self.features, 1, self.strides, ((0, 0), (0, 0)), "downsample_conv")(x)
            residual = _batch_norm(train, "downsample_bn", self.dtype)(residual)
        return nn.relu(y + residual)


class ResNet18Encoder(nn.Module):
    """ResNet18 feature pyramid of images in [0, 1].

    Input (B, H, W, C) float32 with C = ``num_input_channels`` (3, or 6 for two
    stacked frames); H and W multiples of 32. Output: list of five arrays
    (B, H/2^(k+1), W/2^(k+1), ENCODER_CHANNELS[k]) for k = 0..4 (stage 1 at 1/4).
    ``dtype`` is the computation dtype (parameters stay float32).
    ``stage_sizes`` and ``width_divisor`` (channels // divisor) make the small
    networks the tests compile quickly; the defaults are ResNet18.
    ``conv`` (:data:`ConvDef`) builds every convolution, passed down to the blocks.
    """

    num_input_channels: int = 3
    stage_sizes: Sequence[int] = (2, 2, 2, 2)
    width_divisor: int = 1
    dtype: Any = jnp.float32
    conv: ConvDef = nn.Conv

    @nn.compact
    def __call__(self, images, train: bool):
        if images.ndim != 4 or images.shape[-1] != self.num_input_channels:
            raise ValueError(
                f"ResNet18Encoder: argument 'images' must have shape (B, H, W, {self.num_input_channels}), "
                f"got {tuple(images.shape)}"
            )
        if images.shape[1] % 32 or images.shape[2] % 32:
            raise ValueError(f"ResNet18Encoder: image height and width must be multiples of 32, got {images.shape[1:3]}")
        x = normalize_input(images).astype(self.dtype)
        widths = [c // self.width_divisor for c in ENCODER_CHANNELS]
        x = self.conv(widths[0], (7, 7), strides=(2, 2), padding=((3, 3), (3, 3)), use_bias=False, dtype=self.dtype,
                      name="conv1")(x)
        x = nn.relu(_batch_norm(train, "bn1", self.dtype)(x))
        features = [x]
        x = max_pool_3x3_stride2(x)
        for stage, (width, blocks) in enumerate(zip(widths[1:], self.stage_sizes)):
            for block in range(blocks):
                strides = 2 if stage > 0 and block == 0 else 1
                x = BasicBlock(width, strides, dtype=self.dtype, conv=self.conv,
                               name=f"layer{stage + 1}_{block}")(x, train)
            features.append(x)
        return features
