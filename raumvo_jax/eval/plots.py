"""PNG plots of trajectories and errors (matplotlib, Agg backend, no display needed).

Public API (stable)
-------------------
- :func:`plot_trajectories` ``(T_w_gt, estimates, path, *, title=None)``: x-z
  top view (KITTI camera: x right, z forward) on equal axes; ``estimates``
  maps a label to (N, 4, 4) poses (e.g. ``SequenceEvaluation.T_w_pred``).
- :func:`plot_segment_errors` ``(per_length, path, *, title=None)``:
  translation (%) and rotation (deg/100 m) error against segment length;
  ``per_length`` maps a label to the ``metrics["per_length"]`` dict.
- :func:`plot_rotation_errors` ``(evaluations, path, *, title=None)``:
  per-frame rotation error (deg) of consecutive frames (the RPE terms)
  against frame number; ``evaluations`` maps a label to a
  :class:`~raumvo_jax.eval.kitti_metrics.SequenceEvaluation`.

Every function writes the PNG atomically and returns its path. Figures are
drawn on matplotlib's Agg canvas directly (no pyplot), so importing this
module never changes a notebook's backend and leaks no open figures.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from raumvo_jax._atomic import atomic_path
from raumvo_jax.eval.kitti_metrics import SEGMENT_LENGTHS

__all__ = ["plot_trajectories", "plot_segment_errors", "plot_rotation_errors"]


def _figure(size) -> Figure:
    fig = Figure(figsize=size)
    FigureCanvasAgg(fig)
    return fig


def _label(ax, xlabel: str, ylabel: str, legend: str = "best") -> None:
    """The look every plot of this module shares: axis labels, a light grid, a legend."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc=legend)


def _save(fig, path) -> str:
    path = os.fspath(path)
    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110, bbox_inches="tight")
    return path


def plot_trajectories(T_w_gt, estimates: Mapping[str, np.ndarray], path, *, title: str | None = None) -> str:
    """x-z trajectories of the ground truth (black) and each estimate, equal axes, start marked."""
    gt = np.asarray(T_w_gt)
    fig = _figure((6.5, 6.5))
    ax = fig.subplots()
    ax.plot(gt[:, 0, 3], gt[:, 2, 3], color="black", lw=1.6, label="ground truth")
    for label, poses in estimates.items():
        poses = np.asarray(poses)
        ax.plot(poses[:, 0, 3], poses[:, 2, 3], lw=1.2, label=label)
    ax.plot(gt[0, 0, 3], gt[0, 2, 3], "o", color="black", ms=6, label="start")
    ax.set_aspect("equal", adjustable="datalim")
    _label(ax, "x (m)", "z (m)")
    if title:
        ax.set_title(title)
    return _save(fig, path)


def plot_segment_errors(per_length: Mapping[str, dict], path, *, title: str | None = None) -> str:
    """Two panels: t_err (%) and r_err (deg/100 m) per segment length (100..800 m)."""
    fig = _figure((10, 4))
    ax_t, ax_r = fig.subplots(1, 2)
    lengths = np.asarray(SEGMENT_LENGTHS)
    for label, table in per_length.items():
        t = [np.nan if table[str(n)]["t_err"] is None else table[str(n)]["t_err"] for n in SEGMENT_LENGTHS]
        r = [np.nan if table[str(n)]["r_err"] is None else table[str(n)]["r_err"] for n in SEGMENT_LENGTHS]
        ax_t.plot(lengths, t, "s-", label=label)
        ax_r.plot(lengths, r, "s-", label=label)
    for ax, ylabel in ((ax_t, "translation error (%)"), (ax_r, "rotation error (deg / 100 m)")):
        ax.set_xticks(lengths)
        ax.set_ylim(bottom=0)
        _label(ax, "segment length (m)", ylabel)
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def plot_rotation_errors(evaluations: Mapping[str, object], path, *, title: str | None = None) -> str:
    """Per-frame rotation error (deg) between consecutive frames, with its mean as a dashed line."""
    fig = _figure((10, 3.5))
    ax = fig.subplots()
    for label, ev in evaluations.items():
        (line,) = ax.plot(ev.rpe_frames, ev.rpe_rot, lw=0.8, label=f"{label} (mean {np.mean(ev.rpe_rot):.3f} deg)")
        ax.axhline(float(np.mean(ev.rpe_rot)), color=line.get_color(), ls="--", lw=1.0)
    ax.set_ylim(bottom=0)
    _label(ax, "frame", "rotation error, frame to frame (deg)", legend="upper right")
    if title:
        ax.set_title(title)
    return _save(fig, path)
