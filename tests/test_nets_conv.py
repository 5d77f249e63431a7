"""The oneDNN plugin (raumvo_jax.nets.onednn): forward and both gradients against XLA's and float64 references."""

import functools
import importlib.metadata
import os

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from raumvo_jax.nets import DepthNet, PoseNet, onednn as plugin
from raumvo_jax.nets.depth import Conv3x3Reflect
from raumvo_jax.nets.onednn import (OneDNNConv, OneDNNUnavailable, _build, conv_forward_onednn,
                                    conv_general_dilated_onednn, conv_input_grad_onednn, conv_weight_grad_onednn)
from raumvo_jax.nets.pose import PoseDecoder
from raumvo_jax.nets.resnet import BasicBlock
from raumvo_jax.train.state import choose_conv_backend, conv_backend, host_init, make_models

NHWC = ("NHWC", "HWIO", "NHWC")


@pytest.fixture(scope="module")
def onednn():
    """Skip (with what is missing) where oneDNN or a compiler is not installed."""
    try:
        plugin.register()
    except OneDNNUnavailable as exc:
        pytest.skip(f"oneDNN custom calls unavailable: {exc}")
    return (plugin.FORWARD_TARGET, plugin.WEIGHT_GRAD_TARGET, plugin.INPUT_GRAD_TARGET)


def _forward_reference(x, k, strides, padding):
    """y[n, i, j, co] = sum_{kh,kw,ci} xpad[n, i*sh + kh, j*sw + kw, ci] k[kh, kw, ci, co], float64."""
    x = np.pad(np.asarray(x, np.float64), ((0, 0), padding[0], padding[1], (0, 0)))
    k = np.asarray(k, np.float64)
    (sh, sw), (kh_size, kw_size) = strides, k.shape[:2]
    ho, wo = (x.shape[1] - kh_size) // sh + 1, (x.shape[2] - kw_size) // sw + 1
    y = np.zeros((x.shape[0], ho, wo, k.shape[-1]))
    for kh in range(kh_size):
        for kw in range(kw_size):
            y += np.einsum("nijc,cf->nijf", x[:, kh:kh + sh * (ho - 1) + 1:sh, kw:kw + sw * (wo - 1) + 1:sw, :], k[kh, kw])
    return y


def _weight_grad_reference(x, dy, kernel_size, strides, padding):
    """dw[kh, kw, ci, co] = sum_{n,i,j} xpad[n, i*sh + kh, j*sw + kw, ci] dy[n, i, j, co], float64."""
    x = np.pad(np.asarray(x, np.float64), ((0, 0), padding[0], padding[1], (0, 0)))
    dy = np.asarray(dy, np.float64)
    _, ho, wo, _ = dy.shape
    (sh, sw), (kh_size, kw_size) = strides, kernel_size
    dw = np.zeros((kh_size, kw_size, x.shape[-1], dy.shape[-1]))
    for kh in range(kh_size):
        for kw in range(kw_size):
            patch = x[:, kh:kh + sh * (ho - 1) + 1:sh, kw:kw + sw * (wo - 1) + 1:sw, :]
            dw[kh, kw] = np.einsum("nijc,nijf->cf", patch, dy)
    return dw


def _input_grad_reference(dy, k, input_shape, strides, padding):
    """dx[n, h, w, ci] = sum over (i, j, kh, kw) with h + top = i*sh + kh, w + left = j*sw + kw of dy k, float64."""
    dy, k = np.asarray(dy, np.float64), np.asarray(k, np.float64)
    n, h, w, ci = input_shape
    (pt, pb), (pl, pr) = padding
    (sh, sw), (kh_size, kw_size) = strides, k.shape[:2]
    _, ho, wo, _ = dy.shape
    dx = np.zeros((n, h + pt + pb, w + pl + pr, ci))
    for kh in range(kh_size):
        for kw in range(kw_size):
            dx[:, kh:kh + sh * (ho - 1) + 1:sh, kw:kw + sw * (wo - 1) + 1:sw, :] += np.einsum("nijf,cf->nijc", dy, k[kh, kw])
    return dx[:, pt:pt + h, pl:pl + w, :]


CASES = [  # (batch, H, W, Ci, Co), kernel, strides, padding
    ((2, 9, 11, 3, 5), (1, 1), (1, 1), ((0, 0), (0, 0))),
    ((3, 10, 12, 4, 6), (1, 1), (2, 2), ((0, 0), (0, 0))),          # ResNet's 1x1 stride-2 shortcut
    ((2, 9, 11, 16, 8), (3, 3), (1, 1), ((1, 1), (1, 1))),
    ((2, 10, 13, 5, 7), (3, 3), (2, 2), ((1, 1), (1, 1))),
    ((2, 9, 12, 3, 4), (3, 3), (2, 1), ((0, 2), (1, 0))),           # asymmetric padding and strides
    ((2, 20, 22, 6, 8), (7, 7), (2, 2), ((3, 3), (3, 3))),          # the stem
    ((3, 8, 9, 32, 1), (3, 3), (1, 1), ((0, 0), (0, 0))),           # the decoder's last layer (VALID)
]


@pytest.mark.parametrize("shape, kernel, strides, padding", CASES)
def test_forward_and_gradients_match_float64_references_and_xla(onednn, shape, kernel, strides, padding):
    n, h, w, ci, co = shape
    rng = np.random.default_rng(sum(shape))
    x = jnp.asarray(rng.standard_normal((n, h, w, ci)), jnp.float32)
    k = jnp.asarray(rng.standard_normal((*kernel, ci, co)), jnp.float32)
    conv = lambda c: (lambda x, k: c(x, k, strides, padding, dimension_numbers=NHWC))  # noqa: E731
    y, xla_vjp = jax.vjp(conv(lax.conv_general_dilated), x, k)
    dy = jnp.asarray(rng.standard_normal(y.shape), jnp.float32)
    reference = _weight_grad_reference(x, dy, kernel, strides, padding)
    scale = np.abs(reference).max()
    y_reference = _forward_reference(x, k, strides, padding)
    np.testing.assert_allclose(np.asarray(y), y_reference, rtol=1e-5, atol=1e-6 * np.abs(y_reference).max())

    y_direct = jax.jit(lambda x, k: conv_forward_onednn(x, k, strides, padding))(x, k)
    assert y_direct.dtype == jnp.float32 and y_direct.shape == y.shape
    np.testing.assert_allclose(np.asarray(y_direct), y_reference, rtol=1e-5, atol=1e-6 * np.abs(y_reference).max())

    direct = jax.jit(lambda x, dy: conv_weight_grad_onednn(x, dy, kernel, strides, padding))(x, dy)
    assert direct.dtype == jnp.float32 and direct.shape == (*kernel, ci, co)
    np.testing.assert_allclose(np.asarray(direct), reference, rtol=1e-5, atol=1e-6 * scale)

    dx_reference = _input_grad_reference(dy, k, x.shape, strides, padding)
    dx_scale = np.abs(dx_reference).max()
    dx_direct = jax.jit(lambda dy, k: conv_input_grad_onednn(dy, k, x.shape, strides, padding))(dy, k)
    assert dx_direct.dtype == jnp.float32 and dx_direct.shape == x.shape
    np.testing.assert_allclose(np.asarray(dx_direct), dx_reference, rtol=1e-5, atol=1e-6 * dx_scale)

    y_onednn, onednn_vjp = jax.vjp(conv(conv_general_dilated_onednn), x, k)
    dx, dk = jax.jit(onednn_vjp)(dy)
    xla_dx, xla_dk = xla_vjp(dy)
    np.testing.assert_array_equal(np.asarray(y_onednn), np.asarray(y_direct))
    np.testing.assert_array_equal(np.asarray(dx), np.asarray(dx_direct))
    np.testing.assert_allclose(np.asarray(dx), dx_reference, rtol=1e-5, atol=1e-6 * dx_scale)
    np.testing.assert_allclose(np.asarray(xla_dx), dx_reference, rtol=1e-5, atol=1e-6 * dx_scale)
    np.testing.assert_allclose(np.asarray(dk), reference, rtol=1e-5, atol=1e-6 * scale)
    np.testing.assert_allclose(np.asarray(xla_dk), reference, rtol=1e-5, atol=1e-6 * scale)


def test_string_padding_and_vmap(onednn):
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((3, 2, 9, 10, 4)), jnp.float32)  # a vmapped axis of 3
    k = jnp.asarray(rng.standard_normal((3, 3, 4, 5)), jnp.float32)

    def loss(c, padding):
        return lambda k, x: jnp.sum(jnp.sin(c(x, k, (2, 2), padding, dimension_numbers=NHWC)))

    for padding in ("SAME", "VALID"):
        ours = jax.jit(jax.vmap(jax.grad(loss(conv_general_dilated_onednn, padding)), in_axes=(None, 0)))(k, x)
        xla = jax.vmap(jax.grad(loss(lax.conv_general_dilated, padding)), in_axes=(None, 0))(k, x)
        np.testing.assert_allclose(np.asarray(ours), np.asarray(xla), rtol=1e-5, atol=1e-5 * np.abs(xla).max())


def test_unsupported_arguments_raise(onednn):
    x, k = jnp.zeros((1, 8, 8, 2), jnp.float32), jnp.zeros((3, 3, 2, 4), jnp.float32)
    with pytest.raises(ValueError, match="rhs_dilation"):
        conv_general_dilated_onednn(x, k, (1, 1), "SAME", rhs_dilation=(2, 2), dimension_numbers=NHWC)
    with pytest.raises(ValueError, match="float32 only"):
        conv_general_dilated_onednn(x.astype(jnp.bfloat16), k.astype(jnp.bfloat16), (1, 1), "SAME",
                                    dimension_numbers=NHWC)
    with pytest.raises(ValueError, match="dimension_numbers"):
        conv_general_dilated_onednn(jnp.zeros((1, 2, 8, 8), jnp.float32), jnp.zeros((4, 2, 3, 3), jnp.float32),
                                    (1, 1), "SAME", dimension_numbers=("NCHW", "OIHW", "NCHW"))
    with pytest.raises(ValueError, match=">= 0"):
        conv_general_dilated_onednn(x, k, (1, 1), ((-1, 0), (0, 0)), dimension_numbers=NHWC)


def _ffi_targets(jaxpr, counts=None):
    """{custom call target: number of calls} in a jaxpr and every jaxpr nested in it."""
    counts = {} if counts is None else counts
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "ffi_call":
            counts[eqn.params["target_name"]] = counts.get(eqn.params["target_name"], 0) + 1
        for value in eqn.params.values():
            for item in value if isinstance(value, (list, tuple)) else (value,):
                inner = getattr(item, "jaxpr", item)
                if hasattr(inner, "eqns"):
                    _ffi_targets(inner, counts)
    return counts


def test_networks_send_every_convolution_through_the_custom_calls(onednn):
    """make_models' "onednn" reaches each convolution of DepthNet and PoseNet (lowered, not compiled)."""
    images = jax.ShapeDtypeStruct((2, 32, 64, 3), jnp.float32)
    small = {"encoder_blocks": [1, 1, 1, 1], "width_divisor": 16}
    (depth_xla, pose_xla), (depth_net, pose_net) = make_models(small), make_models({**small, "conv_backend": "onednn"})
    assert depth_net.conv is pose_net.conv is OneDNNConv and depth_xla.conv is pose_xla.conv is nn.Conv
    for xla_net, net, inputs in ((depth_xla, depth_net, (images,)), (pose_xla, pose_net, (images, images))):
        variables = jax.eval_shape(lambda *x: xla_net.init(jax.random.key(0), *x), *inputs)

        def loss(net, params, batch_stats, *x):
            out, _ = net.apply({"params": params, "batch_stats": batch_stats}, *x, train=True, mutable=["batch_stats"])
            return jnp.sum(out)

        num_kernels = sum("kernel" in jax.tree_util.keystr(p) for p, _ in
                          jax.tree_util.tree_leaves_with_path(variables["params"]))
        args = (variables["params"], variables["batch_stats"], *inputs)
        ours = _ffi_targets(jax.make_jaxpr(jax.grad(functools.partial(loss, net)))(*args).jaxpr)
        xla = _ffi_targets(jax.make_jaxpr(jax.grad(functools.partial(loss, xla_net)))(*args).jaxpr)
        # DepthNet: stem, 4 blocks of 2, 3 shortcuts, 11 decoder convs; PoseNet: 12 + 4.
        assert num_kernels == (23 if net is depth_net else 16)
        assert ours == {target: num_kernels for target in onednn}  # a forward and both gradients each
        assert xla == {}


class _TinyNet(nn.Module):
    """One of each convolution the networks use: stem-like 7x7/2, a stride-2 BasicBlock, the decoders'."""

    conv: object

    @nn.compact
    def __call__(self, x):
        x = nn.relu(self.conv(8, (7, 7), strides=(2, 2), padding=((3, 3), (3, 3)), use_bias=False)(x))
        x = BasicBlock(16, 2, conv=self.conv)(x, train=True)
        x = nn.elu(Conv3x3Reflect(4, conv=self.conv)(x))
        return PoseDecoder(channels=8, conv=self.conv)(x)


@pytest.mark.slow
def test_tiny_network_gradient_equal_with_both_backends(onednn):
    images = jax.random.uniform(jax.random.key(0), (3, 16, 24, 6), jnp.float32)
    abstract = jax.eval_shape(lambda x: _TinyNet(nn.Conv).init(jax.random.key(1), x), images)
    variables = host_init(abstract, np.array([0, 1], np.uint32), 0)  # numpy draws: no threefry to compile

    def loss(conv):
        def f(params):
            pose, _ = _TinyNet(conv).apply({**variables, "params": params}, images, mutable=["batch_stats"])
            return jnp.sum(jnp.sin(100.0 * pose))
        return jax.jit(jax.value_and_grad(f))

    (value, grads), (xla_value, xla_grads) = loss(OneDNNConv)(variables["params"]), loss(nn.Conv)(variables["params"])
    np.testing.assert_allclose(float(value), float(xla_value), rtol=1e-6)
    leaves = jax.tree_util.tree_leaves_with_path(grads)
    assert len(leaves) == len(jax.tree_util.tree_leaves(xla_grads)) > 10
    for (path, g), x in zip(leaves, jax.tree_util.tree_leaves(xla_grads)):
        np.testing.assert_allclose(np.asarray(g), np.asarray(x), rtol=2e-5, atol=2e-5 * float(np.abs(x).max()),
                                   err_msg=jax.tree_util.keystr(path))


def test_other_platforms_use_xla(onednn):
    """Lowered for a GPU, the convolution and its gradients are XLA's, no custom call (no GPU needed)."""
    x, k = jnp.ones((1, 8, 8, 2), jnp.float32), jnp.ones((3, 3, 2, 4), jnp.float32)
    grad = jax.jit(jax.grad(lambda x, k: jnp.sum(jnp.sin(conv_general_dilated_onednn(x, k, (1, 1), "SAME",
                                                                                       dimension_numbers=NHWC))),
                            argnums=(0, 1)))
    text = jax.export.export(grad, platforms=["cuda"])(x, k).mlir_module()
    assert "stablehlo.convolution" in text
    for target in onednn:
        assert target not in text and target in grad.lower(x, k).as_text()  # on this CPU, the custom calls


def test_backend_names_and_missing_onednn(monkeypatch):
    assert conv_backend({}) == "xla"  # the default: nothing changes without the extra
    for nets in (make_models({}), make_models({"conv_backend": "onednn", "dtype": "bfloat16"}, xla_convolutions=True)):
        assert [net.conv for net in nets] == [nn.Conv, nn.Conv]  # nothing checked or built for XLA's
    assert DepthNet().conv is PoseNet().conv is nn.Conv
    with pytest.raises(ValueError, match=r"config model.conv_backend must be one of \['auto', 'xla', 'onednn'\], got 'cudnn'"):
        conv_backend({"conv_backend": "cudnn"})
    with pytest.raises(ValueError, match="config model.conv_backend='onednn' needs model.dtype 'float32'"):
        conv_backend({"conv_backend": "onednn", "dtype": "bfloat16"})

    _without_onednn(monkeypatch)
    with pytest.raises(ValueError, match=r"config model.conv_backend='onednn': oneDNN is not installed .*"
                                         r"pip install 'raumvo-jax\[onednn\]'"):
        make_models({"conv_backend": "onednn"})
    x, k = jnp.zeros((1, 8, 8, 2), jnp.float32), jnp.zeros((3, 3, 2, 4), jnp.float32)
    with pytest.raises(OneDNNUnavailable, match="oneDNN is not installed"):  # at the first trace, not when lowering
        jax.eval_shape(lambda x, k: conv_general_dilated_onednn(x, k, (1, 1), "SAME", dimension_numbers=NHWC), x, k)


def test_missing_compiler_and_cached_build(onednn, monkeypatch, tmp_path):
    monkeypatch.setattr(_build.shutil, "which", lambda name: None)
    monkeypatch.setenv("CXX", "")
    with pytest.raises(OneDNNUnavailable, match="no C.. compiler found"):
        _build._build_plan()
    monkeypatch.undo()
    # The build's name follows its content: another source is another library, never a stale one.
    monkeypatch.setenv("RAUMVO_JAX_CACHE_DIR", os.fspath(tmp_path))
    target, _ = _build._build_plan()
    assert target.parent == tmp_path / "onednn" and target.name.startswith("conv_onednn-")
    changed = tmp_path / "conv_backend.cc"
    changed.write_text(_build._SOURCE.read_text() + "\n// changed\n")
    monkeypatch.setattr(_build, "_SOURCE", changed)
    assert _build._build_plan()[0] != target


def _without_onednn(monkeypatch):
    """As on a machine without the onednn wheels (the custom calls not registered in this process)."""
    real = importlib.metadata.distribution

    def no_onednn(name):
        if name.startswith("onednn"):
            raise importlib.metadata.PackageNotFoundError(name)
        return real(name)

    monkeypatch.setattr(_build, "_registered", False)
    monkeypatch.setattr(importlib.metadata, "distribution", no_onednn)


def test_auto_picks_onednn_where_it_runs(onednn):
    assert choose_conv_backend({"conv_backend": "auto"}) == ("onednn", "model.conv_backend='auto': oneDNN's "
                                                                       "convolutions on the CPU")
    assert [net.conv for net in make_models({"conv_backend": "auto"})] == [OneDNNConv, OneDNNConv]
    from raumvo_jax import configs

    config = configs.load("paper", ["model.conv_backend=auto"])  # a config key like the others
    assert choose_conv_backend(config.model)[0] == "onednn"


def test_auto_falls_back_to_xla_and_says_why(monkeypatch):
    backend, why = choose_conv_backend({"conv_backend": "auto", "dtype": "bfloat16"})
    assert backend == "xla" and "need float32, model.dtype is 'bfloat16'" in why
    monkeypatch.setattr(jax, "default_backend", lambda: "gpu")
    assert choose_conv_backend({"conv_backend": "auto"}) == ("xla", "model.conv_backend='auto': XLA's "
                                                                    "convolutions on gpu")
    monkeypatch.undo()
    _without_onednn(monkeypatch)
    backend, why = choose_conv_backend({"conv_backend": "auto"})
    assert backend == "xla" and why.startswith("model.conv_backend='auto': XLA's convolutions, oneDNN's cannot run "
                                               "here (oneDNN is not installed (onednn-")
    assert [net.conv for net in make_models({"conv_backend": "auto"})] == [nn.Conv, nn.Conv]
    with pytest.raises(ValueError, match="config model.conv_backend='onednn': oneDNN is not installed"):
        conv_backend({"conv_backend": "onednn"})  # asked for by name: an error, never a silent fallback
