"""oneDNN's convolutions on CPU: an optional plugin for the networks' ``conv`` field.

The networks of :mod:`raumvo_jax.nets` take their convolution as a module field ``conv``
(``flax.linen.Conv`` by default, XLA's convolutions) and import nothing of this package.
:data:`OneDNNConv` is ``flax.linen.Conv`` with :func:`conv_general_dilated_onednn` as its
``conv_general_dilated``: the same parameters (names, shapes, initialisers), the same values to
float32 rounding, computed by oneDNN's convolution primitives on CPU and by XLA on any other
platform (:mod:`raumvo_jax.nets.onednn._conv`)::

    DepthNet(conv=OneDNNConv)   # what make_models builds for model.conv_backend = "onednn"

Needs the extra ``raumvo-jax[onednn]`` and a C++17 compiler: :func:`register` builds (cached)
and registers the custom calls, or raises :class:`OneDNNUnavailable` saying what is missing
(:mod:`raumvo_jax.nets.onednn._build`). Importing this package needs neither.
"""

from __future__ import annotations

import functools

import flax.linen as nn

from raumvo_jax.nets.onednn._build import (FORWARD_TARGET, INPUT_GRAD_TARGET, INSTALL_HINT, WEIGHT_GRAD_TARGET,
                                           OneDNNUnavailable, register)
from raumvo_jax.nets.onednn._conv import (conv_forward_onednn, conv_general_dilated_onednn, conv_input_grad_onednn,
                                          conv_weight_grad_onednn)

__all__ = ["OneDNNConv", "conv_general_dilated_onednn", "conv_forward_onednn", "conv_weight_grad_onednn",
           "conv_input_grad_onednn", "register", "OneDNNUnavailable", "INSTALL_HINT", "FORWARD_TARGET",
           "WEIGHT_GRAD_TARGET", "INPUT_GRAD_TARGET"]

# One object for the process: networks built with it compare equal (Linen modules are dataclasses),
# so jit caches keyed on them are shared.
OneDNNConv = functools.partial(nn.Conv, conv_general_dilated=conv_general_dilated_onednn)
