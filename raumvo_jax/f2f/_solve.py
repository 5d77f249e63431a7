"""F2F: Kneip and Lynen's eigenvalue rotation as a batched, differentiable LM solve.

:func:`solve_f2f` is the entry point from bearings; it checks and cleans the
inputs (``_inputs``), solves each pair (``_solver``: one LM solve on the cost and
chart of ``_cost``; or ``_robust``: consensus and IRLS rounds of such solves) and
computes the outputs and flags (``_result``), vmapped over the batch and jitted
once per configuration.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jaxtyping import ArrayLike, Float

from raumvo_jax.f2f import _cost, _inputs, _result, _robust, _solver
from raumvo_jax.f2f._result import F2FResult

__all__ = ["solve_f2f"]


def _solve_pair(fa, fb, w, R_init, *, adjoint, max_steps, robust, rtol, atol, min_matches, max_ratio):
    """One pair: (N, 3), (N, 3), (N,), (3, 3) -> :class:`F2FResult` fields without the batch axis."""
    dtype = fa.dtype
    fa, fb, w, valid = _inputs.sanitize(fa, fb, w)
    R0, start_finite = _inputs.sanitize_start(R_init)
    num_valid = jnp.sum(valid).astype(jnp.int32)
    if robust is None:
        # A is built once (O(81 N)) and reused for the outputs.
        A_final = _cost.epipolar_moment(fa, fb, w)
        R, t, ok, steps = _solver.lm_solve(
            _cost.normalised_moment(A_final, w), R0, jnp.zeros(5, dtype), adjoint, max_steps, rtol, atol, plain=True
        )
        w_final = w
    else:
        R, t, ok, steps, w_final = _robust.robust_rounds(
            fa, fb, w, valid, R0, robust, adjoint=adjoint, max_steps=max_steps, rtol=rtol, atol=atol
        )
        A_final = _cost.epipolar_moment(fa, fb, w_final)
    return _result.pair_result(
        fa, fb, A_final, w_final, R, t, ok, steps, num_valid=num_valid, start_finite=start_finite,
        min_matches=min_matches, max_ratio=max_ratio,
    )


def solve_f2f(
    bearings_a: Float[ArrayLike, "B N 3"],
    bearings_b: Float[ArrayLike, "B N 3"],
    R_init: Float[ArrayLike, "B 3 3"],
    weights: Float[ArrayLike, "B N"] | None = None,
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
    (optimistix) on the compact residuals of ``raumvo_jax.f2f._cost``, in a chart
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
      rtol, atol: LM tolerances (optimistix's Cauchy test on the last accepted step);
        default 1e-5 in float32, 1e-7 in float64. The solve also ends at the rounding
        floor (``raumvo_jax.f2f._solver.RoundingFloorDescent``), so in float64 a tighter
        tolerance rarely changes the result (docs/notes/issue-21-f2f.md).
      min_matches: matches with weight > 0 needed for a valid solve.
      max_eigenvalue_ratio: ``translation_valid`` needs the ratio of the two
        smallest eigenvalues of ``M`` below this.

    Returns:
      :class:`F2FResult`, dtype of the bearings (float32 stays float32).

    Gradients: padding (weight 0) and invalid matches get exactly zero
    gradient; pairs that are not valid get zero gradient through all outputs
    (``stop_gradient``), never NaN. The robust weight factors are constants
    for differentiation (see :class:`Robust`). The chart's translation origin
    (``raumvo_jax.f2f._solver.lm_solve``) is not differentiated, except under ``"unrolled"``.
    """
    name = "f2f.solve_f2f"
    _inputs.check_arguments(name, bearings_a, bearings_b, R_init, weights, adjoint=adjoint, adjoints=_solver.ADJOINTS,
                            max_steps=max_steps, min_matches=min_matches)
    robust = _robust.as_robust(robust)
    B, N = bearings_a.shape[:2]
    dtype = _inputs.float_dtype(bearings_a, bearings_b)
    fa = jnp.asarray(bearings_a).astype(dtype)
    fb = jnp.asarray(bearings_b).astype(dtype)
    R0 = jnp.asarray(R_init).astype(dtype)
    w = jnp.ones((B, N), dtype) if weights is None else jnp.asarray(weights).astype(dtype)
    _inputs.warn_not_rotations(name, R_init, stacklevel=2)
    rtol, atol = _solver.tolerances(dtype, rtol, atol)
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


