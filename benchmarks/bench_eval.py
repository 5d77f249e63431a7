"""Speed of the KITTI evaluation: all eleven ground-truth sequences 00-10 against a perturbed copy.

    RAUMVO_SHARED_DATA=../shared/data python benchmarks/bench_eval.py [--passes 7]

For every alignment, times ``raumvo_jax.eval.evaluate`` on the 23,201 frames of
00-10 held in memory (file reading timed separately), median over passes.
The whole command against the field's tool (DF-VO's evaluation) is
``benchmarks/bench_eval_command.py``; the float64 per-pose transcription of the protocol that
the tests check the evaluator against is ``tests/eval_synthetic.reference_metrics``.
Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from raumvo_jax.eval import ALIGNMENTS, evaluate, read_kitti_poses  # noqa: E402
from raumvo_jax.geometry import se3, so3  # noqa: E402

DATA = pathlib.Path(os.environ.get("RAUMVO_SHARED_DATA", REPO.parent / "shared" / "data"))


def perturbed_copy(T_w: np.ndarray, seed: int) -> np.ndarray:
    """Motions with 0.1 deg / 2 cm noise, chained again, and scaled by 0.9 (a monocular-like estimate)."""
    rng = np.random.default_rng(seed)
    motions = se3.relative_consecutive(T_w)
    noise = se3.from_rotation_translation(
        so3.exp(rng.normal(0.0, np.radians(0.1), (motions.shape[0], 3))), rng.normal(0.0, 0.02, (motions.shape[0], 3))
    )
    est = se3.accumulate(motions @ noise, T_w[0])
    est[:, :3, 3] *= 0.9
    return est


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--passes", type=int, default=7)
    args = parser.parse_args()
    poses_dir = DATA / "kitti_odometry" / "poses"
    if not poses_dir.is_dir():
        print(f"bench_eval: {poses_dir} not found (set RAUMVO_SHARED_DATA)", file=sys.stderr)
        return 2
    names = [f"{i:02d}" for i in range(11)]
    t0 = time.perf_counter()
    gt = {n: read_kitti_poses(poses_dir / f"{n}.txt") for n in names}
    read_s = time.perf_counter() - t0
    pred = {n: perturbed_copy(gt[n], i) for i, n in enumerate(names)}
    frames = sum(g.shape[0] for g in gt.values())

    rows, results = [], {}
    evaluate(gt, pred, "7dof")  # warm-up (imports, allocator)
    for align in ALIGNMENTS:
        times = []
        for _ in range(args.passes):
            t = time.perf_counter()
            out = evaluate(gt, pred, align)
            times.append(time.perf_counter() - t)
        results[align] = {"median_s": float(np.median(times)), "min_s": float(np.min(times)),
                          "t_err_total_avg": out["total_avg"]["t_err"]}
        rows.append((align, np.median(times), np.min(times), out["total_avg"]["t_err"], out["total_avg"]["ate"]))

    print(f"KITTI evaluation, sequences 00-10 ({frames} frames), median of {args.passes} passes; reading 11 files: {read_s:.3f} s")
    print(f"{'alignment':<12}{'median (s)':>12}{'min (s)':>10}{'Tot.Avg t_err %':>17}{'ATE m':>9}")
    for align, med, mn, terr, ate in rows:
        print(f"{align:<12}{med:>12.3f}{mn:>10.3f}{terr:>17.3f}{ate:>9.3f}")
    print(json.dumps({"benchmark": "eval_kitti_00_10", "frames": frames, "passes": args.passes, "read_s": read_s,
                      "alignments": results, "load_avg_1min": os.getloadavg()[0]}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
