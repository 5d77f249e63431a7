"""The oneDNN convolution: ``lax.conv_general_dilated``'s signature, run by oneDNN on CPU.

:func:`conv_general_dilated_onednn` is the same convolution as ``lax.conv_general_dilated`` with
a ``jax.custom_vjp``: on CPU the forward pass and both gradients are oneDNN's convolution
primitives through XLA FFI custom calls; on any other platform all three are XLA's
(``jax.lax.platform_dependent``, decided when lowering), so the same code runs on GPU. Why:
XLA CPU's convolutions and their gradients are slower than oneDNN's on the networks' shapes
(docs/notes/issue-7.md, docs/notes/issue-14-nets.md, benchmarks/bench_conv_onednn.py).

Supported: float32, 2-D NHWC / HWIO / NHWC, no dilation, one feature group, non-negative
padding; anything else is a ValueError at trace time. Reverse mode only (``jax.grad`` /
``jax.vjp``; a custom_vjp has no forward-mode rule), not differentiable twice. The values equal
XLA's to float32 rounding (another summation order), not bit for bit.

:func:`conv_forward_onednn`, :func:`conv_weight_grad_onednn` and :func:`conv_input_grad_onednn`
are the custom calls alone (CPU only).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from raumvo_jax.nets.onednn._build import FORWARD_TARGET, INPUT_GRAD_TARGET, WEIGHT_GRAD_TARGET, register

__all__ = ["conv_general_dilated_onednn", "conv_forward_onednn", "conv_weight_grad_onednn", "conv_input_grad_onednn"]

_NHWC = ("NHWC", "HWIO", "NHWC")


def _attributes(strides, padding):
    (pt, pb), (pl, pr) = padding
    return dict(stride_h=np.int64(strides[0]), stride_w=np.int64(strides[1]), pad_top=np.int64(pt),
                pad_bottom=np.int64(pb), pad_left=np.int64(pl), pad_right=np.int64(pr))


def conv_forward_onednn(x, w, strides, padding):
    """A 2-D convolution by oneDNN (CPU only).

    x (N, H, W, Ci) float32, w (KH, KW, Ci, Co) float32 (HWIO); strides (sh, sw); padding
    ((top, bottom), (left, right)) of zeros, >= 0. Returns y (N, Ho, Wo, Co) float32 with
    Ho = (H + top + bottom - KH) // sh + 1 (and W alike), the cross-correlation of
    ``lax.conv_general_dilated``. Under ``vmap`` the call runs once per element.
    """
    register()
    (pt, pb), (pl, pr) = padding
    ho = (x.shape[1] + pt + pb - w.shape[0]) // strides[0] + 1
    wo = (x.shape[2] + pl + pr - w.shape[1]) // strides[1] + 1
    result = jax.ShapeDtypeStruct((x.shape[0], ho, wo, w.shape[-1]), jnp.float32)
    return jax.ffi.ffi_call(FORWARD_TARGET, result, vmap_method="sequential")(x, w, **_attributes(strides, padding))


def conv_weight_grad_onednn(x, dy, kernel_size, strides, padding):
    """Kernel gradient of a 2-D convolution by oneDNN (CPU only).

    x (N, H, W, Ci) float32 (the convolution's input), dy (N, Ho, Wo, Co) float32 (the
    gradient of its output); kernel_size (KH, KW); strides, padding as
    :func:`conv_forward_onednn`. Returns dw (KH, KW, Ci, Co) float32 (HWIO), the gradient of
    ``sum(dy * conv(x, w))`` with respect to w. Under ``vmap`` the call runs once per element.
    """
    register()
    result = jax.ShapeDtypeStruct((*kernel_size, x.shape[-1], dy.shape[-1]), jnp.float32)
    return jax.ffi.ffi_call(WEIGHT_GRAD_TARGET, result, vmap_method="sequential")(x, dy,
                                                                                 **_attributes(strides, padding))


def conv_input_grad_onednn(dy, w, input_shape, strides, padding):
    """Input gradient of a 2-D convolution by oneDNN (CPU only).

    dy (N, Ho, Wo, Co) float32 (the gradient of the convolution's output), w (KH, KW, Ci, Co)
    float32 (HWIO); input_shape (N, H, W, Ci) of the convolution's input; strides, padding as
    :func:`conv_forward_onednn`. Returns dx (N, H, W, Ci) float32, the gradient of
    ``sum(dy * conv(x, w))`` with respect to x. Under ``vmap`` the call runs once per element.
    """
    register()
    result = jax.ShapeDtypeStruct(tuple(int(d) for d in input_shape), jnp.float32)
    return jax.ffi.ffi_call(INPUT_GRAD_TARGET, result, vmap_method="sequential")(dy, w,
                                                                                **_attributes(strides, padding))


def _check_supported(lhs, rhs, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count,
                     batch_group_count, preferred_element_type):
    name = "conv_general_dilated_onednn"
    if lhs.ndim != 4 or rhs.ndim != 4:
        raise ValueError(f"{name}: 2-D convolutions only (rank-4 lhs and rhs), got {lhs.shape} and {rhs.shape}")
    given = lax.conv_dimension_numbers(lhs.shape, rhs.shape, dimension_numbers)
    if given != lax.conv_dimension_numbers(lhs.shape, rhs.shape, _NHWC):
        raise ValueError(f"{name}: dimension_numbers must be {_NHWC} (as flax.linen.Conv's), got {dimension_numbers}")
    for arg, value in (("lhs_dilation", lhs_dilation), ("rhs_dilation", rhs_dilation)):
        if value is not None and tuple(value) != (1, 1):
            raise ValueError(f"{name}: {arg} must be 1, got {value}")
    if feature_group_count != 1 or batch_group_count != 1:
        raise ValueError(f"{name}: feature_group_count and batch_group_count must be 1, "
                         f"got {feature_group_count}, {batch_group_count}")
    if lhs.dtype != jnp.float32 or rhs.dtype != jnp.float32 or preferred_element_type not in (None, jnp.float32):
        raise ValueError(f"{name}: float32 only (use XLA's convolution for other dtypes), "
                         f"got lhs {lhs.dtype}, rhs {rhs.dtype}, preferred_element_type {preferred_element_type}")


def conv_general_dilated_onednn(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
                                dimension_numbers=None, feature_group_count=1, batch_group_count=1, precision=None,
                                preferred_element_type=None):
    """``lax.conv_general_dilated`` (same signature) run by oneDNN on CPU (module docstring).

    lhs (N, H, W, Ci) float32, rhs (KH, KW, Ci, Co) float32 -> (N, Ho, Wo, Co) float32.
    Unsupported arguments raise ValueError at trace time; ``precision`` applies to XLA's
    convolutions (everything off CPU).
    """
    _check_supported(lhs, rhs, lhs_dilation, rhs_dilation, dimension_numbers, feature_group_count, batch_group_count,
                     preferred_element_type)
    register()  # here, not only when lowering: a missing oneDNN is reported at the first trace
    strides = tuple(int(s) for s in window_strides)
    if isinstance(padding, str):
        pads = lax.padtype_to_pads(lhs.shape[1:3], rhs.shape[:2], strides, padding)
    else:
        pads = padding
    pads = tuple((int(lo), int(hi)) for lo, hi in pads)
    if min(min(p) for p in pads) < 0:
        raise ValueError(f"conv_general_dilated_onednn: padding must be >= 0, got {pads}")
    return _conv(lhs, rhs, strides, pads, precision)


def _xla_conv(x, w, strides, pads, precision):
    return lax.conv_general_dilated(x, w, strides, pads, dimension_numbers=_NHWC, precision=precision)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv(x, w, strides, pads, precision):
    return lax.platform_dependent(x, w, cpu=lambda x, w: conv_forward_onednn(x, w, strides, pads),
                                  default=lambda x, w: _xla_conv(x, w, strides, pads, precision))


def _conv_fwd(x, w, strides, pads, precision):
    return _conv(x, w, strides, pads, precision), (x, w)


def _conv_bwd(strides, pads, precision, residuals, dy):
    x, w = residuals

    def xla_grads(x, w, dy):
        return jax.vjp(lambda x_, w_: _xla_conv(x_, w_, strides, pads, precision), x, w)[1](dy)

    def onednn_grads(x, w, dy):
        return (conv_input_grad_onednn(dy, w, x.shape, strides, pads),
                conv_weight_grad_onednn(x, dy, w.shape[:2], strides, pads))

    return lax.platform_dependent(x, w, dy, cpu=onednn_grads, default=xla_grads)


_conv.defvjp(_conv_fwd, _conv_bwd)
