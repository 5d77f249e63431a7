"""How a checkpoint is evaluated: :class:`EvaluationSettings`, and those of a training run's config."""

from __future__ import annotations

import dataclasses

from raumvo_jax import odometry
from raumvo_jax.eval import ALIGNMENTS

#: What happens when the mode needs matches and a sequence has neither a cache nor a matcher.
MISSING_MATCHES = ("error", "pose_net")


@dataclasses.dataclass(frozen=True)
class EvaluationSettings:
    """How :func:`raumvo_jax.evaluation.evaluate_checkpoint` turns sequences into a report
    (checked when made: one-line ``ValueError``).

    odometry: the :class:`raumvo_jax.odometry.OdometrySettings` of every sequence (mode, F2F,
    matches kept, pairs per network call; ``batch_size`` is also the depth network's batch).
    align: the KITTI metrics' alignment (``raumvo_jax.eval.ALIGNMENTS``; the paper's ``7dof``).
    max_frames: only the first ``max_frames`` frames of each sequence (None: all).
    metrics: score each trajectory with ground-truth poses (KITTI's metrics); False: odometry only.
    depth: score the depth network where a sequence has ground-truth depth (the synthetic
    world's ``depth/``; never KITTI here). depth_frames: that many frames spread evenly over
    each such sequence, first and last included (None: every frame).
    network_metrics: also score the pose network's own motions, chained, from the same
    network pass (the RAUM-VO network without F2F).
    missing_matches: ``"error"`` (a mode that needs matches and a sequence without a cache or a
    matcher is a ``ValueError``) or ``"pose_net"`` (that sequence runs in mode ``pose_net``).
    """

    odometry: odometry.OdometrySettings = odometry.OdometrySettings()
    align: str = "7dof"
    max_frames: int | None = None
    metrics: bool = True
    depth: bool = True
    depth_frames: int | None = None
    network_metrics: bool = False
    missing_matches: str = "error"

    def __post_init__(self):
        if not isinstance(self.odometry, odometry.OdometrySettings):
            raise ValueError(f"EvaluationSettings: 'odometry' must be an OdometrySettings, got {self.odometry!r}")
        if self.align not in ALIGNMENTS:
            raise ValueError(f"EvaluationSettings: 'align' must be one of {', '.join(ALIGNMENTS)}, got {self.align!r}")
        for name in ("max_frames", "depth_frames"):
            value = getattr(self, name)
            if value is not None and (not isinstance(value, int) or value < (2 if name == "max_frames" else 1)):
                least = 2 if name == "max_frames" else 1
                raise ValueError(f"EvaluationSettings: '{name}' must be None or an integer >= {least}, got {value!r}")
        if self.missing_matches not in MISSING_MATCHES:
            raise ValueError(f"EvaluationSettings: 'missing_matches' must be one of {', '.join(MISSING_MATCHES)}, "
                             f"got {self.missing_matches!r}")


def odometry_settings(config, mode: str) -> odometry.OdometrySettings:
    """``OdometrySettings`` of a run's config: its matches and F2F as training used them.

    The matches as the training loader keeps them (``data.max_matches``,
    ``data.match_threshold``), F2F as the training step solves it (``f2f.min_matches``,
    ``f2f.max_steps``, ``f2f.robust``), pairs per network call ``eval.batch_size``.
    """
    return odometry.OdometrySettings(mode=mode, batch_size=config.eval.batch_size,
                                     max_matches=config.data.max_matches,
                                     confidence_threshold=config.data.match_threshold,
                                     min_matches=config.f2f.min_matches, f2f_max_steps=config.f2f.max_steps,
                                     f2f_robust=config.f2f.robust)
