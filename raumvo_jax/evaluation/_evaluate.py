"""A trained model on sequences -> a :class:`Report`: odometry, KITTI metrics, depth errors.

:func:`evaluate_checkpoint` is the one evaluation path of ``raumvo odometry``, the training
loop's per-epoch evaluation, ``raumvo demo`` and the experiments. Match caches are found by the
one rule of :mod:`raumvo_jax.features.cache` (``ROOT/matches/NN.npz``: :func:`load_match_caches`).
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Iterable, Mapping

import numpy as np

from raumvo_jax import odometry
from raumvo_jax.evaluation._depth import depth_frame_indices, sequence_depth_scores
from raumvo_jax.evaluation._report import Report, SequenceReport
from raumvo_jax.evaluation._settings import EvaluationSettings


def open_sequences(root, names: Iterable[str], *, stride: int = 1) -> list:
    """``raumvo_jax.data.open_kitti_sequence(root, name, stride=stride)`` of each name, each checked
    for odometry (two frames, intrinsics inside the image) before any work."""
    from raumvo_jax.data import open_kitti_sequence

    out = []
    for name in names:
        seq = open_kitti_sequence(os.fspath(root), name, stride=stride)
        odometry.check_sequence_for_odometry(seq)
        out.append(seq)
    return out


def load_match_caches(sequences, matches) -> dict:
    """``{name: MatchCache}`` of the sequences whose cache exists (the others are left out).

    matches: a folder of caches ``NN.npz`` (``raumvo_jax.features.cache_folder(ROOT)`` is
    ``ROOT/matches``, where ``raumvo match`` writes), or ``{name: MatchCache or path}``. A cache
    read here is checked against its sequence (``load_match_cache(path, sequence=...)``: a stale
    one, made from other images, is refused).
    """
    from raumvo_jax.features import MatchCache, default_cache_path, load_match_cache

    by_name = {s.name: s for s in sequences}
    if isinstance(matches, Mapping):
        where = {name: matches[name] for name in by_name if name in matches}
    else:
        where = {name: default_cache_path(None, name, matches) for name in by_name}
    return {name: m if isinstance(m, MatchCache) else load_match_cache(m, sequence=by_name[name])
            for name, m in where.items() if isinstance(m, MatchCache) or os.path.exists(m)}


def first_frames(sequence, count: int | None):
    """The sequence cut to its first ``count`` frames (unchanged when None or not shorter)."""
    if count is None or count >= sequence.num_frames:
        return sequence
    cut = slice(0, int(count))
    return dataclasses.replace(
        sequence, paths=sequence.paths[cut], frame_ids=sequence.frame_ids[cut],
        poses=None if sequence.poses is None else sequence.poses[cut],
        times=None if sequence.times is None else sequence.times[cut],
        depth_paths=None if sequence.depth_paths is None else sequence.depth_paths[cut])


def evaluate_checkpoint(model, sequences, settings: EvaluationSettings = EvaluationSettings(), *, matches=None,
                        matcher=None, frames: Mapping[str, np.ndarray] | None = None, progress: bool = False,
                        on_sequence: Callable[[SequenceReport], None] | None = None) -> Report:
    """Odometry of ``model`` on each sequence, scored with the KITTI metrics, and its depth errors.

    model: a loaded model (``raumvo_jax.train.load_model(run, which)``: ``image_size`` (W, H),
    ``predict_pose``, ``predict_depth``). sequences: ``raumvo_jax.data`` sequences
    (:func:`open_sequences`); those with ground-truth poses are scored (7-DoF alignment by
    default), those with ground-truth depth also get depth errors. settings:
    :class:`EvaluationSettings`. matches (modes that need them): a folder of caches ``NN.npz``
    or ``{name: MatchCache or path}`` (:func:`load_match_caches`); a sequence without one is
    matched while running by ``matcher`` (a name such as ``"sift"``, or a ``Matcher``), or
    handled as ``settings.missing_matches`` says. frames: ``{name: (N, H, W, 3) uint8}`` frames
    at ``model.image_size`` kept by a caller that evaluates the same sequences repeatedly (the
    per-epoch evaluation); else each frame is read and resized as the training loader does.
    on_sequence(report): called with each :class:`SequenceReport` as soon as it is made (write
    as you go). Missing matches: one-line ``ValueError`` before any sequence runs; other bad
    input (a cache of another stride, too short): before that sequence's first frame.
    """
    sequences = list(sequences)
    odo = settings.odometry
    caches = load_match_caches(sequences, matches) if (matches is not None and
                                                       odo.mode in odometry.MODES_NEEDING_MATCHES) else {}
    per_sequence = {}  # every sequence's settings, checked before the first one runs
    for seq in sequences:
        per_sequence[seq.name] = odo
        if odo.mode in odometry.MODES_NEEDING_MATCHES and seq.name not in caches and matcher is None:
            if settings.missing_matches == "error":
                raise ValueError(odometry.missing_matches_message(seq.name))
            per_sequence[seq.name] = dataclasses.replace(odo, mode="pose_net")
    out = {}
    for seq in sequences:
        out[seq.name] = _evaluate_sequence(model, seq, settings, per_sequence[seq.name], caches.get(seq.name),
                                           matcher, None if frames is None else frames[seq.name], progress)
        if on_sequence is not None:
            on_sequence(out[seq.name])
    return Report(settings=settings, sequences=out)


def _evaluate_sequence(model, full, settings: EvaluationSettings, odo, cache, matcher, frames,
                       progress: bool) -> SequenceReport:
    from raumvo_jax.eval import evaluate_sequence, evaluate_sequence_detailed
    from raumvo_jax.geometry import se3

    seq = first_frames(full, len(frames) if frames is not None else settings.max_frames)
    n = seq.num_frames
    result = odometry.run_sequence(seq, model, odo, match_cache=cache, matcher=matcher, frame_stride=seq.stride,
                                   progress=progress, frames=frames)
    evaluation = network = None
    if settings.metrics and full.poses is not None:
        picked = np.arange(n)
        evaluation = evaluate_sequence_detailed(full.poses, result.T_w_cam, settings.align, frames=picked)
        if settings.network_metrics:
            network = evaluate_sequence(full.poses, odometry.chain(se3.from_pose_vector(result.pose_vectors)),
                                        settings.align, frames=picked)
    depth = None
    if settings.depth and seq.depth_paths is not None:
        kept = None if frames is None else {seq.name: frames}
        depth = evaluate_depth(model, [seq], frames_per_sequence=settings.depth_frames, batch_size=odo.batch_size,
                               frames=kept)[seq.name]
    return SequenceReport(name=seq.name, result=result, evaluation=evaluation, network=network, depth=depth,
                          timestamps=seq.times, frame_stride=seq.stride)


def evaluate_depth(model, sequences, *, frames_per_sequence: int | None = None, batch_size: int = 8,
                   frames: Mapping[str, np.ndarray] | None = None) -> dict[str, dict | None]:
    """``{name: {scaling: errors} or None}``: the depth errors of ``model``'s depth network on each
    sequence (:func:`raumvo_jax.evaluation.sequence_depth_scores`: Monodepth2's range 0.001-80 m,
    no crop, per-image and per-sequence median scaling), None for a sequence without
    ground-truth depth. frames_per_sequence: that many frames spread evenly (None: all);
    frames: as :func:`evaluate_checkpoint`'s."""
    out = {}
    for seq in sequences:
        if getattr(seq, "depth_paths", None) is None:
            out[seq.name] = None
            continue
        kept = None if frames is None else frames[seq.name]
        n = seq.num_frames if kept is None else len(kept)
        frame = None if kept is None else (lambda i, kept=kept: kept[i].astype(np.float32) / np.float32(255.0))
        out[seq.name] = sequence_depth_scores(model, seq, depth_frame_indices(n, frames_per_sequence), frame=frame,
                                              batch_size=batch_size)
    return out
