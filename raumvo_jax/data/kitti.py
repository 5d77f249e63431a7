"""Reader of the KITTI odometry layout (real KITTI or the synthetic world's output).

``ROOT/sequences/NN/image_2/000000.png`` (or ``image_0`` .. ``image_3``), ``calib.txt`` with
``P0`` .. ``P3`` (the intrinsics are the left 3x3 block of the camera's line), optional
``times.txt``; optional ground truth ``ROOT/poses/NN.txt`` (12 floats a line, ``T_world_cam``);
the synthetic world adds ``ROOT/sequences/NN/depth/000000.npy``.
"""

from __future__ import annotations

import os

import numpy as np

from raumvo_jax.data.sequence import IMAGE_EXTENSIONS, DataError, Sequence, check_frames, natural_key
from raumvo_jax.geometry import camera as camera_geometry

__all__ = ["open_kitti_sequence", "default_camera", "read_pose_file", "list_kitti_sequences", "CAMERA_TO_P"]

CAMERA_TO_P = {"image_0": "P0", "image_1": "P1", "image_2": "P2", "image_3": "P3"}


def read_pose_file(path: str) -> np.ndarray:
    """KITTI poses (N, 4, 4) float64 from 12 (or 13, with a leading frame index) columns a line."""
    poses = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                vals = [float(v) for v in line.split()]
            except ValueError:
                raise DataError(f"{path}:{lineno}: pose line holds a value that is not a number") from None
            if len(vals) == 13:
                vals = vals[1:]
            if len(vals) != 12:
                raise DataError(f"{path}:{lineno}: pose line must hold 12 numbers (3x4 matrix), got {len(vals)}")
            T = np.eye(4)
            T[:3] = np.reshape(vals, (3, 4))
            if not np.all(np.isfinite(T)):
                raise DataError(f"{path}:{lineno}: pose line holds a non-finite value")
            poses.append(T)
    return np.array(poses, np.float64).reshape(-1, 4, 4)


def _read_times(path: str) -> np.ndarray:
    times = []
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            try:
                times.append(float(line.split()[0]))
            except ValueError:
                raise DataError(f"{path}:{lineno}: timestamp is not a number") from None
    return np.array(times, np.float64)


def list_kitti_sequences(root: str) -> list[str]:
    """Names of the complete sequence folders under ``root/sequences`` (sorted)."""
    seq_dir = os.path.join(root, "sequences")
    if not os.path.isdir(seq_dir):
        raise FileNotFoundError(f"KITTI sequences folder not found: {seq_dir}")
    return sorted((e for e in os.listdir(seq_dir) if not e.startswith(".") and os.path.isdir(os.path.join(seq_dir, e))),
                  key=natural_key)


def default_camera(seq_dir: str) -> str:
    """``image_2`` (KITTI's left colour camera) when ``seq_dir`` has it, else the one
    ``image_0`` .. ``image_3`` folder it has (a copy with the gray cameras only, e.g. the
    odometry benchmark's ``data_odometry_gray``: ``image_0`` when both gray ones are there)."""
    present = [c for c in CAMERA_TO_P if os.path.isdir(os.path.join(seq_dir, c))]
    if "image_2" in present or not present:
        return "image_2"
    return present[0]


def open_kitti_sequence(root: str, name: str, camera: str | None = None, stride: int = 1, min_frames: int = 3,
                        require_poses: bool = False) -> Sequence:
    """Open sequence ``name`` (e.g. ``"00"``) of a KITTI odometry tree at ``root``.

    camera: ``image_0`` .. ``image_3`` (intrinsics from ``P0`` .. ``P3``); None:
    :func:`default_camera` (``image_2``, else the gray left ``image_0``). stride: keep every
    ``stride``-th frame. Every check (folders, calib line, image sizes and readability of the
    headers, pose and time counts, enough frames for a triplet) runs here, before any work,
    and raises a one-line :class:`DataError` / ``FileNotFoundError`` naming the file.
    """
    root = os.fspath(root)
    name = str(name)
    seq = os.path.join(root, "sequences", name)
    if camera is None:
        camera = default_camera(seq)
    if camera not in CAMERA_TO_P:
        raise DataError(f"camera must be one of {', '.join(CAMERA_TO_P)}, got {camera!r}")
    if not os.path.isdir(seq):
        raise FileNotFoundError(f"KITTI sequence folder not found: {seq}")
    img_dir = os.path.join(seq, camera)
    if not os.path.isdir(img_dir):
        raise FileNotFoundError(f"image folder not found: {img_dir}")
    calib = os.path.join(seq, "calib.txt")
    K = camera_geometry.intrinsics_from_kitti_calib(calib, CAMERA_TO_P[camera])
    files = sorted((e for e in os.listdir(img_dir) if e.lower().endswith(IMAGE_EXTENSIONS) and not e.startswith(".")),
                   key=natural_key)
    files = [os.path.join(img_dir, e) for e in files]
    n_all = len(files)
    size = check_frames(name, img_dir, files, stride, min_frames)
    keep = np.arange(0, n_all, stride)
    poses = None
    pose_path = os.path.join(root, "poses", f"{name}.txt")
    if os.path.isfile(pose_path):
        poses = read_pose_file(pose_path)
        if len(poses) != n_all:
            raise DataError(f"{pose_path}: {len(poses)} poses for {n_all} images in {img_dir}")
        poses = poses[keep]
    elif require_poses:
        raise FileNotFoundError(f"ground-truth poses not found: {pose_path}")
    times = None
    times_path = os.path.join(seq, "times.txt")
    if os.path.isfile(times_path):
        times = _read_times(times_path)
        if len(times) != n_all:
            raise DataError(f"{times_path}: {len(times)} timestamps for {n_all} images in {img_dir}")
        times = times[keep]
    depth_paths = None
    depth_dir = os.path.join(seq, "depth")
    if os.path.isdir(depth_dir):
        depth_all = [os.path.join(depth_dir, os.path.splitext(os.path.basename(p))[0] + ".npy") for p in files]
        if all(os.path.isfile(p) for p in depth_all):
            depth_paths = tuple(depth_all[k] for k in keep)
    return Sequence(name=name, image_size=size, K=np.asarray(K, np.float64), poses=poses, times=times,
                    paths=tuple(files[k] for k in keep), frame_ids=keep, stride=int(stride), depth_paths=depth_paths)

