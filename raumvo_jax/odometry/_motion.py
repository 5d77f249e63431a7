"""Pure pose algebra of odometry: per-pair selection with fallback, chaining, ground-truth substitution.

Pose convention: for the pair (i, i + 1) every estimate is ``T_i_(i+1)`` (maps points of
frame i + 1 into frame i); the trajectory is ``T_w_(i+1) = T_w_i @ T_i_(i+1)`` with
``T_w_0 = I`` (``se3.accumulate``), float64.
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.geometry import se3


def select_motion(R_pose_net, t_pose_net, R_other=None, R_ok=None, t_other=None, t_ok=None,
                  rotation_name: str = "f2f", translation_name: str = "f2f"):
    """Per pair, take another estimator's rotation / translation where it succeeded.

    R_pose_net (P, 3, 3), t_pose_net (P, 3): the pose network (the fallback). R_other
    (P, 3, 3) with R_ok (P,) bool; t_other (P, 3) with t_ok (P,) bool; either may be None.
    A non-finite estimate counts as failed. Returns (T_rel (P, 4, 4) float64,
    rotation_source (P,), translation_source (P,)) where the sources are ``rotation_name`` /
    ``translation_name`` or ``pose_net``.
    """
    R = np.array(R_pose_net, np.float64)
    t = np.array(t_pose_net, np.float64)
    num = R.shape[0]
    rot_src = np.full(num, "pose_net", dtype=object)
    trans_src = np.full(num, "pose_net", dtype=object)
    if R_other is not None:
        ok = np.asarray(R_ok, bool) & np.all(np.isfinite(np.asarray(R_other)), axis=(-2, -1))
        R[ok] = np.asarray(R_other, np.float64)[ok]
        rot_src[ok] = rotation_name
    if t_other is not None:
        ok = np.asarray(t_ok, bool) & np.all(np.isfinite(np.asarray(t_other)), axis=-1)
        t[ok] = np.asarray(t_other, np.float64)[ok]
        trans_src[ok] = translation_name
    return se3.from_rotation_translation(R, t), rot_src, trans_src


def chain(T_rel) -> np.ndarray:
    """Trajectory (P + 1, 4, 4) float64 from relative poses (P, 4, 4), ``T_w_0 = I``."""
    T_rel = np.asarray(T_rel, np.float64)
    if T_rel.ndim != 3 or T_rel.shape[1:] != (4, 4):
        raise ValueError(f"odometry.chain: 'T_rel' must have shape (P, 4, 4), got {T_rel.shape}")
    return np.asarray(se3.accumulate(T_rel))


def substitute_ground_truth(T_rel_pred, T_rel_gt, part: str) -> np.ndarray:
    """Relative poses with the ground truth's ``rotation`` or ``translation`` put in.

    T_rel_pred, T_rel_gt: (P, 4, 4). part: ``rotation`` (R from ground truth, t predicted)
    or ``translation`` (t from ground truth, R predicted): the paper's "gt test".
    """
    pred = np.asarray(T_rel_pred, np.float64)
    gt = np.asarray(T_rel_gt, np.float64)
    if pred.shape != gt.shape or pred.shape[1:] != (4, 4):
        raise ValueError(f"substitute_ground_truth: shapes must be equal (P, 4, 4), got {pred.shape} and {gt.shape}")
    if part == "rotation":
        return se3.from_rotation_translation(se3.rotation(gt), se3.translation(pred))
    if part == "translation":
        return se3.from_rotation_translation(se3.rotation(pred), se3.translation(gt))
    raise ValueError(f"substitute_ground_truth: 'part' must be 'rotation' or 'translation', got {part!r}")
