"""Reader of the KITTI raw layout and the LiDAR depth ground truth of KITTI's depth benchmarks.

Layout (as KITTI ships it and Monodepth2 reads it)::

    ROOT/DATE/calib_cam_to_cam.txt         S_rect_0c (W H), R_rect_00 (3x3), P_rect_0c (3x4)
    ROOT/DATE/calib_velo_to_cam.txt        R (3x3), T (3): Velodyne -> unrectified camera 0
    ROOT/DATE/DRIVE/image_0c/data/0000000000.png       (c = 2 left colour, 3 right colour)
    ROOT/DATE/DRIVE/velodyne_points/data/0000000000.bin  float32 x, y, z, reflectance a point

``DRIVE`` is any folder name (``2011_09_26_drive_0002_sync``, or a sample's
``2011_09_26_drive_sfnd_sync``); a drive is named by its folder relative to ROOT,
``DATE/DRIVE``, as the lines of Monodepth2's split files do (``folder frame side``, side ``l``
= camera 2, ``r`` = camera 3).

Ground truth (:func:`lidar_depth`, :func:`project_scan`) is made as Monodepth2's
``kitti_utils.generate_depth_map``: Velodyne points with ``x >= 0`` (in front of the sensor)
are projected with ``P_velo_image = P_rect_0c @ R_rect_00 @ [R | T]`` (float64), pixel
``(round(u) - 1, round(v) - 1)`` (numpy's round-half-to-even; KITTI's MATLAB convention), kept
inside the image ``S_rect_0c`` = (W, H); where several points land on one pixel the smallest
depth is kept; negative depths become 0. The depth is the projection's third coordinate (z in
the rectified camera c, metres), or with ``velodyne_depth=True`` the point's Velodyne ``x``
(``generate_depth_map(..., vel_depth=True)``, what Monodepth2's ``export_gt_depth.py`` writes
for the Eigen split's ``gt_depths.npz``: the benchmark's published numbers use it).

Every reader check runs before any work and raises a one-line :class:`DataError` or
``FileNotFoundError`` naming the file (and line).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

import numpy as np

from raumvo_jax.data.sequence import DataError, Sequence, check_frames, natural_key

__all__ = ["RawCalib", "RawDrive", "read_raw_calib", "read_calib_file", "read_velodyne", "project_scan",
           "lidar_depth", "open_kitti_raw_drive", "list_kitti_raw_drives", "read_split_file",
           "open_kitti_raw_split", "SIDE_TO_CAMERA"]

SIDE_TO_CAMERA = {"l": 2, "r": 3, "2": 2, "3": 3}  # Monodepth2's side_map
_CAMERAS = (0, 1, 2, 3)


def read_calib_file(path: str) -> dict:
    """A KITTI raw calibration file as ``{key: (n,) float64 array or str}``.

    Each line is ``key: values``; values that are not all numbers (``calib_time: 09-Jan-2012
    13:57:47``) are kept as the stripped string. A line without ``:`` is a one-line
    :class:`DataError` naming the file and line; a missing file a ``FileNotFoundError``.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"KITTI raw calibration file not found: {path}")
    out: dict = {}
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            if not line.strip():
                continue
            key, sep, value = line.partition(":")
            if not sep:
                raise DataError(f"{path}:{lineno}: expected 'key: values', got {line.strip()[:60]!r}")
            value = value.strip()
            try:
                out[key.strip()] = np.array([float(v) for v in value.split()], np.float64)
            except ValueError:
                out[key.strip()] = value
    return out


def _numbers(calib: dict, path: str, key: str, size: int, what: str) -> np.ndarray:
    """``calib[key]`` as ``size`` finite float64 numbers, or a one-line DataError naming file and key."""
    if key not in calib:
        raise DataError(f"{path}: no '{key}:' line ({what})")
    value = calib[key]
    if isinstance(value, str) or value.size != size:
        got = "values that are not numbers" if isinstance(value, str) else f"{value.size} numbers"
        raise DataError(f"{path}: '{key}' must hold {size} numbers ({what}), got {got}")
    if not np.all(np.isfinite(value)):
        raise DataError(f"{path}: '{key}' holds a non-finite value")
    return value


@dataclass(frozen=True)
class RawCalib:
    """The calibration of one KITTI raw date for camera ``camera``.

    image_size: (W, H) pixels of the rectified camera (``S_rect_0c``); P_rect: (3, 4) float64
    rectified projection ``K [I | t]`` of camera c (pixels); R_rect: (3, 3) float64 ``R_rect_00``
    (unrectified camera 0 -> rectified); T_cam_velo: (4, 4) float64 ``[R | T]`` of
    ``calib_velo_to_cam.txt`` (Velodyne -> unrectified camera 0, metres).
    """

    camera: int
    image_size: tuple[int, int]
    P_rect: np.ndarray
    R_rect: np.ndarray
    T_cam_velo: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """(3, 3) float64 intrinsics of the rectified camera (the left block of ``P_rect``)."""
        return self.P_rect[:, :3].copy()

    @property
    def P_velo_image(self) -> np.ndarray:
        """(3, 4) float64 ``P_rect @ R_rect (4x4) @ T_cam_velo``: Velodyne point -> homogeneous pixel."""
        R = np.eye(4)
        R[:3, :3] = self.R_rect
        return self.P_rect @ R @ self.T_cam_velo


def read_raw_calib(calib_dir: str, camera: int = 2) -> RawCalib:
    """:class:`RawCalib` of camera ``camera`` (0..3) from ``calib_dir`` (``ROOT/DATE``)."""
    if camera not in _CAMERAS:
        raise DataError(f"KITTI raw camera must be one of 0, 1, 2, 3, got {camera!r}")
    calib_dir = os.fspath(calib_dir)
    c2c_path = os.path.join(calib_dir, "calib_cam_to_cam.txt")
    v2c_path = os.path.join(calib_dir, "calib_velo_to_cam.txt")
    c2c, v2c = read_calib_file(c2c_path), read_calib_file(v2c_path)
    size = _numbers(c2c, c2c_path, f"S_rect_0{camera}", 2, "image size W H")
    if np.any(size < 1) or np.any(size != np.round(size)):
        raise DataError(f"{c2c_path}: 'S_rect_0{camera}' must be a positive whole image size W H, got {size.tolist()}")
    P = _numbers(c2c, c2c_path, f"P_rect_0{camera}", 12, "3x4 projection").reshape(3, 4)
    if P[0, 0] <= 0 or P[1, 1] <= 0 or P[2, 2] != 1 or np.any(P[[1, 2, 2], [0, 0, 1]] != 0):
        raise DataError(f"{c2c_path}: 'P_rect_0{camera}' is not a rectified projection K [I | t]: {P.tolist()}")
    R_rect = _numbers(c2c, c2c_path, "R_rect_00", 9, "3x3 rotation").reshape(3, 3)
    T = np.eye(4)
    T[:3, :3] = _numbers(v2c, v2c_path, "R", 9, "3x3 rotation").reshape(3, 3)
    T[:3, 3] = _numbers(v2c, v2c_path, "T", 3, "translation in metres")
    for path, key, M in ((c2c_path, "R_rect_00", R_rect), (v2c_path, "R", T[:3, :3])):
        if not np.allclose(M @ M.T, np.eye(3), atol=1e-4):
            raise DataError(f"{path}: '{key}' is not a rotation matrix (R R^T differs from I by "
                            f"{np.abs(M @ M.T - np.eye(3)).max():.2g})")
    return RawCalib(camera=int(camera), image_size=(int(size[0]), int(size[1])), P_rect=P, R_rect=R_rect,
                    T_cam_velo=T)


def _check_velodyne(path: str) -> None:
    try:
        size = os.path.getsize(path)
    except OSError:
        raise FileNotFoundError(f"Velodyne scan not found: {path}") from None
    if size % 16:
        raise DataError(f"{path}: not a Velodyne scan ({size} bytes is not a whole number of points of "
                        "16 bytes: float32 x, y, z, reflectance)")


def read_velodyne(path: str) -> np.ndarray:
    """A Velodyne scan (N, 4) float32: x forward, y left, z up (metres), reflectance."""
    path = os.fspath(path)
    _check_velodyne(path)
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def project_scan(points, P_velo_image, image_size, *, velodyne_depth: bool = False) -> np.ndarray:
    """Sparse depth (H, W) float64 metres (0 = no point) of Velodyne points, as Monodepth2.

    points: (N, 3) or (N, 4) Velodyne points (metres; a 4th column, the reflectance, is
    ignored); P_velo_image: (3, 4) Velodyne -> homogeneous pixel (:attr:`RawCalib.P_velo_image`);
    image_size: (W, H). The rules (module docstring): ``x >= 0`` kept, pixel ``round(u) - 1``,
    ``round(v) - 1`` inside the image, the smallest depth per pixel, negative depths 0; the
    depth is the projection's third coordinate, or the Velodyne ``x`` with ``velodyne_depth``.
    """
    points = np.asarray(points)
    P = np.asarray(P_velo_image, np.float64)
    if points.ndim != 2 or points.shape[1] not in (3, 4):
        raise ValueError(f"project_scan: expected (N, 3) or (N, 4) points, got shape {points.shape}")
    if P.shape != (3, 4):
        raise ValueError(f"project_scan: expected a (3, 4) P_velo_image, got shape {P.shape}")
    W, H = int(image_size[0]), int(image_size[1])
    homogeneous = np.ones((points.shape[0], 4), np.float64)
    homogeneous[:, :3] = points[:, :3]
    homogeneous = homogeneous[homogeneous[:, 0] >= 0]
    image = homogeneous @ P.T
    with np.errstate(divide="ignore", invalid="ignore"):  # z = 0 gives inf / NaN pixels, dropped below
        col = np.round(image[:, 0] / image[:, 2]) - 1
        row = np.round(image[:, 1] / image[:, 2]) - 1
    depth = homogeneous[:, 0] if velodyne_depth else image[:, 2]
    inside = (col >= 0) & (row >= 0) & (col < W) & (row < H)
    flat = row[inside].astype(np.int64) * W + col[inside].astype(np.int64)
    depth = depth[inside]
    order = np.lexsort((depth, flat))  # by pixel, then by depth: the first of each pixel is its nearest
    flat, depth = flat[order], depth[order]
    first = np.ones(flat.size, bool)
    first[1:] = flat[1:] != flat[:-1]
    out = np.zeros(H * W, np.float64)
    out[flat[first]] = np.maximum(depth[first], 0.0)
    return out.reshape(H, W)


def lidar_depth(calib_dir: str, velodyne_bin: str, camera: int = 2, *, velodyne_depth: bool = False) -> np.ndarray:
    """The depth ground truth (H, W) float64 metres (0 = no point) of a Velodyne scan in camera
    ``camera``'s rectified image, as Monodepth2's ``generate_depth_map(calib_dir, velodyne_bin,
    camera, velodyne_depth)`` (module docstring). calib_dir: ``ROOT/DATE``."""
    calib = read_raw_calib(calib_dir, camera)
    return project_scan(read_velodyne(velodyne_bin), calib.P_velo_image, calib.image_size,
                        velodyne_depth=velodyne_depth)


@dataclass(frozen=True)
class RawDrive:
    """One camera of a KITTI raw drive: its frames, calibration and Velodyne scans.

    sequence: the frames (``Sequence``, K = the rectified camera's intrinsics, no poses;
    ``frame_ids`` = KITTI's frame numbers, from the file names); folder: ``DATE/DRIVE``
    relative to the root; calib_dir: ``ROOT/DATE``; calib: :class:`RawCalib`;
    velodyne_paths: the scan of each frame, or None when the drive has none.
    """

    sequence: Sequence
    folder: str
    calib_dir: str
    calib: RawCalib
    velodyne_paths: tuple[str, ...] | None

    def lidar_depth(self, i: int, *, velodyne_depth: bool = False) -> np.ndarray:
        """(H, W) float64 metres: frame ``i``'s ground truth (:func:`lidar_depth`)."""
        if self.velodyne_paths is None:
            raise DataError(f"{self.folder}: the drive has no velodyne_points/data folder")
        return project_scan(read_velodyne(self.velodyne_paths[i]), self.calib.P_velo_image, self.calib.image_size,
                            velodyne_depth=velodyne_depth)


def _frame_number(path: str) -> int:
    stem = os.path.splitext(os.path.basename(path))[0]
    if not re.fullmatch(r"\d+", stem):
        raise DataError(f"{path}: a KITTI raw frame is named by its number (0000000000.png)")
    return int(stem)


def _drive_paths(root: str, folder: str, camera: int) -> tuple[str, str, str]:
    """(drive folder, image folder, calib dir) of ``folder`` = ``DATE/DRIVE``, checked."""
    parts = [p for p in folder.replace(os.sep, "/").split("/") if p]
    if len(parts) != 2:
        raise DataError(f"KITTI raw drive must be named DATE/DRIVE (e.g. 2011_09_26/2011_09_26_drive_0002_sync), "
                        f"got {folder!r}")
    drive = os.path.join(root, *parts)
    if not os.path.isdir(drive):
        raise FileNotFoundError(f"KITTI raw drive folder not found: {drive}")
    img_dir = os.path.join(drive, f"image_0{camera}", "data")
    if not os.path.isdir(img_dir):
        raise FileNotFoundError(f"image folder not found: {img_dir}")
    return drive, img_dir, os.path.join(root, parts[0])


def open_kitti_raw_drive(root: str, folder: str, camera: int = 2, frames=None, *, require_velodyne: bool = True,
                         min_frames: int = 1) -> RawDrive:
    """Open camera ``camera`` (2 or 3: colour; 0, 1: grey) of drive ``folder`` (``DATE/DRIVE``) under ``root``.

    frames: KITTI frame numbers to keep, in that order (default: every image of the folder, in
    name order). Checks here, before any work: the folders, both calibration files, every
    image's header and size against ``S_rect_0c``, and (``require_velodyne``, or when the
    folder exists) a scan of whole points for every frame. The sequence is named after the
    drive folder (``DRIVE``, with ``_image_0c`` appended for cameras other than 2).
    """
    root, folder = os.fspath(root), str(folder)
    if camera not in _CAMERAS:
        raise DataError(f"KITTI raw camera must be one of 0, 1, 2, 3, got {camera!r}")
    drive, img_dir, calib_dir = _drive_paths(root, folder, camera)
    calib = read_raw_calib(calib_dir, camera)
    if frames is None:
        files = sorted((e for e in os.listdir(img_dir) if e.lower().endswith(".png") and not e.startswith(".")),
                       key=natural_key)
        files = [os.path.join(img_dir, e) for e in files]
    else:
        files = [os.path.join(img_dir, f"{int(k):010d}.png") for k in frames]
        for path in files:
            if not os.path.isfile(path):
                raise FileNotFoundError(f"image not found: {path}")
    ids = np.array([_frame_number(p) for p in files], np.int64)
    size = check_frames(folder, img_dir, files, 1, min_frames)
    if size != calib.image_size:
        raise DataError(f"{files[0]}: image is {size[0]}x{size[1]}, {calib_dir}/calib_cam_to_cam.txt's "
                        f"S_rect_0{camera} is {calib.image_size[0]}x{calib.image_size[1]}")
    velo_dir = os.path.join(drive, "velodyne_points", "data")
    velodyne = None
    if require_velodyne or os.path.isdir(velo_dir):
        velodyne = tuple(os.path.join(velo_dir, f"{k:010d}.bin") for k in ids)
        for path in velodyne:
            _check_velodyne(path)
    name = os.path.basename(drive) + ("" if camera == 2 else f"_image_0{camera}")
    seq = Sequence(name=name, image_size=size, K=calib.K, poses=None, times=None, paths=tuple(files),
                   frame_ids=ids, stride=1)
    return RawDrive(sequence=seq, folder="/".join(folder.replace(os.sep, "/").strip("/").split("/")),
                    calib_dir=calib_dir, calib=calib, velodyne_paths=velodyne)


def list_kitti_raw_drives(root: str) -> list[str]:
    """The drives ``DATE/DRIVE`` under ``root`` (folders holding ``image_02/data``), sorted."""
    root = os.fspath(root)
    if not os.path.isdir(root):
        raise FileNotFoundError(f"KITTI raw root not found: {root}")
    out = []
    for date in sorted(e for e in os.listdir(root) if not e.startswith(".")):
        if not os.path.isdir(os.path.join(root, date)):
            continue
        for drive in sorted(os.listdir(os.path.join(root, date)), key=natural_key):
            if os.path.isdir(os.path.join(root, date, drive, "image_02", "data")):
                out.append(f"{date}/{drive}")
    if not out:
        raise DataError(f"{root}: no KITTI raw drive (DATE/DRIVE/image_02/data) found")
    return out


def read_split_file(path: str) -> list[tuple[str, int, int]]:
    """A Monodepth2 split file: one ``folder frame side`` a line -> ``[(folder, frame, camera)]``.

    folder: ``DATE/DRIVE``; frame: KITTI's frame number (``0000000010`` or ``10``); side: ``l``
    / ``2`` (camera 2) or ``r`` / ``3`` (camera 3). Blank lines are skipped; a malformed or
    repeated line is a one-line :class:`DataError` naming the file and line.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"split file not found: {path}")
    out, seen = [], {}
    with open(path) as f:
        for lineno, line in enumerate(f, 1):
            fields = line.split()
            if not fields:
                continue
            if len(fields) != 3 or not fields[1].isdigit() or fields[2] not in SIDE_TO_CAMERA:
                raise DataError(f"{path}:{lineno}: expected 'DATE/DRIVE FRAME SIDE' (side l or r), "
                                f"got {line.strip()[:80]!r}")
            entry = (fields[0].strip("/"), int(fields[1]), SIDE_TO_CAMERA[fields[2]])
            if entry in seen:
                raise DataError(f"{path}:{lineno}: repeats line {seen[entry]}")
            seen[entry] = lineno
            out.append(entry)
    if not out:
        raise DataError(f"{path}: empty split file")
    return out


def open_kitti_raw_split(root: str, split_path: str, *, require_velodyne: bool = True) -> list[RawDrive]:
    """The frames of a split file (:func:`read_split_file`) under ``root``: one :class:`RawDrive`
    per (drive, camera), in the order they first appear, each holding its frames in file order."""
    groups: dict = {}
    for folder, frame, camera in read_split_file(split_path):
        groups.setdefault((folder, camera), []).append(frame)
    return [open_kitti_raw_drive(root, folder, camera, frames, require_velodyne=require_velodyne)
            for (folder, camera), frames in groups.items()]
