"""KITTI odometry evaluation: trajectory files, alignment, metrics, tables and plots.

The API other stages call (stable; see ``docs/INTERFACES.md``, section Evaluation):

- files: :func:`read_kitti_poses`, :func:`read_kitti_trajectory`, :func:`write_kitti_poses`,
  :func:`read_tum_poses`, :func:`write_tum_poses`, :func:`read_kitti_times`,
  :func:`trajectory_from_motions`, :func:`motions_from_trajectory`
- alignment: :data:`ALIGNMENTS`, :func:`align_trajectory`, :func:`umeyama`
- metrics: :func:`evaluate_sequence`, :func:`evaluate_sequence_detailed`, :func:`evaluate`
  (the ``metrics.json`` dict), :func:`summarize_metrics` (that dict of per-sequence metrics)
- depth: :func:`depth_errors` (Eigen et al.'s seven errors, Monodepth2's protocol), :func:`crop_mask`,
  :func:`resize_depth`, :func:`predict_depths`, :func:`sequence_depth_errors`,
  :func:`evaluate_depth_sequence`, :func:`disparity_image`, :func:`depth_strip`, :func:`format_depth_table`
- output: :func:`format_table`, :func:`write_tables`, :func:`plot_trajectories`,
  :func:`plot_segment_errors`, :func:`plot_rotation_errors`

Everything is float64 numpy (depths: metres, 0 = no ground truth); poses are ``T_world_cam`` (N, 4, 4). The metric
definitions and the subtleties found while reproducing the field's published
numbers are in :mod:`raumvo_jax.eval.kitti_metrics`.
"""

from raumvo_jax.eval.align import ALIGNMENTS, Similarity, align_trajectory, express_in_first, umeyama
from raumvo_jax.eval.depth import (
    CROPS,
    DEPTH_ERRORS,
    SCALINGS,
    crop_mask,
    depth_errors,
    depth_strip,
    disparity_image,
    evaluate_depth_sequence,
    format_depth_table,
    predict_depths,
    resize_depth,
    sequence_depth_errors,
)
from raumvo_jax.eval.kitti_metrics import (
    SEGMENT_LENGTHS,
    SEGMENT_STEP,
    SequenceEvaluation,
    average_metrics,
    evaluate,
    evaluate_sequence,
    evaluate_sequence_detailed,
    path_distances,
    summarize_metrics,
)
from raumvo_jax.eval.plots import plot_rotation_errors, plot_segment_errors, plot_trajectories
from raumvo_jax.eval.tables import comparison_csv, comparison_markdown, format_table, rows_from_evaluation, write_tables
from raumvo_jax.eval.trajectory_io import (
    EvaluationNotice,
    KittiTrajectory,
    PoseWarning,
    TumTrajectory,
    check_rotations,
    motions_from_trajectory,
    read_kitti_poses,
    read_kitti_times,
    read_kitti_trajectory,
    read_tum_poses,
    trajectory_from_motions,
    write_kitti_poses,
    write_tum_poses,
)

__all__ = [
    "ALIGNMENTS",
    "Similarity",
    "align_trajectory",
    "express_in_first",
    "umeyama",
    "CROPS",
    "DEPTH_ERRORS",
    "SCALINGS",
    "crop_mask",
    "depth_errors",
    "disparity_image",
    "evaluate_depth_sequence",
    "format_depth_table",
    "predict_depths",
    "resize_depth",
    "sequence_depth_errors",
    "SEGMENT_LENGTHS",
    "SEGMENT_STEP",
    "SequenceEvaluation",
    "average_metrics",
    "evaluate",
    "summarize_metrics",
    "evaluate_sequence",
    "evaluate_sequence_detailed",
    "path_distances",
    "plot_rotation_errors",
    "plot_segment_errors",
    "plot_trajectories",
    "format_table",
    "rows_from_evaluation",
    "comparison_markdown",
    "comparison_csv",
    "write_tables",
    "EvaluationNotice",
    "KittiTrajectory",
    "PoseWarning",
    "TumTrajectory",
    "check_rotations",
    "motions_from_trajectory",
    "read_kitti_poses",
    "read_kitti_times",
    "read_kitti_trajectory",
    "read_tum_poses",
    "trajectory_from_motions",
    "write_kitti_poses",
    "write_tum_poses",
]
