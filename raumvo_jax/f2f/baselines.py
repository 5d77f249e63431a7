"""Two-view baselines for the paper's comparisons (OpenCV, numpy float64, one pair at a time).

- :func:`five_point`: ``cv2.findEssentialMat`` (RANSAC, LMedS or MAGSAC++) + ``cv2.recoverPose``;
- :func:`pnp_from_depth`: ``cv2.solvePnPRansac`` on matches lifted to 3D with a
  depth map of image a;
- :func:`align_translation_scale`: the paper's scale alignment (Discussion,
  Table "Scale alignment") of an up-to-scale translation against depth.

All return ``T_a_b`` conventions (docs/INTERFACES.md): ``X_a = R_a_b X_b + t_a_b``.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np

__all__ = ["TwoViewPose", "five_point", "FIVE_POINT_METHODS", "pnp_from_depth", "ScaleAlignment",
           "align_translation_scale"]


class TwoViewPose(NamedTuple):
    """rotation (3, 3) ``R_a_b``; translation (3,) ``t_a_b`` (unit for five-point,
    metres for PnP); inliers (N,) bool; success bool."""

    rotation: np.ndarray
    translation: np.ndarray
    inliers: np.ndarray
    success: bool


def _check_matches(name, keypoints_a, keypoints_b, K):
    kpa = np.asarray(keypoints_a, np.float64)
    kpb = np.asarray(keypoints_b, np.float64)
    if kpa.ndim != 2 or kpa.shape[1] != 2:
        raise ValueError(f"f2f.baselines.{name}: argument 'keypoints_a' must have shape (N, 2), got {kpa.shape}")
    if kpb.shape != kpa.shape:
        raise ValueError(f"f2f.baselines.{name}: argument 'keypoints_b' must have shape {kpa.shape}, got {kpb.shape}")
    K = np.asarray(K, np.float64)
    if K.shape != (3, 3):
        raise ValueError(f"f2f.baselines.{name}: argument 'K' must have shape (3, 3), got {K.shape}")
    return kpa, kpb, K


def _failed(n):
    return TwoViewPose(np.eye(3), np.zeros(3), np.zeros(n, bool), False)


# five_point's robust estimators by name: OpenCV's flags for cv2.findEssentialMat.
FIVE_POINT_METHODS = {"ransac": cv2.RANSAC, "lmeds": cv2.LMEDS, "magsac": cv2.USAC_MAGSAC}


def five_point(keypoints_a, keypoints_b, K, *, threshold_px: float = 1.0, confidence: float = 0.999,
               method: str = "ransac") -> TwoViewPose:
    """Relative pose by Nister's five-point algorithm in RANSAC, then cheirality.

    keypoints_a, keypoints_b: (N, 2) pixels; K: (3, 3). OpenCV's
    ``recoverPose(E, points1, points2)`` returns ``(R, t)`` with
    ``x2 ~ R x1 + t``; passing image b as "1" and a as "2" gives ``R_a_b`` and
    the unit ``t_a_b`` directly. method: a key of :data:`FIVE_POINT_METHODS` (``"ransac"``, plain
    RANSAC; ``"magsac"``, OpenCV's USAC MAGSAC++, whose ``threshold_px`` is the largest residual
    it marginalises over; ``"lmeds"``, least median, which ignores ``threshold_px``). Fewer than
    5 matches: ``success=False``.
    """
    if method not in FIVE_POINT_METHODS:
        raise ValueError(f"f2f.baselines.five_point: argument 'method' must be one of "
                         f"{', '.join(FIVE_POINT_METHODS)}, got {method!r}")
    kpa, kpb, K = _check_matches("five_point", keypoints_a, keypoints_b, K)
    n = kpa.shape[0]
    if n < 5 or not (np.all(np.isfinite(kpa)) and np.all(np.isfinite(kpb))):
        return _failed(n)
    try:  # degenerate point sets make OpenCV's solvers raise: a failed estimate, not an error
        E, mask = cv2.findEssentialMat(kpb, kpa, K, method=FIVE_POINT_METHODS[method], prob=confidence, threshold=threshold_px)
        if E is None or E.shape != (3, 3):
            return _failed(n)
        _, R, t, mask_pose = cv2.recoverPose(E, kpb, kpa, K, mask=mask.copy())
    except cv2.error:
        return _failed(n)
    inliers = mask_pose.ravel() > 0
    return TwoViewPose(R, t.ravel() / max(np.linalg.norm(t), 1e-300), inliers, bool(inliers.sum() >= 5))


def pnp_from_depth(keypoints_a, keypoints_b, depth_a, K, *, threshold_px: float = 2.0, min_depth: float = 1e-3) -> TwoViewPose:
    """Metric ``T_a_b`` from matches and the depth of image a (``cv2.solvePnPRansac``).

    keypoints_a, keypoints_b: (N, 2) pixels; depth_a: (N,) depth (z, metres) of
    each keypoint in image a (sample the depth map there), or an (H, W) map
    read at the rounded keypoints; K: (3, 3). PnP finds ``T_b_a`` (points of a
    seen from b); it is inverted to ``T_a_b``.
    """
    kpa, kpb, K = _check_matches("pnp_from_depth", keypoints_a, keypoints_b, K)
    n = kpa.shape[0]
    depth = np.asarray(depth_a, np.float64)
    if depth.ndim == 2:
        h, w = depth.shape
        u = np.clip(np.rint(kpa[:, 0]).astype(int), 0, w - 1)
        v = np.clip(np.rint(kpa[:, 1]).astype(int), 0, h - 1)
        depth = depth[v, u]
    if depth.shape != (n,):
        raise ValueError(f"f2f.baselines.pnp_from_depth: argument 'depth_a' must have shape ({n},) or (H, W), got {np.shape(depth_a)}")
    ok = np.isfinite(depth) & (depth > min_depth) & np.all(np.isfinite(kpa), 1) & np.all(np.isfinite(kpb), 1)
    if ok.sum() < 6:
        return _failed(n)
    rays = np.linalg.solve(K, np.concatenate([kpa, np.ones((n, 1))], 1).T).T
    points_a = rays * depth[:, None]
    try:
        found, rvec, tvec, idx = cv2.solvePnPRansac(
            points_a[ok], kpb[ok], K, None, reprojectionError=threshold_px, iterationsCount=200, flags=cv2.SOLVEPNP_EPNP
        )
    except cv2.error:  # a degenerate configuration: a failed estimate
        return _failed(n)
    if not found or idx is None:
        return _failed(n)
    R_b_a, _ = cv2.Rodrigues(rvec)
    t_b_a = tvec.ravel()
    inliers = np.zeros(n, bool)
    inliers[np.nonzero(ok)[0][idx.ravel()]] = True
    return TwoViewPose(R_b_a.T, -R_b_a.T @ t_b_a, inliers, True)


class ScaleAlignment(NamedTuple):
    """translation (3,) the scaled ``t_a_b`` (or the fallback); scale float;
    accepted bool (False: the fallback was returned); cheirality_fraction float."""

    translation: np.ndarray
    scale: float
    accepted: bool
    cheirality_fraction: float


def _triangulate(kpa, kpb, K, R, t):
    """Points in frame a of matches under ``X_a = R X_b + t``; (N, 3) and depth in b (N,)."""
    P_a = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    # frame b: X_b = R^T (X_a - t)
    P_b = K @ np.hstack([R.T, (-R.T @ t)[:, None]])
    X = cv2.triangulatePoints(P_a, P_b, kpa.T, kpb.T)
    X = (X[:3] / np.where(np.abs(X[3]) > 1e-12, X[3], 1e-12)).T
    z_b = (X - t) @ R[:, 2]
    return X, z_b


def align_translation_scale(
    keypoints_a,
    keypoints_b,
    depth_a,
    K,
    translation_dir=None,
    rotation=None,
    fallback_translation=None,
    *,
    rng: np.random.Generator | None = None,
    essential_trials: int = 10,
    essential_fraction: float = 0.2,
    essential_threshold: float = 1e-3,
    line_trials: int = 10,
    line_fraction: float = 0.8,
    min_cheirality: float = 0.51,
    max_delta: float = 0.5,
) -> ScaleAlignment:
    """The paper's scale alignment of an up-to-scale translation against depth.

    Without ``translation_dir``/``rotation`` the direction comes from the
    essential matrix: ``essential_trials`` times, ``essential_fraction`` of the
    matches are sampled and ``findEssentialMat`` (RANSAC, threshold
    ``essential_threshold`` in normalised coordinates, as the paper's 1e-3)
    is run; the one with the most inliers is decomposed by ``recoverPose``.
    With them (e.g. F2F's rotation and unit translation) that direction is used.
    The matches are triangulated with the unit translation; those passing the
    cheirality check (positive depth in both views) give ``X_t``, their depths
    ``depth_a`` lift the keypoints to ``Y_d``. ``line_trials`` times,
    ``line_fraction`` of them are sampled and ``Y_d = s X_t`` is fitted by
    RANSAC (1-point hypotheses on the z components, inliers within 10% of the
    depth, least squares on the inliers); the scale with the smallest
    ``delta = |1 - s|`` is kept. Fallback to ``fallback_translation`` (the pose
    network's; zeros when None) when fewer than ``min_cheirality`` of the
    matches pass the cheirality check or ``delta > max_delta``.

    keypoints_a, keypoints_b: (N, 2) pixels; depth_a: (N,) metres of the
    keypoints in image a; K: (3, 3). Note ``delta = |1 - s|`` compares the
    scale with 1 as the paper does: the unit translation is scaled to the
    depth, so this presumes a displacement of about one depth unit per frame
    (KITTI: about 1 m); pass ``max_delta=np.inf`` to disable that gate.
    """
    kpa, kpb, K = _check_matches("align_translation_scale", keypoints_a, keypoints_b, K)
    n = kpa.shape[0]
    rng = np.random.default_rng(0) if rng is None else rng
    depth = np.asarray(depth_a, np.float64)
    if depth.shape != (n,):
        raise ValueError(f"f2f.baselines.align_translation_scale: argument 'depth_a' must have shape ({n},), got {depth.shape}")
    fallback = np.zeros(3) if fallback_translation is None else np.asarray(fallback_translation, np.float64)
    fail = ScaleAlignment(fallback, float("nan"), False, 0.0)
    if n < 8:
        return fail
    if translation_dir is None or rotation is None:
        fx = K[0, 0]
        best = None
        for _ in range(essential_trials):
            idx = rng.choice(n, max(5, int(round(essential_fraction * n))), replace=False)
            try:  # a degenerate subset makes OpenCV's polynomial solver raise: skip that trial
                E, mask = cv2.findEssentialMat(kpb[idx], kpa[idx], K, method=cv2.RANSAC, prob=0.999,
                                               threshold=essential_threshold * fx)
            except cv2.error:
                continue
            if E is None or E.shape != (3, 3):
                continue
            count = int(mask.sum())
            if best is None or count > best[0]:
                best = (count, E)
        if best is None:
            return fail
        try:
            _, R, t, _ = cv2.recoverPose(best[1], kpb, kpa, K)
        except cv2.error:
            return fail
        R, t = R, t.ravel()
    else:
        R = np.asarray(rotation, np.float64)
        t = np.asarray(translation_dir, np.float64)
    t = t / max(np.linalg.norm(t), 1e-300)
    X, z_b = _triangulate(kpa, kpb, K, R, t)
    front = (X[:, 2] > 0) & (z_b > 0) & np.isfinite(depth) & (depth > 0)
    fraction = float(front.mean())
    if fraction < min_cheirality:
        return fail._replace(cheirality_fraction=fraction)
    rays = np.linalg.solve(K, np.concatenate([kpa, np.ones((n, 1))], 1).T).T
    Y = rays * depth[:, None]
    Xt, Yd = X[front], Y[front]
    best_s, best_delta = float("nan"), np.inf
    m = Xt.shape[0]
    for _ in range(line_trials):
        idx = rng.choice(m, max(1, int(round(line_fraction * m))), replace=False)
        s = _ransac_scale(Xt[idx], Yd[idx], rng)
        if np.isfinite(s) and abs(1.0 - s) < best_delta:
            best_s, best_delta = s, abs(1.0 - s)
    if not np.isfinite(best_s) or best_delta > max_delta:
        return ScaleAlignment(fallback, best_s, False, fraction)
    return ScaleAlignment(best_s * t, best_s, True, fraction)


def _ransac_scale(X, Y, rng, trials: int = 50, tol: float = 0.1):
    """RANSAC fit of ``Y = s X`` (3D points): 1-point hypotheses on z, inliers
    with ``|Y_z - s X_z| < tol Y_z``, least squares ``s = <X, Y> / <X, X>`` on them."""
    xz, yz = X[:, 2], Y[:, 2]
    good = np.abs(xz) > 1e-9
    if good.sum() == 0:
        return float("nan")
    cand = np.nonzero(good)[0]
    best = None
    for i in rng.choice(cand, min(trials, cand.size), replace=False):
        s = yz[i] / xz[i]
        inl = np.abs(yz - s * xz) < tol * np.abs(yz)
        if best is None or inl.sum() > best.sum():
            best = inl
    Xi, Yi = X[best], Y[best]
    return float(np.sum(Xi * Yi) / max(np.sum(Xi * Xi), 1e-300))
