"""Kernel gradients of the networks' convolutions: XLA's against oneDNN's custom call (raumvo_jax.nets.conv).

For each convolution shape of the 640x192 training step (ResNet18 encoders at batch 8 = the
pose network's 2B pairs, the depth decoder at batch 4), times d/d kernel by XLA (``jax.vjp`` of
``lax.conv_general_dilated``) and by oneDNN (``conv_weight_grad_onednn``), both jitted,
alternating A B A B for ``--rounds`` rounds of ``--reps`` calls; the table gives the median
CPU time (``process_time``) and wall time, GFLOP/s (2 x multiply-adds / CPU time) and the
ratio, and checks both results against each other. Prints a table and one JSON line.
Single-threaded as the training benchmark: pin to one core (``taskset -c N``) and set
``OMP_NUM_THREADS=1`` (oneDNN's OpenMP threads) and
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false``.

    OMP_NUM_THREADS=1 taskset -c 1 python benchmarks/bench_conv_weight_grad.py --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys
import time

sys.path.insert(0, os.fspath(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from raumvo_jax.nets.conv import conv_weight_grad_onednn  # noqa: E402

# name, batch, H, W (of the convolution's input, padding included for the decoder's VALID convs),
# Ci, Co, kernel, stride, padding
LAYERS = [
    ("stem 7x7/2 6->64", 8, 192, 640, 6, 64, 7, 2, 3),
    ("layer1 3x3 64", 8, 48, 160, 64, 64, 3, 1, 1),
    ("layer2 3x3/2 64->128", 8, 48, 160, 64, 128, 3, 2, 1),
    ("layer2 3x3 128", 8, 24, 80, 128, 128, 3, 1, 1),
    ("layer3 3x3 256", 8, 12, 40, 256, 256, 3, 1, 1),
    ("layer4 3x3 512", 8, 6, 20, 512, 512, 3, 1, 1),
    ("shortcut 1x1/2 64->128", 8, 48, 160, 64, 128, 1, 2, 0),
    ("decoder 3x3 32->16", 4, 194, 642, 32, 16, 3, 1, 0),
    ("decoder 3x3 16->16", 4, 194, 642, 16, 16, 3, 1, 0),
    ("decoder 3x3 96->32", 4, 98, 322, 96, 32, 3, 1, 0),
    ("decoder 3x3 16->1", 4, 194, 642, 16, 1, 3, 1, 0),
]


def _time(fn, args, reps):
    cpu, wall = [], []
    for _ in range(reps):
        c, w = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(cpu), statistics.median(wall)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for name, b, h, w, ci, co, k, s, p in LAYERS:
        x = jnp.asarray(rng.standard_normal((b, h, w, ci)), jnp.float32)
        kernel = jnp.asarray(rng.standard_normal((k, k, ci, co)) / np.sqrt(k * k * ci), jnp.float32)
        padding = ((p, p), (p, p))

        def conv(x, kernel):
            return lax.conv_general_dilated(x, kernel, (s, s), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))

        out_shape = jax.eval_shape(conv, x, kernel).shape
        dy = jnp.asarray(rng.standard_normal(out_shape), jnp.float32)
        xla = jax.jit(lambda x, dy: jax.vjp(lambda kk: conv(x, kk), kernel)[1](dy)[0])
        onednn = jax.jit(lambda x, dy: conv_weight_grad_onednn(x, dy, (k, k), (s, s), padding))
        a, o = np.asarray(xla(x, dy)), np.asarray(onednn(x, dy))  # compiles both
        rel_diff = float(np.abs(a - o).max() / np.abs(a).max())
        gflop = 2.0 * b * out_shape[1] * out_shape[2] * k * k * ci * co / 1e9
        times = {"xla": [], "onednn": []}
        for _ in range(args.rounds):
            times["xla"].append(_time(xla, (x, dy), args.reps))
            times["onednn"].append(_time(onednn, (x, dy), args.reps))
        med = {v: (statistics.median(t[0] for t in ts), statistics.median(t[1] for t in ts)) for v, ts in times.items()}
        rows.append({"layer": name, "gflop": gflop, "xla_cpu_s": med["xla"][0], "xla_wall_s": med["xla"][1],
                     "onednn_cpu_s": med["onednn"][0], "onednn_wall_s": med["onednn"][1],
                     "speedup_cpu": med["xla"][0] / med["onednn"][0], "max_rel_diff": rel_diff,
                     "rounds": {v: [list(t) for t in ts] for v, ts in times.items()}})
        r = rows[-1]
        print(f"{name:<24} {gflop:6.2f} GFLOP  xla {r['xla_cpu_s']:.3f} s ({gflop / r['xla_cpu_s']:5.1f}/s, "
              f"wall {r['xla_wall_s']:.3f})  onednn {r['onednn_cpu_s']:.3f} s ({gflop / r['onednn_cpu_s']:5.1f}/s, "
              f"wall {r['onednn_wall_s']:.3f})  x{r['speedup_cpu']:.2f}  max rel diff {rel_diff:.1e}", flush=True)
    total_xla = sum(r["xla_cpu_s"] for r in rows)
    total_onednn = sum(r["onednn_cpu_s"] for r in rows)
    print(f"sum over the table: xla {total_xla:.3f} s, onednn {total_onednn:.3f} s CPU (x{total_xla / total_onednn:.2f}); "
          f"load average {os.getloadavg()[0]:.1f}, affinity {sorted(os.sched_getaffinity(0))}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print(json.dumps({"benchmark": "conv_weight_grad", "layers": rows, "loadavg_1min": os.getloadavg()[0],
                      "affinity": sorted(os.sched_getaffinity(0)), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                      "xla_flags": os.environ.get("XLA_FLAGS", "")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
