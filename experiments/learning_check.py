"""Learning check of a training run on held-out sequences (issue 7).

Simple-Mono-VO (best phase-1 checkpoint, pose network alone), RAUM-VO (best phase-2
checkpoint with F2F rotations from the match cache) and the phase-2 network alone, against a
constant-velocity baseline (the same forward motion every frame: a straight line, 7-DoF aligned).
Beside the odometry, the depth errors of each checkpoint's depth network on the sequences with
ground-truth depth (the synthetic world's; "no ground truth" otherwise): means over sequences
and per sequence, per-image and per-sequence median scaling.

    python experiments/learning_check.py --run RUN --data TEST_ROOT [--seqs 09 10] [--out result.json]
        [--f2f-robust consensus]

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--run", required=True)
    parser.add_argument("--data", required=True,
                        help="KITTI-layout root of the test sequences (matches in ROOT/matches)")
    parser.add_argument("--seqs", nargs="*", default=None)
    parser.add_argument("--out", default=None)
    parser.add_argument("--f2f-robust", default=None, metavar="MODE",
                        help="F2F's robust mode at inference (e.g. consensus); default: the run's f2f.robust")
    args = parser.parse_args(argv)

    from raumvo_jax import evaluation
    from raumvo_jax.data import split_names
    from raumvo_jax.eval import average_metrics, evaluate_sequence
    from raumvo_jax.features import cache_folder
    from raumvo_jax.geometry import se3
    from raumvo_jax.outputs import atomic_write_text
    from raumvo_jax.train import load_model
    from raumvo_jax.train.checkpoint import latest_step

    names = args.seqs or split_names(args.data, "all")
    sequences = evaluation.open_sequences(args.data, names)

    def no_table(metrics):  # the sequence's KITTI metrics without the per-length table
        return {k: v for k, v in metrics.items() if k != "per_length"}

    def summary(per_seq):  # the paper's plain means (None where a sequence has none)
        return {**average_metrics(per_seq, list(per_seq)), "sequences": per_seq}

    results = {}
    # constant velocity: unit forward motion, no rotation (the scale is fitted by the 7-DoF alignment)
    per_seq = {}
    for seq in sequences:
        n = seq.num_frames
        T_rel = np.broadcast_to(np.eye(4), (n - 1, 4, 4)).copy()
        T_rel[:, 2, 3] = 1.0
        per_seq[seq.name] = no_table(evaluate_sequence(seq.poses, se3.accumulate(T_rel), align="7dof"))
    results["constant_velocity"] = {**summary(per_seq), "depth": None}
    depth_of = {}  # which -> the checkpoint's depth errors (one depth network per checkpoint)
    # the odometry of `raumvo odometry`, with the settings the run trained with; a sequence
    # without a match cache runs the pose network alone
    for which, label, mode in (("simple_mono_vo", "simple_mono_vo", "pose_net"), ("raumvo", "raumvo_network", "pose_net"),
                               ("raumvo", "raumvo", "raumvo")):
        if latest_step(args.run, which) is None:
            continue
        model = load_model(args.run, which)
        odo = evaluation.odometry_settings(model.config, mode)
        if args.f2f_robust is not None:
            odo = dataclasses.replace(odo, f2f_robust=args.f2f_robust)
        settings = evaluation.EvaluationSettings(odometry=odo, depth=False, missing_matches="pose_net")
        report = evaluation.evaluate_checkpoint(model, sequences, settings, matches=cache_folder(args.data))
        if which not in depth_of:
            per_depth = evaluation.evaluate_depth(model, sequences)
            means = evaluation.mean_depth_scores(per_depth)
            depth_of[which] = None if means is None else {**means, "sequences": per_depth}
        results[label] = {**summary({name: no_table(m) for name, m in report.metrics.items()}),
                          "epoch": model.meta.get("epoch"), "f2f_success": report.f2f_success,
                          "depth": depth_of[which]}
    print(f"{'method':<20} {'t_err %':>8} {'r_err deg/100m':>15} {'ATE m':>8} {'abs_rel med':>12} "
          f"{'abs_rel seq':>12} {'a1 med':>7}")
    fmt = lambda v, digits=2: "n/a" if v is None else f"{v:.{digits}f}"  # noqa: E731
    for label, ev in results.items():
        depth = ev["depth"] or {}
        med, seqmed = depth.get("median", {}), depth.get("sequence_median", {})
        print(f"{label:<20} {fmt(ev['t_err']):>8} {fmt(ev['r_err']):>15} {fmt(ev['ate']):>8} "
              f"{fmt(med.get('abs_rel'), 3):>12} {fmt(seqmed.get('abs_rel'), 3):>12} {fmt(med.get('a1'), 3):>7}")
    no_depth = [seq.name for seq in sequences if seq.depth_paths is None]
    if no_depth:
        print(f"depth: no ground truth for sequence(s) {', '.join(no_depth)}")
    line = json.dumps({"learning_check": results, "run": args.run, "data": args.data, "f2f_robust": args.f2f_robust})
    if args.out:
        atomic_write_text(args.out, line + "\n")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
