"""Writing one sequence's odometry: trajectory (KITTI, TUM), per-pair diagnostics, summary."""

from __future__ import annotations

import json
import os

import numpy as np

from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.odometry._diagnostics import OdometryResult


def save_result(out_dir: str | os.PathLike, result: OdometryResult, timestamps=None,
                frame_stride: int = 1) -> dict[str, str]:
    """Write a trajectory and its diagnostics, each file atomically.

    ``DIR/NAME.txt`` (KITTI, 12 columns, ``T_w_cam``), ``DIR/NAME.tum`` (TUM: timestamp
    tx ty tz qx qy qz qw; timestamps (N,) seconds, frame indices times ``frame_stride`` when
    None), ``DIR/NAME.diagnostics.csv`` (one row per pair) and ``DIR/NAME.summary.json``.
    Returns the paths by kind. Wrong-shaped timestamps: ``ValueError`` before anything is written.
    """
    from raumvo_jax.eval import write_kitti_poses, write_tum_poses

    out_dir = os.fspath(out_dir)
    n = result.T_w_cam.shape[0]
    if timestamps is None:
        timestamps = np.arange(n, dtype=np.float64) * frame_stride
    timestamps = np.asarray(timestamps, np.float64)
    if timestamps.shape != (n,):
        raise ValueError(f"save_result: 'timestamps' must have shape ({n},), got {timestamps.shape}")
    os.makedirs(out_dir, exist_ok=True)
    paths = {
        "kitti": os.path.join(out_dir, f"{result.name}.txt"),
        "tum": os.path.join(out_dir, f"{result.name}.tum"),
        "diagnostics": os.path.join(out_dir, f"{result.name}.diagnostics.csv"),
        "summary": os.path.join(out_dir, f"{result.name}.summary.json"),
    }
    write_kitti_poses(paths["kitti"], result.T_w_cam)
    write_tum_poses(paths["tum"], result.T_w_cam, timestamps)
    atomic_write_text(paths["diagnostics"], result.diagnostics.to_csv(frame_stride))
    atomic_write_text(paths["summary"], json.dumps(result.summary(), indent=2) + "\n")
    return paths
