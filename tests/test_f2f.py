"""F2F solver: closed-form cost, convergence, bad input, gradients, adjoints, robust kernel.

Compiles are the cost here (optimistix's LM takes seconds to compile), so all
float64 tests share one shape (B = 8 pairs, N = 40 matches) and five compiled
programs: the implicit-adjoint jit(vmap(value_and_grad)) (most tests), its
batched-grad twin, the 3-step unrolled one, the float32 "stop" one and the
robust forward solve (also used for the eager warning); the flag tests add the
float32 forward solve.
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raumvo_jax import f2f
from raumvo_jax.f2f import _cost, _robust
from raumvo_jax.f2f.synthetic import make_two_view_scenes, perturb_rotation, rotation_error_deg
from raumvo_jax.geometry import so3

B, N = 8, 40
TIGHT = dict(rtol=1e-10, atol=1e-10, max_steps=100)


def _bearings(scenes):
    fa = f2f.bearings_from_matches(scenes.keypoints_a, scenes.K)
    fb = f2f.bearings_from_matches(scenes.keypoints_b, scenes.K)
    return fa, fb


def _solver(robust=None, adjoint="implicit", max_steps=TIGHT["max_steps"]):
    # solve_f2f jits itself per configuration: equal arguments share one compile.
    kw = dict(TIGHT, max_steps=max_steps)
    return functools.partial(f2f.solve_f2f, adjoint=adjoint, robust=robust, **kw)


def _robust_solve():
    return _solver(robust=f2f.Robust("cauchy", iterations=5), adjoint="stop")


def _loss(result):
    """A scalar per pair touching every differentiable output, masked by validity."""
    c = jnp.asarray([1.0, -2.0, 3.0], result.rotation.dtype)
    rotation_part = jnp.sum(result.log_rotation * c[None], -1) + 1e2 * result.min_eigenvalue
    translation_part = jnp.sum(result.translation * c[None], -1)
    return jnp.sum(
        jnp.where(result.rotation_valid, rotation_part, 0.0) + jnp.where(result.translation_valid, translation_part, 0.0)
    )


@functools.lru_cache(maxsize=None)
def _solve_and_grad(adjoint="implicit", max_steps=TIGHT["max_steps"]):
    """jit(vmap(value_and_grad)) of the per-pair loss: one compile gives the solve
    (aux), the loss and its gradient w.r.t. (bearings_a, bearings_b, R_init, weights)."""

    def one(fa, fb, R0, w):
        res = f2f.solve_f2f(fa[None], fb[None], R0[None], w[None], adjoint=adjoint, **dict(TIGHT, max_steps=max_steps))
        return _loss(res), jax.tree_util.tree_map(lambda x: x[0], res)

    return jax.jit(jax.vmap(jax.value_and_grad(one, argnums=(0, 1, 2, 3), has_aux=True)))


def _run(fa, fb, R0, w=None, **kw):
    """(result, loss per pair, grads) from the shared compiled function."""
    w = np.ones(np.shape(fa)[:2]) if w is None else w
    (loss, res), grads = _solve_and_grad(**kw)(*(jnp.asarray(x, jnp.float64) for x in (fa, fb, R0, w)))
    return res, np.asarray(loss), [np.asarray(g) for g in grads]


@pytest.fixture(scope="module", autouse=True)
def _cheap_compiles():
    """XLA's optimisation passes cost more CPU than these tiny programs ever run:
    skipping most of them halves this module's CPU time (114 -> ~54 s). The
    gradients agree with the optimised build to ~1e-11; restored afterwards."""
    previous = jax.config.values["jax_disable_most_optimizations"]
    jax.config.update("jax_disable_most_optimizations", True)
    yield
    jax.config.update("jax_disable_most_optimizations", previous)


@pytest.fixture(scope="module")
def scenes():
    return make_two_view_scenes(B, N, rng=np.random.default_rng(0), noise_px=0.5)


@pytest.fixture(scope="module")
def clean_scenes():
    return make_two_view_scenes(B, N, rng=np.random.default_rng(1), noise_px=0.0)


# ---------------------------------------------------------------------------
# The closed form (the lead's claim, checked in float64).


def test_compact_cost_equals_eigenvalue_cost_and_gauss_newton_matrix():
    rng = np.random.default_rng(2)
    n = 30
    fa = rng.normal(size=(n, 3)) + np.array([0, 0, 3.0])
    fb = rng.normal(size=(n, 3)) + np.array([0, 0, 3.0])
    fa /= np.linalg.norm(fa, axis=-1, keepdims=True)
    fb /= np.linalg.norm(fb, axis=-1, keepdims=True)
    w = rng.uniform(0.1, 2.0, n)
    R = so3.exp(rng.normal(size=3) * 0.3)
    t = rng.normal(size=3)
    t /= np.linalg.norm(t)
    # Direct per-match quantities in numpy.
    normals = np.cross(fa, fb @ R.T)
    M_direct = np.einsum("n,ni,nj->ij", w, normals, normals)
    cost_direct = np.sum(w * (normals @ t) ** 2)
    E = so3.hat(t) @ R
    epipolar = np.einsum("ni,ij,nj->n", fa, E, fb)
    np.testing.assert_allclose(np.abs(epipolar), np.abs(normals @ t), rtol=1e-12, atol=1e-14)
    A = np.asarray(f2f.epipolar_moment(jnp.asarray(fa), jnp.asarray(fb), jnp.asarray(w)))
    np.testing.assert_allclose(E.reshape(9) @ A @ E.reshape(9), cost_direct, rtol=1e-12)
    np.testing.assert_allclose(np.asarray(_cost.moment_from_epipolar(jnp.asarray(A), jnp.asarray(R))), M_direct, rtol=1e-11, atol=1e-14)
    evals, evecs = np.linalg.eigh(M_direct)
    np.testing.assert_allclose(float(f2f.eigenvalue_cost(jnp.asarray(fa), jnp.asarray(fb), jnp.asarray(R), jnp.asarray(w))), evals[0], rtol=1e-12)
    t_min = evecs[:, 0]
    np.testing.assert_allclose(np.sum(w * (normals @ t_min) ** 2), evals[0], rtol=1e-10)

    # Gauss-Newton matrices agree: compact residuals vs N per-match residuals in the chart.
    L = jnp.linalg.cholesky(jnp.asarray(A) + 1e-9 * jnp.eye(9))
    t0 = jnp.asarray(t)
    basis = _cost.tangent_basis(t0)
    args = (L, jnp.asarray(R), t0, basis)
    y = jnp.asarray(rng.normal(size=5) * 0.05)

    def per_match(y):
        Ry, ty = _cost.chart(y, jnp.asarray(R), t0, basis)
        return jnp.sqrt(jnp.asarray(w)) * (jnp.cross(jnp.asarray(fa), jnp.asarray(fb) @ Ry.T) @ ty)

    # One jit for all of it: eager jacfwd dispatches (and compiles) every primitive separately.
    @jax.jit
    def quantities(y):
        return (jax.jacfwd(_cost.residuals)(y, args), jax.jacfwd(per_match)(y), _cost.residuals(y, args),
                per_match(y), _cost.chart(y, jnp.asarray(R), t0, basis)[1])

    Jc, Jn, r_c, r_n, t_y = quantities(y)
    np.testing.assert_allclose(np.asarray(Jc.T @ Jc), np.asarray(Jn.T @ Jn), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(float(r_c @ r_c), float(r_n @ r_n) + 2e-9, rtol=1e-9)
    # The chart stays on the sphere.
    np.testing.assert_allclose(float(np.linalg.norm(np.asarray(t_y))), 1.0, rtol=1e-14)


# ---------------------------------------------------------------------------
# Convergence and outputs.


def test_translation_origin_is_the_linear_essential_matrix_translation(clean_scenes, scenes):
    """The plain solve's chart origin (``_cost.epipolar_translation``), from a start
    10 deg off (where the eigenvector of M(R0) is tens of degrees off): the translation
    of the linear (8-point) essential matrix. Reference: numpy's smallest eigenvector of
    A and the left null vector of that E by SVD; noise-free it is the true translation."""

    def origin(A, R0):
        t_M = jnp.linalg.eigh(_cost.moment_from_epipolar(A, R0))[1][:, 0]
        L = _cost.ridged_cholesky(A, lambda x: x)
        return _cost.epipolar_translation(L, so3.hat(t_M) @ R0, t_M)

    def angle_deg(u, v):
        return np.degrees(np.arccos(np.minimum(1.0, np.abs(np.sum(u * v, -1)))))

    fn = jax.jit(jax.vmap(origin))
    # Four inverse-iteration steps: converged noise-free; with 0.5 px (N = 40) within
    # 0.3 deg of the converged eigenvector (measured), far below the M(R0) origin's error.
    for sc, tolerance_deg in ((clean_scenes, 1e-4), (scenes, 0.5)):
        fa, fb = _bearings(sc)
        A = np.asarray(f2f.epipolar_moment(fa, fb, np.ones((B, N)))) / N
        R0 = perturb_rotation(sc.R_a_b, 10.0, np.random.default_rng(5))
        t = np.asarray(fn(jnp.asarray(A), jnp.asarray(R0)))
        np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1.0, atol=1e-12)
        reference = np.stack([np.linalg.svd(np.linalg.eigh(a)[1][:, 0].reshape(3, 3))[0][:, 2] for a in A])
        assert np.all(angle_deg(t, reference) < tolerance_deg), angle_deg(t, reference)
        if sc is clean_scenes:
            truth = sc.t_a_b / np.linalg.norm(sc.t_a_b, axis=-1, keepdims=True)
            assert np.all(angle_deg(t, truth) < tolerance_deg), angle_deg(t, truth)


@pytest.mark.slow
def test_noise_free_recovers_pose_exactly(clean_scenes):
    fa, fb = _bearings(clean_scenes)
    R0 = perturb_rotation(clean_scenes.R_a_b, 8.0, np.random.default_rng(3))
    res, _, _ = _run(fa, fb, R0)
    err = rotation_error_deg(np.asarray(res.rotation), clean_scenes.R_a_b)
    assert np.all(err < 1e-5), err
    t_gt = clean_scenes.t_a_b / np.linalg.norm(clean_scenes.t_a_b, axis=-1, keepdims=True)
    # Sign included: cheirality picks +t_a_b.
    np.testing.assert_allclose(np.asarray(res.translation), t_gt, atol=1e-5)
    assert np.all(np.asarray(res.success))
    assert np.all(np.asarray(res.min_eigenvalue) < 1e-10)
    assert np.all(np.asarray(res.eigenvalue_ratio) < 1e-6)
    np.testing.assert_allclose(np.asarray(res.log_rotation), so3.log(np.asarray(res.rotation)), atol=1e-12)
    assert res.num_steps.dtype == jnp.int32 and np.all(np.asarray(res.num_valid) == N)


@pytest.mark.slow
def test_noisy_solution_is_a_minimum_of_the_direct_eigenvalue_cost(scenes):
    fa, fb = (jnp.asarray(x) for x in _bearings(scenes))
    R0 = jnp.asarray(np.broadcast_to(np.eye(3), (B, 3, 3)))
    res, _, _ = _run(fa, fb, R0)
    assert np.all(np.asarray(res.success))
    w = jnp.ones((B, N))
    cost = lambda R: np.asarray(f2f.eigenvalue_cost(fa, fb, R, w))  # noqa: E731
    c0 = cost(res.rotation)
    np.testing.assert_allclose(np.asarray(res.min_eigenvalue), c0, rtol=1e-8)
    # Central differences of the O(N) eigenvalue cost: gradient ~ 0, all perturbations cost more.
    h = 1e-5
    rng = np.random.default_rng(4)
    for axis in np.eye(3):
        plus = cost(res.rotation @ so3.exp(jnp.asarray(h * axis)))
        minus = cost(res.rotation @ so3.exp(jnp.asarray(-h * axis)))
        grad = (plus - minus) / (2 * h)
        curvature = (plus + minus - 2 * c0) / h**2
        assert np.all(np.abs(grad) < 1e-5 * np.maximum(curvature, 1e-12) + 1e-12), (grad, curvature)
        assert np.all(curvature > 0)
    for _ in range(4):
        d = perturb_rotation(np.asarray(res.rotation), 0.05, rng)
        assert np.all(cost(jnp.asarray(d)) > c0)
    err = rotation_error_deg(np.asarray(res.rotation), scenes.R_a_b)
    assert np.all(err < 1.0), err


def test_float32_stays_float32_and_matches_float64_and_stop_has_no_gradient(scenes):
    fa, fb = _bearings(scenes)
    R0 = perturb_rotation(scenes.R_a_b, 5.0, np.random.default_rng(5))
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731

    def loss(fa, fb, R0):
        res = f2f.solve_f2f(fa, fb, R0, adjoint="stop")
        return _loss(res), res

    (_, res32), g = jax.jit(jax.value_and_grad(loss, argnums=(0, 1, 2), has_aux=True))(f32(fa), f32(fb), f32(R0))
    res64, _, _ = _run(fa, fb, R0)
    assert res32.rotation.dtype == jnp.float32 and res32.translation.dtype == jnp.float32
    assert all(x.dtype == jnp.float32 and np.all(np.asarray(x) == 0) for x in g)
    assert np.all(np.asarray(res32.success))
    gap = rotation_error_deg(np.asarray(res32.rotation, np.float64), np.asarray(res64.rotation))
    assert np.all(gap < 2e-3), gap


def test_pure_rotation_rotation_valid_translation_flagged():
    sc = make_two_view_scenes(B, N, rng=np.random.default_rng(6), noise_px=0.5, motion="rotation")
    fa, fb = _bearings(sc)
    res, _, grads = _run(fa, fb, perturb_rotation(sc.R_a_b, 3.0, np.random.default_rng(7)))
    assert all(np.all(np.isfinite(g)) for g in grads)
    assert np.all(np.asarray(res.rotation_valid))
    assert not np.any(np.asarray(res.translation_valid)) and not np.any(np.asarray(res.success))
    assert np.all(rotation_error_deg(np.asarray(res.rotation), sc.R_a_b) < 0.5)
    assert np.all(np.asarray(res.eigenvalue_ratio) > 0.05)


def _bad_batch(scenes):
    """Pair 0 good; 1: 7 valid matches; 2: all weights 0; 3: NaN bearings everywhere;
    4: zero-length bearings (half) and inf (rest); 5: non-rotation start (scaled and sheared);
    6: NaN start; 7: good with NaN / zero padding (weight 0) on half the matches."""
    fa, fb = (np.array(x) for x in _bearings(scenes))
    w = np.ones((B, N))
    R0 = np.array(perturb_rotation(scenes.R_a_b, 3.0, np.random.default_rng(8)))
    w[1, 7:] = 0.0
    w[2] = 0.0
    fa[3] = np.nan
    fa[4, : N // 2] = 0.0
    fb[4, N // 2 :] = np.inf
    R0[5] = 1.7 * R0[5] + 0.1 * np.arange(9).reshape(3, 3)
    R0[6, 0, 0] = np.nan
    fa[7, N // 2 :] = np.nan
    fb[7, N // 2 :] = 0.0
    w[7, N // 2 :] = 0.0
    return fa, fb, R0, w


def test_bad_input_gives_flags_and_finite_outputs(scenes):
    fa, fb, R0, w = _bad_batch(scenes)
    # The eager warning for a concrete non-rotation start (pair 5). The robust
    # solver's configuration (same shapes) is compiled once for this and the robust test.
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _robust_solve()(jnp.asarray(fa), jnp.asarray(fb), jnp.asarray(R0), jnp.asarray(w))
    assert any("re-orthonormalised" in str(c.message) and "holds 1 matrices" in str(c.message) for c in caught)
    res, _, grads = _run(fa, fb, R0, w)
    for name, value in res._asdict().items():
        assert np.all(np.isfinite(np.asarray(value, np.float64))), name
    ok = np.asarray(res.rotation_valid)
    np.testing.assert_array_equal(ok, [True, False, False, False, False, True, False, True])
    np.testing.assert_array_equal(np.asarray(res.num_valid), [N, 7, 0, 0, 0, N, N, N // 2])
    err = rotation_error_deg(np.asarray(res.rotation), scenes.R_a_b)
    assert err[0] < 1 and err[5] < 1 and err[7] < 1.5, err
    assert np.all(so3.orthonormality_error(np.asarray(res.rotation))[0] < 1e-9)
    # Gradients of the validity-masked loss are finite everywhere and zero for the failed pairs.
    for g in grads:
        assert np.all(np.isfinite(g))
        assert np.all(g[~ok] == 0)
    # Padding (weight 0 or invalid bearings) gets exactly zero gradient.
    assert np.all(grads[0][7, N // 2 :] == 0) and np.all(grads[1][7, N // 2 :] == 0)
    assert np.all(grads[3][7, N // 2 :] == 0)
    assert np.any(grads[0][0] != 0) and np.any(grads[3][0] != 0)


def test_padding_changes_nothing(scenes):
    fa, fb = (np.asarray(x) for x in _bearings(scenes))
    rng = np.random.default_rng(9)
    keep = N // 2
    # The same 20 matches, padded to N with junk (random bearings, weight 0).
    fa_p, fb_p = fa.copy(), fb.copy()
    fa_p[:, keep:] = rng.normal(size=(B, N - keep, 3))
    w = np.ones((B, N))
    w[:, keep:] = 0.0
    fa_ref = np.concatenate([fa[:, :keep], fa[:, :keep]], 1)
    fb_ref = np.concatenate([fb[:, :keep], fb[:, :keep]], 1)
    R0 = jnp.asarray(perturb_rotation(scenes.R_a_b, 3.0, rng))
    padded, _, _ = _run(fa_p, fb_p, R0, w)
    doubled, _, _ = _run(fa_ref, fb_ref, R0)  # the same matches twice: the same minimiser
    np.testing.assert_allclose(np.asarray(padded.rotation), np.asarray(doubled.rotation), atol=1e-8)
    np.testing.assert_allclose(2 * np.asarray(padded.min_eigenvalue), np.asarray(doubled.min_eigenvalue), rtol=1e-6, atol=1e-14)


# ---------------------------------------------------------------------------
# Gradients.


def test_gradients_match_finite_differences_through_pixels_intrinsics_weights(scenes):
    """Reverse-mode gradients vs central differences along random directions in
    (keypoints_a, keypoints_b, K, weights); bearings via bearings_from_matches."""
    rng = np.random.default_rng(10)
    R0 = np.asarray(scenes.R_a_b)
    w = rng.uniform(0.5, 1.5, (B, N))
    inputs = [np.asarray(scenes.keypoints_a), np.asarray(scenes.keypoints_b), np.asarray(scenes.K), w]

    def bearings(kpa, kpb, K):
        return f2f.bearings_from_matches(kpa, K), f2f.bearings_from_matches(kpb, K)

    def loss_and_grads(kpa, kpb, K, w):
        (fa, fb), pull = jax.vjp(bearings, *(jnp.asarray(x) for x in (kpa, kpb, K)))
        _, loss, g = _run(fa, fb, R0, w)
        g_kpa, g_kpb, g_K = pull((jnp.asarray(g[0]), jnp.asarray(g[1])))
        return loss.sum(), [np.asarray(g_kpa), np.asarray(g_kpb), np.asarray(g_K), g[3]]

    _, grads = loss_and_grads(*inputs)
    # Steps in each input's own scale: keypoints and weights 1e-3, intrinsics
    # (hundreds of px) 0.1 px. At 1e-3 px the K signal (~4e-6 in the loss) is
    # within ~1e-4 of the converged solve's rounding noise; at 0.1 px the
    # difference quotient agrees with 0.03 px to 1e-5 (no truncation error).
    for which, eps in ((0, 1e-3), (1, 1e-3), (2, 1e-1), (3, 1e-3)):
        d = rng.normal(size=inputs[which].shape)
        if which == 2:
            d = d * np.array([[1.0, 0, 1], [0, 1, 1], [0, 0, 0]])  # fx, fy, cx, cy only
        plus = list(inputs)
        minus = list(inputs)
        plus[which] = inputs[which] + eps * d
        minus[which] = inputs[which] - eps * d
        fd = (loss_and_grads(*plus)[0] - loss_and_grads(*minus)[0]) / (2 * eps)
        np.testing.assert_allclose(np.sum(grads[which] * d), fd, rtol=1e-4, atol=1e-8, err_msg=f"input {which}")


@pytest.mark.slow
def test_vmapped_grad_equals_batched_grad(scenes):
    """jit(vmap(grad)) per pair (the shared function) equals grad of the batched call."""
    fa, fb = (jnp.asarray(x) for x in _bearings(scenes))
    R0 = jnp.asarray(scenes.R_a_b)
    _, _, per_pair = _run(fa, fb, R0)
    batched = jax.grad(lambda fa: _loss(_solver()(fa, fb, R0)))(fa)
    np.testing.assert_allclose(per_pair[0], np.asarray(batched), rtol=1e-6, atol=1e-8)


@pytest.mark.slow
def test_unrolled_adjoint_truncated_reaches_start_and_matches_finite_differences(scenes):
    fa, fb = _bearings(scenes)
    R0 = np.asarray(perturb_rotation(scenes.R_a_b, 2.0, np.random.default_rng(11)))
    _, _, g_imp = _run(fa, fb, R0)
    res, loss, g = _run(fa, fb, R0, adjoint="unrolled", max_steps=3)
    assert np.all(np.asarray(res.rotation_valid)) and np.all(np.asarray(res.num_steps) == 3)
    omega = np.array([0.3, -0.2, 0.1])
    tangent = R0 @ so3.hat(omega)
    # The implicit adjoint ignores the start (a converged solve does not depend on it) ...
    assert np.all(np.abs(np.sum(g_imp[2] * tangent, axis=(-2, -1))) < 1e-6)
    # ... three unrolled steps do, and match central differences along a rotation of R0.
    # A truncated LM is only piecewise smooth (a step accepted or rejected), so
    # pairs where two step sizes disagree (a kink within h) are left out; most are smooth.
    along = np.sum(g[2] * tangent, axis=(-2, -1))
    assert np.all(np.abs(along) > 1e-3), along

    def rotated(h):
        return fa, fb, R0 @ so3.exp(h * omega)

    d = np.random.default_rng(12).normal(size=fa.shape)

    def moved(h):
        return fa + h * d, fb, R0

    for make, analytic in ((rotated, along), (moved, np.sum(g[0] * d, axis=(-2, -1)))):
        fd_a = _central_unrolled(make, 1e-6)
        fd_b = _central_unrolled(make, 1e-7)
        smooth = np.abs(fd_a - fd_b) < 1e-3 * (1 + np.abs(fd_a))
        assert smooth.sum() >= B - 2, (fd_a, fd_b)
        np.testing.assert_allclose(analytic[smooth], fd_a[smooth], rtol=1e-4, atol=1e-6)


def _central_unrolled(make, h):
    _, lp, _ = _run(*make(h), adjoint="unrolled", max_steps=3)
    _, lm, _ = _run(*make(-h), adjoint="unrolled", max_steps=3)
    return (lp - lm) / (2 * h)


# ---------------------------------------------------------------------------
# Robust kernel.


def test_robust_kernel_keeps_clean_solutions_and_reduces_outlier_error(scenes):
    fa, fb = (jnp.asarray(x) for x in _bearings(scenes))
    R0 = jnp.asarray(np.broadcast_to(np.eye(3), (B, 3, 3)))
    robust_solve = _robust_solve()
    plain, _, _ = _run(fa, fb, R0)
    robust = robust_solve(fa, fb, R0)
    assert np.all(np.asarray(robust.rotation_valid))
    gap = rotation_error_deg(np.asarray(robust.rotation), np.asarray(plain.rotation))
    assert np.all(gap < 0.1), gap
    sc = make_two_view_scenes(B, N, rng=np.random.default_rng(12), noise_px=0.5, outlier_fraction=0.3)
    fa, fb = (jnp.asarray(x) for x in _bearings(sc))
    plain, _, _ = _run(fa, fb, R0)
    robust = robust_solve(fa, fb, R0)
    e_plain = rotation_error_deg(np.asarray(plain.rotation), sc.R_a_b)
    e_robust = rotation_error_deg(np.asarray(robust.rotation), sc.R_a_b)
    # With 30% uniform outliers the IRLS fixed point is still biased (see the
    # closing note): assert the improvement, not the target.
    assert np.median(e_robust) < 0.8 * np.median(e_plain), (e_robust, e_plain)


@pytest.mark.slow
def test_consensus_robust_mode_recovers_rotation_with_30_percent_outliers():
    """Random motion, 30% uniform outliers: the plain solve and session 1's
    Cauchy IRLS end degrees off; the consensus mode (8-point MSAC on the
    Sampson error, then biweight IRLS) recovers every rotation within 1 deg from
    identity, and its gradient (weighted LS at the final weights) is finite."""
    sc = make_two_view_scenes(B, N, rng=np.random.default_rng(13), noise_px=0.5, outlier_fraction=0.3)
    fa, fb = (jnp.asarray(x) for x in _bearings(sc))
    R0 = jnp.asarray(np.broadcast_to(np.eye(3), (B, 3, 3)))
    plain, _, _ = _run(fa, fb, R0)
    e_plain = rotation_error_deg(np.asarray(plain.rotation), sc.R_a_b)

    def loss(fa):
        res = f2f.solve_f2f(fa, fb, R0, robust="consensus", **TIGHT)
        return _loss(res), res

    (_, res), grad = jax.jit(jax.value_and_grad(loss, has_aux=True))(fa)
    e = rotation_error_deg(np.asarray(res.rotation), sc.R_a_b)
    assert np.median(e_plain) > 1.0, e_plain
    assert np.all(np.asarray(res.rotation_valid))
    assert np.all(e < 1.0), (e, e_plain)
    assert np.all(np.isfinite(np.asarray(grad))) and np.any(np.asarray(grad) != 0)
    # Its two numerical pieces against numpy: the Householder null vector of
    # 8 epipolar rows (vs SVD) and the Sampson terms (vs tangent-plane projections).
    rng = np.random.default_rng(14)
    rows = rng.normal(size=(4, 8, 9))
    ref = np.linalg.svd(rows)[2][:, -1]
    q = np.asarray(_robust.null_vector(jnp.asarray(rows)))
    np.testing.assert_allclose(np.abs(np.sum(q * ref, -1)), 1.0, atol=1e-12)
    fa1, fb1 = np.asarray(fa[0]), np.asarray(fb[0])
    E = rng.normal(size=(3, 3, 3))
    r, d = (np.asarray(x) for x in _robust.sampson_terms(jnp.asarray(fa1), jnp.asarray(fb1), jnp.asarray(E)))
    np.testing.assert_allclose(r, np.einsum("ni,kij,nj->kn", fa1, E, fb1), rtol=1e-10, atol=1e-12)
    proj = lambda f, v: v - np.sum(f * v, -1, keepdims=True) * f  # noqa: E731
    d_ref = (np.sum(proj(fa1, np.einsum("kij,nj->kni", E, fb1)) ** 2, -1)
             + np.sum(proj(fb1, np.einsum("kji,nj->kni", E, fa1)) ** 2, -1))
    np.testing.assert_allclose(d, d_ref, rtol=1e-9, atol=1e-12)


# ---------------------------------------------------------------------------
# Helpers and argument checks.


def test_bearings_and_weights_helpers():
    K = np.array([[[500.0, 0, 320], [0, 400, 240], [0, 0, 1]]])
    kp = np.array([[[320.0, 240.0], [820.0, 640.0]]])
    f = f2f.bearings_from_matches(kp, K)
    np.testing.assert_allclose(f[0, 0], [0, 0, 1])
    np.testing.assert_allclose(f[0, 1], np.array([1.0, 1.0, 1.0]) / np.sqrt(3))
    w = f2f.weights_from_confidence(np.array([0.95, 0.9, 0.2, np.nan], np.float32))
    np.testing.assert_array_equal(w, [1, 0, 0, 0])
    assert w.dtype == np.float32
    with pytest.raises(ValueError, match="threshold"):
        f2f.weights_from_confidence(np.ones(3), threshold=2.0)


def test_start_helpers():
    I = f2f.identity_start(2, jnp.float64)
    assert I.shape == (2, 3, 3) and np.allclose(I, np.eye(3))
    omega = np.array([[0.1, 0.2, 0.3], [0.0, 0.0, 0.0]])
    np.testing.assert_allclose(f2f.rotation_start(jnp.asarray(omega)), so3.exp(omega), atol=1e-12)
    pose = np.concatenate([np.ones((2, 3)), omega], -1)
    np.testing.assert_allclose(f2f.rotation_start(jnp.asarray(pose)), so3.exp(omega), atol=1e-12)
    prev = jnp.asarray(so3.exp(omega))
    out = f2f.constant_motion_start(prev, jnp.asarray([False, True]), fallback=jnp.asarray(so3.exp(-omega)))
    np.testing.assert_allclose(out[0], so3.exp(-omega[0]), atol=1e-12)
    np.testing.assert_allclose(out[1], prev[1])
    with pytest.raises(ValueError, match="rotation_or_vector"):
        f2f.rotation_start(jnp.ones((2, 4)))


def test_argument_errors():
    fa = jnp.ones((2, 10, 3))
    R0 = jnp.broadcast_to(jnp.eye(3), (2, 3, 3))
    with pytest.raises(ValueError, match="'bearings_b'"):
        f2f.solve_f2f(fa, jnp.ones((2, 9, 3)), R0)
    with pytest.raises(ValueError, match="'R_init'"):
        f2f.solve_f2f(fa, fa, R0[:1])
    with pytest.raises(ValueError, match="'weights'"):
        f2f.solve_f2f(fa, fa, R0, jnp.ones((2, 9)))
    with pytest.raises(ValueError, match="'adjoint'"):
        f2f.solve_f2f(fa, fa, R0, adjoint="magic")
    with pytest.raises(ValueError, match="'robust'"):
        f2f.solve_f2f(fa, fa, R0, robust=3)
    with pytest.raises(ValueError, match="'kernel'"):
        f2f.Robust("tukey")


# ----------------------------------------------------------------------------
# The solver's pieces on optimistix's public API (raumvo_jax.f2f._solver), on a toy problem.


def _toy(y, args):
    """Three residuals of two unknowns, non-zero at the minimum (as F2F's noisy cost)."""
    del args
    return jnp.stack([y[0] - 1.0, 2.0 * (y[1] + 0.5), y[0] * y[1] - 0.3])


def _toy_solve(solver, y0, adjoint=None, max_steps=100):
    import optimistix as optx

    adjoint = optx.ImplicitAdjoint() if adjoint is None else adjoint
    return optx.least_squares(_toy, solver, y0, max_steps=max_steps, throw=False, adjoint=adjoint)


def test_solver_is_optimistix_levenberg_marquardt_plus_the_rounding_floor():
    """Without the floor (threshold -inf) the solver is optimistix's LM step for step; with an
    infinite one every proposal is below the floor: one step, the start returned, successful."""
    import optimistix as optx

    from raumvo_jax.f2f import _solver

    y0 = jnp.asarray([3.0, 2.0])
    ours = _toy_solve(_solver.LevenbergMarquardt(1e-9, 1e-9, stall_factor=-np.inf), y0)
    stock = _toy_solve(optx.LevenbergMarquardt(1e-9, 1e-9), y0)
    assert ours.result == optx.RESULTS.successful and stock.result == optx.RESULTS.successful
    assert int(ours.stats["num_steps"]) == int(stock.stats["num_steps"]) > 3
    np.testing.assert_array_equal(np.asarray(ours.value), np.asarray(stock.value))
    floor = _toy_solve(_solver.LevenbergMarquardt(1e-9, 1e-9, stall_factor=np.inf), y0)
    assert floor.result == optx.RESULTS.successful and int(floor.stats["num_steps"]) == 1
    np.testing.assert_array_equal(np.asarray(floor.value), np.asarray(y0))
    # The floor's signal is a code the damped Newton step never returns (lineax has no such result).
    assert _solver.AT_ROUNDING_FLOOR == optx.RESULTS.nonlinear_divergence
    assert not hasattr(__import__("lineax").RESULTS, "nonlinear_divergence")


def test_float32_solve_stays_float32_and_stops_at_the_rounding_floor():
    """float32 under x64: the trust region's state follows y's dtype (else lineax raises), and the
    default floor ends the solve in fewer steps than the Cauchy test alone, at a loss as low
    (to 1e-4) as the unstopped solve's."""
    import optimistix as optx

    from raumvo_jax.f2f import _solver

    y0 = jnp.asarray([3.0, 2.0], jnp.float32)
    with_floor = _toy_solve(_solver.LevenbergMarquardt(1e-12, 1e-12), y0)
    without = _toy_solve(_solver.LevenbergMarquardt(1e-12, 1e-12, stall_factor=-np.inf), y0)
    assert with_floor.value.dtype == jnp.float32 and with_floor.result == optx.RESULTS.successful
    assert int(with_floor.stats["num_steps"]) < int(without.stats["num_steps"])
    loss = lambda sol: float(jnp.sum(_toy(sol.value, None).astype(jnp.float64) ** 2))  # noqa: E731
    assert loss(with_floor) <= loss(without) * (1 + 1e-4), (loss(with_floor), loss(without))


@pytest.mark.slow
def test_unrolled_adjoint_equals_optimistix_checkpointed_adjoint():
    """The bounded scan differentiates the same iterates as optx.RecursiveCheckpointAdjoint,
    vmapped with members stopping at different steps, truncated (3 steps) and converged (40)."""
    import optimistix as optx

    from raumvo_jax.f2f import _solver

    def value(adjoint, max_steps):
        def one(y0):
            sol = _toy_solve(_solver.LevenbergMarquardt(1e-9, 1e-9), y0, adjoint, max_steps)
            return jnp.sum(sol.value * jnp.asarray([1.0, -2.0])), sol.stats["num_steps"]

        return jax.jit(jax.vmap(jax.value_and_grad(one, has_aux=True)))

    y0 = jnp.asarray([[3.0, 2.0], [1.5, 0.0], [-2.0, 4.0]])
    for max_steps in (3, 40):
        (v_u, n_u), g_u = value(_solver.UnrolledAdjoint(), max_steps)(y0)
        (v_c, n_c), g_c = value(optx.RecursiveCheckpointAdjoint(), max_steps)(y0)
        np.testing.assert_array_equal(np.asarray(n_u), np.asarray(n_c))
        np.testing.assert_array_equal(np.asarray(v_u), np.asarray(v_c))
        np.testing.assert_allclose(np.asarray(g_u), np.asarray(g_c), rtol=1e-12, atol=1e-15)
        # Truncated, the iterate depends on the start; converged, it does not (the minimiser's).
        assert np.max(np.abs(np.asarray(g_u))) > 1e-3 if max_steps == 3 else np.max(np.abs(np.asarray(g_u))) < 1e-8
    assert len(set(np.asarray(n_u).tolist())) > 1, n_u  # members stopped at different steps


def test_solver_module_uses_no_private_optimistix_or_equinox():
    import inspect

    from raumvo_jax.f2f import _solver

    source = inspect.getsource(_solver)
    for private in ("equinox.internal", "eqxi", "optimistix._", "optx._", "tree_at"):
        assert private not in source, private


# ----------------------------------------------------------------------------
# Flags on the hard cases (issue 17): pure rotation, planes, tiny baselines.


def _flag_case(dtype, seed, **scene):
    """(scenes, result) of the default solve (float64: the shared compiled program) from 3 degrees off."""
    sc = make_two_view_scenes(B, N, rng=np.random.default_rng(seed), **scene)
    fa, fb = _bearings(sc)
    R0 = perturb_rotation(sc.R_a_b, 3.0, np.random.default_rng(seed + 1))
    if dtype == np.float64:
        return sc, jax.device_get(_run(fa, fb, R0)[0])
    f32 = lambda x: jnp.asarray(x, jnp.float32)  # noqa: E731
    return sc, jax.device_get(f2f.solve_f2f(f32(fa), f32(fb), f32(R0), adjoint="stop"))


def _ratio_reference(fa, fb, R):
    """Two smallest eigenvalues' ratio of M(R) in float64 numpy, in [0, 1]."""
    fa, fb, R = (np.asarray(x, np.float64) for x in (fa, fb, R))
    n = np.cross(fa, np.einsum("bij,bnj->bni", R, fb))
    ev = np.linalg.eigvalsh(np.einsum("bni,bnj->bij", n, n))
    return np.clip(np.maximum(ev[:, 0], 0) / ev[:, 1], 0, 1)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_flags_noise_free_pure_rotation(dtype):
    """Rotation valid (docs/INTERFACES.md), translation undefined so never valid, ratio in [0, 1]."""
    sc, res = _flag_case(dtype, 30, motion="rotation")
    assert np.all(res.rotation_valid), res.rotation_valid
    assert not np.any(res.translation_valid) and not np.any(res.success)
    ratio = np.asarray(res.eigenvalue_ratio)
    assert np.all((ratio >= 0) & (ratio <= 1)), ratio
    assert np.all(rotation_error_deg(res.rotation, sc.R_a_b) < (1e-3 if dtype == np.float32 else 1e-6))


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_flags_noise_free_plane_not_valid(dtype):
    """A plane seen with translation: two motions fit exactly (A has three zero eigenvalues), none flagged."""
    sc, res = _flag_case(dtype, 32, structure="plane")
    fa, fb = (np.asarray(x, np.float64) for x in _bearings(sc))
    phi = (fa[..., :, None] * fb[..., None, :]).reshape(B, N, 9)
    a = np.linalg.eigvalsh(np.einsum("bni,bnj->bij", phi, phi) / N)
    assert np.all(a[:, 2] < 1e-12 * a[:, 8]) and np.all(a[:, 3] > 1e-8 * a[:, 8])  # rank 6: the reason
    assert not np.any(res.rotation_valid) and not np.any(res.translation_valid) and not np.any(res.success)
    ratio = np.asarray(res.eigenvalue_ratio)
    assert np.all((ratio >= 0) & (ratio <= 1)), ratio


def test_flags_tiny_baseline():
    """1 cm at 4-40 m, noise-free: float64 resolves the translation, float32 (below its rounding) does not."""
    sc, res64 = _flag_case(np.float64, 34, translation_norm=0.01)
    t_gt = sc.t_a_b / np.linalg.norm(sc.t_a_b, axis=-1, keepdims=True)
    ok = np.asarray(res64.translation_valid)
    assert np.sum(ok) >= B - 1, ok
    assert np.all(np.sum(np.asarray(res64.translation)[ok] * t_gt[ok], -1) > np.cos(np.deg2rad(1.0)))
    _, res32 = _flag_case(np.float32, 34, translation_norm=0.01)
    assert not np.any(res32.translation_valid)
    valid = np.asarray(res32.rotation_valid)
    assert np.sum(valid) >= B - 1, valid
    # With the translation unresolved the rotation is known up to the parallax it can absorb:
    # the baseline's angle at the nearest depth, 0.01 / 4 rad (0.14 degrees).
    parallax_deg = np.rad2deg(0.01 / 4.0)
    assert np.all(rotation_error_deg(np.asarray(res32.rotation, np.float64)[valid], sc.R_a_b[valid]) < parallax_deg)


def test_eigenvalue_ratio_matches_float64_reference():
    """On noisy general and pure-rotation scenes the ratio is that of M(R) at the returned R."""
    for seed, scene in ((36, dict(noise_px=1.0)), (38, dict(motion="rotation", noise_px=1.0))):
        sc, res = _flag_case(np.float64, seed, **scene)
        fa, fb = _bearings(sc)
        np.testing.assert_allclose(np.asarray(res.eigenvalue_ratio), _ratio_reference(fa, fb, res.rotation), rtol=1e-6, atol=1e-12)


def test_flags_narrow_view_near_pure_rotation_float32():
    """Sub-pixel matches in a narrow view of a forward drive (a 100x40 px window at f = 360 px,
    0.8 m at 5-60 m): A's third eigenvalue is only a few float32 eps of the total weight, which
    the degeneracy test must not take for an exact zero (before the whitened test: 0 of 8 pairs
    valid). The rotation is as good as float64's; the translation may be below float32's resolution."""
    scene = dict(width=100, height=40, focal=360.0, motion="car", max_angle_deg=1.0, translation_norm=0.8,
                 min_depth=5.0, max_depth=60.0, noise_px=0.2)
    errors = []
    for dtype in (np.float32, np.float64):
        sc, res = _flag_case(dtype, 5, **scene)
        assert np.all(res.rotation_valid), (dtype, res.rotation_valid)
        errors.append(rotation_error_deg(np.asarray(res.rotation, np.float64), sc.R_a_b))
    assert np.all(np.abs(errors[0] - errors[1]) < 0.02), errors
