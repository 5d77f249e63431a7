"""KITTI metrics: published numbers, a loop reference, and invariance properties."""

import warnings

import numpy as np
import pytest
from eval_synthetic import drive, perturb, reference_metrics
from hypothesis import given, settings
from hypothesis import strategies as st

from raumvo_jax.eval import (
    ALIGNMENTS,
    EvaluationNotice,
    evaluate,
    evaluate_sequence,
    evaluate_sequence_detailed,
    path_distances,
    read_kitti_poses,
    read_kitti_trajectory,
)
from raumvo_jax.eval.kitti_metrics import affine_inverse
from raumvo_jax.geometry import se3, so3

KEYS = ("t_err", "r_err", "ate", "rpe_trans", "rpe_rot")

# kitti-odom-eval's author's printout for result/example_0 with --align 7dof
# (reference_trajectories/kitti_odom_eval_example_0/published_output_screenshot.png).
PUBLISHED_EXAMPLE_0 = {
    "09": (2.884112511407129, 0.24905618674615418, 8.38661922878607, 0.34341307706920193, 0.0633886066529585),
    "10": (3.297839536933298, 0.3045899519453301, 6.630158107185018, 0.04735256371856307, 0.06626404673816236),
}
# The same to the three decimals the data README (and the tool's result.txt) give.
README_EXAMPLE_0 = {"09": (2.884, 0.249, 8.387, 0.343, 0.063), "10": (3.298, 0.305, 6.630, 0.047, 0.066)}


@pytest.mark.parametrize("seq", ["09", "10"])
def test_kitti_odom_eval_example_0_published_printout(shared_data, seq):
    gt = read_kitti_poses(shared_data / "kitti_odometry" / "poses" / f"{seq}.txt")
    pred = read_kitti_trajectory(shared_data / "reference_trajectories" / "kitti_odom_eval_example_0" / f"{seq}.txt")
    m = evaluate_sequence(gt, pred.poses, "7dof", frames=pred.frames)
    ours = [m[k] for k in KEYS]
    assert [round(v, 3) for v in ours] == list(README_EXAMPLE_0[seq])
    # Every digit of the screenshot, to 1e-10 relative (observed 1e-15..1e-11: RPE angles
    # of ~1e-3 rad amplify rounding in the trace), except seq 10's RPE (deg):
    # 0.0662640647 here and in a loop transcription of the tool's current code,
    # 0.0662640467 in the screenshot (2.7e-7 relative; see kitti_metrics docstring).
    for key, value, published in zip(KEYS, ours, PUBLISHED_EXAMPLE_0[seq]):
        rtol = 3e-7 if (seq, key) == ("10", "rpe_rot") else 1e-10
        assert value == pytest.approx(published, rel=rtol, abs=0.0), key


def test_orb_slam2_stereo_00_paper_numbers(shared_data):
    gt = read_kitti_poses(shared_data / "kitti_odometry" / "poses" / "00.txt")
    pred = read_kitti_poses(shared_data / "reference_trajectories" / "evo_kitti00" / "KITTI_00_ORB.txt")
    m = evaluate_sequence(gt, pred, "none")
    assert f"{m['t_err']:.2f}" == "0.70"
    assert f"{m['r_err']:.2f}" == "0.25"
    assert m["frames"] == 4541 and m["scale"] == 1.0


@pytest.mark.parametrize("align", ALIGNMENTS)
def test_matches_loop_reference_with_subrange_and_gaps(align):
    gt = drive(420, seed=3)
    est = perturb(gt, seed=4)
    # A prediction that starts late, ends early and skips frames (13-column files allow it).
    frames = np.setdiff1d(np.arange(7, 401), [55, 56, 57, 200])
    ours = evaluate_sequence(gt, est[frames] * 1.0, align, frames=frames)
    ref = reference_metrics(gt, est[frames], frames, align)
    assert ours["segments"] == ref["segments"] > 20
    for key in KEYS:
        assert ours[key] == pytest.approx(ref[key], rel=1e-11, abs=1e-13), key
    for length, (t, r, count) in ref["per_length"].items():
        got = ours["per_length"][length]
        assert got["segments"] == count
        if count:
            assert got["t_err"] == pytest.approx(t, rel=1e-11) and got["r_err"] == pytest.approx(r, rel=1e-11)
        else:
            assert got["t_err"] is None and got["r_err"] is None


def test_segment_end_rule_on_a_straight_line():
    # 1 m per frame along z: dist[k] = k exactly; a 100 m segment from frame 0 ends at
    # frame 101 (first with dist > 100), not 100. An estimate that is exact except for one
    # displaced pose reveals which end frames were used.
    n = 260
    gt = se3.from_rotation_translation(np.broadcast_to(np.eye(3), (n, 3, 3)), np.stack([np.zeros(n), np.zeros(n), np.arange(n, dtype=float)], -1))
    np.testing.assert_array_equal(path_distances(gt), np.arange(n, dtype=float))
    est = gt.copy()
    est[101, 0, 3] += 1.0  # only segments ending (or starting) at frame 101 see an error
    ev = evaluate_sequence_detailed(gt, est, "none")
    hit = ev.segment_t_err > 0
    # starts 0..150 step 10 for 100 m, 0..50 for 200 m; only the 100 m segment from 0 ends at 101
    assert ev.segment_first[hit].tolist() == [0] and ev.segment_length[hit].tolist() == [100]
    assert ev.segment_t_err[hit][0] == pytest.approx(0.01)
    assert sorted(zip(ev.segment_first.tolist(), ev.segment_length.tolist()))[:3] == [(0, 100), (0, 200), (10, 100)]
    assert ev.metrics["segments"] == len(range(0, n - 101, 10)) + len(range(0, n - 201, 10))


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000), rotvec=st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       shift=st.lists(st.floats(-500.0, 500.0), min_size=3, max_size=3), scale=st.floats(0.05, 40.0))
def test_invariances(seed, rotvec, shift, scale):
    gt = drive(240, seed=seed)
    # ground truth against itself: zero (r_err and rpe_rot up to arccos's floor, ~2e-8 rad)
    moved = se3.from_rotation_translation(so3.exp(np.asarray(rotvec)), np.asarray(shift))[None] @ gt
    scaled = gt.copy()
    scaled[:, :3, 3] *= scale
    for align in ALIGNMENTS:
        for name, est in (("itself", gt), ("rigidly moved", moved)):
            m = evaluate_sequence(gt, est, align)
            assert m["t_err"] < 1e-9 and m["rpe_trans"] < 1e-9, (name, align, m)
            assert m["r_err"] < 2e-5 and m["rpe_rot"] < 2e-5, (name, align, m)
            assert m["ate"] < 1e-8, (name, align, m)
    for align in ("7dof", "scale", "scale_7dof"):
        m = evaluate_sequence(gt, scaled, align)
        assert m["scale"] == pytest.approx(1.0 / scale, rel=1e-9)
        assert m["t_err"] < 1e-9 and m["ate"] < 1e-8 and m["rpe_trans"] < 1e-9 and m["r_err"] < 2e-5, (align, m)
    # ... and the scaled copy is NOT zero without a scale fit (the test can fail)
    if abs(scale - 1.0) > 0.01:
        assert evaluate_sequence(gt, scaled, "6dof")["t_err"] > 0.1


def test_estimate_errors_grow_with_noise():
    gt = drive(300, seed=11)
    small = evaluate_sequence(gt, perturb(gt, 1, 1e-4, 1e-3))
    large = evaluate_sequence(gt, perturb(gt, 1, 1e-3, 1e-2))
    for key in KEYS:
        assert large[key] > 3 * small[key] > 0, key


def test_short_sequence_has_no_segment_and_says_so():
    gt = drive(50, seed=0)  # ~60 m
    with pytest.warns(EvaluationNotice, match="no segment of 100 m"):
        m = evaluate_sequence(gt, perturb(gt, 2))
    assert m["t_err"] is None and m["r_err"] is None and m["segments"] == 0 and m["ate"] > 0


def test_evaluate_averages_and_shape():
    gts = {s: drive(200, seed=i) for i, s in enumerate(["00", "04", "09"])}
    preds = {s: perturb(g, 7) for s, g in gts.items()}
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = evaluate(gts, preds, "7dof")
    assert set(out) == {"align", "sequences", "train_avg", "total_avg"} and out["align"] == "7dof"
    for s in gts:
        assert {"t_err", "r_err", "ate", "rpe_trans", "rpe_rot", "frames", "length_m"} <= set(out["sequences"][s])
    for key in KEYS:
        assert out["train_avg"][key] == pytest.approx(np.mean([out["sequences"][s][key] for s in ("00", "04")]))
        assert out["total_avg"][key] == pytest.approx(np.mean([out["sequences"][s][key] for s in gts]))
    assert out["total_avg"]["frames"] == 600
    assert evaluate({"09": gts["09"]}, {"09": preds["09"]})["train_avg"] is None


def test_bad_arguments():
    gt = drive(30, seed=0)
    with pytest.raises(ValueError, match="unknown alignment 'sim3'"):
        evaluate_sequence(gt, gt, "sim3")
    with pytest.raises(ValueError, match="prediction has 31 poses, the ground truth only 30"):
        evaluate_sequence(gt, np.concatenate([gt, gt[:1]]))
    bad = gt.copy()
    bad[3, 0, 3] = np.nan
    with pytest.raises(ValueError, match="'T_w_pred' holds non-finite"):
        evaluate_sequence(gt, bad)
    with pytest.raises(ValueError, match="outside the ground truth"):
        evaluate_sequence(gt, gt[:5], frames=np.arange(26, 31))
    with pytest.raises(ValueError, match="no ground truth for sequence"):
        evaluate({"00": gt}, {"01": gt})


def test_affine_inverse_is_the_general_inverse():
    rng = np.random.default_rng(0)
    T = se3.from_rotation_translation(so3.exp(rng.normal(size=(64, 3))), rng.normal(0.0, 100.0, (64, 3)))
    T[:, :3, :3] += rng.normal(0.0, 1e-3, (64, 3, 3))  # not orthonormal: R^T is no longer the inverse
    inv = affine_inverse(T)
    np.testing.assert_allclose(inv, np.linalg.inv(T), rtol=0, atol=1e-12)
    assert np.abs(se3.inverse(T) - np.linalg.inv(T)).max() > 1e-4
    gt = drive(30, seed=0)
    bad = gt.copy()
    bad[4, 3, 0] = 1.0
    with pytest.raises(ValueError, match=r"last row is not \[0, 0, 0, 1\]"):
        evaluate_sequence(gt, bad)
