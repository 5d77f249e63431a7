"""The protocol every motion estimator of odometry follows, and the pose network (every mode's fallback).

A mode is a (rotation source, translation source) pair (``MODE_SOURCES``); each source is an
:class:`Estimator`: a batched call over all pairs of a sequence, ``estimator(pairs, prior) ->
Estimate``. ``pairs`` (:class:`Pairs`) holds what the estimators share: the padded matches,
the intrinsics, the depth network; ``prior`` is the motion known before the estimator runs
(the pose network's for a rotation source; for a translation source, the rotation chosen so
far with the rotation source's own translation direction). An :class:`Estimate` says, per
pair, which rotation and translation are valid, and carries the estimator's diagnostics
columns. The driver (``run_odometry``) takes each estimate where it is valid and the pose
network's elsewhere.

Pose convention: every motion is ``T_i_(i+1)`` of the pair (i, i + 1): rotations (P, 3, 3),
translations (P, 3) in the units of the estimator (metres for the pose network, PnP and the
scale alignment; unit length for F2F's direction).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

from raumvo_jax.geometry import se3
from raumvo_jax.odometry._batching import batches, pad_batch, predict_pose_vectors, progress_bar
from raumvo_jax.odometry._settings import SOURCE_NEEDS


class Estimate(NamedTuple):
    """Per-pair motions of one estimator over P pairs.

    rotation (P, 3, 3) float64 or None (a translation-only source), rotation_valid (P,) bool;
    translation (P, 3) float64 or None, translation_valid (P,) bool. Invalid entries may hold
    anything (NaN). diagnostics: ``{PairDiagnostics field: (P,) array}`` the estimator fills.
    pose_vectors: (P, 6) ``[t, omega]`` of the pose network (its estimate only).
    """

    rotation: np.ndarray | None
    rotation_valid: np.ndarray
    translation: np.ndarray | None
    translation_valid: np.ndarray
    diagnostics: Mapping[str, np.ndarray] = {}
    pose_vectors: np.ndarray | None = None


@dataclasses.dataclass
class Pairs:
    """The consecutive pairs of one sequence as the estimators see them.

    num_pairs: P = N - 1. frame(i) -> (H, W, 3) float32 in [0, 1] at the network size.
    batch_size: pairs per network or solver call. K: (3, 3) float64 intrinsics at the network
    size (None without matches). keypoints_a, keypoints_b (P, M, 2) float32 pixels at the network
    size, weights (P, M) float32, matches_used (P,) int64 (``pad_matches``); None without matches.
    enough: (P,) bool, the pairs with at least ``min_matches`` confident matches (the only ones
    a match-based estimator may use). predict_depth(images (B, H, W, 3)) -> (B, H, W, 1) metres.
    timings: seconds per stage, shared with the driver (depth network time goes to ``depth``).
    """

    num_pairs: int
    frame: Callable[[int], np.ndarray]
    batch_size: int
    progress: bool = False
    K: np.ndarray | None = None
    keypoints_a: np.ndarray | None = None
    keypoints_b: np.ndarray | None = None
    weights: np.ndarray | None = None
    matches_used: np.ndarray | None = None
    enough: np.ndarray | None = None
    predict_depth: Callable[[np.ndarray], Any] | None = None
    timings: dict[str, float] = dataclasses.field(default_factory=dict)

    def confident(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """The confident matches of pair p: keypoints_a, keypoints_b (n, 2) float32 pixels."""
        n = int(self.matches_used[p])
        keep = self.weights[p, :n] > 0
        return self.keypoints_a[p, :n][keep], self.keypoints_b[p, :n][keep]

    def depth_batches(self, desc: str) -> Iterator[tuple[int, int, np.ndarray]]:
        """(start, stop, depth (stop - start, H, W) float64 metres of each pair's first frame).

        The depth network runs on padded batches of ``batch_size`` frames; its time is added
        to ``timings["depth"]``.
        """
        self.timings.setdefault("depth", 0.0)
        steps = -(-self.num_pairs // self.batch_size)
        for start, stop in progress_bar(batches(self.num_pairs, self.batch_size), steps, desc, self.progress):
            t0 = time.perf_counter()
            images = pad_batch(np.stack([np.asarray(self.frame(i), np.float32) for i in range(start, stop)]),
                               self.batch_size)
            depth = np.asarray(self.predict_depth(images), np.float64)[: stop - start, ..., 0]
            self.timings["depth"] += time.perf_counter() - t0
            yield start, stop, depth


class Estimator(Protocol):
    """One source of motions: ``name`` is what the diagnostics record for the pairs it gave;
    ``needs`` the inputs beyond frames (``"matches"``, ``"depth"``)."""

    name: str
    needs: frozenset[str]

    def __call__(self, pairs: Pairs, prior: Estimate) -> Estimate: ...


# ----------------------------------------------------------------------------- pose network

@dataclasses.dataclass(frozen=True)
class PoseNetwork:
    """The pose network (Simple-Mono-VO): every pair's motion, and every other source's fallback.

    predict_pose(images_a (B, H, W, 3), images_b) -> (B, 6) ``[t, omega]`` of ``T_a_b``.
    ``prior`` is unused (None).
    """

    predict_pose: Callable[[np.ndarray, np.ndarray], Any]
    name: ClassVar[str] = "pose_net"
    needs: ClassVar[frozenset[str]] = SOURCE_NEEDS["pose_net"]

    def __call__(self, pairs: Pairs, prior: Estimate | None = None) -> Estimate:
        vectors = predict_pose_vectors(pairs.frame, pairs.num_pairs + 1, self.predict_pose, pairs.batch_size,
                                       pairs.progress)
        T = np.asarray(se3.from_pose_vector(vectors))
        valid = np.ones(pairs.num_pairs, bool)
        return Estimate(T[:, :3, :3], valid, T[:, :3, 3], valid, pose_vectors=vectors)
