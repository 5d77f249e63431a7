"""Speed of the synthetic world: render, and render + write (KITTI layout), frames per second.

    python benchmarks/bench_synth.py [--size 640x192] [--frames 60] [--passes 3]

Passes alternate: renderer only (one process), writer with 1 process, writer with 2 processes
(``synthesize(workers=2)``, two sequences at once); each figure is the median over passes of
frames / wall second, with CPU milliseconds per frame beside it (the main process for the
renderer and the 1-process writer, the worker processes for the 2-process writer) and the
rate those imply on an idle machine (1000 / CPU ms per core used). For the 2-process writer
the CPU per frame is marginal: the CPU of a 3-frame run (worker start-up: imports and the
texture atlas, about 3 s per worker) is subtracted. The machine's load average
is printed: on a shared machine wall-clock figures are lower bounds.
Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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
    results = {"render": [], "render_cpu_ms": [], "write_1proc": [], "write_1proc_cpu_ms": [], "write_2proc": [],
               "write_2proc_cpu_ms": []}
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
                who = resource.RUSAGE_SELF if workers == 1 else resource.RUSAGE_CHILDREN
                r0 = resource.getrusage(who)
                m = syn.synthesize(out, sequences=nseq, num_frames=args.frames, size=(W, H), seed=0, progress=False,
                                   workers=workers)
                r1 = resource.getrusage(who)  # children are counted once the pool has joined them
                cpu = (r1.ru_utime - r0.ru_utime) + (r1.ru_stime - r0.ru_stime)
                results[key].append(nseq * args.frames / m["elapsed_s"])
                if workers > 1:
                    # spawned workers pay a fixed start-up (imports, texture atlas: ~3 s CPU each):
                    # subtract a 3-frame run's CPU to get the marginal cost of a frame
                    r2 = resource.getrusage(who)
                    syn.synthesize(out + "_short", sequences=nseq, num_frames=3, size=(W, H), seed=0, progress=False,
                                   workers=workers)
                    r3 = resource.getrusage(who)
                    cpu -= (r3.ru_utime - r2.ru_utime) + (r3.ru_stime - r2.ru_stime)
                    shutil.rmtree(out + "_short")
                    cpu = cpu * args.frames / (args.frames - 3)
                results[key + "_cpu_ms"].append(1000 * cpu / (nseq * args.frames))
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
    for key, label in (("write_1proc", "render+write 1 process"), ("write_2proc", "render+write 2 processes")):
        print(f"{label + ', frames/s':<34}{med[key]:>10.1f}  " + " ".join(f"{v:.1f}" for v in results[key]))
        print(f"{label + ', CPU ms/frame':<34}{med[key + '_cpu_ms']:>10.1f}  "
              + " ".join(f"{v:.1f}" for v in results[key + "_cpu_ms"]))
    idle = {"idle_render_1core_fps": 1000 / med["render_cpu_ms"],
            "idle_write_1proc_fps": 1000 / med["write_1proc_cpu_ms"],
            "idle_write_2proc_fps": 2 * 1000 / med["write_2proc_cpu_ms"]}
    print(f"implied on an idle machine: render {idle['idle_render_1core_fps']:.1f} frames/s per core; render+write "
          f"{idle['idle_write_1proc_fps']:.1f} frames/s with 1 process, {idle['idle_write_2proc_fps']:.1f} with 2 "
          f"processes on 2 cores")
    print(json.dumps({"benchmark": "synth", "size": [W, H], "frames": args.frames, "passes": args.passes,
                      "load_average": [round(load0, 2), round(load1, 2)], "cpus": os.cpu_count(),
                      **{f"median_{k}": round(v, 2) for k, v in med.items()},
                      **{k: round(v, 1) for k, v in idle.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
