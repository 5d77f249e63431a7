"""Two frames with their true relative motion and intrinsics: the input of a two-view check.

:func:`read_frame_pair` reads two rectified images of a KITTI-calibrated rig, the motion between
them (from a KITTI pose file, or the stereo baseline of ``calib.txt`` for a left / right pair)
and the intrinsics at the size asked for. Matcher tests, benchmarks and experiments score matches
against this geometry (``features.quality.match_quality``).
"""

from __future__ import annotations

import os

import cv2
import numpy as np

from raumvo_jax.data.kitti import read_pose_file
from raumvo_jax.data.loader import resize_image
from raumvo_jax.data.sequence import DataError
from raumvo_jax.geometry import camera, se3

__all__ = ["read_frame_pair"]


def _read_rgb(path) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an image file (grey repeated into three channels)."""
    bgr = cv2.imread(os.fspath(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DataError(f"{os.fspath(path)}: image not found or not readable")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_frame_pair(image_a, image_b, calib, *, poses=None, frames=None, size=None):
    """Frames a and b, ``T_a_b`` and ``K``.

    image_a, image_b: image files of the same size (grey or colour); calib: a KITTI
    ``calib.txt`` whose ``P0`` holds the intrinsics (KITTI's rectified cameras share them);
    poses, frames: a KITTI pose file (``T_world_cam`` a line) and the frame numbers ``(i, j)``
    of the two images: ``T_a_b = inv(T_w_i) @ T_w_j``. Without ``poses``, image_b is the right
    camera of image_a (a stereo pair): ``T_a_b`` is the translation ``(b, 0, 0)`` m, b the
    baseline of ``P1 = K [I | -b e_x]``. size: (W, H) to resize both images to
    (``data.resize_image``: area averaging for a shrink), None for their own size.

    Returns ``(image_a, image_b)`` (H, W, 3) uint8 RGB, ``T_a_b`` (4, 4) float64 (maps points
    in camera b to camera a) and ``K`` (3, 3) float64 of the returned size.
    """
    if (poses is None) != (frames is None):
        raise ValueError("read_frame_pair: pass poses and frames together (neither for a stereo pair)")
    images = [_read_rgb(image_a), _read_rgb(image_b)]
    if images[0].shape != images[1].shape:
        raise DataError(f"{os.fspath(image_b)}: {images[1].shape[1]}x{images[1].shape[0]}, but "
                        f"{os.fspath(image_a)} is {images[0].shape[1]}x{images[0].shape[0]}")
    native = (images[0].shape[1], images[0].shape[0])
    K = camera.intrinsics_from_kitti_calib(calib, camera="P0")
    if size is not None:
        images = [resize_image(im, tuple(size)) for im in images]
        K = camera.resize_intrinsics(K, native, tuple(size))
    if poses is None:
        P = camera.read_kitti_calib(calib)
        if "P1" not in P:
            raise camera.CalibrationError(f"{os.fspath(calib)}: no line 'P1:' (the right camera of a stereo pair)")
        P1 = P["P1"]
        T_a_b = np.eye(4)
        T_a_b[0, 3] = -P1[0, 3] / P1[0, 0]  # P1 = K [I | -b e_x]: b metres to the right
    else:
        T_w = read_pose_file(poses)
        frame_a, frame_b = (int(f) for f in frames)
        if not (0 <= frame_a < len(T_w) and 0 <= frame_b < len(T_w)):
            raise DataError(f"{os.fspath(poses)}: has {len(T_w)} poses, frames {frame_a} and {frame_b} asked for")
        T_a_b = se3.relative(T_w[frame_a], T_w[frame_b])
    return images[0], images[1], np.asarray(T_a_b, np.float64), np.asarray(K, np.float64)
