"""Training-time augmentation: Monodepth2's colour jitter and a horizontal flip.

Colour jitter follows torchvision's ``ColorJitter(brightness=0.2, contrast=0.2,
saturation=0.2, hue=0.1)`` as Monodepth2 uses it: one set of factors per sample, applied to
all its frames, the four operations in a random order; brightness scales, contrast blends
with the mean grey level of each image, saturation blends with the grey image (ITU-R 601
weights 0.299, 0.587, 0.114), hue rotates the HSV hue by a fraction of the circle; results are
clipped to [0, 1] after each step. It is applied to the network inputs only.

The flip mirrors a whole triplet: images ``u -> W - 1 - u``, intrinsics with
``geometry.camera.flip_intrinsics_horizontally``, keypoints likewise, ground-truth relative
poses with ``geometry.camera.flip_pose_horizontally``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from raumvo_jax.geometry import camera

__all__ = ["ColorJitter", "sample_color_jitter", "apply_color_jitter", "flip_triplet", "GREY_WEIGHTS"]

GREY_WEIGHTS = np.array([0.299, 0.587, 0.114], np.float32)


@dataclass(frozen=True)
class ColorJitter:
    """Factors of one jitter: brightness, contrast, saturation (multiplicative, 1 = none),
    hue (fraction of the colour circle, 0 = none), order: permutation of (0, 1, 2, 3)."""

    brightness: float
    contrast: float
    saturation: float
    hue: float
    order: tuple[int, int, int, int]


def sample_color_jitter(rng: np.random.Generator, brightness=0.2, contrast=0.2, saturation=0.2, hue=0.1) -> ColorJitter:
    """Draw factors as torchvision's ``ColorJitter.get_params``."""
    b = float(rng.uniform(max(0.0, 1 - brightness), 1 + brightness))
    c = float(rng.uniform(max(0.0, 1 - contrast), 1 + contrast))
    s = float(rng.uniform(max(0.0, 1 - saturation), 1 + saturation))
    h = float(rng.uniform(-hue, hue))
    order = tuple(int(i) for i in rng.permutation(4))
    return ColorJitter(b, c, s, h, order)


def _jitter_one(img: np.ndarray, jitter: ColorJitter) -> np.ndarray:
    """Jitter one (H, W, 3) float32 image in place (cv2 kernels: one pass per operation)."""
    for op in jitter.order:
        if op == 0:
            img *= np.float32(jitter.brightness)
        elif op == 1:
            mean = float(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).mean())  # ITU-R 601 weights, as torchvision
            img *= np.float32(jitter.contrast)
            img += np.float32((1 - jitter.contrast) * mean)
        elif op == 2:
            grey = cv2.cvtColor(cv2.cvtColor(img, cv2.COLOR_RGB2GRAY), cv2.COLOR_GRAY2RGB)
            cv2.addWeighted(img, float(jitter.saturation), grey, float(1 - jitter.saturation), 0.0, dst=img)
        elif jitter.hue != 0.0:
            hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)  # float input: H in degrees [0, 360)
            h = hsv[..., 0]
            h += np.float32(360.0 * jitter.hue)
            h[h >= 360.0] -= np.float32(360.0)
            h[h < 0.0] += np.float32(360.0)
            cv2.cvtColor(hsv, cv2.COLOR_HSV2RGB, dst=img)
        np.clip(img, 0.0, 1.0, out=img)
    return img


def apply_color_jitter(images: np.ndarray, jitter: ColorJitter) -> np.ndarray:
    """Jitter (..., H, W, 3) float32 RGB images in [0, 1]; returns a new float32 array.

    The same factors for every image; contrast uses each image's own mean grey level.
    """
    out = np.array(images, np.float32, copy=True, order="C")
    flat = out.reshape((-1,) + out.shape[-3:])
    for k in range(flat.shape[0]):
        _jitter_one(flat[k], jitter)
    return out


def flip_triplet(images: np.ndarray, K: np.ndarray, keypoints: tuple[np.ndarray, ...] = (), poses: np.ndarray | None = None):
    """Mirror left-right: images (..., H, W, C), K (3, 3), keypoints (..., 2) in pixels,
    poses (..., 4, 4) relative poses. Returns ``(images, K, keypoints, poses)``."""
    W = images.shape[-2]
    images = images[..., ::-1, :]
    K = np.asarray(camera.flip_intrinsics_horizontally(np.asarray(K), W))
    flipped = []
    for kp in keypoints:
        kp = np.array(kp, copy=True)
        kp[..., 0] = (W - 1) - kp[..., 0]
        flipped.append(kp)
    if poses is not None:
        poses = np.asarray(camera.flip_pose_horizontally(np.asarray(poses)))
    return images, K, tuple(flipped), poses
