"""Odometry: a sequence of frames -> a trajectory, in every mode of the paper.

Public API (stable; see docs/INTERFACES.md for the conventions):

- ``MODES`` and ``MODE_SOURCES``: each mode is a (rotation source, translation source) pair:
  ``pose_net`` (Simple-Mono-VO: the pose network alone), ``raumvo`` (F2F rotation, pose-network
  translation), ``pnp`` (depth network + matches + PnP with RANSAC), ``f2f_pnp`` (F2F rotation,
  PnP translation), ``scale_aligned`` (F2F rotation; the F2F or essential-matrix translation
  direction scaled by the paper's depth alignment). ``F2F_INITS``: where the F2F solve starts.
- :class:`OdometrySettings`: the checked settings of a run.
- Estimators (one protocol, :class:`Estimator`: ``estimator(pairs, prior) -> Estimate``):
  :class:`PoseNetwork`, :class:`F2F`, :class:`PnP`, :class:`ScaleAlignment`; ``SOURCES`` and
  :func:`estimators_for` build a mode's from the settings.
- :func:`run_odometry`: the driver over injected callables (frames, a pose function, matches,
  a depth function, optionally estimators): returns an :class:`OdometryResult` with its
  :class:`PairDiagnostics`.
- :func:`run_sequence`: the same for a ``raumvo_jax.data`` ``Sequence`` and a loaded model
  (``raumvo_jax.train.load_model``), with a match cache or a matcher (:func:`streaming_matcher`).
- :func:`save_result` / :func:`load_diagnostics`: KITTI ``DIR/NAME.txt``, TUM ``DIR/NAME.tum``,
  per-pair ``DIR/NAME.diagnostics.csv`` and ``DIR/NAME.summary.json``, all written atomically.
- :func:`select_motion`, :func:`chain`, :func:`substitute_ground_truth`, :func:`pad_matches`,
  :func:`predict_pose_vectors`, :func:`sample_depth`, :func:`network_frame`: the pure pieces.

Pose convention: for the pair (i, i + 1) every estimate is ``T_i_(i+1)`` (maps points of
frame i + 1 into frame i); the trajectory is ``T_w_(i+1) = T_w_i @ T_i_(i+1)`` with
``T_w_0 = I``, float64.
"""

from raumvo_jax.odometry._batching import predict_pose_vectors
from raumvo_jax.odometry._diagnostics import OdometryResult, PairDiagnostics, load_diagnostics
from raumvo_jax.odometry._driver import run_odometry
from raumvo_jax.odometry._estimators import Estimate, Estimator, Pairs, PoseNetwork
from raumvo_jax.odometry._f2f_source import F2F
from raumvo_jax.odometry._matching import pad_matches, streaming_matcher
from raumvo_jax.odometry._motion import chain, select_motion, substitute_ground_truth
from raumvo_jax.odometry._registry import SOURCES, check_estimators, estimators_for
from raumvo_jax.odometry._sequence import (
    check_sequence_for_odometry,
    missing_matches_message,
    network_frame,
    run_sequence,
)
from raumvo_jax.odometry._settings import (
    F2F_INITS,
    MODE_SOURCES,
    MODES,
    MODES_NEEDING_DEPTH,
    MODES_NEEDING_MATCHES,
    MODES_USING_F2F,
    SCALE_SOURCES,
    SOURCE_NEEDS,
    OdometrySettings,
    check_mode,
)
from raumvo_jax.odometry._two_view import PnP, ScaleAlignment, sample_depth
from raumvo_jax.odometry._writers import save_result

__all__ = [
    "MODES",
    "MODE_SOURCES",
    "SOURCE_NEEDS",
    "SOURCES",
    "F2F_INITS",
    "SCALE_SOURCES",
    "MODES_NEEDING_MATCHES",
    "MODES_NEEDING_DEPTH",
    "MODES_USING_F2F",
    "OdometrySettings",
    "check_mode",
    "Estimate",
    "Estimator",
    "Pairs",
    "PoseNetwork",
    "F2F",
    "PnP",
    "ScaleAlignment",
    "estimators_for",
    "check_estimators",
    "PairDiagnostics",
    "OdometryResult",
    "load_diagnostics",
    "pad_matches",
    "streaming_matcher",
    "network_frame",
    "check_sequence_for_odometry",
    "missing_matches_message",
    "select_motion",
    "chain",
    "substitute_ground_truth",
    "predict_pose_vectors",
    "sample_depth",
    "run_odometry",
    "run_sequence",
    "save_result",
]
