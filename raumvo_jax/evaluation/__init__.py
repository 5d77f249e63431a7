"""Evaluating a trained model on sequences: one path for ``raumvo odometry``, the per-epoch
evaluation of training, ``raumvo demo``, the experiments and a notebook.

Public API (stable)::

    from raumvo_jax import evaluation, odometry
    from raumvo_jax.features import cache_folder
    from raumvo_jax.train import load_model

    model = load_model("runs/cpu_small", "raumvo")
    sequences = evaluation.open_sequences(ROOT, ["09", "10"])
    settings = evaluation.EvaluationSettings(odometry=odometry.OdometrySettings(mode="raumvo"))
    report = evaluation.evaluate_checkpoint(model, sequences, settings, matches=cache_folder(ROOT))
    report.kitti()["total_avg"]["t_err"], report.depth_means(), report.save("out/")

- :func:`evaluate_checkpoint` -> :class:`Report` (per sequence a :class:`SequenceReport`: the
  trajectory and diagnostics, the KITTI metrics with the aligned trajectories, the pose
  network's own metrics, depth errors); :class:`EvaluationSettings`; :func:`open_sequences`,
  :func:`load_match_caches` (the one rule: ``ROOT/matches/NN.npz``), :func:`first_frames`;
  :func:`evaluate_depth`, :func:`sequence_depth_scores`, :func:`mean_depth_scores`,
  :func:`depth_frame_indices`, :data:`REPORTED_SCALINGS`;
- training with the evaluation each epoch: :func:`odometry_settings` (a run config's),
  :func:`make_epoch_evaluator`, :func:`train_evaluated` (``raumvo train``), :func:`train_small`
  (a short two-phase run: the demo, the experiments, the quickstart).

``evaluate_checkpoint``, ``EvaluationSettings`` and ``Report`` are also ``raumvo_jax.<name>``.
"""

from raumvo_jax.evaluation._depth import (
    REPORTED_SCALINGS,
    depth_frame_indices,
    mean_depth_scores,
    sequence_depth_scores,
)
from raumvo_jax.evaluation._evaluate import (
    evaluate_checkpoint,
    evaluate_depth,
    first_frames,
    load_match_caches,
    open_sequences,
)
from raumvo_jax.evaluation._report import Report, SequenceReport
from raumvo_jax.evaluation._settings import MISSING_MATCHES, EvaluationSettings, odometry_settings
from raumvo_jax.evaluation._training import make_epoch_evaluator, train_evaluated, train_small

__all__ = [
    "EvaluationSettings",
    "MISSING_MATCHES",
    "Report",
    "SequenceReport",
    "evaluate_checkpoint",
    "evaluate_depth",
    "open_sequences",
    "load_match_caches",
    "first_frames",
    "REPORTED_SCALINGS",
    "depth_frame_indices",
    "sequence_depth_scores",
    "mean_depth_scores",
    "odometry_settings",
    "make_epoch_evaluator",
    "train_evaluated",
    "train_small",
]
