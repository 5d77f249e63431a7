"""The training loop's per-epoch odometry and depth, built from a run's config (the CLI layer's glue).

:func:`make_epoch_evaluator` returns ``evaluate(model, phase) -> dict`` for
:func:`raumvo_jax.train.train`; it lives outside ``raumvo_jax.train`` so that training does
not import :mod:`raumvo_jax.odometry` (docs/DEVELOPING.md, layers). :func:`train_evaluated`
is training with it, as ``raumvo train``, the demo and the experiments run it.
:func:`sequence_depth_scores` (a model's depth errors on a sequence with ground-truth depth)
and :func:`mean_depth_scores` are the one depth path of every report: the per-epoch
evaluation, the demo, ``experiments/main_table.py`` and ``experiments/learning_check.py``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["odometry_settings", "make_epoch_evaluator", "train_evaluated", "depth_frame_indices",
           "sequence_depth_scores", "mean_depth_scores", "REPORTED_SCALINGS"]

# The two scalings every report gives: Monodepth2's per-image median and SC-SfMLearner's one
# scale per sequence (raumvo_jax.eval.depth).
REPORTED_SCALINGS = ("median", "sequence_median")
# The scalar entries of raumvo_jax.eval.depth_errors a report keeps (not the per-image lists).
_DEPTH_SCALARS = ("scale_median", "scale_std", "num_images", "num_pixels")


def odometry_settings(config, mode: str):
    """``OdometrySettings`` of a run's config: its matches and F2F as training used them.

    The matches as the training loader keeps them (``data.max_matches``,
    ``data.match_threshold``), F2F as the training step solves it (``f2f.min_matches``,
    ``f2f.max_steps``, ``f2f.robust``), pairs per network call ``eval.batch_size``.
    """
    from raumvo_jax import odometry

    return odometry.OdometrySettings(mode=mode, batch_size=config.eval.batch_size,
                                     max_matches=config.data.max_matches,
                                     confidence_threshold=config.data.match_threshold,
                                     min_matches=config.f2f.min_matches, f2f_max_steps=config.f2f.max_steps,
                                     f2f_robust=config.f2f.robust)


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


class _EvalFrames:
    """Resized uint8 frames (N, H, W, 3) of the evaluation sequences, read on first use and kept."""

    def __init__(self, sequences, image_size, max_frames):
        self.sequences = sequences
        self.image_size = tuple(image_size)
        self.max_frames = max_frames
        self._frames = None

    @property
    def frames(self) -> dict:
        if self._frames is None:
            from raumvo_jax.data import resize_image

            self._frames = {}
            for seq in self.sequences:
                n = seq.num_frames if self.max_frames is None else min(seq.num_frames, self.max_frames)
                self._frames[seq.name] = np.stack([resize_image(seq.image(i), self.image_size) for i in range(n)])
        return self._frames


def make_epoch_evaluator(config, sequences, caches=None):
    """``evaluate(model, phase) -> dict``: odometry of each sequence with the run's settings, KITTI metrics.

    config: the run's config; sequences: the evaluation sequences (the first
    ``eval.max_frames`` frames of each, resized to ``data.image_size``, are read on the first
    call); caches: ``{sequence name: MatchCache}`` or None. One path with ``raumvo odometry``:
    :func:`raumvo_jax.odometry.run_odometry` in mode ``pose_net`` (the pose network chained),
    or in phase 2 for a sequence with a match cache mode ``raumvo`` (F2F's rotation where it
    is valid), with :func:`odometry_settings`. Returns ``{"sequences": {name: metrics},
    "t_err": mean, "r_err": mean, "ate": mean (7-DoF), "f2f_success": fraction of pairs whose
    rotation is F2F's (None without F2F)}``; with F2F also ``"network"``: the same for the
    pose network's own rotations, from the same network pass. When some evaluation sequence has
    ground-truth depth (the synthetic world's ``depth/``), also ``"depth"``: the depth errors of
    ``eval.depth_frames`` frames spread over each such sequence, ``{"median": {abs_rel, ...,
    a3, ...}, "sequence_median": {...}, "sequences": {name: scores}}``
    (:func:`mean_depth_scores` of :func:`sequence_depth_scores`).
    """
    frames = _EvalFrames(sequences, config.data.image_size, config.eval.max_frames)

    def evaluate(model, phase: int) -> dict:
        return _evaluate(model, frames, config, caches, use_f2f=phase == 2 and caches is not None)

    return evaluate


def _evaluate(model, eval_frames: _EvalFrames, config, caches, use_f2f: bool) -> dict:
    from raumvo_jax import odometry
    from raumvo_jax.eval import average_metrics, evaluate_sequence
    from raumvo_jax.geometry import camera, se3

    size = tuple(model.image_size)
    per_sequence, network, from_f2f = {}, {}, []

    def scores(seq, T_w_cam, n):
        metrics = evaluate_sequence(seq.poses, T_w_cam, align="7dof", frames=np.arange(n))
        return {k: (None if v is None else float(v)) for k, v in metrics.items()
                if isinstance(v, (int, float, np.floating, np.integer)) or v is None}

    for seq in eval_frames.sequences:
        if seq.poses is None:
            continue
        frames = eval_frames.frames[seq.name]
        n = len(frames)
        cache = caches.get(seq.name) if (use_f2f and caches is not None) else None
        settings = odometry_settings(config, "pose_net" if cache is None else "raumvo")
        K = np.asarray(camera.resize_intrinsics(np.asarray(seq.K, np.float64), tuple(seq.image_size), size))
        frame_ids = np.asarray(seq.frame_ids)
        result = odometry.run_odometry(
            seq.name, n, lambda i, frames=frames: frames[i].astype(np.float32) / np.float32(255.0),
            model.predict_pose, settings, K=K,
            pair_matches=None if cache is None else (lambda p, cache=cache, ids=frame_ids: cache.pair(int(ids[p]))),
            match_size=None if cache is None else tuple(int(v) for v in cache.image_size))
        per_sequence[seq.name] = scores(seq, result.T_w_cam, n)
        if use_f2f:
            network[seq.name] = scores(seq, odometry.chain(se3.from_pose_vector(result.pose_vectors)), n)
            from_f2f.append(result.diagnostics.rotation_source == "f2f")

    def summary(by_sequence):  # the paper's plain means (None where a sequence has none)
        means = average_metrics(by_sequence, list(by_sequence)) or dict.fromkeys(("t_err", "r_err", "ate"))
        return {**means, "sequences": by_sequence}

    out = {**summary(per_sequence), "f2f_success": float(np.mean(np.concatenate(from_f2f))) if from_f2f else None}
    if use_f2f:
        out["network"] = {**summary(network), "f2f_success": None}
    depth = _epoch_depth(model, eval_frames, config)
    if depth is not None:
        out["depth"] = depth
    return out


def _epoch_depth(model, eval_frames: _EvalFrames, config) -> dict | None:
    """Depth errors on ``eval.depth_frames`` frames (spread evenly) of each evaluation sequence
    that has ground-truth depth: :func:`mean_depth_scores`, its ``"sequences"`` the scores of each."""
    per_sequence = {}
    for seq in eval_frames.sequences:
        if getattr(seq, "depth_paths", None) is None:
            continue
        frames = eval_frames.frames[seq.name]
        picked = depth_frame_indices(len(frames), config.eval.depth_frames)
        per_sequence[seq.name] = sequence_depth_scores(
            model, seq, picked, frame=lambda i, frames=frames: frames[i].astype(np.float32) / np.float32(255.0),
            batch_size=config.eval.batch_size)
    means = mean_depth_scores(per_sequence)
    return None if means is None else {**means, "sequences": per_sequence}


def train_evaluated(config, data_root, workdir, **train_kwargs) -> dict:
    """:func:`raumvo_jax.train.train` with the per-epoch odometry of :func:`make_epoch_evaluator`.

    The data are opened once (:func:`raumvo_jax.train.loop.open_training_data`) for both;
    ``train_kwargs`` go to ``train`` (``overwrite``, ``progress``, ``stop_after_steps``, ...).
    """
    from raumvo_jax import configs
    from raumvo_jax.train.loop import open_training_data, train

    config = configs.validate(config, "config")
    data = open_training_data(config.data, config.eval, data_root, need_matches=config.loss.rotation != 0.0)
    sequences, caches, eval_sequences = data
    by_name = None if caches is None else {s.name: c for s, c in zip(sequences, caches)}
    evaluate = make_epoch_evaluator(config, eval_sequences, by_name)
    return train(config, data_root, workdir, evaluate=evaluate, data=data, **train_kwargs)
