"""The one entry point from pixel matches to :class:`F2FResult`, shared by training and odometry."""

from __future__ import annotations

import jax
from jaxtyping import ArrayLike, Float

from raumvo_jax.f2f._bearings import bearings_from_matches
from raumvo_jax.f2f._result import F2FResult
from raumvo_jax.f2f._robust import KERNELS
from raumvo_jax.f2f._solve import solve_f2f

__all__ = ["ROBUST_MODES", "check_robust", "solve_matches"]

ROBUST_MODES = (*KERNELS, "consensus")  # the names `robust` takes besides None (and a Robust object)


def check_robust(robust) -> None:
    """Raise ``ValueError`` unless ``robust`` is None or one of :data:`ROBUST_MODES`."""
    if robust is not None and robust not in ROBUST_MODES:
        raise ValueError(f"F2F robust mode must be None or one of {ROBUST_MODES}, got {robust!r}")


def solve_matches(keypoints_a: Float[ArrayLike, "B M 2"], keypoints_b: Float[ArrayLike, "B M 2"],
                  weights: Float[ArrayLike, "B M"], K: Float[ArrayLike, "B 3 3"], R_init: Float[ArrayLike, "B 3 3"],
                  *, adjoint: str = "stop", max_steps: int = 50, min_matches: int = 8,
                  robust: str | None = None) -> F2FResult:
    """F2F on padded pixel matches of B pairs: the rotation ``R_a_b`` of each pair.

    keypoints_a, keypoints_b: (B, M, 2) pixels ``(u, v)`` of the same image size, padded to M
    per pair; weights: (B, M) >= 0 (0 for padding and rejected matches); K: (B, 3, 3)
    intrinsics in pixels of that size; R_init: (B, 3, 3) start rotation.
    adjoint: ``"stop"`` (no gradient through the solve, nor into ``R_init``), ``"implicit"`` or
    ``"unrolled"`` (see :func:`solve_f2f`). max_steps, min_matches, robust: as :func:`solve_f2f`
    (the training config's ``f2f`` section holds these four names: ``solve_matches(...,
    **config.f2f)``).
    """
    check_robust(robust)
    if adjoint == "stop":
        R_init = jax.lax.stop_gradient(R_init)
    result = solve_f2f(bearings_from_matches(keypoints_a, K), bearings_from_matches(keypoints_b, K), R_init, weights,
                       adjoint=adjoint, max_steps=int(max_steps), min_matches=int(min_matches), robust=robust)
    if adjoint == "stop":
        result = jax.tree_util.tree_map(jax.lax.stop_gradient, result)
    return result
