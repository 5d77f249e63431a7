"""Odometry speed at 640x192: frames per second of ``pose_net`` and ``raumvo``.

The paper says F2F adds "minimal overhead" to the pose network; the target here is a number:
F2F adds at most 10 % to the pose network's time per frame. Measured on frames held in
memory (no disk reads), after a warm-up pass that compiles everything, in alternating passes
(pose_net, raumvo with cached matches, raumvo with matching included) so that a change of
machine load hits all three alike; the median over passes is reported.

    python benchmarks/bench_odometry.py                      # fresh weights (speed does not depend on them)
    python benchmarks/bench_odometry.py --checkpoint CKPT    # a trained checkpoint

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys

import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from raumvo_jax import odometry  # noqa: E402


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default=None, help="checkpoint of `raumvo train` (default: fresh weights, paper config)")
    p.add_argument("--frames", type=int, default=33, help="frames per pass (pairs = frames - 1)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--max-matches", type=int, default=512)
    p.add_argument("--passes", type=int, default=5)
    p.add_argument("--size", type=int, nargs=2, default=(640, 192), metavar=("W", "H"))
    p.add_argument("--matcher", default="sift")
    p.add_argument("--out", default=str(REPO / "benchmarks" / "out" / "odometry"))
    return p.parse_args(argv)


def main(argv=None) -> dict:
    import jax

    from raumvo_jax import data
    from raumvo_jax.data import prepare_world
    from raumvo_jax.features import match_world

    args = parse_args(argv)
    size = tuple(args.size)
    out = pathlib.Path(args.out)
    world = out / f"world_{size[0]}x{size[1]}_{args.frames}"
    prepare_world(world, [], [9], args.frames, size, seed=0, progress=True)
    match_world(world, ["09"], size, args.matcher, progress=True)
    seq = data.open_kitti_sequence(str(world), "09")
    from raumvo_jax.features import default_cache_path, load_match_cache

    cache = load_match_cache(default_cache_path(world, "09"))
    model = _model(args.checkpoint, size)
    frames = [odometry.network_frame(seq.image(i), size) for i in range(seq.num_frames)]
    K = np.asarray(__import__("raumvo_jax.geometry", fromlist=["camera"]).camera.resize_intrinsics(
        seq.K, tuple(seq.image_size), size))
    u8 = [np.clip(np.rint(f * 255), 0, 255).astype(np.uint8) for f in frames]

    def run(kind):
        settings = odometry.OdometrySettings(mode="pose_net" if kind == "pose_net" else "raumvo",
                                             batch_size=args.batch_size, max_matches=args.max_matches)
        pair = None
        if kind == "raumvo_cached":
            pair = cache.pair
        elif kind == "raumvo_matching":
            pair = odometry.streaming_matcher(args.matcher, u8.__getitem__)  # each frame detected once
        return odometry.run_odometry("09", len(frames), frames.__getitem__, model.predict_pose, settings, K=K,
                                     pair_matches=pair, match_size=size if pair is not None else None)

    kinds = ("pose_net", "raumvo_cached", "raumvo_matching")
    for kind in kinds:  # warm-up: compiles every shape once
        run(kind)
    per_frame = {k: [] for k in kinds}
    stages = {k: [] for k in ("pose_net", "f2f", "matching")}
    for _ in range(args.passes):
        for kind in kinds:
            res = run(kind)
            pairs = res.diagnostics.num_pairs
            per_frame[kind].append(res.timings["total"] / pairs)
            stages["pose_net"].append(res.timings["pose_net"] / pairs)
            if kind != "pose_net":
                stages["f2f"].append(res.timings["f2f"] / pairs)
            if kind == "raumvo_matching":
                stages["matching"].append(res.timings["matching"] / pairs)
    med = {k: float(np.median(v)) for k, v in per_frame.items()}
    st = {k: float(np.median(v)) for k, v in stages.items()}
    overhead = 100.0 * st["f2f"] / st["pose_net"]
    print(f"odometry speed at {size[0]}x{size[1]}, batch {args.batch_size}, {args.frames - 1} pairs per pass, "
          f"median of {args.passes} alternating passes ({jax.devices()[0].platform}, {os.cpu_count()} CPUs)")
    print(f"{'what':<34} {'ms/frame':>9} {'frames/s':>9}")
    for label, key in (("pose_net", "pose_net"), ("raumvo, cached matches", "raumvo_cached"),
                       ("raumvo, matching included", "raumvo_matching")):
        print(f"{label:<34} {1e3 * med[key]:9.2f} {1.0 / med[key]:9.2f}")
    print(f"{'  stage: pose network':<34} {1e3 * st['pose_net']:9.2f}")
    print(f"{'  stage: F2F (batched)':<34} {1e3 * st['f2f']:9.2f}")
    print(f"{'  stage: matching (' + args.matcher + ')':<34} {1e3 * st['matching']:9.2f}")
    print(f"F2F adds {overhead:.1f} % to the pose network's time per frame (target <= 10 %): "
          f"{'met' if overhead <= 10 else 'NOT met'}")
    record = {"benchmark": "odometry_speed", "size": list(size), "batch_size": args.batch_size,
              "max_matches": args.max_matches, "pairs": args.frames - 1, "passes": args.passes,
              "fps_pose_net": 1.0 / med["pose_net"], "fps_raumvo_cached": 1.0 / med["raumvo_cached"],
              "fps_raumvo_matching": 1.0 / med["raumvo_matching"], "ms_pose_net": 1e3 * st["pose_net"],
              "ms_f2f": 1e3 * st["f2f"], "ms_matching": 1e3 * st["matching"], "f2f_overhead_pct": overhead,
              "target_pct": 10.0, "target_met": overhead <= 10.0, "platform": jax.devices()[0].platform,
              "device": str(jax.devices()[0].device_kind), "cpus": os.cpu_count(), "machine": platform.machine(),
              "checkpoint": args.checkpoint}
    print(json.dumps(record))
    return record


def _model(checkpoint, size):
    """``load_model(checkpoint)``, or fresh weights of the paper's networks at ``size``."""
    import jax

    from raumvo_jax import configs
    from raumvo_jax.train import create_train_state, model_from_state

    if checkpoint is not None:
        from raumvo_jax.train import load_model

        return load_model(checkpoint, "raumvo")
    config = configs.load("paper", [f"data.image_size={int(size[0])},{int(size[1])}"])
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    return model_from_state(config, state.params, state.batch_stats, which="fresh")


if __name__ == "__main__":
    main()
