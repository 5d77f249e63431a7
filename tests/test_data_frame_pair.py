"""data.read_frame_pair: two frames, their true motion (pose file or stereo baseline), intrinsics."""

import cv2
import numpy as np
import pytest

from raumvo_jax.data import DataError, read_frame_pair
from raumvo_jax.geometry import so3


def _pose_line(T):
    return " ".join(f"{v:.17g}" for v in T[:3].reshape(-1)) + "\n"


@pytest.fixture
def rig(tmp_path):
    """Two 40x24 images (one grey, one colour), a calib.txt (fx 50, baseline 0.5 m) and 3 poses."""
    rng = np.random.default_rng(0)
    grey = rng.integers(0, 256, (24, 40), np.uint8)
    colour = rng.integers(0, 256, (24, 40, 3), np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), grey)
    cv2.imwrite(str(tmp_path / "b.png"), colour)
    P0 = "50 0 19.5 0 0 50 11.5 0 0 0 1 0"
    P1 = "50 0 19.5 -25 0 50 11.5 0 0 0 1 0"  # -b fx: b = 0.5 m
    (tmp_path / "calib.txt").write_text(f"P0: {P0}\nP1: {P1}\n")
    T = np.tile(np.eye(4), (3, 1, 1))
    T[1, :3, :3] = so3.exp(np.array([0.01, -0.02, 0.03]))
    T[1, :3, 3] = [0.1, -0.05, 1.2]
    T[2, :3, 3] = [0.3, 0.0, 2.5]
    (tmp_path / "poses.txt").write_text("".join(_pose_line(t) for t in T))
    return tmp_path, grey, colour, T


def test_temporal_pair_motion_intrinsics_and_images(rig):
    root, grey, colour, T = rig
    a, b, T_a_b, K = read_frame_pair(root / "a.png", root / "b.png", root / "calib.txt", poses=root / "poses.txt",
                                     frames=(1, 2))
    np.testing.assert_array_equal(a, np.repeat(grey[..., None], 3, axis=2))  # grey into three channels
    np.testing.assert_array_equal(b, colour[..., ::-1])  # written as BGR, returned RGB
    np.testing.assert_allclose(T_a_b, np.linalg.inv(T[1]) @ T[2], rtol=0, atol=1e-14)
    np.testing.assert_array_equal(K, [[50, 0, 19.5], [0, 50, 11.5], [0, 0, 1]])
    assert T_a_b.dtype == K.dtype == np.float64


def test_stereo_pair_and_resize(rig):
    root, _, _, _ = rig
    a, b, T_a_b, K = read_frame_pair(root / "a.png", root / "b.png", root / "calib.txt", size=(20, 12))
    expected = np.eye(4)
    expected[0, 3] = 0.5  # the right camera: 0.5 m along +x
    np.testing.assert_array_equal(T_a_b, expected)
    assert a.shape == b.shape == (12, 20, 3)
    # half the size: f halves, pixel centres (c + 0.5) / 2 - 0.5
    np.testing.assert_allclose(K, [[25, 0, 9.5], [0, 25, 5.5], [0, 0, 1]], rtol=0, atol=1e-12)


def test_bad_inputs_name_the_file_or_argument(rig):
    root, _, _, _ = rig
    with pytest.raises(DataError, match="missing.png"):
        read_frame_pair(root / "missing.png", root / "b.png", root / "calib.txt")
    with pytest.raises(ValueError, match="poses and frames together"):
        read_frame_pair(root / "a.png", root / "b.png", root / "calib.txt", frames=(0, 1))
    with pytest.raises(DataError, match="poses.txt: has 3 poses"):
        read_frame_pair(root / "a.png", root / "b.png", root / "calib.txt", poses=root / "poses.txt", frames=(1, 3))
    (root / "mono.txt").write_text((root / "calib.txt").read_text().splitlines()[0] + "\n")
    with pytest.raises(ValueError, match="mono.txt: no line 'P1:'"):
        read_frame_pair(root / "a.png", root / "b.png", root / "mono.txt")


def test_kitti06_stereo_baseline(shared_data):
    """The real left / right pair: 379.8145 / 707.0912 = 0.537 m (../shared/data's README)."""
    kitti = shared_data / "kitti_odometry"
    frames = kitti / "frames_06"
    _, _, T_a_b, K = read_frame_pair(frames / "kitti06-12.png", frames / "kitti06-12-R.png",
                                     kitti / "calib" / "06_calib.txt")
    np.testing.assert_allclose(T_a_b[0, 3], 379.8145 / 707.0912, rtol=1e-12)
    np.testing.assert_allclose(K[0, 0], 707.0912)
