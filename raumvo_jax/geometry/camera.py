"""Pinhole cameras: intrinsics, KITTI calibration files, projection.

Pixel convention (the one OpenCV uses): pixel ``(col, row)`` covers the square
``[col - 0.5, col + 0.5] x [row - 0.5, row + 0.5]`` and its centre sits at
the integer coordinate ``(col, row)``. ``u`` is the column (x, to the right),
``v`` the row (y, down). The camera looks down +z, x right, y down.

Under this convention, resizing an image from width ``W`` to ``W'`` maps a
coordinate ``u`` to ``u' = (u + 0.5) * W'/W - 0.5`` (what ``cv2.resize``
does), so ``fx' = fx * W'/W`` and ``cx' = (cx + 0.5) * W'/W - 0.5``.
Cropping at ``(x0, y0)`` shifts the principal point by ``-(x0, y0)``;
flipping horizontally maps ``u -> W - 1 - u``.
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np

from raumvo_jax.geometry._checks import check_finite, check_trailing, is_concrete, namespace

__all__ = [
    "CalibrationError",
    "intrinsics_matrix",
    "intrinsics_params",
    "read_kitti_calib",
    "intrinsics_from_kitti_calib",
    "scale_intrinsics",
    "resize_intrinsics",
    "crop_intrinsics",
    "flip_intrinsics_horizontally",
    "flip_pose_horizontally",
    "inverse_intrinsics",
    "pixel_grid",
    "backproject",
    "project",
    "bearings_from_pixels",
]


class CalibrationError(ValueError):
    """A calibration file that cannot be read; the message names file and line."""


def intrinsics_matrix(fx, fy, cx, cy):
    """``[[fx, 0, cx], [0, fy, cy], [0, 0, 1]]``; scalars or (...) arrays -> (..., 3, 3).

    Values in pixels. Concrete non-finite or non-positive focal lengths raise.
    """
    xp = namespace(fx, fy, cx, cy)
    for name, val in (("fx", fx), ("fy", fy), ("cx", cx), ("cy", cy)):
        check_finite("camera.intrinsics_matrix", name, val)
    if xp is np:
        fx, fy, cx, cy = (np.asarray(v, dtype=np.result_type(np.asarray(v).dtype, np.float64)) for v in (fx, fy, cx, cy))
    else:
        fx, fy, cx, cy = (xp.asarray(v) for v in (fx, fy, cx, cy))
        fx, fy, cx, cy = (v.astype(xp.result_type(fx, fy, cx, cy, float)) for v in (fx, fy, cx, cy))
    for name, val in (("fx", fx), ("fy", fy)):
        if is_concrete(val) and np.any(np.asarray(val) <= 0):
            raise ValueError(f"camera.intrinsics_matrix: argument '{name}' must be > 0, got {np.asarray(val).tolist()}")
    fx, fy, cx, cy = xp.broadcast_arrays(fx, fy, cx, cy)
    zero, one = xp.zeros_like(fx), xp.ones_like(fx)
    return xp.stack(
        [xp.stack([fx, zero, cx], -1), xp.stack([zero, fy, cy], -1), xp.stack([zero, zero, one], -1)], -2
    )


def intrinsics_params(K):
    """``(fx, fy, cx, cy)`` of (..., 3, 3) intrinsics, each (...)."""
    check_trailing("camera.intrinsics_params", "K", K, (3, 3))
    return K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]


def read_kitti_calib(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """Read a KITTI odometry ``calib.txt``: ``{"P0": (3, 4), ..., "Tr": (3, 4)}``.

    Each line is ``NAME: v1 ... v12``. Raises :class:`CalibrationError` naming
    the file and the line on a malformed line, and ``FileNotFoundError`` naming
    the path when it is missing.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"calibration file not found: {path}")
    out: dict[str, np.ndarray] = {}
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            line = line.strip()
            if not line:
                continue
            name, sep, rest = line.partition(":")
            if not sep:
                raise CalibrationError(f"{path}:{lineno}: expected 'NAME: 12 numbers', got {line[:60]!r}")
            try:
                values = np.array([float(v) for v in rest.split()], dtype=np.float64)
            except ValueError:
                raise CalibrationError(f"{path}:{lineno}: '{name.strip()}' holds a value that is not a number") from None
            if values.size != 12:
                raise CalibrationError(
                    f"{path}:{lineno}: '{name.strip()}' must hold 12 numbers (a 3x4 matrix), got {values.size}"
                )
            if not np.all(np.isfinite(values)):
                raise CalibrationError(f"{path}:{lineno}: '{name.strip()}' holds a non-finite value")
            out[name.strip()] = values.reshape(3, 4)
    if not out:
        raise CalibrationError(f"{path}: empty calibration file")
    return out


def intrinsics_from_kitti_calib(path: str | os.PathLike, camera: str = "P2") -> np.ndarray:
    """Intrinsics (3, 3) float64 of projection matrix ``camera`` (``"P0"``..``"P3"``).

    KITTI's rectified ``P_i = K [I | t_i]``: K is the left 3x3 block.
    """
    calib = read_kitti_calib(path)
    if camera not in calib:
        raise CalibrationError(f"{os.fspath(path)}: no line '{camera}:' (found {', '.join(sorted(calib))})")
    K = calib[camera][:, :3].copy()
    if K[0, 0] <= 0 or K[1, 1] <= 0 or abs(K[2, 2] - 1.0) > 1e-9 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0:
        raise CalibrationError(f"{os.fspath(path)}: '{camera}' is not a rectified projection K [I | t]: {K.tolist()}")
    return K


def scale_intrinsics(K, scale_x, scale_y):
    """Intrinsics of an image resized by ``(scale_x, scale_y)`` = new size / old size.

    ``fx' = sx fx``, ``cx' = (cx + 0.5) sx - 0.5`` (pixel centres at integers,
    see the module docstring); likewise for y. K: (..., 3, 3).
    """
    xp = namespace(K)
    check_trailing("camera.scale_intrinsics", "K", K, (3, 3))
    check_finite("camera.scale_intrinsics", "K", K)
    for name, s in (("scale_x", scale_x), ("scale_y", scale_y)):
        if is_concrete(s):
            val = np.asarray(s, dtype=np.float64)
            if not (np.all(np.isfinite(val)) and np.all(val > 0)):
                raise ValueError(f"camera.scale_intrinsics: argument '{name}' must be finite and > 0, got {val.tolist()}")
    fx, fy, cx, cy = intrinsics_params(K)
    return _intr(fx * scale_x, fy * scale_y, (cx + 0.5) * scale_x - 0.5, (cy + 0.5) * scale_y - 0.5, xp)


def _intr(fx, fy, cx, cy, xp):
    zero, one = xp.zeros_like(fx), xp.ones_like(fx)
    return xp.stack([xp.stack([fx, zero, cx], -1), xp.stack([zero, fy, cy], -1), xp.stack([zero, zero, one], -1)], -2)


def resize_intrinsics(K, old_size: Sequence[int], new_size: Sequence[int]):
    """Intrinsics after resizing from ``old_size = (W, H)`` to ``new_size = (W', H')``."""
    (w0, h0), (w1, h1) = old_size, new_size
    for name, v in (("old_size", (w0, h0)), ("new_size", (w1, h1))):
        if not all(isinstance(x, (int, np.integer)) and x > 0 for x in v):
            raise ValueError(f"camera.resize_intrinsics: argument '{name}' must be two positive integers (W, H), got {v}")
    return scale_intrinsics(K, w1 / w0, h1 / h0)


def crop_intrinsics(K, x0, y0):
    """Intrinsics of the crop whose top-left pixel is ``(x0, y0)`` of the original."""
    xp = namespace(K)
    check_trailing("camera.crop_intrinsics", "K", K, (3, 3))
    fx, fy, cx, cy = intrinsics_params(K)
    return _intr(fx, fy, cx - x0, cy - y0, xp)


def flip_intrinsics_horizontally(K, width: int):
    """Intrinsics of an image mirrored left-right (``u -> width - 1 - u``).

    The mirrored image is what a camera with the x axis negated sees; with
    ``cx' = width - 1 - cx`` and positive ``fx`` it is again a pinhole image
    of the mirrored world ``X -> -X`` (use :func:`flip_pose_horizontally` for
    the poses).
    """
    xp = namespace(K)
    check_trailing("camera.flip_intrinsics_horizontally", "K", K, (3, 3))
    fx, fy, cx, cy = intrinsics_params(K)
    return _intr(fx, fy, (width - 1) - cx, cy, xp)


def flip_pose_horizontally(pose):
    """Pose between mirrored cameras: ``F T F`` with ``F = diag(-1, 1, 1, 1)``.

    For a relative pose ``[R | t]`` this negates ``t_x`` and the y and z
    components of the rotation vector.
    """
    xp = namespace(pose)
    check_trailing("camera.flip_pose_horizontally", "pose", pose, (4, 4))
    sign = xp.asarray([-1.0, 1.0, 1.0, 1.0], dtype=pose.dtype)
    return pose * xp.reshape(sign, (1,) * (pose.ndim - 2) + (4, 1)) * xp.reshape(sign, (1,) * (pose.ndim - 2) + (1, 4))


def inverse_intrinsics(K):
    """Closed-form inverse of (..., 3, 3) pinhole intrinsics (zero skew)."""
    xp = namespace(K)
    check_trailing("camera.inverse_intrinsics", "K", K, (3, 3))
    fx, fy, cx, cy = intrinsics_params(K)
    zero, one = xp.zeros_like(fx), xp.ones_like(fx)
    return xp.stack(
        [xp.stack([1 / fx, zero, -cx / fx], -1), xp.stack([zero, 1 / fy, -cy / fy], -1), xp.stack([zero, zero, one], -1)],
        -2,
    )


def pixel_grid(height: int, width: int, dtype="float32", *, xp=np):
    """Pixel centres (height, width, 2) as ``(u, v)`` = (column, row)."""
    v, u = xp.meshgrid(xp.arange(height, dtype=dtype), xp.arange(width, dtype=dtype), indexing="ij")
    return xp.stack([u, v], axis=-1)


def _batched_intrinsics(fn: str, name: str, values, size: int, K):
    """Check ``values`` (B, ..., size) against K (B, 3, 3); fx, fy, cx, cy shaped to broadcast over ``...``."""
    check_trailing(fn, name, values, (size,))
    check_trailing(fn, "K", K, (3, 3), batch="B")
    if values.ndim < 2 or values.shape[0] != K.shape[0]:
        raise ValueError(
            f"{fn}: '{name}' must have shape (B, ..., {size}) with B = {K.shape[0]} "
            f"(the batch of 'K'), got {tuple(values.shape)}"
        )
    expand = (slice(None),) + (None,) * (values.ndim - 2)
    return tuple(p[expand] for p in intrinsics_params(K))


def bearings_from_pixels(pixels, K, normalize: bool = True):
    """Rays ``K^-1 [u, v, 1]`` of pixels (B, ..., 2) with K (B, 3, 3) -> (B, ..., 3).

    Unit vectors when ``normalize`` (bearing vectors), else with z = 1.
    """
    xp = namespace(pixels, K)
    fx, fy, cx, cy = _batched_intrinsics("camera.bearings_from_pixels", "pixels", pixels, 2, K)
    x = (pixels[..., 0] - cx) / fx
    y = (pixels[..., 1] - cy) / fy
    rays = xp.stack([x, y, xp.ones_like(x)], axis=-1)
    if normalize:
        rays = rays / xp.sqrt(xp.sum(rays * rays, axis=-1, keepdims=True))
    return rays


def backproject(depth, K):
    """3D points in the camera frame of every pixel of a depth map.

    depth: (B, H, W, 1) metres along z; K: (B, 3, 3) -> points (B, H, W, 3).
    """
    xp = namespace(depth, K)
    check_trailing("camera.backproject", "depth", depth, (-1, -1, 1), batch="B")
    check_trailing("camera.backproject", "K", K, (3, 3), batch="B")
    if depth.shape[0] != K.shape[0]:
        raise ValueError(f"camera.backproject: batch sizes differ: 'depth' has {depth.shape[0]}, 'K' has {K.shape[0]}")
    _, h, w, _ = depth.shape
    grid = pixel_grid(h, w, depth.dtype, xp=xp)
    grid = xp.broadcast_to(grid[None], (depth.shape[0], h, w, 2))
    rays = bearings_from_pixels(grid, K, normalize=False)
    return rays * depth


def project(points, K, min_depth: float = 1e-3):
    """Pixels and depths of camera-frame points.

    points: (B, ..., 3); K: (B, 3, 3) -> (pixels (B, ..., 2), depth (B, ...)).
    Points with depth below ``min_depth`` are divided by ``min_depth``
    instead (finite values and gradients); mask them with the returned depth.
    """
    xp = namespace(points, K)
    fx, fy, cx, cy = _batched_intrinsics("camera.project", "points", points, 3, K)
    z = points[..., 2]
    z_safe = xp.where(z > min_depth, z, xp.full_like(z, min_depth))
    u = fx * points[..., 0] / z_safe + cx
    v = fy * points[..., 1] / z_safe + cy
    return xp.stack([u, v], axis=-1), z
