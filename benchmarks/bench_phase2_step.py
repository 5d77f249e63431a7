"""The phase-2 training step against the phase-1 step, and the phase-2 step split into its parts.

Builds the training steps of one config (default: the demo's, ``cpu_small`` at 192x64 with the
demo's pose and depth overrides; ``--size 640x192`` for the paper's size) in one process,
compiles them all, then times them interleaved A B C A B C ... for ``--rounds`` rounds
(``--steps`` steps each pass, median per pass, median over rounds). The variants:

  phase1         Simple-Mono-VO's step (depth on frame t, photometric + smoothness)
  phase2         RAUM-VO's step (depth on all three frames, consistency, F2F rotation loss)
  p2_no_f2f      phase 2 with ``loss.rotation=0`` (no F2F solve)
  p2_no_cons     phase 2 with ``loss.consistency=0`` (depth on frame t only, F2F kept)
  depth1, depth3 the depth network's forward and backward (train mode) on B and on 3B frames
  f2f            F2F's solve on the batch's 2B pairs alone (``solve_matches``, the config's f2f
                 section), started from the pose network's rotation

The split of the phase-2 step printed at the end (medians, CPU seconds):
  three-frame depth = depth3 - depth1;  F2F (solve and adjoint) = phase2 - p2_no_f2f;
  consistency and the rest = p2_no_f2f - phase1 - three-frame depth (the rest of the phase-2
  step is phase 1's: the pose network, the photometric and smoothness terms, the update).

The batch: smooth random images (a shifted texture, as the unit tests' batches) and, for F2F,
pixel matches of a synthetic car-like motion (``raumvo_jax.f2f.synthetic``, 0.5 px noise), so
that the LM solve takes the number of steps it takes on real pairs, not on random points.
CPU time (``process_time``) is the figure to compare on a shared machine; wall time is printed
too. ``--conv`` picks ``model.conv_backend`` (default: the config's, what a user gets).

    python benchmarks/bench_phase2_step.py --size 192x64 --rounds 5 --steps 3
    python benchmarks/bench_phase2_step.py --size 640x192 --conv onednn --rounds 3 --steps 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time

import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax import configs
from raumvo_jax.f2f import solve_matches
from raumvo_jax.f2f.synthetic import make_two_view_scenes
from raumvo_jax.geometry import so3
from raumvo_jax.train.state import create_train_state, make_models
from raumvo_jax.train.step import make_train_step

# The demo's training overrides (raumvo_jax.demo.DEMO["train_overrides"]; a benchmark may not
# import the application layer): Monodepth2's pose scaling and depth range for a short run.
DEMO_OVERRIDES = ["model.pose_zero_init=False", "model.pose_translation_scale=0.01",
                  "model.pose_rotation_scale=0.01", "model.min_depth=0.1", "model.max_depth=100.0"]
VARIANTS = ("phase1", "phase2", "p2_no_f2f", "p2_no_cons", "depth1", "depth3", "f2f")


def make_batch(config, batch_size: int, seed: int = 0) -> dict:
    """A training batch (docs/INTERFACES.md) of the config's size: images and F2F matches."""
    width, height = config.data.image_size
    n = config.data.max_matches
    rs = np.random.RandomState(seed)
    base = rs.rand(batch_size, 1, height // 4, width // 4, 3).astype(np.float32)
    base = np.repeat(np.repeat(base, 4, axis=2), 4, axis=3)
    images = np.clip(np.concatenate([np.roll(base, s, axis=3) for s in (-1, 0, 1)], axis=1)
                     + 0.02 * rs.rand(batch_size, 3, height, width, 3).astype(np.float32), 0, 1)
    focal = 0.6 * width
    scenes = make_two_view_scenes(2 * batch_size, n, rng=np.random.default_rng(seed), width=width, height=height,
                                  focal=focal, motion="car", max_angle_deg=3.0, noise_px=0.5)
    K = scenes.K[:batch_size].astype(np.float32)
    shape = (batch_size, 2, n, 2)
    return {"images": images, "images_aug": images, "K": K,
            "keypoints_a": scenes.keypoints_a.reshape(shape).astype(np.float32),
            "keypoints_b": scenes.keypoints_b.reshape(shape).astype(np.float32),
            "match_weights": np.ones((batch_size, 2, n), np.float32)}


def _step_fn(config, phase, overrides=()):
    config = configs.apply_overrides(config, list(overrides)) if overrides else config
    step = make_train_step(config.model, config.loss, config.f2f, phase)
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    box = [state]

    def run(batch):
        box[0], metrics = step(box[0], batch)  # the step donates its state: carry it on
        return metrics

    return run


def _depth_fn(config, frames: int):
    depth_net, _ = make_models(config.model)
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    params, stats = state.params["depth"], state.batch_stats["depth"]

    @jax.jit
    def fwd_bwd(p, x):
        def f(p_):
            disp, _ = depth_net.apply({"params": p_, "batch_stats": stats}, x, train=True, mutable=["batch_stats"])
            return jnp.mean(disp)
        return jax.value_and_grad(f)(p)

    def run(batch):
        aug = batch["images_aug"]
        b, _, h, w, c = aug.shape
        return fwd_bwd(params, aug.reshape(b * 3, h, w, c) if frames == 3 else aug[:, 1])

    return run


def _f2f_fn(config):
    f2f = config.f2f

    @jax.jit
    def solve(batch):
        b, pairs, n, _ = batch["keypoints_a"].shape
        start = so3.exp(jnp.full((b * pairs, 3), 1e-3, jnp.float32))
        result = solve_matches(batch["keypoints_a"].reshape(b * pairs, n, 2),
                               batch["keypoints_b"].reshape(b * pairs, n, 2),
                               batch["match_weights"].reshape(b * pairs, n), jnp.repeat(batch["K"], pairs, axis=0),
                               start, adjoint=f2f.adjoint, max_steps=f2f.max_steps, min_matches=f2f.min_matches,
                               robust=f2f.robust)
        return result.log_rotation, result.num_steps

    return solve


def build(config, names):
    makers = {
        "phase1": lambda: _step_fn(config, 1),
        "phase2": lambda: _step_fn(config, 2),
        "p2_no_f2f": lambda: _step_fn(config, 2, ["loss.rotation=0.0"]),
        "p2_no_cons": lambda: _step_fn(config, 2, ["loss.consistency=0.0"]),
        "depth1": lambda: _depth_fn(config, 1),
        "depth3": lambda: _depth_fn(config, 3),
        "f2f": lambda: _f2f_fn(config),
    }
    return {name: makers[name]() for name in names}


def _timed(fn, batch, steps):
    cpu, wall = [], []
    for _ in range(steps):
        c, w = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(batch))
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(cpu), statistics.median(wall)


def split(cpu: dict) -> dict:
    """The parts of the phase-2 step (seconds) from the variants' median CPU seconds."""
    out = {}
    if {"depth1", "depth3"} <= cpu.keys():
        out["three_frame_depth"] = cpu["depth3"] - cpu["depth1"]
    if {"phase2", "p2_no_f2f"} <= cpu.keys():
        out["f2f_solve_and_adjoint"] = cpu["phase2"] - cpu["p2_no_f2f"]
    if {"p2_no_f2f", "phase1"} <= cpu.keys() and "three_frame_depth" in out:
        out["consistency_and_rest"] = cpu["p2_no_f2f"] - cpu["phase1"] - out["three_frame_depth"]
    if {"phase2", "phase1"} <= cpu.keys():
        out["phase2_minus_phase1"] = cpu["phase2"] - cpu["phase1"]
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="cpu_small")
    parser.add_argument("--size", default="192x64", help="WxH of the network input")
    parser.add_argument("--batch", type=int, default=4)
    parser.add_argument("--conv", default=None, help="model.conv_backend (default: the config's)")
    parser.add_argument("--overrides", default=";".join(DEMO_OVERRIDES),
                        help="';'-separated config overrides (default: the demo's)")
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--steps", type=int, default=3)
    parser.add_argument("--cache-dir", default=os.environ.get("JAX_COMPILATION_CACHE_DIR")
                        or os.path.join(tempfile.gettempdir(), "raumvo_jax_bench_cache"))
    parser.add_argument("--json-out", help="append the summary as one JSON line to this file")
    args = parser.parse_args()
    jax.config.update("jax_compilation_cache_dir", args.cache_dir)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
    width, height = (int(v) for v in args.size.lower().split("x"))
    overrides = [kv for kv in args.overrides.split(";") if kv] + [f"data.image_size=[{width}, {height}]"]
    if args.conv:
        overrides.append(f"model.conv_backend={args.conv}")
    config = configs.load(args.config, overrides)
    names = [v for v in args.variants.split(",") if v]
    batch = {k: jnp.asarray(v) for k, v in make_batch(config, args.batch).items()}
    fns = build(config, names)
    compile_s = {}
    for name, fn in fns.items():
        w = time.perf_counter()
        jax.block_until_ready(fn(batch))
        compile_s[name] = time.perf_counter() - w
        print(f"compiled {name} in {compile_s[name]:.1f} s", flush=True)
    if "f2f" in fns:
        print(f"F2F LM steps per pair: {np.asarray(fns['f2f'](batch)[1]).tolist()}")
    rounds = {name: {"cpu": [], "wall": []} for name in names}
    for r in range(args.rounds):
        for name, fn in fns.items():
            cpu, wall = _timed(fn, batch, args.steps)
            rounds[name]["cpu"].append(cpu)
            rounds[name]["wall"].append(wall)
        print(f"round {r}: " + ", ".join(f"{n} {rounds[n]['cpu'][-1]:.3f}" for n in names)
              + f" (cpu s; load {os.getloadavg()[0]:.1f})", flush=True)
    cpu = {n: statistics.median(rounds[n]["cpu"]) for n in names}
    wall = {n: statistics.median(rounds[n]["wall"]) for n in names}
    print(f"\n{'variant':<12} {'cpu s':>8} {'wall s':>8}")
    for n in names:
        print(f"{n:<12} {cpu[n]:>8.3f} {wall[n]:>8.3f}")
    parts = split(cpu)
    if parts:
        print("phase-2 step split (cpu s): " + ", ".join(f"{k} {v:.3f}" for k, v in parts.items()))
    ratio = {}
    if {"phase1", "phase2"} <= cpu.keys():
        ratio = {"cpu": cpu["phase2"] / cpu["phase1"], "wall": wall["phase2"] / wall["phase1"]}
        print(f"phase2 / phase1: {ratio['cpu']:.3f} (cpu), {ratio['wall']:.3f} (wall)")
    summary = {"benchmark": "phase2_step", "config": args.config, "size": [width, height], "batch": args.batch,
               "conv_backend": config.model.conv_backend, "overrides": overrides, "cpu_s": cpu, "wall_s": wall,
               "rounds": rounds, "compile_s": compile_s, "split_cpu_s": parts, "ratio": ratio,
               "loadavg_1min": os.getloadavg()[0], "cpu_count": os.cpu_count()}
    print(json.dumps(summary))
    if args.json_out:
        with open(args.json_out, "a") as f:
            f.write(json.dumps(summary) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
