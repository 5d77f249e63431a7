"""Real KITTI frames (``../shared/data/kitti_00_first200``): matching and plain F2F must not regress.

Four consecutive pairs of KITTI odometry 00 (a straight start, the straight middle, the right
turn's fastest pair, after the turn), matched at 640x192 (the network's size, to stay quick),
scored against the ground-truth relative pose (confident matches, their fraction within 1 px
Sampson distance, plain F2F's rotation error: ``features.quality``'s measures) and against
OpenCV's five-point with MAGSAC++ on the same matches. The bounds are the measured values of
this machine's run with a margin (docs/notes/issue-23.md, "Real-data test"); skipped without
``../shared``.
"""

from __future__ import annotations

import numpy as np
import pytest

import jax.numpy as jnp

from raumvo_jax import f2f
from raumvo_jax.data import open_kitti_sequence, resize_image
from raumvo_jax.f2f.baselines import five_point
from raumvo_jax.f2f.synthetic import rotation_error_deg
from raumvo_jax.features import get_matcher
from raumvo_jax.features.quality import fundamental_from_pose, sampson_distance
from raumvo_jax.geometry import camera, se3
from raumvo_jax.odometry import pad_matches

PAIRS = (0, 60, 110, 150)  # frames (i, i + 1)
SIZE = (640, 192)
# SIFT at 640x192 measured on these pairs: 373-466 confident matches, 0.981-0.993 within 1 px,
# five-point (MAGSAC) 0.032-0.204 deg (0.204 on pair 0-1, where the ground truth's translation
# direction is 3 deg off the images': the note). Bounds: 80 % of the fewest matches, a third of
# the worst outlier fraction added, 1.5x the worst error (MAGSAC's sampling draws from OpenCV's
# global random state, so the order of calls moves it a little).
SIFT_CONFIDENT_MIN, SIFT_INLIER_MIN, SIFT_FIVE_POINT_MAX_DEG = 300, 0.975, 0.3
# disk+lightglue (sub-pixel) at 640x192 measured on these pairs: 778-833 confident, 0.969-0.992
# within 1 px, plain F2F 0.187 / 0.022 / 0.134 / 0.095 deg (pairs 0 / 60 / 110 / 150), median 0.115;
# the same margins (1.5x on the errors: XLA's float32 sums differ between machines).
CONFIDENT_MIN, INLIER_MIN, F2F_MAX_DEG, F2F_MEDIAN_MAX_DEG = 650, 0.955, 0.28, 0.17


def _pairs(shared_data, matcher_name):
    """Per pair of PAIRS: confident matches, fraction within 1 px Sampson, plain F2F's and
    five-point's rotation errors (deg). F2F solves all pairs in one batch (one compile)."""
    root = shared_data / "kitti_00_first200"
    seq = open_kitti_sequence(root, "00", require_poses=True)
    assert seq.image_size == (1241, 376) and seq.paths[0].endswith("image_0/000000.png")
    K = np.asarray(camera.resize_intrinsics(seq.K, seq.image_size, SIZE), np.float64)
    matcher = get_matcher(matcher_name)
    rows, kept = [], []
    for i in PAIRS:
        a, b = (resize_image(seq.image(k), SIZE) for k in (i, i + 1))
        if not getattr(matcher, "color", False):  # as build_match_cache: gray unless the matcher wants colour
            a, b = a[..., 0], b[..., 0]
        m = matcher.match(matcher.detect(a), matcher.detect(b))
        keep = np.asarray(m.confidence) >= 0.9
        pa, pb = np.asarray(m.keypoints_a, np.float64)[keep], np.asarray(m.keypoints_b, np.float64)[keep]
        T = se3.relative(seq.poses[i], seq.poses[i + 1])
        d = sampson_distance(pa, pb, fundamental_from_pose(T, K, K))
        fp = five_point(pa, pb, K, method="magsac")
        rows.append({"confident": int(keep.sum()), "inlier_fraction": float(np.mean(d < 1.0)),
                     "five_point_error_deg": float(rotation_error_deg(fp.rotation, se3.rotation(T)))})
        kept.append((m, se3.rotation(T)))
    ka, kb, w, _ = pad_matches([m for m, _ in kept], 1024, 0.9)
    Ks = jnp.broadcast_to(jnp.asarray(K, jnp.float32), (len(PAIRS), 3, 3))
    result = f2f.solve_matches(jnp.asarray(ka), jnp.asarray(kb), jnp.asarray(w), Ks,
                               jnp.broadcast_to(jnp.eye(3, dtype=jnp.float32), (len(PAIRS), 3, 3)))
    for row, R, (_, R_gt) in zip(rows, np.asarray(result.rotation, np.float64), kept):
        row["f2f_rotation_error_deg"] = float(rotation_error_deg(R, R_gt))
    return rows


@pytest.mark.slow  # DISK + LightGlue compiled for 640x192: 345 s on the loaded 2-core machine
def test_disk_lightglue_and_plain_f2f_on_real_pairs(shared_data):
    rows = _pairs(shared_data, "disk+lightglue")
    for i, q in zip(PAIRS, rows):
        assert q["confident"] >= CONFIDENT_MIN, (i, q)
        assert q["inlier_fraction"] >= INLIER_MIN, (i, q)
        assert q["f2f_rotation_error_deg"] <= F2F_MAX_DEG, (i, q)
    f2f = np.median([q["f2f_rotation_error_deg"] for q in rows])
    assert f2f <= F2F_MEDIAN_MAX_DEG, rows


def test_sift_on_real_pairs(shared_data):  # 5.6 s on the loaded 2-core machine
    rows = _pairs(shared_data, "sift")
    for i, q in zip(PAIRS, rows):
        assert q["confident"] >= SIFT_CONFIDENT_MIN, (i, q)
        assert q["inlier_fraction"] >= SIFT_INLIER_MIN, (i, q)
        assert q["five_point_error_deg"] <= SIFT_FIVE_POINT_MAX_DEG, (i, q)
