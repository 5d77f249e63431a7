"""A model's depth errors on sequences with ground-truth depth: the one depth path of every report.

:func:`sequence_depth_scores` (one sequence, both :data:`REPORTED_SCALINGS`) and
:func:`mean_depth_scores` (plain means over sequences) serve the per-epoch evaluation, the
demo, the experiments and :func:`raumvo_jax.evaluation.evaluate_checkpoint`;
:func:`depth_frame_indices` picks frames spread over a sequence.
"""

from __future__ import annotations

import numpy as np

__all__ = ["depth_frame_indices", "sequence_depth_scores", "mean_depth_scores", "REPORTED_SCALINGS"]

# The two scalings every report gives: Monodepth2's per-image median and SC-SfMLearner's one
# scale per sequence (raumvo_jax.eval.depth).
REPORTED_SCALINGS = ("median", "sequence_median")
# The scalar entries of raumvo_jax.eval.depth_errors a report keeps (not the per-image lists).
_DEPTH_SCALARS = ("scale_median", "scale_std", "num_images", "num_pixels")


def depth_frame_indices(num_frames: int, count: int | None) -> np.ndarray:
    """(K,) int64 frame indices spread evenly over ``0 .. num_frames - 1``, first and last
    included: ``count`` of them (all ``num_frames`` when ``count`` is None or larger)."""
    if num_frames < 1:
        raise ValueError(f"depth: a sequence of {num_frames} frames has none to evaluate")
    if count is None or count >= num_frames:
        return np.arange(num_frames, dtype=np.int64)
    if count < 1:
        raise ValueError(f"depth: the number of frames to evaluate must be >= 1, got {count}")
    return np.unique(np.round(np.linspace(0.0, num_frames - 1.0, int(count))).astype(np.int64))


def sequence_depth_scores(model, sequence, indices=None, *, frame=None, batch_size: int = 8) -> dict | None:
    """The depth errors of ``model``'s depth network on ``sequence``: ``{scaling: scores}`` for
    :data:`REPORTED_SCALINGS`, or None when the sequence has no ground-truth depth (KITTI here).

    model: a ``raumvo_jax.train.Model`` (its ``predict_depth``, metres); sequence: a
    ``raumvo_jax.data`` sequence with ``depth(i)`` ((H, W) metres, 0 = none: the synthetic
    world's ``depth/`` folder); indices: the frames scored (default all); frame: ``i -> (h, w, 3)``
    float32 in [0, 1] at ``model.image_size`` (default ``odometry.network_frame`` of
    ``sequence.image(i)``, the training loader's resize). Each prediction is resized to the
    ground truth's size (``raumvo_jax.eval.depth.resize_depth``) and scored as Monodepth2 does
    (depths in (0.001, 80) m, no crop). scores: the seven errors of
    ``raumvo_jax.eval.DEPTH_ERRORS`` and ``scale_median``, ``scale_std``, ``num_images``,
    ``num_pixels`` (``raumvo_jax.eval.depth_errors``).
    """
    from raumvo_jax.eval import DEPTH_ERRORS, evaluate_depth_sequence

    if getattr(sequence, "depth_paths", None) is None:
        return None
    if frame is None:
        from raumvo_jax.odometry import network_frame

        size = tuple(model.image_size)
        frame = lambda i: network_frame(sequence.image(i), size)  # noqa: E731
    picked = np.arange(sequence.num_frames) if indices is None else np.asarray(indices, np.int64)
    result = evaluate_depth_sequence(model.predict_depth, (frame(int(i)) for i in picked),
                                     (sequence.depth(int(i)) for i in picked), batch_size=batch_size,
                                     scalings=REPORTED_SCALINGS, total=len(picked))
    return {scaling: {k: errors[k] for k in DEPTH_ERRORS + _DEPTH_SCALARS} for scaling, errors in result.items()}


def mean_depth_scores(per_sequence: dict) -> dict | None:
    """Plain means over sequences of :func:`sequence_depth_scores` results ``{name: scores or
    None}``: ``{scaling: {error: mean}, "sequences": [names averaged]}`` (``num_images`` and
    ``num_pixels`` summed); None when no sequence has ground-truth depth."""
    from raumvo_jax.eval import DEPTH_ERRORS

    have = {name: scores for name, scores in per_sequence.items() if scores is not None}
    if not have:
        return None
    out = {}
    for scaling in REPORTED_SCALINGS:
        rows = [scores[scaling] for scores in have.values()]
        out[scaling] = {k: float(np.mean([r[k] for r in rows])) for k in DEPTH_ERRORS + ("scale_median", "scale_std")}
        out[scaling].update({k: int(sum(r[k] for r in rows)) for k in ("num_images", "num_pixels")})
    out["sequences"] = list(have)
    return out
