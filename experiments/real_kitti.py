"""Real KITTI (issue 23): matching, rotation, a trained model's odometry and depth on real frames.

On ``--data``'s real KITTI (``../shared/data``: ``kitti_00_first200``, the first 200 frames of
odometry sequence 00, and ``kitti_raw``, KITTI raw frames with their Velodyne scans):

- ``match``: the match caches of the sequence's consecutive pairs, per matcher and size (the
  caches ``raumvo match`` writes; reused when up to date);
- ``rotation``: per pair, the confident matches, their fraction within 1 px Sampson distance of
  the ground truth's epipolar geometry, and the rotation error of plain F2F (the paper's; identity
  start) and of OpenCV's five-point (MAGSAC++) on the same matches; the rotations chained over
  the drive with the ground truth's translations substituted, scored with t_err / r_err / ATE / RPE;
- ``odometry`` (``--checkpoint RUN``): ``pose_net`` and ``raumvo`` odometry of the run, and plain
  F2F started at the pose network's rotation. IN-SAMPLE when the run trained on these frames;
- ``depth`` (``--checkpoint RUN``): the depth network on the KITTI raw frames (colour converted to
  gray when the run trained on gray frames) against their LiDAR, Eigen's errors (Garg crop,
  1e-3..80 m, per-image median scaling), and a depth strip;
- ``report``: the markdown table, plots and JSON of whatever stages have results.

    python experiments/real_kitti.py --data ../shared/data [--checkpoint RUN] [--stages rotation report]
        [--out results/real_kitti] [--work results/_work/real_kitti] [--matches DIR]

Each stage caches its result under ``--work`` (JSON, with the settings it was made with: other
settings recompute it); ``--matches DIR`` reads / writes the match caches there
(``DIR/MATCHER-WxH/NN.npz``, default ``WORK/matches``). The data root is only read.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # run from a checkout

CONFIG = {
    "odometry_root": "kitti_00_first200",    # under --data: a KITTI odometry root
    "sequence": "00",
    "raw_root": "kitti_raw",                 # under --data: a KITTI raw root (depth stage)
    "matchers": {"disk+lightglue": {}, "sift": {}},   # get_matcher settings ({}: the defaults)
    "sizes": {"native": None, "640x192": [640, 192]},  # None: the frames' own size
    "confidence": 0.9,                       # matches kept (the paper's threshold)
    "sampson_px": 1.0,                       # inlier bound against the ground truth's geometry
    "f2f": {"max_steps": 50, "min_matches": 8},        # plain F2F (robust None: the paper's)
    "five_point": {"method": "magsac", "threshold_px": 1.0, "confidence": 0.999},
    "trained_matcher": ["disk+lightglue", "native"],   # the matches of the odometry stage
    "depth": {"crop": "garg", "min_depth": 1e-3, "max_depth": 80.0, "scaling": "median", "strip_frame": 0,
              "gray": True,                  # colour frames to gray (the training frames are image_0)
              "velodyne_depth": True},       # the benchmark's depth (Velodyne x), as `raumvo depth --raw`
    # issue 23's targets (degrees; disk+lightglue, plain F2F, identity start)
    "targets": {"native_median": 0.04, "native_p90": 0.15, "small_median": 0.06, "chained_ate_m": 2.0},
}
STAGES = ("match", "rotation", "odometry", "depth", "report")
IN_SAMPLE = "in-sample: the model trained on these frames"


# ----------------------------------------------------------------------------- inputs
def open_inputs(data: str, config: dict):
    """(sequence, ground-truth poses (N, 4, 4)) of the configured KITTI odometry root."""
    from raumvo_jax.data import open_kitti_sequence

    root = os.path.join(data, config["odometry_root"])
    seq = open_kitti_sequence(root, config["sequence"], require_poses=True, min_frames=2)
    return root, seq


def size_of(config: dict, label: str, seq) -> tuple[int, int]:
    size = config["sizes"][label]
    return tuple(int(v) for v in (seq.image_size if size is None else size))


def cache_dir(matches: pathlib.Path, matcher: str, size) -> pathlib.Path:
    return matches / f"{matcher}-{size[0]}x{size[1]}"


def stage_match(root: str, seq, config: dict, matches: pathlib.Path, progress: bool) -> dict:
    """Build (or reuse) one match cache per matcher and size; returns {key: cache path}."""
    from raumvo_jax.features import get_matcher
    from raumvo_jax.features.cache import build_match_cache

    paths = {}
    for name, settings in config["matchers"].items():
        matcher = get_matcher(name, **settings)
        for label in config["sizes"]:
            size = size_of(config, label, seq)
            print(f"matching {name} at {size[0]}x{size[1]}", flush=True)
            path = build_match_cache(root, seq.name, matcher, image_size=size, out_dir=cache_dir(matches, name, size),
                                     progress=progress)
            paths[f"{name}/{label}"] = str(path)
    return paths


def load_cache(matches: pathlib.Path, matcher: str, size, sequence: str):
    from raumvo_jax.features.cache import load_match_cache

    path = cache_dir(matches, matcher, size) / f"{sequence}.npz"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no match cache (run the 'match' stage, or raumvo match --out "
                                f"{path.parent} --image-size {size[0]} {size[1]} --matcher {matcher})")
    return load_match_cache(path, expect={"matcher": matcher, "image_size": list(size)})


# ----------------------------------------------------------------------------- per-pair rotation
def relative_ground_truth(poses) -> np.ndarray:
    """(N - 1, 4, 4) float64 ``T_i_(i+1)`` of consecutive ground-truth poses."""
    from raumvo_jax.geometry import se3

    return se3.relative_consecutive(np.asarray(poses, np.float64))


def confident_pairs(cache, confidence: float):
    """Per pair: (keypoints_a, keypoints_b) (n, 2) float64 of the matches with confidence >= ``confidence``."""
    out = []
    for p in range(cache.num_pairs):
        m = cache.pair(p)
        keep = np.asarray(m.confidence) >= confidence
        out.append((np.asarray(m.keypoints_a, np.float64)[keep], np.asarray(m.keypoints_b, np.float64)[keep]))
    return out


def f2f_rotations(pairs, K, R_init, f2f_config: dict) -> tuple[np.ndarray, np.ndarray]:
    """Plain F2F of every pair at once: (P, 3, 3) float64 rotations ``R_a_b``, (P,) valid.

    pairs: per pair (n_p, 2) pixel keypoints of a and b (padded to the largest n with weight 0);
    K: (3, 3) of their image size; R_init: (P, 3, 3) starts. float32, as training and odometry.
    """
    import jax.numpy as jnp

    from raumvo_jax import f2f

    n = max(1, max(len(a) for a, _ in pairs))
    P = len(pairs)
    ka = np.zeros((P, n, 2), np.float32)
    kb = np.zeros((P, n, 2), np.float32)
    w = np.zeros((P, n), np.float32)
    for i, (a, b) in enumerate(pairs):
        ka[i, : len(a)], kb[i, : len(b)], w[i, : len(a)] = a, b, 1.0
    Ks = jnp.broadcast_to(jnp.asarray(K, jnp.float32), (P, 3, 3))
    result = f2f.solve_matches(jnp.asarray(ka), jnp.asarray(kb), jnp.asarray(w), Ks,
                               jnp.asarray(R_init, jnp.float32), adjoint="stop", **f2f_config)
    return np.asarray(result.rotation, np.float64), np.asarray(result.rotation_valid, bool)


def five_point_rotations(pairs, K, five_point_config: dict) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's five-point of every pair: (P, 3, 3) rotations (identity where it failed), (P,) success."""
    from raumvo_jax.f2f.baselines import five_point

    out = [five_point(a, b, K, **five_point_config) for a, b in pairs]
    return np.stack([r.rotation for r in out]).astype(np.float64), np.array([r.success for r in out], bool)


def pair_table(cache, seq, T_rel_gt, config: dict) -> dict:
    """Per pair of one cache: counts, inlier fraction, F2F (identity) and five-point rotation errors."""
    from raumvo_jax.f2f.synthetic import rotation_error_deg
    from raumvo_jax.features.quality import fundamental_from_pose, sampson_distance
    from raumvo_jax.geometry import camera, se3

    K = np.asarray(camera.resize_intrinsics(np.asarray(seq.K, np.float64), tuple(seq.image_size),
                                            tuple(cache.image_size)))
    pairs = confident_pairs(cache, config["confidence"])
    inliers = []
    for (a, b), T in zip(pairs, T_rel_gt):
        d = sampson_distance(a, b, fundamental_from_pose(T, K, K)) if len(a) else np.zeros(0)
        inliers.append(float(np.mean(d < config["sampson_px"])) if len(a) else float("nan"))
    R_gt = se3.rotation(T_rel_gt)
    R_f2f, valid = f2f_rotations(pairs, K, np.broadcast_to(np.eye(3), R_gt.shape), config["f2f"])
    R_5p, ok_5p = five_point_rotations(pairs, K, config["five_point"])
    return {"image_size": list(cache.image_size), "settings": cache.settings,
            "confident": [len(a) for a, _ in pairs], "matches": [int(c) for c in cache.counts],
            "inlier_fraction": inliers,
            "f2f_identity": {"error_deg": rotation_error_deg(R_f2f, R_gt).tolist(), "valid": valid.tolist(),
                             "rotation": R_f2f.tolist()},
            "five_point": {"error_deg": rotation_error_deg(R_5p, R_gt).tolist(), "valid": ok_5p.tolist(),
                           "rotation": R_5p.tolist()}}


def stats(errors) -> dict:
    """median / mean / 90th percentile / max of per-pair errors (NaN-free input)."""
    e = np.asarray(errors, np.float64)
    return {"median": float(np.median(e)), "mean": float(np.mean(e)), "p90": float(np.percentile(e, 90)),
            "max": float(np.max(e)), "pairs": int(e.size)}


def chained_scores(rotations, T_rel_gt, poses) -> tuple[dict, np.ndarray]:
    """KITTI metrics (7-DoF aligned) of ``rotations`` (P, 3, 3) chained with the ground truth's
    translations (the paper's ground-truth substitution); also the (P + 1, 4, 4) trajectory."""
    from raumvo_jax import odometry
    from raumvo_jax.eval import evaluate_sequence

    T_est = np.broadcast_to(np.eye(4), T_rel_gt.shape).copy()
    T_est[:, :3, :3] = rotations
    T_w = odometry.chain(odometry.substitute_ground_truth(T_est, T_rel_gt, "translation"))
    metrics = evaluate_sequence(poses, T_w, align="7dof")
    return {k: v for k, v in metrics.items() if k != "per_length"}, T_w


# ----------------------------------------------------------------------------- cached stages
def cached(path: pathlib.Path, key: dict, compute, fresh: bool):
    """``compute()``'s JSON result, stored at ``path`` with ``key``; reused while the key matches."""
    from raumvo_jax.outputs import atomic_write_text

    if path.is_file() and not fresh:
        stored = json.loads(path.read_text())
        if stored.get("key") == json.loads(json.dumps(key)):
            return stored["result"]
    result = compute()
    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps({"key": key, "result": result}))
    return result


def stage_rotation(seq, config: dict, matches: pathlib.Path, work: pathlib.Path, fresh: bool) -> dict:
    """Per matcher and size: :func:`pair_table` (cached) and the chained scores of F2F and five-point."""
    T_rel_gt = relative_ground_truth(seq.poses)
    out = {}
    for name in config["matchers"]:
        for label in config["sizes"]:
            size = size_of(config, label, seq)
            cache = load_cache(matches, name, size, seq.name)
            key = {k: config[k] for k in ("confidence", "sampson_px", "f2f", "five_point")}
            key.update(cache=str(cache.path), settings=cache.settings, mtime=os.path.getmtime(cache.path))
            print(f"rotation: {name} at {size[0]}x{size[1]}", flush=True)
            table = cached(work / f"pairs_{name}_{label}.json", key, lambda: pair_table(cache, seq, T_rel_gt, config),
                           fresh)
            for method in ("f2f_identity", "five_point"):
                entry = table[method]
                entry["stats"] = stats(entry["error_deg"])
                entry["chained"], _ = chained_scores(np.asarray(entry["rotation"]), T_rel_gt, seq.poses)
            out[f"{name}/{label}"] = table
    return out


def checkpoint_key(run: str, which: str) -> dict:
    from raumvo_jax.train.checkpoint import latest_step

    return {"run": os.path.abspath(run), "which": which, "step": latest_step(run, which)}


def odometry_runs(seq, run: str, cache) -> dict:
    """``pose_net`` of the best phase-1 and phase-2 checkpoints and ``raumvo`` (phase 2, F2F's
    rotation from ``cache``), with the run's own odometry settings (``raumvo odometry``'s)."""
    from raumvo_jax import odometry
    from raumvo_jax.evaluation import odometry_settings
    from raumvo_jax.eval import evaluate_sequence
    from raumvo_jax.f2f.synthetic import rotation_error_deg
    from raumvo_jax.geometry import se3
    from raumvo_jax.train import load_model
    from raumvo_jax.train.checkpoint import latest_step

    R_gt = se3.rotation(relative_ground_truth(seq.poses))
    out, models = {}, {}
    for label, which, mode in (("simple_mono_vo", "simple_mono_vo", "pose_net"),
                               ("raumvo_network", "raumvo", "pose_net"), ("raumvo", "raumvo", "raumvo")):
        if latest_step(run, which) is None:
            continue
        if which not in models:
            models[which] = load_model(run, which)
        model = models[which]
        print(f"odometry: {label}", flush=True)
        result = odometry.run_sequence(seq, model, odometry_settings(model.config, mode), match_cache=cache,
                                       progress=False)
        metrics = evaluate_sequence(seq.poses, result.T_w_cam, align="7dof")
        out[label] = {"checkpoint": checkpoint_key(run, which), "mode": mode,
                      "metrics": {k: v for k, v in metrics.items() if k != "per_length"},
                      "error_deg": rotation_error_deg(se3.rotation(result.T_rel), R_gt).tolist(),
                      "T_w_cam": result.T_w_cam.tolist(), "rotation": se3.rotation(result.T_rel).tolist(),
                      "f2f_used": (np.asarray(result.diagnostics.rotation_source) == "f2f").tolist()}
    return out


def stage_odometry(seq, config: dict, matches: pathlib.Path, work: pathlib.Path, run: str, fresh: bool) -> dict:
    """:func:`odometry_runs` (cached per checkpoint), then plain F2F on every configured cache
    started at the phase-2 pose network's rotation (all confident matches, as the rotation stage)."""
    from raumvo_jax.f2f.synthetic import rotation_error_deg
    from raumvo_jax.geometry import camera, se3

    name, label = config["trained_matcher"]
    cache = load_cache(matches, name, size_of(config, label, seq), seq.name)
    key = {"checkpoints": [checkpoint_key(run, w) for w in ("simple_mono_vo", "raumvo")], "cache": str(cache.path)}
    runs = cached(work / "odometry.json", key, lambda: odometry_runs(seq, run, cache), fresh)
    start = runs.get("raumvo_network") or runs.get("simple_mono_vo")
    if start is None:
        raise FileNotFoundError(f"{run}: no simple_mono_vo or raumvo checkpoint")
    T_rel_gt = relative_ground_truth(seq.poses)
    R_gt = se3.rotation(T_rel_gt)
    for name in config["matchers"]:
        for size_label in config["sizes"]:
            cache = load_cache(matches, name, size_of(config, size_label, seq), seq.name)
            K = camera.resize_intrinsics(np.asarray(seq.K, np.float64), tuple(seq.image_size), tuple(cache.image_size))

            def compute():
                R, valid = f2f_rotations(confident_pairs(cache, config["confidence"]), np.asarray(K),
                                         np.asarray(start["rotation"]), config["f2f"])
                return {"error_deg": rotation_error_deg(R, R_gt).tolist(), "valid": valid.tolist(),
                        "rotation": R.tolist(), "start": start["checkpoint"]}

            entry = cached(work / f"pose_start_{name}_{size_label}.json",
                           {**key, "pair_cache": str(cache.path), "f2f": config["f2f"]}, compute, fresh)
            entry["stats"] = stats(entry["error_deg"])
            entry["chained"], _ = chained_scores(np.asarray(entry["rotation"]), T_rel_gt, seq.poses)
            runs[f"f2f_pose_start/{name}/{size_label}"] = entry
    for label in ("simple_mono_vo", "raumvo_network", "raumvo"):
        if label in runs:
            runs[label]["stats"] = stats(runs[label]["error_deg"])
    return runs


# ----------------------------------------------------------------------------- depth on LiDAR
def gray_frame(rgb) -> np.ndarray:
    """(H, W, 3) uint8: an RGB frame's luminance (OpenCV's BT.601 weights) in all three channels,
    as the gray KITTI frames (``image_0``) a model trained on them saw."""
    import cv2

    return np.repeat(cv2.cvtColor(np.asarray(rgb, np.uint8), cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)


def depth_scores(raw_root: str, run: str, config: dict) -> dict:
    """The phase-2 (else phase-1) depth network on every frame of every drive under ``raw_root``:
    Eigen's errors against each frame's LiDAR depth (``RawDrive.lidar_depth``)."""
    from raumvo_jax.data import list_kitti_raw_drives, open_kitti_raw_drive
    from raumvo_jax.eval.depth import depth_errors, resize_depth
    from raumvo_jax.odometry import network_frame
    from raumvo_jax.train import load_model
    from raumvo_jax.train.checkpoint import latest_step

    which = "raumvo" if latest_step(run, "raumvo") is not None else "simple_mono_vo"
    model = load_model(run, which)
    cfg = config["depth"]
    gts, preds, frames = [], [], []
    for folder in list_kitti_raw_drives(raw_root):
        drive = open_kitti_raw_drive(raw_root, folder)
        for i in range(drive.sequence.num_frames):
            rgb = np.asarray(drive.sequence.image(i))
            image = gray_frame(rgb) if cfg["gray"] else rgb
            pred = np.asarray(model.predict_depth(network_frame(image, model.image_size)[None]))[0, ..., 0]
            gt = drive.lidar_depth(i, velodyne_depth=cfg["velodyne_depth"]).astype(np.float32)
            gts.append(gt)
            preds.append(resize_depth(pred, (gt.shape[1], gt.shape[0])))
            frames.append([folder, int(drive.sequence.frame_ids[i])])
    errors = depth_errors(np.stack(gts), np.stack(preds), min_depth=cfg["min_depth"], max_depth=cfg["max_depth"],
                          scaling=cfg["scaling"], crop=cfg["crop"])
    plain = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in errors.items()}
    return {"checkpoint": checkpoint_key(run, which), "frames": frames, "errors": plain,
            "lidar_pixels": [int((g > 0).sum()) for g in gts]}


def depth_strip_image(raw_root: str, run: str, config: dict, frame: int) -> np.ndarray:
    """(3H, W, 3) uint8 depth strip (``eval.depth.depth_strip``: the frame the network saw, its depth,
    the LiDAR points as 5-pixel squares) of frame ``frame`` of the first drive under ``raw_root``."""
    from raumvo_jax.data import list_kitti_raw_drives, open_kitti_raw_drive
    from raumvo_jax.eval.depth import depth_strip
    from raumvo_jax.odometry import network_frame
    from raumvo_jax.train import load_model
    from raumvo_jax.train.checkpoint import latest_step

    which = "raumvo" if latest_step(run, "raumvo") is not None else "simple_mono_vo"
    model = load_model(run, which)
    drive = open_kitti_raw_drive(raw_root, list_kitti_raw_drives(raw_root)[0])
    rgb = np.asarray(drive.sequence.image(frame))
    image = gray_frame(rgb) if config["depth"]["gray"] else rgb
    pred = np.asarray(model.predict_depth(network_frame(image, model.image_size)[None]))[0, ..., 0]
    gt = drive.lidar_depth(frame, velodyne_depth=config["depth"]["velodyne_depth"])
    return depth_strip(image, pred, gt, min_depth=config["depth"]["min_depth"],
                       max_depth=config["depth"]["max_depth"], point_radius=2)


# ----------------------------------------------------------------------------- report
def _fmt(v, digits=3) -> str:
    return "n/a" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.{digits}f}"


def _metric_cells(m: dict) -> str:
    return " | ".join(_fmt(m.get(k), d) for k, d in (("t_err", 2), ("r_err", 2), ("ate", 2), ("rpe_trans", 3),
                                                       ("rpe_rot", 3)))


METRIC_HEADER = "t_err % | r_err deg/100m | ATE m | RPE m/frame | RPE deg/frame"


def matching_lines(rotation: dict) -> list[str]:
    lines = ["## Matching (199 consecutive pairs of 00)", "",
             "| matcher / size | confident matches / pair (median, min) | within 1 px Sampson (mean, min) |",
             "|---|---|---|"]
    for key, t in rotation.items():
        c, f = np.asarray(t["confident"]), np.asarray(t["inlier_fraction"], np.float64)
        lines.append(f"| {key} ({t['image_size'][0]}x{t['image_size'][1]}) | {int(np.median(c))}, {int(c.min())} | "
                     f"{np.nanmean(f):.3f}, {np.nanmin(f):.3f} |")
    return lines + [""]


def rotation_lines(rotation: dict, odometry: dict | None) -> list[str]:
    lines = ["## Rotation on real pairs: per-pair error against the ground truth (deg), and the rotations chained "
             "with the ground truth's translations", "",
             f"| matches | method | median | mean | 90th pct | max | failed | {METRIC_HEADER} |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rows = [(key, m, t[m]) for key, t in rotation.items() for m in ("f2f_identity", "five_point")]
    rows += [(k.split("/", 1)[1], "f2f_pose_start (the in-sample network's start)", v)
             for k, v in (odometry or {}).items() if k.startswith("f2f_pose_start/")]
    for key, method, entry in rows:
        s = entry["stats"]
        failed = int(np.sum(~np.asarray(entry["valid"], bool)))
        lines.append(f"| {key} | {method} | {s['median']:.4f} | {s['mean']:.4f} | {s['p90']:.4f} | {s['max']:.4f} | "
                     f"{failed} | {_metric_cells(entry['chained'])} |")
    return lines + ["", "five_point: OpenCV findEssentialMat (USAC_MAGSAC, 1 px) + recoverPose on the same confident "
                    "matches; failed: F2F not rotation_valid / five-point without a solution (its error is then the "
                    "identity's).", ""]


def odometry_lines(odometry: dict) -> list[str]:
    lines = [f"## Odometry of the trained model on 00's 200 frames ({IN_SAMPLE})", "",
             f"| method ({IN_SAMPLE}) | checkpoint step | {METRIC_HEADER} | per-pair rotation error median / 90th pct "
             "deg |", "|---|---|---|---|---|---|---|---|"]
    for label in ("simple_mono_vo", "raumvo_network", "raumvo"):
        if label in odometry:
            r = odometry[label]
            lines.append(f"| {label} ({r['mode']}) | {r['checkpoint']['step']} | {_metric_cells(r['metrics'])} | "
                         f"{r['stats']['median']:.4f} / {r['stats']['p90']:.4f} |")
    return lines + ["", "simple_mono_vo: best phase-1 checkpoint, pose network alone; raumvo_network: best phase-2 "
                    "checkpoint, pose network alone; raumvo: the same with F2F's rotation (the run's matches and "
                    "settings, as `raumvo odometry`).", ""]


def depth_lines(depth: dict) -> list[str]:
    from raumvo_jax.eval import DEPTH_ERRORS

    e = depth["errors"]
    return ["## Depth on real LiDAR (KITTI raw, another drive, never trained on)", "",
            "| checkpoint | frames | " + " | ".join(DEPTH_ERRORS) + " | scale median |",
            "|---|---|" + "---|" * (len(DEPTH_ERRORS) + 1),
            f"| {depth['checkpoint']['which']} step {depth['checkpoint']['step']} | {len(depth['frames'])} | "
            + " | ".join(_fmt(e[k]) for k in DEPTH_ERRORS) + f" | {_fmt(e.get('scale_median'), 2)} |", "",
            "Eigen's errors, Garg crop, 1e-3..80 m, per-image median scaling; ground truth: the Velodyne scan "
            "projected as Monodepth2's generate_depth_map (raumvo_jax.data.lidar_depth).", ""]


def targets(config: dict, rotation: dict, odometry: dict | None) -> list[dict]:
    """Issue 23's targets, each ``{"target", "value", "met"}`` (met None: not measurable yet)."""
    t = config["targets"]
    native = rotation.get("disk+lightglue/native")
    small = rotation.get("disk+lightglue/640x192")
    out = []

    def add(text, value, met):
        out.append({"target": text, "value": value, "met": None if met is None else bool(met)})

    if native:
        s = native["f2f_identity"]["stats"]
        add(f"native, disk+lightglue, plain F2F: median <= {t['native_median']} deg", s["median"],
            s["median"] <= t["native_median"])
        add(f"native: 90th percentile <= {t['native_p90']} deg", s["p90"], s["p90"] <= t["native_p90"])
        m5 = native["five_point"]["stats"]["median"]
        add("native: median below five-point (MAGSAC) on the same matches", [s["median"], m5], s["median"] < m5)
        sift = rotation.get("sift/native")
        if sift:
            ms = sift["five_point"]["stats"]["median"]
            add("native: median below five-point (MAGSAC) on SIFT's matches", [s["median"], ms], s["median"] < ms)
        chained = native["f2f_identity"]["chained"]
        add(f"chained F2F rotation with ground-truth translations: ATE <= {t['chained_ate_m']} m", chained["ate"],
            chained["ate"] <= t["chained_ate_m"])
        net = (odometry or {}).get("raumvo_network") or (odometry or {}).get("simple_mono_vo")
        add(f"chained F2F rotation: r_err below the pose network's ({IN_SAMPLE})",
            [chained["r_err"], None if net is None else net["metrics"]["r_err"]],
            None if net is None else chained["r_err"] < net["metrics"]["r_err"])
    if small:
        s = small["f2f_identity"]["stats"]
        add(f"640x192: median <= {t['small_median']} deg", s["median"], s["median"] <= t["small_median"])
    if odometry and "raumvo" in odometry and "raumvo_network" in odometry:
        a, b = odometry["raumvo"]["metrics"], odometry["raumvo_network"]["metrics"]
        add(f"claim: raumvo's rotation beats its pose network's, r_err ({IN_SAMPLE})", [a["r_err"], b["r_err"]],
            a["r_err"] < b["r_err"])
        add(f"claim: raumvo's rotation beats its pose network's, RPE rotation ({IN_SAMPLE})",
            [a["rpe_rot"], b["rpe_rot"]], a["rpe_rot"] < b["rpe_rot"])
    return out


def target_lines(found: list[dict]) -> list[str]:
    lines = ["## Targets (issue 23)", "", "| target | value | met |", "|---|---|---|"]
    for f in found:
        v = f["value"]
        text = " vs ".join(_fmt(x, 4) for x in v) if isinstance(v, list) else _fmt(v, 4)
        lines.append(f"| {f['target']} | {text} | {'n/a' if f['met'] is None else ('yes' if f['met'] else 'NO')} |")
    return lines + [""]


# ----------------------------------------------------------------------------- plots
def plot_rotation_errors(path: pathlib.Path, rotation: dict, odometry: dict | None) -> str:
    """Per-pair rotation error along the drive, log scale, one line per method."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    curves = [(f"F2F {k}", t["f2f_identity"]["error_deg"]) for k, t in rotation.items() if k.startswith("disk")]
    curves += [(f"five-point {k}", t["five_point"]["error_deg"]) for k, t in rotation.items() if k.endswith("native")]
    for label in ("raumvo_network", "raumvo"):
        if odometry and label in odometry:
            curves.append((f"{label} odometry ({IN_SAMPLE})", odometry[label]["error_deg"]))
    fig, ax = plt.subplots(figsize=(11, 4))
    for label, e in curves:
        ax.plot(np.maximum(np.asarray(e), 1e-4), lw=1, label=label)
    ax.set(yscale="log", xlabel="pair (frame i, i + 1) of KITTI 00", ylabel="rotation error (deg)",
           title="Per-pair rotation error on real KITTI 00, first 200 frames")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    return _save(fig, path)


def plot_matching(path: pathlib.Path, rotation: dict) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 3.5))
    for key, t in rotation.items():
        axes[0].plot(t["confident"], lw=1, label=key)
        axes[1].plot(t["inlier_fraction"], lw=1, label=key)
    axes[0].set(xlabel="pair", ylabel="confident matches", title="Confident matches per pair (KITTI 00)")
    axes[1].set(xlabel="pair", ylabel="fraction", title="Within 1 px Sampson of the ground truth")
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def plot_trajectories(path: pathlib.Path, poses, curves: dict) -> str:
    """Top view (x, z) of the ground truth and ``curves`` ({label: (N, 4, 4)}, 7-DoF aligned)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from raumvo_jax.eval.align import align_trajectory

    fig, ax = plt.subplots(figsize=(6, 6))
    ax.plot(poses[:, 0, 3], poses[:, 2, 3], "k-", lw=2, label="ground truth")
    for label, T in curves.items():
        aligned, _ = align_trajectory(poses, np.asarray(T), "7dof")
        ax.plot(aligned[:, 0, 3], aligned[:, 2, 3], lw=1, label=label)
    ax.set(xlabel="x (m)", ylabel="z (m)", aspect="equal",
           title=f"KITTI 00, first 200 frames ({IN_SAMPLE} for the network curves)")
    ax.title.set_fontsize(8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return _save(fig, path)


def _save(fig, path: pathlib.Path) -> str:
    import matplotlib.pyplot as plt

    from raumvo_jax.outputs import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        fig.savefig(tmp, dpi=110)
    plt.close(fig)
    return str(path)


# ----------------------------------------------------------------------------- main
def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="experiments/real_kitti.py", description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True, help="folder holding CONFIG's odometry_root and raw_root (../shared/data)")
    p.add_argument("--checkpoint", default=None, help="run folder of `raumvo train` (odometry and depth stages)")
    p.add_argument("--stages", nargs="+", choices=STAGES, default=None,
                   help="stages to run (default: all that the inputs allow; 'report' reads the others' caches)")
    p.add_argument("--out", default=None, help="results folder (default results/real_kitti)")
    p.add_argument("--work", default=None, help="stage caches (default results/_work/real_kitti)")
    p.add_argument("--matches", default=None, help="match caches DIR/MATCHER-WxH/NN.npz (default WORK/matches)")
    p.add_argument("--fresh", action="store_true", help="recompute the chosen stages' cached results")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    repo = pathlib.Path(__file__).resolve().parent.parent
    args.out = pathlib.Path(args.out or repo / "results" / "real_kitti")
    args.work = pathlib.Path(args.work or repo / "results" / "_work" / "real_kitti")
    args.matches = pathlib.Path(args.matches or args.work / "matches")
    if args.stages is None:
        args.stages = ["match", "rotation"] + (["odometry", "depth"] if args.checkpoint else []) + ["report"]
    needs = [s for s in args.stages if s in ("odometry", "depth")]
    if needs and not args.checkpoint:
        p.error(f"--stages {' '.join(needs)} needs --checkpoint (a run folder of `raumvo train`)")
    if args.checkpoint and not os.path.isdir(args.checkpoint):
        p.error(f"--checkpoint {args.checkpoint}: run folder not found")
    for sub in (CONFIG["odometry_root"],) + ((CONFIG["raw_root"],) if "depth" in args.stages else ()):
        if not os.path.isdir(os.path.join(args.data, sub)):
            p.error(f"--data {args.data}: {os.path.join(args.data, sub)} not found")
    return args


def read_cached(path: pathlib.Path):
    return json.loads(path.read_text())["result"] if path.is_file() else None


def write_report(args, config: dict, seq, rotation, odometry, depth) -> list[str]:
    """The markdown table, plots and JSON of the stages that have results."""
    from raumvo_jax.outputs import atomic_write_json, atomic_write_text

    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    lines = ["# Real KITTI: 200 frames of odometry sequence 00 (144.9 m)", ""]
    paths = []
    found = targets(config, rotation or {}, odometry)
    lines += target_lines(found)
    if rotation:
        lines += matching_lines(rotation) + rotation_lines(rotation, odometry)
        paths += [plot_rotation_errors(out / "rotation_per_pair.png", rotation, odometry),
                  plot_matching(out / "matching.png", rotation)]
    if odometry:
        lines += odometry_lines(odometry)
    if rotation or odometry:
        curves = {}
        if rotation and "disk+lightglue/native" in rotation:
            _, curves["F2F rotation + GT translation"] = chained_scores(
                np.asarray(rotation["disk+lightglue/native"]["f2f_identity"]["rotation"]),
                relative_ground_truth(seq.poses), seq.poses)
        for label in ("simple_mono_vo", "raumvo_network", "raumvo"):
            if odometry and label in odometry:
                curves[label] = np.asarray(odometry[label]["T_w_cam"])
        paths.append(plot_trajectories(out / "trajectory.png", seq.poses, curves))
    if depth:
        lines += depth_lines(depth)
        if os.path.isfile(out / "depth_strip.png"):
            paths.append(str(out / "depth_strip.png"))
    atomic_write_text(out / "real_kitti.md", "\n".join(lines) + "\n")
    slim = {k: {kk: vv for kk, vv in v.items() if kk not in ("rotation", "T_w_cam")} if isinstance(v, dict) else v
            for k, v in (odometry or {}).items()}
    payload = {"targets": found, "rotation": _slim(rotation), "odometry": slim, "depth": depth,
               "config": config, "in_sample": IN_SAMPLE}
    atomic_write_json(out / "real_kitti.json", payload)
    return [str(out / "real_kitti.md"), str(out / "real_kitti.json")] + paths


def _slim(rotation):
    if not rotation:
        return rotation
    methods = ("f2f_identity", "five_point")
    return {k: {**t, **{m: {kk: vv for kk, vv in t[m].items() if kk != "rotation"} for m in methods}}
            for k, t in rotation.items()}


def main(argv=None, config=CONFIG) -> dict:
    started = time.time()
    args = parse_args(argv)
    root, seq = open_inputs(args.data, config)
    rotation = odometry = depth = None
    if "match" in args.stages:
        stage_match(root, seq, config, args.matches, not args.no_progress)
    if "rotation" in args.stages or "report" in args.stages:
        rotation = stage_rotation(seq, config, args.matches, args.work, args.fresh and "rotation" in args.stages)
    if "odometry" in args.stages or ("report" in args.stages and args.checkpoint):
        odometry = stage_odometry(seq, config, args.matches, args.work, args.checkpoint,
                                  args.fresh and "odometry" in args.stages)
    raw = os.path.join(args.data, config["raw_root"])
    if "depth" in args.stages:
        key = {"checkpoint": [checkpoint_key(args.checkpoint, w) for w in ("simple_mono_vo", "raumvo")],
               "depth": config["depth"]}
        depth = cached(args.work / "depth.json", key, lambda: depth_scores(raw, args.checkpoint, config), args.fresh)
        write_png(args.out / "depth_strip.png",
                  depth_strip_image(raw, args.checkpoint, config, config["depth"]["strip_frame"]))
    elif "report" in args.stages:
        depth = read_cached(args.work / "depth.json")
    paths = write_report(args, config, seq, rotation, odometry, depth) if "report" in args.stages else []
    print(f"real_kitti: {time.time() - started:.0f} s; " + ", ".join(paths), flush=True)
    return {"rotation": rotation, "odometry": odometry, "depth": depth, "paths": paths}


def write_png(path: pathlib.Path, rgb) -> str:
    import cv2

    from raumvo_jax.outputs import atomic_path

    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(tmp, np.ascontiguousarray(np.asarray(rgb)[..., ::-1])):
            raise OSError(f"{path}: cannot write the PNG")
    return str(path)


if __name__ == "__main__":
    try:
        main()
    except (OSError, ValueError) as exc:  # a missing cache, a bad data root: one line naming the file
        sys.exit(f"experiments/real_kitti.py: error: {exc}")
