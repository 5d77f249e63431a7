"""``raumvo demo``: the whole pipeline on a small synthetic world, in minutes on a laptop CPU.

1. render a small KITTI-like synthetic world (``raumvo_jax.data.synthesize``): two short
   training sequences (``world/``) and one longer test sequence (``test_world/``: 178 m with
   a 90 deg turn, so that KITTI's t_err and r_err, which need 100 m segments, are defined),
   with ground-truth poses and depth;
2. match consecutive frames (SIFT, the match cache of ``raumvo_jax.features``);
3. train a tiny model for a few minutes: phase 1 (Simple-Mono-VO), then phase 2 (RAUM-VO:
   depth consistency and the F2F rotation loss); each epoch's record
   (``checkpoint/metrics_epochs.jsonl``) holds the odometry and the depth errors on the
   training sequences;
4. run odometry on the test sequence in the modes ``pose_net`` (phase-1 network) and
   ``raumvo`` (phase-2 network, rotation from F2F started at the network's rotation);
5. score both with the KITTI metrics (7-DoF alignment) and the depth of both checkpoints
   against the world's exact depth (the seven errors of Eigen et al., per-image and
   per-sequence median scaling); write the table, the trajectory plot and a depth strip
   (input, predicted and ground-truth disparity on one scale).

Everything lands under ``--out`` (default ``./raumvo_demo``); a second run reuses the world,
the matches and the checkpoint it finds there (``--fresh`` starts over). The final summary
says where each file is. The numbers of so small a run say that the pipeline works, not
how well RAUM-VO does: for that, train longer (``raumvo train --config cpu_small``).
"""

from __future__ import annotations

import argparse
import pathlib
import shutil
import time

import numpy as np

from raumvo_jax._atomic import atomic_write_json, atomic_write_text
from raumvo_jax._errors import UserError
from raumvo_jax._paths import check_outputs
from raumvo_jax.eval.depth import depth_strip  # one home (eval.depth); demo.depth_strip kept for callers

# The demo's world and training: small enough for under 5 minutes on an idle 2-core CPU.
DEMO = {
    "seed": 0,
    "image_size": (192, 64),
    "train_sequences": [0, 1],
    "frames": 120,             # per training sequence
    # The test sequence: world seed 0's sequence 13 ("noloop" route) at 200 frames drives 178 m
    # at 3.3-15 m/s (no stop) with a 90 deg turn (frames 40-70) and the start of a second one at
    # its end: 100 m segments exist, so t_err and r_err are numbers (tests/test_demo.py checks it).
    "test_sequence": 13,
    "test_frames": 200,
    "matcher": "sift",
    "train_config": "cpu_small",
    "train_minutes": 3.0,
    "seconds_per_step": 1.5,   # cpu_small at 192x64, batch 4, on 2 cores (sets the step count)
    # cpu_small's pose settings (zero start, outputs scaled 0.1 / 1.0, depth 0.01-10) are tuned
    # for its hour of training; after the demo's ~120 steps they leave the phase-1 rotation
    # wild (measured: 27.9 deg per frame RPE). Monodepth2's own settings suit a short run.
    "train_overrides": ["model.pose_zero_init=False", "model.pose_translation_scale=0.01",
                        "model.pose_rotation_scale=0.01", "model.min_depth=0.1", "model.max_depth=100.0"],
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="raumvo_demo", help="output folder (default ./raumvo_demo)")
    parser.add_argument("--frames", type=int, default=DEMO["frames"], help="frames per synthetic training sequence")
    parser.add_argument("--test-frames", type=int, default=DEMO["test_frames"],
                        help="frames of the synthetic test sequence (t_err and r_err need 100 m of path)")
    parser.add_argument("--train-minutes", type=float, default=DEMO["train_minutes"],
                        help="wall-clock budget of the training (both phases)")
    parser.add_argument("--fresh", action="store_true", help="delete what an earlier demo left in --out first")
    parser.add_argument("--no-progress", action="store_true")


def _stage(number: int, text: str) -> float:
    print(f"[{number}/5] {text}", flush=True)
    return time.perf_counter()


def run(args) -> int:
    for option, value in (("--frames", args.frames), ("--test-frames", args.test_frames)):
        if value < 8:
            raise UserError(f"{option} must be at least 8, got {value}")
    if not args.train_minutes > 0:
        raise UserError(f"--train-minutes must be > 0, got {args.train_minutes}")
    out = pathlib.Path(args.out).resolve()
    if out.exists() and not out.is_dir():
        raise UserError(f"--out {out} exists and is not a folder")
    check_outputs({"--out": args.out}, {}, replaced=[args.out] if args.fresh else [])
    if args.fresh and out.exists():
        shutil.rmtree(out)
    progress = not args.no_progress
    _use_compilation_cache(out / ".jax_cache")
    started = time.perf_counter()
    summary = run_demo(out, frames=args.frames, test_frames=args.test_frames, train_minutes=args.train_minutes,
                       progress=progress)
    print()
    print(f"raumvo demo finished in {time.perf_counter() - started:.0f} s. Where everything is:")
    for key, value in summary["paths"].items():
        print(f"  {key:<22} {value}")
    print()
    print(summary["table"])
    return 0


def run_demo(out: pathlib.Path, *, frames: int = DEMO["frames"], test_frames: int = DEMO["test_frames"],
             train_minutes: float = DEMO["train_minutes"], progress: bool = True, train_overrides=(),
             settings: dict | None = None) -> dict:
    """The five stages; returns {"paths": {...}, "metrics": {...}, "depth": {...}, "table": markdown, "timings": {...}}.

    settings: :data:`DEMO` (default) or a dict with its keys (the tests' tiny world and config).
    """
    from raumvo_jax import data, eval as rv_eval, odometry
    from raumvo_jax._epoch_eval import sequence_depth_scores
    from raumvo_jax.data import prepare_world
    from raumvo_jax.features import match_world

    demo = DEMO if settings is None else settings
    out = pathlib.Path(out)
    world = out / "world"
    test_world = out / "test_world"
    checkpoint = out / "checkpoint"
    trajectories = out / "trajectories"
    size = tuple(demo["image_size"])
    train_names = [f"{i:02d}" for i in demo["train_sequences"]]
    test_name = f"{demo['test_sequence']:02d}"
    timings = {}

    t0 = _stage(1, f"rendering the synthetic world: {len(train_names)} training sequences x {frames} frames and "
                   f"test sequence {test_name} of {test_frames} frames, at {size[0]}x{size[1]}")
    prepare_world(world, demo["train_sequences"], [], frames, size, demo["seed"], progress=progress)
    prepare_world(test_world, [], [demo["test_sequence"]], test_frames, size, demo["seed"], progress=progress)
    timings["render_s"] = time.perf_counter() - t0

    t0 = _stage(2, f"matching consecutive frames ({demo['matcher']})")
    match_world(world, train_names, size, demo["matcher"], progress=progress)
    match_world(test_world, [test_name], size, demo["matcher"], progress=progress)
    timings["match_s"] = time.perf_counter() - t0

    steps = max(4, int(round(train_minutes * 60.0 / demo["seconds_per_step"])))
    t0 = _stage(3, f"training a small model: {steps} steps, about {train_minutes:g} minutes here "
                   f"(phase 1, then phase 2 with the F2F rotation loss)")
    train_small(world, checkpoint, train_names, demo["train_config"],
                overrides=list(demo["train_overrides"]) + list(train_overrides),
                image_size=size, steps=steps, epochs=4, progress=progress)
    timings["train_s"] = time.perf_counter() - t0

    t0 = _stage(4, f"odometry of test sequence {test_name}: pose_net and raumvo")
    from raumvo_jax.features import load_match_cache
    from raumvo_jax.train import load_model

    sequence = data.open_kitti_sequence(str(test_world), test_name)
    cache = load_match_cache(test_world / "matches" / f"{test_name}.npz")
    results, models = {}, {}
    for label, which, mode in (("Simple-Mono-VO (pose_net)", "simple_mono_vo", "pose_net"), ("RAUM-VO (raumvo)", "raumvo", "raumvo")):
        models[label] = load_model(str(checkpoint), which)
        odo_settings = odometry.OdometrySettings(mode=mode, max_matches=256)
        res = odometry.run_sequence(sequence, models[label], odo_settings, match_cache=cache, progress=progress)
        odometry.save_result(trajectories / mode, res, timestamps=sequence.times)
        results[label] = res
    timings["odometry_s"] = time.perf_counter() - t0

    t0 = _stage(5, "scoring (KITTI metrics with 7-DoF alignment, depth against the exact depth), tables and plots")
    gt = sequence.poses
    metrics, aligned, sections = {}, {}, []
    for label, res in results.items():
        detail = rv_eval.evaluate_sequence_detailed(gt, res.T_w_cam, align="7dof")
        metrics[label] = detail.metrics
        aligned[label] = detail.T_w_pred
        reference = detail.T_w_gt
        sections.append(f"### {label}\n\n" + rv_eval.format_table(
            rv_eval.evaluate({test_name: gt}, {test_name: res.T_w_cam}, align="7dof"), "markdown", method=label))
    depth = {label: sequence_depth_scores(model, sequence) for label, model in models.items()}
    strip_frame = sequence.num_frames // 2
    strip_path = write_depth_strip(out / "depth_strip.png", models["RAUM-VO (raumvo)"], sequence, strip_frame)
    raumvo = results["RAUM-VO (raumvo)"].summary()
    length = float(rv_eval.path_distances(gt)[-1])
    note = (f"F2F replaced the network's rotation on {raumvo['pairs'] - raumvo['f2f_failed']} of {raumvo['pairs']} "
            f"pairs (the rest fell back to the pose network). The test sequence drives {length:.0f} m: t_err and "
            f"r_err are the means over its 100 m segments ('-' on a sequence shorter than 100 m).")
    depth_section = ("### Depth (both checkpoints, against the world's exact depth; 0.001-80 m, no crop)\n\n"
                     + rv_eval.format_depth_table({f"{test_name} {label.split(' (')[0]}": scores
                                                   for label, scores in depth.items()})
                     + f"\nStrip (input, RAUM-VO's disparity scaled by its median ratio, ground-truth disparity; one "
                       f"colour scale, black = sky): frame {strip_frame}, {strip_path.name}.\n")
    table = (f"## raumvo demo: synthetic sequence {test_name}\n\n" + "\n".join(sections) + "\n" + note + "\n\n"
             + depth_section)
    table_path = out / "table.md"
    atomic_write_text(table_path, table)
    metrics_path = out / "metrics.json"
    plot_path = rv_eval.plot_trajectories(reference, aligned, out / "trajectories.png",
                                          title=f"synthetic sequence {test_name} (7-DoF aligned)")
    timings["score_s"] = time.perf_counter() - t0
    atomic_write_json(metrics_path, {"sequence": test_name, "length_m": length, "metrics": metrics, "depth": depth,
                                     "depth_strip": {"path": str(strip_path), "frame": strip_frame},
                                     "timings_s": timings}, sort_keys=False)
    paths = {"world (KITTI layout)": str(world), "test world": str(test_world),
             "match caches": f"{world / 'matches'}, {test_world / 'matches'}", "checkpoint": str(checkpoint),
             "trajectories": str(trajectories), "table": str(table_path), "metrics": str(metrics_path),
             "trajectory plot": str(plot_path), "depth strip": str(strip_path)}
    return {"paths": paths, "metrics": metrics, "depth": depth, "table": table, "timings": timings}


def write_depth_strip(path: pathlib.Path, model, sequence, index: int) -> pathlib.Path:
    """:func:`depth_strip` of ``model``'s depth for frame ``index`` of ``sequence``, written as a PNG."""
    import cv2

    from raumvo_jax._atomic import atomic_path
    from raumvo_jax.odometry import network_frame

    image = np.asarray(sequence.image(index))
    predicted = np.asarray(model.predict_depth(network_frame(image, model.image_size)[None]))[0, ..., 0]
    strip = depth_strip(image, predicted, sequence.depth(index))
    path = pathlib.Path(path)
    with atomic_path(path, suffix=".png") as tmp:
        if not cv2.imwrite(tmp, strip[..., ::-1]):
            raise UserError(f"{path}: cannot write the depth strip")
    return path


def _use_compilation_cache(path: pathlib.Path) -> None:
    """Keep compiled programs on disk under ``--out`` (unless the user chose a cache already).

    The training loop and the odometry build the same small networks several times (a model
    per evaluation, per checkpoint loaded): with the cache each program is compiled once, and
    a second ``raumvo demo`` starts in seconds.
    """
    import jax

    if jax.config.jax_compilation_cache_dir:
        return
    path.mkdir(parents=True, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", str(path))
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)


def train_small(root, workdir, train_names, config, *, overrides=(), image_size=None, steps: int | None = None,
                epochs: int = 4, progress: bool = True) -> dict:
    """A short two-phase run of ``raumvo_jax.train.train`` on ``root``'s ``train_names``.

    config: a packaged config name (``"cpu_small"``) or a config file
    (:func:`raumvo_jax.configs.load`); overrides: ``key=value`` strings (typed as
    ``--config.key=value``); image_size: (W, H) network input (default: the config's). ``steps``: total
    optimiser steps, split evenly over ``epochs`` epochs, the first half phase 1 and the rest
    phase 2 (default: the config's own epochs). Each epoch ends with odometry on the training
    sequences, which picks the ``simple_mono_vo`` and ``raumvo`` checkpoints. A finished run
    with the same config in ``workdir`` is reused as it is (``train`` resumes).
    """
    from raumvo_jax import configs
    from raumvo_jax._epoch_eval import train_evaluated

    config = configs.load(config, list(overrides))
    config.data.train_sequences = list(train_names)
    config.data.test_sequences = []
    # The config's per-epoch odometry may name sequences of its own world (cpu_small: 00-02):
    # keep those this world trains on, else evaluate on all of them.
    chosen = [n for n in (config.eval.sequences or []) if n in config.data.train_sequences]
    config.eval.sequences = chosen or None
    if image_size is not None:
        config.data.image_size = [int(image_size[0]), int(image_size[1])]
    if steps is not None:
        if epochs < 2:
            raise ValueError(f"train_small: 'epochs' must be >= 2 (one per phase), got {epochs}")
        per_epoch = max(1, -(-int(steps) // int(epochs)))
        config.train.update(samples_per_epoch=per_epoch * config.train.batch_size,
                            max_epochs=int(epochs), phase2_mode="epoch", phase2_epoch=int(epochs) // 2)
    return train_evaluated(config, str(root), str(workdir), progress=progress)


