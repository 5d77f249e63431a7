"""Reader of a plain folder of images from a user's own camera.

Images are ordered by natural sort of their names. Intrinsics are given as
``(fx, fy, cx, cy)`` (pixels of the images in the folder), a (3, 3) matrix, or a path to a
calibration file: a KITTI ``calib.txt`` (line ``P2`` by default, ``calib_line`` to pick
another), or a text file holding four numbers ``fx fy cx cy`` or nine (a 3x3 matrix).
Optional ground truth: ``poses`` = a KITTI pose file with one line per image.
"""

from __future__ import annotations

import os

import numpy as np

from raumvo_jax.data.kitti import read_pose_file
from raumvo_jax.data.sequence import IMAGE_EXTENSIONS, DataError, Sequence, check_frames, natural_key
from raumvo_jax.geometry import camera

__all__ = ["open_image_folder", "read_intrinsics"]


def read_intrinsics(spec, calib_line: str = "P2") -> np.ndarray:
    """Intrinsics (3, 3) float64 from ``(fx, fy, cx, cy)``, a 3x3 matrix or a calibration file."""
    if isinstance(spec, (str, os.PathLike)):
        path = os.fspath(spec)
        if not os.path.isfile(path):
            raise FileNotFoundError(f"calibration file not found: {path}")
        with open(path) as f:
            text = f.read()
        if ":" in text:
            return np.asarray(camera.intrinsics_from_kitti_calib(path, calib_line), np.float64)
        try:
            vals = np.array([float(v) for v in text.split()], np.float64)
        except ValueError:
            raise DataError(f"{path}: expected 'fx fy cx cy', nine numbers (3x3 K) or a KITTI calib file") from None
        if vals.size == 4:
            spec = vals
        elif vals.size == 9:
            spec = vals.reshape(3, 3)
        else:
            raise DataError(f"{path}: expected 4 numbers (fx fy cx cy) or 9 (3x3 K), got {vals.size}")
    arr = np.asarray(spec, np.float64)
    if arr.shape == (4,):
        if not np.all(np.isfinite(arr)) or arr[0] <= 0 or arr[1] <= 0:
            raise DataError(f"intrinsics: fx, fy must be finite and > 0, got {arr.tolist()}")
        return np.asarray(camera.intrinsics_matrix(*arr), np.float64)
    if arr.shape == (3, 3):
        if not np.all(np.isfinite(arr)) or arr[0, 0] <= 0 or arr[1, 1] <= 0 or not np.allclose(arr[2], [0, 0, 1]):
            raise DataError(f"intrinsics: not a pinhole matrix [[fx,0,cx],[0,fy,cy],[0,0,1]]: {arr.tolist()}")
        return arr.copy()
    raise DataError(f"intrinsics: expected (fx, fy, cx, cy), a 3x3 matrix or a calibration file, got shape {arr.shape}")


def open_image_folder(folder: str, intrinsics, stride: int = 1, name: str | None = None, poses: str | None = None,
                      frame_rate: float | None = None, calib_line: str = "P2", min_frames: int = 3) -> Sequence:
    """Open a folder of images as a :class:`~raumvo_jax.data.sequence.Sequence`.

    intrinsics: see the module docstring (pixels of these images). stride: keep every
    ``stride``-th image. poses: optional KITTI pose file (one line per image). frame_rate:
    optional Hz, to give timestamps. All checks run here and raise one-line errors.
    """
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise FileNotFoundError(f"image folder not found: {folder}")
    K = read_intrinsics(intrinsics, calib_line)
    files = sorted((e for e in os.listdir(folder) if e.lower().endswith(IMAGE_EXTENSIONS) and not e.startswith(".")),
                   key=natural_key)
    files = [os.path.join(folder, e) for e in files]
    size = check_frames(name or folder, folder, files, stride, min_frames)
    keep = np.arange(0, len(files), stride)
    T = None
    if poses is not None:
        if not os.path.isfile(poses):
            raise FileNotFoundError(f"pose file not found: {poses}")
        T = read_pose_file(poses)
        if len(T) != len(files):
            raise DataError(f"{poses}: {len(T)} poses for {len(files)} images in {folder}")
        T = T[keep]
    times = None
    if frame_rate is not None:
        if not frame_rate > 0:
            raise DataError(f"frame_rate must be > 0, got {frame_rate}")
        times = keep / float(frame_rate)
    return Sequence(name=name or os.path.basename(os.path.normpath(folder)), image_size=size, K=K, poses=T,
                    times=times, paths=tuple(files[k] for k in keep), frame_ids=keep, stride=int(stride))
