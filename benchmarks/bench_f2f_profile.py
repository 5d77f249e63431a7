"""Where F2F's time goes at batch 256, N = 200, float32 (start 5 deg off, 1 px noise).

Rows: building A alone, the solve capped at 1 and 5 LM steps (set-up + steps),
and the default solve (max_steps=50), each as wall and CPU (process_time)
microseconds per pair, median of --repeats warmed calls; then the default
solve at batch 1 (per pair, median over --single pairs). A vmapped while loop
runs every pair for the batch's largest step count, which the last row prints.
Ends with one JSON line.

    PYTHONPATH=. python benchmarks/bench_f2f_profile.py [--batch 256] [--repeats 9] [--single 8]
"""

import argparse
import functools
import json

import jax
import jax.numpy as jnp
import numpy as np

from _timing import median_times
from raumvo_jax import f2f
from raumvo_jax.f2f.synthetic import make_two_view_scenes, perturb_rotation
from raumvo_jax.geometry import camera


def _time(fn, args, repeats, batch):
    """(wall, CPU) microseconds per pair, medians of ``repeats`` warmed calls."""
    cpu, wall = median_times(fn, args, repeats)
    return 1e6 * wall / batch, 1e6 * cpu / batch


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--single", type=int, default=8, help="pairs timed one by one (batch 1)")
    args = p.parse_args(argv)
    rng = np.random.default_rng(1)
    B = args.batch
    sc = make_two_view_scenes(B, 200, rng=rng, noise_px=1.0)
    fa = jnp.asarray(camera.bearings_from_pixels(sc.keypoints_a, sc.K), jnp.float32)
    fb = jnp.asarray(camera.bearings_from_pixels(sc.keypoints_b, sc.K), jnp.float32)
    R0 = jnp.asarray(perturb_rotation(sc.R_a_b, 5.0, rng), jnp.float32)
    w = jnp.ones((B, 200), jnp.float32)
    out = {}
    wall, cpu = _time(jax.jit(jax.vmap(f2f.epipolar_moment)), (fa, fb, w), args.repeats, B)
    out["A"] = dict(wall_us=wall, cpu_us=cpu)
    print(f"{'A construction':40s} wall {wall:8.1f} us/pair  cpu {cpu:8.1f} us/pair")
    for max_steps in (1, 5, 50):
        fn = jax.jit(functools.partial(f2f.solve_f2f, adjoint="stop", max_steps=max_steps))
        steps = np.asarray(fn(fa, fb, R0).num_steps)
        wall, cpu = _time(fn, (fa, fb, R0), args.repeats, B)
        name = f"solve max_steps={max_steps} (steps median {np.median(steps):.0f}, max {steps.max()})"
        out[f"max_steps_{max_steps}"] = dict(wall_us=wall, cpu_us=cpu, steps_median=float(np.median(steps)), steps_max=int(steps.max()))
        print(f"{name:40s} wall {wall:8.1f} us/pair  cpu {cpu:8.1f} us/pair")
    print(f"{'steps of the default solve':40s} p50 {np.percentile(steps, 50):.0f} p90 {np.percentile(steps, 90):.0f} p99 {np.percentile(steps, 99):.0f} max {steps.max()}")
    # Batch 1: the same solve pair by pair (first --single pairs), per-call time.
    fn = jax.jit(functools.partial(f2f.solve_f2f, adjoint="stop"))
    walls, cpus = [], []
    for i in range(args.single):
        wall, cpu = _time(fn, (fa[i : i + 1], fb[i : i + 1], R0[i : i + 1]), args.repeats, 1)
        walls.append(wall)
        cpus.append(cpu)
    out["batch1"] = dict(wall_us=float(np.median(walls)), cpu_us=float(np.median(cpus)), pairs=args.single)
    print(f"{'solve batch 1 (median over pairs)':40s} wall {np.median(walls):8.1f} us/pair  cpu {np.median(cpus):8.1f} us/pair")
    print(json.dumps(dict(batch=B, n=200, dtype="float32", **out)))


if __name__ == "__main__":
    main()
