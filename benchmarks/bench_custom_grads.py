"""Forward + backward of the two hand-written derivatives of the training step against plain autodiff.

- stem max-pool (3x3, stride 2, padding 1) after a ReLU at (8, 96, 320, 64), the pose net's
  stem output at 640x192: ``flax.linen.max_pool`` (reduce_window), a chain of nine
  ``jnp.maximum`` of strided views (the project's formulation before session 4), and
  :func:`raumvo_jax.nets.resnet.max_pool_3x3_stride2` (``custom_jvp`` on parity planes);
- SSIM dissimilarity at (4, 192, 640, 3), gradient with respect to the first image:
  Monodepth2's formula by plain autodiff on NHWC (the formulation before session 4) and
  :func:`raumvo_jax.losses.ssim_dissimilarity` (``custom_vjp``, channels-first inside).

Each is a jitted ``vjp`` with a fixed cotangent; variants alternate A B A B for ``--rounds``
rounds of ``--reps`` calls; the table gives the median CPU time. Values are checked against
each other (max |difference|). Pin to one core and run single-threaded as the other benchmarks:

    XLA_FLAGS=--xla_cpu_multi_thread_eigen=false taskset -c 0 python benchmarks/bench_custom_grads.py
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import sys

sys.path.insert(0, os.fspath(pathlib.Path(__file__).resolve().parents[1]))

import flax.linen as nn  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
from jax import lax  # noqa: E402

from _timing import median_times  # noqa: E402
from raumvo_jax.losses import ssim_dissimilarity  # noqa: E402
from raumvo_jax.nets.resnet import max_pool_3x3_stride2  # noqa: E402


def _max_chain(x):
    """The baseline: the maximum of the nine strided views of the -inf padded input."""
    b, h, w, c = x.shape
    padded = jnp.pad(x, ((0, 0), (1, 1), (1, 1), (0, 0)), constant_values=-jnp.inf)
    ho, wo = (h - 1) // 2 + 1, (w - 1) // 2 + 1
    views = [lax.slice(padded, (0, i, j, 0), (b, i + 2 * ho - 1, j + 2 * wo - 1, c), (1, 2, 2, 1))
             for i in range(3) for j in range(3)]
    out = views[0]
    for view in views[1:]:
        out = jnp.maximum(out, view)
    return out


def _ssim_autodiff(x, y):
    """The baseline: Monodepth2's SSIM dissimilarity as plain jnp on NHWC (autodiff backward)."""
    pad = ((0, 0), (1, 1), (1, 1), (0, 0))
    xp, yp = jnp.pad(x, pad, mode="reflect"), jnp.pad(y, pad, mode="reflect")

    def mean3x3(a):
        rows = a[:, :-2] + a[:, 1:-1] + a[:, 2:]
        return (rows[:, :, :-2] + rows[:, :, 1:-1] + rows[:, :, 2:]) / 9.0

    mu_x, mu_y = mean3x3(xp), mean3x3(yp)
    sigma_x, sigma_y = mean3x3(xp * xp) - mu_x**2, mean3x3(yp * yp) - mu_y**2
    sigma_xy = mean3x3(xp * yp) - mu_x * mu_y
    ssim = ((2 * mu_x * mu_y + 1e-4) * (2 * sigma_xy + 9e-4)) / ((mu_x**2 + mu_y**2 + 1e-4) * (sigma_x + sigma_y + 9e-4))
    return jnp.clip((1 - ssim) / 2, 0.0, 1.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--reps", type=int, default=5)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.standard_normal((8, 96, 320, 64)), jnp.float32)
    g_pool = jnp.asarray(rng.standard_normal((8, 48, 160, 64)), jnp.float32)
    a, b = (jnp.asarray(rng.uniform(size=(4, 192, 640, 3)), jnp.float32) for _ in range(2))
    g_ssim = jnp.asarray(rng.standard_normal(a.shape), jnp.float32)

    def pool_grad(pool):
        return jax.jit(lambda x, g: jax.vjp(lambda z: pool(jax.nn.relu(z)), x)[1](g)[0])

    def ssim_grad(fn):
        return jax.jit(lambda a, b, g: jax.vjp(lambda z: fn(z, b), a)[1](g)[0])

    groups = {
        "max_pool": ({"reduce_window": pool_grad(lambda z: nn.max_pool(z, (3, 3), (2, 2), ((1, 1), (1, 1)))),
                      "max_chain": pool_grad(_max_chain), "raumvo": pool_grad(max_pool_3x3_stride2)}, (x, g_pool)),
        "ssim": ({"autodiff": ssim_grad(_ssim_autodiff), "raumvo": ssim_grad(ssim_dissimilarity)}, (a, b, g_ssim)),
    }
    result = {}
    for name, (fns, fn_args) in groups.items():
        values = {v: np.asarray(f(*fn_args)) for v, f in fns.items()}  # compiles each
        base = next(iter(values.values()))
        diffs = {v: float(np.abs(val - base).max()) for v, val in values.items()}
        times = {v: [] for v in fns}
        for _ in range(args.rounds):
            for v, f in fns.items():
                times[v].append(median_times(f, fn_args, args.reps, warmup=False)[0])
        cpu = {v: statistics.median(t) for v, t in times.items()}
        ref = cpu[next(iter(cpu))]
        for v, t in cpu.items():
            print(f"{name:9s} {v:14s} fwd+bwd {t:.4f} s CPU  x{ref / t:5.2f}  max |diff| to the first {diffs[v]:.1e}")
        result[name] = {"cpu_s": cpu, "rounds_cpu_s": times, "max_abs_diff": diffs}
    print(json.dumps({"benchmark": "custom_grads", **result, "loadavg_1min": os.getloadavg()[0],
                      "affinity": sorted(os.sched_getaffinity(0)), "xla_flags": os.environ.get("XLA_FLAGS", "")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
