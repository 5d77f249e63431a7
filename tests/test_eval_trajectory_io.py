"""KITTI and TUM trajectory files: round trips, formats, and one-line errors."""

import os
import warnings

import numpy as np
import pytest
from eval_synthetic import drive
from hypothesis import given, settings
from hypothesis import strategies as st

from raumvo_jax.eval import (
    PoseWarning,
    check_rotations,
    motions_from_trajectory,
    read_kitti_poses,
    read_kitti_times,
    read_kitti_trajectory,
    read_tum_poses,
    trajectory_from_motions,
    write_kitti_poses,
    write_tum_poses,
)
from raumvo_jax.geometry import se3, so3


def _random_poses(seed, n):
    rng = np.random.default_rng(seed)
    rot = so3.exp(rng.normal(0.0, 1.5, (n, 3)))
    return se3.from_rotation_translation(rot, rng.normal(0.0, 300.0, (n, 3)))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 40), indexed=st.booleans())
def test_kitti_round_trip(tmp_path_factory, seed, n, indexed):
    path = tmp_path_factory.mktemp("kitti") / "00.txt"
    poses = _random_poses(seed, n)
    frames = np.sort(np.random.default_rng(seed).choice(10 * n, n, replace=False)) if indexed else None
    write_kitti_poses(path, poses, frames=frames)
    back = read_kitti_trajectory(path)
    np.testing.assert_allclose(back.poses, poses, rtol=0, atol=1e-9)
    assert np.array_equal(back.poses, poses)  # %.17g is exact
    np.testing.assert_array_equal(back.frames, frames if indexed else np.arange(n))
    assert len(path.read_text().split("\n")[0].split()) == (13 if indexed else 12)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(1, 40))
def test_tum_round_trip(tmp_path_factory, seed, n):
    path = tmp_path_factory.mktemp("tum") / "traj.tum"
    poses = _random_poses(seed, n)
    stamps = 1341847980.722988 + 0.1 * np.arange(n)
    write_tum_poses(path, poses, stamps)
    back = read_tum_poses(path)
    np.testing.assert_allclose(back.poses, poses, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(back.timestamps, stamps)


def test_tum_layout_matches_quaternion_convention(tmp_path):
    # 90 deg about z, at (1, 2, 3): "t 1 2 3 0 0 sin45 cos45"
    pose = se3.from_rotation_translation(so3.exp(np.array([0.0, 0.0, np.pi / 2])), np.array([1.0, 2.0, 3.0]))[None]
    write_tum_poses(tmp_path / "a.tum", pose, [5.0])
    line = tmp_path.joinpath("a.tum").read_text().splitlines()[1].split()
    np.testing.assert_allclose([float(v) for v in line], [5, 1, 2, 3, 0, 0, np.sqrt(0.5), np.sqrt(0.5)], atol=1e-15)


def test_reads_real_formats(shared_data):
    gt = read_kitti_poses(shared_data / "kitti_odometry" / "poses" / "04.txt")
    assert gt.shape == (271, 4, 4) and gt.dtype == np.float64
    np.testing.assert_array_equal(gt[:, 3], np.broadcast_to([0.0, 0.0, 0.0, 1.0], (271, 4)))
    ex = read_kitti_trajectory(shared_data / "reference_trajectories" / "kitti_odom_eval_example_0" / "09.txt")
    assert ex.frames[0] == 2 and ex.frames[-1] == 1590 and ex.poses.shape == (1589, 4, 4)
    times = read_kitti_times(shared_data / "kitti_odometry" / "times" / "00.txt")
    assert times.shape == (4541,) and times[1] == pytest.approx(0.1037359)


def test_motions_round_trip():
    T = drive(50, seed=1)
    np.testing.assert_allclose(trajectory_from_motions(motions_from_trajectory(T)), T, atol=1e-9)


def _write(tmp_path, text, name="09.txt"):
    path = tmp_path / name
    path.write_text(text)
    return path


ROW = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]) + "\n"


@pytest.mark.parametrize(
    "text, message",
    [
        (ROW + ROW + "1 0 0 0 0 1 0 0 0 0 1\n", r"09\.txt:3: expected 12 or 13 values, got 11"),
        (ROW + ROW.replace("1 0 0 0 0 1", "1 0 nan 0 0 1", 1), r"09\.txt:2: non-finite value 'nan'"),
        (ROW + ROW.replace(" 0\n", " inf\n"), r"09\.txt:2: non-finite value 'inf'"),
        ("", r"09\.txt: empty file"),
        ("\n\n", r"09\.txt: empty file"),
        (ROW + "\n" + ROW, r"09\.txt:2: empty line inside the data"),
        (ROW + "7 " + ROW, r"09\.txt:2: 13 values, but earlier lines have 12"),
        (ROW + ROW.replace("0 0 0 0 1 0", "0 0 x 0 1 0", 1), r"09\.txt:2: not a number: 'x'"),
        ("3 " + ROW + "3 " + ROW, r"09\.txt:2: frame index 3 does not increase"),
        ("1.5 " + ROW, r"09\.txt:1: frame index 1.5 is not a non-negative integer"),
    ],
)
def test_bad_kitti_files_give_one_line_errors(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ValueError, match=message) as info:
        read_kitti_trajectory(path)
    assert "\n" not in str(info.value) and str(path) in str(info.value)


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.txt: no such file"):
        read_kitti_poses(tmp_path / "nope.txt")


def test_nearly_rotation_blocks_warn_with_count(tmp_path):
    poses = drive(20, seed=0)
    poses[[3, 7, 8], 0, 0] *= 1.01  # det off by 1e-2: above ROTATION_TOLERANCE, below the refusal
    poses[12, :3, :3] *= 1.1  # max|R^T R - I| = 0.21 <= ROTATION_REJECT_TOLERANCE
    write_kitti_poses(tmp_path / "a.txt", poses)
    with pytest.warns(PoseWarning, match=r"a\.txt: 4 of 20 pose\(s\) have a rotation block that is not a rotation.*first at pose 3"):
        back = read_kitti_poses(tmp_path / "a.txt")
    np.testing.assert_array_equal(back, poses)  # evaluated as given
    write_kitti_poses(tmp_path / "b.txt", drive(20, seed=0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        read_kitti_poses(tmp_path / "b.txt")


def _with_block(block, rows=slice(5, 6)):
    poses = drive(12, seed=1)
    poses[rows, :3, :3] = block
    return poses


@pytest.mark.parametrize(
    "poses, frames, why",
    [
        (_with_block(np.zeros((3, 3))), None, r"a\.txt:6: rotation block is not a rotation \(det 0 <= 0; 1 such"),
        (_with_block(np.diag([1.0, 1.0, -1.0])), None, r"a\.txt:6: .*\(det -1 <= 0; 1 such"),  # a reflection
        (_with_block(np.ones((3, 3)), slice(2, 5)), None,  # singular
         r"a\.txt:3: rotation block is not a rotation .*; 3 such"),
        (_with_block(1.2 * np.eye(3)), None, r"a\.txt:6: .*max\|R\^T R - I\| = 0\.44 > 0\.25"),
        # 13 columns: the line of the pose, not its frame index
        (_with_block(np.zeros((3, 3))), np.arange(12) * 3 + 7, r"a\.txt:6: rotation block"),
    ],
)
def test_non_rotation_blocks_are_refused_with_file_and_line(tmp_path, poses, frames, why):
    write_kitti_poses(tmp_path / "a.txt", poses, frames=frames)
    with pytest.raises(ValueError, match=why) as info:
        read_kitti_trajectory(tmp_path / "a.txt")
    assert "\n" not in str(info.value) and str(tmp_path / "a.txt") in str(info.value)
    np.testing.assert_array_equal(read_kitti_trajectory(tmp_path / "a.txt", check=False).poses, poses)


def test_check_rotations_refuses_non_finite_arrays():
    poses = drive(4, seed=2)
    poses[2, 1, 1] = np.nan
    with pytest.raises(ValueError, match=r"traj:3: rotation block is not a rotation \(non-finite values"):
        check_rotations(poses, "traj")
    assert check_rotations(drive(4, seed=2), "traj") == 0


def test_tum_errors(tmp_path):
    with pytest.raises(ValueError, match=r"t\.tum:2: expected 8 values, got 7"):
        read_tum_poses(_write(tmp_path, "# header\n0 1 2 3 0 0 0\n", "t.tum"))
    with pytest.raises(ValueError, match=r"t\.tum:1: zero quaternion"):
        read_tum_poses(_write(tmp_path, "0 1 2 3 0 0 0 0\n", "t.tum"))


def test_writes_are_atomic_and_checked(tmp_path):
    path = tmp_path / "x.txt"
    with pytest.raises(ValueError, match=r"'poses' must have shape \(N, 4, 4\)"):
        write_kitti_poses(path, np.zeros((3, 3, 4)))
    bad = drive(3, seed=0)
    bad[1, 0, 0] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        write_tum_poses(path, bad, [0.0, 1.0, 2.0])
    assert os.listdir(tmp_path) == []  # nothing written, no temporary left over
