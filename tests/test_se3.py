"""SE(3) against float64 numpy references (Monodepth2's semantics written out)."""

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from raumvo_jax.geometry import se3


def rodrigues(omega):
    theta = np.linalg.norm(omega)
    if theta == 0:
        return np.eye(3)
    a = omega / theta
    k = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(theta) * k + (1 - np.cos(theta)) * k @ k


def md2_transformation_from_parameters(axisangle, translation, invert=False):
    """Monodepth2's transformation_from_parameters, re-derived in numpy."""
    rot = np.eye(4)
    rot[:3, :3] = rodrigues(axisangle)
    t = np.array(translation, dtype=np.float64)
    if invert:
        rot = rot.T
        t = -t
    trans = np.eye(4)
    trans[:3, 3] = t
    return rot @ trans if invert else trans @ rot


pose_vectors = hnp.arrays(np.float64, 6, elements=st.floats(-3, 3))


@settings(max_examples=100, deadline=None)
@given(pose_vectors, st.booleans())
def test_pose_vector_matches_monodepth2(x, invert):
    ref = md2_transformation_from_parameters(x[3:], x[:3], invert)
    np.testing.assert_allclose(se3.from_pose_vector(x, invert=invert), ref, atol=1e-12)


@settings(max_examples=100, deadline=None)
@given(pose_vectors, pose_vectors, pose_vectors)
def test_group_identities(a, b, c):
    A, B, C = (se3.from_pose_vector(v) for v in (a, b, c))
    eye = np.eye(4)
    np.testing.assert_allclose(se3.compose(A, se3.inverse(A)), eye, atol=1e-12)
    np.testing.assert_allclose(se3.inverse(se3.compose(A, B)), se3.compose(se3.inverse(B), se3.inverse(A)), atol=1e-11)
    np.testing.assert_allclose(se3.compose(se3.compose(A, B), C), se3.compose(A, se3.compose(B, C)), atol=1e-10)
    np.testing.assert_allclose(se3.inverse(A), np.linalg.inv(A), atol=1e-11)
    np.testing.assert_allclose(se3.relative(A, B), np.linalg.inv(A) @ B, atol=1e-11)
    np.testing.assert_allclose(se3.from_pose_vector(a, invert=True), np.linalg.inv(A), atol=1e-11)


def test_to_pose_vector_round_trip():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(size=(20, 3)), rng.normal(size=(20, 3)) * 0.5], -1)
    np.testing.assert_allclose(se3.to_pose_vector(se3.from_pose_vector(x)), x, atol=1e-12)


def test_accumulate_and_relative_consecutive_against_loop():
    rng = np.random.default_rng(1)
    rel = se3.from_pose_vector(rng.normal(size=(37, 6)) * 0.2)
    start = se3.from_pose_vector(rng.normal(size=6))
    traj = se3.accumulate(rel, start)
    ref = [start]
    for T in rel:
        ref.append(ref[-1] @ T)
    np.testing.assert_allclose(traj, np.stack(ref), atol=1e-12)
    np.testing.assert_allclose(se3.relative_consecutive(traj), rel, atol=1e-12)
    # batched over sequences, and under jit
    both = np.stack([rel, rel[::-1]])
    out = jax.jit(se3.accumulate)(jnp.asarray(both))
    assert out.shape == (2, 38, 4, 4)
    np.testing.assert_allclose(out[0], se3.accumulate(rel), atol=1e-12)


def test_transform_points():
    rng = np.random.default_rng(2)
    T = se3.from_pose_vector(rng.normal(size=(3, 6)))
    pts = rng.normal(size=(3, 10, 3))
    homog = np.concatenate([pts, np.ones((3, 10, 1))], -1)
    ref = np.einsum("bij,bnj->bni", T, homog)[..., :3]
    np.testing.assert_allclose(se3.transform_points(T, pts), ref, atol=1e-12)


@pytest.mark.parametrize("invert", [False, True])
def test_pose_vector_gradients(invert):
    x = jnp.asarray([0.1, -0.2, 0.3, 0.05, -0.02, 0.01])
    check_grads(jax.jit(lambda v: se3.from_pose_vector(v, invert=invert)), (x,), order=2, modes=["rev"], eps=1e-6)
    g = jax.grad(lambda v: jnp.sum(se3.from_pose_vector(v, invert=invert)))(jnp.zeros(6))
    assert np.all(np.isfinite(g))


def test_float32_kept():
    x = jnp.zeros((2, 6), jnp.float32)
    assert se3.from_pose_vector(x).dtype == jnp.float32
    assert se3.inverse(se3.from_pose_vector(x)).dtype == jnp.float32


def test_wrong_shapes_raise():
    with pytest.raises(ValueError, match=r"se3.from_pose_vector: argument 'pose_vector' must have shape \(\.\.\., 6\)"):
        se3.from_pose_vector(np.zeros(7))
    with pytest.raises(ValueError, match=r"se3.inverse: argument 'pose' must have shape \(\.\.\., 4, 4\), got \(3, 4\)"):
        se3.inverse(np.zeros((3, 4)))
    with pytest.raises(ValueError, match="batch shapes differ"):
        se3.from_rotation_translation(np.eye(3)[None].repeat(2, 0), np.zeros((3, 3)))
    with pytest.raises(ValueError, match=r"'T_rel' must have shape \(\.\.\., N, 4, 4\)"):
        se3.accumulate(np.eye(4))
