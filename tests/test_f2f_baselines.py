"""OpenCV two-view baselines on synthetic scenes with known pose (float64 numpy)."""

import numpy as np
import pytest

from raumvo_jax.f2f import baselines
from raumvo_jax.f2f._robust import KERNEL_CONSTANT, MAD_TO_SIGMA, Robust, robust_factors
from raumvo_jax.f2f.synthetic import make_two_view_scenes, rotation_error_deg


@pytest.fixture(scope="module")
def scene():
    return make_two_view_scenes(1, 150, rng=np.random.default_rng(0), noise_px=0.3, outlier_fraction=0.1)


def test_five_point_recovers_pose(scene):
    res = baselines.five_point(scene.keypoints_a[0], scene.keypoints_b[0], scene.K[0])
    assert res.success
    assert rotation_error_deg(res.rotation, scene.R_a_b[0]) < 0.3
    t = scene.t_a_b[0] / np.linalg.norm(scene.t_a_b[0])
    assert np.dot(res.translation, t) > 0.99
    # RANSAC flags the outliers.
    assert np.mean(res.inliers[~scene.inlier[0]]) < 0.2


@pytest.mark.parametrize("method", sorted(baselines.FIVE_POINT_METHODS))
def test_five_point_methods_recover_pose(scene, method):
    # Each robust estimator on the same scene (10 % outliers, 0.3 px noise): within 0.3 deg
    # of the truth and the outliers flagged (LMedS tolerates < 50 % outliers).
    res = baselines.five_point(scene.keypoints_a[0], scene.keypoints_b[0], scene.K[0], method=method)
    assert res.success
    assert rotation_error_deg(res.rotation, scene.R_a_b[0]) < 0.3
    assert np.mean(res.inliers[~scene.inlier[0]]) < 0.2


def test_five_point_refuses_an_unknown_method(scene):
    with pytest.raises(ValueError, match="five_point: argument 'method' must be one of .*got 'prosac'"):
        baselines.five_point(scene.keypoints_a[0], scene.keypoints_b[0], scene.K[0], method="prosac")


def test_pnp_from_depth_is_metric(scene):
    res = baselines.pnp_from_depth(scene.keypoints_a[0], scene.keypoints_b[0], scene.depth_a[0], scene.K[0])
    assert res.success
    assert rotation_error_deg(res.rotation, scene.R_a_b[0]) < 0.3
    np.testing.assert_allclose(res.translation, scene.t_a_b[0], atol=0.05)


def test_scale_alignment_recovers_metric_translation(scene):
    res = baselines.align_translation_scale(scene.keypoints_a[0], scene.keypoints_b[0], scene.depth_a[0], scene.K[0])
    assert res.accepted and res.cheirality_fraction > 0.8
    np.testing.assert_allclose(res.translation, scene.t_a_b[0], atol=0.05)
    # With a given direction (e.g. F2F's) and a gate that rejects: the fallback comes back.
    t = scene.t_a_b[0] / np.linalg.norm(scene.t_a_b[0])
    res2 = baselines.align_translation_scale(
        scene.keypoints_a[0], scene.keypoints_b[0], 3.0 * scene.depth_a[0], scene.K[0], t, scene.R_a_b[0],
        fallback_translation=np.array([0.0, 0.0, 9.0]),
    )
    assert not res2.accepted and abs(res2.scale - 3.0) < 0.1
    np.testing.assert_array_equal(res2.translation, [0.0, 0.0, 9.0])


def test_baselines_reject_bad_input():
    with pytest.raises(ValueError, match="keypoints_b"):
        baselines.five_point(np.zeros((10, 2)), np.zeros((9, 2)), np.eye(3))
    assert not baselines.five_point(np.zeros((3, 2)), np.zeros((3, 2)), np.eye(3)).success


def test_robust_factors_closed_form():
    import jax.numpy as jnp

    r = jnp.asarray([0.0, 0.001, -0.002, 0.01, 0.5, 7.0])
    valid = jnp.asarray([True, True, True, True, True, False])
    sigma = MAD_TO_SIGMA * 0.002  # median |r| over the five valid entries
    for kernel in ("cauchy", "huber"):
        got = np.asarray(robust_factors(r, valid, Robust(kernel)))
        c = KERNEL_CONSTANT[kernel] * sigma
        a = np.abs(np.asarray(r))
        want = 1 / (1 + (a / c) ** 2) if kernel == "cauchy" else np.minimum(1.0, c / np.maximum(a, 1e-300))
        want[~np.asarray(valid)] = 0.0
        np.testing.assert_allclose(got, want, rtol=1e-12)
    fixed = np.asarray(robust_factors(r, valid, Robust("cauchy", scale=0.01)))
    np.testing.assert_allclose(fixed[3], 1 / (1 + (0.01 / (KERNEL_CONSTANT["cauchy"] * 0.01)) ** 2))


def test_opencv_failures_are_failed_estimates_not_errors(scene, monkeypatch):
    """OpenCV's solvers raise on degenerate point sets (seen: findEssentialMat's 'solvePoly'
    assertion on a 20 % resample of real matches, which ended a whole odometry run): each
    baseline returns a failed estimate (the odometry then falls back to the pose network)."""
    import cv2

    def degenerate(*args, **kwargs):
        raise cv2.error("OpenCV(5.1.0) mathfuncs.cpp:1601: error: (-215:Assertion failed) in function 'solvePoly'")

    kpa, kpb, depth, K = scene.keypoints_a[0], scene.keypoints_b[0], scene.depth_a[0], scene.K[0]
    monkeypatch.setattr(cv2, "findEssentialMat", degenerate)
    assert not baselines.five_point(kpa, kpb, K).success
    fallback = np.array([0.0, 0.0, 0.7])
    res = baselines.align_translation_scale(kpa, kpb, depth, K, fallback_translation=fallback)
    assert not res.accepted and np.array_equal(res.translation, fallback)
    monkeypatch.setattr(cv2, "solvePnPRansac", degenerate)
    assert not baselines.pnp_from_depth(kpa, kpb, depth, K).success
