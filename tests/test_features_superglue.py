"""SuperGlue port: converter on a synthetic official state dict, model against a float64 NumPy
reference on tiny unpadded sets, optimal-transport marginals, and the SuperPoint + SuperGlue matcher."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raumvo_jax.features import convert, get_matcher, match_pair
from raumvo_jax.features.superglue import SuperGlue, log_optimal_transport

D = 16            # descriptor size of the tiny model (4 heads of 4)
ENCODER = (4, 8)  # keypoint encoder widths
LAYERS = ("self", "cross", "self")


def official_superglue_keys(d, encoder, num_layers):
    """Official state-dict names and shapes (models/superglue.py), written out independently."""
    keys = {}

    def mlp(prefix, channels):
        # nn.Sequential: Conv1d, BatchNorm1d, ReLU, Conv1d, ... (no norm after the last conv)
        index = 0
        for i in range(1, len(channels)):
            keys[f"{prefix}.{index}.weight"] = (channels[i], channels[i - 1], 1)
            keys[f"{prefix}.{index}.bias"] = (channels[i],)
            if i < len(channels) - 1:
                for p in ("weight", "bias", "running_mean", "running_var"):
                    keys[f"{prefix}.{index + 1}.{p}"] = (channels[i],)
                keys[f"{prefix}.{index + 1}.num_batches_tracked"] = ()
                index += 3
            else:
                index += 1

    mlp("kenc.encoder", [3, *encoder, d])
    for layer in range(num_layers):
        for sub in ("merge", "proj.0", "proj.1", "proj.2"):
            keys[f"gnn.layers.{layer}.attn.{sub}.weight"] = (d, d, 1)
            keys[f"gnn.layers.{layer}.attn.{sub}.bias"] = (d,)
        mlp(f"gnn.layers.{layer}.mlp", [2 * d, 2 * d, d])
    keys["final_proj.weight"] = (d, d, 1)
    keys["final_proj.bias"] = (d,)
    keys["bin_score"] = ()
    return keys


def random_state(keys, seed):
    rng = np.random.default_rng(seed)
    sd = {}
    for key, shape in keys.items():
        if key.endswith("num_batches_tracked"):
            sd[key] = np.array(7, np.int64)
        elif key.endswith("running_var"):
            sd[key] = rng.uniform(0.5, 2.0, shape).astype(np.float32)
        elif len(shape) == 3:
            sd[key] = (rng.uniform(-1, 1, shape) / np.sqrt(shape[1])).astype(np.float32)
        else:
            sd[key] = rng.uniform(-0.5, 0.5, shape).astype(np.float32)
    sd["final_proj.weight"] *= 6  # peaky scores, so that the tiny random model produces real matches
    sd["bin_score"] = np.array(0.5, np.float32)
    return sd


@pytest.fixture(scope="module")
def state_dict():
    return random_state(official_superglue_keys(D, ENCODER, len(LAYERS)), seed=0)


# --- float64 NumPy reference in the official (B = 1, C, N) layout ---------------------------------

def mlp_reference(sd, prefix, x, num_layers):
    index = 0
    for i in range(num_layers):
        x = sd[f"{prefix}.{index}.weight"][:, :, 0] @ x + sd[f"{prefix}.{index}.bias"][:, None]
        if i < num_layers - 1:
            p = f"{prefix}.{index + 1}"
            x = (x - sd[f"{p}.running_mean"][:, None]) / np.sqrt(sd[f"{p}.running_var"][:, None] + 1e-5)
            x = np.maximum(x * sd[f"{p}.weight"][:, None] + sd[f"{p}.bias"][:, None], 0)
            index += 3
    return x


def attention_reference(sd, prefix, x, source, heads=4):
    d = x.shape[0]
    dim = d // heads
    conv = lambda name, y: sd[f"{prefix}.{name}.weight"][:, :, 0] @ y + sd[f"{prefix}.{name}.bias"][:, None]
    q, k, v = conv("proj.0", x), conv("proj.1", source), conv("proj.2", source)
    out = np.zeros_like(q)
    for h in range(heads):
        channels = np.arange(dim) * heads + h  # torch's view(B, dim, heads, N)
        logits = q[channels].T @ k[channels] / np.sqrt(dim)
        prob = np.exp(logits - logits.max(1, keepdims=True))
        prob /= prob.sum(1, keepdims=True)
        out[channels] = v[channels] @ prob.T
    return conv("merge", out)


def superglue_reference(sd, kp0, s0, d0, size0, kp1, s1, d1, size1, iterations, threshold):
    sd = {k: np.asarray(v, np.float64) for k, v in sd.items()}

    def norm(kp, size):
        size = np.asarray(size, np.float64)
        return (kp - size / 2) / (size.max() * 0.7)

    layers = len(ENCODER) + 1
    x0 = d0.T + mlp_reference(sd, "kenc.encoder", np.concatenate([norm(kp0, size0).T, s0[None]]), layers)
    x1 = d1.T + mlp_reference(sd, "kenc.encoder", np.concatenate([norm(kp1, size1).T, s1[None]]), layers)
    for i, kind in enumerate(LAYERS):
        p = f"gnn.layers.{i}"
        src0, src1 = (x1, x0) if kind == "cross" else (x0, x1)
        m0 = attention_reference(sd, f"{p}.attn", x0, src0)
        m1 = attention_reference(sd, f"{p}.attn", x1, src1)
        delta0 = mlp_reference(sd, f"{p}.mlp", np.concatenate([x0, m0]), 2)
        delta1 = mlp_reference(sd, f"{p}.mlp", np.concatenate([x1, m1]), 2)
        x0, x1 = x0 + delta0, x1 + delta1
    proj = lambda y: sd["final_proj.weight"][:, :, 0] @ y + sd["final_proj.bias"][:, None]
    scores = proj(x0).T @ proj(x1) / np.sqrt(D)
    m, n = scores.shape
    Z = np.full((m + 1, n + 1), float(sd["bin_score"]))
    Z[:m, :n] = scores
    norm_ = -np.log(m + n)
    log_mu = np.r_[np.full(m, norm_), np.log(n) + norm_]
    log_nu = np.r_[np.full(n, norm_), np.log(m) + norm_]
    u, v = np.zeros(m + 1), np.zeros(n + 1)
    lse = lambda a, axis: np.log(np.exp(a - a.max(axis, keepdims=True)).sum(axis)) + a.max(axis)
    for _ in range(iterations):
        u = log_mu - lse(Z + v[None, :], 1)
        v = log_nu - lse(Z + u[:, None], 0)
    Z = Z + u[:, None] + v[None, :] - norm_
    inner = Z[:-1, :-1]
    i0, i1 = inner.argmax(1), inner.argmax(0)
    mutual0 = i1[i0] == np.arange(m)
    scores0 = np.where(mutual0, np.exp(inner.max(1)), 0.0)
    matches0 = np.where(mutual0 & (scores0 > threshold), i0, -1)
    return Z, matches0, scores0


def tiny_sets(seed=1):
    rng = np.random.default_rng(seed)
    m, n = 5, 7
    kp0 = rng.uniform(0, [40, 30], (m, 2))
    kp1 = np.concatenate([kp0 + rng.normal(0, 0.5, (m, 2)), rng.uniform(0, [44, 28], (n - m, 2))])
    d0 = rng.normal(size=(m, D))
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d1 = np.concatenate([d0 + rng.normal(0, 0.1, (m, D)), rng.normal(size=(n - m, D))])
    d1 /= np.linalg.norm(d1, axis=1, keepdims=True)
    perm = rng.permutation(n)
    return (kp0, rng.uniform(0, 1, m), d0, (40, 30)), (kp1[perm], rng.uniform(0, 1, n)[perm], d1[perm], (44, 28))


def padded(kp, s, d, size, total):
    n = len(kp)
    pad = lambda a, fill=0.0: np.concatenate([a, np.full((total - n,) + a.shape[1:], fill)]).astype(np.float32)[None]
    mask = np.arange(total)[None] < n
    # padding filled with junk values: the mask alone must exclude it
    return pad(kp, 13.0), pad(s, 0.7), pad(d, 0.3), mask, np.array([size], np.float32)


# --- tests ------------------------------------------------------------------------------------------

def test_converter_fills_every_parameter(state_dict):
    variables = convert.superglue_variables(state_dict, descriptor_dim=D, keypoint_encoder=ENCODER,
                                            num_gnn_layers=len(LAYERS))
    model = SuperGlue(descriptor_dim=D, keypoint_encoder=ENCODER, gnn_layers=LAYERS)
    (a, b) = tiny_sets()
    args = [*padded(*a, 6), *padded(*b, 8)]
    want = jax.eval_shape(model.init, jax.random.PRNGKey(0), *args)
    shapes = lambda tree: jax.tree_util.tree_map(lambda x: (tuple(x.shape), jnp.dtype(x.dtype)), tree)
    assert shapes(variables) == shapes(dict(want))
    np.testing.assert_array_equal(variables["params"]["gnn_1"]["attn"]["proj_2"]["kernel"][3, 5],
                                  state_dict["gnn.layers.1.attn.proj.2.weight"][5, 3, 0])
    np.testing.assert_array_equal(variables["batch_stats"]["kenc"]["bn_4"]["var"],
                                  state_dict["kenc.encoder.4.running_var"])


def test_model_matches_numpy_reference_on_padded_sets(state_dict):
    variables = convert.superglue_variables(state_dict, descriptor_dim=D, keypoint_encoder=ENCODER,
                                            num_gnn_layers=len(LAYERS))
    model = SuperGlue(descriptor_dim=D, keypoint_encoder=ENCODER, gnn_layers=LAYERS, sinkhorn_iterations=30,
                      match_threshold=0.2)
    a, b = tiny_sets()
    Z_ref, matches_ref, scores_ref = superglue_reference(state_dict, *a, *b, iterations=30, threshold=0.2)
    assert (matches_ref >= 0).sum() >= 3  # a test of real assignments, not of an all-dustbin answer
    out = jax.jit(model.apply)(variables, *padded(*a, 6), *padded(*b, 9))
    m, n = 5, 7
    Z = np.asarray(out.log_assignment[0])
    np.testing.assert_allclose(Z[:m, :n], Z_ref[:m, :n], atol=2e-4)
    np.testing.assert_allclose(Z[:m, -1], Z_ref[:m, -1], atol=2e-4)
    np.testing.assert_allclose(Z[-1, :n], Z_ref[-1, :n], atol=2e-4)
    assert np.all(np.isneginf(Z[m:-1])) and np.all(np.isneginf(Z[:, n:-1]))
    np.testing.assert_array_equal(np.asarray(out.matches0[0, :m]), matches_ref)
    assert np.all(np.asarray(out.matches0[0, m:]) == -1) and np.all(np.asarray(out.matches1[0, n:]) == -1)
    np.testing.assert_allclose(np.asarray(out.matching_scores0[0, :m]), scores_ref, atol=2e-5)
    matches1 = np.asarray(out.matches1[0])
    for i, j in enumerate(matches_ref):
        if j >= 0:
            assert matches1[j] == i
    assert out.matches0.dtype == jnp.int32


def test_optimal_transport_marginals():
    rng = np.random.default_rng(3)
    scores = jnp.asarray(rng.normal(size=(2, 6, 5)), jnp.float64)
    mask0 = jnp.asarray([[1, 1, 1, 1, 0, 0], [1, 1, 1, 1, 1, 1]], bool)
    mask1 = jnp.asarray([[1, 1, 1, 0, 0], [1, 1, 0, 0, 0]], bool)
    P = np.exp(np.asarray(log_optimal_transport(scores, jnp.asarray(0.3), mask0, mask1, 500)))
    for b, (m, n) in enumerate([(4, 3), (6, 2)]):
        # rows of real keypoints sum to 1, the dustbin row to n; columns to 1 and m
        np.testing.assert_allclose(P[b, :m, : n].sum(1) + P[b, :m, -1], 1.0, atol=1e-9)
        np.testing.assert_allclose(P[b, -1, :n].sum() + P[b, -1, -1], n, atol=1e-9)
        np.testing.assert_allclose(P[b, :m, :n].sum(0) + P[b, -1, :n], 1.0, atol=1e-9)
        np.testing.assert_allclose(P[b, :m, -1].sum() + P[b, -1, -1], m, atol=1e-9)
        assert np.all(P[b, m:-1] == 0) and np.all(P[b, :, n:-1] == 0)


def test_converter_errors_name_the_keys(state_dict):
    bad = dict(state_dict)
    del bad["bin_score"]
    bad["gnn.layers.0.attn.proj.3.weight"] = np.zeros((D, D, 1), np.float32)
    bad["final_proj.bias"] = np.zeros(D + 1, np.float32)
    del bad["kenc.encoder.1.num_batches_tracked"]  # optional: not reported
    with pytest.raises(ValueError) as err:
        convert.superglue_variables(bad, source="sg.pth", descriptor_dim=D, keypoint_encoder=ENCODER,
                                    num_gnn_layers=len(LAYERS))
    message = str(err.value)
    assert message.startswith("sg.pth: not a SuperGlue state dict: missing keys: bin_score;")
    assert "unexpected keys: gnn.layers.0.attn.proj.3.weight" in message
    assert "final_proj.bias (expected (16,), got (17,))" in message
    assert "num_batches_tracked" not in message
    superpoint, _ = convert.random_state_dicts(0, num_gnn_layers=2)
    with pytest.raises(ValueError, match=r"superpoint_v1.pth: not a SuperGlue state dict \(this looks like a "
                                         r"SuperPoint weight file\): missing keys: .*\(and \d+ more\)"):
        convert.superglue_variables(superpoint, source="superpoint_v1.pth")
    # the default architecture expects the official outdoor model's 18 GNN layers
    with pytest.raises(ValueError, match=r"missing keys: gnn.layers.9.attn.merge.bias"):
        convert.superglue_variables(convert.random_state_dicts(0, num_gnn_layers=9)[1])


def test_superpoint_superglue_matcher(tmp_path):
    with pytest.raises(ValueError, match="needs the official weight files"):
        get_matcher("superpoint+superglue")
    sp, sg = convert.random_state_dicts(0, num_gnn_layers=2)  # 2 layers: one quick compile
    np.savez(tmp_path / "superpoint_v1.npz", **sp)
    np.savez(tmp_path / "superglue_outdoor.npz", **sg)
    with pytest.raises(ValueError, match="this looks like a SuperPoint weight file"):
        get_matcher("superpoint+superglue", superpoint_weights=tmp_path / "superpoint_v1.npz",
                    superglue_weights=tmp_path / "superpoint_v1.npz", num_gnn_layers=2)
    with pytest.raises(ValueError, match="missing keys: gnn.layers.2"):  # a file with fewer layers than asked
        get_matcher("superpoint+superglue", superpoint_weights=tmp_path / "superpoint_v1.npz",
                    superglue_weights=tmp_path / "superglue_outdoor.npz")
    matcher = get_matcher("superpoint+superglue", superpoint_weights=tmp_path / "superpoint_v1.npz",
                          superglue_weights=tmp_path / "superglue_outdoor.npz", max_keypoints=32,
                          match_threshold=0.0, num_gnn_layers=2)
    settings = matcher.settings
    assert settings["matcher"] == "superpoint+superglue" and settings["max_keypoints"] == 32
    assert settings["num_gnn_layers"] == 2
    assert settings["superglue_weights"].startswith("superglue_outdoor.npz:")
    rng = np.random.default_rng(0)
    wide = rng.uniform(0, 1, (40, 52)).astype(np.float32)
    image, shifted = wide[:, :48], wide[:, 4:]  # one image size: one SuperPoint compile
    features = matcher.detect(image)
    assert 0 < features.num_keypoints <= 32 and features.descriptors.shape == (features.num_keypoints, 256)
    np.testing.assert_allclose(np.linalg.norm(features.descriptors, axis=1), 1.0, atol=1e-5)
    m = match_pair(image, np.repeat(np.round(shifted * 255).astype(np.uint8)[:, :, None], 3, axis=2), matcher)
    assert m.keypoints_a.shape == (m.num_matches, 2) and m.num_matches > 0
    assert np.all((m.confidence >= 0) & (m.confidence <= 1)) and m.confidence.dtype == np.float32
    assert match_pair(np.zeros((40, 48), np.float32), image, matcher).num_matches == 0  # blank: no keypoints
    with pytest.raises(ValueError, match="at least 8x8"):
        matcher.detect(np.zeros((4, 40), np.float32))
