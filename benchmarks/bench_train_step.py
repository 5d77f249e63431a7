"""Seconds per training step at 640x192, batch 4, triplets, one scale, both networks, all losses.

Prints a table and one JSON line. Each variant runs in its own process (XLA flags are read at
start-up); variants are interleaved A B A B ... for ``--rounds`` rounds and the median over
rounds of each variant's median step time is reported (the machine may be shared: say so).

Variants (``--variants``, comma separated):
  f32          float32 compute, phase 1 (Monodepth2's step: depth on frame t, photometric + smoothness)
  bf16         bfloat16 convolutions (float32 parameters, float32 accumulation in the losses)
  phase2       float32, phase 2: depth on all 3 frames, consistency, rotation loss with F2F (if available)
  f32+FLAGS    float32 with XLA_FLAGS=FLAGS (e.g. 'f32+--xla_cpu_use_onednn=true')
Reference (same machine, 2 threads, recorded in ../shared/bench/monodepth2/README.md):
Monodepth2 PyTorch CPU 2.9-3.1 s/step, 1.3-1.4 images/s (images = triplets per second).

    python benchmarks/bench_train_step.py --variants f32,bf16 --rounds 2 --steps 3
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import statistics
import subprocess
import sys

REPO = pathlib.Path(__file__).resolve().parents[1]

_CHILD = r'''
import json, os, sys, time
sys.path.insert(0, {repo!r})
import jax, numpy as np
from raumvo_jax.train.config import load_config, apply_overrides
from raumvo_jax.train.state import create_train_state
from raumvo_jax.train.step import make_train_step
sys.path.insert(0, os.path.join({repo!r}, "tests"))
from test_train_step import random_batch
config = apply_overrides(load_config(os.path.join({repo!r}, "experiments/configs/paper.py")), {overrides!r})
phase = {phase}
if phase == 2:
    try:
        import raumvo_jax.f2f  # noqa: F401
    except ImportError:
        config = apply_overrides(config, ["loss.rotation=0.0"])
batch = random_batch(config, batch_size={batch})
state = create_train_state(jax.random.key(0), config)
step = make_train_step(config, phase)
t0 = time.perf_counter()
state, m = step(state, batch); jax.block_until_ready(m)
compile_s = time.perf_counter() - t0
times = []
for _ in range({steps}):
    t0 = time.perf_counter()
    state, m = step(state, batch); jax.block_until_ready(m)
    times.append(time.perf_counter() - t0)
print(json.dumps({{"compile_s": compile_s, "times": times, "loss": float(m["loss"]),
                  "rotation": "rotation" in m}}))
'''


def run_variant(name: str, steps: int, batch: int) -> dict:
    env = dict(os.environ)
    overrides = ["data.image_size=[640, 192]"]
    phase = 1
    base, _, flags = name.partition("+")
    if base == "bf16":
        overrides.append("model.dtype=bfloat16")
    elif base == "phase2":
        phase = 2
    elif base != "f32":
        raise SystemExit(f"unknown variant {name!r}")
    if flags:
        env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + flags).strip()
    code = _CHILD.format(repo=os.fspath(REPO), overrides=overrides, phase=phase, batch=batch, steps=steps)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
    if out.returncode:
        raise SystemExit(f"variant {name} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default="f32,bf16")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    variants = [v for v in args.variants.split(",") if v]
    results = {v: [] for v in variants}
    compile_s = {v: [] for v in variants}
    for r in range(args.rounds):
        for v in variants:
            out = run_variant(v, args.steps, args.batch)
            results[v].append(statistics.median(out["times"]))
            compile_s[v].append(out["compile_s"])
            print(f"round {r} {v}: {results[v][-1]:.2f} s/step (steps {[round(t, 2) for t in out['times']]}, "
                  f"compile {out['compile_s']:.0f} s, loss {out['loss']:.4f})", flush=True)
    load = os.getloadavg()
    print(f"\n{'variant':<40} {'s/step':>8} {'images/s':>9} {'compile s':>10}")
    summary = {}
    for v in variants:
        s = statistics.median(results[v])
        summary[v] = {"s_per_step": s, "images_per_s": args.batch / s, "rounds": results[v],
                      "compile_s": statistics.median(compile_s[v])}
        print(f"{v:<40} {s:>8.2f} {args.batch / s:>9.2f} {summary[v]['compile_s']:>10.0f}")
    print(f"(Monodepth2 PyTorch CPU reference: 2.9-3.1 s/step, 1.3-1.4 images/s; load average now "
          f"{load[0]:.1f} on {os.cpu_count()} cores)")
    print(json.dumps({"benchmark": "train_step_640x192_b4", "batch": args.batch, "variants": summary,
                      "loadavg_1min": load[0], "cpu_count": os.cpu_count()}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
