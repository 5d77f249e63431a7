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
module never changes a notebook's backend and leaks no open figures. Each
figure is drawn once: the PNG is that picture cropped to its artists' tight
box plus 0.1 in (what ``savefig(bbox_inches="tight")`` gives, which draws twice).
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import matplotlib
import matplotlib.colors
import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from PIL import Image, PngImagePlugin

from raumvo_jax._atomic import atomic_path
from raumvo_jax.eval.kitti_metrics import SEGMENT_LENGTHS

__all__ = ["plot_trajectories", "plot_segment_errors", "plot_rotation_errors"]


_DPI = 110
_PAD_INCHES = 0.1  # matplotlib's savefig.pad_inches


def _figure(size) -> Figure:
    fig = Figure(figsize=size, dpi=_DPI)
    FigureCanvasAgg(fig)
    return fig


def _label(ax, xlabel: str, ylabel: str, legend: str = "best") -> None:
    """The look every plot of this module shares: axis labels, a light grid, a legend."""
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    ax.legend(loc=legend)


def _tight_pixels(fig) -> np.ndarray | None:
    """Draw ``fig`` once; its RGBA pixels (H, W, 4) in the artists' tight box plus the pad.

    The pad may reach past the canvas: that margin is the figure's face colour, as
    ``savefig`` gives. None if an artist itself reaches past the canvas (Agg clipped it).
    """
    canvas = fig.canvas
    canvas.draw()
    box = fig.get_tightbbox(canvas.get_renderer())  # inches, origin bottom left
    rgba = np.asarray(canvas.buffer_rgba())
    height, width = rgba.shape[:2]
    inside = (-0.5, -0.5, width + 0.5, height + 0.5)
    if box.x0 * _DPI < inside[0] or box.y0 * _DPI < inside[1] or box.x1 * _DPI > inside[2] or box.y1 * _DPI > inside[3]:
        return None
    x0, y0 = (int(np.floor((v - _PAD_INCHES) * _DPI)) for v in (box.x0, box.y0))
    x1 = x0 + int((box.width + 2 * _PAD_INCHES) * _DPI)  # savefig's size: the padded box, truncated
    y1 = y0 + int((box.height + 2 * _PAD_INCHES) * _DPI)
    face = np.round(np.asarray(matplotlib.colors.to_rgba(fig.get_facecolor())) * 255).astype(np.uint8)
    out = np.empty((y1 - y0, x1 - x0, 4), np.uint8)
    out[:] = face
    cx0, cx1, cy0, cy1 = max(x0, 0), min(x1, width), max(y0, 0), min(y1, height)
    out[y1 - cy1:y1 - cy0, cx0 - x0:cx1 - x0] = rgba[height - cy1:height - cy0, cx0:cx1]
    return out


def _save(fig, path) -> str:
    path = os.fspath(path)
    pixels = _tight_pixels(fig)
    with atomic_path(path, suffix=".png") as tmp:
        if pixels is None:
            fig.savefig(tmp, dpi=_DPI, bbox_inches="tight", pad_inches=_PAD_INCHES)
        else:
            info = PngImagePlugin.PngInfo()
            info.add_text("Software", f"Matplotlib version{matplotlib.__version__}, https://matplotlib.org/")
            Image.fromarray(pixels).save(tmp, format="png", pnginfo=info)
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
