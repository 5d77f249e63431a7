"""SuperPoint port: converter on a synthetic official state dict, model against a float64 NumPy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raumvo_jax.features import convert
from raumvo_jax.features.superpoint import SuperPoint, simple_nms


def official_superpoint_keys():
    """The official state-dict names and shapes, written out independently of the converter."""
    layers = [("conv1a", 1, 64, 3), ("conv1b", 64, 64, 3), ("conv2a", 64, 64, 3), ("conv2b", 64, 64, 3),
              ("conv3a", 64, 128, 3), ("conv3b", 128, 128, 3), ("conv4a", 128, 128, 3), ("conv4b", 128, 128, 3),
              ("convPa", 128, 256, 3), ("convPb", 256, 65, 1), ("convDa", 128, 256, 3), ("convDb", 256, 256, 1)]
    out = {}
    for name, cin, cout, k in layers:
        out[f"{name}.weight"] = (cout, cin, k, k)
        out[f"{name}.bias"] = (cout,)
    return out


@pytest.fixture(scope="module")
def state_dict():
    rng = np.random.default_rng(0)
    sd = {}
    for key, shape in official_superpoint_keys().items():
        fan_in = np.prod(shape[1:]) if len(shape) > 1 else 256
        sd[key] = (rng.uniform(-1, 1, shape) / np.sqrt(fan_in)).astype(np.float32)
    sd["convPb.weight"] *= 8  # a peakier heatmap than PyTorch's init gives, so NMS and thresholds matter
    return sd


# --- float64 NumPy reference, NCHW as the official code -------------------------------------------

def conv(x, w, b):
    """x (C, H, W), w (O, C, k, k) with zero padding k // 2."""
    k = w.shape[2]
    p = k // 2
    xp = np.pad(x, ((0, 0), (p, p), (p, p)))
    h, wd = x.shape[1:]
    out = np.zeros((w.shape[0], h, wd))
    for dy in range(k):
        for dx in range(k):
            out += np.einsum("oc,chw->ohw", w[:, :, dy, dx], xp[:, dy:dy + h, dx:dx + wd])
    return out + b[:, None, None]


def pool(x):
    c, h, w = x.shape
    x = x[:, : h // 2 * 2, : w // 2 * 2]
    return x.reshape(c, h // 2, 2, w // 2, 2).max(axis=(2, 4))


def window_max(x, r):
    h, w = x.shape
    out = np.empty_like(x)
    for i in range(h):
        for j in range(w):
            out[i, j] = x[max(0, i - r):i + r + 1, max(0, j - r):j + r + 1].max()
    return out


def nms_reference(scores, r):
    max_mask = scores == window_max(scores, r)
    for _ in range(2):
        supp = window_max(max_mask.astype(float), r) > 0
        supp_scores = np.where(supp, 0.0, scores)
        max_mask |= (supp_scores == window_max(supp_scores, r)) & ~supp
    return np.where(max_mask, scores, 0.0)


def grid_sample_align_corners(dense, gx, gy):
    """torch grid_sample(bilinear, zeros, align_corners=True) of dense (C, h, w) at normalised (gx, gy)."""
    c, h, w = dense.shape
    x = (gx + 1) / 2 * (w - 1)
    y = (gy + 1) / 2 * (h - 1)
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(c)
    for xi, yi in ((x0, y0), (x0 + 1, y0), (x0, y0 + 1), (x0 + 1, y0 + 1)):
        weight = (1 - abs(x - xi)) * (1 - abs(y - yi))
        if 0 <= xi < w and 0 <= yi < h:
            out += weight * dense[:, yi, xi]
    return out


def superpoint_reference(sd, image, nms_radius, threshold, border, max_keypoints):
    sd = {k: v.astype(np.float64) for k, v in sd.items()}
    x = image[None].astype(np.float64)
    for i, name in enumerate(["conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b"]):
        x = np.maximum(conv(x, sd[f"{name}.weight"], sd[f"{name}.bias"]), 0)
        if i in (1, 3, 5):
            x = pool(x)
    logits = conv(np.maximum(conv(x, sd["convPa.weight"], sd["convPa.bias"]), 0), sd["convPb.weight"], sd["convPb.bias"])
    e = np.exp(logits - logits.max(0))
    prob = (e / e.sum(0))[:-1]
    _, h, w = prob.shape
    heat = np.zeros((8 * h, 8 * w))
    for c in range(64):  # bin c of cell (i, j) is pixel (8 i + c // 8, 8 j + c % 8)
        heat[c // 8::8, c % 8::8] = prob[c]
    nms = nms_reference(heat, nms_radius)
    rows, cols = np.nonzero(nms > threshold)
    keep = (rows >= border) & (rows < 8 * h - border) & (cols >= border) & (cols < 8 * w - border)
    rows, cols = rows[keep], cols[keep]
    scores = nms[rows, cols]
    order = np.argsort(-scores)[:max_keypoints]
    rows, cols, scores = rows[order], cols[order], scores[order]
    dense = conv(np.maximum(conv(x, sd["convDa.weight"], sd["convDa.bias"]), 0), sd["convDb.weight"], sd["convDb.bias"])
    dense = dense / np.maximum(np.linalg.norm(dense, axis=0), 1e-12)
    s = 8
    desc = []
    for r, c in zip(rows, cols):
        gx = (c - s / 2 + 0.5) / (w * s - s / 2 - 0.5) * 2 - 1
        gy = (r - s / 2 + 0.5) / (h * s - s / 2 - 0.5) * 2 - 1
        d = grid_sample_align_corners(dense, gx, gy)
        desc.append(d / max(np.linalg.norm(d), 1e-12))
    return np.stack([cols, rows], 1).astype(float), scores, np.array(desc).reshape(-1, 256), heat


# --- tests ------------------------------------------------------------------------------------------

def test_converter_fills_every_parameter(state_dict):
    variables = convert.superpoint_variables(state_dict)
    model = SuperPoint(max_keypoints=8)
    want = jax.eval_shape(model.init, jax.random.PRNGKey(0), jnp.zeros((1, 16, 16, 1), jnp.float32))
    got = jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), variables)
    assert got == jax.tree_util.tree_map(lambda x: (x.shape, x.dtype), want)
    # OIHW -> HWIO
    np.testing.assert_array_equal(variables["params"]["conv2a"]["kernel"][1, 2, 5, 7],
                                  state_dict["conv2a.weight"][7, 5, 1, 2])


@pytest.mark.parametrize("height, width, max_keypoints", [(24, 32, 200), (27, 35, 6)])
def test_model_matches_numpy_reference(state_dict, height, width, max_keypoints):
    rng = np.random.default_rng(1)
    image = rng.uniform(0, 1, (height, width)).astype(np.float32)
    model = SuperPoint(nms_radius=1, keypoint_threshold=0.005, remove_borders=1, max_keypoints=max_keypoints)
    out = jax.jit(model.apply)(convert.superpoint_variables(state_dict), jnp.asarray(image[None, :, :, None]))
    kp, scores, desc, heat = superpoint_reference(state_dict, image, 1, 0.005, 1, max_keypoints)
    assert len(kp) >= 6
    n = int(out.mask[0].sum())
    assert n == len(kp) and out.keypoints.shape == (1, max_keypoints, 2)
    assert bool(jnp.all(out.mask[0, :n])) and not bool(jnp.any(out.mask[0, n:]))
    np.testing.assert_allclose(np.asarray(out.heatmap[0]), heat, atol=2e-6)
    np.testing.assert_array_equal(np.asarray(out.keypoints[0, :n]), kp)
    np.testing.assert_allclose(np.asarray(out.scores[0, :n]), scores, atol=2e-6)
    np.testing.assert_allclose(np.asarray(out.descriptors[0, :n]), desc, atol=2e-5)
    assert np.all(np.asarray(out.descriptors[0, n:]) == 0) and np.all(np.asarray(out.scores[0, n:]) == 0)
    assert out.keypoints.dtype == jnp.float32


def test_nms_against_reference():
    rng = np.random.default_rng(2)
    scores = rng.uniform(0, 1, (2, 13, 17)).astype(np.float32)
    got = np.asarray(simple_nms(jnp.asarray(scores), 2))
    for b in range(2):
        np.testing.assert_array_equal(got[b], nms_reference(scores[b].astype(np.float64), 2).astype(np.float32))
    with pytest.raises(ValueError, match="nms_radius"):
        simple_nms(jnp.asarray(scores), -1)


def test_bad_inputs(state_dict):
    variables = convert.superpoint_variables(state_dict)
    with pytest.raises(ValueError, match=r"'images' must be \(B, H, W, 1\)"):
        SuperPoint().apply(variables, jnp.zeros((1, 16, 16, 3), jnp.float32))
    with pytest.raises(ValueError, match="at least 8x8"):
        SuperPoint().apply(variables, jnp.zeros((1, 4, 16, 1), jnp.float32))


def test_converter_names_missing_unexpected_and_misshaped_keys(state_dict):
    bad = dict(state_dict)
    del bad["conv3b.bias"]
    bad["conv9.weight"] = np.zeros(3, np.float32)
    bad["convDb.weight"] = np.zeros((128, 256, 1, 1), np.float32)
    with pytest.raises(ValueError) as err:
        convert.superpoint_variables(bad, source="sp.pth")
    message = str(err.value)
    assert message.startswith("sp.pth: not a SuperPoint state dict")
    assert "missing keys: conv3b.bias" in message and "unexpected keys: conv9.weight" in message
    assert "convDb.weight (expected (256, 256, 1, 1), got (128, 256, 1, 1))" in message
    _, superglue = convert.random_state_dicts(0, num_gnn_layers=2)
    with pytest.raises(ValueError, match=r"this looks like a SuperGlue weight file"):
        convert.superpoint_variables(superglue, source="superglue_outdoor.pth")


def test_load_state_dict_files(tmp_path, state_dict):
    path = tmp_path / "superpoint_v1.npz"
    np.savez(path, **state_dict)
    loaded = convert.load_state_dict(path)
    assert set(loaded) == set(state_dict)
    np.testing.assert_array_equal(loaded["conv1a.weight"], state_dict["conv1a.weight"])
    with pytest.raises(FileNotFoundError, match="weight file not found"):
        convert.load_state_dict(tmp_path / "missing.pth")
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="junk.npz: unreadable .npz weight file"):
        convert.load_state_dict(tmp_path / "junk.npz")
    try:
        import torch
    except ImportError:
        (tmp_path / "w.pth").write_bytes(b"x")
        with pytest.raises(ValueError, match="needs torch"):
            convert.load_state_dict(tmp_path / "w.pth")
    else:
        torch.save({k: torch.from_numpy(v) for k, v in state_dict.items()}, tmp_path / "w.pth")
        np.testing.assert_array_equal(convert.load_state_dict(tmp_path / "w.pth")["convPb.bias"],
                                      state_dict["convPb.bias"])
