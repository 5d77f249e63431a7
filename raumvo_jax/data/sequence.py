"""The ``Sequence`` type every reader returns, and the image-file checks they share.

A :class:`Sequence` is an ordered list of image files of one camera with intrinsics and,
when known, ground-truth poses (``T_world_cam``, KITTI convention) and timestamps. A frame
stride is applied by the reader: frame ``i`` of a sequence opened with stride ``s`` is file
``i * s`` of the folder (``frame_ids[i]``).
"""

from __future__ import annotations

import os
import re
import struct
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Sequence", "DataError", "image_size_of", "IMAGE_EXTENSIONS", "natural_key"]

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".ppm", ".pgm", ".tif", ".tiff")


class DataError(ValueError):
    """Bad input data; the message is one line and names the file or folder."""


def natural_key(name: str):
    """Sort key that orders ``img2.png`` before ``img10.png``."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _png_size(path: str, head: bytes, size_bytes: int) -> tuple[int, int]:
    if len(head) < 24 or head[12:16] != b"IHDR":
        raise DataError(f"{path}: not a valid PNG file (no IHDR header)")
    w, h = struct.unpack(">II", head[16:24])
    with open(path, "rb") as f:
        f.seek(max(0, size_bytes - 12))
        tail = f.read(12)
    if tail[4:8] != b"IEND":
        raise DataError(f"{path}: truncated PNG file (no IEND chunk at the end)")
    return int(w), int(h)


def _jpeg_size(path: str, size_bytes: int) -> tuple[int, int]:
    with open(path, "rb") as f:
        data = f.read()
    if not data.rstrip(b"\x00").endswith(b"\xff\xd9"):
        raise DataError(f"{path}: truncated JPEG file (no end-of-image marker)")
    i = 2
    while i + 9 < len(data):
        if data[i] != 0xFF:
            i += 1
            continue
        marker = data[i + 1]
        if marker in (0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return int(w), int(h)
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2:i + 4])
        i += 2 + length
    raise DataError(f"{path}: not a valid JPEG file (no frame header)")


def image_size_of(path: str) -> tuple[int, int]:
    """``(W, H)`` of an image file without decoding it (PNG, JPEG; others are decoded).

    Raises :class:`DataError` naming the file when it is unreadable or truncated.
    """
    try:
        size_bytes = os.path.getsize(path)
        with open(path, "rb") as f:
            head = f.read(32)
    except OSError as exc:
        raise DataError(f"{path}: cannot read image file ({exc.strerror})") from None
    if head.startswith(b"\x89PNG\r\n\x1a\n"):
        return _png_size(path, head, size_bytes)
    if head.startswith(b"\xff\xd8"):
        return _jpeg_size(path, size_bytes)
    img = cv2.imread(path, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise DataError(f"{path}: not a readable image file")
    return int(img.shape[1]), int(img.shape[0])


@dataclass(frozen=True)
class Sequence:
    """One camera's image sequence.

    name: str; image_size: (W, H) pixels; K: (3, 3) float64 intrinsics at ``image_size``;
    poses: (N, 4, 4) float64 ``T_world_cam`` (world = first file's camera) or None;
    times: (N,) float64 seconds or None; paths: the N image files (after the stride);
    frame_ids: (N,) int index of each frame in the folder; depth_paths: N ``.npy`` depth maps
    (float32 metres, 0 = none) or None; stride: the frame stride applied.
    """

    name: str
    image_size: tuple[int, int]
    K: np.ndarray
    poses: np.ndarray | None
    times: np.ndarray | None
    paths: tuple[str, ...]
    frame_ids: np.ndarray
    stride: int = 1
    depth_paths: tuple[str, ...] | None = None

    @property
    def num_frames(self) -> int:
        return len(self.paths)

    def __len__(self) -> int:
        return len(self.paths)

    def image_path(self, i: int) -> str:
        return self.paths[i]

    def image(self, i: int) -> np.ndarray:
        """Frame ``i`` as (H, W, 3) uint8 RGB (grey images are repeated to 3 channels)."""
        path = self.paths[i]
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise DataError(f"{path}: cannot decode image (unreadable or truncated)")
        if (img.shape[1], img.shape[0]) != tuple(self.image_size):
            raise DataError(f"{path}: image is {img.shape[1]}x{img.shape[0]}, the sequence's first image is "
                            f"{self.image_size[0]}x{self.image_size[1]}")
        return np.ascontiguousarray(img[..., ::-1])

    def depth(self, i: int) -> np.ndarray:
        """Ground-truth depth (H, W) float32 metres of frame ``i`` (synthetic data only)."""
        if self.depth_paths is None:
            raise DataError(f"sequence {self.name}: has no depth maps")
        path = self.depth_paths[i]
        try:
            d = np.load(path)
        except (OSError, ValueError) as exc:
            raise DataError(f"{path}: cannot read depth map ({exc})") from None
        if d.shape != (self.image_size[1], self.image_size[0]):
            raise DataError(f"{path}: depth map has shape {d.shape}, expected {(self.image_size[1], self.image_size[0])}")
        return d.astype(np.float32, copy=False)

    def relative_pose(self, i: int, j: int) -> np.ndarray | None:
        """``T_i_j = inv(T_w_i) @ T_w_j`` (4, 4) float64, or None without poses."""
        if self.poses is None:
            return None
        from raumvo_jax.geometry import se3

        return se3.relative(self.poses[i], self.poses[j])


def check_frames(name: str, folder: str, files: list[str], stride: int, min_frames: int) -> tuple[int, int]:
    """Shared checks: stride, frame count, readable files of one size. Returns (W, H)."""
    if not isinstance(stride, (int, np.integer)) or stride < 1:
        raise DataError(f"{folder}: stride must be a positive integer, got {stride!r}")
    if not files:
        raise DataError(f"{folder}: no images ({', '.join(IMAGE_EXTENSIONS)}) found")
    n = len(files[::stride])
    if n < min_frames:
        what = "a triplet" if min_frames == 3 else f"{min_frames} frames"
        if len(files) >= min_frames:
            raise DataError(f"{folder}: stride {stride} leaves {n} of {len(files)} frames, too few for {what}")
        raise DataError(f"{folder}: {len(files)} frame(s), too few for {what}")
    size = None
    for path in files:
        s = image_size_of(path)
        if size is None:
            size = s
        elif s != size:
            raise DataError(f"{path}: image is {s[0]}x{s[1]}, the sequence's first image "
                            f"{os.path.basename(files[0])} is {size[0]}x{size[1]}")
    return size
