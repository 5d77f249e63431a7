"""F2F: the frame-to-frame rotation of Kneip and Lynen, batched and differentiable.

Public API (stable; names may grow):
- :func:`solve_matches` (pixel matches -> :class:`F2FResult`, the entry point of training and
  odometry), :func:`check_robust`;
- :func:`solve_f2f` -> :class:`F2FResult`, :class:`Robust` (optional robust kernel);
  ``ROBUST_MODES``: the names ``solve_f2f``'s ``robust`` takes;
- starts: :func:`identity_start`, :func:`rotation_start` (pose network),
  :func:`constant_motion_start`;
- inputs: :func:`bearings_from_matches`, :func:`weights_from_confidence`;
- the cost in closed form for checks: :func:`epipolar_moment`,
  :func:`moment_matrix`, :func:`eigenvalue_cost`;
- two-view baselines (OpenCV) in :mod:`raumvo_jax.f2f.baselines`; synthetic
  scenes in :mod:`raumvo_jax.f2f.synthetic`.

Layout (private modules, split by concern as optimistix splits a solver): ``_cost`` (the cost,
moment matrices, compact residuals, tangent chart), ``_solver`` (Levenberg-Marquardt, trust
region, adjoints), ``_robust`` (consensus and IRLS rounds, :class:`Robust`), ``_result``
(:class:`F2FResult` and its flags), ``_inputs`` (argument checks, input clean-up), ``_starts``,
``_bearings``, ``_solve`` (:func:`solve_f2f`) and ``_matches`` (:func:`solve_matches`).
"""

from raumvo_jax.f2f._bearings import bearings_from_matches, weights_from_confidence
from raumvo_jax.f2f._cost import eigenvalue_cost, epipolar_moment, moment_matrix
from raumvo_jax.f2f._matches import ROBUST_MODES, check_robust, solve_matches
from raumvo_jax.f2f._result import F2FResult
from raumvo_jax.f2f._robust import Robust
from raumvo_jax.f2f._solve import solve_f2f
from raumvo_jax.f2f._starts import constant_motion_start, identity_start, rotation_start

__all__ = [
    "ROBUST_MODES",
    "F2FResult",
    "Robust",
    "solve_f2f",
    "solve_matches",
    "check_robust",
    "identity_start",
    "rotation_start",
    "constant_motion_start",
    "bearings_from_matches",
    "weights_from_confidence",
    "epipolar_moment",
    "moment_matrix",
    "eigenvalue_cost",
]
