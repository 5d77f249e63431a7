"""The one data type every matcher returns and every consumer of matches reads."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Matches(NamedTuple):
    """Keypoint matches between image a and image b.

    keypoints_a: (N, 2) float32 pixel coordinates ``(u, v)`` in image a
        (pixel centres at integers, see ``raumvo_jax.geometry.camera``).
    keypoints_b: (N, 2) float32, the matching points in image b.
    confidence: (N,) float32 in [0, 1]; one threshold (the paper's 0.9)
        keeps the confident matches of every matcher.
    """

    keypoints_a: np.ndarray
    keypoints_b: np.ndarray
    confidence: np.ndarray

    @classmethod
    def empty(cls) -> "Matches":
        z = np.zeros((0, 2), np.float32)
        return cls(z, z.copy(), np.zeros((0,), np.float32))

    @property
    def num_matches(self) -> int:
        return int(self.confidence.shape[0])
