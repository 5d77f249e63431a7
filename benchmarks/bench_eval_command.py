"""The whole ``raumvo evaluate`` command against DF-VO's KITTI odometry evaluation tool, same files.

    REFDIR=DFVO_CHECKOUT REFPYTHON=REFVENV/bin/python \\
        python benchmarks/bench_eval_command.py [--rounds 5] [--pred PRED_DIR] [--work SCRATCH]

Both are timed as a user runs them, each in a fresh process (interpreter start, imports, reading,
metrics, tables, plots, writing): ``raumvo evaluate --gt GT --pred PRED --align 7dof --out OUT``
against ``python tools/evaluation/odometry/eval_odom.py --result PRED --gt GT --align 7dof`` run in
REFDIR (DF-VO's checkout, with ``PYTHONPATH=REFDIR`` and ``y`` on stdin for its confirmation
prompt; REFPYTHON: an interpreter with numpy and matplotlib). Each run gets a fresh output folder
(DF-VO writes into its ``--result`` folder, so it gets a fresh copy of the predictions), prepared
outside the timing. Rounds alternate A B A B, first at the default thread settings, then both
pinned to one core (``taskset -c 0``); one untimed warm-up run of each first (font caches).

GT: ``../shared/data/kitti_odometry/poses`` (``RAUMVO_SHARED_DATA`` overrides ``../shared/data``).
Predictions: ``--pred`` (e.g. published trajectories; its NN.txt files), else a perturbed copy of
00-10 (``bench_eval.perturbed_copy``, 0.1 deg / 2 cm noise per motion, scale 0.9). In the same run
the numbers are compared: every sequence's t_err, r_err, ATE, RPE (m, deg) that DF-VO prints
(Python's shortest round-trip digits) against ``metrics.json``; the largest relative difference
must be <= --tol (1e-9). The lengths' difference is printed beside them. Prints a table and one JSON line (wall and children's CPU
seconds, medians, ratios, the 1-minute load average before and after).
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import re
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time

REPO = pathlib.Path(__file__).resolve().parents[1]
DATA = pathlib.Path(os.environ.get("RAUMVO_SHARED_DATA", REPO.parent / "shared" / "data"))
REF_SCRIPT = pathlib.Path("tools", "evaluation", "odometry", "eval_odom.py")

# DF-VO's printed line -> (metrics.json key, factor from DF-VO's unit to ours)
_REF_LINES = {
    "Seq. Lenght (m):": ("length_m", 1.0),
    "Translational error (%):": ("t_err", 1.0),
    "Rotational error (deg/100m):": ("r_err", 1.0),
    "ATE (m):": ("ate", 1.0),
    "RPE (m):": ("rpe_trans", 1.0),
    "RPE (deg):": ("rpe_rot", 1.0),
}


# the numbers held to --tol; DF-VO's length is that of the ground truth re-expressed in its first frame
# through a general 4x4 inverse (KITTI's 7-digit rotations are rigid to ~1e-7), so it moves by ~1e-7
METRIC_KEYS = ("t_err", "r_err", "ate", "rpe_trans", "rpe_rot")


def length_difference(ours: dict, ref: dict) -> float:
    """Largest relative difference of the sequence lengths (m), reported beside the metrics."""
    return max(abs(ours["sequences"][s]["length_m"] - v["length_m"]) / v["length_m"] for s, v in ref.items())


def _raumvo_command() -> list:
    script = pathlib.Path(sys.executable).with_name("raumvo")
    return [str(script)] if script.is_file() else [sys.executable, "-m", "raumvo_jax.cli"]


def write_perturbed(gt_dir: pathlib.Path, out: pathlib.Path) -> None:
    """KITTI 00-10 predictions: ``bench_eval.perturbed_copy`` of each ground truth, 12 columns."""
    sys.path.insert(0, str(REPO / "benchmarks"))
    from bench_eval import perturbed_copy

    from raumvo_jax.eval.trajectory_io import read_kitti_poses, write_kitti_poses

    out.mkdir(parents=True)
    for i in range(11):
        name = f"{i:02d}"
        write_kitti_poses(out / f"{name}.txt", perturbed_copy(read_kitti_poses(gt_dir / f"{name}.txt"), i))


def parse_reference(stdout: str) -> dict:
    """{sequence: {key: value}} from DF-VO's printout (``Sequence: NN`` then one line per number)."""
    out, seq = {}, None
    for line in stdout.splitlines():
        if "Sequence: " in line:  # the first follows the confirmation prompt on its line
            seq = line.rsplit("Sequence: ", 1)[1].strip()
            out[seq] = {}
            continue
        for prefix, (key, factor) in _REF_LINES.items():
            if seq is not None and line.startswith(prefix):
                out[seq][key] = float(line[len(prefix):].strip()) * factor
    return out


def compare(ours: dict, ref: dict) -> tuple[float, float, str]:
    """(largest relative difference, largest absolute difference, where) over sequences and keys."""
    if sorted(ours["sequences"]) != sorted(ref):
        raise SystemExit(f"bench_eval_command: sequences differ: ours {sorted(ours['sequences'])}, DF-VO {sorted(ref)}")
    worst_rel, worst_abs, where = 0.0, 0.0, ""
    for seq, values in ref.items():
        for key, r in values.items():
            if key not in METRIC_KEYS:
                continue
            o = ours["sequences"][seq][key]
            diff = abs(o - r)
            rel = diff / abs(r) if r != 0 else diff
            worst_abs = max(worst_abs, diff)
            if rel >= worst_rel:
                worst_rel, where = rel, f"{seq} {key}: ours {o!r}, DF-VO {r!r}"
    return worst_rel, worst_abs, where


class Runner:
    """The two commands, each run in a fresh output folder under ``work``."""

    def __init__(self, args, gt: pathlib.Path, pred: pathlib.Path, work: pathlib.Path):
        self.args, self.gt, self.pred, self.work, self.count = args, gt, pred, work, 0

    def _fresh(self, tag: str) -> pathlib.Path:
        self.count += 1
        folder = self.work / f"{tag}{self.count}"
        if tag == "ref":  # DF-VO writes result.txt, errors/ and plots into its --result folder
            shutil.copytree(self.pred, folder)
        return folder

    def _timed(self, cmd, pin: bool, **kw) -> tuple[float, float, subprocess.CompletedProcess]:
        cmd = (["taskset", "-c", "0"] if pin else []) + cmd
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        t = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, **kw)
        wall = time.perf_counter() - t
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        if proc.returncode != 0:
            raise SystemExit(f"bench_eval_command: {' '.join(map(str, cmd))} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
        cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
        return wall, cpu, proc

    def ours(self, pin: bool):
        out = self._fresh("ours")
        cmd = _raumvo_command() + ["evaluate", "--gt", str(self.gt), "--pred", str(self.pred), "--align", "7dof", "--out", str(out)]
        wall, cpu, _ = self._timed(cmd, pin)
        return wall, cpu, json.loads((out / "metrics.json").read_text())

    def reference(self, pin: bool):
        result = self._fresh("ref")
        refdir = pathlib.Path(self.args.refdir).resolve()
        env = dict(os.environ, PYTHONPATH=str(refdir))
        cmd = [self.args.ref_python, str(REF_SCRIPT), "--result", str(result), "--gt", str(self.gt), "--align", "7dof"]
        wall, cpu, proc = self._timed(cmd, pin, cwd=refdir, env=env, input="y\n")
        return wall, cpu, parse_reference(proc.stdout)


def _rounds(runner: Runner, rounds: int, pin: bool) -> dict:
    ours_w, ours_c, ref_w, ref_c, worst, length = [], [], [], [], (0.0, 0.0, ""), 0.0
    for _ in range(rounds):  # A B A B
        w, c, metrics = runner.ours(pin)
        ours_w.append(w)
        ours_c.append(c)
        w, c, ref = runner.reference(pin)
        ref_w.append(w)
        ref_c.append(c)
        worst = max(worst, compare(metrics, ref))
        length = max(length, length_difference(metrics, ref))
        print(f"round ({'taskset -c 0' if pin else 'default'}): ours {ours_w[-1]:.2f} s wall {ours_c[-1]:.2f} s CPU, "
              f"DF-VO {ref_w[-1]:.2f} s wall {ref_c[-1]:.2f} s CPU", file=sys.stderr, flush=True)
    med = statistics.median
    return {"ours_wall_s": med(ours_w), "ref_wall_s": med(ref_w), "ours_cpu_s": med(ours_c), "ref_cpu_s": med(ref_c),
            "wall_ratio": med(ref_w) / med(ours_w), "cpu_ratio": med(ref_c) / med(ours_c),
            "ours_wall_all": ours_w, "ref_wall_all": ref_w, "max_rel_diff": worst[0], "max_abs_diff": worst[1],
            "worst": worst[2], "length_max_rel_diff": length}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--refdir", default=os.environ.get("REFDIR"), help="DF-VO checkout (default $REFDIR)")
    parser.add_argument("--ref-python", default=os.environ.get("REFPYTHON", sys.executable),
                        help="interpreter with numpy and matplotlib for DF-VO (default $REFPYTHON, else this one)")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--pred", help="folder of NN.txt predictions (default: a perturbed copy of 00-10)")
    parser.add_argument("--work", help="scratch folder for predictions and outputs (default: a temporary one, removed)")
    parser.add_argument("--tol", type=float, default=1e-9, help="largest relative difference accepted")
    parser.add_argument("--no-pinned", action="store_true", help="skip the rounds pinned to one core")
    args = parser.parse_args()
    if not args.refdir or not (pathlib.Path(args.refdir) / REF_SCRIPT).is_file():
        print(f"bench_eval_command: --refdir / REFDIR must be a DF-VO checkout holding {REF_SCRIPT}", file=sys.stderr)
        return 2
    gt = DATA / "kitti_odometry" / "poses"
    if not gt.is_dir():
        print(f"bench_eval_command: {gt} not found (set RAUMVO_SHARED_DATA)", file=sys.stderr)
        return 2
    work = pathlib.Path(args.work or tempfile.mkdtemp(prefix="bench_eval_command-"))
    work.mkdir(parents=True, exist_ok=True)
    try:
        return _run(args, gt, work)
    finally:
        if not args.work:
            shutil.rmtree(work, ignore_errors=True)


def _run(args, gt: pathlib.Path, work: pathlib.Path) -> int:
    if args.pred:
        pred = pathlib.Path(args.pred).resolve()
        what = str(pred)
    else:
        pred = work / "pred"
        if not pred.exists():
            write_perturbed(gt, pred)
        what = "perturbed copy of 00-10"
    runner = Runner(args, gt, pred, work)
    load_before = os.getloadavg()[0]
    runner.ours(False), runner.reference(False)  # warm-up: page cache, font caches
    results = {"default": _rounds(runner, args.rounds, pin=False)}
    if not args.no_pinned:
        results["taskset -c 0"] = _rounds(runner, args.rounds, pin=True)
    load_after = os.getloadavg()[0]
    frames = sum(len(p.read_text().splitlines()) for p in pred.glob("[0-9][0-9].txt"))
    print(f"raumvo evaluate vs DF-VO eval_odom.py, 7dof, {what} ({frames} frames), median of {args.rounds} "
          f"alternating rounds; load average {load_before:.1f} -> {load_after:.1f} on {os.cpu_count()} CPUs")
    print(f"{'threads':<14}{'ours wall s':>12}{'DF-VO wall s':>14}{'ratio':>7}{'ours CPU s':>12}{'DF-VO CPU s':>13}{'ratio':>7}")
    for label, r in results.items():
        print(f"{label:<14}{r['ours_wall_s']:>12.2f}{r['ref_wall_s']:>14.2f}{r['wall_ratio']:>7.1f}"
              f"{r['ours_cpu_s']:>12.2f}{r['ref_cpu_s']:>13.2f}{r['cpu_ratio']:>7.1f}")
    worst = max(results.values(), key=lambda r: r["max_rel_diff"])
    ok = worst["max_rel_diff"] <= args.tol
    print(f"numbers (t_err, r_err, ATE, RPE m, deg): largest relative difference {worst['max_rel_diff']:.1e} "
          f"(absolute {worst['max_abs_diff']:.1e}; {worst['worst']}): {'OK' if ok else 'ABOVE'} --tol {args.tol:g}; "
          f"sequence lengths: {worst['length_max_rel_diff']:.1e}")
    print(json.dumps({"benchmark": "eval_command_vs_dfvo", "pred": what, "frames": frames, "rounds": args.rounds,
                      "results": results, "tol": args.tol, "numbers_ok": ok,
                      "load_avg_1min": [load_before, load_after], "cpus": os.cpu_count()}))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
