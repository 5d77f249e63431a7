"""What :func:`raumvo_jax.evaluation.evaluate_checkpoint` returns: one :class:`SequenceReport`
per sequence and the :class:`Report` over all of them."""

from __future__ import annotations

import dataclasses
import os

import numpy as np

from raumvo_jax import odometry
from raumvo_jax.eval import SequenceEvaluation, summarize_metrics
from raumvo_jax.evaluation._depth import mean_depth_scores
from raumvo_jax.evaluation._settings import EvaluationSettings


@dataclasses.dataclass(frozen=True)
class SequenceReport:
    """One sequence evaluated.

    name: the sequence's name. result: the :class:`raumvo_jax.odometry.OdometryResult`
    (``T_w_cam`` (N, 4, 4) float64 metres in the network's scale, ``T_rel``, ``pose_vectors``,
    per-pair ``diagnostics``, ``timings``). evaluation: the KITTI metrics and the aligned
    trajectories (:class:`raumvo_jax.eval.SequenceEvaluation`), None without ground truth.
    network: the metrics dict of the pose network's own motions chained (with
    ``network_metrics``), else None. depth: ``{scaling: errors}``
    (:func:`raumvo_jax.evaluation.sequence_depth_scores`), None without ground-truth depth or
    with ``depth=False``. timestamps: (N,) seconds of the frames, or None. frame_stride: the
    stride the sequence was read with.
    """

    name: str
    result: odometry.OdometryResult
    evaluation: SequenceEvaluation | None
    network: dict | None
    depth: dict | None
    timestamps: np.ndarray | None
    frame_stride: int = 1

    @property
    def T_w_cam(self) -> np.ndarray:
        """(N, 4, 4) float64: the estimated ``T_world_cam``, ``T_w_cam[0] = I``."""
        return self.result.T_w_cam

    @property
    def metrics(self) -> dict | None:
        """``raumvo_jax.eval.evaluate_sequence``'s dict (t_err %, r_err deg/100 m, ate m, rpe_trans m,
        rpe_rot deg, frames, length_m, segments, scale, per_length), None without ground truth."""
        return None if self.evaluation is None else self.evaluation.metrics

    def save(self, folder, *, timestamps: bool = True) -> dict[str, str]:
        """``raumvo_jax.odometry.save_result`` into ``folder`` (KITTI ``NAME.txt``, TUM ``NAME.tum``,
        ``NAME.diagnostics.csv``, ``NAME.summary.json``); TUM times are the sequence's
        ``times.txt`` with ``timestamps`` (when it has one), else frame numbers."""
        return odometry.save_result(os.fspath(folder), self.result, frame_stride=self.frame_stride,
                                    timestamps=self.timestamps if timestamps else None)


@dataclasses.dataclass(frozen=True)
class Report:
    """A checkpoint evaluated on sequences: ``sequences`` maps each name, in the order given,
    to its :class:`SequenceReport`; ``settings`` the :class:`EvaluationSettings` used."""

    settings: EvaluationSettings
    sequences: dict[str, SequenceReport]

    @property
    def trajectories(self) -> dict[str, np.ndarray]:
        """``{name: (N, 4, 4) T_w_cam}`` of every sequence."""
        return {name: s.T_w_cam for name, s in self.sequences.items()}

    @property
    def results(self) -> dict[str, odometry.OdometryResult]:
        """``{name: OdometryResult}`` of every sequence."""
        return {name: s.result for name, s in self.sequences.items()}

    @property
    def metrics(self) -> dict[str, dict]:
        """``{name: KITTI metrics}`` of the sequences with ground truth (see :attr:`SequenceReport.metrics`)."""
        return {name: s.metrics for name, s in self.sequences.items() if s.metrics is not None}

    def kitti(self) -> dict:
        """The ``metrics.json`` dict of ``raumvo_jax.eval.evaluate``: ``align``, ``sequences`` (name
        order), ``train_avg`` (KITTI's 00-08 among them), ``total_avg`` (plain means)."""
        return summarize_metrics(self.metrics, self.settings.align)

    @property
    def depth(self) -> dict[str, dict | None]:
        """``{name: {scaling: errors} or None}`` of every sequence."""
        return {name: s.depth for name, s in self.sequences.items()}

    def depth_means(self) -> dict | None:
        """:func:`raumvo_jax.evaluation.mean_depth_scores` of :attr:`depth` (None: no sequence has
        ground-truth depth)."""
        return mean_depth_scores(self.depth)

    @property
    def f2f_success(self) -> float | None:
        """Fraction of all pairs whose rotation is F2F's; None when the mode does not use F2F."""
        if self.settings.odometry.mode not in odometry.MODES_USING_F2F or not self.sequences:
            return None
        used = [s.result.diagnostics.rotation_source == "f2f" for s in self.sequences.values()]
        return float(np.mean(np.concatenate(used)))

    @property
    def counts(self) -> dict[str, dict]:
        """``{name: {"rotation_source": {...}, "translation_source": {...}}}``: where each pair's
        motion came from (F2F, pose network, PnP...)."""
        return {name: s.result.counts for name, s in self.sequences.items()}

    def save(self, folder, *, timestamps: bool = True) -> dict[str, dict[str, str]]:
        """:meth:`SequenceReport.save` of every sequence into ``folder``; ``{name: paths}``."""
        return {name: s.save(folder, timestamps=timestamps) for name, s in self.sequences.items()}
