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

import importlib

_HOMES = {  # name -> the submodule that defines it
    "ALIGNMENTS": "align",
    "Similarity": "align",
    "align_trajectory": "align",
    "express_in_first": "align",
    "umeyama": "align",
    "CROPS": "depth",
    "DEPTH_ERRORS": "depth",
    "SCALINGS": "depth",
    "crop_mask": "depth",
    "depth_errors": "depth",
    "depth_strip": "depth",
    "disparity_image": "depth",
    "evaluate_depth_sequence": "depth",
    "format_depth_table": "depth",
    "predict_depths": "depth",
    "resize_depth": "depth",
    "sequence_depth_errors": "depth",
    "SEGMENT_LENGTHS": "kitti_metrics",
    "SEGMENT_STEP": "kitti_metrics",
    "SequenceEvaluation": "kitti_metrics",
    "average_metrics": "kitti_metrics",
    "evaluate": "kitti_metrics",
    "evaluate_sequence": "kitti_metrics",
    "evaluate_sequence_detailed": "kitti_metrics",
    "path_distances": "kitti_metrics",
    "summarize_metrics": "kitti_metrics",
    "plot_rotation_errors": "plots",
    "plot_segment_errors": "plots",
    "plot_trajectories": "plots",
    "comparison_csv": "tables",
    "comparison_markdown": "tables",
    "format_table": "tables",
    "rows_from_evaluation": "tables",
    "write_tables": "tables",
    "EvaluationNotice": "trajectory_io",
    "KittiTrajectory": "trajectory_io",
    "PoseWarning": "trajectory_io",
    "TumTrajectory": "trajectory_io",
    "check_rotations": "trajectory_io",
    "motions_from_trajectory": "trajectory_io",
    "read_kitti_poses": "trajectory_io",
    "read_kitti_times": "trajectory_io",
    "read_kitti_trajectory": "trajectory_io",
    "read_tum_poses": "trajectory_io",
    "trajectory_from_motions": "trajectory_io",
    "write_kitti_poses": "trajectory_io",
    "write_tum_poses": "trajectory_io",
}


def __getattr__(name: str):
    """Import a name's submodule on first use (PEP 562), so ``raumvo evaluate`` loads only what it runs."""
    home = _HOMES.get(name)
    if home is None:
        if name.startswith("_"):
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise
            raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f"{__name__}.{home}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))


# The public names are the table's keys: one list, so the two cannot drift apart.
__all__ = list(_HOMES)
