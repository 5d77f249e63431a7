"""SIFT (the weight-free default) and ORB (a fast option) through OpenCV.

Matching is mutual nearest neighbours plus Lowe's ratio test: a keypoint of
image a is matched to its nearest descriptor in b when that one's nearest in
a is the keypoint again (mutual) and the distance ratio
``r = d_nearest / d_second_nearest`` (both in b) is below ``max_ratio``.

Confidence from the ratio (:func:`ratio_to_confidence`): a piecewise linear,
decreasing map with

- ``r = 0`` -> 1, ``r = confident_ratio`` -> 0.9, ``r = max_ratio`` -> 0,

so that the project-wide threshold 0.9 keeps exactly the matches with
``r <= confident_ratio`` and every match that passes the ratio test has a
confidence in (0, 1]. Defaults: ``max_ratio = 0.8`` (Lowe 2004: rejects about
90 % of false matches, loses under 5 % of correct ones) and
``confident_ratio = 0.7`` for SIFT; for ORB's Hamming distances
``max_ratio = 0.85`` and ``confident_ratio = 0.7``. The confident ratio is
where, on real KITTI frames, the share of matches within 1 px (Sampson) of the
true epipolar geometry drops: above it a match is kept for the solvers, below it
(and above ``max_ratio``) it is only a candidate (the figures:
docs/notes/issue-14-docs.md).
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from raumvo_jax.features._api import Features
from raumvo_jax.features._image import as_gray_uint8
from raumvo_jax.features._types import Matches

__all__ = ["SiftMatcher", "OrbMatcher", "ratio_to_confidence", "mutual_ratio_matches"]


def ratio_to_confidence(ratio, max_ratio: float, confident_ratio: float) -> np.ndarray:
    """Map Lowe's distance ratio to a confidence in [0, 1] (module docstring).

    ratio: (N,) in [0, 1]; 1 at ``r = 0``, 0.9 at ``r = confident_ratio``,
    0 at and beyond ``r = max_ratio``. Returns float32.
    """
    if not 0.0 < confident_ratio < max_ratio <= 1.0:
        raise ValueError(
            f"ratio_to_confidence: need 0 < confident_ratio < max_ratio <= 1, got {confident_ratio}, {max_ratio}"
        )
    r = np.asarray(ratio, np.float64)
    strong = 1.0 - 0.1 * r / confident_ratio
    weak = 0.9 * (max_ratio - r) / (max_ratio - confident_ratio)
    return np.clip(np.where(r <= confident_ratio, strong, weak), 0.0, 1.0).astype(np.float32)


def mutual_ratio_matches(distances: np.ndarray, max_ratio: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mutual nearest neighbours that pass the ratio test.

    distances: (Na, Nb) descriptor distances (any metric, >= 0).
    Returns ``(index_a (M,), index_b (M,), ratio (M,))``, sorted by index_a.
    The ratio is ``d1 / d2`` of a's two nearest neighbours in b; a pair with
    fewer than two candidates in b, or with ``d2 = 0``, cannot pass.
    """
    na, nb = distances.shape
    if na == 0 or nb < 2:
        empty = np.zeros((0,), np.int64)
        return empty, empty, np.zeros((0,), np.float64)
    nearest_b = np.argmin(distances, axis=1)
    nearest_a = np.argmin(distances, axis=0)
    two = np.partition(distances, 1, axis=1)[:, :2]
    d1, d2 = two[:, 0], two[:, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(d2 > 0, d1 / np.where(d2 > 0, d2, 1.0), 1.0)
    index_a = np.arange(na)
    keep = (nearest_a[nearest_b] == index_a) & (ratio < max_ratio)
    return index_a[keep], nearest_b[keep], ratio[keep]


def _euclidean(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a.astype(np.float64)
    b = b.astype(np.float64)
    sq = np.sum(a * a, 1)[:, None] + np.sum(b * b, 1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(sq, 0.0))


def _hamming(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    bits_a = np.unpackbits(a, axis=1).astype(np.float32)
    bits_b = np.unpackbits(b, axis=1).astype(np.float32)
    # |a xor b| = |a| + |b| - 2 a.b for 0/1 vectors; exact in float32 for 256 bits
    return (bits_a.sum(1)[:, None] + bits_b.sum(1)[None, :] - 2.0 * bits_a @ bits_b.T).astype(np.float64)


class _OpenCVMatcher:
    name = "?"
    _distance = staticmethod(_euclidean)
    _descriptor_dtype = np.float32
    _descriptor_dim = 128

    def __init__(self, max_keypoints: int, max_ratio: float, confident_ratio: float):
        if int(max_keypoints) < 1:
            raise ValueError(f"{self.name}: max_keypoints must be >= 1, got {max_keypoints}")
        ratio_to_confidence(np.zeros(1), max_ratio, confident_ratio)  # validates the ratios
        self.max_keypoints = int(max_keypoints)
        self.max_ratio = float(max_ratio)
        self.confident_ratio = float(confident_ratio)

    @property
    def settings(self) -> dict[str, Any]:
        return {
            "matcher": self.name,
            "max_keypoints": self.max_keypoints,
            "max_ratio": self.max_ratio,
            "confident_ratio": self.confident_ratio,
        }

    def _detector(self):
        raise NotImplementedError

    def detect(self, image, name: str = "image") -> Features:
        """Keypoints and descriptors of one image (see ``match_pair`` for accepted images)."""
        gray = as_gray_uint8(image, name)
        keypoints, descriptors = self._detector().detectAndCompute(gray, None)
        size = (int(gray.shape[1]), int(gray.shape[0]))
        if descriptors is None or len(keypoints) == 0:
            return Features(np.zeros((0, 2), np.float32), np.zeros((0, self._descriptor_dim), self._descriptor_dtype),
                            np.zeros((0,), np.float32), size)
        # OpenCV may return a few more than nfeatures (equal responses); keep the strongest
        order = np.argsort([-k.response for k in keypoints], kind="stable")[: self.max_keypoints]
        points = np.array([keypoints[i].pt for i in order], np.float32).reshape(-1, 2)
        scores = np.array([keypoints[i].response for i in order], np.float32)
        return Features(points, descriptors[order].astype(self._descriptor_dtype), scores, size)

    def match(self, features_a: Features, features_b: Features) -> Matches:
        """Mutual nearest neighbours + ratio test; confidence from the ratio."""
        if features_a.num_keypoints == 0 or features_b.num_keypoints == 0:
            return Matches.empty()
        distances = self._distance(features_a.descriptors, features_b.descriptors)
        ia, ib, ratio = mutual_ratio_matches(distances, self.max_ratio)
        return Matches(
            features_a.keypoints[ia].astype(np.float32),
            features_b.keypoints[ib].astype(np.float32),
            ratio_to_confidence(ratio, self.max_ratio, self.confident_ratio),
        )


class SiftMatcher(_OpenCVMatcher):
    """OpenCV SIFT, at most ``max_keypoints`` per image (strongest responses), L2 distances."""

    name = "sift"

    def __init__(self, max_keypoints: int = 2000, max_ratio: float = 0.8, confident_ratio: float = 0.7):
        super().__init__(max_keypoints, max_ratio, confident_ratio)

    def _detector(self):
        return cv2.SIFT_create(nfeatures=self.max_keypoints)


class OrbMatcher(_OpenCVMatcher):
    """OpenCV ORB, at most ``max_keypoints`` per image, Hamming distances."""

    name = "orb"
    _distance = staticmethod(_hamming)
    _descriptor_dtype = np.uint8
    _descriptor_dim = 32

    def __init__(self, max_keypoints: int = 2000, max_ratio: float = 0.85, confident_ratio: float = 0.7):
        super().__init__(max_keypoints, max_ratio, confident_ratio)

    def _detector(self):
        return cv2.ORB_create(nfeatures=self.max_keypoints)
