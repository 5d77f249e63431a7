"""F2F's solver: Levenberg-Marquardt (optimistix) on the compact residuals, with its adjoints.

One LM solve (:func:`lm_solve`) minimises ``|L^T vec([t]_x R)|^2`` (see
``raumvo_jax.f2f._cost``) in the 5-dimensional chart around ``(R0, t0)``.
optimistix's solver is used with three changes, each a small class here:

- :class:`LevenbergMarquardt`: one more, scale-free stop (the rounding floor),
  its threshold ``stall_factor`` a field;
- :class:`TrustRegion`: the trust region's step size in the dtype of ``y``;
- :class:`UnrolledAdjoint`: reverse mode through the iterates as a bounded loop.

The first and second read and write fields of optimistix's private solver
state (``y_eval``, ``f_info.residual``, ``f_info.jac``, ``terminate``,
``step_size``); tests/test_f2f.py::test_optimistix_private_fields checks that
they still exist, and pyproject.toml pins optimistix and equinox to the tested
range.
"""

from __future__ import annotations

import functools

import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx

from raumvo_jax.f2f import _cost
from raumvo_jax.geometry import so3

ADJOINTS = ("implicit", "unrolled", "stop")
# Initial LM damping relative to the mean diagonal of J^T J (see lm_solve).
LAMBDA_0 = 1e-4
# The rounding-floor stop (see LevenbergMarquardt): the step LM proposes next is
# predicted to lower the loss by less than stall_factor * eps * loss. The plain
# solve uses 16, about 3x the rounding noise of the loss (successive losses near
# the minimum differ by ~5 eps * loss); the robust (IRLS) rounds keep 4, the value
# their measured behaviour rests on (their fixed point after a fixed number of
# rounds depends on how far each round converges). docs/notes/issue-4.md.
STALL_FACTOR = 16.0
STALL_FACTOR_ROBUST = 4.0


def tolerances(dtype, rtol, atol):
    """LM's (rtol, atol): the given values, else 1e-7 in float64 and 1e-5 in float32."""
    default = 1e-7 if dtype == jnp.float64 else 1e-5
    return (default if rtol is None else rtol), (default if atol is None else atol)


class TrustRegion(optx.ClassicalTrustRegion):
    """optimistix's trust region with its step size in the dtype of y.

    The stock one starts from ``jnp.array(1.0)``, which is float64 under
    ``jax_enable_x64`` and promotes the damped float32 system to float64
    (lineax then rejects the mismatched structures).
    """

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return eqx.tree_at(lambda st: st.step_size, state, state.step_size.astype(y.dtype))


class UnrolledAdjoint(optx.AbstractAdjoint):
    """Reverse mode through the LM iterates, as a bounded loop (nested scans).

    The same derivative as ``optx.RecursiveCheckpointAdjoint`` (both
    differentiate the iterates), but equinox's ``kind="bounded"`` loop lowers
    to ``lax.scan`` with the steps past termination skipped, whose reverse mode
    compiles faster than the online-checkpointed loop (docs/notes/issue-14-f2f.md).
    The solve's state is a few dozen scalars, so storing every step costs little.
    """

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        del rewrite_fn, tags
        return primal_fn(inputs + (functools.partial(eqxi.while_loop, kind="bounded"),))


class LevenbergMarquardt(optx.LevenbergMarquardt):
    """optimistix's LM (with :class:`TrustRegion`) and one more, scale-free stop: the rounding floor.

    optimistix stops when an *accepted* step is small in both y and f (Cauchy).
    Near the minimum of this problem in float32 the loss differences of the
    proposed steps are rounding noise: the trust region rejects them at random,
    shrinks the step by 4x each time and accepts one only by luck, so a solve
    can spend most of its steps on that plateau. Here the solve also stops when
    the step LM proposes next is predicted (Gauss-Newton model,
    ``0.5 (|f|^2 - |J dy + f|^2)``) to lower the loss by less than
    ``stall_factor * eps * loss``: below the rounding noise of the loss no step
    can make a measurable decrease, and the last accepted iterate is returned.
    In float64 with quadratic convergence the Cauchy test fires first (the step
    jumps from far above the floor to far below it).

    stall_factor: the threshold in units of ``eps * loss`` (dimensionless);
    a field, as optimistix's ``rtol`` and ``atol``.
    """

    stall_factor: float

    def __init__(self, rtol: float, atol: float, stall_factor: float = STALL_FACTOR):
        super().__init__(rtol=rtol, atol=atol)
        self.search = TrustRegion()
        self.stall_factor = stall_factor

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


def lm_solve(A_normalised, R0, y0, adjoint, max_steps, rtol, atol, plain=False):
    """One LM solve on the compact residuals from chart origin R0 -> (R (3, 3), t (3,), ok, steps).

    A_normalised: (9, 9) epipolar moment divided by the total weight; R0: (3, 3)
    rotation; y0: (5,) zeros (the chart's origin); adjoint: one of ``ADJOINTS``;
    ok: () bool, the solve converged (under ``"unrolled"`` also: it ran
    ``max_steps``); steps: () int32 LM steps.

    ``plain``: the plain (not robust) solve. It stops at the rounding floor
    with ``STALL_FACTOR`` (robust rounds: ``STALL_FACTOR_ROBUST``) and, unless
    ``adjoint="unrolled"``, takes the translation origin t0 from the linear
    essential matrix (:func:`raumvo_jax.f2f._cost.epipolar_translation`);
    otherwise t0 is the smallest eigenvector of ``M(R0)`` (the best t at the
    start rotation). Why: from a start several degrees off, the eigenvector of
    ``M(R0)`` can be far from the truth and LM then ends in a local minimum of
    ``lambda_min(M(R))`` on some pairs (the two smallest eigenvalues nearly
    equal there), while the linear solution's translation does not depend on
    the start and is close to the truth, and LM needs fewer steps
    (docs/notes/issue-4.md). The robust rounds keep ``M(R0)`` (they start from
    the previous round's solution), and so does ``adjoint="unrolled"``: a
    truncated solve there is meant to depend on (and pass gradients to) the
    start, and with the start-independent origin a few steps converge so far
    that this dependence nearly vanishes on some pairs.

    The chart set-up (ridge, residual scale, translation origin t0 and its
    basis) does not move a converged solution, so under the implicit adjoint it
    is not differentiated. Under "unrolled" a truncated solve depends on it,
    so there it is differentiated too (t0 through ``eigh``).
    """
    setup = (lambda x: x) if adjoint == "unrolled" else jax.lax.stop_gradient
    # Ridge: adds 2 mu to the cost (|E|_F^2 = 2), keeps Cholesky finite and smooth.
    L = _cost.ridged_cholesky(A_normalised, setup)
    M0 = setup(_cost.moment_from_epipolar(A_normalised, R0))
    t0 = jnp.linalg.eigh(M0)[1][:, 0]
    if plain and adjoint != "unrolled":
        t0 = _cost.epipolar_translation(setup(L), setup(so3.hat(t0) @ R0), t0)
    basis = _cost.tangent_basis(t0)
    # optimistix's LM starts with damping lambda = 1 (step size 1) and only
    # relaxes it by 3.5x per very well predicted step. Scale the residuals so
    # that lambda = 1 is LAMBDA_0 times the mean diagonal of J^T J at the
    # start: the first steps are then close to Gauss-Newton. A constant factor
    # changes neither the minimiser nor the implicit gradient.
    J0 = jax.jacfwd(_cost.residuals)(y0, (L, R0, t0, basis))
    h = setup(jnp.sum(J0 * J0) / 5.0)
    scale = jnp.where(h > 0, 1.0 / jnp.sqrt(LAMBDA_0 * jnp.where(h > 0, h, 1.0)), jnp.ones_like(h))
    L = L * scale
    solver = LevenbergMarquardt(rtol, atol, stall_factor=STALL_FACTOR if plain else STALL_FACTOR_ROBUST)
    if adjoint == "unrolled":
        adj = UnrolledAdjoint()
    else:
        adj = optx.ImplicitAdjoint(linear_solver=lx.AutoLinearSolver(well_posed=False))
    sol = optx.least_squares(
        _cost.residuals, solver, y0, args=(L, R0, t0, basis), max_steps=max_steps, throw=False, adjoint=adj
    )
    R, t = _cost.chart(sol.value, R0, t0, basis)
    ok = sol.result == optx.RESULTS.successful
    if adjoint == "unrolled":
        # A fixed number of unrolled steps is a choice, not a failure.
        ok = ok | (sol.result == optx.RESULTS.nonlinear_max_steps_reached)
    return R, t, ok, sol.stats["num_steps"].astype(jnp.int32)
