"""KITTI odometry metrics: t_err, r_err, ATE, RPE (float64 numpy, vectorised).

Public API (stable)
-------------------
- ``SEGMENT_LENGTHS = (100, ..., 800)`` metres, ``SEGMENT_STEP = 10`` frames
- :func:`path_distances` ``(T_w (N, 4, 4)) -> (N,)`` cumulative metres
- :func:`evaluate_sequence` ``(T_w_gt, T_w_pred, align="7dof", *, frames=None) -> dict``
  with ``t_err`` (%), ``r_err`` (deg/100 m), ``ate`` (m), ``rpe_trans`` (m),
  ``rpe_rot`` (deg), ``frames`` (int), ``length_m`` (m), ``segments`` (int),
  ``per_length`` ({"100": {"t_err", "r_err", "segments"}, ...}), ``scale``.
- :func:`evaluate_sequence_detailed` (same arguments) -> :class:`SequenceEvaluation`
  (the dict plus the arrays behind it, for plots).
- :func:`evaluate` ``(gt, pred, align="7dof", *, frames=None) -> dict`` shaped as
  ``metrics.json``: ``{"align", "sequences": {name: dict}, "train_avg", "total_avg"}``.

Protocol (``../shared/DESIGN.md``; kitti-odom-eval, DF-VO and the KITTI devkit)
-------------------------------------------------------------------------------
``T_w_gt`` is the whole ground truth of a sequence (N_gt poses, frame k on row
k); ``T_w_pred`` holds the predicted poses of ``frames`` (default
``0..M-1``), a prediction may cover a sub-range. Only those frames are
evaluated:

1. both trajectories are re-expressed relative to the pose of the first
   predicted frame (``inv(T_0) @ T_i``);
2. the alignment (:mod:`raumvo_jax.eval.align`) is fitted on the positions of
   all predicted frames;
3. segments start at frames 0, 10, 20, ... of the ground truth, lengths 100 ..
   800 m of ground-truth path; a segment ends at the first frame whose path
   distance exceeds ``dist[start] + length`` (``np.searchsorted(dist, ...,
   side="right")``); it counts only when start and end are both predicted.
   Error ``E = inv(inv(P_s) P_e) @ (inv(G_s) G_e)``; ``|t(E)| / length`` and
   ``arccos(clip((tr R(E) - 1) / 2)) / length``, plain mean over all segments
   (each divided by its NOMINAL length, not the travelled distance);
4. ATE = RMSE over frames of ``|g_i - p_i|``;
5. RPE = MEAN over consecutive predicted frame pairs (k, k+1) of ``|t(E)|`` and
   its angle, ``E = inv(inv(G_k) G_k+1) @ (inv(P_k) P_k+1)``.

Subtleties found while reproducing kitti-odom-eval to all printed digits
-------------------------------------------------------------------------
- KITTI's ground truth is printed with 7 significant digits, so its rotation
  blocks are orthonormal only to ~1e-7. The reference tools (devkit C++
  ``Matrix::inv``, kitti-odom-eval ``np.linalg.inv``) invert poses as general
  4x4 matrices and read the angle from the trace of the resulting,
  not-quite-rotation error matrix. A 1e-7 error in the trace moves a segment
  angle of 5 mrad by ~1e-5 relative, and the published digits depend on it:
  this module therefore uses the general inverse (``np.linalg.inv`` for the
  re-expression in the first frame, :func:`affine_inverse` - adjugate over
  determinant, vectorised - for the error poses), and the
  trace formula for angles, exactly as the reference. The RPE rotation is
  the most sensitive: its angles are ~1e-3 rad, so ``1 - cos`` (~5e-7) is of
  the order of the ground truth's rounding, and the closed-form rigid inverse
  ``se3.inverse`` would move RPE (deg) by percents where ATE and t_err move
  by less than 1e-6 relative. For the same reason some frame pairs have a
  trace with ``cos > 1``, clipped to a zero angle: on 7-digit ground truth the
  RPE rotation is only meaningful to a few percent. (What this reproduces of
  kitti-odom-eval's example_0, digit by digit: docs/notes/issue-14-docs.md.)
- ``arccos`` of the trace has a floor of ~2e-8 rad for a perfect estimate
  (the trace rounds to ``3 - 4e-16``): a ground truth evaluated against
  itself gives r_err ~1e-6 deg/100 m, not exactly 0.
- The alignment's scale is applied to positions only: rotations stay rigid.
- ``scale_7dof`` uses Umeyama's scale but neither its rotation nor translation.
- Segment starts are absolute ground-truth frame numbers (multiples of 10),
  also when a prediction starts later; the path distance is that of the
  whole ground truth (distances are invariant to the re-expression).
- A sequence shorter than 100 m has no segment: t_err and r_err are ``None``
  (null in JSON) and a :class:`~raumvo_jax.eval.trajectory_io.EvaluationNotice`
  says so.
"""

from __future__ import annotations

import dataclasses
import warnings
from collections.abc import Mapping

import numpy as np

from raumvo_jax.eval.align import ALIGNMENTS, Similarity, align_trajectory, express_in_first
from raumvo_jax.eval.trajectory_io import EvaluationNotice

__all__ = [
    "SEGMENT_LENGTHS",
    "SEGMENT_STEP",
    "TRAIN_SEQUENCES",
    "METRIC_KEYS",
    "summarize_metrics",
    "SequenceEvaluation",
    "path_distances",
    "evaluate_sequence",
    "evaluate_sequence_detailed",
    "evaluate",
    "average_metrics",
    "affine_inverse",
]

SEGMENT_LENGTHS = (100, 200, 300, 400, 500, 600, 700, 800)
SEGMENT_STEP = 10
TRAIN_SEQUENCES = tuple(f"{i:02d}" for i in range(9))
#: The per-sequence metrics averaged in "Train Avg." and "Tot. Avg.".
METRIC_KEYS = ("t_err", "r_err", "ate", "rpe_trans", "rpe_rot")


@dataclasses.dataclass(frozen=True)
class SequenceEvaluation:
    """Everything behind one sequence's numbers (arrays float64 unless said).

    metrics: the dict :func:`evaluate_sequence` returns.
    frames: (M,) int64 evaluated ground-truth frame numbers.
    T_w_gt, T_w_pred: (M, 4, 4) ground truth re-expressed in its first frame,
        prediction re-expressed and aligned (what every metric compares).
    alignment: the :class:`~raumvo_jax.eval.align.Similarity` applied.
    segment_first, segment_length: (S,) int64 start frame, nominal length (m).
    segment_t_err, segment_r_err: (S,) translation error / length (ratio),
        rotation error / length (rad/m).
    rpe_frames: (K,) int64 first frame k of each consecutive pair (k, k+1).
    rpe_trans, rpe_rot: (K,) translation error (m), rotation error (deg).
    """

    metrics: dict
    frames: np.ndarray
    T_w_gt: np.ndarray
    T_w_pred: np.ndarray
    alignment: Similarity
    segment_first: np.ndarray
    segment_length: np.ndarray
    segment_t_err: np.ndarray
    segment_r_err: np.ndarray
    rpe_frames: np.ndarray
    rpe_trans: np.ndarray
    rpe_rot: np.ndarray


def path_distances(T_w) -> np.ndarray:
    """Cumulative path length (N,) in metres along the positions of (N, 4, 4) poses; starts at 0."""
    positions = np.asarray(T_w, dtype=np.float64)[:, :3, 3]
    step = positions[1:] - positions[:-1]
    # Sequential cumulative sum, as the reference tools accumulate it.
    return np.concatenate([[0.0], np.cumsum(np.sqrt(np.sum(step * step, axis=1)))])


def affine_inverse(T) -> np.ndarray:
    """General inverse of affine (..., 4, 4) matrices ``[A | t; 0 0 0 1]``: ``[A^-1 | -A^-1 t]``.

    ``A^-1`` is the adjugate over the determinant (elementwise, vectorised),
    the exact inverse of the given matrix whether or not ``A`` is orthonormal
    (the closed-form ``se3.inverse`` assumes ``A^-1 = A^T``; see the module
    docstring for why that matters here). Agrees with ``np.linalg.inv`` to a
    few ulps on poses; closed-form elementwise products avoid a batched LU
    factorisation per 4x4 matrix.
    """
    T = np.asarray(T, dtype=np.float64)
    a = T[..., :3, :3]
    # cofactor rows: cross products of the columns' complements
    c0 = np.cross(a[..., :, 1], a[..., :, 2])
    c1 = np.cross(a[..., :, 2], a[..., :, 0])
    c2 = np.cross(a[..., :, 0], a[..., :, 1])
    det = np.sum(a[..., :, 0] * c0, axis=-1)
    a_inv = np.stack([c0, c1, c2], axis=-2) / det[..., None, None]
    out = np.zeros_like(T)
    out[..., :3, :3] = a_inv
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", a_inv, T[..., :3, 3])
    out[..., 3, 3] = 1.0
    return out


def _error_poses(A_inv, A, B_inv, B, a, b) -> np.ndarray:
    """``inv(inv(A_a) A_b) @ (inv(B_a) B_b) = (inv(A_b) A_a) @ (inv(B_a) B_b)`` for index arrays a, b.

    ``A_inv``, ``B_inv`` are the per-frame general inverses (computed once).
    """
    return (A_inv[b] @ A[a]) @ (B_inv[a] @ B[b])


def _trace_angle(E) -> np.ndarray:
    """``arccos(clip((tr R - 1) / 2, -1, 1))`` of (K, 4, 4) error poses, radians."""
    cos = 0.5 * (E[:, 0, 0] + E[:, 1, 1] + E[:, 2, 2] - 1.0)
    return np.arccos(np.clip(cos, -1.0, 1.0))


def _translation_norm(E) -> np.ndarray:
    t = E[:, :3, 3]
    return np.sqrt(np.sum(t * t, axis=1))


def _check_inputs(T_w_gt, T_w_pred, frames, align):
    if align not in ALIGNMENTS:
        raise ValueError(f"evaluate: unknown alignment {align!r}; choose one of {', '.join(ALIGNMENTS)}")
    gt = np.asarray(T_w_gt, dtype=np.float64)
    pred = np.asarray(T_w_pred, dtype=np.float64)
    for name, x in (("T_w_gt", gt), ("T_w_pred", pred)):
        if x.ndim != 3 or x.shape[1:] != (4, 4) or x.shape[0] < 2:
            raise ValueError(f"evaluate: '{name}' must have shape (N, 4, 4) with N >= 2, got {x.shape}")
        if not np.all(np.isfinite(x)):
            raise ValueError(f"evaluate: '{name}' holds non-finite values")
        if np.any(x[:, 3, :] != np.array([0.0, 0.0, 0.0, 1.0])[None, :]):
            raise ValueError(f"evaluate: '{name}' has poses whose last row is not [0, 0, 0, 1]")
    if frames is None:
        if pred.shape[0] > gt.shape[0]:
            raise ValueError(
                f"evaluate: the prediction has {pred.shape[0]} poses, the ground truth only {gt.shape[0]}"
            )
        frames = np.arange(pred.shape[0], dtype=np.int64)
    else:
        frames = np.asarray(frames)
        if frames.shape != (pred.shape[0],) or not np.issubdtype(frames.dtype, np.integer):
            raise ValueError(
                f"evaluate: 'frames' must be ({pred.shape[0]},) integers, got {frames.shape} {frames.dtype}"
            )
        frames = frames.astype(np.int64)
        if (np.diff(frames) <= 0).any():
            raise ValueError("evaluate: 'frames' must be strictly increasing")
        if frames[0] < 0 or frames[-1] >= gt.shape[0]:
            raise ValueError(
                f"evaluate: 'frames' span {frames[0]}..{frames[-1]}, outside the ground truth's 0..{gt.shape[0] - 1}"
            )
    return gt, pred, frames


def _segments(dist, frames):
    """The KITTI segments of a sequence: every SEGMENT_STEP-th ground-truth frame starts one of
    each length in SEGMENT_LENGTHS that ends inside the sequence, both ends among ``frames``.

    dist: (N_gt,) path distance (m) of the whole ground truth; frames: (M,) evaluated frames.
    Returns (first (G,) ground-truth start frame, length (G,) m, s (G,) and e (G,) indices into
    ``frames`` of the start and end), ordered by (start, length) as the reference tools list them.
    """
    n_gt = dist.shape[0]
    # all lengths at once: (L, S) grids of start and end frames
    position = np.full(n_gt, -1, dtype=np.int64)
    position[frames] = np.arange(frames.shape[0])
    starts = np.arange(0, n_gt, SEGMENT_STEP)
    lengths = np.asarray(SEGMENT_LENGTHS, dtype=np.float64)
    ends = np.searchsorted(dist, dist[starts][None, :] + lengths[:, None], side="right")
    starts_grid = np.broadcast_to(starts[None, :], ends.shape)
    ends_safe = np.minimum(ends, n_gt - 1)
    valid = (ends < n_gt) & (position[starts_grid] >= 0) & (position[ends_safe] >= 0)
    valid_t = valid.T
    first = starts_grid.T[valid_t]
    last = ends.T[valid_t]
    seg_len = np.broadcast_to(lengths[None, :], valid_t.shape)[valid_t]
    return first, seg_len, position[first], position[last]


def _per_length(seg_t, seg_r, seg_len) -> dict:
    """Metrics per segment length: t_err (%), r_err (deg / 100 m), segments; None where none."""
    per_length = {}
    for length in SEGMENT_LENGTHS:
        pick = seg_len == length
        per_length[str(length)] = {
            "t_err": float(np.mean(seg_t[pick]) * 100.0) if pick.any() else None,
            "r_err": float(np.degrees(np.mean(seg_r[pick])) * 100.0) if pick.any() else None,
            "segments": int(pick.sum()),
        }
    return per_length


def evaluate_sequence_detailed(T_w_gt, T_w_pred, align: str = "7dof", *, frames=None) -> SequenceEvaluation:
    """KITTI metrics of one sequence, with the arrays behind them (see module docstring).

    T_w_gt: (N_gt, 4, 4) whole ground truth, ``T_world_cam``; T_w_pred: (M, 4, 4)
    predicted ``T_world_cam`` of ``frames`` (M,) (default ``arange(M)``, then
    M <= N_gt is required); align: one of ``ALIGNMENTS``.
    """
    gt_all, pred, frames = _check_inputs(T_w_gt, T_w_pred, frames, align)
    gt = express_in_first(gt_all[frames])
    pred, alignment = align_trajectory(gt, express_in_first(pred), align)

    dist = path_distances(gt_all)
    first, seg_len, s, e = _segments(dist, frames)
    pred_inv, gt_inv = affine_inverse(pred), affine_inverse(gt)
    E = _error_poses(pred_inv, pred, gt_inv, gt, s, e)  # inv(P_s^-1 P_e) @ (G_s^-1 G_e)
    seg_t = _translation_norm(E) / seg_len
    seg_r = _trace_angle(E) / seg_len

    # RPE over consecutive predicted frames.
    consecutive = np.flatnonzero(np.diff(frames) == 1)
    E1 = _error_poses(gt_inv, gt, pred_inv, pred, consecutive, consecutive + 1)
    rpe_trans = _translation_norm(E1)
    rpe_rot = np.degrees(_trace_angle(E1))

    residual = gt[:, :3, 3] - pred[:, :3, 3]
    ate = float(np.sqrt(np.mean(np.sum(residual * residual, axis=1))))

    if seg_t.size == 0:
        warnings.warn(
            f"evaluate: the evaluated ground truth ({dist[frames[-1]] - dist[frames[0]]:.1f} m) has no "
            f"segment of {SEGMENT_LENGTHS[0]} m or more: t_err and r_err are undefined (None)",
            EvaluationNotice,
            stacklevel=2,
        )
    metrics = {
        "t_err": float(np.mean(seg_t) * 100.0) if seg_t.size else None,
        "r_err": float(np.degrees(np.mean(seg_r)) * 100.0) if seg_r.size else None,
        "ate": ate,
        "rpe_trans": float(np.mean(rpe_trans)) if rpe_trans.size else None,
        "rpe_rot": float(np.mean(rpe_rot)) if rpe_rot.size else None,
        "frames": int(frames.shape[0]),
        "length_m": float(dist[frames[-1]] - dist[frames[0]]),
        "segments": int(seg_t.size),
        "scale": float(alignment.scale),
        "per_length": _per_length(seg_t, seg_r, seg_len),
    }
    return SequenceEvaluation(
        metrics=metrics,
        frames=frames,
        T_w_gt=gt,
        T_w_pred=pred,
        alignment=alignment,
        segment_first=first.astype(np.int64),
        segment_length=seg_len.astype(np.int64),
        segment_t_err=seg_t,
        segment_r_err=seg_r,
        rpe_frames=frames[consecutive],
        rpe_trans=rpe_trans,
        rpe_rot=rpe_rot,
    )


def evaluate_sequence(T_w_gt, T_w_pred, align: str = "7dof", *, frames=None) -> dict:
    """KITTI metrics of one sequence as a dict (see :func:`evaluate_sequence_detailed`)."""
    return evaluate_sequence_detailed(T_w_gt, T_w_pred, align, frames=frames).metrics


def average_metrics(per_sequence: Mapping[str, dict], names) -> dict | None:
    """Plain mean over ``names`` of each metric (as the paper's table); None if ``names`` is empty.

    ``frames`` and ``length_m`` are summed; a metric that is None in any
    sequence averages to None. Adds ``"sequences": [names]``.
    """
    names = [n for n in names]
    if not names:
        return None
    out = {}
    for key in METRIC_KEYS:
        values = [per_sequence[n][key] for n in names]
        out[key] = None if any(v is None for v in values) else float(np.mean(values))
    out["frames"] = int(sum(per_sequence[n]["frames"] for n in names))
    out["length_m"] = float(sum(per_sequence[n]["length_m"] for n in names))
    out["sequences"] = names
    return out


def evaluate(gt: Mapping, pred: Mapping, align: str = "7dof", *, frames: Mapping | None = None) -> dict:
    """Evaluate every sequence of ``pred``; returns the ``metrics.json`` dict.

    gt, pred: ``{"09": (N, 4, 4) T_world_cam, ...}``; every key of ``pred`` must
    be in ``gt``. frames: optional ``{"09": (M,) frame numbers}`` for
    predictions that are not ``0..M-1``. ``train_avg`` averages the sequences
    00-08 that were evaluated (None when there are none), ``total_avg`` all.
    """
    missing = [name for name in pred if name not in gt]
    if missing:
        raise ValueError(f"evaluate: no ground truth for sequence(s) {', '.join(map(str, missing))}")
    sequences = {}
    for name in sorted(pred):
        sequences[name] = evaluate_sequence(
            gt[name], pred[name], align, frames=None if frames is None else frames.get(name)
        )
    return summarize_metrics(sequences, align)


def summarize_metrics(sequences: Mapping[str, dict], align: str = "7dof") -> dict:
    """The ``metrics.json`` dict of per-sequence metrics ``{name: evaluate_sequence dict}``:
    the sequences in name order, ``train_avg`` (00-08 among them, None when none) and
    ``total_avg`` (all), plain means as :func:`average_metrics`."""
    names = sorted(sequences)
    sequences = {name: sequences[name] for name in names}
    return {
        "align": align,
        "sequences": sequences,
        "train_avg": average_metrics(sequences, [n for n in names if n in TRAIN_SEQUENCES]),
        "total_avg": average_metrics(sequences, names),
    }
