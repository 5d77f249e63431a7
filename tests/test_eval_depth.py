"""Depth errors (raumvo_jax.eval.depth) against closed forms, hand-computed cases and a loop re-derivation."""

from __future__ import annotations

import math

import numpy as np
import pytest

from raumvo_jax.eval.depth import (
    DEPTH_ERRORS,
    crop_mask,
    depth_errors,
    disparity_image,
    evaluate_depth_sequence,
    format_depth_table,
    predict_depths,
    resize_depth,
)


def _gt(shape=(3, 6, 8), seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform(1.0, 30.0, shape)


# ----------------------------------------------------------------------------- closed forms

@pytest.mark.parametrize("scaling", ["median", "sequence_median", "none"])
def test_a_perfect_prediction_has_no_error(scaling):
    gt = _gt()
    e = depth_errors(gt, gt.copy(), scaling=scaling)
    for name in ("abs_rel", "sq_rel", "rmse", "rmse_log"):
        assert e[name] == pytest.approx(0.0, abs=1e-12)
    assert e["a1"] == e["a2"] == e["a3"] == 1.0
    assert e["scales"] == pytest.approx([1.0] * 3) and e["num_images"] == 3 and e["num_pixels"] == gt.size


def test_twice_the_depth_without_scaling_is_abs_rel_one_and_with_median_scaling_zero():
    gt = _gt()
    none = depth_errors(gt, 2 * gt, scaling="none")
    assert none["abs_rel"] == pytest.approx(1.0)
    assert none["sq_rel"] == pytest.approx(np.mean([np.mean(g) for g in gt]))  # (d - 2d)^2 / d = d
    assert none["rmse_log"] == pytest.approx(math.log(2.0))
    assert none["a1"] == none["a2"] == none["a3"] == 0.0  # ratio 2 > 1.25^3 = 1.953
    assert none["scale_median"] == pytest.approx(0.5) and none["scale_std"] == pytest.approx(0.0)
    med = depth_errors(gt, 2 * gt, scaling="median")
    assert med["abs_rel"] == pytest.approx(0.0, abs=1e-12) and med["a1"] == 1.0
    assert med["scales"] == pytest.approx([0.5, 0.5, 0.5])


def test_sequence_median_uses_one_scale_the_median_of_the_per_image_ratios():
    gt = _gt()
    pred = gt * np.array([2.0, 4.0, 8.0])[:, None, None]  # ratios 1/2, 1/4, 1/8: median 1/4
    seq = depth_errors(gt, pred, scaling="sequence_median")
    assert seq["scales"] == pytest.approx([0.25] * 3) and seq["scale_median"] == pytest.approx(0.25)
    # scaled predictions: gt / 2, gt, 2 gt -> abs_rel 1/2, 0, 1; a1 0, 1, 0; rmse_log ln 2, 0, ln 2
    assert seq["abs_rel"] == pytest.approx(0.5)
    assert seq["a1"] == pytest.approx(1 / 3)
    assert seq["rmse_log"] == pytest.approx(2 * math.log(2.0) / 3)
    # Monodepth2's spread: std of (1/2, 1/4, 1/8) / (1/4) = std(2, 1, 1/2)
    assert seq["scale_std"] == pytest.approx(np.std([2.0, 1.0, 0.5]))
    per_image = depth_errors(gt, pred, scaling="median")
    assert per_image["abs_rel"] == pytest.approx(0.0, abs=1e-12)
    assert per_image["scales"] == pytest.approx([0.5, 0.25, 0.125])


def test_every_error_of_a_hand_computed_image():
    # kept pixels d = 1, 2, 4, 10 with p = 1.2, 3, 7.6, 25 (ratios 1.2, 1.5, 1.9, 2.5);
    # gt 0 (none) and 100 (beyond 80 m) are left out whatever is predicted there
    gt = np.array([[1.0, 2.0, 0.0], [4.0, 10.0, 100.0]])
    pred = np.array([[1.2, 3.0, 9.0], [7.6, 25.0, 1.0]])
    e = depth_errors(gt, pred, scaling="none")
    assert e["abs_rel"] == pytest.approx((0.2 + 0.5 + 0.9 + 1.5) / 4)
    assert e["sq_rel"] == pytest.approx((0.04 / 1 + 1.0 / 2 + 12.96 / 4 + 225.0 / 10) / 4)
    assert e["rmse"] == pytest.approx(math.sqrt((0.04 + 1.0 + 12.96 + 225.0) / 4))
    logs = [math.log(1.2), math.log(1.5), math.log(1.9), math.log(2.5)]
    assert e["rmse_log"] == pytest.approx(math.sqrt(sum(v * v for v in logs) / 4))
    # 1.2 < 1.25; 1.5 < 1.5625; 1.9 < 1.953125; 2.5 passes none
    assert (e["a1"], e["a2"], e["a3"]) == (0.25, 0.5, 0.75)
    assert e["num_pixels"] == 4 and e["images"] == [0] and e["skipped"] == []


def test_predictions_are_clipped_to_the_depth_range_after_scaling():
    gt = np.array([[1.0, 50.0]])
    pred = np.array([[1e-6, 500.0]])  # clipped to 1e-3 and 80
    e = depth_errors(gt, pred, scaling="none")
    assert e["abs_rel"] == pytest.approx(((1 - 1e-3) / 1 + 30 / 50) / 2)
    # median scaling: ratio median(1, 50) / median(1e-6, 500) = 25.5 / 250.0000005, then clipped
    s = 25.5 / ((1e-6 + 500.0) / 2)
    p = np.clip(np.array([1e-6, 500.0]) * s, 1e-3, 80.0)
    med = depth_errors(gt, pred, scaling="median")
    assert med["scales"] == pytest.approx([s])
    assert med["abs_rel"] == pytest.approx(np.mean(np.abs(np.array([1.0, 50.0]) - p) / np.array([1.0, 50.0])))


def test_errors_are_means_over_images_not_over_pixels():
    gt = np.ones((2, 2, 2))
    gt[1, 0, 0] = 0.0  # image 1 keeps 3 pixels
    pred = np.ones((2, 2, 2))
    pred[0] = 2.0  # abs_rel 1 on image 0, 0 on image 1
    e = depth_errors(gt, pred, scaling="none")
    assert e["abs_rel"] == pytest.approx(0.5)  # a pixel mean would give 4/7


def test_an_image_without_ground_truth_is_skipped_and_listed():
    gt = _gt((3, 4, 5))
    gt[1] = 0.0
    e = depth_errors(gt, gt * 2, scaling="none")  # 2 gt <= 60 m: nothing clipped
    assert e["skipped"] == [1] and e["images"] == [0, 2] and e["num_images"] == 2
    assert e["abs_rel"] == pytest.approx(1.0)


# ----------------------------------------------------------------------------- an independent loop re-derivation

def _reference(gt, pred, scaling, lo, hi, crop_rows=None, crop_cols=None):
    """Pixel loops in float64 over Python floats: Eigen et al.'s definitions, Monodepth2's averaging."""
    per_image, ratios, kept = [], [], []
    for g, p in zip(gt, pred):
        d_list, p_list = [], []
        for y in range(g.shape[0]):
            for x in range(g.shape[1]):
                inside = (crop_rows is None or crop_rows[0] <= y < crop_rows[1]) and \
                         (crop_cols is None or crop_cols[0] <= x < crop_cols[1])
                if inside and lo < g[y, x] < hi:
                    d_list.append(float(g[y, x]))
                    p_list.append(float(p[y, x]))
        kept.append((d_list, p_list))
        ratios.append(float(np.median(d_list)) / float(np.median(p_list)))
    seq = sorted(ratios)[len(ratios) // 2]  # odd count: the middle one
    for (d_list, p_list), r in zip(kept, ratios):
        s = {"median": r, "sequence_median": seq, "none": 1.0}[scaling]
        sums = dict.fromkeys(DEPTH_ERRORS, 0.0)
        for d, q in zip(d_list, p_list):
            q = min(max(q * s, lo), hi)
            t = max(d / q, q / d)
            sums["abs_rel"] += abs(d - q) / d
            sums["sq_rel"] += (d - q) ** 2 / d
            sums["rmse"] += (d - q) ** 2
            sums["rmse_log"] += (math.log(d) - math.log(q)) ** 2
            sums["a1"] += t < 1.25
            sums["a2"] += t < 1.25 ** 2
            sums["a3"] += t < 1.25 ** 3
        n = len(d_list)
        row = {k: v / n for k, v in sums.items()}
        row["rmse"] = math.sqrt(row["rmse"])
        row["rmse_log"] = math.sqrt(row["rmse_log"])
        per_image.append(row)
    return {k: sum(r[k] for r in per_image) / len(per_image) for k in DEPTH_ERRORS}


@pytest.mark.parametrize("scaling", ["median", "sequence_median", "none"])
def test_errors_match_a_loop_re_derivation_on_noisy_depths(scaling):
    rng = np.random.default_rng(4)
    gt = rng.uniform(0.5, 90.0, (3, 10, 12))
    gt[rng.random(gt.shape) < 0.3] = 0.0  # holes; some gt > 80 m too
    pred = gt * rng.lognormal(0.3, 0.4, gt.shape) * np.array([0.5, 1.0, 3.0])[:, None, None] + 0.01
    pred[0, 0, 0] = 500.0  # clipped whatever the scale
    e = depth_errors(gt, pred, scaling=scaling, min_depth=1.0, max_depth=80.0)
    ref = _reference(gt, pred, scaling, 1.0, 80.0)
    for k in DEPTH_ERRORS:
        assert e[k] == pytest.approx(ref[k], rel=1e-12), k


def test_crop_errors_match_the_loop_re_derivation():
    rng = np.random.default_rng(5)
    gt = rng.uniform(1.0, 60.0, (3, 37, 124))
    pred = gt * rng.lognormal(0.0, 0.3, gt.shape)
    e = depth_errors(gt, pred, scaling="median", crop="garg")
    # garg on 37 x 124: rows int(15.1) .. int(36.7) = 15 .. 36, columns int(4.46) .. int(119.5) = 4 .. 119
    ref = _reference(gt, pred, "median", 1e-3, 80.0, crop_rows=(15, 36), crop_cols=(4, 119))
    for k in DEPTH_ERRORS:
        assert e[k] == pytest.approx(ref[k], rel=1e-12), k


# ----------------------------------------------------------------------------- crops

@pytest.mark.parametrize("size, crop, rows, cols", [
    ((375, 1242), "garg", (153, 371), (44, 1197)),    # 153.04, 371.96; 44.65, 1197.35
    ((376, 1241), "garg", (153, 372), (44, 1196)),    # 153.45, 372.95; 44.61, 1196.39
    ((375, 1242), "eigen", (124, 342), (44, 1197)),   # 124.66, 342.57; 44.65, 1197.35
    ((370, 1226), "eigen", (122, 337), (44, 1181)),   # 122.99999, 337.99999 (truncated); 44.07, 1181.93
    ((370, 1226), "garg", (151, 366), (44, 1181)),    # 151.0000007, 366.9999993; 44.07, 1181.93
])
def test_crop_index_ranges_for_kitti_sizes(size, crop, rows, cols):
    mask = crop_mask(*size, crop)
    ys, xs = np.nonzero(mask)
    assert (ys.min(), ys.max() + 1) == rows and (xs.min(), xs.max() + 1) == cols
    assert mask.sum() == (rows[1] - rows[0]) * (cols[1] - cols[0])
    assert crop_mask(*size, None).all()


# ----------------------------------------------------------------------------- bad input

@pytest.mark.parametrize("gt, pred, kwargs, message", [
    (np.ones((2, 3)), np.ones((3, 2)), {}, "differ in shape"),
    (np.zeros((2, 3)), np.ones((2, 3)), {}, "no image has ground truth"),
    (np.full((2, 3), 90.0), np.ones((2, 3)), {}, "no image has ground truth"),
    (np.ones((2, 3)), np.array([[1.0, np.nan, 1.0], [1, 1, 1]]), {}, "non-finite"),
    (np.ones((2, 3)), np.array([[1.0, np.inf, 1.0], [1, 1, 1]]), {"scaling": "none"}, "non-finite"),
    (np.array([[1.0, np.nan, 1.0], [1, 1, 1]]), np.ones((2, 3)), {}, "NaN"),
    (np.ones((2, 3)), np.zeros((2, 3)), {}, "median 0"),
    (np.ones((2, 3)), np.ones((2, 3)), {"scaling": "mean"}, "'scaling'"),
    (np.ones((2, 3)), np.ones((2, 3)), {"crop": "kb"}, "'crop'"),
    (np.ones((2, 3)), np.ones((2, 3)), {"min_depth": 5.0, "max_depth": 1.0}, "min_depth"),
    (np.ones(3), np.ones(3), {}, "(N, H, W) or (H, W)"),
])
def test_bad_input_is_one_clear_line(gt, pred, kwargs, message):
    with pytest.raises(ValueError) as info:
        depth_errors(gt, pred, **kwargs)
    assert message in str(info.value) and "\n" not in str(info.value)


# ----------------------------------------------------------------------------- resizing and sequences

def test_resize_depth_resizes_the_disparity_then_inverts():
    depth = np.array([[1.0, 4.0]], np.float32)
    out = resize_depth(depth, (4, 1))
    # bilinear disparity 1, 0.25 at pixel centres -0.25 / 0.25 / 0.75 / 1.25 of the source: 1, 0.8125, 0.4375, 0.25
    assert out == pytest.approx(1.0 / np.array([[1.0, 0.8125, 0.4375, 0.25]]), rel=1e-6)
    np.testing.assert_array_equal(resize_depth(depth, (2, 1)), depth)  # already at the size: unchanged
    with pytest.raises(ValueError, match="> 0"):
        resize_depth(np.zeros((2, 2)), (4, 4))


def _fake_network(images):
    """(B, h, w, 3) -> (B, h, w, 1): depth 1 + 10 * red."""
    return 1.0 + 10.0 * images[..., :1]


def test_predict_depths_batches_a_generator_and_keeps_the_order():
    rng = np.random.default_rng(1)
    frames = rng.random((7, 4, 6, 3)).astype(np.float32)
    calls = []

    def net(x):
        calls.append(len(x))
        return _fake_network(x)

    out = list(predict_depths(net, (f for f in frames), batch_size=3))
    assert calls == [3, 3, 1] and len(out) == 7
    np.testing.assert_allclose(np.stack(out), 1.0 + 10.0 * frames[..., 0])
    with pytest.raises(ValueError, match="'batch_size'"):  # refused at the call, before any frame is read
        predict_depths(net, iter(()), batch_size=0)


def test_evaluate_depth_sequence_is_depth_errors_of_the_resized_predictions():
    rng = np.random.default_rng(2)
    frames = rng.random((5, 4, 6, 3)).astype(np.float32)
    gts = [rng.uniform(1.0, 40.0, (8, 12)) for _ in frames]
    gts[3][:] = 0.0
    out = evaluate_depth_sequence(_fake_network, iter(frames), iter(gts), batch_size=2, crop="eigen")
    pred = np.stack([resize_depth(1.0 + 10.0 * f[..., 0], (12, 8)) for f in frames])
    for scaling in ("median", "sequence_median"):
        ref = depth_errors(np.stack(gts), pred, scaling=scaling, crop="eigen")
        assert out[scaling] == ref
    assert out["median"]["skipped"] == [3]


def test_evaluate_depth_sequence_of_scaled_ground_truth():
    rng = np.random.default_rng(3)
    frames = rng.random((3, 4, 6, 3)).astype(np.float32)
    gts = [2.0 * (1.0 + 10.0 * f[..., 0]) for f in frames]
    out = evaluate_depth_sequence(_fake_network, frames, gts, scalings=("median", "none"))
    assert out["median"]["abs_rel"] == pytest.approx(0.0, abs=1e-6)
    assert out["none"]["abs_rel"] == pytest.approx(0.5, rel=1e-6)  # |2p - p| / 2p


@pytest.mark.parametrize("num_gt, message", [(2, "ground-truth depth maps for more frames"),
                                             (4, "more ground-truth depth maps than the 3 frames")])
def test_evaluate_depth_sequence_refuses_counts_that_differ(num_gt, message):
    frames = np.full((3, 4, 6, 3), 0.5, np.float32)
    with pytest.raises(ValueError, match=message):
        evaluate_depth_sequence(_fake_network, frames, [np.ones((4, 6))] * num_gt)


# ----------------------------------------------------------------------------- pictures and tables

def test_disparity_image_is_monodepth2s_matplotlib_pipeline():
    import matplotlib as mpl
    from matplotlib import cm

    rng = np.random.default_rng(6)
    disp = rng.lognormal(-2.0, 0.8, (9, 14))
    # test_simple.py: Normalize(vmin=min, vmax=95th percentile), magma, rgba[..., :3] * 255 as uint8
    mapper = cm.ScalarMappable(norm=mpl.colors.Normalize(vmin=disp.min(), vmax=np.percentile(disp, 95)), cmap="magma")
    reference = (mapper.to_rgba(disp)[:, :, :3] * 255).astype(np.uint8)
    image = disparity_image(disp)
    np.testing.assert_array_equal(image, reference)
    assert image.dtype == np.uint8 and image.shape == (9, 14, 3)
    flat = disparity_image(np.full((2, 3), 0.5))  # no range: the lowest colour, not NaN
    np.testing.assert_array_equal(flat, disparity_image(np.zeros((2, 3))))


def test_depth_table_has_a_row_per_sequence_and_scaling():
    gt = _gt((3, 4, 5))
    errors = {s: depth_errors(gt, 2 * gt, scaling=s) for s in ("median", "sequence_median")}
    table = format_depth_table({"09": errors, "10": errors})
    lines = table.strip().splitlines()
    assert len(lines) == 6 and lines[0].startswith("| sequence | scaling | abs_rel | sq_rel |")
    assert lines[2] == "| 09 | median | 0.000 | 0.000 | 0.000 | 0.000 | 1.000 | 1.000 | 1.000 | 0.500 | 0.000 | 3 |"


# ----------------------------------------------------------------------------- the depth strip

def test_depth_strip_draws_sparse_points_as_squares_the_nearest_on_top():
    from raumvo_jax.eval.depth import depth_strip

    gt = np.zeros((9, 12))
    gt[4, 3], gt[4, 5], gt[1, 10] = 5.0, 20.0, 10.0   # two points 2 px apart: their 3x3 squares overlap in column 4
    predicted = np.full((9, 12), 4.0)
    image = np.full((9, 12, 3), 7, np.uint8)
    plain = depth_strip(image, predicted, gt)
    wide = depth_strip(image, predicted, gt, point_radius=1)
    assert wide.shape == (27, 12, 3) and np.array_equal(wide[:18], plain[:18])  # frame and prediction unchanged
    black = plain[18, 0]
    lidar, points = wide[18:], plain[18:]
    assert np.array_equal(lidar[3:6, 2:5], np.broadcast_to(points[4, 3], (3, 3, 3)))  # 5 m: the nearest, on top
    assert np.array_equal(lidar[3:6, 5:7], np.broadcast_to(points[4, 5], (3, 2, 3)))
    assert np.array_equal(lidar[0:3, 9:12], np.broadcast_to(points[1, 10], (3, 3, 3)))
    assert np.array_equal(lidar[7:, :], np.broadcast_to(black, (2, 12, 3)))
    assert not np.array_equal(points[4, 3], points[4, 5]) and not np.array_equal(points[4, 3], black)
    with pytest.raises(ValueError, match="point_radius"):
        depth_strip(image, predicted, gt, point_radius=-1)
