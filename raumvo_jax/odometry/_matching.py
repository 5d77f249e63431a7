"""Matches for odometry: per-pair matches padded to fixed-size arrays, and a streaming matcher."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def pad_matches(matches_list, max_matches: int, confidence_threshold: float = 0.9, source_size=None,
                target_size=None):
    """Stack per-pair matches into fixed-size arrays for a batched solve.

    matches_list: P ``Matches`` in pixels of ``source_size`` (W, H), returned in pixels of
    ``target_size`` (both None: no rescaling). Keeps the ``max_matches`` most confident of
    each pair (``raumvo_jax.data.prepare_matches``, the training loader's rule). Returns
    keypoints_a, keypoints_b (P, max_matches, 2) float32, weights (P, max_matches) float32
    (1 for a kept match above the threshold, 0 for padding and the rest) and matches_used
    (P,) int64 (the weights' sums).
    """
    from raumvo_jax.data import prepare_matches

    if (source_size is None) != (target_size is None):
        raise ValueError("pad_matches: give both 'source_size' and 'target_size' or neither")
    size = (1, 1) if source_size is None else None
    num = len(matches_list)
    kp_a = np.zeros((num, max_matches, 2), np.float32)
    kp_b = np.zeros((num, max_matches, 2), np.float32)
    weights = np.zeros((num, max_matches), np.float32)
    for p, m in enumerate(matches_list):
        kp_a[p], kp_b[p], weights[p], n = prepare_matches(m, size or source_size, size or target_size, max_matches,
                                                          confidence_threshold)
        # Padding repeats a real keypoint (weight 0) so that bearings stay finite and distinct.
        if 0 < n < max_matches:
            kp_a[p, n:] = kp_a[p, 0]
            kp_b[p, n:] = kp_b[p, 0]
    return kp_a, kp_b, weights, weights.sum(axis=1).astype(np.int64)


def streaming_matcher(matcher, image: Callable[[int], np.ndarray]) -> Callable[[int], Any]:
    """``pair_matches(p)`` for consecutive pairs that detects each frame once.

    matcher: a name of ``raumvo_jax.features.MATCHER_NAMES`` or a ``Matcher``; image(i) ->
    the frame to detect in (any image ``Matcher.detect`` accepts). Features of frame p + 1
    are kept for pair p + 1, as the match cache builder does.
    """
    from raumvo_jax.features import get_matcher

    m = get_matcher(matcher) if isinstance(matcher, str) else matcher
    features: dict[int, Any] = {}

    def feats(i: int):
        if i not in features:
            for j in [j for j in features if j < i - 1]:
                del features[j]
            features[i] = m.detect(image(i), name=f"frame {i}")
        return features[i]

    def pair_matches(p: int):
        return m.match(feats(p), feats(p + 1))

    return pair_matches
