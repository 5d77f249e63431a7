"""The networks' convolutions, forward and both gradients: XLA's against oneDNN's custom calls (raumvo_jax.nets.onednn).

For each convolution shape of the 640x192 training step (ResNet18 encoders at batch 8 = the
pose network's 2B pairs, the depth decoder at batch 4), times the forward convolution by XLA
(``lax.conv_general_dilated``) and by oneDNN (``conv_forward_onednn``), d/d kernel by XLA
(``jax.vjp``) and by oneDNN (``conv_weight_grad_onednn``), and d/d input by XLA (``jax.vjp``) and
by oneDNN (``conv_input_grad_onednn``; not for the stems, whose input is the images), all jitted, alternating A B A B
for ``--rounds`` rounds of ``--reps`` calls; the table gives the median CPU time
(``process_time``), GFLOP/s (2 x multiply-adds / CPU time) and the ratios, and checks both
results against each other (the JSON line also has wall times). Prints a table and one JSON line.
Single-threaded as the training benchmark: pin to one core (``taskset -c N``) and set
``OMP_NUM_THREADS=1`` (oneDNN's OpenMP threads) and
``XLA_FLAGS=--xla_cpu_multi_thread_eigen=false``.

    OMP_NUM_THREADS=1 XLA_FLAGS=--xla_cpu_multi_thread_eigen=false taskset -c 1 \
        python benchmarks/bench_conv_onednn.py --rounds 3
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys

sys.path.insert(0, os.fspath(pathlib.Path(__file__).resolve().parents[1]))

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from _timing import median_times  # noqa: E402
from raumvo_jax.nets.onednn import conv_forward_onednn, conv_input_grad_onednn, conv_weight_grad_onednn  # noqa: E402



def _layers():
    """(name, uses per step, batch, H, W, Ci, Co, kernel, stride, padding) of every convolution of
    the phase-1 step at 640x192, batch 4: depth net on one frame (batch 4), pose net on the 2B
    frame pairs (batch 8). H, W are the convolution's input; the decoder's reflection padding is
    already in them (its convolutions are VALID)."""
    rows = []
    for net, batch, stem_channels in (("depth", 4, 3), ("pose", 8, 6)):
        rows.append((f"{net} stem 7x7/2 {stem_channels}->64", 1, batch, 192, 640, stem_channels, 64, 7, 2, 3))
        rows.append((f"{net} layer1 3x3 64", 4, batch, 48, 160, 64, 64, 3, 1, 1))
        size = (48, 160)
        for stage, (cin, cout) in enumerate(((64, 128), (128, 256), (256, 512)), 2):
            rows.append((f"{net} layer{stage}_0 3x3/2 {cin}->{cout}", 1, batch, *size, cin, cout, 3, 2, 1))
            rows.append((f"{net} layer{stage}_0 shortcut 1x1/2", 1, batch, *size, cin, cout, 1, 2, 0))
            size = (size[0] // 2, size[1] // 2)
            rows.append((f"{net} layer{stage} 3x3 {cout}", 3, batch, *size, cout, cout, 3, 1, 1))
    for name, (h, w), cin, cout in (("4_0", (6, 20), 512, 256), ("4_1", (12, 40), 512, 256), ("3_0", (12, 40), 256, 128),
                                    ("3_1", (24, 80), 256, 128), ("2_0", (24, 80), 128, 64), ("2_1", (48, 160), 128, 64),
                                    ("1_0", (48, 160), 64, 32), ("1_1", (96, 320), 96, 32), ("0_0", (96, 320), 32, 16),
                                    ("0_1", (192, 640), 16, 16), ("disp", (192, 640), 16, 1)):
        rows.append((f"depth decoder {name} 3x3 {cin}->{cout}", 1, 4, h + 2, w + 2, cin, cout, 3, 1, 0))
    rows.append(("pose decoder squeeze 1x1 512->256", 1, 8, 6, 20, 512, 256, 1, 1, 0))
    rows.append(("pose decoder 3x3 256", 2, 8, 6, 20, 256, 256, 3, 1, 1))
    rows.append(("pose decoder 1x1 256->6", 1, 8, 6, 20, 256, 6, 1, 1, 0))
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    for name, uses, b, h, w, ci, co, k, s, p in _layers():
        x = jnp.asarray(rng.standard_normal((b, h, w, ci)), jnp.float32)
        kernel = jnp.asarray(rng.standard_normal((k, k, ci, co)) / np.sqrt(k * k * ci), jnp.float32)
        padding = ((p, p), (p, p))

        def conv(x, kernel):
            return lax.conv_general_dilated(x, kernel, (s, s), padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))

        out_shape = jax.eval_shape(conv, x, kernel).shape
        dy = jnp.asarray(rng.standard_normal(out_shape), jnp.float32)
        fns = {
            "fwd_xla": (jax.jit(conv), (x, kernel)),
            "fwd_onednn": (jax.jit(lambda x, kk: conv_forward_onednn(x, kk, (s, s), padding)), (x, kernel)),
            "dw_xla": (jax.jit(lambda x, dy: jax.vjp(lambda kk: conv(x, kk), kernel)[1](dy)[0]), (x, dy)),
            "dw_onednn": (jax.jit(lambda x, dy: conv_weight_grad_onednn(x, dy, (k, k), (s, s), padding)), (x, dy)),
        }
        if "stem" not in name:  # the images need no gradient
            fns["dx_xla"] = (jax.jit(lambda kk, dy: jax.vjp(lambda xx: conv(xx, kk), x)[1](dy)[0]), (kernel, dy))
            fns["dx_onednn"] = (jax.jit(lambda kk, dy: conv_input_grad_onednn(dy, kk, x.shape, (s, s), padding)),
                                (kernel, dy))
        parts = [part for part in ("fwd", "dw", "dx") if f"{part}_xla" in fns]
        values = {n: np.asarray(f(*a)) for n, (f, a) in fns.items()}  # compiles all four
        rel_diff = {part: float(np.abs(values[f"{part}_xla"] - values[f"{part}_onednn"]).max()
                                / np.abs(values[f"{part}_xla"]).max()) for part in parts}
        gflop = 2.0 * b * out_shape[1] * out_shape[2] * k * k * ci * co / 1e9
        times = {n: [] for n in fns}
        for _ in range(args.rounds):
            for n, (f, a) in fns.items():
                times[n].append(median_times(f, a, args.reps, warmup=False))  # compiled above
        row = {"layer": name, "uses_per_step": uses, "gflop": gflop, "max_rel_diff": rel_diff,
               "rounds": {n: [list(t) for t in ts] for n, ts in times.items()}}
        for n, ts in times.items():
            row[f"{n}_cpu_s"] = statistics.median(t[0] for t in ts)
            row[f"{n}_wall_s"] = statistics.median(t[1] for t in ts)
        rows.append(row)
        cells = []
        for part in parts:
            xla_s, onednn_s = row[f"{part}_xla_cpu_s"], row[f"{part}_onednn_cpu_s"]
            cells.append(f"{part} xla {xla_s:.3f} s ({gflop / xla_s:5.1f}/s) onednn {onednn_s:.3f} s "
                         f"({gflop / onednn_s:5.1f}/s) x{xla_s / onednn_s:.2f}")
        diffs = " ".join(f"{part} {d:.1e}" for part, d in rel_diff.items())
        print(f"{name:<36} x{uses} {gflop:6.2f} GFLOP  {'  '.join(cells)}  max rel diff {diffs}", flush=True)
    sums = {n: sum(r["uses_per_step"] * r.get(f"{n}_cpu_s", 0.0) for r in rows)
            for n in ("fwd_xla", "fwd_onednn", "dw_xla", "dw_onednn", "dx_xla", "dx_onednn")}
    print(f"per training step (each row times its uses), CPU s: forward xla {sums['fwd_xla']:.3f}, onednn "
          f"{sums['fwd_onednn']:.3f} (x{sums['fwd_xla'] / sums['fwd_onednn']:.2f}); kernel gradient xla "
          f"{sums['dw_xla']:.3f}, onednn {sums['dw_onednn']:.3f} (x{sums['dw_xla'] / sums['dw_onednn']:.2f}); input "
          f"gradient xla {sums['dx_xla']:.3f}, onednn {sums['dx_onednn']:.3f} (x{sums['dx_xla'] / sums['dx_onednn']:.2f}); "
          f"load average {os.getloadavg()[0]:.1f}, affinity {sorted(os.sched_getaffinity(0))}, "
          f"OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}")
    print(json.dumps({"benchmark": "conv_onednn", "layers": rows, "sums_cpu_s": sums, "loadavg_1min": os.getloadavg()[0],
                      "affinity": sorted(os.sched_getaffinity(0)), "omp_num_threads": os.environ.get("OMP_NUM_THREADS"),
                      "xla_flags": os.environ.get("XLA_FLAGS", "")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
