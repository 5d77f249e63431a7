"""Matching speed and quality.

Speed: milliseconds per pair (detect both images + match) at 640x192 and
1241x376 for SIFT, ORB and SuperPoint + SuperGlue (random weights: the timing
does not depend on them; 1024 keypoints, 20 Sinkhorn iterations, 18 GNN
layers), median over passes that alternate the matchers (A B C A B C ...).
Compile time of the jitted models is reported apart.

Quality on the synthetic world (``raumvo_jax.data.synthesize``, exact poses and
intrinsics): every consecutive pair of a rendered sequence, through the match
cache. Quality on the real KITTI-06 frames in ``../shared/data/kitti_odometry``
(ground-truth motion from ``poses/06.txt``, intrinsics from ``calib/06_calib.txt``):
matches with confidence >= 0.9 and the fraction of them within 1 px (Sampson
distance) of the true epipolar geometry, at the native 1226x370 and at the
network size 640x192 (intrinsics scaled). SuperPoint + SuperGlue quality needs
the official weights (``--superpoint-weights``, ``--superglue-weights``).

    python benchmarks/bench_matching.py [--passes 5] [--data ../shared/data]

Prints a table and one JSON line.
"""

from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

import cv2
import numpy as np

REPO = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from raumvo_jax.data import read_frame_pair  # noqa: E402
from raumvo_jax.features import get_matcher  # noqa: E402
from raumvo_jax.features.quality import fundamental_from_pose, sampson_distance  # noqa: E402
from raumvo_jax.geometry import se3  # noqa: E402

PAIRS = [  # (file a, file b, frame a, frame b)
    ("kitti06-12.png", "kitti06-13.png", 12, 13),
    ("kitti06-435.png", "kitti06-436.png", 435, 436),
    ("kitti06-12-color.png", "kitti06-13-color.png", 12, 13),
    ("kitti06-13-color.png", "kitti06-14-color.png", 13, 14),
    ("kitti06-13-color.png", "kitti06-17-color.png", 13, 17),
]


def load_rgb(path):
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FileNotFoundError(f"{path}: image not found")
    return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)


def time_pair(matcher, a, b) -> float:
    t = time.perf_counter()
    matcher.match(matcher.detect(a), matcher.detect(b))
    return (time.perf_counter() - t) * 1e3


def synthetic_quality(matchers, num_frames: int) -> dict:
    """Render a synthetic sequence (``raumvo_jax.data.synthesize``), cache its matches, score them."""
    import tempfile

    from raumvo_jax.data import open_kitti_sequence, synthesize
    from raumvo_jax.features import build_match_cache, cache_folder, load_match_cache

    out = {}
    with tempfile.TemporaryDirectory() as root:
        t = time.perf_counter()
        synthesize(root, sequences=[0], num_frames=num_frames, size=(640, 192), seed=0, progress=False)
        render_s = time.perf_counter() - t
        seq = open_kitti_sequence(root, "00")
        print(f"\nsynthetic world: {num_frames} frames at 640x192 rendered in {render_s:.1f} s; "
              "all consecutive pairs through the match cache")
        for name, m in matchers.items():
            t = time.perf_counter()
            folder = cache_folder(root) / name.replace("+", "_")  # one cache folder per matcher
            cache = load_match_cache(build_match_cache(root, "00", m, image_size=(640, 192), out_dir=folder,
                                                       progress=False))
            cache_s = time.perf_counter() - t
            confident = inliers = total = 0
            for i in range(cache.num_pairs):
                pair = cache.pair(i)
                F = fundamental_from_pose(se3.relative(seq.poses[i], seq.poses[i + 1]), seq.K, seq.K)
                d = sampson_distance(pair.keypoints_a, pair.keypoints_b, F)
                c = pair.confidence >= 0.9
                confident += int(c.sum())
                inliers += int(np.sum(d[c] < 1.0))
                total += pair.num_matches
            frac = inliers / max(confident, 1)
            out[name] = {"pairs": cache.num_pairs, "matches_per_pair": round(total / cache.num_pairs, 1),
                         "confident_per_pair": round(confident / cache.num_pairs, 1),
                         "inlier_fraction_confident": round(frac, 4),
                         "cache_ms_per_pair": round(cache_s * 1e3 / cache.num_pairs, 1)}
            print(f"  {name:22s} {total / cache.num_pairs:7.1f} matches/pair, {confident / cache.num_pairs:7.1f} "
                  f"with conf >= 0.9, {frac:.3f} of those < 1 px; cache {out[name]['cache_ms_per_pair']:.1f} ms/pair")
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data", type=pathlib.Path, default=REPO.parent / "shared" / "data")
    parser.add_argument("--passes", type=int, default=5)
    parser.add_argument("--superpoint-weights", type=pathlib.Path)
    parser.add_argument("--superglue-weights", type=pathlib.Path)
    parser.add_argument("--skip-superglue-timing", action="store_true")
    parser.add_argument("--only-synthetic", action="store_true", help="skip the speed and KITTI parts")
    parser.add_argument("--synthetic-frames", type=int, default=30,
                        help="frames of the synthetic sequence scored (0: skip)")
    args = parser.parse_args(argv)
    kitti = args.data / "kitti_odometry"
    frames = kitti / "frames_06"
    if not frames.is_dir():
        raise SystemExit(f"{frames}: KITTI-06 frames not found (pass --data)")

    matchers = {"sift": get_matcher("sift"), "orb": get_matcher("orb")}
    if args.only_synthetic:
        results = {"synthetic": synthetic_quality(matchers, args.synthetic_frames)}
        print(json.dumps({"benchmark": "matching", **results}))
        return 0
    if not args.skip_superglue_timing:
        matchers["superpoint+superglue (random weights)"] = get_matcher("superpoint+superglue", random_seed=0)
    a_full, b_full = load_rgb(frames / PAIRS[2][0]), load_rgb(frames / PAIRS[2][1])
    results: dict = {"speed_ms_per_pair": {}, "compile_s": {}, "quality": {}}
    print(f"speed: ms per pair (detect two images + match), median of {args.passes} alternating passes")
    for w, h in ((640, 192), (1241, 376)):
        a = cv2.resize(a_full, (w, h), interpolation=cv2.INTER_AREA)
        b = cv2.resize(b_full, (w, h), interpolation=cv2.INTER_AREA)
        for name, m in matchers.items():  # warm-up: compiles the jitted models for this size
            t = time.perf_counter()
            m.match(m.detect(a), m.detect(b))
            results["compile_s"][f"{name} {w}x{h}"] = round(time.perf_counter() - t, 2)
        samples = {name: [] for name in matchers}
        for _ in range(args.passes):
            for name, m in matchers.items():
                samples[name].append(time_pair(m, a, b))
        for name, s in samples.items():
            med = statistics.median(s)
            results["speed_ms_per_pair"][f"{name} {w}x{h}"] = round(med, 1)
            print(f"  {name:40s} {w}x{h}: {med:8.1f} ms  (min {min(s):.1f}, max {max(s):.1f}; "
                  f"first call {results['compile_s'][f'{name} {w}x{h}']:.1f} s)")

    quality_matchers = {"sift": matchers["sift"], "orb": matchers["orb"]}
    if args.superpoint_weights and args.superglue_weights:
        quality_matchers["superpoint+superglue"] = get_matcher(
            "superpoint+superglue", superpoint_weights=args.superpoint_weights,
            superglue_weights=args.superglue_weights)
    print("\nquality on real KITTI-06 pairs: matches with confidence >= 0.9, fraction with Sampson distance < 1 px")
    print(f"  {'matcher':22s} {'size':9s} {'pair':8s} {'all':>6s} {'conf>=.9':>9s} {'<1px':>7s} {'<1px(all)':>9s}")
    for name, m in quality_matchers.items():
        for size in (None, (640, 192)):
            total_conf = total_in = 0
            for fa, fb, ia, ib in PAIRS:
                a, b, T_a_b, K = read_frame_pair(frames / fa, frames / fb, kitti / "calib" / "06_calib.txt",
                                                 poses=kitti / "poses" / "06.txt", frames=(ia, ib), size=size)
                native = (a.shape[1], a.shape[0])  # the label of size None
                matches = m.match(m.detect(a), m.detect(b))
                F = fundamental_from_pose(T_a_b, K, K)
                d = sampson_distance(matches.keypoints_a, matches.keypoints_b, F)
                confident = matches.confidence >= 0.9
                n_conf = int(confident.sum())
                inl = float(np.mean(d[confident] < 1.0)) if n_conf else float("nan")
                inl_all = float(np.mean(d < 1.0)) if matches.num_matches else float("nan")
                total_conf += n_conf
                total_in += int(np.sum(d[confident] < 1.0))
                label = f"{size[0]}x{size[1]}" if size else f"{native[0]}x{native[1]}"
                kind = "colour" if "color" in fa else "grey"
                results["quality"][f"{name} {label} {ia}-{ib} {kind}"] = {
                    "matches": matches.num_matches, "confident": n_conf, "inlier_fraction_confident": round(inl, 4),
                    "inlier_fraction_all": round(inl_all, 4)}
                print(f"  {name:22s} {label:9s} {ia:>3d}-{ib:<3d}{kind[0]} {matches.num_matches:6d} {n_conf:9d} {inl:7.3f} "
                      f"{inl_all:9.3f}")
            label = f"{size[0]}x{size[1]}" if size else "native"
            results["quality"][f"{name} {label} total"] = {
                "confident": total_conf, "inlier_fraction_confident": round(total_in / max(total_conf, 1), 4)}
            print(f"  {name:22s} {label:9s} {'total':8s} {'':6s} {total_conf:9d} {total_in / max(total_conf, 1):7.3f}")
    if args.synthetic_frames > 1:
        results["synthetic"] = synthetic_quality(quality_matchers, args.synthetic_frames)
    print(json.dumps({"benchmark": "matching", **results}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
