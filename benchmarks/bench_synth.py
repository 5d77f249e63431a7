"""Speed of the synthetic world: render, and render + write (KITTI layout), frames per second.

    python benchmarks/bench_synth.py [--size 640x192] [--frames 60] [--passes 3]

Passes alternate: renderer only (one process), writer with 1 process, writer with 2 processes
(``synthesize(workers=2)``, two sequences at once); each figure is the median over passes of
frames / wall second, with CPU seconds per frame of the main process beside it. The machine's
load average is printed: on a shared machine wall-clock figures are lower bounds.
Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from raumvo_jax.data import synthetic as syn  # noqa: E402
from raumvo_jax.data.textures import build_atlas  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--frames", type=int, default=60)
    ap.add_argument("--passes", type=int, default=3)
    args = ap.parse_args()
    W, H = (int(v) for v in args.size.split("x"))
    load0 = os.getloadavg()[0]
    atlas = build_atlas(0)
    traj, city = syn.make_trajectory(7, args.frames + 50, "loop")
    renderer = syn.Renderer(city, atlas, syn.kitti_like_intrinsics((W, H)), (W, H))
    renderer.render(traj.T_world_cam[0])
    results = {"render": [], "render_cpu_ms": [], "write_1proc": [], "write_2proc": []}
    tmp = tempfile.mkdtemp(prefix="bench_synth_")
    try:
        for p in range(args.passes):
            t0, c0 = time.perf_counter(), time.process_time()
            for i in range(args.frames):
                renderer.render(traj.T_world_cam[50 + i])
            dt, dc = time.perf_counter() - t0, time.process_time() - c0
            results["render"].append(args.frames / dt)
            results["render_cpu_ms"].append(1000 * dc / args.frames)
            for workers, key, nseq in ((1, "write_1proc", 1), (2, "write_2proc", 2)):
                out = os.path.join(tmp, f"p{p}_{workers}")
                m = syn.synthesize(out, sequences=nseq, num_frames=args.frames, size=(W, H), seed=0, progress=False,
                                   workers=workers)
                results[key].append(nseq * args.frames / m["elapsed_s"])
                shutil.rmtree(out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    load1 = os.getloadavg()[0]
    med = {k: statistics.median(v) for k, v in results.items()}
    print(f"synthetic world at {W}x{H}, {args.frames} frames per pass, {args.passes} passes, "
          f"load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} CPUs")
    print(f"{'what':<34}{'median':>10}  passes")
    print(f"{'render only, frames/s':<34}{med['render']:>10.1f}  " + " ".join(f"{v:.1f}" for v in results["render"]))
    print(f"{'render only, CPU ms/frame':<34}{med['render_cpu_ms']:>10.1f}  "
          + " ".join(f"{v:.1f}" for v in results["render_cpu_ms"]))
    print(f"{'render+write 1 process, frames/s':<34}{med['write_1proc']:>10.1f}  "
          + " ".join(f"{v:.1f}" for v in results["write_1proc"]))
    print(f"{'render+write 2 processes, frames/s':<34}{med['write_2proc']:>10.1f}  "
          + " ".join(f"{v:.1f}" for v in results["write_2proc"]))
    print(json.dumps({"benchmark": "synth", "size": [W, H], "frames": args.frames, "passes": args.passes,
                      "load_average": [round(load0, 2), round(load1, 2)], "cpus": os.cpu_count(),
                      **{f"median_{k}": round(v, 2) for k, v in med.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
