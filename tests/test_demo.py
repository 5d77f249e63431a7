"""``raumvo demo``: its test sequence is long enough for t_err / r_err, and a tiny demo reports
the depth of both checkpoints, writes the depth strip and logs depth in its epoch records.

The tiny demo runs the five stages on a 64x32 world with the smoke config (8 training frames,
12 test frames, 4 steps): the numbers say nothing; the test checks what lands where, and
that the depth numbers are those of ``raumvo_jax.eval.depth_errors`` on the model's depths.
"""

from __future__ import annotations

import json
import pathlib
import sys

import cv2
import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _jax_cache import cache_dir, compilation_cache  # noqa: E402

from raumvo_jax import demo  # noqa: E402
from raumvo_jax.eval import DEPTH_ERRORS, depth_errors  # noqa: E402

TINY = {**demo.DEMO, "image_size": (64, 32), "train_config": "smoke", "train_overrides": [],
        "seconds_per_step": 60.0}


def _heading_change_deg(T_world_cam) -> float:
    forward = T_world_cam[:, :3, 2]  # the camera's z axis in the world (its ground plane is x, y)
    yaw = np.unwrap(np.arctan2(forward[:, 1], forward[:, 0]))
    return float(np.degrees(np.sum(np.abs(np.diff(yaw)))))


def test_the_demos_test_sequence_drives_150_m_with_turns_so_t_err_is_defined():
    from raumvo_jax.data.synthetic import default_route_kind, make_trajectory
    from raumvo_jax.eval import evaluate_sequence, path_distances
    from raumvo_jax.geometry import se3, so3

    index, frames = demo.DEMO["test_sequence"], demo.DEMO["test_frames"]
    # the sequence seed write_sequence derives from the world seed and the index
    seed = int(np.random.SeedSequence([demo.DEMO["seed"], index]).generate_state(1)[0])
    traj, _ = make_trajectory(seed, frames, default_route_kind(index))
    gt = traj.T_world_cam
    assert path_distances(gt)[-1] >= 150.0
    assert _heading_change_deg(gt) >= 90.0
    assert traj.speed.min() > 1.0  # no stop: every pair has motion for the monocular scale
    # a slightly wrong estimate (1 % too long steps, a small yaw bias per frame): real numbers
    rel = np.linalg.inv(gt[:-1]) @ gt[1:]
    rel[:, :3, 3] *= 1.01
    rel = rel @ se3.from_rotation_translation(np.asarray(so3.exp(np.array([0.0, 1e-3, 0.0])))[None], np.zeros((1, 3)))
    metrics = evaluate_sequence(gt, se3.accumulate(rel), align="7dof")
    assert metrics["t_err"] is not None and metrics["r_err"] is not None
    assert metrics["t_err"] > 0 and metrics["r_err"] > 0


def test_depth_strip_puts_both_disparities_on_one_scale():
    gt = np.full((4, 6), 10.0)
    gt[0] = 0.0                      # sky: no ground truth, black in the ground-truth row
    gt[1] = 5.0
    predicted = 2.0 * gt + (gt == 0) * 7.0   # right up to the scale 1/2 (found by the median ratio)
    image = np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3)
    strip = demo.depth_strip(image, predicted, gt)
    assert strip.shape == (12, 6, 3) and strip.dtype == np.uint8
    assert np.array_equal(strip[:4], image)
    assert np.array_equal(strip[4:8][1:], strip[8:][1:])  # the same colours where there is ground truth
    assert np.array_equal(strip[8], np.zeros((6, 3), np.uint8) + strip[8, 0])  # sky: one colour (magma's 0)
    # one colour scale from 0 to the 95th percentile of both: rows at 5 m and 10 m differ
    assert not np.array_equal(strip[5], strip[6])
    with pytest.raises(ValueError, match="no ground-truth depth"):
        demo.depth_strip(image, predicted, np.zeros((4, 6)))


@pytest.fixture(scope="module")
def tiny_demo(tmp_path_factory):
    out = tmp_path_factory.mktemp("demo")
    with compilation_cache(cache_dir(tmp_path_factory)):
        summary = demo.run_demo(out, frames=8, test_frames=12, train_minutes=0.01, progress=False, settings=TINY)
    return out, summary


@pytest.mark.slow
def test_tiny_demo_reports_the_depth_of_both_checkpoints(tiny_demo):
    from raumvo_jax.data import open_kitti_sequence
    from raumvo_jax.odometry import network_frame
    from raumvo_jax.train import load_model

    out, summary = tiny_demo
    record = json.loads((out / "metrics.json").read_text())
    test_name = f"{TINY['test_sequence']:02d}"
    sequence = open_kitti_sequence(str(out / "test_world"), test_name)
    gt = np.stack([sequence.depth(i) for i in range(sequence.num_frames)])
    for label, which in (("Simple-Mono-VO (pose_net)", "simple_mono_vo"), ("RAUM-VO (raumvo)", "raumvo")):
        model = load_model(str(out / "checkpoint"), which)
        pred = np.stack([np.asarray(model.predict_depth(network_frame(sequence.image(i), model.image_size)[None]))[0, ..., 0]
                         for i in range(sequence.num_frames)])
        for scaling in ("median", "sequence_median"):
            expected = depth_errors(gt, pred, scaling=scaling)
            got = summary["depth"][label][scaling]
            for key in DEPTH_ERRORS:
                assert got[key] == pytest.approx(expected[key], rel=1e-5, abs=1e-9), (label, scaling, key)
            assert got["num_images"] == sequence.num_frames
            assert record["depth"][label][scaling]["abs_rel"] == pytest.approx(got["abs_rel"])
    table = (out / "table.md").read_text()
    assert "abs_rel" in table and f"{test_name} RAUM-VO | sequence_median" in table
    assert summary["paths"]["depth strip"] == str(out / "depth_strip.png")


@pytest.mark.slow
def test_tiny_demo_writes_the_strip_at_three_frame_heights(tiny_demo):
    from raumvo_jax.data import open_kitti_sequence

    out, summary = tiny_demo
    strip = cv2.imread(summary["paths"]["depth strip"], cv2.IMREAD_COLOR)
    W, H = TINY["image_size"]
    assert strip.shape == (3 * H, W, 3)
    frame = json.loads((out / "metrics.json").read_text())["depth_strip"]["frame"]
    sequence = open_kitti_sequence(str(out / "test_world"), f"{TINY['test_sequence']:02d}")
    assert np.array_equal(strip[:H, :, ::-1], sequence.image(frame))  # the input on top, as it is


@pytest.mark.slow
def test_tiny_demos_epoch_records_hold_the_depth_errors(tiny_demo):
    out, _ = tiny_demo
    epochs = [json.loads(x) for x in (out / "checkpoint" / "metrics_epochs.jsonl").read_text().splitlines()]
    assert len(epochs) == TINY["epochs"] == 3  # two of phase 1, one of phase 2 (the smoke config evaluates each)
    for record in epochs:
        depth = record["eval"]["depth"]
        assert set(depth) == {"median", "sequence_median", "sequences"}
        assert set(depth["sequences"]) == {"00", "01"}
        for scaling in ("median", "sequence_median"):
            assert 0.0 < depth[scaling]["abs_rel"] and 0.0 <= depth[scaling]["a1"] <= 1.0
            # the mean over the two training sequences, each on the smoke config's eval.max_frames = 6
            # frames (eval.depth_frames = 16 takes them all)
            assert depth[scaling]["abs_rel"] == pytest.approx(
                np.mean([depth["sequences"][n][scaling]["abs_rel"] for n in ("00", "01")]))
            assert depth[scaling]["num_images"] == 12
