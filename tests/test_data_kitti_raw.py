"""KITTI raw reader and LiDAR depth ground truth (``raumvo_jax.data.kitti_raw``).

The ground truth is checked against an independent float64 reference written here: the
calibration files parsed again, each point moved step by step (Velodyne -> camera 0 with R, T;
rectified with R_rect_00; projected with K and P_rect's last column added), then a loop over the
points keeping the smallest depth per pixel in a dict. On the eight real scans of
``../shared/data/kitti_raw`` both agree on every pixel (values to 1e-9 relative).

Once, against Monodepth2's own code (``kitti_utils.generate_depth_map`` of
github.com/nianticlabs/monodepth2 at b676244, run in a scratch environment with numpy's removed
``np.int`` alias restored; nothing of it is in this project): on the eight scans the same depth
pixels (15331-17308 a scan) and bitwise-equal values, for ``vel_depth`` False and True, except
one pixel of scan 0000000040, (row 352, column 0): 6.252 m here, 3.182 m there, the depth of
pixel (351, 1241). That is Monodepth2's ``sub2ind`` (``row * (W - 1) + col - 1``), which gives
pixel (r, W - 1) and (r + 1, 0) one index, so its duplicate pass writes the nearer of both into
one of them; with ``sub2ind`` made unique its output equals ours bitwise on all eight scans.
Both columns lie outside the Garg crop (columns 44..1197 of 1242), so the Eigen benchmark's
scores are unaffected. Numbers and the command: docs/notes/issue-23-lidar.md.
"""

from __future__ import annotations

import os

import cv2
import numpy as np
import pytest

from raumvo_jax import data
from raumvo_jax.data import kitti_raw
from raumvo_jax.data.sequence import DataError

DRIVE = "2011_09_26/2011_09_26_drive_sfnd_sync"


# ---------------------------------------------------------------------------------------------------------------
# the independent reference


def _parse(path):
    values = {}
    for line in open(path):
        key, _, rest = line.partition(":")
        try:
            values[key.strip()] = [float(v) for v in rest.split()]
        except ValueError:
            pass
    return values


def _reference_depth(calib_dir, points, camera=2, velodyne_depth=False):
    """Loop-based float64 reference of Monodepth2's generate_depth_map (nearest point per pixel)."""
    c2c = _parse(os.path.join(calib_dir, "calib_cam_to_cam.txt"))
    v2c = _parse(os.path.join(calib_dir, "calib_velo_to_cam.txt"))
    W, H = (int(v) for v in c2c[f"S_rect_0{camera}"])
    R, T = np.array(v2c["R"]).reshape(3, 3), np.array(v2c["T"])
    R_rect = np.array(c2c["R_rect_00"]).reshape(3, 3)
    P = np.array(c2c[f"P_rect_0{camera}"]).reshape(3, 4)
    xyz = np.asarray(points, np.float64)[:, :3]
    front = xyz[:, 0] >= 0
    cam0 = xyz[front] @ R.T + T            # Velodyne -> camera 0
    rect = cam0 @ R_rect.T                 # -> rectified camera 0
    img = rect @ P[:, :3].T + P[:, 3]      # K p + K t
    nearest = {}
    for (a, b, c), x in zip(img.tolist(), xyz[front, 0].tolist()):  # Python floats; round(): half to even
        if c == 0:
            continue
        col, row = round(a / c) - 1, round(b / c) - 1
        if 0 <= col < W and 0 <= row < H:
            d = x if velodyne_depth else c
            nearest[(row, col)] = min(d, nearest.get((row, col), np.inf))
    depth = np.zeros((H, W))
    for (row, col), d in nearest.items():
        depth[row, col] = max(d, 0.0)
    return depth


# ---------------------------------------------------------------------------------------------------------------
# a tiny synthetic date: camera 2 with f = 10, cx = 10, cy = 5, 20x10 pixels; Velodyne axes turned into the
# camera's (x_cam = -y_velo, y_cam = -z_velo, z_cam = x_velo), no offset; P_rect_02's last column (4, 0, 0.5)

W, H, F, CX, CY = 20, 10, 10.0, 10.0, 5.0
P_LAST = np.array([4.0, 0.0, 0.5])
R_VELO = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _fmt(values):
    return " ".join(f"{v:.12e}" for v in np.ravel(values))


def _write_calib(date_dir, *, size=(W, H), skip=None, extra=""):
    os.makedirs(date_dir, exist_ok=True)
    P = np.array([[F, 0, CX, P_LAST[0]], [0, F, CY, P_LAST[1]], [0, 0, 1, P_LAST[2]]])
    lines = {"calib_time": "09-Jan-2012 13:57:47", "S_rect_02": _fmt(size), "R_rect_00": _fmt(np.eye(3)),
             "P_rect_02": _fmt(P)}
    text = "".join(f"{k}: {v}\n" for k, v in lines.items() if k != skip) + extra
    with open(os.path.join(date_dir, "calib_cam_to_cam.txt"), "w") as f:
        f.write(text)
    with open(os.path.join(date_dir, "calib_velo_to_cam.txt"), "w") as f:
        f.write(f"calib_time: 15-Mar-2012 11:37:16\nR: {_fmt(R_VELO)}\nT: {_fmt(np.zeros(3))}\n"
                "delta_f: 0.0 0.0\ndelta_c: 0.0 0.0\n")
    return str(date_dir)


def _velo_point(col, row, z):
    """The Velodyne point seen at 0-based pixel (col, row) at camera depth ``z`` (before P's last column)."""
    # homogeneous pixel: (F x + CX z + 4, F y + CY z, z + 0.5); u = col + 1, v = row + 1 at depth z + 0.5
    zz = z + P_LAST[2]
    x_cam = ((col + 1) * zz - CX * z - P_LAST[0]) / F
    y_cam = ((row + 1) * zz - CY * z - P_LAST[1]) / F
    return np.array([z, -x_cam, -y_cam, 0.3])


def _scan(*points):
    return np.array(points, np.float32)


def test_a_point_lands_on_its_pixel_with_its_depth(tmp_path):
    calib = kitti_raw.read_raw_calib(_write_calib(tmp_path / "d"))
    assert calib.image_size == (W, H)
    for col, row, z in [(3, 2, 8.0), (0, 0, 2.0), (W - 1, H - 1, 30.0), (11, 7, 4.5)]:
        depth = kitti_raw.project_scan(_scan(_velo_point(col, row, z)).astype(np.float64), calib.P_velo_image,
                                       calib.image_size)
        assert depth.shape == (H, W) and depth.dtype == np.float64
        assert np.flatnonzero(depth).tolist() == [row * W + col]
        assert depth[row, col] == pytest.approx(z + P_LAST[2], rel=1e-12)  # third coordinate: z of camera 2
        velo = kitti_raw.project_scan(_scan(_velo_point(col, row, z)), calib.P_velo_image, calib.image_size,
                                      velodyne_depth=True)
        assert velo[row, col] == pytest.approx(z, rel=1e-6)  # the point's Velodyne x (float32 scan)


def test_the_nearer_of_two_points_on_one_pixel_is_kept_in_either_order(tmp_path):
    calib = kitti_raw.read_raw_calib(_write_calib(tmp_path / "d"))
    near, far = _velo_point(5, 4, 6.0), _velo_point(5, 4, 12.0)
    for points in ([near, far], [far, near]):
        depth = kitti_raw.project_scan(np.array(points), calib.P_velo_image, calib.image_size)
        assert np.count_nonzero(depth) == 1 and depth[4, 5] == pytest.approx(6.5, rel=1e-12)


def test_points_behind_or_outside_the_image_are_dropped(tmp_path):
    calib = kitti_raw.read_raw_calib(_write_calib(tmp_path / "d"))
    behind = -_velo_point(5, 4, 6.0)[:3]                       # x < 0: behind the sensor
    outside = [_velo_point(W, 3, 5.0), _velo_point(-1, 3, 5.0), _velo_point(3, H, 5.0), _velo_point(3, -1, 5.0)]
    kept = _velo_point(2, 2, 9.0)
    points = np.array([np.r_[behind, 0.0], *outside, kept])
    depth = kitti_raw.project_scan(points, calib.P_velo_image, calib.image_size)
    assert np.flatnonzero(depth).tolist() == [2 * W + 2]
    np.testing.assert_array_equal(depth, _reference_depth(str(tmp_path / "d"), points))


def test_pixels_are_rounded_half_to_even_then_shifted_by_one(tmp_path):
    calib = kitti_raw.read_raw_calib(_write_calib(tmp_path / "d"))
    # z = 1.5 (third coordinate 2), y_cam = 0.25: v = 5 exactly (pixel 4); x_cam = -1, 0, 1: u = 4.5, 9.5, 14.5
    # exactly in float64, rounded half to even to 4, 10, 14: pixels 3, 9, 13 (rounding half up would give 4, 9, 14)
    points = np.array([[1.5, -x_cam, -0.25, 0.0] for x_cam in (-1.0, 0.0, 1.0)])
    depth = kitti_raw.project_scan(points, calib.P_velo_image, calib.image_size)
    assert np.flatnonzero(depth).tolist() == [4 * W + 3, 4 * W + 9, 4 * W + 13]


def test_random_synthetic_scans_match_the_reference(tmp_path):
    calib_dir = _write_calib(tmp_path / "d")
    calib = kitti_raw.read_raw_calib(calib_dir)
    rng = np.random.default_rng(0)
    points = rng.uniform([-5, -20, -5, 0], [40, 20, 3, 1], size=(3000, 4)).astype(np.float32)
    for velodyne_depth in (False, True):
        depth = kitti_raw.project_scan(points, calib.P_velo_image, calib.image_size, velodyne_depth=velodyne_depth)
        ref = _reference_depth(calib_dir, points, velodyne_depth=velodyne_depth)
        assert np.count_nonzero(depth) > 50
        np.testing.assert_array_equal(depth > 0, ref > 0)
        np.testing.assert_allclose(depth, ref, rtol=1e-9)


# ---------------------------------------------------------------------------------------------------------------
# the real sample


def _check_real_scan(root, velo_path, velodyne_depth):
    points = np.fromfile(velo_path, np.float32).reshape(-1, 4)
    depth = data.lidar_depth(root / "2011_09_26", velo_path, velodyne_depth=velodyne_depth)
    ref = _reference_depth(str(root / "2011_09_26"), points, velodyne_depth=velodyne_depth)
    np.testing.assert_array_equal(depth > 0, ref > 0)
    np.testing.assert_allclose(depth, ref, rtol=1e-9)
    assert 15000 < np.count_nonzero(depth) < 18000 and 2.5 < depth[depth > 0].min() and depth.max() < 81


def test_real_drive_and_a_real_scan_match_the_reference(shared_data):
    root = shared_data / "kitti_raw"
    drive = data.open_kitti_raw_drive(root, DRIVE)
    seq = drive.sequence
    assert seq.image_size == (1242, 375) and seq.num_frames == 8
    assert seq.frame_ids.tolist() == list(range(0, 80, 10)) and seq.name == "2011_09_26_drive_sfnd_sync"
    np.testing.assert_allclose(seq.K, [[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    assert seq.image(3).shape == (375, 1242, 3)
    for velodyne_depth in (False, True):
        _check_real_scan(root, drive.velodyne_paths[4], velodyne_depth)
    np.testing.assert_array_equal(drive.lidar_depth(4), data.lidar_depth(root / "2011_09_26", drive.velodyne_paths[4]))


@pytest.mark.slow
def test_all_real_scans_match_the_reference(shared_data):
    root = shared_data / "kitti_raw"
    for velo_path in data.open_kitti_raw_drive(root, DRIVE).velodyne_paths:
        _check_real_scan(root, velo_path, False)


def test_real_split_file(shared_data, tmp_path):
    split = tmp_path / "test_files.txt"
    split.write_text(f"{DRIVE} 0000000010 l\n\n{DRIVE} 30 l\n{DRIVE} 0000000000 l\n")
    (drive,) = data.open_kitti_raw_split(shared_data / "kitti_raw", split)
    assert drive.sequence.frame_ids.tolist() == [10, 30, 0]
    assert [os.path.basename(p) for p in drive.velodyne_paths] == ["0000000010.bin", "0000000030.bin",
                                                                    "0000000000.bin"]
    assert data.list_kitti_raw_drives(shared_data / "kitti_raw") == [DRIVE]


# ---------------------------------------------------------------------------------------------------------------
# the reader's one-line errors


def _tiny_root(tmp_path, frames=(0, 1), size=(W, H)):
    root = tmp_path / "raw"
    date = root / "2011_09_26"
    _write_calib(date)
    drive = date / "2011_09_26_drive_0001_sync"
    (drive / "image_02" / "data").mkdir(parents=True)
    (drive / "velodyne_points" / "data").mkdir(parents=True)
    for k in frames:
        cv2.imwrite(str(drive / "image_02" / "data" / f"{k:010d}.png"), np.zeros((size[1], size[0], 3), np.uint8))
        _scan(_velo_point(3, 2, 8.0)).tofile(drive / "velodyne_points" / "data" / f"{k:010d}.bin")
    return root, drive


def test_a_tiny_root_opens(tmp_path):
    root, _ = _tiny_root(tmp_path)
    drive = data.open_kitti_raw_drive(root, "2011_09_26/2011_09_26_drive_0001_sync")
    assert drive.sequence.num_frames == 2 and drive.calib_dir == str(root / "2011_09_26")
    assert drive.lidar_depth(1)[2, 3] == pytest.approx(8.5)


@pytest.mark.parametrize("spoil, message", [
    (lambda r, d: os.remove(r / "2011_09_26" / "calib_velo_to_cam.txt"), "calib_velo_to_cam.txt"),
    (lambda r, d: _write_calib(r / "2011_09_26", skip="P_rect_02"), "calib_cam_to_cam.txt: no 'P_rect_02:' line"),
    (lambda r, d: _write_calib(r / "2011_09_26", extra="garbage\n"), "calib_cam_to_cam.txt:5: expected 'key: values'"),
    (lambda r, d: _write_calib(r / "2011_09_26", extra="R_rect_00: 1 0 0\n"), "'R_rect_00' must hold 9 numbers"),
    (lambda r, d: _write_calib(r / "2011_09_26", size=(W + 1, H)), "S_rect_02 is 21x10"),
    (lambda r, d: (d / "velodyne_points" / "data" / "0000000001.bin").write_bytes(b"x" * 20), "16 bytes"),
    (lambda r, d: os.remove(d / "velodyne_points" / "data" / "0000000000.bin"), "Velodyne scan not found"),
    (lambda r, d: (d / "image_02" / "data" / "0000000001.png").write_bytes(b"\x89PNG\r\n\x1a\nbad"), "0000000001.png"),
])
def test_bad_files_are_one_line_naming_the_file(tmp_path, spoil, message):
    root, drive = _tiny_root(tmp_path)
    spoil(root, drive)
    with pytest.raises((DataError, FileNotFoundError)) as info:
        data.open_kitti_raw_drive(root, "2011_09_26/2011_09_26_drive_0001_sync")
    assert message in str(info.value) and "\n" not in str(info.value), str(info.value)


@pytest.mark.parametrize("folder, camera, message", [
    ("2011_09_26_drive_0001_sync", 2, "must be named DATE/DRIVE"),
    ("2011_09_26/2011_09_26_drive_0009_sync", 2, "drive folder not found"),
    ("2011_09_26/2011_09_26_drive_0001_sync", 3, "image_03/data"),
    ("2011_09_26/2011_09_26_drive_0001_sync", 5, "camera must be one of"),
])
def test_bad_drive_names_are_one_line(tmp_path, folder, camera, message):
    root, _ = _tiny_root(tmp_path)
    with pytest.raises((DataError, FileNotFoundError), match=message):
        data.open_kitti_raw_drive(root, folder, camera)


@pytest.mark.parametrize("text, message", [
    ("2011_09_26/2011_09_26_drive_0001_sync 1\n", ":1: expected 'DATE/DRIVE FRAME SIDE'"),
    ("2011_09_26/2011_09_26_drive_0001_sync 1 x\n", ":1: expected"),
    ("2011_09_26/2011_09_26_drive_0001_sync one l\n", ":1: expected"),
    ("2011_09_26/2011_09_26_drive_0001_sync 1 l\n2011_09_26/2011_09_26_drive_0001_sync 0000000001 l\n",
     ":2: repeats line 1"),
    ("\n", "empty split file"),
    ("2011_09_26/2011_09_26_drive_0001_sync 7 l\n", "0000000007.png"),
])
def test_bad_split_files_are_one_line(tmp_path, text, message):
    root, _ = _tiny_root(tmp_path)
    split = tmp_path / "split.txt"
    split.write_text(text)
    with pytest.raises((DataError, FileNotFoundError), match=message):
        data.open_kitti_raw_split(root, split)
