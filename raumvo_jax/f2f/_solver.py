"""F2F's solver: Levenberg-Marquardt (optimistix) on the compact residuals, with its adjoints.

One LM solve (:func:`lm_solve`) minimises ``|L^T vec([t]_x R)|^2`` (see
``raumvo_jax.f2f._cost``) in the 5-dimensional chart around ``(R0, t0)``.
The solver is built the way optimistix documents for new solvers: a subclass of
``optx.AbstractGaussNewton`` that picks a search and a descent. Its pieces, each a
small class here on optimistix's public API only:

- :class:`LevenbergMarquardt`: the solver (optimistix's LM with the two pieces
  below); its ``terminate`` ends the solve at the rounding floor;
- :class:`RoundingFloorDescent`: optimistix's damped Newton step, and the
  rounding-floor test on the step it proposes (threshold ``stall_factor``);
- :class:`TrustRegion`: the trust region's state in the dtype of ``y``;
- :class:`UnrolledAdjoint`: reverse mode through the iterates as a bounded loop
  (:func:`bounded_while_loop`, ``lax.scan``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import optimistix as optx
from jaxtyping import Array, Bool, Float, Int

from raumvo_jax.f2f import _cost
from raumvo_jax.geometry import so3

ADJOINTS = ("implicit", "unrolled", "stop")
# Initial LM damping relative to the mean diagonal of J^T J (see lm_solve).
LAMBDA_0 = 1e-4
# The rounding-floor stop (see RoundingFloorDescent): the step LM proposes next is
# predicted to lower the loss by less than stall_factor * eps * loss. The plain
# solve uses 16, about 3x the rounding noise of the loss (successive losses near
# the minimum differ by ~5 eps * loss); the robust (IRLS) rounds keep 4, the value
# their measured behaviour rests on (their fixed point after a fixed number of
# rounds depends on how far each round converges). docs/notes/issue-4.md.
STALL_FACTOR = 16.0
STALL_FACTOR_ROBUST = 4.0
# How the descent tells the solver that the rounding floor is reached: a step's
# result is the one channel optimistix gives a descent, and its loop stops on any
# result but ``successful``. The code is one the damped Newton step never returns
# (its results are lineax's linear-solve codes; this one is optimistix's own), and
# LevenbergMarquardt.terminate turns it back into a successful stop.
AT_ROUNDING_FLOOR = optx.RESULTS.nonlinear_divergence


def tolerances(dtype, rtol, atol):
    """LM's (rtol, atol): the given values, else 1e-7 in float64 and 1e-5 in float32."""
    default = 1e-7 if dtype == jnp.float64 else 1e-5
    return (default if rtol is None else rtol), (default if atol is None else atol)


class TrustRegion(optx.ClassicalTrustRegion):
    """optimistix's trust region with its state (the step size) in the dtype of y.

    The stock one starts from ``jnp.array(1.0)``, which is float64 under
    ``jax_enable_x64`` and promotes the damped float32 system to float64
    (lineax then rejects the mismatched structures). Every floating leaf of the
    state is cast, so no field of it is named here.
    """

    def init(self, y, f_info_struct):
        state = super().init(y, f_info_struct)
        return jax.tree_util.tree_map(lambda x: x.astype(y.dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x, state)


class _FloorState(eqx.Module):
    """RoundingFloorDescent's state: the damped Newton descent's own (opaque here) and
    the last accepted iterate ``y`` with its residuals and Jacobian ``f_info``."""

    damped: Any
    y: Float[Array, " 5"]
    f_info: optx.FunctionInfo.ResidualJac


class RoundingFloorDescent(optx.AbstractDescent):
    """optimistix's damped Newton (LM) step, and one more, scale-free stop: the rounding floor.

    optimistix stops when an *accepted* step is small in both y and f (Cauchy).
    Near the minimum of this problem in float32 the loss differences of the
    proposed steps are rounding noise: the trust region rejects them at random,
    shrinks the step by 4x each time and accepts one only by luck, so a solve
    can spend most of its steps on that plateau. Here the solve also stops when
    the step proposed next (``dy = (y + step) - y``, the move the solver will
    make) is predicted by the Gauss-Newton model ``0.5 (|f|^2 - |J dy + f|^2)``
    to lower the loss by less than ``stall_factor * eps * loss``: below the
    rounding noise of the loss no step can make a measurable decrease, and the
    last accepted iterate is returned. In float64 with quadratic convergence the
    Cauchy test fires first (the step jumps from far above the floor to far
    below it). The stop is reported as the step's result
    (:data:`AT_ROUNDING_FLOOR`), which :class:`LevenbergMarquardt` turns into
    a successful end; a failed linear solve keeps its own result.

    stall_factor: the threshold in units of ``eps * loss`` (dimensionless).
    """

    stall_factor: float
    damped: optx.DampedNewtonDescent = optx.DampedNewtonDescent(linear_solver=lx.QR())

    def init(self, y, f_info_struct):
        def zeros(x):
            return jnp.zeros(x.shape, x.dtype) if isinstance(x, jax.ShapeDtypeStruct) else x

        return _FloorState(self.damped.init(y, f_info_struct), y, jax.tree_util.tree_map(zeros, f_info_struct))

    def query(self, y, f_info, state):
        return _FloorState(self.damped.query(y, f_info, state.damped), y, f_info)

    def step(self, step_size, state):
        y_diff, result = self.damped.step(step_size, state.damped)
        f = state.f_info.residual
        jdy = state.f_info.jac.mv((state.y + y_diff) - state.y)
        predicted = -jnp.sum(f * jdy) - 0.5 * jnp.sum(jdy * jdy)  # = 0.5 (|f|^2 - |f + J dy|^2)
        loss = 0.5 * jnp.sum(f * f)
        floor = (predicted <= self.stall_factor * jnp.finfo(f.dtype).eps * loss) & (result == optx.RESULTS.successful)
        return y_diff, optx.RESULTS.where(floor, AT_ROUNDING_FLOOR, result)


def _quiet(**values):
    del values


class LevenbergMarquardt(optx.AbstractGaussNewton):
    """optimistix's Levenberg-Marquardt (damped Newton steps in a classical trust
    region, QR linear solves, max-norm Cauchy test) with :class:`RoundingFloorDescent`
    and :class:`TrustRegion`; it also ends, successfully, at the rounding floor.

    rtol, atol: the Cauchy test's tolerances; stall_factor: the rounding floor's
    threshold (see :class:`RoundingFloorDescent`).
    """

    rtol: float
    atol: float
    norm: Callable
    descent: RoundingFloorDescent
    search: TrustRegion
    verbose: Callable[..., None]

    def __init__(self, rtol: float, atol: float, stall_factor: float = STALL_FACTOR):
        self.rtol = rtol
        self.atol = atol
        self.norm = optx.max_norm
        self.descent = RoundingFloorDescent(stall_factor)
        self.search = TrustRegion()
        self.verbose = _quiet

    def terminate(self, fn, y, args, options, state, tags):
        terminate, result = super().terminate(fn, y, args, options, state, tags)
        floor = result == AT_ROUNDING_FLOOR
        return terminate | floor, optx.RESULTS.where(floor, optx.RESULTS.successful, result)


@jax.custom_batching.custom_vmap
def _any_in_batch(flag):
    """``flag`` itself; under vmap: whether it is True for any member of the batch (unbatched)."""
    return flag


@_any_in_batch.def_vmap
def _any_in_batch_vmap(axis_size, in_batched, flag):
    del axis_size
    return (_any_in_batch(jnp.any(flag, axis=0)) if in_batched[0] else flag), False


def bounded_while_loop(cond_fun, body_fun, init_val, *, max_steps: int):
    """``lax.while_loop`` of at most ``max_steps`` steps as a ``lax.scan``: reverse-mode differentiable.

    Each scan step runs ``body_fun`` under ``lax.cond``. Under vmap every member
    keeps its carry once its own ``cond_fun`` is False, and the step is skipped
    (the cond stays a cond) once that holds for the whole batch, so a batch
    that converges in 5 of 20 steps pays for about 5 (forward and reverse).
    """

    def guarded_step(carry, _):
        running = cond_fun(carry)

        def advance(c):
            return jax.tree_util.tree_map(lambda new, old: jnp.where(running, new, old), body_fun(c), c)

        return jax.lax.cond(_any_in_batch(running), advance, lambda c: c, carry), None

    return jax.lax.scan(guarded_step, init_val, length=max_steps)[0]


class UnrolledAdjoint(optx.AbstractAdjoint):
    """Reverse mode through the LM iterates, as a bounded loop (:func:`bounded_while_loop`).

    The same derivative as ``optx.RecursiveCheckpointAdjoint`` (both
    differentiate the iterates), but the scan stores every step instead of
    recomputing from checkpoints, and its reverse mode compiles faster
    (docs/notes/issue-14-f2f.md). The solve's state is a few dozen scalars, so
    storing every step costs little. optimistix hands an adjoint the solve as
    ``primal_fn(inputs + (while_loop,))``, as its own adjoints do.
    """

    def apply(self, primal_fn, rewrite_fn, inputs, tags):
        del rewrite_fn, tags
        return primal_fn(inputs + (bounded_while_loop,))


def lm_solve(
    A_normalised: Float[Array, "9 9"], R0: Float[Array, "3 3"], y0: Float[Array, " 5"], adjoint: str, max_steps: int,
    rtol: float, atol: float, plain: bool = False,
) -> tuple[Float[Array, "3 3"], Float[Array, " 3"], Bool[Array, ""], Int[Array, ""]]:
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
