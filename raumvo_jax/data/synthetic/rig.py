"""The camera rig of the synthetic car: KITTI's left colour camera, 10 Hz, 1.65 m above the road.

``KITTI_K`` (3, 3) and ``KITTI_SIZE`` (W, H) are KITTI odometry's left colour camera (fx =
718.856 px at 1241 x 376); ``kitti_like_intrinsics(size)`` resizes them to another image size.
The stereo baseline (m) only enters the ``P1`` / ``P3`` rows of the written ``calib.txt``.
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.geometry import camera

KITTI_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
KITTI_SIZE = (1241, 376)
FRAME_RATE = 10.0     # Hz
CAMERA_HEIGHT = 1.65  # m above the road
STEREO_BASELINE = 0.54  # m


def kitti_like_intrinsics(size) -> np.ndarray:
    """KITTI's left colour camera intrinsics resized to ``size = (W, H)``: (3, 3) float64."""
    return np.asarray(camera.resize_intrinsics(KITTI_K, KITTI_SIZE, tuple(int(s) for s in size)), np.float64)
