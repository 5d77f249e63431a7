"""Bilinear sampling and inverse warping against exact references."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from raumvo_jax.geometry import camera, se3
from raumvo_jax.warping import bilinear_sample, inverse_warp

# Jitted once per shape: eager op-by-op dispatch would dominate the test time.
warp_jit = jax.jit(inverse_warp, static_argnames=("padding", "min_depth"))
sample_jit = jax.jit(bilinear_sample, static_argnames=("padding",))


def bilinear_reference(image, u, v):
    """Textbook bilinear interpolation of one (H, W, C) float64 image at (u, v), zeros outside."""
    h, w, _ = image.shape

    def px(x, y):
        return image[y, x] if 0 <= x < w and 0 <= y < h else np.zeros(image.shape[-1])

    x0, y0 = int(np.floor(u)), int(np.floor(v))
    a, b = u - x0, v - y0
    return (
        (1 - a) * (1 - b) * px(x0, y0) + a * (1 - b) * px(x0 + 1, y0) + (1 - a) * b * px(x0, y0 + 1)
        + a * b * px(x0 + 1, y0 + 1)
    )


def test_bilinear_sample_against_reference():
    rng = np.random.default_rng(0)
    image = rng.uniform(size=(2, 7, 9, 3))
    pixels = rng.uniform(-1.5, 10.0, size=(2, 4, 5, 2))
    pixels[0, 0, 0] = [3.0, 4.0]  # an exact pixel centre
    out, inside = map(np.asarray, sample_jit(jnp.asarray(image), jnp.asarray(pixels), padding="zeros"))
    for b in range(2):
        for i in range(4):
            for j in range(5):
                u, v = pixels[b, i, j]
                np.testing.assert_allclose(out[b, i, j], bilinear_reference(image[b], u, v), atol=1e-12)
                assert bool(inside[b, i, j, 0]) == (0 <= u <= 8 and 0 <= v <= 6)
    np.testing.assert_array_equal(out[0, 0, 0], image[0, 4, 3])


def test_border_padding_clamps():
    image = jnp.arange(12.0).reshape(1, 3, 4, 1)
    out, inside = sample_jit(image, jnp.asarray([[[[-5.0, 1.0], [10.0, 10.0]]]]), padding="border")
    np.testing.assert_allclose(out[0, 0, :, 0], [image[0, 1, 0, 0], image[0, 2, 3, 0]])
    assert not bool(inside.any())


def make_scene(dtype=np.float64):
    h, w = 24, 32
    K = camera.intrinsics_matrix(30.0, 30.0, 15.5, 11.5)[None].astype(dtype)
    return h, w, K


def smooth_texture(u, v):
    return 0.5 + 0.25 * np.sin(0.35 * u + 0.1) * np.cos(0.27 * v - 0.3) + 0.1 * np.sin(0.11 * (u + v))


def test_identity_warp_returns_image():
    h, w, K = make_scene()
    rng = np.random.default_rng(1)
    image = jnp.asarray(rng.uniform(size=(1, h, w, 3)))
    depth = jnp.asarray(rng.uniform(2, 20, size=(1, h, w, 1)))
    warp = warp_jit(image, depth, jnp.eye(4)[None], jnp.asarray(K), source_depth=depth)
    assert bool(warp.valid.all())
    np.testing.assert_allclose(warp.image, image, atol=1e-10)
    np.testing.assert_allclose(warp.computed_depth, depth, atol=1e-10)
    np.testing.assert_allclose(warp.projected_depth, depth, atol=1e-9)


def plane_homography(K, T_source_target, normal, distance):
    """Pixels of the target map to the source by K (R + t n^T / d) K^-1 for the plane n.X = d."""
    R, t = T_source_target[:3, :3], T_source_target[:3, 3]
    return K @ (R + np.outer(t, normal) / distance) @ np.linalg.inv(K)


def test_plane_warp_matches_analytic_homography():
    h, w, K = make_scene()
    normal = np.array([0.1, -0.2, 1.0])
    normal /= np.linalg.norm(normal)
    distance = 8.0
    v, u = np.mgrid[:h, :w].astype(np.float64)
    rays = np.einsum("ij,hwj->hwi", np.linalg.inv(K[0]), np.stack([u, v, np.ones_like(u)], -1))
    depth = distance / (rays @ normal)  # z of the ray's hit, since rays have z = 1
    T = se3.from_pose_vector(np.array([0.3, -0.1, 0.5, 0.02, -0.03, 0.01]))
    H = plane_homography(K[0], T, normal, distance)
    expected = np.einsum("ij,hwj->hwi", H, np.stack([u, v, np.ones_like(u)], -1))
    expected = expected[..., :2] / expected[..., 2:]

    source = smooth_texture(u, v)[..., None]
    warp = warp_jit(jnp.asarray(source[None]), jnp.asarray(depth[None, ..., None]), jnp.asarray(T[None]), jnp.asarray(K))
    np.testing.assert_allclose(warp.pixels[0], expected, atol=1e-4)
    valid = np.asarray(warp.valid[0, ..., 0])
    assert valid.mean() > 0.5
    # The synthesized image is the source image bilinearly interpolated at the homography's points...
    interpolated = np.array([bilinear_reference(source, *p)[0] for p in expected[valid]])
    np.testing.assert_allclose(np.asarray(warp.image[0, ..., 0])[valid], interpolated, atol=1e-4)
    # ...which is the continuous texture up to bilinear interpolation's error bound
    # (|f_uu| + 2 |f_uv| + |f_vv|) / 8 for this texture's second derivatives.
    bound = (0.25 * 0.35**2 + 2 * 0.25 * 0.35 * 0.27 + 0.25 * 0.27**2 + 4 * 0.1 * 0.11**2) / 8
    truth = smooth_texture(expected[..., 0], expected[..., 1])
    error = np.abs(np.asarray(warp.image[0, ..., 0]) - truth)[valid]
    assert error.max() < bound and error.max() > 0.1 * bound  # tight: the reference texture is right


def test_warp_gradients_match_finite_differences():
    h, w = 6, 8
    K = jnp.asarray(camera.intrinsics_matrix(8.0, 8.0, 3.5, 2.5)[None])
    rng = np.random.default_rng(2)
    image = jnp.asarray(rng.uniform(size=(1, h, w, 2)))
    depth = jnp.asarray(rng.uniform(4, 6, size=(1, h, w, 1)))
    pose = jnp.asarray([0.05, 0.02, 0.1, 0.01, -0.02, 0.015])

    def synthesized(image, depth, pose, K):
        warp = inverse_warp(image, depth, se3.from_pose_vector(pose)[None], K, source_depth=depth, padding="zeros")
        return jnp.sum(warp.image * warp.valid) + jnp.sum(warp.computed_depth) + jnp.sum(warp.projected_depth)

    check_grads(jax.jit(synthesized), (image, depth, pose, K), order=1, modes=["rev"], eps=1e-7, atol=1e-4, rtol=1e-4)


def test_gradient_finite_at_identity_pose():
    h, w, K = make_scene(np.float32)
    image = jnp.ones((1, h, w, 3), jnp.float32) * jnp.linspace(0, 1, w, dtype=jnp.float32)[None, None, :, None]
    depth = jnp.full((1, h, w, 1), 5.0, jnp.float32)

    def loss(pose):
        warp = inverse_warp(image, depth, se3.from_pose_vector(pose)[None], jnp.asarray(K))
        return jnp.mean(jnp.abs(warp.image - image))

    g = jax.jit(jax.grad(loss))(jnp.zeros(6, jnp.float32))
    assert g.dtype == jnp.float32 and np.all(np.isfinite(g))


def test_points_behind_source_camera_are_invalid():
    h, w, K = make_scene()
    depth = jnp.full((1, h, w, 1), 2.0)
    T = se3.from_pose_vector(np.array([0.0, 0.0, -5.0, 0.0, 0.0, 0.0]))  # source 5 m ahead of the points
    warp = warp_jit(jnp.zeros((1, h, w, 1)), depth, jnp.asarray(T[None]), jnp.asarray(K))
    assert not bool(warp.valid.any())
    assert np.all(np.isfinite(warp.pixels))


def test_warp_shape_errors():
    h, w, K = make_scene()
    with pytest.raises(ValueError, match=r"inverse_warp: argument 'target_depth' must have shape \(B, N, N, 1\)"):
        inverse_warp(jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w)), jnp.eye(4)[None], jnp.asarray(K))
    with pytest.raises(ValueError, match="must share"):
        inverse_warp(jnp.zeros((1, h, w + 1, 3)), jnp.zeros((1, h, w, 1)), jnp.eye(4)[None], jnp.asarray(K))
    with pytest.raises(ValueError, match=r"argument 'T_source_target' must have shape \(B, 4, 4\)"):
        inverse_warp(jnp.zeros((1, h, w, 3)), jnp.zeros((1, h, w, 1)), jnp.eye(4), jnp.asarray(K))
