"""F2F: Kneip and Lynen's eigenvalue rotation as a batched, differentiable LM solve.

The cost (paper, section F2F) is the smallest eigenvalue of
``M(R) = sum_i w_i n_i n_i^T`` with ``n_i = f_a,i x (R f_b,i)``. Since
``lambda_min(M) = min_{|t| = 1} t^T M t`` and
``t . n_i = -f_a,i^T [t]_x R f_b,i`` (the epipolar residual of ``E = [t]_x R``),
the cost is a least-squares problem in (R, t) whose residuals are linear in
``vec(E)``::

    sum_i w_i (t . n_i)^2 = vec(E)^T A vec(E),   A = sum_i w_i phi_i phi_i^T,
    phi_i = vec(f_a,i f_b,i^T)  (row-major, 9-vector).

``A`` (9x9) is built once per pair in O(81 N). With ``A + mu I = L L^T``
(Cholesky; ``mu`` a tiny ridge) the 9-vector ``r = L^T vec(E)`` has
``|r|^2 = cost + 2 mu`` (``|E|_F^2 = 2 |t|^2 = 2`` for unit t, so the ridge only
adds a constant) and ``J_r^T J_r`` equals the Gauss-Newton matrix of the N
per-match residuals exactly: Levenberg-Marquardt on these 9 residuals *is* LM
on the per-match problem, at O(1) cost per iteration. The ridge keeps the
Cholesky factor and its derivative finite when ``A`` is singular (noise-free
data, fewer than 9 matches, all weights zero).

Parametrisation (5 unknowns, no gauge freedom): ``R = R_0 exp(delta)``,
``t = exp_{t_0}(B dt)`` (the sphere's exponential map) with ``t_0`` the
translation of the linear (8-point) essential matrix, found by inverse
iteration with the Cholesky factor from the best essential matrix at ``R_0``
(the robust rounds and ``adjoint="unrolled"``: the smallest eigenvector of
``M(R_0)``), and ``B`` (3x2) an orthonormal basis of its tangent plane. ``t`` and
``-t`` give the same cost; the sign is fixed afterwards by a cheirality vote
over all matches.

Conventions: ``f_a ~ R_a_b f_b + t_a_b`` (``T_a_b`` maps points of frame b to
frame a, see docs/INTERFACES.md); bearings in camera coordinates.

Public API (stable; fields may grow): :func:`solve_f2f`, :class:`F2FResult`,
:class:`Robust`, the start helpers :func:`identity_start`,
:func:`rotation_start`, :func:`constant_motion_start`; the closed-form cost
for checks: :func:`epipolar_moment`, :func:`moment_matrix`, :func:`eigenvalue_cost`.
"""

from __future__ import annotations

import dataclasses
import functools
import warnings
from typing import ClassVar, NamedTuple

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from raumvo_jax.f2f import _robust
from raumvo_jax.geometry import so3
from raumvo_jax.geometry._checks import check_trailing, is_concrete

__all__ = [
    "F2FResult",
    "Robust",
    "solve_f2f",
    "identity_start",
    "rotation_start",
    "constant_motion_start",
    "epipolar_moment",
    "moment_matrix",
    "eigenvalue_cost",
]

ADJOINTS = ("implicit", "unrolled", "stop")
KERNELS = ("huber", "cauchy", "biweight")
# Tuning constants of the kernels for 95% efficiency under Gaussian noise,
# in units of the residual scale (sigma).
_KERNEL_CONSTANT = {"huber": 1.345, "cauchy": 2.3849, "biweight": 4.685}
# A consensus needs this many inliers before its rotation replaces the start.
SAMPLE_MIN = 8
# MAD -> sigma for Gaussian residuals.
_MAD_TO_SIGMA = 1.4826
# Initial LM damping relative to the mean diagonal of J^T J (see _lm_solve).
LAMBDA_0 = 1e-4


# Ridges ``mu`` of ``A + mu I`` relative to the mean eigenvalue ``trace(A) / 9``.
# The small one is used wherever its Cholesky factor is finite; it must exceed the
# rounding error of A's eigenvalues, and in float32 a noise-free (rank-8) A's null
# eigenvalue comes out as about -3e-8 (trace 1), so 1e-7 gave a NaN factor on 8-13%
# of noise-free N=200 pairs (a failed solve at the start rotation). Those pairs
# take the large ridge (a 30x margin). Not the large one everywhere: the ridge adds
# the constant 2 mu to the cost, but to the Gauss-Newton model it adds curvature
# mu along the translation too, and on a pure rotation (translation undetermined,
# no curvature of its own there) 1e-5 kept LM from converging (50 steps, not
# rotation_valid, against 12 with 1e-7).
RIDGE_SMALL = 1e-7
RIDGE_LARGE_FLOAT32 = 1e-5


def _ridged_cholesky(A, setup):
    """Cholesky factor of ``A + mu I``: the small ridge where its factor is finite, else the large one.

    The choice is probed on ``stop_gradient(A)`` and the factor computed once with the chosen
    ridge, so that no NaN of a rejected factor can reach a gradient.
    """
    dtype = A.dtype
    eye9 = jnp.eye(9, dtype=dtype)
    mean = jnp.trace(A) / 9.0
    tiny = jnp.asarray(1e-12, dtype)
    mu = RIDGE_SMALL * mean + tiny
    if dtype == jnp.float32:
        probe = jnp.linalg.cholesky(jax.lax.stop_gradient(A + mu * eye9))
        mu = jnp.where(jnp.all(jnp.isfinite(probe)), mu, RIDGE_LARGE_FLOAT32 * mean + tiny)
    return jnp.linalg.cholesky(A + setup(mu) * eye9)


class F2FResult(NamedTuple):
    """Batched result of :func:`solve_f2f` (every field has the batch axis B first).

    rotation: (B, 3, 3) ``R_a_b`` with ``f_a ~ R_a_b f_b + t_a_b``.
    log_rotation: (B, 3) its rotation vector (radians).
    translation: (B, 3) unit ``t_a_b`` direction (the eigenvector of the
        smallest eigenvalue), sign fixed by cheirality over all matches.
    min_eigenvalue: (B,) smallest eigenvalue of ``M(R)`` at the solution
        (``sum_i w_i (t . n_i)^2``, with the final robust weights if any).
    eigenvalue_ratio: (B,) smallest / middle eigenvalue of ``M(R)``: near 0
        for a well-posed translation, large (order 0.1-1) without translation
        (pure rotation) or in degenerate scenes.
    num_steps: (B,) int32 LM steps (summed over robust rounds).
    success: (B,) bool, strict: ``rotation_valid`` and ``translation_valid``.
    rotation_valid: (B,) bool: at least ``min_matches`` valid matches, the
        solver converged, all outputs and the start finite. A pure rotation
        (no translation) has a valid rotation but no valid translation.
    translation_valid: (B,) bool: ``rotation_valid`` and
        ``eigenvalue_ratio < max_eigenvalue_ratio``.
    num_valid: (B,) int32 matches with finite, non-zero bearings and weight > 0.
    """

    rotation: jax.Array
    log_rotation: jax.Array
    translation: jax.Array
    min_eigenvalue: jax.Array
    eigenvalue_ratio: jax.Array
    num_steps: jax.Array
    success: jax.Array
    rotation_valid: jax.Array
    translation_valid: jax.Array
    num_valid: jax.Array


@dataclasses.dataclass(frozen=True)
class Robust:
    """Robust mode: optional consensus, then a kernel on the per-match residual, by IRLS.

    kernel: ``"huber"``, ``"cauchy"`` or ``"biweight"`` (Tukey's: zero weight
        beyond ``c = 4.685 sigma``).
    scale: residual scale sigma; ``None`` re-estimates it each round as
        1.4826 * median |r_i| (MAD) over the valid matches, floored at
        ``min_scale`` (with a consensus, the biweight's default is ``c = threshold``).
    iterations: reweighted rounds after the first solve (0 allowed).
    min_scale: floor of the estimated scale.
    hypotheses: 0 (default: the first solve is the plain one, residual
        ``r_i = t . n_i``) or the number K of 8-match samples of a consensus
        (``raumvo_jax.f2f._robust.consensus``: MSAC on the Sampson error plus
        local optimisation). With a consensus the first solve uses only its
        inliers and *starts from its rotation* (``R_init`` is not used when at
        least 8 inliers are found), and every round weights the matches by
        the kernel of their Sampson error (radians) times the factor that
        turns F2F's algebraic residual into the Sampson error (without it a
        single outlier at a large disparity dominates). 128 hypotheses find
        an all-inlier sample with probability 1 - 2e-4 at 30% outliers.
    threshold: consensus inlier threshold on the Sampson error (radians,
        about pixel error / focal length; 6e-3 = 3 px at f = 500 px).
    refinements: local-optimisation rounds of the consensus.
    starts: how many of the best hypotheses are refined (the best wins).

    ``"consensus"`` as ``solve_f2f``'s ``robust`` argument is
    ``Robust("biweight", iterations=3, hypotheses=128)``: the setting that meets
    the issue's 30%-outlier target (docs/notes/issue-4.md).

    Each round recomputes the IRLS weights ``rho'(r) / r`` (Huber
    ``min(1, k sigma / |r|)``, Cauchy ``1 / (1 + (r / (c sigma))^2)``, Tukey
    ``(1 - (r / c)^2)^2`` inside c, biweight) from the residuals of the previous round,
    rebuilds ``A`` and re-solves from the previous solution. Gradients treat
    the consensus and these weight factors as constants (``stop_gradient``):
    the derivative is that of the weighted least-squares problem at the final
    weights, which drops the kernel's ``rho''`` term. For Huber it is exact
    for matches inside the quadratic zone and ignores the down-weighted ones'
    weight change. With a consensus, no gradient reaches ``R_init``.
    """

    kernel: str = "cauchy"
    scale: float | None = None
    iterations: int = 5
    min_scale: float = 1e-5
    hypotheses: int = 0
    threshold: float = 6e-3
    refinements: int = 4
    starts: int = 8

    def __post_init__(self):
        if self.kernel not in KERNELS:
            raise ValueError(f"f2f.Robust: argument 'kernel' must be one of {KERNELS}, got {self.kernel!r}")
        if not (isinstance(self.iterations, int) and self.iterations >= 0):
            raise ValueError(f"f2f.Robust: argument 'iterations' must be an integer >= 0, got {self.iterations!r}")
        if self.scale is not None and not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"f2f.Robust: argument 'scale' must be None or finite and > 0, got {self.scale!r}")
        if not (np.isfinite(self.min_scale) and self.min_scale > 0):
            raise ValueError(f"f2f.Robust: argument 'min_scale' must be finite and > 0, got {self.min_scale!r}")
        for name in ("hypotheses", "refinements"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 0):
                raise ValueError(f"f2f.Robust: argument '{name}' must be an integer >= 0, got {value!r}")
        if not (isinstance(self.starts, int) and self.starts >= 1):
            raise ValueError(f"f2f.Robust: argument 'starts' must be an integer >= 1, got {self.starts!r}")
        if not (np.isfinite(self.threshold) and self.threshold > 0):
            raise ValueError(f"f2f.Robust: argument 'threshold' must be finite and > 0, got {self.threshold!r}")


def _as_robust(robust) -> Robust | None:
    if robust is None or isinstance(robust, Robust):
        return robust
    if robust == "consensus":
        return CONSENSUS
    if isinstance(robust, str) and robust in KERNELS:
        return Robust(kernel=robust)
    raise ValueError(
        f"f2f.solve_f2f: argument 'robust' must be None, 'huber', 'cauchy', 'biweight', 'consensus' or a Robust, got {robust!r}"
    )


CONSENSUS = Robust("biweight", iterations=3, hypotheses=128)


# ----------------------------------------------------------------------------
# The cost in closed form (unbatched helpers, vmapped below).

_LEVI_CIVITA = np.zeros((3, 3, 3))
for _i, _j, _k in ((0, 1, 2), (1, 2, 0), (2, 0, 1)):
    _LEVI_CIVITA[_i, _j, _k] = 1.0
    _LEVI_CIVITA[_i, _k, _j] = -1.0


def _normal_map(rotation):
    """C (3, 9) with ``n = f_a x R f_b = C vec(f_a f_b^T)``: ``C[j, 3k+q] = sum_l eps_jkl R_lq``."""
    eps = jnp.asarray(_LEVI_CIVITA, rotation.dtype)
    return jnp.einsum("jkl,lq->jkq", eps, rotation).reshape(3, 9)


def epipolar_moment(bearings_a, bearings_b, weights):
    """``A = sum_i w_i vec(f_a f_b^T) vec(f_a f_b^T)^T``: (..., N, 3), (..., N, 3), (..., N) -> (..., 9, 9).

    The cost of any (R, t) is ``vec([t]_x R)^T A vec([t]_x R)`` (row-major vec).
    """
    phi = (bearings_a[..., :, :, None] * bearings_b[..., :, None, :]).reshape(bearings_a.shape[:-1] + (9,))
    return jnp.einsum("...n,...ni,...nj->...ij", weights, phi, phi)


def moment_matrix(bearings_a, bearings_b, rotation, weights):
    """``M(R) = sum_i w_i n_i n_i^T``, ``n_i = f_a,i x R f_b,i`` (direct, O(N)).

    (..., N, 3), (..., N, 3), (..., 3, 3), (..., N) -> (..., 3, 3). An
    independent reference for the compact form used by the solver.
    """
    rotated = jnp.einsum("...ij,...nj->...ni", rotation, bearings_b)
    normals = jnp.cross(bearings_a, rotated)
    return jnp.einsum("...n,...ni,...nj->...ij", weights, normals, normals)


def eigenvalue_cost(bearings_a, bearings_b, rotation, weights):
    """Kneip and Lynen's cost ``lambda_min(M(R))`` (direct, O(N)): (...) array."""
    return jnp.linalg.eigvalsh(moment_matrix(bearings_a, bearings_b, rotation, weights))[..., 0]


def _moment_from_epipolar(A, rotation):
    C = _normal_map(rotation)
    M = C @ A @ C.T
    return 0.5 * (M + M.T)


def _tangent_basis(t):
    """Orthonormal (3, 2) basis of the plane orthogonal to unit ``t``."""
    # Cross with the coordinate axis least aligned with t (never parallel).
    k = jnp.argmin(jnp.abs(t))
    axis = (jnp.arange(3) == k).astype(t.dtype)
    b1 = jnp.cross(t, axis)
    b1 = b1 / jnp.linalg.norm(b1)
    b2 = jnp.cross(t, b1)
    return jnp.stack([b1, b2], axis=-1)


def _chart(y, R0, t0, basis):
    """Chart coordinates y (5,) -> (R, unit t): ``R0 exp(y[:3])``, sphere exp map at t0.

    ``t = cos|v| t0 + sin|v|/|v| v`` with ``v = basis @ y[3:]``: every direction
    up to sign lies within pi/2 of t0, where this map is well conditioned (a
    gnomonic chart ``normalize(t0 + v)`` needs |v| -> inf for a start 90 degrees
    off and LM crawls there).
    """
    R = R0 @ so3.exp(y[:3])
    v = basis @ y[3:]
    theta2 = jnp.sum(v * v)
    small = theta2 < (1e-6 if v.dtype == jnp.float32 else 1e-12)
    theta2_safe = jnp.where(small, jnp.ones_like(theta2), theta2)
    theta = jnp.sqrt(theta2_safe)
    cos = jnp.where(small, 1.0 - theta2 / 2.0 + theta2 * theta2 / 24.0, jnp.cos(theta))
    sinc = jnp.where(small, 1.0 - theta2 / 6.0 + theta2 * theta2 / 120.0, jnp.sin(theta) / theta)
    return R, cos * t0 + sinc * v


def _residuals(y, args):
    """The 9 compact residuals ``L^T vec([t]_x R)`` of chart coordinates y (5,)."""
    L, R0, t0, basis = args
    R, t = _chart(y, R0, t0, basis)
    E = so3.hat(t) @ R
    return L.T @ E.reshape(9)


def _sanitize(fa, fb, w):
    """Unit bearings and weights with bad matches (non-finite, zero length, w <= 0) at weight 0.

    Bad entries are replaced by a harmless bearing before any arithmetic
    (so neither values nor gradients see a NaN), and their inputs get exactly
    zero gradient. Weights enter as ``where(w > 0, w, 0)``: padding (w = 0)
    has zero gradient with respect to its bearings and its weight.
    """
    dtype = fa.dtype
    tiny = jnp.asarray(1e-20, dtype)
    finite = jnp.all(jnp.isfinite(fa), -1) & jnp.all(jnp.isfinite(fb), -1) & jnp.isfinite(w)
    ez = jnp.zeros_like(fa).at[:, 2].set(1.0)
    fa0 = jnp.where(finite[:, None], fa, ez)
    fb0 = jnp.where(finite[:, None], fb, ez)
    na2, nb2 = jnp.sum(fa0 * fa0, -1), jnp.sum(fb0 * fb0, -1)
    valid = finite & (na2 > tiny) & (nb2 > tiny) & (w > 0)
    # One pass: normalise with the norms above (safe 1 where invalid), then select.
    one = jnp.ones_like(na2)
    fa1 = jnp.where(valid[:, None], fa0 / jnp.sqrt(jnp.where(valid, na2, one))[:, None], ez)
    fb1 = jnp.where(valid[:, None], fb0 / jnp.sqrt(jnp.where(valid, nb2, one))[:, None], ez)
    w1 = jnp.where(valid, w, jnp.zeros_like(w))
    return fa1, fb1, w1, valid


def _sanitize_start(R):
    """A usable chart origin from any 3x3 start, and whether the start was finite.

    A rotation (orthonormality error below tolerance, det > 0) is used as is,
    so gradients reach it. Anything else finite is re-orthonormalised with
    ``so3.project_to_so3`` (nearest rotation; no gradient through the
    projection); a non-finite start is replaced by the identity and the solve
    is marked failed.
    """
    dtype = R.dtype
    finite = jnp.all(jnp.isfinite(R))
    eye = jnp.eye(3, dtype=dtype)
    R_f = jnp.where(finite, R, eye)
    tol = 1e-4 if dtype == jnp.float32 else 1e-9
    ortho = jnp.max(jnp.abs(R_f.T @ R_f - eye))
    is_rotation = (ortho < tol) & (jnp.linalg.det(R_f) > 0)
    projected = so3.project_to_so3(jax.lax.stop_gradient(jnp.where(is_rotation, eye, R_f)))
    return jnp.where(is_rotation, R_f, projected), finite


_masked_median = _robust.masked_median  # one home (the consensus uses it too)


def _match_residuals(fa, fb, R, t):
    """Per-match residuals ``t . (f_a x R f_b)`` (N,) (weights not applied)."""
    return jnp.cross(fa, fb @ R.T) @ t


def _robust_factors(r, valid, robust: Robust, default_scale=None):
    """IRLS weight factors ``rho'(r) / r`` (N,), zero for invalid matches (no gradient).

    The scale is ``robust.scale``, else ``default_scale`` for the biweight (if given), else MAD.
    """
    r = jax.lax.stop_gradient(r)
    if robust.scale is None and default_scale is not None and robust.kernel == "biweight":
        sigma = jnp.asarray(default_scale, r.dtype)
    elif robust.scale is None:
        sigma = _MAD_TO_SIGMA * _masked_median(jnp.abs(r), valid)
        sigma = jnp.maximum(sigma, jnp.asarray(robust.min_scale, r.dtype))
    else:
        sigma = jnp.asarray(robust.scale, r.dtype)
    c = _KERNEL_CONSTANT[robust.kernel] * sigma
    if robust.kernel == "huber":
        a = jnp.abs(r)
        factor = jnp.where(a > c, c / jnp.where(a > c, a, c), jnp.ones_like(r))
    elif robust.kernel == "biweight":
        factor = jnp.where(jnp.abs(r) < c, (1.0 - (r / c) ** 2) ** 2, jnp.zeros_like(r))
    else:
        factor = 1.0 / (1.0 + (r / c) ** 2)
    return jax.lax.stop_gradient(jnp.where(valid, factor, jnp.zeros_like(r)))


def _tolerances(dtype, rtol, atol):
    if dtype == jnp.float64:
        default = 1e-7
    else:
        default = 1e-5
    return (default if rtol is None else rtol), (default if atol is None else atol)


class _TrustRegion(optx.ClassicalTrustRegion):
    """optimistix's trust region with its step size in the dtype of y.

    The stock one starts from ``jnp.array(1.0)``, which is float64 under
    ``jax_enable_x64`` and promotes the damped float32 system to float64
    (lineax then rejects the mismatched structures).
    """

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda st: st.step_size, state, state.step_size.astype(y.dtype))


class _UnrolledAdjoint(optx.AbstractAdjoint):
    """Reverse mode through the LM iterates, as a bounded loop (nested scans).

    The same derivative as ``optx.RecursiveCheckpointAdjoint`` (both
    differentiate the iterates), but equinox's ``kind="bounded"`` loop lowers
    to ``lax.scan`` with the steps past termination skipped, whose reverse mode
    compiles with ~30% less CPU than the online-checkpointed loop (B=8, N=40,
    3 steps: 37 s vs 51 s lower + compile on a loaded 2-core machine). The
    solve's state is a few dozen scalars, so storing every step costs nothing.
    """

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        del rewrite_fn, tags
        return primal_fn(inputs + (functools.partial(eqxi.while_loop, kind="bounded"),))


# The rounding-floor stop (see _LevenbergMarquardt): the step LM proposes
# next is predicted to lower the loss by less than STALL_FACTOR * eps * loss.
# 16 (3x the ~5 eps rounding noise of the loss) rather than 4: with 4 a few pairs
# still spent up to 5 more steps on the plateau (N = 200, 1 px, float32, start
# 5 deg, 256 pairs: steps max 9 -> 5, p50 4 both) at the same accuracy
# (deviation from a tight float64 solve: median 3.1e-4 -> 3.8e-4 deg, max
# 1.9e-3 -> 2.4e-3 deg, the float32 input-rounding level).
STALL_FACTOR = 16.0
# The robust (IRLS) rounds keep the earlier 4: their fixed point after a fixed
# number of rounds depends on how far each round converges, and the robust modes'
# measured behaviour (docs/notes/issue-4.md) is kept as it was.
STALL_FACTOR_ROBUST = 4.0


class _LevenbergMarquardt(optx.LevenbergMarquardt):
    """optimistix's LM with one more, scale-free stop: the rounding floor.

    optimistix stops when an *accepted* step is small in both y and f (Cauchy).
    Near the minimum of this problem in float32 the loss differences of the
    proposed steps are rounding noise: the trust region rejects them at random,
    shrinks the step by 4x each time and accepts one only by luck, so a pair
    spent most of its steps (median 17, up to 28 from a 5 degree start; N=200,
    1 px) on that plateau. Here the solve also stops when the step LM proposes next is predicted
    (Gauss-Newton model, ``0.5 (|J dy + f|^2 - |f|^2)``) to lower the loss by
    less than ``STALL_FACTOR * eps * loss``: below the rounding noise of the loss
    (measured: successive losses near the minimum differ by ~5 eps * loss), no
    step can then make a measurable decrease, and
    the last accepted iterate is returned. In float64 with quadratic
    convergence the Cauchy test fires first (the step jumps from far above the
    floor to far below it).
    """

    stall_factor: ClassVar[float] = STALL_FACTOR

    def step(self, fn, y, args, options, state, tags):
        # After super().step, y is the last accepted iterate, state.f_info its
        # residual and Jacobian, and state.y_eval the next proposed point.
        y, state, aux = super().step(fn, y, args, options, state, tags)
        f = state.f_info.residual
        dy = state.y_eval - y
        jdy = state.f_info.jac.mv(dy)
        predicted = -jnp.sum(f * jdy) - 0.5 * jnp.sum(jdy * jdy)  # = 0.5 (|f|^2 - |f + J dy|^2)
        loss = 0.5 * jnp.sum(f * f)
        stalled = predicted <= self.stall_factor * jnp.finfo(f.dtype).eps * loss
        return y, eqx.tree_at(lambda st: st.terminate, state, state.terminate | stalled), aux


class _RobustRoundLevenbergMarquardt(_LevenbergMarquardt):
    """The LM of the robust rounds: the rounding-floor stop at ``STALL_FACTOR_ROBUST``."""

    stall_factor: ClassVar[float] = STALL_FACTOR_ROBUST


def _levenberg_marquardt(rtol, atol, robust_round=False):
    solver = (_RobustRoundLevenbergMarquardt if robust_round else _LevenbergMarquardt)(rtol=rtol, atol=atol)
    return eqx.tree_at(lambda sv: sv.search, solver, _TrustRegion())


# Inverse-iteration steps of the epipolar translation origin (see _epipolar_translation).
EPIPOLAR_ITERATIONS = 4


def _epipolar_translation(L, E_start, fallback):
    """Translation direction of the linear (8-point) essential matrix, near ``E_start``.

    The unit ``vec(E)`` minimising ``vec(E)^T A vec(E)`` without the
    constraint ``E = [t]_x R`` is the smallest eigenvector of ``A``; it is
    approached by ``EPIPOLAR_ITERATIONS`` steps of inverse iteration with the
    Cholesky factor ``L`` of ``A + mu I`` from ``E_start`` (the best essential
    matrix at the start rotation; in a degenerate scene, e.g. a pure rotation
    with its 3-dimensional null space, the iteration stays near it). ``t`` is
    the left null vector of that ``E`` (``E^T t = 0``): the largest cross
    product of two of its columns. Falls back to ``fallback`` if the result is
    not finite or ``E`` has rank < 2. Unit (3,), sign arbitrary.
    """
    x = E_start.reshape(9)
    for _ in range(EPIPOLAR_ITERATIONS):
        x = jax.scipy.linalg.cho_solve((L, True), x)
        x = x / jnp.linalg.norm(x)
    # Columns of E = [t]_x R are orthogonal to t (the rows to R^T t).
    Et = x.reshape(3, 3).T
    crosses = jnp.stack([jnp.cross(Et[0], Et[1]), jnp.cross(Et[1], Et[2]), jnp.cross(Et[2], Et[0])])
    norms2 = jnp.sum(crosses * crosses, -1)
    k = jnp.argmax(norms2)
    n2 = norms2[k]
    usable = jnp.isfinite(n2) & (n2 > jnp.finfo(x.dtype).tiny / jnp.finfo(x.dtype).eps)
    t = crosses[k] / jnp.sqrt(jnp.where(usable, n2, jnp.ones_like(n2)))
    return jnp.where(usable, t, fallback)


def _lm_solve(A_normalised, R0, y0, adjoint, max_steps, rtol, atol, plain=False):
    """One LM solve on the compact residuals from chart origin R0. Returns (R, t, ok, steps).

    ``plain``: the plain (not robust) solve. It stops at the rounding floor
    with ``STALL_FACTOR`` (robust rounds: ``STALL_FACTOR_ROBUST``) and, unless
    ``adjoint="unrolled"``, takes the translation origin t0 from the linear
    essential matrix (:func:`_epipolar_translation`); otherwise t0 is the
    smallest eigenvector of ``M(R0)`` (the best t at the start rotation). Why: from a start 10 degrees off, the eigenvector of ``M(R0)`` is often
    far from the truth (median 56, up to 90 degrees; N = 200, 1 px) and LM
    then ends in a local minimum of ``lambda_min(M(R))`` (about 1.5% of such
    solves, with the two smallest eigenvalues nearly equal there), while the
    linear solution's translation does not depend on the start and is close
    to the truth (N = 200, 1 px, three 256-scene sets: median 1.0, max 4.7
    degrees off) and LM needs fewer steps. The robust rounds keep ``M(R0)``
    (they start from the previous round's solution), and so does
    ``adjoint="unrolled"``: a truncated solve there is meant to depend on (and
    pass gradients to) the start, and with the start-independent origin three
    steps converge so far that this dependence nearly vanishes on some pairs.

    The chart set-up (ridge, residual scale, translation origin t0 and its
    basis) does not move a converged solution, so under the implicit adjoint it
    is not differentiated. Under "unrolled" a truncated solve depends on it,
    so there it is differentiated too (t0 through ``eigh``).
    """
    setup = (lambda x: x) if adjoint == "unrolled" else jax.lax.stop_gradient
    # Ridge: adds 2 mu to the cost (|E|_F^2 = 2), keeps Cholesky finite and smooth.
    L = _ridged_cholesky(A_normalised, setup)
    M0 = setup(_moment_from_epipolar(A_normalised, R0))
    t0 = jnp.linalg.eigh(M0)[1][:, 0]
    if plain and adjoint != "unrolled":
        t0 = _epipolar_translation(setup(L), setup(so3.hat(t0) @ R0), t0)
    basis = _tangent_basis(t0)
    # optimistix's LM starts with damping lambda = 1 (step size 1) and only
    # relaxes it by 3.5x per very well predicted step. Scale the residuals so
    # that lambda = 1 is LAMBDA_0 times the mean diagonal of J^T J at the
    # start: the first steps are then close to Gauss-Newton. A constant factor
    # changes neither the minimiser nor the implicit gradient.
    J0 = jax.jacfwd(_residuals)(y0, (L, R0, t0, basis))
    h = setup(jnp.sum(J0 * J0) / 5.0)
    scale = jnp.where(h > 0, 1.0 / jnp.sqrt(LAMBDA_0 * jnp.where(h > 0, h, 1.0)), jnp.ones_like(h))
    L = L * scale
    solver = _levenberg_marquardt(rtol, atol, robust_round=not plain)
    if adjoint == "unrolled":
        adj = _UnrolledAdjoint()
    else:
        adj = optx.ImplicitAdjoint(linear_solver=lx.AutoLinearSolver(well_posed=False))
    sol = optx.least_squares(
        _residuals, solver, y0, args=(L, R0, t0, basis), max_steps=max_steps, throw=False, adjoint=adj
    )
    R, t = _chart(sol.value, R0, t0, basis)
    ok = sol.result == optx.RESULTS.successful
    if adjoint == "unrolled":
        # A fixed number of unrolled steps is a choice, not a failure.
        ok = ok | (sol.result == optx.RESULTS.nonlinear_max_steps_reached)
    return R, t, ok, sol.stats["num_steps"].astype(jnp.int32)


def _solve_pair(fa, fb, w, R_init, *, adjoint, max_steps, robust, rtol, atol, min_matches, max_ratio):
    dtype = fa.dtype
    fa, fb, w, valid = _sanitize(fa, fb, w)
    R0, start_finite = _sanitize_start(R_init)
    num_valid = jnp.sum(valid).astype(jnp.int32)
    y0 = jnp.zeros(5, dtype)

    # A pair without matches gets a stand-in moment with distinct eigenvalues,
    # so that no derivative (eigh, Cholesky) meets a degenerate matrix.
    stand_in = jnp.diag(jnp.arange(1.0, 10.0, dtype=dtype)) / 45.0

    def normalise(A, weights):
        total = jnp.sum(weights)
        A = A / jnp.maximum(jax.lax.stop_gradient(total), jnp.asarray(1e-30, dtype))
        return jnp.where(total > 0, A, stand_in)

    def normalised_moment(weights):
        return normalise(epipolar_moment(fa, fb, weights), weights)

    if robust is None:
        # A is built once (O(81 N)) and reused for the outputs below.
        A_final = epipolar_moment(fa, fb, w)
        R, t, ok, steps = _lm_solve(
            normalise(A_final, w), R0, y0, adjoint, max_steps, rtol, atol, plain=True
        )
        w_final = w
    else:
        # Round 0 solves on the consensus inliers (all matches without a
        # consensus), rounds 1..K reweight. A scan keeps one copy of the LM
        # solve in the program (compile time grows with copies).
        if robust.hypotheses > 0:
            # Consensus first (inliers and a rotation, independent of the
            # start), then reweighting on the Sampson error (see _robust).
            found = _robust.consensus(
                fa, fb, valid, num_hypotheses=robust.hypotheses, threshold=robust.threshold,
                refinements=robust.refinements, starts=robust.starts,
            )
            first = found.inliers.astype(dtype) * found.normalisation
            R0 = jnp.where(jnp.sum(found.inliers) >= SAMPLE_MIN, found.rotation, R0)
            # The biweight's c is the consensus threshold unless a scale is given.
            biweight_scale = robust.threshold / _KERNEL_CONSTANT["biweight"]

            def factors_fn(R_prev, t_prev):
                r, d = _robust.sampson_parts(fa, fb, R_prev, t_prev)
                normalisation = _robust.sampson_normalisation(d, valid)
                sampson_error = jnp.abs(r) * jnp.sqrt(normalisation)
                factors = _robust_factors(sampson_error, valid, robust, default_scale=biweight_scale)
                return jax.lax.stop_gradient(factors * normalisation)
        else:
            first = jnp.ones_like(w)

            def factors_fn(R_prev, t_prev):
                return _robust_factors(_match_residuals(fa, fb, R_prev, t_prev), valid, robust)

        def round_(carry, k):
            R_prev, t_prev, _, steps_prev, _ = carry
            factors = factors_fn(R_prev, t_prev)
            factors = jnp.where(k == 0, first, factors)
            w_k = w * factors
            R_k, t_k, ok_k, steps_k = _lm_solve(normalised_moment(w_k), R_prev, y0, adjoint, max_steps, rtol, atol)
            return (R_k, t_k, ok_k, steps_prev + steps_k, w_k), None

        t_start = jnp.zeros(3, dtype).at[2].set(1.0)
        init = (R0, t_start, jnp.asarray(False), jnp.zeros((), jnp.int32), w)
        (R, t, ok, steps, w_final), _ = jax.lax.scan(round_, init, jnp.arange(robust.iterations + 1))
        A_final = epipolar_moment(fa, fb, w_final)

    # Outputs at the solution (with the final weights, unnormalised A_final).
    evals = jnp.linalg.eigvalsh(jax.lax.stop_gradient(_moment_from_epipolar(A_final, R)))
    lam_min = t @ _moment_from_epipolar(A_final, R) @ t  # = evals[0] at the optimum, differentiable
    lam_mid = evals[1]
    ratio = jnp.where(lam_mid > 0, evals[0] / jnp.where(lam_mid > 0, lam_mid, 1.0), jnp.ones_like(lam_mid))

    # Cheirality: majority (weighted) vote over all matches on the sign of both depths.
    # With n = f_a x R f_b the depths' signs are those of (t x R f_b) . n and
    # -(f_a x t) . n; for unit bearings (Lagrange's identity) these are
    # t.f_a - c t.R f_b and c t.f_a - t.R f_b with c = f_a . R f_b: three dot
    # products per match instead of three cross products.
    Rs, ts = jax.lax.stop_gradient(R), jax.lax.stop_gradient(t)
    cos_ab = jnp.einsum("ni,ij,nj->n", fa, Rs, fb)
    t_fa = fa @ ts
    t_rfb = fb @ (Rs.T @ ts)
    depth_a = t_fa - cos_ab * t_rfb
    depth_b = cos_ab * t_fa - t_rfb
    vote = jnp.sum(w_final * (jnp.sign(depth_a) + jnp.sign(depth_b)))
    t = jnp.where(vote < 0, -t, t)

    finite = jnp.all(jnp.isfinite(R)) & jnp.all(jnp.isfinite(t)) & jnp.isfinite(lam_min) & jnp.isfinite(ratio)
    rotation_valid = ok & finite & start_finite & (num_valid >= min_matches)
    translation_valid = rotation_valid & (ratio < max_ratio) & (lam_mid > 0)

    # Failed solves: finite values, no gradient (a zero-weighted loss must not see NaN).
    eye = jnp.eye(3, dtype=dtype)
    R = jnp.where(finite, R, eye)
    t = jnp.where(finite, t, jnp.zeros_like(t).at[2].set(1.0))
    R = jnp.where(rotation_valid, R, jax.lax.stop_gradient(R))
    t = jnp.where(translation_valid, t, jax.lax.stop_gradient(t))
    lam_min = jnp.where(jnp.isfinite(lam_min), lam_min, jnp.zeros_like(lam_min))
    lam_min = jnp.where(rotation_valid, lam_min, jax.lax.stop_gradient(lam_min))
    ratio = jnp.where(jnp.isfinite(ratio), ratio, jnp.ones_like(ratio))
    return F2FResult(
        rotation=R,
        log_rotation=so3.log(R),
        translation=t,
        min_eigenvalue=lam_min,
        eigenvalue_ratio=jax.lax.stop_gradient(ratio),
        num_steps=steps.astype(jnp.int32),
        success=translation_valid,
        rotation_valid=rotation_valid,
        translation_valid=translation_valid,
        num_valid=num_valid,
    )


def _float_dtype(*arrays):
    dt = jnp.result_type(*arrays)
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.float32


def solve_f2f(
    bearings_a,
    bearings_b,
    R_init,
    weights=None,
    *,
    adjoint: str = "implicit",
    max_steps: int = 50,
    robust=None,
    rtol: float | None = None,
    atol: float | None = None,
    min_matches: int = 8,
    max_eigenvalue_ratio: float = 0.05,
) -> F2FResult:
    """Relative rotation (and translation direction) from matched bearings, batched.

    Minimises Kneip and Lynen's ``lambda_min(M(R))`` with Levenberg-Marquardt
    (optimistix) on the compact residuals of the module docstring, in a chart
    around ``R_init``. jit, vmap and grad clean; nothing raises inside a batch
    (bad pairs come back with ``success=False`` and finite values).

    Args:
      bearings_a: (B, N, 3) bearings in frame a (unit or not: they are
        normalised), padded to N per pair.
      bearings_b: (B, N, 3) the matching bearings in frame b.
      R_init: (B, 3, 3) start rotation ``R_a_b`` (pose network, identity or the
        previous pair's result: see the start helpers). A matrix that is not a
        rotation is re-orthonormalised (``so3.project_to_so3``; a warning when
        the input is concrete, silently inside a caller's jit); a non-finite one gives ``rotation_valid=False``.
      weights: (B, N) match weights >= 0 (0 for padding; e.g.
        :func:`weights_from_confidence`); None = all ones. Matches with
        non-finite or zero-length bearings get weight 0.
      adjoint: ``"implicit"`` (implicit function theorem at the solution,
        ``optx.ImplicitAdjoint`` with a least-squares linear solve, so a singular
        Hessian (pure rotation) stays finite; gradients w.r.t. ``R_init`` are zero
        by design), ``"unrolled"`` (reverse mode through the at most ``max_steps``
        iterations, as ``optx.RecursiveCheckpointAdjoint`` but lowered to a bounded scan: gradients also reach ``R_init``) or
        ``"stop"`` (no gradient).
      max_steps: LM step limit per solve (per robust round); a solve that
        reaches it is not ``rotation_valid``, except under ``"unrolled"``,
        where a fixed number of steps is a deliberate truncation.
      robust: None (plain least squares, the paper), ``"huber"``,
        ``"cauchy"``, ``"biweight"`` (IRLS from the plain solution),
        ``"consensus"`` (8-point consensus, then biweight IRLS on the Sampson
        error: the mode for outliers) or a :class:`Robust`.
      rtol, atol: LM tolerances; default 1e-5 in float32, 1e-9 in float64.
      min_matches: matches with weight > 0 needed for a valid solve.
      max_eigenvalue_ratio: ``translation_valid`` needs the ratio of the two
        smallest eigenvalues of ``M`` below this.

    Returns:
      :class:`F2FResult`, dtype of the bearings (float32 stays float32).

    Gradients: padding (weight 0) and invalid matches get exactly zero
    gradient; pairs that are not valid get zero gradient through all outputs
    (``stop_gradient``), never NaN. The robust weight factors are constants
    for differentiation (see :class:`Robust`). The chart's translation origin
    (see the module docstring) is not differentiated, except under ``"unrolled"``.
    """
    name = "f2f.solve_f2f"
    if adjoint not in ADJOINTS:
        raise ValueError(f"{name}: argument 'adjoint' must be one of {ADJOINTS}, got {adjoint!r}")
    if not (isinstance(max_steps, (int, np.integer)) and max_steps >= 1):
        raise ValueError(f"{name}: argument 'max_steps' must be an integer >= 1, got {max_steps!r}")
    if not (isinstance(min_matches, (int, np.integer)) and min_matches >= 1):
        raise ValueError(f"{name}: argument 'min_matches' must be an integer >= 1, got {min_matches!r}")
    robust = _as_robust(robust)
    check_trailing(name, "bearings_a", bearings_a, (-1, 3), batch="B")
    check_trailing(name, "bearings_b", bearings_b, (-1, 3), batch="B")
    check_trailing(name, "R_init", R_init, (3, 3), batch="B")
    B, N = bearings_a.shape[:2]
    if tuple(bearings_b.shape) != (B, N, 3):
        raise ValueError(f"{name}: argument 'bearings_b' must have shape ({B}, {N}, 3) like 'bearings_a', got {tuple(bearings_b.shape)}")
    if R_init.shape[0] != B:
        raise ValueError(f"{name}: argument 'R_init' must have shape ({B}, 3, 3), got {tuple(R_init.shape)}")
    if weights is not None:
        check_trailing(name, "weights", weights, (-1,), batch="B")
        if tuple(weights.shape) != (B, N):
            raise ValueError(f"{name}: argument 'weights' must have shape ({B}, {N}), got {tuple(weights.shape)}")
    dtype = _float_dtype(bearings_a, bearings_b)
    fa = jnp.asarray(bearings_a).astype(dtype)
    fb = jnp.asarray(bearings_b).astype(dtype)
    R0 = jnp.asarray(R_init).astype(dtype)
    w = jnp.ones((B, N), dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    if is_concrete(R_init):
        R_np = np.asarray(R_init, np.float64)
        ortho = np.max(np.abs(np.swapaxes(R_np, -1, -2) @ R_np - np.eye(3)), axis=(-2, -1))
        bad = np.isfinite(ortho) & ((ortho > 1e-4) | (np.linalg.det(R_np) <= 0))
        if np.any(bad):
            warnings.warn(
                f"{name}: 'R_init' holds {int(bad.sum())} matrices that are not rotations; "
                "they are re-orthonormalised (nearest rotation)",
                stacklevel=2,
            )
    rtol, atol = _tolerances(dtype, rtol, atol)
    return _solve_batch(
        fa, fb, w, R0, adjoint=adjoint, max_steps=int(max_steps), robust=robust, rtol=float(rtol), atol=float(atol),
        min_matches=int(min_matches), max_ratio=float(max_eigenvalue_ratio),
    )


@functools.partial(jax.jit, static_argnames=("adjoint", "max_steps", "robust", "rtol", "atol", "min_matches", "max_ratio"))
def _solve_batch(fa, fb, w, R0, *, adjoint, max_steps, robust, rtol, atol, min_matches, max_ratio):
    # Jitted here so that eager callers (odometry, benchmarks) get one compiled
    # program per configuration; inside a caller's jit it is simply inlined.
    if adjoint == "stop":
        fa, fb, w, R0 = (jax.lax.stop_gradient(x) for x in (fa, fb, w, R0))

    def one(fa_, fb_, w_, R_):
        return _solve_pair(
            fa_, fb_, w_, R_, adjoint=adjoint, max_steps=max_steps, robust=robust, rtol=rtol, atol=atol,
            min_matches=min_matches, max_ratio=max_ratio,
        )

    return jax.vmap(one)(fa, fb, w, R0)


# ----------------------------------------------------------------------------
# Starts.


def identity_start(batch_size: int, dtype=jnp.float32):
    """(B, 3, 3) identity rotations: the "no prior" start."""
    return jnp.broadcast_to(jnp.eye(3, dtype=dtype), (int(batch_size), 3, 3))


def rotation_start(rotation_or_vector):
    """Start rotations from the pose network (or any given rotation).

    Accepts (B, 3, 3) rotation matrices, (B, 3) rotation vectors, or (B, 6)
    pose vectors ``[t, omega]`` (the pose network's output, docs/INTERFACES.md)
    -> (B, 3, 3).
    """
    x = jnp.asarray(rotation_or_vector)
    if x.ndim == 3 and x.shape[1:] == (3, 3):
        return x
    if x.ndim == 2 and x.shape[1] == 3:
        return so3.exp(x)
    if x.ndim == 2 and x.shape[1] == 6:
        return so3.exp(x[:, 3:])
    raise ValueError(
        f"f2f.rotation_start: argument 'rotation_or_vector' must have shape (B, 3, 3), (B, 3) or (B, 6), got {tuple(x.shape)}"
    )


def constant_motion_start(previous_rotation, previous_valid=None, fallback=None):
    """Constant-motion start: the previous pair's rotation where it was valid.

    previous_rotation: (B, 3, 3) (e.g. ``F2FResult.rotation`` of the pair
    before); previous_valid: (B,) bool or None (all valid); fallback: (B, 3, 3)
    used where the previous one is not valid (default identity) -> (B, 3, 3).
    """
    prev = jnp.asarray(previous_rotation)
    check_trailing("f2f.constant_motion_start", "previous_rotation", prev, (3, 3), batch="B")
    if fallback is None:
        fallback = identity_start(prev.shape[0], prev.dtype)
    if previous_valid is None:
        return prev
    return jnp.where(jnp.asarray(previous_valid)[:, None, None], prev, jnp.asarray(fallback, prev.dtype))
