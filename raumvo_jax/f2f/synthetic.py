"""Synthetic two-view scenes for F2F tests and benchmarks (numpy, float64).

A scene is N points visible in both views of a pinhole camera, the ground
truth ``T_a_b`` (points of b mapped to a) and the pixel matches, with optional
Gaussian pixel noise and outliers (keypoints in b replaced by random pixels).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from raumvo_jax.geometry import so3

__all__ = ["TwoViewScenes", "make_two_view_scenes", "rotation_error_deg", "perturb_rotation"]


class TwoViewScenes(NamedTuple):
    """A batch of B synthetic two-view scenes (float64 numpy).

    keypoints_a, keypoints_b: (B, N, 2) pixels (noise and outliers applied).
    K: (B, 3, 3) intrinsics. R_a_b: (B, 3, 3), t_a_b: (B, 3) ground truth
    (``X_a = R_a_b X_b + t_a_b``). points_a: (B, N, 3) the noise-free 3D points
    in frame a (metres); depth_a, depth_b: (B, N) their z in each frame.
    inlier: (B, N) bool, False for the outliers.
    """

    keypoints_a: np.ndarray
    keypoints_b: np.ndarray
    K: np.ndarray
    R_a_b: np.ndarray
    t_a_b: np.ndarray
    points_a: np.ndarray
    depth_a: np.ndarray
    depth_b: np.ndarray
    inlier: np.ndarray


def _random_axes(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def perturb_rotation(R, angle_deg, rng):
    """``R @ exp(angle * random axis)`` for (B, 3, 3) R: a start ``angle_deg`` away."""
    axes = _random_axes(rng, R.shape[0])
    return R @ so3.exp(np.deg2rad(angle_deg) * axes)


def rotation_error_deg(R_est, R_gt):
    """Angle of ``R_est^T R_gt`` in degrees, (..., 3, 3) numpy -> (...)."""
    R_est = np.asarray(R_est, np.float64)
    R_gt = np.asarray(R_gt, np.float64)
    return np.rad2deg(so3.angle(np.swapaxes(R_est, -1, -2) @ R_gt))


def make_two_view_scenes(
    batch: int,
    num_points: int,
    *,
    rng: np.random.Generator,
    width: int = 640,
    height: int = 480,
    focal: float = 500.0,
    min_depth: float = 4.0,
    max_depth: float = 40.0,
    max_angle_deg: float = 10.0,
    translation_norm: float = 1.0,
    motion: str = "random",
    noise_px: float = 0.0,
    outlier_fraction: float = 0.0,
    structure: str = "volume",
) -> TwoViewScenes:
    """B scenes of ``num_points`` matches each.

    motion: ``"random"`` (rotation angle uniform in [0, max_angle_deg] about a
    random axis, translation of ``translation_norm`` metres in a random
    direction), ``"car"`` (yaw about the camera's y axis uniform in
    [-max_angle_deg, max_angle_deg], forward motion along z with a little
    lateral and vertical noise) or ``"rotation"`` (no translation).
    Points: pixel uniform in image a, depth uniform in [min_depth, max_depth],
    kept when they project into image b in front of it.
    structure: ``"volume"`` (the depths above) or ``"plane"`` (every point on one
    plane per scene, ``n . X_a = d`` with ``d`` the mean of the depth range and
    the unit normal ``n`` tilted from the optical axis by up to 35 degrees, so
    that ``n . ray > 0`` over the whole image; a
    degenerate structure for the linear 8-point essential matrix).
    """
    if motion not in ("random", "car", "rotation"):
        raise ValueError(f"make_two_view_scenes: argument 'motion' must be 'random', 'car' or 'rotation', got {motion!r}")
    if structure not in ("volume", "plane"):
        raise ValueError(f"make_two_view_scenes: argument 'structure' must be 'volume' or 'plane', got {structure!r}")
    K1 = np.array([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1.0]])
    K = np.broadcast_to(K1, (batch, 3, 3)).copy()
    R, t = _sample_motion(rng, batch, motion, max_angle_deg, translation_norm)
    normals = None
    if structure == "plane":
        tilt = rng.uniform(-0.5, 0.5, (batch, 2))
        normals = np.concatenate([tilt, np.ones((batch, 1))], -1)
        normals /= np.linalg.norm(normals, axis=-1, keepdims=True)
    plane_distance = 0.5 * (min_depth + max_depth)
    views = [
        _points_in_both_views(rng, num_points, K1, R[i], t[i], (width, height), (min_depth, max_depth),
                              None if normals is None else normals[i], plane_distance)
        for i in range(batch)
    ]
    kpa, kpb, pts, za, zb = (np.stack(x) for x in zip(*views))
    if noise_px > 0:
        kpa = kpa + rng.normal(0, noise_px, kpa.shape)
        kpb = kpb + rng.normal(0, noise_px, kpb.shape)
    inlier = np.ones((batch, num_points), bool)
    if outlier_fraction > 0:
        n_out = int(round(outlier_fraction * num_points))
        for i in range(batch):
            idx = rng.choice(num_points, n_out, replace=False)
            kpb[i, idx] = np.stack([rng.uniform(0, width - 1, n_out), rng.uniform(0, height - 1, n_out)], -1)
            inlier[i, idx] = False
    return TwoViewScenes(kpa, kpb, K, R, t, pts, za, zb, inlier)


def _sample_motion(rng, batch, motion, max_angle_deg, translation_norm):
    """``(R (B, 3, 3), t (B, 3))`` of :func:`make_two_view_scenes`' ``motion``."""
    if motion == "car":
        yaw = np.deg2rad(rng.uniform(-max_angle_deg, max_angle_deg, batch))
        R = so3.exp(np.stack([np.zeros(batch), yaw, np.zeros(batch)], -1))
        t = np.stack([rng.normal(0, 0.02, batch), rng.normal(0, 0.02, batch), np.ones(batch)], -1)
        return R, translation_norm * t / np.linalg.norm(t, axis=-1, keepdims=True)
    angle = np.deg2rad(rng.uniform(0, max_angle_deg, batch))
    R = so3.exp(angle[:, None] * _random_axes(rng, batch))
    t = translation_norm * _random_axes(rng, batch) if motion == "random" else np.zeros((batch, 3))
    return R, t


def _points_in_both_views(rng, num_points, K1, R, t, size, depth_range, normal, plane_distance):
    """One scene's ``(kp_a (N, 2), kp_b (N, 2), X_a (N, 3), z_a (N,), z_b (N,))``: points drawn
    (pixel uniform in image a, depth uniform in ``depth_range``, or on the plane
    ``normal . X_a = plane_distance`` when ``normal`` is given) until N project into
    image b (``size`` = (width, height)) at least 0.5 m in front of it."""
    width, height = size
    focal = K1[0, 0]
    kpa, kpb = np.zeros((num_points, 2)), np.zeros((num_points, 2))
    pts, za, zb = np.zeros((num_points, 3)), np.zeros(num_points), np.zeros(num_points)
    got = 0
    while got < num_points:
        m = 4 * num_points
        uv = np.stack([rng.uniform(0, width - 1, m), rng.uniform(0, height - 1, m)], -1)
        depth = rng.uniform(depth_range[0], depth_range[1], m)
        ray = np.stack([(uv[:, 0] - K1[0, 2]) / focal, (uv[:, 1] - K1[1, 2]) / focal, np.ones(m)], -1)
        if normal is not None:
            depth = plane_distance / (ray @ normal)
        Xa = ray * depth[:, None]
        Xb = (Xa - t) @ R  # R^T (X_a - t)
        ok = Xb[:, 2] > 0.5
        ub = focal * Xb[:, 0] / np.where(ok, Xb[:, 2], 1) + K1[0, 2]
        vb = focal * Xb[:, 1] / np.where(ok, Xb[:, 2], 1) + K1[1, 2]
        ok &= (ub >= 0) & (ub <= width - 1) & (vb >= 0) & (vb <= height - 1)
        idx = np.nonzero(ok)[0][: num_points - got]
        sl = slice(got, got + idx.size)
        kpa[sl] = uv[idx]
        kpb[sl] = np.stack([ub[idx], vb[idx]], -1)
        pts[sl] = Xa[idx]
        za[sl] = Xa[idx, 2]
        zb[sl] = Xb[idx, 2]
        got += idx.size
    return kpa, kpb, pts, za, zb
