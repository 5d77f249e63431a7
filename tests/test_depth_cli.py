"""``raumvo depth``: depth maps, disparity pictures and errors of a checkpoint; bad input refused with one line.

The world and config are test_train_loop's fixtures (8 frames, 64x32, the smoke networks); the
checkpoint is a freshly initialised state saved as a run folder (no training: the command only
needs networks, and what it writes is checked against the model it loads).
"""

from __future__ import annotations

import json
import os
import shutil

import cv2
import jax
import numpy as np
import pytest
import test_train_loop

from raumvo_jax import cli
from raumvo_jax.eval import depth as D

# the training tests' fixtures: their tiny world (8 frames, 64x32) and smoke config
world = test_train_loop.world
config = test_train_loop.config


@pytest.fixture(scope="module")
def run_dir(config, tmp_path_factory):
    from raumvo_jax.train.checkpoint import save_checkpoint, write_run_config
    from raumvo_jax.train.state import create_train_state

    run = tmp_path_factory.mktemp("run")
    write_run_config(run, config)
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    save_checkpoint(run, "raumvo", state, {"epoch": 0})
    return run


@pytest.fixture(scope="module")
def model(run_dir):
    from raumvo_jax.train import load_model

    return load_model(run_dir, "raumvo")


def _run(capsys, *argv):
    code = cli.main(["depth", *map(str, argv), "--no-progress"])
    return code, capsys.readouterr().err


def _expected_depths(model, images, size):
    from raumvo_jax.odometry import network_frame

    frames = np.stack([network_frame(im, model.image_size) for im in images])
    return np.stack([D.resize_depth(d[..., 0], size) for d in np.asarray(model.predict_depth(frames))])


def _sequence(world):
    from raumvo_jax.data import open_kitti_sequence

    return open_kitti_sequence(str(world), "00")


@pytest.mark.slow
def test_data_writes_depths_pictures_and_the_errors_of_both_scalings(world, run_dir, model, tmp_path, capsys):
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--data", world, "--seqs", "00", "--out", out,
                     "--batch-size", 3)
    assert code == 0, err
    seq = _sequence(world)
    images = [seq.image(i) for i in range(seq.num_frames)]
    expected = _expected_depths(model, images, seq.image_size)
    names = sorted(os.listdir(out / "00"))
    assert names == sorted([f"{i:06d}.npy" for i in range(8)] + [f"{i:06d}_disp.png" for i in range(8)])
    written = np.stack([np.load(out / "00" / f"{i:06d}.npy") for i in range(8)])
    assert written.dtype == np.float32 and written.shape == (8, 32, 64)
    np.testing.assert_allclose(written, expected, rtol=1e-5)
    picture = cv2.imread(str(out / "00" / "000003_disp.png"))[..., ::-1]
    np.testing.assert_array_equal(picture, D.disparity_image(1.0 / written[3]))

    report = json.loads((out / "depth_metrics.json").read_text())
    assert report["which"] == "raumvo" and set(report["sequences"]) == {"00"}
    gt = np.stack([seq.depth(i) for i in range(8)])
    for scaling in ("median", "sequence_median"):
        ref = D.depth_errors(gt, written, scaling=scaling)
        got = report["sequences"]["00"][scaling]
        for k in D.DEPTH_ERRORS:
            assert got[k] == pytest.approx(ref[k], rel=1e-6), (scaling, k)
        assert got["num_images"] == 8
    table = (out / "depth_metrics.md").read_text()
    assert "| 00 | median |" in table and "| 00 | sequence_median |" in table
    assert not [e for e in os.listdir(out) if e.startswith(".")]  # no temporary leftovers


def test_images_at_another_size_with_a_gt_folder(world, run_dir, model, tmp_path, capsys):
    seq = _sequence(world)
    images, gts = tmp_path / "cam", tmp_path / "gt"
    images.mkdir()
    gts.mkdir()
    big = []
    for i in range(seq.num_frames):  # 128x64: the network's 64x32 predictions are resized up to these
        im = cv2.resize(seq.image(i), (128, 64), interpolation=cv2.INTER_LINEAR)
        big.append(im)
        cv2.imwrite(str(images / f"f{i}.png"), im[..., ::-1])
        np.save(gts / f"f{i}.npy", np.repeat(np.repeat(seq.depth(i), 2, axis=0), 2, axis=1))
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--images", images, "--gt", gts, "--out", out, "--crop", "garg")
    assert code == 0, err
    written = np.stack([np.load(out / "cam" / f"f{i}.npy") for i in range(seq.num_frames)])
    assert written.shape == (8, 64, 128)
    np.testing.assert_allclose(written, _expected_depths(model, big, (128, 64)), rtol=1e-5)
    gt = np.stack([np.load(gts / f"f{i}.npy") for i in range(seq.num_frames)])
    got = json.loads((out / "depth_metrics.json").read_text())["sequences"]["cam"]["median"]
    assert got["abs_rel"] == pytest.approx(D.depth_errors(gt, written, crop="garg")["abs_rel"], rel=1e-6)


def test_without_ground_truth_only_maps_are_written(world, run_dir, tmp_path, capsys):
    images = tmp_path / "cam"
    shutil.copytree(world / "sequences" / "00" / "image_2", images)
    code, err = _run(capsys, "--checkpoint", run_dir, "--images", images, "--out", tmp_path / "out")
    assert code == 0, err
    assert sorted(os.listdir(tmp_path / "out")) == ["cam"] and len(os.listdir(tmp_path / "out" / "cam")) == 16


def _gt_copy(world, tmp_path):
    gts = tmp_path / "gt"
    shutil.copytree(world / "sequences" / "00" / "depth", gts)
    return gts


@pytest.mark.parametrize("spoil, message", [
    (lambda g: os.remove(g / "000004.npy"), "do not line up (no 000004.npy for frame 000004.png)"),
    (lambda g: np.save(g / "000099.npy", np.ones((32, 64), np.float32)), "do not line up (000099.npy matches no"),
    (lambda g: np.save(g / "000002.npy", np.ones((16, 64), np.float32)), "shape (16, 64)"),
    (lambda g: [np.save(g / e, np.zeros((32, 64), np.float32)) for e in os.listdir(g)], "all invalid"),
    (lambda g: np.save(g / "000001.npy", np.full((32, 64), np.nan, np.float32)), "NaN"),
])
def test_bad_ground_truth_is_one_line_and_nothing_is_written(world, run_dir, tmp_path, capsys, spoil, message):
    gts = _gt_copy(world, tmp_path)
    spoil(gts)
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--data", world, "--seqs", "00", "--gt", gts, "--out", out)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("extra, message", [
    (["--seqs", "00", "00", "--gt", "GT"], "--gt holds the depths of one sequence"),
    (["--seqs", "07"], "sequences/07"),
    (["--seqs", "00", "--batch-size", "0"], "--batch-size"),
    (["--seqs", "00", "--min-depth", "5", "--max-depth", "1"], "--min-depth"),
    (["--seqs", "00", "--which", "simple_mono_vo"], "no 'simple_mono_vo' checkpoint"),
])
def test_bad_options_are_one_line(world, run_dir, tmp_path, capsys, extra, message):
    extra = [str(_gt_copy(world, tmp_path)) if e == "GT" else e for e in extra]
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--data", world, *extra, "--out", out)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_checkpoint_that_is_not_a_run_is_one_line(world, tmp_path, capsys):
    code, err = _run(capsys, "--checkpoint", tmp_path / "nope", "--data", world, "--seqs", "00",
                     "--out", tmp_path / "o")
    assert code == 2 and "checkpoint folder not found" in err


def test_a_failure_midway_leaves_nothing_half_written(world, run_dir, tmp_path, capsys, monkeypatch):
    out = tmp_path / "out"
    (out / "00").mkdir(parents=True)
    (out / "00" / "old.npy").write_bytes(b"kept")  # a previous run's output survives a failed one
    calls = []
    real = D.disparity_image

    def failing(disparity, **kwargs):
        calls.append(1)
        if len(calls) == 5:
            raise ValueError("disk full (simulated)")
        return real(disparity, **kwargs)

    monkeypatch.setattr(D, "disparity_image", failing)
    code, err = _run(capsys, "--checkpoint", run_dir, "--data", world, "--seqs", "00", "--out", out)
    assert code == 2 and "disk full" in err and len(calls) == 5
    assert sorted(os.listdir(out)) == ["00"] and os.listdir(out / "00") == ["old.npy"]


# ---------------------------------------------------------------------------------------------------------------
# --raw: a KITTI raw root, ground truth from the Velodyne scans (data.kitti_raw)

def _raw_root(world, tmp_path):
    """Two dates: 3 frames of 64x32 (the world's) and 2 of 80x40, random Velodyne scans."""
    import test_data_kitti_raw as R

    root = tmp_path / "raw"
    seq = _sequence(world)
    rng = np.random.default_rng(1)
    for date, drive, size, frames in [("2011_09_26", "2011_09_26_drive_sfnd_sync", (64, 32), (0, 10, 20)),
                                      ("2011_09_28", "2011_09_28_drive_0001_sync", (80, 40), (5, 6))]:
        R._write_calib(root / date, size=size)
        (root / date / drive / "image_02" / "data").mkdir(parents=True)
        (root / date / drive / "velodyne_points" / "data").mkdir(parents=True)
        for i, k in enumerate(frames):
            im = cv2.resize(seq.image(i), size, interpolation=cv2.INTER_LINEAR)
            cv2.imwrite(str(root / date / drive / "image_02" / "data" / f"{k:010d}.png"), im[..., ::-1])
            points = rng.uniform([1, -15, -8, 0], [40, 15, 2, 1], size=(4000, 4)).astype(np.float32)
            points.tofile(root / date / drive / "velodyne_points" / "data" / f"{k:010d}.bin")
    return root


def _raw_expected(root, folder, frames, model, velodyne_depth=True):
    from raumvo_jax.data import open_kitti_raw_drive

    drive = open_kitti_raw_drive(root, folder, frames=frames)
    images = [drive.sequence.image(i) for i in range(len(frames))]
    gts = [drive.lidar_depth(i, velodyne_depth=velodyne_depth).astype(np.float32) for i in range(len(frames))]
    return _expected_depths(model, images, drive.sequence.image_size), gts


@pytest.mark.slow
def test_raw_split_is_scored_as_one_set_against_the_lidar_depth(world, run_dir, model, tmp_path, capsys):
    root = _raw_root(world, tmp_path)
    split = tmp_path / "eigen_test.txt"
    split.write_text("2011_09_26/2011_09_26_drive_sfnd_sync 0000000010 l\n2011_09_28/2011_09_28_drive_0001_sync 6 l\n"
                     "2011_09_26/2011_09_26_drive_sfnd_sync 0000000000 l\n")
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--raw", root, "--split", split, "--out", out)
    assert code == 0, err
    assert sorted(os.listdir(out)) == ["2011_09_26_drive_sfnd_sync", "2011_09_28_drive_0001_sync",
                                       "depth_metrics.json", "depth_metrics.md"]
    pred_a, gt_a = _raw_expected(root, "2011_09_26/2011_09_26_drive_sfnd_sync", [10, 0], model)
    pred_b, gt_b = _raw_expected(root, "2011_09_28/2011_09_28_drive_0001_sync", [6], model)
    written_a = [np.load(out / "2011_09_26_drive_sfnd_sync" / f"{k:010d}.npy") for k in (10, 0)]
    np.testing.assert_allclose(np.stack(written_a), pred_a, rtol=1e-5)
    assert np.load(out / "2011_09_28_drive_0001_sync" / "0000000006.npy").shape == (40, 80)
    report = json.loads((out / "depth_metrics.json").read_text())
    assert report["crop"] == "garg" and report["lidar_depth"] == "velodyne" and set(report["sequences"]) == {"eigen_test"}
    # grouped by drive (in the order they first appear), each drive's frames in file order
    ref = D.sequence_depth_errors([*pred_a, *pred_b], [*gt_a, *gt_b], crop="garg")
    for scaling in ("median", "sequence_median"):
        got = report["sequences"]["eigen_test"][scaling]
        assert got["num_images"] == 3 and got["num_pixels"] == ref[scaling]["num_pixels"] > 30
        for k in D.DEPTH_ERRORS:
            assert got[k] == pytest.approx(ref[scaling][k], rel=1e-6), (scaling, k)
    assert "| eigen_test | median |" in (out / "depth_metrics.md").read_text()


def test_raw_root_without_a_split_scores_every_drive_with_the_camera_depth(world, run_dir, model, tmp_path, capsys):
    root = _raw_root(world, tmp_path)
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--raw", root, "--lidar-depth", "camera", "--crop", "none",
                     "--out", out)
    assert code == 0, err
    report = json.loads((out / "depth_metrics.json").read_text())
    assert set(report["sequences"]) == {"2011_09_26_drive_sfnd_sync", "2011_09_28_drive_0001_sync"}
    assert report["crop"] is None and report["lidar_depth"] == "camera"
    pred, gts = _raw_expected(root, "2011_09_28/2011_09_28_drive_0001_sync", [5, 6], model, velodyne_depth=False)
    got = report["sequences"]["2011_09_28_drive_0001_sync"]["median"]
    assert got["abs_rel"] == pytest.approx(D.depth_errors(np.stack(gts), pred)["abs_rel"], rel=1e-6)


@pytest.mark.parametrize("extra, message", [
    (["--split", "SPLIT"], "--split belongs to --raw"),
    (["--lidar-depth", "camera"], "--lidar-depth belongs to --raw"),
])
def test_raw_options_without_raw_are_one_line(world, run_dir, tmp_path, capsys, extra, message):
    extra = [str(tmp_path / "s.txt") if e == "SPLIT" else e for e in extra]
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--data", world, "--seqs", "00", *extra, "--out", out)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.parametrize("extra, split_text, message", [
    (["--seqs", "00"], None, "--seqs belongs to --data / --images"),
    (["--split", "SPLIT"], "2011_09_26/2011_09_26_drive_sfnd_sync 0000000010\n", "eigen_test.txt:1: expected"),
    (["--split", "SPLIT"], "2011_09_26/2011_09_26_drive_sfnd_sync 0000000030 l\n", "0000000030.png"),
    (["--split", "SPLIT"], "2011_09_26/2011_09_26_drive_sfnd_sync 10 r\n", "image_03/data"),
])
def test_bad_raw_input_is_one_line_and_nothing_is_written(world, run_dir, tmp_path, capsys, extra, split_text,
                                                          message):
    root = _raw_root(world, tmp_path)
    split = tmp_path / "eigen_test.txt"
    if split_text is not None:
        split.write_text(split_text)
    extra = [str(split) if e == "SPLIT" else e for e in extra]
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--raw", root, *extra, "--out", out)
    assert code == 2 and message in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


@pytest.mark.slow
def test_raw_on_the_real_sample(shared_data, run_dir, model, tmp_path, capsys):
    root = shared_data / "kitti_raw"
    split = tmp_path / "sample.txt"
    split.write_text("2011_09_26/2011_09_26_drive_sfnd_sync 0000000020 l\n2011_09_26/2011_09_26_drive_sfnd_sync "
                     "0000000070 l\n")
    out = tmp_path / "out"
    code, err = _run(capsys, "--checkpoint", run_dir, "--raw", root, "--split", split, "--out", out)
    assert code == 0, err
    pred, gts = _raw_expected(root, "2011_09_26/2011_09_26_drive_sfnd_sync", [20, 70], model)
    written = np.stack([np.load(out / "2011_09_26_drive_sfnd_sync" / f"{k:010d}.npy") for k in (20, 70)])
    assert written.shape == (2, 375, 1242)
    np.testing.assert_allclose(written, pred, rtol=1e-5)
    got = json.loads((out / "depth_metrics.json").read_text())["sequences"]["sample"]["median"]
    ref = D.depth_errors(np.stack(gts), written, crop="garg")
    assert got["num_pixels"] == ref["num_pixels"] > 10000  # the LiDAR points inside the Garg crop, 1e-3..80 m
    assert got["abs_rel"] == pytest.approx(ref["abs_rel"], rel=1e-6)


# ----------------------------------------------------------------------------- issue 22

@pytest.mark.slow
def test_full_disk_is_one_line_naming_the_file_and_leaves_no_folder(run_dir, world, tmp_path):
    """A 64x32 depth map (8.3 kB) past a 3000-byte file limit: EFBIG through the atomic writer
    (``np.save`` said "N requested and M written", no path, and left ``--out``)."""
    from _os_errors import CLI, run_with_file_size_limit

    out = tmp_path / "out"
    done = run_with_file_size_limit(3000, CLI, "depth", "--checkpoint", run_dir, "--data", world, "--seqs", "00",
                                    "--out", out, "--no-progress")
    # JAX's own compilation cache meets the limit too: its warning is one line of its own
    err = [line for line in done.stderr.strip().splitlines() if not line.startswith("raumvo depth: warning: ")]
    assert done.returncode == 2 and len(err) == 1, done.stderr
    assert err[0].startswith(f"raumvo depth: error: cannot write {out / '00'}{os.sep}"), err[0]
    assert err[0].endswith(".npy: File too large"), err[0]
    assert not out.exists()


def test_a_run_folder_of_another_network_is_one_line_and_nothing_after(run_dir, world, tmp_path):
    """config.json edited to another network size: one line naming the checkpoint and the array,
    no orbax traceback (there were four "Event loop is closed" ones at exit)."""
    import subprocess
    import sys

    other = tmp_path / "other"
    shutil.copytree(run_dir, other)
    saved = json.loads((other / "config.json").read_text())
    saved["model"]["width_divisor"] = 4
    (other / "config.json").write_text(json.dumps(saved))
    done = subprocess.run([sys.executable, "-m", "raumvo_jax.cli", "depth", "--checkpoint", str(other), "--data",
                           str(world), "--seqs", "00", "--out", str(tmp_path / "out"), "--no-progress"],
                          capture_output=True, text=True, timeout=300, env={**os.environ, "RAUMVO_DEBUG": ""})
    step = other.absolute() / "checkpoints" / "raumvo" / "0"
    assert done.returncode == 2
    assert done.stderr.strip().splitlines() == [
        f"raumvo depth: error: {step}: 'raumvo' checkpoint: batch_stats.depth.encoder.bn1.mean holds shape (8,), "
        f"the run's config.json describes (16,): another network (config model.*) than the one saved"]
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("damage", ["state", "meta", "data"])
def test_damaged_checkpoints_are_one_line(run_dir, world, tmp_path, capsys, damage):
    """An item or the array data of a checkpoint deleted: one line naming the step's folder, the
    kind and what is missing (a missing ``state`` gave 34 lines)."""
    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    step = run.absolute() / "checkpoints" / "raumvo" / "0"
    if damage == "data":
        for data in (step / "state").glob("ocdbt.process_*/d/*"):
            data.unlink()
    else:
        shutil.rmtree(step / damage)
    code, err = _run(capsys, "--checkpoint", run, "--data", world, "--seqs", "00", "--out", tmp_path / "out")
    lines = err.strip().splitlines()
    assert code == 2 and len(lines) == 1, err
    expected = {"state": f"its 'state' item is missing (no folder {step / 'state'})",
                "meta": f"its 'meta' item is missing (no folder {step / 'meta'})",
                "data": "cannot be read (a file of state/ocdbt.process_*/d/ is missing or damaged)"}[damage]
    assert lines[0].startswith(f"raumvo depth: error: {step}: damaged 'raumvo' checkpoint: "), lines[0]
    assert lines[0].endswith(expected), lines[0]
    assert not (tmp_path / "out").exists()
