"""Readers: KITTI layout and plain image folders, and their one-line errors on bad input."""

import os
import shutil

import cv2
import numpy as np
import pytest

from raumvo_jax.data import DataError, image_size_of, open_image_folder, open_kitti_sequence, open_split, read_intrinsics
from raumvo_jax.data.synthetic import _calib_text, kitti_like_intrinsics, poses_text
from raumvo_jax.geometry import CalibrationError


def make_kitti(root, name="00", n=6, size=(40, 12), poses=True, times=True, camera="image_2", ext=".png"):
    """A tiny KITTI tree written by hand (independent of the synthetic writer)."""
    seq = os.path.join(root, "sequences", name)
    os.makedirs(os.path.join(seq, camera), exist_ok=True)
    rng = np.random.default_rng(0)
    for i in range(n):
        img = rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8)
        cv2.imwrite(os.path.join(seq, camera, f"{i:06d}{ext}"), img)
    K = kitti_like_intrinsics(size)
    with open(os.path.join(seq, "calib.txt"), "w") as f:
        f.write(_calib_text(K))
    if times:
        with open(os.path.join(seq, "times.txt"), "w") as f:
            f.write("".join(f"{i / 10:.6e}\n" for i in range(n)))
    if poses:
        os.makedirs(os.path.join(root, "poses"), exist_ok=True)
        T = np.tile(np.eye(4), (n, 1, 1))
        T[:, 2, 3] = np.arange(n) * 1.0
        with open(os.path.join(root, "poses", f"{name}.txt"), "w") as f:
            f.write(poses_text(T))
    return seq, K


def test_kitti_reader(tmp_path):
    root = str(tmp_path)
    seq_dir, K = make_kitti(root, n=7)
    s = open_kitti_sequence(root, "00")
    assert s.num_frames == 7 and s.image_size == (40, 12)
    np.testing.assert_allclose(s.K, K, rtol=1e-10)
    assert s.poses.shape == (7, 4, 4) and s.times.shape == (7,)
    assert s.image(3).shape == (12, 40, 3)
    np.testing.assert_array_equal(s.image(3), cv2.imread(s.image_path(3))[..., ::-1])
    np.testing.assert_allclose(s.relative_pose(1, 2)[2, 3], 1.0)
    s2 = open_kitti_sequence(root, "00", stride=3)
    assert s2.num_frames == 3 and list(s2.frame_ids) == [0, 3, 6]
    np.testing.assert_allclose(s2.poses[:, 2, 3], [0, 3, 6])
    np.testing.assert_allclose(s2.times, [0.0, 0.3, 0.6])
    assert open_split(root, "train")[0].name == "00"


def test_kitti_gray_camera_uses_p0(tmp_path):
    root = str(tmp_path)
    make_kitti(root, camera="image_0")
    s = open_kitti_sequence(root, "00", camera="image_0")
    assert s.image(0).shape == (12, 40, 3)


def test_kitti_default_camera(tmp_path):
    # KITTI's gray-only download (data_odometry_gray) has image_0 and image_1: the default is
    # image_0 there, and image_2 (the left colour camera) wherever it exists.
    gray, both = str(tmp_path / "gray"), str(tmp_path / "both")
    make_kitti(gray, camera="image_0")
    make_kitti(gray, camera="image_1")
    assert "/image_0/" in open_kitti_sequence(gray, "00").paths[0].replace(os.sep, "/")
    make_kitti(both, camera="image_0")
    make_kitti(both, camera="image_2")
    assert "/image_2/" in open_kitti_sequence(both, "00").paths[0].replace(os.sep, "/")
    assert "/image_0/" in open_split(gray, "train")[0].paths[0].replace(os.sep, "/")


@pytest.mark.parametrize("case", ["no_seq", "no_images", "truncated", "sizes", "no_p_line", "poses_count",
                                  "times_count", "short", "stride", "bad_pose_line", "bad_calib"])
def test_kitti_bad_input(tmp_path, case):
    root = str(tmp_path)
    seq, _ = make_kitti(root, n=5)
    img_dir = os.path.join(seq, "image_2")
    name, kwargs = "00", {}
    if case == "no_seq":
        name, match, exc = "07", "sequences/07", FileNotFoundError
    elif case == "no_images":
        shutil.rmtree(img_dir)
        match, exc = "image_2", FileNotFoundError
    elif case == "truncated":
        p = os.path.join(img_dir, "000002.png")
        data = open(p, "rb").read()
        open(p, "wb").write(data[: len(data) // 2])
        match, exc = "000002.png: truncated", DataError
    elif case == "sizes":
        cv2.imwrite(os.path.join(img_dir, "000003.png"), np.zeros((12, 41, 3), np.uint8))
        match, exc = "000003.png: image is 41x12", DataError
    elif case == "no_p_line":
        kwargs = {"camera": "image_3"}
        os.rename(img_dir, os.path.join(seq, "image_3"))
        lines = [ln for ln in open(os.path.join(seq, "calib.txt")) if not ln.startswith("P3")]
        open(os.path.join(seq, "calib.txt"), "w").write("".join(lines))
        match, exc = "no line 'P3:'", CalibrationError
    elif case == "poses_count":
        p = os.path.join(root, "poses", "00.txt")
        lines = open(p).readlines()
        open(p, "w").write("".join(lines[:4]))
        match, exc = "4 poses for 5 images", DataError
    elif case == "times_count":
        p = os.path.join(seq, "times.txt")
        open(p, "a").write("9.0\n")
        match, exc = "6 timestamps for 5 images", DataError
    elif case == "short":
        for i in (2, 3, 4):
            os.remove(os.path.join(img_dir, f"{i:06d}.png"))
        match, exc = "2 frame", DataError
    elif case == "stride":
        kwargs = {"stride": 3}
        match, exc = "stride 3 leaves 2 of 5 frames", DataError
    elif case == "bad_pose_line":
        p = os.path.join(root, "poses", "00.txt")
        lines = open(p).readlines()
        lines[2] = "1 2 3\n"
        open(p, "w").write("".join(lines))
        match, exc = "00.txt:3: pose line must hold 12 numbers", DataError
    else:
        open(os.path.join(seq, "calib.txt"), "w").write("P2: 1 2 x\n")
        match, exc = "calib.txt:1", CalibrationError
    with pytest.raises(exc, match=match) as info:
        open_kitti_sequence(root, name, **kwargs)
    assert "\n" not in str(info.value)


def test_image_size_of_jpeg(tmp_path):
    p = str(tmp_path / "a.jpg")
    cv2.imwrite(p, np.zeros((17, 33, 3), np.uint8))
    assert image_size_of(p) == (33, 17)
    data = open(p, "rb").read()
    open(p, "wb").write(data[:-20])
    with pytest.raises(DataError, match="truncated JPEG"):
        image_size_of(p)


def test_folder_reader_intrinsics_forms(tmp_path):
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in (1, 2, 10, 11):  # natural order: 1, 2, 10, 11
        cv2.imwrite(str(folder / f"f{i}.png"), np.full((8, 20, 3), i, np.uint8))
    K = np.array([[30.0, 0, 9.5], [0, 31.0, 3.5], [0, 0, 1]])
    s = open_image_folder(str(folder), (30.0, 31.0, 9.5, 3.5), frame_rate=5.0)
    np.testing.assert_allclose(s.K, K)
    assert [os.path.basename(p) for p in s.paths] == ["f1.png", "f2.png", "f10.png", "f11.png"]
    assert s.image(2)[0, 0, 0] == 10 and s.poses is None
    np.testing.assert_allclose(s.times, [0, 0.2, 0.4, 0.6])
    (tmp_path / "k.txt").write_text("30 31 9.5 3.5\n")
    np.testing.assert_allclose(read_intrinsics(str(tmp_path / "k.txt")), K)
    (tmp_path / "k9.txt").write_text("30 0 9.5\n0 31 3.5\n0 0 1\n")
    np.testing.assert_allclose(read_intrinsics(str(tmp_path / "k9.txt")), K)
    (tmp_path / "calib.txt").write_text("P0: 30 0 9.5 0 0 31 3.5 0 0 0 1 0\n")
    np.testing.assert_allclose(read_intrinsics(str(tmp_path / "calib.txt"), "P0"), K)
    with pytest.raises(DataError, match="stride 3 leaves 2 of 4"):
        open_image_folder(str(folder), K, stride=3)
    with pytest.raises(DataError, match="fx, fy must be finite"):
        open_image_folder(str(folder), (0.0, 31.0, 9.5, 3.5))
    with pytest.raises(FileNotFoundError, match="nope"):
        open_image_folder(str(tmp_path / "nope"), K)
    (tmp_path / "k5.txt").write_text("1 2 3 4 5\n")
    with pytest.raises(DataError, match="k5.txt: expected 4 numbers"):
        read_intrinsics(str(tmp_path / "k5.txt"))


def test_real_kitti_frames(shared_data, tmp_path):
    """Real KITTI 06 colour frames (1226x370) through the folder reader with the real calib."""
    src = shared_data / "kitti_odometry" / "frames_06"
    folder = tmp_path / "seq06"
    folder.mkdir()
    for i in (12, 13, 14):
        shutil.copy(src / f"kitti06-{i}-color.png", folder / f"{i:06d}.png")
    s = open_image_folder(str(folder), str(shared_data / "kitti_odometry" / "calib" / "06_calib.txt"), calib_line="P0")
    assert s.image_size == (1226, 370)
    np.testing.assert_allclose(s.K[0, 0], 707.0912)
    assert s.image(1).shape == (370, 1226, 3)
