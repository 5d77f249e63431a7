"""Every loss against an independent float64 numpy reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from raumvo_jax.losses import (depth_consistency_loss, photometric_loss, reprojection_error, rotation_loss,
                               smoothness_loss, ssim_dissimilarity, total_loss, triplet_losses)


def _np_ssim(x, y):
    """Monodepth2's SSIM written directly: reflection pad, 3x3 window means by explicit loops."""
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    xp, yp = np.pad(x, pad, mode="reflect"), np.pad(y, pad, mode="reflect")
    b, h, w, c = x.shape

    def pool(a):
        out = np.zeros((b, h, w, c))
        for dy in range(3):
            for dx in range(3):
                out += a[:, dy:dy + h, dx:dx + w]
        return out / 9

    mx, my = pool(xp), pool(yp)
    sx = pool(xp ** 2) - mx ** 2
    sy = pool(yp ** 2) - my ** 2
    sxy = pool(xp * yp) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    ssim = (2 * mx * my + c1) * (2 * sxy + c2) / ((mx ** 2 + my ** 2 + c1) * (sx + sy + c2))
    return np.clip((1 - ssim) / 2, 0, 1)


def _np_error(x, y):
    return 0.85 * _np_ssim(x, y).mean(-1, keepdims=True) + 0.15 * np.abs(x - y).mean(-1, keepdims=True)


@pytest.fixture
def images():
    rs = np.random.RandomState(0)
    return rs.rand(3, 2, 8, 12, 3)  # (S+1, B, H, W, C) float64


def test_ssim_and_reprojection_error_match_numpy(images):
    x, y = images[0], images[1]
    np.testing.assert_allclose(np.asarray(ssim_dissimilarity(jnp.asarray(x), jnp.asarray(y))), _np_ssim(x, y),
                               rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(np.asarray(reprojection_error(jnp.asarray(x), jnp.asarray(y))), _np_error(x, y),
                               rtol=1e-10)
    assert float(jnp.max(ssim_dissimilarity(jnp.asarray(x), jnp.asarray(x)))) < 1e-12
    out = ssim_dissimilarity(jnp.asarray(x, jnp.float32), jnp.asarray(y, jnp.float32))
    assert out.dtype == jnp.float32


def test_ssim_gradients_in_both_arguments():
    """The hand-written reverse-mode derivative against finite differences, w.r.t. x and y."""
    rs = np.random.RandomState(6)
    x, y = jnp.asarray(rs.rand(2, 5, 7, 3)), jnp.asarray(rs.rand(2, 5, 7, 3))
    check_grads(jax.jit(ssim_dissimilarity), (x, y), order=1, modes=["rev"], eps=1e-6)
    with pytest.raises(ValueError, match="H, W >= 2"):
        ssim_dissimilarity(x[:, :1], y[:, :1])


def test_ssim_derivative_pieces_are_the_transposes_of_the_forward():
    """Box-mean and reflection-pad transposes against jax.linear_transpose (H = 2: both pad rows fold onto one)."""
    from raumvo_jax.losses.photometric import (_REFLECT_HW, _clip_derivative, _mean3x3, _mean3x3_transpose,
                                               _reflect_pad_transpose)

    @jax.jit
    def ours_and_autodiff(image, padded):
        (pad_transpose,) = jax.linear_transpose(lambda a: jnp.pad(a, _REFLECT_HW, mode="reflect"), image)(padded)
        (mean_transpose,) = jax.linear_transpose(_mean3x3, padded)(image)
        return (_reflect_pad_transpose(padded), pad_transpose), (_mean3x3_transpose(image), mean_transpose)

    rs = np.random.RandomState(9)
    for h, w in ((2, 3), (5, 4)):
        image, padded = jnp.asarray(rs.rand(1, 2, h, w)), jnp.asarray(rs.randn(1, 2, h + 2, w + 2))
        for got, expected in ours_and_autodiff(image, padded):
            np.testing.assert_allclose(np.asarray(got), np.asarray(expected), rtol=1e-13, atol=1e-15)
    # At the clip bounds autodiff of jnp.clip gives half the inside derivative: the hand-written one too.
    v = jnp.asarray([-0.5, 0.0, 1e-9, 0.3, 1.0 - 1e-9, 1.0, 1.5])
    expected = jax.vmap(jax.grad(lambda t: jnp.clip(t, 0.0, 1.0)))(v)
    np.testing.assert_array_equal(np.asarray(_clip_derivative(v)), np.asarray(expected))
    np.testing.assert_array_equal(np.asarray(expected), [0, 0.5, 1, 1, 1, 0.5, 0])


def test_ssim_gradients_under_vmap_and_jit_keep_float32():
    rs = np.random.RandomState(7)
    x, y = jnp.asarray(rs.rand(3, 2, 5, 6, 3), jnp.float32), jnp.asarray(rs.rand(3, 2, 5, 6, 3), jnp.float32)
    grad = jax.grad(lambda a, b: jnp.sum(jnp.sin(3 * ssim_dissimilarity(a, b))), argnums=(0, 1))
    batched = jax.jit(jax.vmap(grad))(x, y)
    assert all(g.dtype == jnp.float32 for g in batched)
    one_at_a_time = jax.jit(grad)
    for i in range(3):  # equal up to float32 rounding: the two programs fuse differently
        for got, expected in zip(batched, one_at_a_time(x[i], y[i])):
            np.testing.assert_allclose(np.asarray(got[i]), np.asarray(expected), rtol=1e-5, atol=1e-6)


def test_photometric_loss_gradient_matches_the_numpy_reference(images):
    """Gradient of the auto-masked minimum loss w.r.t. the warped images and the target.

    Directional derivatives along random directions against central differences of the float64
    numpy reference (the pixels' minima and mask stay put for so small a step).
    """
    target, warped = images[0], images[1:]
    sources = warped[::-1] + 0.05 * np.random.RandomState(1).rand(*warped.shape)

    def reference(w, t):
        minimum = np.stack([_np_error(a, t) for a in w]).min(0)
        keep = minimum < np.stack([_np_error(s, t) for s in sources]).min(0)
        return minimum[keep].mean()

    grad_w, grad_t = jax.jit(jax.grad(lambda w, t: photometric_loss(w, t, jnp.asarray(sources), automask=True)[0],
                                      argnums=(0, 1)))(jnp.asarray(warped), jnp.asarray(target))
    rs, eps = np.random.RandomState(8), 1e-6
    for _ in range(3):
        dw, dt = rs.randn(*warped.shape), rs.randn(*target.shape)
        for direction_w, direction_t in ((dw, 0 * dt), (0 * dw, dt)):
            numeric = (reference(warped + eps * direction_w, target + eps * direction_t)
                       - reference(warped - eps * direction_w, target - eps * direction_t)) / (2 * eps)
            analytic = np.sum(np.asarray(grad_w) * direction_w) + np.sum(np.asarray(grad_t) * direction_t)
            assert abs(numeric) > 1e-3
            np.testing.assert_allclose(analytic, numeric, rtol=1e-7)


def test_photometric_minimum_and_automask_match_numpy(images):
    target, warped = images[0], images[1:]
    sources = warped[::-1] + 0.05 * np.random.RandomState(1).rand(*warped.shape)
    errors = np.stack([_np_error(w, target) for w in warped])
    minimum = errors.min(0)
    loss, per_pixel, mask = photometric_loss(jnp.asarray(warped), jnp.asarray(target))
    np.testing.assert_allclose(float(loss), minimum.mean(), rtol=1e-10)
    np.testing.assert_allclose(np.asarray(per_pixel), minimum, rtol=1e-10)
    identity = np.stack([_np_error(s, target) for s in sources]).min(0)
    keep = minimum < identity
    assert 0 < keep.mean() < 1  # the test exercises both branches
    loss, _, mask = photometric_loss(jnp.asarray(warped), jnp.asarray(target), jnp.asarray(sources), automask=True)
    np.testing.assert_array_equal(np.asarray(mask) > 0, keep)
    np.testing.assert_allclose(float(loss), minimum[keep].mean(), rtol=1e-10)
    with pytest.raises(ValueError, match="warped_sources"):
        photometric_loss(jnp.asarray(warped[:, :1]), jnp.asarray(target))


def test_smoothness_matches_numpy(images):
    rs = np.random.RandomState(2)
    disparity = rs.rand(2, 8, 12, 1) + 0.1
    image = images[0]
    d = disparity / (disparity.mean(axis=(1, 2, 3), keepdims=True) + 1e-7)
    expected = 0.0
    for axis in (2, 1):
        dd = np.abs(np.diff(d, axis=axis))
        di = np.abs(np.diff(image, axis=axis)).mean(-1, keepdims=True)
        expected += (dd * np.exp(-di)).mean()
    got = smoothness_loss(jnp.asarray(disparity), jnp.asarray(image))
    np.testing.assert_allclose(float(got), expected, rtol=1e-10)
    # scale invariance of the mean-normalised disparity
    np.testing.assert_allclose(float(smoothness_loss(jnp.asarray(3 * disparity), jnp.asarray(image))), expected,
                               rtol=1e-6)


def test_depth_consistency_matches_numpy():
    rs = np.random.RandomState(3)
    computed = rs.uniform(1, 10, (2, 2, 6, 7, 1))
    projected = rs.uniform(1, 10, (2, 2, 6, 7, 1))
    valid = rs.rand(2, 2, 6, 7, 1) > 0.3
    computed[~valid] = 0.0  # invalid pixels may hold clamped or zero depths: must not matter
    projected[~valid] = 0.0
    diff = np.abs(computed - projected) / (computed + projected + (~valid))
    expected = diff[valid].mean()
    got = depth_consistency_loss(jnp.asarray(computed), jnp.asarray(projected), jnp.asarray(valid))
    np.testing.assert_allclose(float(got), expected, rtol=1e-10)
    g = jax.grad(lambda c: depth_consistency_loss(c, jnp.asarray(projected), jnp.asarray(valid)))(jnp.asarray(computed))
    assert bool(jnp.all(jnp.isfinite(g)))
    assert float(depth_consistency_loss(jnp.asarray(computed), jnp.asarray(projected),
                                        jnp.zeros(valid.shape, bool))) == 0.0


def test_rotation_loss_masks_failed_solves_and_stops_the_target():
    rs = np.random.RandomState(4)
    omega_net = rs.normal(0, 0.05, (3, 2, 3))
    omega_f2f = rs.normal(0, 0.05, (3, 2, 3))
    success = np.array([[True, False], [True, True], [False, False]])
    omega_f2f_nan = omega_f2f.copy()
    omega_f2f_nan[~success] = np.nan  # a failed solve may return anything
    expected = np.abs(omega_f2f - omega_net).sum(-1)[success].mean()
    loss = rotation_loss(jnp.asarray(omega_net), jnp.asarray(omega_f2f_nan), jnp.asarray(success))
    np.testing.assert_allclose(float(loss), expected, rtol=1e-12)
    grad_net, grad_f2f = jax.grad(lambda a, b: rotation_loss(a, b, jnp.asarray(success)), argnums=(0, 1))(
        jnp.asarray(omega_net), jnp.asarray(omega_f2f_nan))
    expected_grad = np.where(success[..., None], -np.sign(omega_f2f - omega_net), 0.0) / success.sum()
    np.testing.assert_allclose(np.asarray(grad_net), expected_grad, rtol=1e-12)
    assert float(jnp.max(jnp.abs(grad_f2f))) == 0.0  # stop: F2F is a fixed target
    grad_f2f = jax.grad(lambda b: rotation_loss(jnp.asarray(omega_net), b, jnp.asarray(success), stop_target=False))(
        jnp.asarray(omega_f2f_nan))
    np.testing.assert_allclose(np.asarray(grad_f2f), -expected_grad, rtol=1e-12)
    assert float(rotation_loss(jnp.asarray(omega_net), jnp.asarray(omega_f2f), jnp.zeros((3, 2), bool))) == 0.0


def _shift_columns(image, shift):
    """out[:, :, u] = image[:, :, clip(u + shift)] (Monodepth2's border padding)."""
    w = image.shape[2]
    return image[:, :, np.clip(np.arange(w) + shift, 0, w - 1)]


@pytest.mark.slow
def test_triplet_losses_follow_the_pose_convention():
    """Sideways motion over a fronto-parallel plane: a known one-pixel shift between the frames.

    Camera x moves by +0.2 m per frame at depth 10 m with fx = 50: a world point at column u in
    frame t is at column u - 1 in frame t + 1 and u + 1 in frame t - 1. T_(t-1)_t maps frame-t points
    to frame t-1: x_(t-1) = x_t + 0.2, the pose vector of pair 0 is [0.2, 0, 0, 0, 0, 0]; the motion is
    constant, so T_t_(t+1) is the same (the step inverts it to warp frame t+1).
    """
    rs = np.random.RandomState(5)
    b, h, w = 2, 8, 16
    target = rs.rand(b, h, w, 3)
    # frame t-1 shows target's column u at u + 1; frame t+1 shows it at u - 1
    prev = _shift_columns(target, -1)
    nxt = _shift_columns(target, 1)
    images = np.stack([prev, target, nxt], axis=1)
    K = np.tile(np.array([[50.0, 0, (w - 1) / 2], [0, 50.0, (h - 1) / 2], [0, 0, 1]]), (b, 1, 1))
    depth = np.full((b, h, w, 1), 10.0)
    disparity = np.full((b, h, w, 1), 0.5)
    good = np.zeros((b, 2, 6))
    good[:, 0, 0] = 0.2
    good[:, 1, 0] = 0.2
    terms = triplet_losses(jnp.asarray(images), jnp.asarray(disparity), jnp.asarray(depth), jnp.asarray(good),
                           jnp.asarray(K), source_depths=jnp.asarray(np.stack([depth, depth], 1)))
    warped = np.stack([_shift_columns(prev, 1), _shift_columns(nxt, -1)])
    expected = np.min(np.stack([_np_error(x, target) for x in warped]), axis=0).mean()
    # each border column is exact in one of the two warps: the per-pixel minimum is zero
    assert expected == 0.0
    np.testing.assert_allclose(float(terms["photometric"]), expected, atol=1e-12)
    # pair 1 standing still: frame t+1 is compared as it is, a non-trivial per-pixel minimum
    still = good.copy()
    still[:, 1] = 0.0
    terms_still = triplet_losses(jnp.asarray(images), jnp.asarray(disparity), jnp.asarray(depth), jnp.asarray(still),
                                 jnp.asarray(K))
    expected = np.min(np.stack([_np_error(_shift_columns(prev, 1), target), _np_error(nxt, target)]), axis=0).mean()
    assert expected > 1e-3
    np.testing.assert_allclose(float(terms_still["photometric"]), expected, rtol=1e-8)
    # reversed motion: far worse
    wrong = -good
    terms_wrong = triplet_losses(jnp.asarray(images), jnp.asarray(disparity), jnp.asarray(depth),
                                 jnp.asarray(wrong), jnp.asarray(K))
    assert float(terms["photometric"]) < 0.2 * float(terms_wrong["photometric"])
    # a plane translated sideways keeps its depth: consistency is exactly zero
    assert abs(float(terms["consistency"])) < 1e-12
    assert float(terms["smoothness"]) == 0.0
    assert "rotation" not in terms


def test_total_loss_weights_and_errors():
    terms = {"photometric": 0.3, "smoothness": 2.0, "consistency": 0.1}
    assert total_loss(terms, {"photometric": 1.0, "smoothness": 1e-3, "consistency": 0.5}) == pytest.approx(
        0.3 + 2e-3 + 0.05)
    with pytest.raises(ValueError, match="rotation"):
        total_loss(terms, {"photometric": 1.0, "rotation": 1.0})
    with pytest.raises(ValueError, match="unknown"):
        total_loss(terms, {"photometric": 1.0, "smooth": 1.0})
    assert total_loss(terms, {"photometric": 1.0, "rotation": 0.0}) == pytest.approx(0.3)
