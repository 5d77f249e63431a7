"""Depth and pose networks (Flax Linen, NHWC).

Public API (stable): :class:`DepthNet`, :func:`disparity_to_depth`,
:class:`PoseNet`, :class:`ResNet18Encoder`; :mod:`raumvo_jax.nets.convert`
turns a torchvision ResNet18 weight file into encoder parameters.

Each network takes its convolution as a field ``conv`` (:data:`ConvDef`, default
``flax.linen.Conv``: XLA's convolutions) and passes it to every layer. The optional CPU plugin
:mod:`raumvo_jax.nets.onednn` provides one (``OneDNNConv``); nothing here imports it.
"""

from raumvo_jax.nets.depth import DepthNet, disparity_to_depth
from raumvo_jax.nets.pose import PoseNet
from raumvo_jax.nets.resnet import ENCODER_CHANNELS, ConvDef, ResNet18Encoder, normalize_input

__all__ = ["DepthNet", "PoseNet", "ResNet18Encoder", "disparity_to_depth", "normalize_input", "ENCODER_CHANNELS",
           "ConvDef"]
