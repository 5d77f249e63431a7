"""Cameras: KITTI calibration files, intrinsics under resize/crop/flip, projection."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from raumvo_jax.geometry import camera, se3

KITTI_00_P2 = (
    "7.188560000000e+02 0.000000000000e+00 6.071928000000e+02 4.538225000000e+01 "
    "0.000000000000e+00 7.188560000000e+02 1.852157000000e+02 -1.130887000000e-01 "
    "0.000000000000e+00 0.000000000000e+00 1.000000000000e+00 3.779761000000e-03"
)


def write_calib(tmp_path, lines):
    path = tmp_path / "calib.txt"
    path.write_text("\n".join(lines) + "\n")
    return path


def test_read_kitti_calib(tmp_path):
    zeros = " ".join(["0"] * 12)
    path = write_calib(tmp_path, [f"P0: {zeros}", f"P1: {zeros}", f"P2: {KITTI_00_P2}", f"P3: {zeros}", f"Tr: {zeros}"])
    calib = camera.read_kitti_calib(path)
    assert set(calib) == {"P0", "P1", "P2", "P3", "Tr"}
    K = camera.intrinsics_from_kitti_calib(path, "P2")
    np.testing.assert_array_equal(K, [[718.856, 0, 607.1928], [0, 718.856, 185.2157], [0, 0, 1]])


def test_read_real_kitti_calib(shared_data):
    K = camera.intrinsics_from_kitti_calib(shared_data / "kitti_odometry/calib/06_calib.txt", "P0")
    np.testing.assert_allclose(K, camera.intrinsics_matrix(707.0912, 707.0912, 601.8873, 183.1104))
    K2 = camera.intrinsics_from_kitti_calib(shared_data / "kitti_odometry/calib/00-02_calib.txt", "P2")
    assert K2[0, 0] == pytest.approx(718.856)


@pytest.mark.parametrize(
    "lines, message",
    [
        (["P0: 1 2 3"], r"calib.txt:1: 'P0' must hold 12 numbers \(a 3x4 matrix\), got 3"),
        ([f"P0: {KITTI_00_P2}", "P1 1 2 3"], r"calib.txt:2: expected 'NAME: 12 numbers'"),
        ([f"P0: {KITTI_00_P2}", "", "P2: 1 2 x 4 5 6 7 8 9 10 11 12"], r"calib.txt:3: 'P2' holds a value that is not a number"),
        ([f"P0: {KITTI_00_P2.replace('7.188560000000e+02', 'nan', 1)}"], r"calib.txt:1: 'P0' holds a non-finite value"),
    ],
)
def test_malformed_calib_names_file_and_line(tmp_path, lines, message):
    path = write_calib(tmp_path, lines)
    with pytest.raises(camera.CalibrationError, match=message):
        camera.read_kitti_calib(path)


def test_calib_missing_camera_and_file(tmp_path):
    path = write_calib(tmp_path, [f"P0: {KITTI_00_P2}"])
    with pytest.raises(camera.CalibrationError, match=r"no line 'P2:' \(found P0\)"):
        camera.intrinsics_from_kitti_calib(path, "P2")
    with pytest.raises(FileNotFoundError, match="nowhere.txt"):
        camera.read_kitti_calib(tmp_path / "nowhere.txt")


def test_non_finite_intrinsics_raise():
    with pytest.raises(ValueError, match="argument 'fx' must be finite"):
        camera.intrinsics_matrix(float("nan"), 1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="argument 'fy' must be > 0"):
        camera.intrinsics_matrix(1.0, -1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="argument 'K' must be finite"):
        camera.scale_intrinsics(np.full((3, 3), np.inf), 0.5, 0.5)
    with pytest.raises(ValueError, match="'scale_x' must be finite and > 0"):
        camera.scale_intrinsics(np.eye(3), 0.0, 0.5)


@settings(max_examples=100, deadline=None)
@given(
    st.floats(100, 2000), st.floats(100, 2000), st.floats(0, 1240), st.floats(0, 375),
    st.floats(0.05, 8.0), st.floats(0.05, 8.0),
)
def test_scale_then_unscale_is_identity(fx, fy, cx, cy, sx, sy):
    K = camera.intrinsics_matrix(fx, fy, cx, cy)
    back = camera.scale_intrinsics(camera.scale_intrinsics(K, sx, sy), 1 / sx, 1 / sy)
    np.testing.assert_allclose(back, K, rtol=1e-12, atol=1e-9)


def blob_image(width, height, u, v, sigma):
    x, y = np.meshgrid(np.arange(width), np.arange(height))
    return np.exp(-((x - u) ** 2 + (y - v) ** 2) / (2 * sigma**2))


def centroid(image):
    y, x = np.mgrid[: image.shape[0], : image.shape[1]]
    return np.array([(x * image).sum(), (y * image).sum()]) / image.sum()


@pytest.mark.parametrize("new_size", [(640, 192), (320, 96), (2482, 752)])
def test_resize_convention_matches_cv2_resize(new_size):
    """A point projected with resized intrinsics lands where cv2.resize puts it."""
    w, h = 1241, 376
    K = camera.intrinsics_matrix(718.856, 718.856, 607.1928, 185.2157)
    point = np.array([[[2.0, -0.7, 10.0]]])
    pixel, _ = camera.project(point, K[None])
    image = blob_image(w, h, *pixel[0, 0], sigma=8.0)
    resized = cv2.resize(image, new_size, interpolation=cv2.INTER_LINEAR)
    K_new = camera.resize_intrinsics(K, (w, h), new_size)
    expected, _ = camera.project(point, K_new[None])
    np.testing.assert_allclose(centroid(resized), expected[0, 0], atol=0.02)
    # The naive K * scale (cx' = cx * s) is off by 0.5 (s - 1) px: the test tells them apart.
    assert abs(K_new[0, 2] - K[0, 2] * new_size[0] / w) == pytest.approx(0.5 * abs(new_size[0] / w - 1), rel=1e-9)


def test_crop_and_flip_intrinsics():
    K = camera.intrinsics_matrix(500.0, 510.0, 320.5, 240.25)
    rng = np.random.default_rng(0)
    points = rng.uniform([-3, -2, 4], [3, 2, 30], size=(1, 50, 3))
    pixels, _ = camera.project(points, K[None])
    cropped, _ = camera.project(points, camera.crop_intrinsics(K, 10, 20)[None])
    np.testing.assert_allclose(cropped, pixels - np.array([10.0, 20.0]), atol=1e-12)
    width = 640
    # A mirrored image shows the mirrored world (x -> -x) through the flipped intrinsics.
    mirrored = points * np.array([-1.0, 1.0, 1.0])
    flipped, _ = camera.project(mirrored, camera.flip_intrinsics_horizontally(K, width)[None])
    np.testing.assert_allclose(flipped[..., 0], width - 1 - pixels[..., 0], atol=1e-10)
    np.testing.assert_allclose(flipped[..., 1], pixels[..., 1], atol=1e-10)


def test_flip_pose_is_conjugation_by_mirror():
    rng = np.random.default_rng(1)
    T = se3.from_pose_vector(rng.normal(size=6) * 0.3)
    F = np.diag([-1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(camera.flip_pose_horizontally(T), F @ T @ F, atol=1e-15)
    # still a rigid motion
    R = camera.flip_pose_horizontally(T)[:3, :3]
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)


def test_backproject_project_round_trip_against_numpy():
    rng = np.random.default_rng(2)
    K = np.stack([camera.intrinsics_matrix(50.0, 55.0, 15.5, 9.5), camera.intrinsics_matrix(40.0, 40.0, 16.0, 10.0)])
    depth = rng.uniform(1, 50, size=(2, 20, 32, 1))
    points = camera.backproject(depth, K)
    # reference: K^-1 [u, v, 1] * d, written out
    v, u = np.mgrid[:20, :32]
    for b in range(2):
        rays = np.linalg.inv(K[b]) @ np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
        np.testing.assert_allclose(points[b].reshape(-1, 3), (rays * depth[b].ravel()).T, atol=1e-12)
    pixels, z = camera.project(points, K)
    np.testing.assert_allclose(z, depth[..., 0], atol=1e-12)
    np.testing.assert_allclose(pixels, np.broadcast_to(np.stack([u, v], -1), (2, 20, 32, 2)), atol=1e-10)
    # same under jit in float32
    pts32 = jax.jit(camera.backproject)(jnp.asarray(depth, jnp.float32), jnp.asarray(K, jnp.float32))
    assert pts32.dtype == jnp.float32
    np.testing.assert_allclose(pts32, points, rtol=1e-5)


def test_bearings_are_unit_rays():
    K = camera.intrinsics_matrix(500.0, 500.0, 320.0, 240.0)[None]
    pixels = np.array([[[320.0, 240.0], [820.0, 240.0]]])
    f = camera.bearings_from_pixels(pixels, K)
    np.testing.assert_allclose(f[0, 0], [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(f[0, 1], np.array([1, 0, 1]) / np.sqrt(2), atol=1e-15)


def test_projection_shape_errors():
    with pytest.raises(ValueError, match=r"camera.backproject: argument 'depth' must have shape \(B, N, N, 1\), got \(4, 5\)"):
        camera.backproject(np.ones((4, 5)), np.eye(3)[None])
    with pytest.raises(ValueError, match=r"camera.project: argument 'K' must have shape \(B, 3, 3\), got \(3, 3\)"):
        camera.project(np.ones((1, 5, 3)), np.eye(3))
    with pytest.raises(ValueError, match=r"with B = 2"):
        camera.project(np.ones((1, 5, 3)), np.stack([np.eye(3)] * 2))
