"""Plain F2F's rotation on learned (disk+lightglue) against SIFT matches, on issue 7's held-out world.

The world is issue 7's learning-check test set (``synthesize(WORLD, [6..11], 400, (384, 128), 0,
train=[], test=[06..11])``; 384x128 is a multiple of 16, as DISK needs), rendered when ``--world``
is empty. Every sequence is matched through the match cache (``WORLD/matches_<matcher>/NN.npz``,
resumable) with each matcher: SIFT at its defaults (issue 7's caches), disk+lightglue with
``--max-keypoints`` (sub-pixel keypoints; ``--no-subpixel``: the reference's integer ones, in
``matches_disk_lightglue_integer``, labelled ``disk+lightglue-integer``); then, for every
consecutive pair, F2F (``f2f.solve_f2f``, identity start, float32, the matches of confidence
>= 0.9, at most ``--max-matches`` of them, the most confident, as the odometry keeps them) plain
(``robust=None``, the paper's) and with ``robust="consensus"``. A trajectory made of F2F's
rotations and the ground-truth translations (so that only the rotation is judged; a pair whose
rotation is not valid keeps the identity, and is counted) is scored with
``eval.evaluate_sequence`` (7-DoF alignment): ``rpe_rot`` (deg per frame) and ``r_err``
(deg/100 m). No pose network is involved: the numbers to compare them with are the network's in
docs/notes/issue-7.md (same world, same frames).

    python experiments/f2f_learned_matches.py --world WORLD --out results.json \\
        [--seqs 06 07] [--matchers sift disk+lightglue] [--frames 400]

Writes the JSON after each sequence (a partial run keeps what it finished) and prints a table.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, os.fspath(pathlib.Path(__file__).resolve().parents[1]))

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from raumvo_jax import f2f  # noqa: E402
from raumvo_jax.data import open_kitti_sequence  # noqa: E402
from raumvo_jax.eval import evaluate_sequence  # noqa: E402
from raumvo_jax.f2f.synthetic import rotation_error_deg  # noqa: E402
from raumvo_jax.features import build_match_cache, get_matcher, load_match_cache  # noqa: E402
from raumvo_jax.geometry import camera, se3  # noqa: E402
from raumvo_jax.odometry import pad_matches  # noqa: E402

SEQUENCES = ["06", "07", "08", "09", "10", "11"]
SIZE = (384, 128)


def f2f_rotations(cache, K, max_matches: int, robust, batch: int = 64):
    """(P, 3, 3) F2F rotations R_a_b of every pair of ``cache``, (P,) valid, (P,) matches used."""
    pairs = [cache.pair(i) for i in range(cache.num_pairs)]
    kp_a, kp_b, w, used = pad_matches(pairs, max_matches, 0.9)
    rotations, valid = [], []
    for s in range(0, len(pairs), batch):
        fa = camera.bearings_from_pixels(kp_a[s:s + batch], np.broadcast_to(K, (len(kp_a[s:s + batch]), 3, 3)))
        fb = camera.bearings_from_pixels(kp_b[s:s + batch], np.broadcast_to(K, (len(kp_b[s:s + batch]), 3, 3)))
        n = fa.shape[0]
        r = f2f.solve_f2f(jnp.asarray(fa, jnp.float32), jnp.asarray(fb, jnp.float32),
                          jnp.asarray(np.broadcast_to(np.eye(3), (n, 3, 3)), jnp.float32),
                          jnp.asarray(w[s:s + batch], jnp.float32), adjoint="stop", robust=robust)
        rotations.append(np.asarray(r.rotation, np.float64))
        valid.append(np.asarray(r.rotation_valid))
    return np.concatenate(rotations), np.concatenate(valid), used


def score(seq, rotations, valid) -> dict:
    """Metrics of the trajectory of F2F rotations (identity where not valid) and true translations."""
    T_w = np.asarray(seq.poses, np.float64)
    n = len(T_w)
    pred = np.tile(np.eye(4), (n, 1, 1))
    errors = []
    for k in range(n - 1):
        T = se3.relative(T_w[k], T_w[k + 1])
        R = rotations[k] if valid[k] else np.eye(3)
        errors.append(float(rotation_error_deg(R, se3.rotation(T))))
        step = np.eye(4)
        step[:3, :3] = R
        step[:3, 3] = se3.translation(T)
        pred[k + 1] = pred[k] @ step
    m = evaluate_sequence(T_w, pred)
    return {"rpe_rot_deg": float(m["rpe_rot"]), "r_err_deg_per_100m": None if m["r_err"] is None else float(m["r_err"]),
            "segments": int(m["segments"]), "pair_error_median_deg": float(np.median(errors)),
            "pair_error_p90_deg": float(np.percentile(errors, 90)), "valid_fraction": float(np.mean(valid))}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--world", required=True, type=pathlib.Path, help="the held-out world (rendered if empty)")
    parser.add_argument("--out", required=True, type=pathlib.Path, help="results JSON")
    parser.add_argument("--seqs", nargs="+", default=SEQUENCES)
    parser.add_argument("--matchers", nargs="+", default=["sift", "disk+lightglue"])
    parser.add_argument("--frames", type=int, default=400, help="frames per sequence (issue 7: 400)")
    parser.add_argument("--max-keypoints", type=int, default=512, help="keypoints per image of disk+lightglue")
    parser.add_argument("--no-subpixel", action="store_true",
                        help="disk+lightglue with DISK's integer keypoints (the reference's; session 5's numbers)")
    parser.add_argument("--max-matches", type=int, default=512, help="confident matches per pair kept (odometry's)")
    args = parser.parse_args(argv)
    if not (args.world / "synth.json").is_file():
        from raumvo_jax.data.synthetic import synthesize

        indices = [int(s) for s in SEQUENCES]
        synthesize(str(args.world), indices, args.frames, SIZE, 0, train=[], test=SEQUENCES, progress=False)
    results = json.loads(args.out.read_text()) if args.out.is_file() else {}
    for name in args.matchers:
        learned = {"max_keypoints": args.max_keypoints, "subpixel": not args.no_subpixel}
        matcher = get_matcher(name, **(learned if name == "disk+lightglue" else {}))
        tag = f"{name}-integer" if name == "disk+lightglue" and args.no_subpixel else name
        for seq_name in args.seqs:
            key = f"{tag} {seq_name}"
            if key in results:
                continue
            seq = open_kitti_sequence(str(args.world), seq_name)
            t = time.perf_counter()
            path = build_match_cache(str(args.world), seq_name, matcher, image_size=SIZE, progress=False,
                                     out_dir=args.world / f"matches_{tag.replace('+', '_').replace('-', '_')}")
            match_s = time.perf_counter() - t
            cache = load_match_cache(path, expect={"settings": matcher.settings, "image_size": SIZE})
            K = camera.resize_intrinsics(seq.K, seq.image_size, SIZE) if tuple(seq.image_size) != SIZE else seq.K
            row = {"pairs": cache.num_pairs, "match_s_per_pair": match_s / cache.num_pairs}
            for label, robust in (("plain", None), ("consensus", "consensus")):
                rotations, valid, used = f2f_rotations(cache, np.asarray(K, np.float64), args.max_matches, robust)
                row[label] = score(seq, rotations, valid)
            row["confident_per_pair"] = float(np.mean(used))
            results[key] = row
            args.out.write_text(json.dumps(results, indent=1) + "\n")
            print(f"{key}: {row['pairs']} pairs, {row['confident_per_pair']:.0f} confident/pair, "
                  f"plain RPE {row['plain']['rpe_rot_deg']:.3f} deg r_err {row['plain']['r_err_deg_per_100m']}, "
                  f"consensus RPE {row['consensus']['rpe_rot_deg']:.3f} r_err "
                  f"{row['consensus']['r_err_deg_per_100m']} (match {row['match_s_per_pair']:.2f} s/pair)",
                  flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
