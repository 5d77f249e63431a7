"""SO(3) against float64 references: a matrix-exponential series, axis-angle
quaternions, finite differences."""

import hypothesis.extra.numpy as hnp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from jax.test_util import check_grads

from raumvo_jax.geometry import so3


def expm_reference(omega):
    """exp(hat(omega)) by scaling and squaring a 30-term Taylor series, float64."""
    omega = np.asarray(omega, np.float64)
    x, y, z = omega
    a = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
    squarings = max(0, int(np.ceil(np.log2(max(np.linalg.norm(a), 1e-300)))) + 1)
    a = a / 2.0**squarings
    out, term = np.eye(3), np.eye(3)
    for k in range(1, 30):
        term = term @ a / k
        out = out + term
    for _ in range(squarings):
        out = out @ out
    return out


def random_axis(rng, shape=()):
    v = rng.normal(size=shape + (3,))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


unit = hnp.arrays(np.float64, 3, elements=st.floats(-1, 1)).filter(lambda v: np.linalg.norm(v) > 1e-3)
angles = st.one_of(
    st.floats(0.0, 1e-6),  # below 1e-6 rad: Taylor branches
    st.floats(1e-6, np.pi - 1e-4),
    st.floats(np.pi - 1e-4, np.pi - 1e-12),  # within 1e-4 of pi
)


@settings(max_examples=300, deadline=None)
@given(unit, angles)
def test_exp_log_round_trip(axis, theta):
    omega = axis / np.linalg.norm(axis) * theta
    rotation = so3.exp(omega)
    np.testing.assert_allclose(rotation, expm_reference(omega), atol=1e-14, rtol=0)
    back = so3.log(rotation)
    # Near pi the rotation vector is defined up to the sign of the axis; the rotation is not.
    np.testing.assert_allclose(so3.exp(back), rotation, atol=1e-13, rtol=0)
    assert np.linalg.norm(back) <= np.pi + 1e-12
    if theta < np.pi - 1e-7:
        np.testing.assert_allclose(back, omega, atol=1e-12 + 1e-9 * theta, rtol=0)
    np.testing.assert_allclose(so3.angle(rotation), theta, atol=1e-12)


def test_log_exact_pi_and_zero():
    for axis in np.eye(3):
        rot = so3.exp(np.pi * axis)
        w = so3.log(rot)
        assert np.isclose(np.linalg.norm(w), np.pi)
        np.testing.assert_allclose(np.abs(w), np.pi * axis, atol=1e-12)
    np.testing.assert_array_equal(so3.log(np.eye(3)), np.zeros(3))


def test_batched_leading_axes_and_float32_kept():
    rng = np.random.default_rng(0)
    omega = (random_axis(rng, (4, 5)) * rng.uniform(0, np.pi, (4, 5, 1))).astype(np.float32)
    rot = so3.exp(jnp.asarray(omega))
    assert rot.shape == (4, 5, 3, 3) and rot.dtype == jnp.float32
    ref = np.stack([expm_reference(w) for w in omega.reshape(-1, 3).astype(np.float64)]).reshape(4, 5, 3, 3)
    np.testing.assert_allclose(np.asarray(rot), ref, atol=2e-6)
    back = so3.log(rot)
    assert back.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(so3.exp(back)), ref, atol=5e-6)
    # vmap and jit agree with the batched call
    np.testing.assert_allclose(jax.jit(jax.vmap(jax.vmap(so3.log)))(rot), back, atol=1e-6)


def test_numpy_and_jax_agree():
    rng = np.random.default_rng(1)
    omega = random_axis(rng, (50,)) * rng.uniform(0, np.pi, (50, 1))
    np.testing.assert_allclose(np.asarray(so3.exp(jnp.asarray(omega))), so3.exp(omega), atol=1e-15)
    np.testing.assert_allclose(np.asarray(so3.log(jnp.asarray(so3.exp(omega)))), so3.log(so3.exp(omega)), atol=1e-14)


@pytest.mark.parametrize("theta", [0.0, 1e-9, 1e-4, 0.3, 2.0, 3.0, np.pi - 1e-3])
def test_exp_gradients_match_finite_differences(theta):
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    check_grads(jax.jit(so3.exp), (jnp.asarray(axis * theta),), order=2, modes=["fwd", "rev"], eps=1e-6)


@pytest.mark.parametrize("theta", [1e-3, 0.3, 2.0, 3.0, np.pi - 1e-2])
def test_log_gradients_match_finite_differences(theta):
    axis = np.array([-0.2, 0.9, 0.4]) / np.linalg.norm([-0.2, 0.9, 0.4])
    rotation = jnp.asarray(so3.exp(axis * theta))
    # Perturb in the tangent space so that finite differences stay on SO(3).
    f = lambda d: so3.log(rotation @ so3.exp(d))
    check_grads(jax.jit(f), (jnp.zeros(3),), order=1, modes=["fwd", "rev"], eps=1e-6)


@pytest.mark.slow
def test_gradients_finite_at_identity():
    g = jax.grad(lambda w: jnp.sum(so3.log(so3.exp(w)) ** 2))(jnp.zeros(3))
    assert np.all(np.isfinite(g))
    jac = jax.jacrev(so3.log)(jnp.eye(3))
    assert np.all(np.isfinite(jac))
    np.testing.assert_allclose(jax.jacfwd(lambda d: so3.log(so3.exp(d)))(jnp.zeros(3)), np.eye(3), atol=1e-12)
    assert np.all(np.isfinite(jax.grad(lambda r: so3.angle(r))(jnp.eye(3))))


def test_log_derivative_near_pi_is_right():
    # d/dtheta of log(exp(theta a)) is a for theta just below pi.
    axis = jnp.asarray([0.6, 0.0, 0.8])
    d = jax.jacfwd(lambda t: so3.log(so3.exp(t * axis)))(jnp.asarray(np.pi - 1e-5))
    np.testing.assert_allclose(d, axis, atol=1e-5)


@settings(max_examples=100, deadline=None)
@given(unit, st.floats(0, np.pi))
def test_quaternion_against_axis_angle(axis, theta):
    axis = axis / np.linalg.norm(axis)
    q_ref = np.concatenate([np.sin(theta / 2) * axis, [np.cos(theta / 2)]])
    rotation = expm_reference(axis * theta)
    np.testing.assert_allclose(so3.from_quaternion(q_ref), rotation, atol=1e-14)
    q = so3.to_quaternion(rotation)
    assert q[3] >= 0
    # q and -q are the same rotation; at w = 0 either sign is valid.
    assert min(np.abs(q - q_ref).max(), np.abs(q + q_ref).max()) < 1e-12


def test_project_to_so3_and_orthonormality_error():
    rng = np.random.default_rng(2)
    rot = so3.exp(random_axis(rng, (10,)) * 1.0)
    noisy = rot + 1e-3 * rng.normal(size=rot.shape)
    fixed = so3.project_to_so3(noisy)
    ortho, det = so3.orthonormality_error(fixed)
    assert ortho.max() < 1e-14 and det.max() < 1e-14
    assert np.abs(fixed - rot).max() < 5e-3
    reflection = np.diag([1.0, 1.0, -1.0])
    assert np.isclose(np.linalg.det(so3.project_to_so3(reflection)), 1.0)
    ortho, det = so3.orthonormality_error(noisy)
    assert ortho.min() > 1e-5


@pytest.mark.parametrize(
    "fn, arg, message",
    [
        (so3.exp, np.zeros((4,)), r"so3.exp: argument 'omega' must have shape \(\.\.\., 3\), got \(4,\)"),
        (so3.log, np.zeros((3, 4)), r"so3.log: argument 'rotation' must have shape \(\.\.\., 3, 3\), got \(3, 4\)"),
        (so3.from_quaternion, np.zeros((2, 3)), r"'quaternion' must have shape \(\.\.\., 4\)"),
    ],
)
def test_wrong_shapes_raise_clearly(fn, arg, message):
    with pytest.raises(ValueError, match=message):
        fn(arg)
    with pytest.raises(ValueError, match=message):
        jax.jit(fn)(jnp.asarray(arg))
