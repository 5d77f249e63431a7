"""``raumvo evaluate``: KITTI odometry metrics of a folder of predictions.

    raumvo evaluate --gt GT_DIR --pred PRED_DIR [--align 7dof] [--seqs 09 10] --out OUT_DIR

GT_DIR and PRED_DIR hold ``NN.txt`` KITTI pose files (12 columns, or 13 with a
leading frame index). Every input is read and checked before anything is
computed (a rotation block that is not a rotation is refused with its file
and line, see :func:`raumvo_jax.eval.trajectory_io.check_rotations`), and all
outputs are written to a staging folder beside OUT_DIR and moved in at the
end, so a failed run leaves OUT_DIR as it was. Files and folders get the
user's umask. An OS error on an output names the path inside OUT_DIR, never
the staging name; a NaN or infinity in the metrics is refused before
``metrics.json`` is written (JSON has no NaN), naming the key. Writes:

- ``metrics.json`` (the :func:`raumvo_jax.eval.evaluate` dict),
- ``metrics.md``, ``metrics.csv``, ``metrics.tex`` (Table 1 layout),
- ``plots/NN_trajectory.png``, ``plots/NN_segment_errors.png``, ``plots/NN_rotation_errors.png``,
- ``trajectories/NN.txt`` (aligned prediction, KITTI 13 columns) and
  ``trajectories/NN.tum`` (TUM; timestamps from ``--times DIR/NN.txt`` when
  given, else frame / 10 s, KITTI's 10 Hz).
"""

from __future__ import annotations

import argparse
import errno
import os
import re
import shutil
import sys
import warnings

from raumvo_jax._atomic import atomic_write_json, check_finite_json, make_temp_dir
from raumvo_jax._errors import UserError
from raumvo_jax._paths import check_outputs, sequence_names
from raumvo_jax.eval.align import ALIGNMENTS
from raumvo_jax.eval.kitti_metrics import TRAIN_SEQUENCES, average_metrics, evaluate_sequence_detailed
from raumvo_jax.eval.tables import format_table, write_tables
from raumvo_jax.eval.trajectory_io import (
    EvaluationNotice,
    read_kitti_times,
    read_kitti_trajectory,
    write_kitti_poses,
    write_tum_poses,
)

_SEQUENCE_FILE = re.compile(r"^(\d{2})\.txt$")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--gt", required=True, metavar="GT_DIR", help="folder of ground-truth NN.txt files")
    parser.add_argument("--pred", required=True, metavar="PRED_DIR", help="folder of predicted NN.txt files")
    parser.add_argument("--align", default="7dof", choices=ALIGNMENTS, help="alignment before the metrics (default 7dof, as the paper)")
    parser.add_argument("--seqs", nargs="+", metavar="NN", help="sequences to evaluate (default: every NN.txt in PRED_DIR)")
    parser.add_argument("--out", required=True, metavar="OUT_DIR", help="folder for metrics.json, tables and plots")
    parser.add_argument("--times", metavar="TIMES_DIR", help="folder of KITTI times NN.txt for the TUM outputs")
    parser.add_argument("--no-plots", action="store_true", help="skip the PNG plots")


def _note(message: str) -> None:
    print(f"raumvo evaluate: {message}", file=sys.stderr)


def _load(args) -> dict:
    """Read and check every input; returns {name: (gt poses, pred frames, pred poses, times|None)}."""
    for flag, folder in (("--gt", args.gt), ("--pred", args.pred)):
        if not os.path.isdir(folder):
            raise UserError(f"{flag} {folder}: not a folder")
    if args.times is not None and not os.path.isdir(args.times):
        raise UserError(f"--times {args.times}: not a folder")
    if os.path.exists(args.out) and not os.path.isdir(args.out):
        raise UserError(f"--out {args.out}: exists and is not a folder")
    check_outputs({"--out": args.out}, {"--gt": args.gt, "--pred": args.pred, "--times": args.times})
    if args.seqs:
        names = sorted(set(sequence_names(args.seqs)))
    else:
        names = sorted(m.group(1) for f in os.listdir(args.pred) if (m := _SEQUENCE_FILE.match(f)))
        if not names:
            raise UserError(f"--pred {args.pred}: no NN.txt pose files found")
    for name in names:
        for folder in (args.pred, args.gt):
            path = os.path.join(folder, f"{name}.txt")
            if not os.path.isfile(path):
                raise UserError(f"sequence {name}: {path} not found")
    loaded = {}
    for name in names:
        gt_path = os.path.join(args.gt, f"{name}.txt")
        pred_path = os.path.join(args.pred, f"{name}.txt")
        gt = read_kitti_trajectory(gt_path)
        pred = read_kitti_trajectory(pred_path)
        n_gt = gt.poses.shape[0]
        if pred.poses.shape[0] > n_gt:
            raise UserError(f"{pred_path}: {pred.poses.shape[0]} poses, longer than the ground truth {gt_path} ({n_gt})")
        if pred.frames[-1] >= n_gt:
            raise UserError(f"{pred_path}: frame index {pred.frames[-1]} beyond the ground truth {gt_path} (frames 0..{n_gt - 1})")
        if pred.poses.shape[0] < 2:
            raise UserError(f"{pred_path}: needs at least 2 poses, has {pred.poses.shape[0]}")
        if pred.poses.shape[0] < n_gt:
            warnings.warn(
                f"{pred_path}: {pred.poses.shape[0]} of the ground truth's {n_gt} frames "
                f"(frames {pred.frames[0]}..{pred.frames[-1]}); evaluated on those frames",
                EvaluationNotice,
                stacklevel=2,
            )
        times = None
        if args.times is not None:
            times_path = os.path.join(args.times, f"{name}.txt")
            if os.path.isfile(times_path):
                times = read_kitti_times(times_path)
                if times.shape[0] != n_gt:
                    raise UserError(f"{times_path}: {times.shape[0]} times for {n_gt} ground-truth poses")
        loaded[name] = (gt.poses, pred.frames, pred.poses, times)
    return loaded


def _write_outputs(staging: str, metrics: dict, details: dict, loaded: dict, plots: bool) -> None:
    atomic_write_json(os.path.join(staging, "metrics.json"), metrics, sort_keys=False, allow_nan=False)
    write_tables(metrics, staging)
    os.makedirs(os.path.join(staging, "trajectories"))
    for name, ev in details.items():
        times = loaded[name][3]
        stamps = times[ev.frames] if times is not None else ev.frames * 0.1
        write_kitti_poses(os.path.join(staging, "trajectories", f"{name}.txt"), ev.T_w_pred, frames=ev.frames)
        write_tum_poses(os.path.join(staging, "trajectories", f"{name}.tum"), ev.T_w_pred, stamps)
    if not plots:
        return
    from raumvo_jax.eval import plots as P  # matplotlib only when plotting

    folder = os.path.join(staging, "plots")
    os.makedirs(folder)
    align = metrics["align"]
    for name, ev in details.items():
        m = metrics["sequences"][name]
        label = f"estimate ({align})"
        t_err = "-" if m["t_err"] is None else f"{m['t_err']:.2f} %"
        P.plot_trajectories(ev.T_w_gt, {label: ev.T_w_pred}, os.path.join(folder, f"{name}_trajectory.png"),
                            title=f"sequence {name}: t_err {t_err}, ATE {m['ate']:.2f} m")
        P.plot_segment_errors({label: m["per_length"]}, os.path.join(folder, f"{name}_segment_errors.png"),
                              title=f"sequence {name}: error per segment length")
        P.plot_rotation_errors({label: ev}, os.path.join(folder, f"{name}_rotation_errors.png"),
                               title=f"sequence {name}: per-frame rotation error")


def _move_into(staging: str, out_dir: str) -> None:
    """Move every file of ``staging`` into ``out_dir`` (its sub-folders created), then drop staging.

    Everything in the way (a folder where a file goes, a file where a folder goes) is found
    before the first move, so such a failure leaves OUT_DIR as it was.
    """
    if not os.path.exists(out_dir):
        os.replace(staging, out_dir)
        return
    moves = []
    for root, dirs, files in os.walk(staging):
        rel = os.path.relpath(root, staging)
        for d in dirs:
            target = os.path.normpath(os.path.join(out_dir, rel, d))
            if os.path.exists(target) and not os.path.isdir(target):
                raise NotADirectoryError(errno.ENOTDIR, "exists and is not a folder", target)
        for f in files:
            target = os.path.normpath(os.path.join(out_dir, rel, f))
            if os.path.isdir(target):
                raise IsADirectoryError(errno.EISDIR, "is a folder", target)
            moves.append((os.path.join(root, f), target))
    for source, target in moves:
        os.makedirs(os.path.dirname(target), exist_ok=True)
        os.replace(source, target)
    shutil.rmtree(staging)


def _in_out_dir(exc: OSError, staging: str, out_dir: str) -> OSError:
    """``exc`` with a path inside the staging folder reported as the same path inside OUT_DIR."""
    for name in (exc.filename, exc.filename2):
        if exc.errno is not None and isinstance(name, str) and (name + os.sep).startswith(staging + os.sep):
            return OSError(exc.errno, exc.strerror, out_dir + name[len(staging):])
    return exc


def run(args) -> int:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        loaded = _load(args)
        details = {}
        from tqdm import tqdm

        for name in tqdm(list(loaded), desc="evaluate", unit="seq", disable=None, leave=False):
            gt, frames, pred, _ = loaded[name]
            details[name] = evaluate_sequence_detailed(gt, pred, args.align, frames=frames)
    for w in caught:
        kind = "note" if issubclass(w.category, EvaluationNotice) else "warning"
        _note(f"{kind}: {w.message}")
    sequences = {name: ev.metrics for name, ev in details.items()}
    names = list(sequences)
    metrics = {
        "align": args.align,
        "sequences": sequences,
        "train_avg": average_metrics(sequences, [n for n in names if n in TRAIN_SEQUENCES]),
        "total_avg": average_metrics(sequences, names),
    }
    out_dir = os.path.abspath(args.out)
    check_finite_json(metrics, os.path.join(out_dir, "metrics.json"))  # before anything is written
    staging = make_temp_dir(out_dir)
    try:
        _write_outputs(staging, metrics, details, loaded, plots=not args.no_plots)
        _move_into(staging, out_dir)
    except OSError as exc:
        raise _in_out_dir(exc, staging, out_dir) from exc
    finally:
        if os.path.exists(staging):
            shutil.rmtree(staging)
    print(format_table(metrics, "markdown"), end="")
    print(f"wrote {out_dir}/metrics.json, metrics.md/.csv/.tex" + ("" if args.no_plots else ", plots/"), file=sys.stderr)
    return 0
