"""Fixed-size batches over pairs (one compiled shape per network or solver) and the pose-network pass."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np


def batches(num: int, size: int):
    """(start, stop) of consecutive batches of ``size`` covering ``range(num)``; the last may be short."""
    for start in range(0, num, size):
        yield start, min(start + size, num)


def pad_batch(arr: np.ndarray, size: int) -> np.ndarray:
    """Pad axis 0 to ``size`` by repeating the last element (one compiled shape)."""
    if arr.shape[0] == size:
        return arr
    reps = np.repeat(arr[-1:], size - arr.shape[0], axis=0)
    return np.concatenate([arr, reps], axis=0)


def progress_bar(iterable, total: int, desc: str, enabled: bool, unit: str = "batch"):
    """``iterable`` itself, or wrapped in a tqdm bar when ``enabled``."""
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit=unit, leave=False)


def predict_pose_vectors(frame: Callable[[int], np.ndarray], num_frames: int,
                         predict_pose: Callable[[np.ndarray, np.ndarray], Any], batch_size: int = 8,
                         progress: bool = False) -> np.ndarray:
    """Run the pose network on consecutive pairs in batches.

    frame(i) -> (H, W, 3) float32 in [0, 1] at the network size; predict_pose(images_a
    (B, H, W, 3), images_b) -> (B, 6) ``[t, omega]`` of ``T_a_b``. Returns (N - 1, 6) float64.
    Each frame is read once; the last batch is padded to ``batch_size``. A non-finite output
    raises ``FloatingPointError`` naming the first bad pair.
    """
    num_pairs = num_frames - 1
    out = np.zeros((max(num_pairs, 0), 6), np.float64)
    cache: dict[int, np.ndarray] = {}
    for start, stop in progress_bar(batches(num_pairs, batch_size), -(-num_pairs // batch_size), "pose network",
                                    progress):
        for i in list(cache):
            if i < start:
                del cache[i]
        for i in range(start, stop + 1):
            if i not in cache:
                cache[i] = np.asarray(frame(i), np.float32)
        images_a = pad_batch(np.stack([cache[i] for i in range(start, stop)]), batch_size)
        images_b = pad_batch(np.stack([cache[i + 1] for i in range(start, stop)]), batch_size)
        vec = np.asarray(predict_pose(images_a, images_b), np.float64)
        if vec.shape != (batch_size, 6):
            raise ValueError(f"odometry: the pose function returned shape {vec.shape}, expected ({batch_size}, 6)")
        out[start:stop] = vec[: stop - start]
    if not np.all(np.isfinite(out)):
        bad = int(np.argmax(~np.all(np.isfinite(out), axis=1)))
        raise FloatingPointError(f"odometry: the pose network returned non-finite values (first at pair {bad})")
    return out
