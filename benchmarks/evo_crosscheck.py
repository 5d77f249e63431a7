"""Cross-check with evo (PyPI): evo reads the KITTI and TUM files we write and reports our ATE.

    RAUMVO_SHARED_DATA=../shared/data python benchmarks/evo_crosscheck.py --evo-python PATH/TO/evo-venv/bin/python

evo is not a dependency of the project: it runs in its own interpreter
(``--evo-python``, a venv with ``pip install evo``), as a subprocess that reads
the files this script writes with ``write_kitti_poses`` / ``write_tum_poses``.

Cases: ORB-SLAM2 stereo 00, kitti-odom-eval example_0 09 and 10 (sub-ranges),
and ground truth 05 against a perturbed, 0.9-scaled copy. Alignments compared:
``none`` (evo: ``align_origin``, the same as our re-expression in the first
frame), ``6dof`` (``align``), ``7dof`` (``align, correct_scale``) and
``scale_7dof`` (``correct_only_scale``; only where both start at the origin,
since evo scales about the world origin and we about the first pose).

Our KITTI-protocol ATE re-expresses both trajectories in their first frame
with the general inverse (as kitti-odom-eval); on 7-digit ground truth (or a
first pose whose rotation is orthonormal to 6e-8 only, as ORB-SLAM2's) that
is not exactly rigid and moves positions by ~1e-7 relative, which evo does
not do. The script therefore also prints our ATE without that step ("ours
raw") and requires THAT to agree with evo to 1e-6 m (exit code 1 otherwise).
Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import subprocess
import sys
import tempfile

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from bench_eval import perturbed_copy  # noqa: E402

from raumvo_jax.eval import (  # noqa: E402
    KittiTrajectory,
    align_trajectory,
    evaluate_sequence,
    read_kitti_poses,
    read_kitti_times,
    read_kitti_trajectory,
    read_tum_poses,
    write_kitti_poses,
    write_tum_poses,
)

from raumvo_jax.geometry import se3  # noqa: E402

DATA = pathlib.Path(os.environ.get("RAUMVO_SHARED_DATA", REPO.parent / "shared" / "data"))

EVO_SIDE = r"""
import copy, json, sys
from evo.core import metrics
from evo.tools import file_interface
jobs = json.loads(sys.argv[1])
out = []
for job in jobs:
    read = file_interface.read_kitti_poses_file if job["format"] == "kitti" else file_interface.read_tum_trajectory_file
    ref, est0 = read(job["gt"]), read(job["est"])
    est = copy.deepcopy(est0)
    mode = job["align"]
    if mode == "none":
        est.align_origin(ref)
    elif mode == "6dof":
        est.align(ref)
    elif mode == "7dof":
        est.align(ref, correct_scale=True)
    elif mode == "scale_7dof":
        est.align(ref, correct_only_scale=True)
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((ref, est))
    out.append(ape.get_statistic(metrics.StatisticsType.rmse))
print(json.dumps(out))
"""


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--evo-python", required=True, help="python of a venv with evo installed")
    args = parser.parse_args()
    version = subprocess.run([args.evo_python, "-c", "import evo; print(evo.__version__)"],
                             capture_output=True, text=True, check=True).stdout.strip()
    poses = DATA / "kitti_odometry" / "poses"
    refs = DATA / "reference_trajectories"
    cases = {}
    gt00 = read_kitti_poses(poses / "00.txt")
    cases["ORB-SLAM2 00"] = (gt00, read_kitti_trajectory(refs / "evo_kitti00" / "KITTI_00_ORB.txt"),
                             read_kitti_times(DATA / "kitti_odometry" / "times" / "00.txt"), True)
    for seq in ("09", "10"):
        cases[f"example_0 {seq}"] = (read_kitti_poses(poses / f"{seq}.txt"),
                                     read_kitti_trajectory(refs / "kitti_odom_eval_example_0" / f"{seq}.txt"), None, False)
    gt05 = read_kitti_poses(poses / "05.txt")
    est05 = perturbed_copy(gt05, 5)
    cases["perturbed 05"] = (gt05, KittiTrajectory(np.arange(gt05.shape[0]), est05), None, True)

    rows, jobs, ours = [], [], []
    with tempfile.TemporaryDirectory(prefix="evo_check_") as folder:
        for name, (gt, pred, times, at_origin) in cases.items():
            frames = pred.frames
            stamps = times[frames] if times is not None else 0.1 * frames
            stem = os.path.join(folder, name.replace(" ", "_"))
            write_kitti_poses(stem + "_gt.kitti", gt[frames])
            write_kitti_poses(stem + "_est.kitti", pred.poses)
            write_tum_poses(stem + "_gt.tum", gt[frames], stamps)
            write_tum_poses(stem + "_est.tum", pred.poses, stamps)
            for align in ("none", "6dof", "7dof") + (("scale_7dof",) if at_origin else ()):
                ate = evaluate_sequence(gt, pred.poses, align, frames=frames)["ate"]
                for fmt in ("kitti", "tum"):
                    # "raw": our alignment on the poses as evo reads them back from the file
                    read = read_kitti_poses if fmt == "kitti" else (lambda path: read_tum_poses(path).poses)
                    raw = _ate_without_reexpression(read(f"{stem}_gt.{fmt}"), read(f"{stem}_est.{fmt}"), align)
                    jobs.append({"format": fmt, "gt": f"{stem}_gt.{fmt}", "est": f"{stem}_est.{fmt}", "align": align})
                    ours.append((name, align, fmt, ate, raw))
        result = subprocess.run([args.evo_python, "-c", EVO_SIDE, json.dumps(jobs)], capture_output=True, text=True)
        if result.returncode:
            print(result.stderr, file=sys.stderr)
            return 2
        evo = json.loads(result.stdout.strip().splitlines()[-1])
    print(f"ATE (m): raumvo_jax vs evo {version} reading the files raumvo_jax wrote")
    print("'ours' follows the KITTI protocol (re-expressed in the first frame with the general inverse);")
    print("'ours raw' skips that step, as evo does; the gap between the two is the 7-digit ground truth.")
    print(f"{'case':<16}{'align':<12}{'file':<7}{'ours':>15}{'evo':>15}{'|diff|':>9}{'ours raw':>15}{'|diff|':>9}")
    worst, worst_raw = 0.0, 0.0
    for (name, align, fmt, a, r), b in zip(ours, evo):
        worst, worst_raw = max(worst, abs(a - b)), max(worst_raw, abs(r - b))
        rows.append({"case": name, "align": align, "format": fmt, "ours": a, "ours_raw": r, "evo": b})
        print(f"{name:<16}{align:<12}{fmt:<7}{a:>15.9f}{b:>15.9f}{abs(a - b):>9.1e}{r:>15.9f}{abs(r - b):>9.1e}")
    print(json.dumps({"benchmark": "evo_crosscheck", "evo": version, "max_abs_diff_m": worst,
                      "max_abs_diff_raw_m": worst_raw, "rows": rows}))
    return 0 if worst_raw < 1e-6 else 1


def _ate_without_reexpression(gt, est, align):
    """Our alignment and ATE on the poses as written (evo's view: no re-expression in the first frame)."""
    if align == "none":  # evo's align_origin: est' = gt_0 @ se3_inverse(est_0) @ est (rigid inverse)
        aligned = (gt[0] @ se3.inverse(est[0]))[None] @ est
    else:
        aligned, _ = align_trajectory(gt, est, align)
    residual = gt[:, :3, 3] - aligned[:, :3, 3]
    return float(np.sqrt(np.mean(np.sum(residual * residual, axis=1))))


if __name__ == "__main__":
    sys.exit(main())
