"""Networks: shapes, ranges, published sizes, the depth mapping and the torchvision converter."""

import ast
import functools
import os
import pathlib
import tempfile

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import raumvo_jax.nets
from raumvo_jax.nets import DepthNet, PoseNet, ResNet18Encoder, disparity_to_depth
from raumvo_jax.nets.convert import WeightFileError, encoder_variables, load_torchvision_resnet18
from raumvo_jax.nets.resnet import max_pool_3x3_stride2, normalize_input


def _count(tree):
    return sum(int(np.prod(x.shape)) for x in jax.tree_util.tree_leaves(tree))


def _random_state_dict(seed=0):
    """torchvision resnet18 state-dict names and shapes with random values (numpy only)."""
    rs = np.random.RandomState(seed)
    sd = {}

    def bn(prefix, c):
        sd[f"{prefix}.weight"] = rs.uniform(0.5, 1.5, c).astype(np.float32)
        sd[f"{prefix}.bias"] = rs.normal(0, 0.1, c).astype(np.float32)
        sd[f"{prefix}.running_mean"] = rs.normal(0, 0.1, c).astype(np.float32)
        sd[f"{prefix}.running_var"] = rs.uniform(0.5, 1.5, c).astype(np.float32)

    def conv(name, o, i, k):
        sd[name] = (rs.normal(0, 1, (o, i, k, k)) * np.sqrt(2.0 / (i * k * k))).astype(np.float32)

    conv("conv1.weight", 64, 3, 7)
    bn("bn1", 64)
    cin = 64
    for stage, c in enumerate((64, 128, 256, 512), 1):
        for block in range(2):
            p = f"layer{stage}.{block}"
            conv(f"{p}.conv1.weight", c, cin if block == 0 else c, 3)
            bn(f"{p}.bn1", c)
            conv(f"{p}.conv2.weight", c, c, 3)
            bn(f"{p}.bn2", c)
            if stage > 1 and block == 0:
                conv(f"{p}.downsample.0.weight", c, cin, 1)
                bn(f"{p}.downsample.1", c)
        cin = c
    return sd


def test_published_sizes():
    x = jax.ShapeDtypeStruct((2, 64, 96, 3), jnp.float32)
    depth_vars = jax.eval_shape(lambda r, a: DepthNet().init(r, a, train=False), jax.random.key(1), x)
    # torchvision's resnet18 has 11,689,512 parameters, 513,000 of them in the classifier.
    assert _count(depth_vars["params"]["encoder"]) == 11_689_512 - 513_000
    pose_vars = jax.eval_shape(lambda r, a: PoseNet().init(r, a, a, train=False), jax.random.key(2), x)
    # 6-channel stem: 64 * 3 * 49 more weights than the 3-channel one.
    assert _count(pose_vars["params"]["encoder"]) == 11_689_512 - 513_000 + 64 * 3 * 49
    # Decoder of the paper: 512*256+256, 2 x (9*256*256+256), 256*6+6.
    assert _count(pose_vars["params"]["decoder"]) == 512 * 256 + 256 + 2 * (9 * 256 * 256 + 256) + 256 * 6 + 6


@pytest.mark.slow
def test_shapes_and_ranges_of_small_networks():
    x = jax.random.uniform(jax.random.key(0), (2, 64, 96, 3), jnp.float32)
    depth_net = DepthNet(stage_sizes=(1, 1, 1, 1), width_divisor=8)
    pose_net = PoseNet(stage_sizes=(1, 1, 1, 1), width_divisor=8)

    @jax.jit
    def run(x):
        dv = depth_net.init(jax.random.key(1), x, train=False)
        pv = pose_net.init(jax.random.key(2), x, x, train=False)
        disparity, updates = depth_net.apply(dv, x, train=True, mutable=["batch_stats"])
        scaled = PoseNet(stage_sizes=(1, 1, 1, 1), width_divisor=8, translation_scale=0.1, rotation_scale=1.0)
        return (disparity, depth_net.apply(dv, x, train=False), pose_net.apply(pv, x, x[::-1], train=False), updates,
                dv, scaled.apply(pv, x, x[::-1], train=False))

    disparity_train, disparity, pose, updates, dv, pose_scaled = run(x)
    # Output scaling per part (default Monodepth2's 0.01 for all six): the same parameters give
    # the same decoder output times 0.1 (translation) and 1.0 (rotation).
    np.testing.assert_allclose(np.asarray(pose_scaled), np.asarray(pose) * np.array([10.0] * 3 + [100.0] * 3),
                               rtol=1e-5, atol=1e-9)
    assert disparity.shape == (2, 64, 96, 1) and disparity.dtype == jnp.float32
    assert bool(jnp.all((disparity > 0) & (disparity < 1)))
    assert pose.shape == (2, 6) and bool(jnp.all(jnp.isfinite(pose)))
    # train mode uses batch statistics and updates the running ones; eval mode does not.
    assert not np.allclose(np.asarray(disparity_train), np.asarray(disparity))
    old = dv["batch_stats"]["encoder"]["bn1"]["mean"]
    new = updates["batch_stats"]["encoder"]["bn1"]["mean"]
    assert not np.allclose(np.asarray(old), np.asarray(new))


@pytest.mark.parametrize("shape", [(2, 8, 12, 3), (1, 9, 7, 2)])
def test_max_pool_matches_flax_reduce_window(shape):
    import flax.linen as nn

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal(shape), jnp.float32)  # continuous: no tied maxima
    flax_pool = lambda x: nn.max_pool(x, (3, 3), strides=(2, 2), padding=((1, 1), (1, 1)))  # noqa: E731
    y, vjp = jax.vjp(max_pool_3x3_stride2, x)
    y_flax, vjp_flax = jax.vjp(flax_pool, x)
    assert y.shape == (shape[0], (shape[1] + 1) // 2, (shape[2] + 1) // 2, shape[3])
    np.testing.assert_array_equal(np.asarray(y), np.asarray(y_flax))
    g = jnp.asarray(rng.standard_normal(y.shape), jnp.float32)
    np.testing.assert_array_equal(np.asarray(vjp(g)[0]), np.asarray(vjp_flax(g)[0]))
    # Ties (a constant image): each window's gradient is split among its maxima, the total kept.
    (dx,) = jax.vjp(max_pool_3x3_stride2, jnp.zeros(shape, jnp.float32))[1](jnp.ones(y.shape, jnp.float32))
    np.testing.assert_allclose(float(jnp.sum(dx)), float(np.prod(y.shape)), rtol=1e-6)


def _max_pool_reference(x):
    """float64 numpy: 3x3 / stride 2 / pad 1 max-pool and the flat index of each window's first maximum."""
    b, h, w, c = x.shape
    ho, wo = (h + 1) // 2, (w + 1) // 2
    out = np.full((b, ho, wo, c), -np.inf)
    arg = np.zeros((b, ho, wo, c), np.int64)
    for i in range(ho):
        for j in range(wo):
            for di in range(3):
                for dj in range(3):
                    r, s = 2 * i + di - 1, 2 * j + dj - 1
                    if 0 <= r < h and 0 <= s < w:
                        take = x[:, r, s] > out[:, i, j]  # strict: the first of tied maxima keeps it
                        out[:, i, j] = np.where(take, x[:, r, s], out[:, i, j])
                        arg[:, i, j] = np.where(take, r * w + s, arg[:, i, j])
    return out, arg


@pytest.mark.parametrize("shape", [(2, 8, 12, 3), (1, 9, 7, 2)])
def test_max_pool_ties_go_to_the_first_maximum(shape):
    rng = np.random.default_rng(1)
    x = rng.integers(0, 3, shape).astype(np.float64)  # many tied maxima
    g = rng.standard_normal((shape[0], (shape[1] + 1) // 2, (shape[2] + 1) // 2, shape[3]))
    y, vjp = jax.vjp(max_pool_3x3_stride2, jnp.asarray(x))
    out, arg = _max_pool_reference(x)
    np.testing.assert_array_equal(np.asarray(y), out)
    expected = np.zeros((shape[0], shape[1] * shape[2], shape[3]))
    for bi in range(shape[0]):
        for ch in range(shape[3]):
            np.add.at(expected[bi, :, ch], arg[bi, ..., ch].ravel(), g[bi, ..., ch].ravel())
    np.testing.assert_allclose(np.asarray(vjp(jnp.asarray(g))[0]), expected.reshape(shape), rtol=1e-12, atol=1e-12)
    # forward mode is the same linear map: <jvp(t), g> == <t, vjp(g)>
    t = rng.standard_normal(shape)
    _, y_dot = jax.jvp(max_pool_3x3_stride2, (jnp.asarray(x),), (jnp.asarray(t),))
    np.testing.assert_allclose(float(jnp.vdot(y_dot, g)), float(np.vdot(t, expected.reshape(shape))), rtol=1e-12)


def test_max_pool_gradients_and_nan():
    from jax.test_util import check_grads

    x = jnp.asarray(np.random.default_rng(2).standard_normal((2, 7, 9, 3)))  # float64, tie-free
    check_grads(max_pool_3x3_stride2, (x,), order=1, modes=["fwd", "rev"], eps=1e-6)
    check_grads(jax.jit(jax.vmap(max_pool_3x3_stride2)), (x[None],), order=1, modes=["rev"], eps=1e-6)
    y = max_pool_3x3_stride2(x.at[0, 3, 4, 1].set(jnp.nan))
    assert bool(jnp.isnan(y[0, 1:3, 2, 1]).all()) and int(jnp.isnan(y).sum()) == 2  # a NaN is not hidden


def test_the_conv_field_builds_every_convolution():
    """A network's ``conv`` reaches each of its layers and changes no parameter."""
    calls = []

    def recording(lhs, rhs, *args, **kwargs):
        calls.append(tuple(rhs.shape))
        return lax.conv_general_dilated(lhs, rhs, *args, **kwargs)

    conv = functools.partial(nn.Conv, conv_general_dilated=recording)
    x = jax.ShapeDtypeStruct((2, 32, 64, 3), jnp.float32)
    small = {"stage_sizes": (1, 1, 1, 1), "width_divisor": 16}
    # DepthNet: stem, 4 blocks of 2, 3 shortcuts, 11 decoder convs; PoseNet: 12 + 4.
    for net, inputs, num_convs in ((DepthNet, (x,), 23), (PoseNet, (x, x), 16)):
        calls.clear()
        ours = jax.eval_shape(lambda *a: net(conv=conv, **small).init(jax.random.key(0), *a, train=False), *inputs)
        default = jax.eval_shape(lambda *a: net(**small).init(jax.random.key(0), *a, train=False), *inputs)
        assert jax.tree_util.tree_structure(ours) == jax.tree_util.tree_structure(default)
        assert jax.tree_util.tree_leaves(ours) == jax.tree_util.tree_leaves(default)  # shapes and dtypes
        kernels = [tuple(v.shape) for p, v in jax.tree_util.tree_leaves_with_path(ours["params"])
                   if "kernel" in jax.tree_util.keystr(p)]
        assert len(kernels) == num_convs and sorted(calls) == sorted(kernels)


def test_the_networks_import_nothing_of_the_onednn_plugin():
    """raumvo_jax.nets.onednn is a plugin for the ``conv`` field: the network modules never import it."""
    root = pathlib.Path(raumvo_jax.nets.__file__).parent
    files = sorted(root.glob("*.py"))
    assert {f.name for f in files} >= {"__init__.py", "resnet.py", "depth.py", "pose.py", "convert.py"}
    for path in files:
        for node in ast.walk(ast.parse(path.read_text(), os.fspath(path))):
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                names = [node.module or "", *(a.name for a in node.names)]
            else:
                continue
            assert not any("onednn" in name for name in names), f"{path.name}:{node.lineno} imports {names}"


def test_bad_inputs_name_the_argument():
    x = jnp.zeros((1, 64, 96, 3), jnp.float32)
    with pytest.raises(ValueError, match="multiples of 32"):
        DepthNet().init(jax.random.key(0), jnp.zeros((1, 60, 96, 3)), train=False)
    with pytest.raises(ValueError, match="image_b"):
        PoseNet().init(jax.random.key(0), x, x[:, :32], train=False)


def test_disparity_to_depth_closed_form():
    disparity = np.array([0.0, 0.25, 1.0])
    depth = disparity_to_depth(disparity, 0.1, 100.0)
    expected = 1.0 / (0.01 + (10.0 - 0.01) * disparity)
    np.testing.assert_allclose(depth, expected, rtol=1e-12)
    assert depth[0] == pytest.approx(100.0) and depth[-1] == pytest.approx(0.1)
    with pytest.raises(ValueError, match="min_depth"):
        disparity_to_depth(disparity, 1.0, 0.5)


def test_six_channel_stem_of_two_equal_frames_gives_the_three_channel_features():
    weights = _random_state_dict()
    x = jax.random.uniform(jax.random.key(3), (1, 64, 64, 3), jnp.float32)
    p3, s3 = encoder_variables(weights, 3)
    p6, s6 = encoder_variables(weights, 6)
    np.testing.assert_allclose(p6["conv1"]["kernel"][:, :, :3] * 2, p3["conv1"]["kernel"], rtol=1e-6)
    f3 = jax.jit(lambda v, a: ResNet18Encoder(3).apply(v, a, train=False))({"params": p3, "batch_stats": s3}, x)
    f6 = jax.jit(lambda v, a: ResNet18Encoder(6).apply(v, a, train=False))(
        {"params": p6, "batch_stats": s6}, jnp.concatenate([x, x], -1))
    for a, b in zip(f3, f6):
        # float32 sums in another order: absolute tolerance relative to the feature scale.
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4, atol=1e-5 * float(np.abs(a).max()))


def test_converter_refuses_a_wrong_network():
    weights = _random_state_dict()
    del weights["layer4.1.conv2.weight"]
    with pytest.raises(WeightFileError, match="missing"):
        encoder_variables(weights)
    weights = _random_state_dict()
    weights["conv1.weight"] = np.zeros((64, 3, 3, 3), np.float32)
    with pytest.raises(WeightFileError, match="conv1.weight"):
        encoder_variables(weights)


def test_parity_with_torchvision_resnet18_on_random_weights():
    torch = pytest.importorskip("torch", reason="torch (optional extra 'torch') is not installed")
    torchvision = pytest.importorskip("torchvision", reason="torchvision is not installed")
    torch.manual_seed(0)
    model = torchvision.models.resnet18(weights=None)
    with torch.no_grad():  # non-trivial BatchNorm statistics, as trained weights have
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.2, 0.2)
                m.running_var.uniform_(0.5, 1.5)
                m.weight.uniform_(0.5, 1.5)
                m.bias.uniform_(-0.2, 0.2)
    model.eval()
    with tempfile.TemporaryDirectory() as folder:
        path = os.path.join(folder, "resnet18.pth")
        torch.save(model.state_dict(), path)
        weights = load_torchvision_resnet18(path)
        torch.save({"fc.weight": torch.zeros(3, 3)}, os.path.join(folder, "bad.pth"))
        with pytest.raises(WeightFileError, match="bad.pth"):
            load_torchvision_resnet18(os.path.join(folder, "bad.pth"))
    rs = np.random.RandomState(0)
    images = rs.rand(2, 64, 96, 3).astype(np.float32)
    with torch.no_grad():
        x = torch.from_numpy(np.asarray(normalize_input(images)).transpose(0, 3, 1, 2).copy())
        f = [model.relu(model.bn1(model.conv1(x)))]
        y = model.maxpool(f[0])
        for layer in (model.layer1, model.layer2, model.layer3, model.layer4):
            y = layer(y)
            f.append(y)
    params, stats = encoder_variables(weights, 3)
    ours = jax.jit(lambda v, a: ResNet18Encoder(3).apply(v, a, train=False))(
        {"params": params, "batch_stats": stats}, jnp.asarray(images))
    for k, (a, b) in enumerate(zip(ours, f)):
        ref = b.numpy().transpose(0, 2, 3, 1)
        assert a.shape == ref.shape, k
        np.testing.assert_allclose(np.asarray(a), ref, rtol=1e-4, atol=1e-4 * float(np.abs(ref).max()), err_msg=f"f{k}")
