"""Training with the per-epoch evaluation: :func:`make_epoch_evaluator` (``evaluate(model, phase)``
for :func:`raumvo_jax.train.train`), :func:`train_evaluated` (``raumvo train``) and
:func:`train_small` (the demo's, the experiments' and the quickstart's short two-phase run).

It lives above ``raumvo_jax.train`` and ``raumvo_jax.odometry`` so that training does not
import odometry (docs/DEVELOPING.md, layers).
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.evaluation._depth import mean_depth_scores
from raumvo_jax.evaluation._evaluate import evaluate_checkpoint, evaluate_depth
from raumvo_jax.evaluation._settings import EvaluationSettings, odometry_settings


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
    call); caches: ``{sequence name: MatchCache}`` or None. :func:`evaluate_checkpoint` on the
    sequences with ground-truth poses, in mode ``pose_net`` (the pose network chained), or in
    phase 2 for a sequence with a match cache mode ``raumvo`` (F2F's rotation where it is
    valid), with :func:`odometry_settings`. Returns ``{"sequences": {name: metrics},
    "t_err": mean, "r_err": mean, "ate": mean (7-DoF), "f2f_success": fraction of pairs whose
    rotation is F2F's (None without F2F)}``; with F2F also ``"network"``: the same for the
    pose network's own rotations, from the same network pass. When some evaluation sequence has
    ground-truth depth (the synthetic world's ``depth/``), also ``"depth"``: the depth errors of
    ``eval.depth_frames`` frames spread over each such sequence, ``{"median": {abs_rel, ...,
    a3, ...}, "sequence_median": {...}, "sequences": {name: scores}}`` (:func:`mean_depth_scores`).
    """
    frames = _EvalFrames(sequences, config.data.image_size, config.eval.max_frames)

    def evaluate(model, phase: int) -> dict:
        use_f2f = phase == 2 and caches is not None
        settings = EvaluationSettings(odometry=odometry_settings(config, "raumvo" if use_f2f else "pose_net"),
                                      max_frames=config.eval.max_frames, depth_frames=config.eval.depth_frames,
                                      network_metrics=use_f2f, missing_matches="pose_net")
        posed = [s for s in sequences if s.poses is not None]
        report = evaluate_checkpoint(model, posed, settings, matches=caches if use_f2f else None,
                                     frames=frames.frames)
        return _epoch_record(report, sequences, frames, settings, use_f2f, model)

    return evaluate


def _scalars(metrics: dict) -> dict:
    return {k: (None if v is None else float(v)) for k, v in metrics.items()
            if isinstance(v, (int, float, np.floating, np.integer)) or v is None}


def _means(by_sequence: dict) -> dict:
    """The paper's plain means (None where a sequence has none) and the sequences' metrics."""
    from raumvo_jax.eval import average_metrics

    means = average_metrics(by_sequence, list(by_sequence)) or dict.fromkeys(("t_err", "r_err", "ate"))
    return {**means, "sequences": by_sequence}


def _epoch_record(report, sequences, frames, settings, use_f2f: bool, model) -> dict:
    out = {**_means({n: _scalars(s.metrics) for n, s in report.sequences.items()}), "f2f_success": report.f2f_success}
    if use_f2f:
        out["network"] = {**_means({n: _scalars(s.network) for n, s in report.sequences.items()}), "f2f_success": None}
    # depth of every evaluation sequence with ground-truth depth, in their order (with poses or not)
    unposed = [s for s in sequences if s.poses is None]
    others = evaluate_depth(model, unposed, frames_per_sequence=settings.depth_frames,
                            batch_size=settings.odometry.batch_size, frames=frames.frames) if unposed else {}
    per_sequence = {s.name: (report.sequences[s.name].depth if s.name in report.sequences else others[s.name])
                    for s in sequences if getattr(s, "depth_paths", None) is not None}
    means = mean_depth_scores(per_sequence)
    if means is not None:
        out["depth"] = {**means, "sequences": per_sequence}
    return out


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


def train_small(root, workdir, train_names, config, *, overrides=(), image_size=None, steps: int | None = None,
                epochs: int = 4, phase2_epoch: int | None = None, progress: bool = True) -> dict:
    """A short two-phase run of ``raumvo_jax.train.train`` on ``root``'s ``train_names``.

    config: a packaged config name (``"cpu_small"``) or a config file
    (:func:`raumvo_jax.configs.load`); overrides: ``key=value`` strings (typed as
    ``--config.key=value``); image_size: (W, H) network input (default: the config's). ``steps``: total
    optimiser steps, split evenly over ``epochs`` epochs, epochs ``0 .. phase2_epoch - 1`` phase 1
    (default ``epochs // 2``: the first half) and the rest phase 2 (default: the config's own
    epochs). The odometry on the training sequences after an epoch (every ``eval.every``
    epochs and after the last) picks the ``simple_mono_vo`` and ``raumvo`` checkpoints. A
    finished run with the same config in ``workdir`` is reused as it is (``train`` resumes).
    """
    from raumvo_jax import configs

    config = configs.load(config, list(overrides))
    config.data.train_sequences = list(train_names)
    config.data.test_sequences = []
    # The config's per-epoch odometry may name sequences of its own world (cpu_small: 00-02):
    # keep those this world trains on, else evaluate on all of them.
    chosen = [n for n in (config.eval.sequences or []) if n in config.data.train_sequences]
    config.eval.sequences = chosen or None
    if image_size is not None:
        config.data.image_size = [int(image_size[0]), int(image_size[1])]
    if steps is not None:
        if epochs < 2:
            raise ValueError(f"train_small: 'epochs' must be >= 2 (one per phase), got {epochs}")
        phase2_epoch = int(epochs) // 2 if phase2_epoch is None else int(phase2_epoch)
        if not 1 <= phase2_epoch < epochs:
            raise ValueError(f"train_small: 'phase2_epoch' must be in [1, {epochs - 1}] (an epoch of each phase), "
                             f"got {phase2_epoch}")
        per_epoch = max(1, -(-int(steps) // int(epochs)))
        config.train.update(samples_per_epoch=per_epoch * config.train.batch_size,
                            max_epochs=int(epochs), phase2_mode="epoch", phase2_epoch=phase2_epoch)
    return train_evaluated(config, str(root), str(workdir), progress=progress)
