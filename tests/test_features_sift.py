"""SIFT / ORB matching, the confidence map, input handling and match quality measures."""

import cv2
import numpy as np
import pytest

from raumvo_jax.features import MATCHER_NAMES, Matches, get_matcher, match_pair
from raumvo_jax.features.quality import fundamental_from_pose, sampson_distance
from raumvo_jax.features.sift import _hamming, mutual_ratio_matches, ratio_to_confidence
from raumvo_jax.geometry import se3, so3


def texture(height, width, seed=0):
    rng = np.random.default_rng(seed)
    noise = rng.uniform(0, 1, (height, width)).astype(np.float32)
    smooth = cv2.GaussianBlur(noise, (0, 0), 2.0)
    smooth = (smooth - smooth.min()) / (smooth.max() - smooth.min())
    return np.round(smooth * 255).astype(np.uint8)


@pytest.fixture(scope="module")
def shifted_pair():
    """Two crops of one texture: a point (u, v) in a is (u - 7, v - 4) in b."""
    big = texture(140, 180)
    a = big[10:130, 10:170]
    b = big[14:134, 17:177]
    return a, b, np.array([-7.0, -4.0], np.float32)


# --- confidence map -------------------------------------------------------------------------

def test_ratio_to_confidence_closed_form():
    r = np.array([0.0, 0.35, 0.7, 0.75, 0.8, 0.9])
    got = ratio_to_confidence(r, max_ratio=0.8, confident_ratio=0.7)
    want = np.array([1.0, 0.95, 0.9, 0.45, 0.0, 0.0])
    np.testing.assert_allclose(got, want, atol=1e-6)
    assert got.dtype == np.float32
    dense = ratio_to_confidence(np.linspace(0, 1, 1001), 0.8, 0.7)
    assert np.all(np.diff(dense) <= 0) and dense.min() >= 0 and dense.max() <= 1


@pytest.mark.parametrize("max_ratio, confident_ratio", [(0.7, 0.8), (0.8, 0.0), (1.2, 0.5)])
def test_ratio_to_confidence_rejects_bad_ratios(max_ratio, confident_ratio):
    with pytest.raises(ValueError, match="confident_ratio"):
        ratio_to_confidence([0.1], max_ratio, confident_ratio)


def test_mutual_ratio_matches_against_loops():
    rng = np.random.default_rng(1)
    d = rng.uniform(0, 1, (30, 25))
    ia, ib, ratio = mutual_ratio_matches(d, max_ratio=0.8)
    want = []
    for i in range(30):
        order = np.argsort(d[i])
        j = order[0]
        r = d[i, order[0]] / d[i, order[1]]
        if np.argmin(d[:, j]) == i and r < 0.8:
            want.append((i, j, r))
    assert len(want) > 0
    np.testing.assert_array_equal(ia, [w[0] for w in want])
    np.testing.assert_array_equal(ib, [w[1] for w in want])
    np.testing.assert_allclose(ratio, [w[2] for w in want])


def test_mutual_ratio_matches_degenerate():
    assert mutual_ratio_matches(np.zeros((5, 1)), 0.8)[0].shape == (0,)   # one candidate: no ratio test
    assert mutual_ratio_matches(np.zeros((0, 4)), 0.8)[0].shape == (0,)
    ia, _, _ = mutual_ratio_matches(np.zeros((3, 3)), 0.8)               # all ties: d2 = 0 never passes
    assert ia.shape == (0,)


def test_hamming_against_bit_counts():
    rng = np.random.default_rng(2)
    a = rng.integers(0, 256, (6, 32), dtype=np.uint8)
    b = rng.integers(0, 256, (5, 32), dtype=np.uint8)
    want = np.array([[sum(bin(x ^ y).count("1") for x, y in zip(ra, rb)) for rb in b] for ra in a])
    np.testing.assert_array_equal(_hamming(a, b), want)


# --- matching ---------------------------------------------------------------------------------

# ORB keypoints sit on its pyramid levels (scale 1.2^k): positions are quantised to ~1.5 px
@pytest.mark.parametrize("name, tolerance_px", [("sift", 1.0), ("orb", 2.0)])
def test_matches_recover_a_known_shift(shifted_pair, name, tolerance_px):
    a, b, shift = shifted_pair
    m = match_pair(a, b, name)
    assert isinstance(m, Matches)
    assert m.keypoints_a.dtype == m.keypoints_b.dtype == m.confidence.dtype == np.float32
    assert m.keypoints_a.shape == m.keypoints_b.shape == (m.num_matches, 2)
    assert np.all((m.confidence > 0) & (m.confidence <= 1))
    confident = m.confidence >= 0.9
    assert confident.sum() >= 20
    error = np.linalg.norm(m.keypoints_b[confident] - m.keypoints_a[confident] - shift, axis=1)
    assert np.mean(error < tolerance_px) > 0.95


def test_colour_and_grey_and_sizes_mix(shifted_pair):
    a, b, shift = shifted_pair
    rgb = np.repeat(a[:, :, None], 3, axis=2)
    rgba = np.concatenate([rgb, np.full_like(a[:, :, None], 255)], axis=2)
    b_float = b[:100, :150].astype(np.float32) / 255      # other size, float, (H, W, 1)
    for image_a in (rgb, rgba):
        m = match_pair(image_a, b_float[:, :, None], "sift")
        confident = m.confidence >= 0.9
        error = np.linalg.norm(m.keypoints_b[confident] - m.keypoints_a[confident] - shift, axis=1)
        assert confident.sum() >= 10 and np.mean(error < 1.0) > 0.9


@pytest.mark.parametrize("name", ["sift", "orb"])
def test_blank_image_gives_zero_matches(shifted_pair, name):
    a, _, _ = shifted_pair
    blank = np.zeros_like(a)
    for pair in ((blank, a), (a, blank), (blank, blank)):
        m = match_pair(*pair, name)
        assert m.num_matches == 0 and m.keypoints_a.shape == (0, 2) and m.confidence.shape == (0,)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((4, 5, 6, 1), np.uint8), "image_b: expected an"),
    (np.zeros((20, 20, 2), np.uint8), "image_b: expected an"),
    (np.full((20, 20), 2.0, np.float32), r"image_b: float images must lie in \[0, 1\]"),
    (np.full((20, 20), np.nan, np.float32), "image_b: image contains NaN"),
    (np.zeros((20, 20), np.int32), "image_b: expected a uint8 or float image"),
    (np.zeros((0, 20), np.uint8), "image_b: empty image"),
])
def test_bad_images_are_refused_by_name(bad, message):
    with pytest.raises(ValueError, match=message):
        match_pair(np.zeros((20, 20), np.uint8), bad, "sift")


def test_matcher_registry():
    assert set(MATCHER_NAMES) == {"sift", "orb", "superpoint+superglue", "disk+lightglue"}
    with pytest.raises(ValueError, match="unknown matcher 'surf'"):
        get_matcher("surf")
    with pytest.raises(ValueError, match="max_keypoints"):
        get_matcher("sift", max_keypoints=0)
    s = get_matcher("orb", max_keypoints=50).settings
    assert s == {"matcher": "orb", "max_keypoints": 50, "max_ratio": 0.85, "confident_ratio": 0.7}


def test_max_keypoints_is_respected(shifted_pair):
    a, _, _ = shifted_pair
    for name in ("sift", "orb"):
        assert get_matcher(name, max_keypoints=25).detect(a).num_keypoints <= 25


# --- quality measures -------------------------------------------------------------------------

def test_sampson_distance_closed_form_for_stereo():
    # rectified stereo: epipolar lines are rows, Sampson distance = |v_a - v_b| / sqrt(2)
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    T_a_b = se3.from_rotation_translation(np.eye(3), np.array([0.5, 0.0, 0.0]))
    F = fundamental_from_pose(T_a_b, K, K)
    rng = np.random.default_rng(3)
    ka = rng.uniform(0, 600, (10, 2))
    dv = rng.uniform(-3, 3, 10)
    kb = np.stack([ka[:, 0] - rng.uniform(0, 50, 10), ka[:, 1] + dv], 1)
    np.testing.assert_allclose(sampson_distance(ka, kb, F), np.abs(dv) / np.sqrt(2), rtol=1e-9)


def test_sampson_distance_zero_for_true_matches():
    K = np.array([[700.0, 0, 600], [0, 700.0, 180], [0, 0, 1]])
    T_a_b = se3.from_rotation_translation(so3.exp(np.array([0.01, -0.03, 0.02])), np.array([0.1, -0.05, 1.0]))
    rng = np.random.default_rng(4)
    points_b = np.stack([rng.uniform(-5, 5, 20), rng.uniform(-2, 2, 20), rng.uniform(5, 40, 20)], 1)
    points_a = points_b @ se3.rotation(T_a_b).T + se3.translation(T_a_b)
    ka = (points_a @ K.T)[:, :2] / points_a[:, 2:]
    kb = (points_b @ K.T)[:, :2] / points_b[:, 2:]
    F = fundamental_from_pose(T_a_b, K, K)
    assert np.max(sampson_distance(ka, kb, F)) < 1e-9
    assert np.min(sampson_distance(ka, kb + np.array([0.0, 2.0]), F)) > 1e-3


def test_sampson_distance_rejects_bad_shapes():
    with pytest.raises(ValueError, match="sampson_distance"):
        sampson_distance(np.zeros((3, 2)), np.zeros((4, 2)), np.eye(3))


def test_sift_on_real_kitti_frames(shared_data):
    frames = shared_data / "kitti_odometry" / "frames_06"
    poses = np.loadtxt(shared_data / "kitti_odometry" / "poses" / "06.txt").reshape(-1, 3, 4)
    T_w = np.tile(np.eye(4), (2, 1, 1))
    T_w[:, :3] = poses[[12, 13]]
    K = np.array([[707.0912, 0, 601.8873], [0, 707.0912, 183.1104], [0, 0, 1]])
    a = cv2.imread(str(frames / "kitti06-12.png"), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(frames / "kitti06-13.png"), cv2.IMREAD_GRAYSCALE)
    m = match_pair(a, b, get_matcher("sift", max_keypoints=1000))
    confident = m.confidence >= 0.9
    d = sampson_distance(m.keypoints_a[confident], m.keypoints_b[confident],
                         fundamental_from_pose(se3.relative(T_w[0], T_w[1]), K, K))
    assert confident.sum() > 100 and np.mean(d < 1.0) > 0.9
