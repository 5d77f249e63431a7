"""Trajectory alignment before KITTI metrics (float64 numpy).

Public API (stable)
-------------------
- ``ALIGNMENTS = ("none", "scale", "scale_7dof", "6dof", "7dof")``
- :func:`umeyama` ``(source (N, 3), target (N, 3), with_scale) -> Similarity``
- :func:`least_squares_scale` ``(source, target) -> float``
- :func:`express_in_first` ``(T_w) -> inv(T_w[0]) @ T_w``
- :func:`align_trajectory` ``(T_w_gt, T_w_pred, mode) -> (T_w_pred_aligned, Similarity)``

Modes, as ``../shared/DESIGN.md`` and kitti-odom-eval define them (fitted on
the positions of all frames given, after both trajectories are re-expressed
relative to their first pose):

- ``none``: poses unchanged.
- ``scale``: ``s = sum(p . g) / sum(p . p)``; positions multiplied by ``s``.
- ``scale_7dof``: Umeyama with scale; only its scale is applied to positions.
- ``6dof``: Umeyama without scale; ``T = [R | t] @ P`` on whole poses.
- ``7dof``: Umeyama with scale; positions scaled first, then ``[R | t] @ P``.
  Scale never touches the rotation blocks (the aligned poses stay rigid).

Umeyama (1991): ``target ~ s R source + t`` minimising the sum of squared
residuals, with the reflection fix ``S = diag(1, 1, det(U) det(V))``, variance
of the source with ``1/N`` (eq. 36), covariance ``1/N sum (y - my)(x - mx)^T``.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from raumvo_jax.geometry import se3

__all__ = [
    "ALIGNMENTS",
    "Similarity",
    "umeyama",
    "least_squares_scale",
    "express_in_first",
    "align_trajectory",
]

ALIGNMENTS = ("none", "scale", "scale_7dof", "6dof", "7dof")


class Similarity(NamedTuple):
    """``x -> scale * rotation @ x + translation``; what an alignment applied."""

    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,)
    scale: float


def _identity() -> Similarity:
    return Similarity(np.eye(3), np.zeros(3), 1.0)


def _check_points(name: str, x) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3:
        raise ValueError(f"align: argument '{name}' must have shape (N, 3), got {x.shape}")
    return x


def umeyama(source, target, with_scale: bool = True) -> Similarity:
    """Least-squares similarity (or rigid, ``with_scale=False``) ``target ~ s R source + t``.

    source, target: (N, 3) float64. Returns :class:`Similarity` (scale 1.0 when
    ``with_scale`` is False). Degenerate input (all source points equal) raises.
    """
    x = _check_points("source", source)
    y = _check_points("target", target)
    if x.shape != y.shape:
        raise ValueError(f"align.umeyama: 'source' {x.shape} and 'target' {y.shape} differ in shape")
    n = x.shape[0]
    mean_x = x.mean(axis=0)
    mean_y = y.mean(axis=0)
    xc = x - mean_x[None, :]
    yc = y - mean_y[None, :]
    sigma_x = float(np.sum(xc * xc)) / n
    if with_scale and not sigma_x > 0:
        raise ValueError("align.umeyama: all source positions coincide; the scale is undefined")
    cov = (yc.T @ xc) / n
    u, d, vt = np.linalg.svd(cov)
    signs = np.array([1.0, 1.0, 1.0])
    if np.linalg.det(u) * np.linalg.det(vt) < 0.0:
        signs[2] = -1.0
    rotation = (u * signs[None, :]) @ vt
    scale = float(np.sum(d * signs)) / sigma_x if with_scale else 1.0
    translation = mean_y - scale * (rotation @ mean_x)
    return Similarity(rotation, translation, scale)


def least_squares_scale(source, target) -> float:
    """``s = sum(source . target) / sum(source . source)`` minimising ``|s source - target|^2``."""
    x = _check_points("source", source)
    y = _check_points("target", target)
    denominator = float(np.sum(x * x))
    if not denominator > 0:
        raise ValueError("align.least_squares_scale: all source positions are zero; the scale is undefined")
    return float(np.sum(x * y)) / denominator


def express_in_first(T_w) -> np.ndarray:
    """Re-express a trajectory (N, 4, 4) relative to its first pose: ``inv(T_w[0]) @ T_w``.

    The GENERAL matrix inverse, as the KITTI devkit and kitti-odom-eval: KITTI
    ground truth is orthonormal only to ~1e-7 (7 printed digits) and the
    published numbers depend on it (see :mod:`raumvo_jax.eval.kitti_metrics`).
    """
    T_w = np.asarray(T_w, dtype=np.float64)
    return np.linalg.inv(T_w[0])[None, :, :] @ T_w


def align_trajectory(T_w_gt, T_w_pred, mode: str = "7dof") -> tuple[np.ndarray, Similarity]:
    """Align a predicted trajectory to the ground truth, frame by frame.

    T_w_gt, T_w_pred: (N, 4, 4) with row i of both the same frame (already
    re-expressed relative to the first frame when following the KITTI protocol).
    Returns ``(T_w_pred_aligned (N, 4, 4), Similarity applied)``.
    """
    if mode not in ALIGNMENTS:
        raise ValueError(f"align: unknown alignment {mode!r}; choose one of {', '.join(ALIGNMENTS)}")
    gt = np.asarray(T_w_gt, dtype=np.float64)
    pred = np.array(T_w_pred, dtype=np.float64)  # a copy: modified below
    if gt.shape != pred.shape or gt.ndim != 3 or gt.shape[1:] != (4, 4):
        raise ValueError(f"align: 'T_w_gt' {gt.shape} and 'T_w_pred' {pred.shape} must both be (N, 4, 4)")
    if mode == "none":
        return pred, _identity()
    p = pred[:, :3, 3]
    g = gt[:, :3, 3]
    if mode == "scale":
        s = least_squares_scale(p, g)
        pred[:, :3, 3] *= s
        return pred, Similarity(np.eye(3), np.zeros(3), s)
    sim = umeyama(p, g, with_scale=mode != "6dof")
    pred[:, :3, 3] *= sim.scale
    if mode == "scale_7dof":
        return pred, Similarity(np.eye(3), np.zeros(3), sim.scale)
    rigid = se3.from_rotation_translation(sim.rotation, sim.translation)
    return rigid[None, :, :] @ pred, sim
