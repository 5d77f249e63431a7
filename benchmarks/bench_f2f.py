"""F2F benchmark: synthetic two-view grid, timing, OpenCV five-point, real KITTI-06 pairs.

Prints one table row per cell and ends with one JSON line. Default grid: every
cell of the issue (motion x N x noise x outliers x start) with --scenes scenes
per cell (default 32), float32 (as on the device): plain, robust (Cauchy IRLS)
and consensus robust mode; flags select cells and solvers.

    PYTHONPATH=. python benchmarks/bench_f2f.py [--scenes 32] [--quick] [--no-kitti]
        [--no-timing] [--no-grid] [--no-five-point] [--solvers f2f,f2f+cau,f2f+cons]
        [--motions random,car] [--N 50,200,500] [--noise 0,0.5,1] [--outliers 0,0.1,0.3]
        [--starts gt,2,5,10,identity] [--seed 0]
"""

from __future__ import annotations

import argparse
import functools
import itertools
import json
import os
import pathlib
import sys
import time
import zlib

import cv2
import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax import f2f
from raumvo_jax.f2f import baselines
from raumvo_jax.f2f.synthetic import make_two_view_scenes, perturb_rotation, rotation_error_deg
from raumvo_jax.geometry import camera

STARTS = ("gt", "2", "5", "10", "identity")
ROBUST = f2f.Robust("cauchy", iterations=5)  # session 1's robust mode (IRLS from the plain solution)
CONSENSUS = "consensus"  # 8-point consensus + biweight IRLS on the Sampson error (f2f.Robust docstring)
SOLVERS = {"f2f": None, "f2f+cau": ROBUST, "f2f+cons": CONSENSUS}


def _starts(R_gt, start, rng):
    if start == "gt":
        return R_gt
    if start == "identity":
        return np.broadcast_to(np.eye(3), R_gt.shape).copy()
    return perturb_rotation(R_gt, float(start), rng)


@functools.lru_cache(maxsize=None)
def _solver(name):
    return jax.jit(functools.partial(f2f.solve_f2f, adjoint="stop", robust=SOLVERS[name]))


def _csv(kind):
    return lambda text: tuple(kind(x) for x in text.split(","))


def _stats(err):
    return dict(median=float(np.median(err)), p95=float(np.percentile(err, 95)), above_1deg=float(np.mean(err > 1.0)))


def synthetic_grid(args):
    rows = []
    Ns = (200,) if args.quick else args.N
    motions = ("random",) if args.quick else args.motions
    header = f"{'motion':6} {'N':>4} {'noise':>5} {'out%':>4} {'start':>8} {'solver':>9} {'median':>8} {'p95':>8} {'>1deg':>6} {'valid':>6}"
    print(header)
    for motion, N, noise, outl in itertools.product(motions, Ns, args.noise, args.outliers):
        # A stable seed per cell (Python's hash() of a str differs per process).
        # --seed k > 0 gives another scene set (k = 0: the sets of earlier notes).
        seed = zlib.crc32(repr((motion, N, noise, outl) + ((args.seed,) if args.seed else ())).encode())
        rng = np.random.default_rng(seed)
        sc = make_two_view_scenes(args.scenes, N, rng=rng, noise_px=noise, outlier_fraction=outl, motion=motion)
        fa = jnp.asarray(camera.bearings_from_pixels(sc.keypoints_a, sc.K), jnp.float32)
        fb = jnp.asarray(camera.bearings_from_pixels(sc.keypoints_b, sc.K), jnp.float32)
        if not args.no_five_point:
            five = np.array([rotation_error_deg(baselines.five_point(sc.keypoints_a[i], sc.keypoints_b[i], sc.K[i]).rotation, sc.R_a_b[i]) for i in range(args.scenes)])
            s = _stats(five)
            rows.append(dict(motion=motion, N=N, noise=noise, outliers=outl, start="-", solver="five-point", **s, valid=1.0))
            print(f"{motion:6} {N:4d} {noise:5.1f} {outl*100:4.0f} {'-':>8} {'5-point':>9} {s['median']:8.4f} {s['p95']:8.4f} {s['above_1deg']:6.3f} {'':>6}")
        for start in args.starts:
            R0 = jnp.asarray(_starts(sc.R_a_b, start, rng), jnp.float32)
            for name in args.solvers:
                res = _solver(name)(fa, fb, R0)
                err = rotation_error_deg(np.asarray(res.rotation, np.float64), sc.R_a_b)
                s = _stats(err)
                valid = float(np.mean(np.asarray(res.rotation_valid)))
                rows.append(dict(motion=motion, N=N, noise=noise, outliers=outl, start=start, solver=name, **s, valid=valid))
                print(f"{motion:6} {N:4d} {noise:5.1f} {outl*100:4.0f} {start:>8} {name:>9} {s['median']:8.4f} {s['p95']:8.4f} {s['above_1deg']:6.3f} {valid:6.3f}")
        sys.stdout.flush()
    return rows


def timing(args):
    """Median of warmed-up calls, per pair, N = 200, float32, start 5 deg off."""
    out = {}
    rng = np.random.default_rng(1)
    for batch in (1, 256):
        sc = make_two_view_scenes(batch, 200, rng=rng, noise_px=1.0)
        fa = jnp.asarray(camera.bearings_from_pixels(sc.keypoints_a, sc.K), jnp.float32)
        fb = jnp.asarray(camera.bearings_from_pixels(sc.keypoints_b, sc.K), jnp.float32)
        R0 = jnp.asarray(perturb_rotation(sc.R_a_b, 5.0, rng), jnp.float32)
        fns = {name: _solver(name) for name in args.solvers}
        for fn in fns.values():
            jax.block_until_ready(fn(fa, fb, R0))
        # Solvers alternate within each repeat (shared machine): wall and CPU time.
        wall = {name: [] for name in fns}
        cpu = {name: [] for name in fns}
        for _ in range(args.repeats):
            for name, fn in fns.items():
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(fn(fa, fb, R0))
                wall[name].append(time.perf_counter() - t0)
                cpu[name].append(time.process_time() - c0)
        for name in fns:
            us = 1e6 * float(np.median(wall[name])) / batch
            cpu_us = 1e6 * float(np.median(cpu[name])) / batch
            out[f"{name}_batch{batch}_us_per_pair"] = us
            out[f"{name}_batch{batch}_cpu_us_per_pair"] = cpu_us
            print(f"timing N=200 batch={batch:4d} {name:9}: {us:9.1f} us/pair wall, {cpu_us:9.1f} CPU (median of {args.repeats})")
    if args.no_five_point:
        return out
    # OpenCV five-point on one pair for reference.
    sc = make_two_view_scenes(16, 200, rng=rng, noise_px=1.0)
    ts = []
    for i in range(16):
        t0 = time.perf_counter()
        baselines.five_point(sc.keypoints_a[i], sc.keypoints_b[i], sc.K[i])
        ts.append(time.perf_counter() - t0)
    out["five_point_us_per_pair"] = 1e6 * float(np.median(ts))
    print(f"timing OpenCV five-point (RANSAC + recoverPose), N=200: {out['five_point_us_per_pair']:.1f} us/pair")
    return out


# ---------------------------------------------------------------------------
# Real KITTI-06 pairs.


def _sift_matches(img_a, img_b, ratio=0.8):
    sift = cv2.SIFT_create(nfeatures=4000)
    ka, da = sift.detectAndCompute(img_a, None)
    kb, db = sift.detectAndCompute(img_b, None)
    bf = cv2.BFMatcher(cv2.NORM_L2)
    ab = bf.knnMatch(da, db, k=2)
    ba = bf.knnMatch(db, da, k=1)
    back = {m[0].queryIdx: m[0].trainIdx for m in ba if m}
    pa, pb = [], []
    for m in ab:
        if len(m) < 2:
            continue
        if m[0].distance < ratio * m[1].distance and back.get(m[0].trainIdx) == m[0].queryIdx:
            pa.append(ka[m[0].queryIdx].pt)
            pb.append(kb[m[0].trainIdx].pt)
    return np.asarray(pa, np.float64), np.asarray(pb, np.float64)


def kitti(args):
    root = pathlib.Path(args.data) / "kitti_odometry"
    frames = root / "frames_06"
    if not frames.is_dir():
        print(f"KITTI frames not found at {frames}: skipped")
        return []
    K = camera.intrinsics_from_kitti_calib(root / "calib" / "06_calib.txt", "P0")
    poses = np.loadtxt(root / "poses" / "06.txt").reshape(-1, 3, 4)

    def T(i):
        M = np.eye(4)
        M[:3] = poses[i]
        return M

    pairs = [
        ("12-13 colour", "kitti06-12-color.png", "kitti06-13-color.png", np.linalg.inv(T(12)) @ T(13)),
        ("13-14 colour", "kitti06-13-color.png", "kitti06-14-color.png", np.linalg.inv(T(13)) @ T(14)),
        ("435-436 gray", "kitti06-435.png", "kitti06-436.png", np.linalg.inv(T(435)) @ T(436)),
        ("12 L/R gray", "kitti06-12.png", "kitti06-12-R.png", np.eye(4)),
    ]
    rows = []
    print(f"{'pair':14} {'matches':>7} {'5-point':>8} {'f2f':>8} {'f2f+cau':>8} {'f2f+cons':>8} {'f2f@5pt-inl':>11}  (rotation error, deg; F2F from identity, no RANSAC)")
    for name, fa_name, fb_name, T_ab in pairs:
        ia = cv2.imread(str(frames / fa_name), cv2.IMREAD_GRAYSCALE)
        ib = cv2.imread(str(frames / fb_name), cv2.IMREAD_GRAYSCALE)
        pa, pb = _sift_matches(ia, ib)
        R_gt = T_ab[:3, :3]
        five = baselines.five_point(pa, pb, K)
        fa = camera.bearings_from_pixels(pa[None], K[None])
        fb = camera.bearings_from_pixels(pb[None], K[None])
        fa32, fb32 = jnp.asarray(fa, jnp.float32), jnp.asarray(fb, jnp.float32)
        R0 = jnp.asarray(np.eye(3)[None], jnp.float32)
        plain = f2f.solve_f2f(fa32, fb32, R0, adjoint="stop")
        robust = f2f.solve_f2f(fa32, fb32, R0, adjoint="stop", robust=ROBUST)
        cons = f2f.solve_f2f(fa32, fb32, R0, adjoint="stop", robust=CONSENSUS)
        inl = jnp.asarray(five.inliers[None].astype(np.float32))
        on_inliers = f2f.solve_f2f(fa32, fb32, R0, inl, adjoint="stop")
        e = [rotation_error_deg(five.rotation, R_gt)] + [
            rotation_error_deg(np.asarray(r.rotation[0], np.float64), R_gt) for r in (plain, robust, cons, on_inliers)
        ]
        print(f"{name:14} {len(pa):7d} {e[0]:8.4f} {e[1]:8.4f} {e[2]:8.4f} {e[3]:8.4f} {e[4]:11.4f}   valid {bool(plain.rotation_valid[0])}/{bool(robust.rotation_valid[0])}/{bool(cons.rotation_valid[0])}")
        rows.append(dict(pair=name, matches=int(len(pa)), five_point=float(e[0]), f2f=float(e[1]), f2f_robust=float(e[2]),
                         f2f_consensus=float(e[3]), f2f_on_five_point_inliers=float(e[4])))
    return rows


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenes", type=int, default=32, help="scenes per grid cell (default 32)")
    p.add_argument("--repeats", type=int, default=7, help="timed calls per timing (median)")
    p.add_argument("--quick", action="store_true", help="N = 200, random motion only")
    p.add_argument("--no-grid", action="store_true")
    p.add_argument("--no-kitti", action="store_true")
    p.add_argument("--no-timing", action="store_true")
    p.add_argument("--no-five-point", action="store_true", help="skip OpenCV five-point in the grid and timing")
    p.add_argument("--solvers", type=_csv(str), default=tuple(SOLVERS), help=f"comma list of {tuple(SOLVERS)}")
    p.add_argument("--motions", type=_csv(str), default=("random", "car"))
    p.add_argument("--N", type=_csv(int), default=(50, 200, 500))
    p.add_argument("--noise", type=_csv(float), default=(0.0, 0.5, 1.0))
    p.add_argument("--outliers", type=_csv(float), default=(0.0, 0.1, 0.3))
    p.add_argument("--starts", type=_csv(str), default=STARTS)
    p.add_argument("--seed", type=int, default=0, help="scene-set salt: 0 = the default sets, k > 0 another set per cell")
    p.add_argument("--data", default=os.environ.get("RAUMVO_SHARED_DATA", str(pathlib.Path(__file__).resolve().parents[2] / "shared" / "data")))
    args = p.parse_args(argv)
    result = dict(device=str(jax.devices()[0]), scenes_per_cell=args.scenes, dtype="float32")
    for name in args.solvers:
        if name not in SOLVERS:
            p.error(f"--solvers: unknown solver {name!r}, choose from {tuple(SOLVERS)}")
    if not args.no_timing:
        result["timing"] = timing(args)
    if not args.no_kitti:
        result["kitti"] = kitti(args)
    if not args.no_grid:
        result["grid"] = synthetic_grid(args)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
