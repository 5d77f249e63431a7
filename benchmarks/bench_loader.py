"""Throughput of the training loader: triplets per second at the network size.

    python benchmarks/bench_loader.py [--root ROOT] [--size 640x192] [--batch 12] [--batches 20]

Without ``--root`` it first writes a small synthetic dataset (2 sequences x 40 frames at the
network size, not timed). Passes alternate: A = the loader with augmentation (colour jitter +
flip) and fake matches (200 per pair), B = the loader without augmentation or matches, each
with 2 worker threads; then A with 0 workers (everything in the main thread) as a reference.
Figures are medians over passes; CPU ms per triplet (all threads of the process) shows what an
idle machine would give: about (cores x 1000) / CPU ms triplets per second at best. The machine's load average is printed: on a shared machine
they are lower bounds. Prints a table, then one JSON line.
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

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from raumvo_jax.data import TripletLoader, open_split, synthesize  # noqa: E402
from raumvo_jax.features import Matches  # noqa: E402


class FakeSource:
    def __init__(self, image_size, n=200):
        self.image_size, self.stride, self.n = image_size, 1, n

    def pair(self, i):
        rng = np.random.default_rng(i)
        ka = rng.uniform(0, self.image_size[0] - 1, (self.n, 2)).astype(np.float32)
        return Matches(ka, ka + 1.0, rng.uniform(0.5, 1.0, self.n).astype(np.float32))


def run(seqs, size, batch, batches, augment, matches, workers):
    loader = TripletLoader(seqs, batch_size=batch, image_size=size, samples_per_epoch=batch * batches, seed=0,
                           augment=augment, flip=augment, matches=[FakeSource(s.image_size) for s in seqs] if matches
                           else None, num_workers=workers, prefetch=3)
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    for b in loader.epoch():
        n += len(b["index"])
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    loader.close()
    return n / dt, 1000.0 * dc / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--root")
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--batch", type=int, default=12)
    ap.add_argument("--batches", type=int, default=20)
    ap.add_argument("--passes", type=int, default=3)
    args = ap.parse_args()
    size = tuple(int(v) for v in args.size.split("x"))
    tmp = None
    root = args.root
    if root is None:
        tmp = tempfile.mkdtemp(prefix="bench_loader_")
        root = os.path.join(tmp, "synth")
        synthesize(root, sequences=2, num_frames=40, size=size, seed=0, progress=False)
    try:
        seqs = open_split(root, "all")
        load0 = os.getloadavg()[0]
        configs = {"aug_matches_2threads": (True, True, 2), "plain_2threads": (False, False, 2),
                   "aug_matches_main_thread": (True, True, 0)}
        res = {k: [] for k in configs}
        cpu = {k: [] for k in configs}
        for _ in range(args.passes):
            for k, (aug, m, w) in configs.items():
                rate, cpu_ms = run(seqs, size, args.batch, args.batches, aug, m, w)
                res[k].append(rate)
                cpu[k].append(cpu_ms)
        load1 = os.getloadavg()[0]
    finally:
        if tmp:
            shutil.rmtree(tmp, ignore_errors=True)
    med = {k: statistics.median(v) for k, v in res.items()}
    med_cpu = {k: statistics.median(v) for k, v in cpu.items()}
    src = f"{seqs[0].image_size[0]}x{seqs[0].image_size[1]}"
    print(f"loader: {src} images -> {size[0]}x{size[1]}, batch {args.batch}, {args.batches} batches per pass, "
          f"{args.passes} passes, load average {load0:.1f} -> {load1:.1f} on {os.cpu_count()} CPUs")
    print(f"{'configuration':<30}{'triplets/s':>11}{'CPU ms/triplet':>16}  passes (triplets/s)")
    for k, v in res.items():
        print(f"{k:<30}{med[k]:>11.1f}{med_cpu[k]:>16.1f}  " + " ".join(f"{x:.1f}" for x in v))
    print(json.dumps({"benchmark": "loader", "source_size": list(seqs[0].image_size), "size": list(size),
                      "batch": args.batch, "batches": args.batches, "passes": args.passes,
                      "load_average": [round(load0, 2), round(load1, 2)], "cpus": os.cpu_count(),
                      **{f"median_{k}": round(v, 1) for k, v in med.items()},
                      **{f"median_cpu_ms_{k}": round(v, 2) for k, v in med_cpu.items()}}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
