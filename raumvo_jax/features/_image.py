"""Input checks and grey conversion shared by every matcher (private)."""

from __future__ import annotations

import cv2
import numpy as np


def _as_float(image, name: str) -> np.ndarray:
    """Check ``image`` (see :func:`as_gray_float`) and return it as float32 in [0, 1], either (H, W)
    or (H, W, 3 | 4), channels untouched."""
    array = np.asarray(image)
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (3, 4)):
        raise ValueError(
            f"{name}: expected an (H, W), (H, W, 1), (H, W, 3) or (H, W, 4) image, got shape {array.shape}"
        )
    if array.shape[0] < 1 or array.shape[1] < 1:
        raise ValueError(f"{name}: empty image of shape {array.shape}")
    if array.dtype == np.uint8:
        return array.astype(np.float32) / np.float32(255.0)
    if np.issubdtype(array.dtype, np.floating):
        if not np.all(np.isfinite(array)):
            raise ValueError(f"{name}: image contains NaN or inf")
        lo, hi = float(array.min()), float(array.max())
        if lo < 0.0 or hi > 1.0:
            raise ValueError(f"{name}: float images must lie in [0, 1], got values in [{lo:.4g}, {hi:.4g}]")
        return array.astype(np.float32)
    raise ValueError(f"{name}: expected a uint8 or float image, got dtype {array.dtype}")


def as_gray_float(image, name: str = "image") -> np.ndarray:
    """Return ``image`` as an (H, W) float32 grey image in [0, 1].

    Accepts (H, W), (H, W, 1), (H, W, 3) RGB or (H, W, 4) RGBA arrays, uint8
    (0..255) or floating point in [0, 1]. Colour is converted with OpenCV's
    RGB->grey weights (the same ones ``cv2.imread(..., IMREAD_GRAYSCALE)``
    applies), so images of different channel counts can be matched.
    Raises ``ValueError`` naming ``name`` for anything else.
    """
    gray = _as_float(image, name)
    if gray.ndim == 3:
        code = cv2.COLOR_RGB2GRAY if gray.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        gray = cv2.cvtColor(np.ascontiguousarray(gray), code)
    return np.ascontiguousarray(gray, dtype=np.float32)


def as_rgb_float(image, name: str = "image") -> np.ndarray:
    """Return ``image`` as an (H, W, 3) float32 RGB image in [0, 1], for detectors trained on colour.

    Accepts what :func:`as_gray_float` accepts; a grey image is repeated into the three channels
    and the alpha channel of RGBA is dropped. Raises ``ValueError`` naming ``name``.
    """
    array = _as_float(image, name)
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    return np.ascontiguousarray(array[:, :, :3], dtype=np.float32)


def as_gray_uint8(image, name: str = "image") -> np.ndarray:
    """(H, W) uint8 grey version of ``image`` (see :func:`as_gray_float`)."""
    array = np.asarray(image)
    if array.size == 0:
        as_gray_float(array, name)  # raises the message for empty images
    if array.dtype == np.uint8 and array.ndim == 2:
        return np.ascontiguousarray(array)
    if array.dtype == np.uint8 and array.ndim == 3 and array.shape[2] in (3, 4):
        code = cv2.COLOR_RGB2GRAY if array.shape[2] == 3 else cv2.COLOR_RGBA2GRAY
        return cv2.cvtColor(np.ascontiguousarray(array), code)
    gray = as_gray_float(array, name)
    return np.round(gray * np.float32(255.0)).astype(np.uint8)
