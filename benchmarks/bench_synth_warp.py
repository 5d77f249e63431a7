"""Photometric consistency of the synthetic world: warp frame t+1 into t with GT depth and pose.

    python benchmarks/bench_synth_warp.py [--size 640x192] [--seed 3] [--frames 20 60 120 180]

For each frame t: ``inverse_warp`` (the foundation's warp, bilinear, zero padding) of frame t+1
with the rendered depth of t and the ground-truth ``T_(t+1)_t``; mean absolute error over the
pixels that are valid (inside, in front, not sky) and visible in t+1 (the source depth sampled
at the projection agrees with the point's depth within 2 %), and over all valid pixels
(occlusions included). Prints a table, then one JSON line.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import jax
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from raumvo_jax.data import synthetic as syn  # noqa: E402
from raumvo_jax.data.textures import build_atlas  # noqa: E402
from raumvo_jax.geometry import se3  # noqa: E402
from raumvo_jax.warping import view_synthesis_error  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="640x192")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--kind", default="loop")
    ap.add_argument("--frames", type=int, nargs="+", default=[20, 60, 120, 180])
    ap.add_argument("--mip-bias", type=float, default=0.5)
    args = ap.parse_args()
    jax.config.update("jax_enable_x64", True)
    W, H = (int(v) for v in args.size.split("x"))
    traj, city = syn.make_trajectory(args.seed, max(args.frames) + 2, args.kind)
    K = syn.kitti_like_intrinsics((W, H))
    r = syn.Renderer(city, build_atlas(0), K, (W, H), mip_bias=args.mip_bias)
    rows = []
    for t in args.frames:
        It, Dt = r.render(traj.T_world_cam[t])
        Is, Ds = r.render(traj.T_world_cam[t + 1])
        T_s_t = se3.relative(traj.T_world_cam[t + 1], traj.T_world_cam[t])
        err, valid, visible = view_synthesis_error(It, Dt, Is, Ds, T_s_t, K)
        rows.append({"t": t, "speed_mps": float(traj.speed[t]), "visible_fraction": float(visible.mean()),
                     "mae_visible": float(err[visible].mean()), "p99_visible": float(np.percentile(err[visible], 99)),
                     "mae_valid": float(err[valid].mean())})
    print(f"view synthesis t+1 -> t, {W}x{H}, seed {args.seed} ({args.kind}), mip bias {args.mip_bias}")
    print(f"{'t':>5}{'speed m/s':>11}{'visible':>9}{'MAE vis':>9}{'p99 vis':>9}{'MAE valid':>11}")
    for x in rows:
        print(f"{x['t']:>5}{x['speed_mps']:>11.2f}{x['visible_fraction']:>9.3f}{x['mae_visible']:>9.4f}"
              f"{x['p99_visible']:>9.3f}{x['mae_valid']:>11.4f}")
    print(json.dumps({"benchmark": "synth_warp", "size": [W, H], "seed": args.seed, "kind": args.kind,
                      "max_mae_visible": round(max(x["mae_visible"] for x in rows), 5),
                      "max_mae_valid": round(max(x["mae_valid"] for x in rows), 5), "rows": rows}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
