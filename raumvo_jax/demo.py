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
import contextlib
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


@contextlib.contextmanager
def _stage(timings: dict, key: str, number: int, text: str):
    """Print ``[number/5] text`` and record the block's seconds as ``timings[key]``."""
    print(f"[{number}/5] {text}", flush=True)
    started = time.perf_counter()
    yield
    timings[key] = time.perf_counter() - started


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


# The demo's two runs of the test sequence: (label, checkpoint, odometry mode).
RUNS = (("Simple-Mono-VO (pose_net)", "simple_mono_vo", "pose_net"), ("RAUM-VO (raumvo)", "raumvo", "raumvo"))


def run_demo(out: pathlib.Path, *, frames: int = DEMO["frames"], test_frames: int = DEMO["test_frames"],
             train_minutes: float = DEMO["train_minutes"], progress: bool = True, train_overrides=(),
             settings: dict | None = None) -> dict:
    """The five stages; returns {"paths": {...}, "metrics": {...}, "depth": {...}, "table": markdown, "timings": {...}}.

    settings: :data:`DEMO` (default) or a dict with its keys (the tests' tiny world and config).
    """
    from raumvo_jax.evaluation import train_small
    from raumvo_jax.features import cache_folder

    demo = DEMO if settings is None else settings
    out = pathlib.Path(out)
    world, test_world, checkpoint = out / "world", out / "test_world", out / "checkpoint"
    size = tuple(demo["image_size"])
    train_names = [f"{i:02d}" for i in demo["train_sequences"]]
    test_name = f"{demo['test_sequence']:02d}"
    timings: dict[str, float] = {}
    with _stage(timings, "render_s", 1, f"rendering the synthetic world: {len(train_names)} training sequences x "
                f"{frames} frames and test sequence {test_name} of {test_frames} frames, at {size[0]}x{size[1]}"):
        _render(demo, world, test_world, frames, test_frames, progress)
    with _stage(timings, "match_s", 2, f"matching consecutive frames ({demo['matcher']})"):
        _match(demo, (world, train_names), (test_world, [test_name]), progress=progress)
    steps = max(4, int(round(train_minutes * 60.0 / demo["seconds_per_step"])))
    with _stage(timings, "train_s", 3, f"training a small model: {steps} steps, about {train_minutes:g} minutes "
                f"here (phase 1, then phase 2 with the F2F rotation loss)"):
        train_small(world, checkpoint, train_names, demo["train_config"],
                    overrides=list(demo["train_overrides"]) + list(train_overrides),
                    image_size=size, steps=steps, epochs=4, progress=progress)
    with _stage(timings, "odometry_s", 4, f"odometry of test sequence {test_name}: pose_net and raumvo"):
        sequence, models, reports = _odometry(test_world, test_name, checkpoint, out / "trajectories", progress)
    with _stage(timings, "score_s", 5, "scoring (KITTI metrics with 7-DoF alignment, depth against the exact "
                "depth), tables and plots"):
        written = _score(out, sequence, models, reports)
    metrics = {label: report.sequences[test_name].metrics for label, report in reports.items()}
    depth = {label: report.sequences[test_name].depth for label, report in reports.items()}
    atomic_write_json(out / "metrics.json", {"sequence": test_name, "length_m": written["length_m"],
                                             "metrics": metrics, "depth": depth,
                                             "depth_strip": {"path": written["depth strip"],
                                                             "frame": written["strip_frame"]},
                                             "timings_s": timings}, sort_keys=False)
    paths = {"world (KITTI layout)": str(world), "test world": str(test_world),
             "match caches": f"{cache_folder(world)}, {cache_folder(test_world)}", "checkpoint": str(checkpoint),
             "trajectories": str(out / "trajectories"), "table": written["table"],
             "metrics": str(out / "metrics.json"), "trajectory plot": written["trajectory plot"],
             "depth strip": written["depth strip"]}
    return {"paths": paths, "metrics": metrics, "depth": depth, "table": written["text"], "timings": timings}


def _render(demo: dict, world: pathlib.Path, test_world: pathlib.Path, frames: int, test_frames: int,
            progress: bool) -> None:
    """Stage 1: the training world (``demo["train_sequences"]``) and the test world (its one sequence)."""
    from raumvo_jax.data import prepare_world

    size = tuple(demo["image_size"])
    prepare_world(world, demo["train_sequences"], [], frames, size, demo["seed"], progress=progress)
    prepare_world(test_world, [], [demo["test_sequence"]], test_frames, size, demo["seed"], progress=progress)


def _match(demo: dict, *worlds, progress: bool) -> None:
    """Stage 2: the match caches ``ROOT/matches/NN.npz`` of each ``(root, names)``."""
    from raumvo_jax.features import match_world

    for root, names in worlds:
        match_world(root, names, tuple(demo["image_size"]), demo["matcher"], progress=progress)


def _odometry(test_world: pathlib.Path, test_name: str, checkpoint: pathlib.Path, trajectories: pathlib.Path,
              progress: bool):
    """Stage 4: each of :data:`RUNS` on the test sequence (odometry, KITTI metrics, depth errors),
    trajectories written to ``trajectories/MODE``; returns (sequence, {label: model}, {label: Report})."""
    from raumvo_jax import evaluation, odometry
    from raumvo_jax.features import cache_folder
    from raumvo_jax.train import load_model

    sequence = evaluation.open_sequences(test_world, [test_name])[0]
    caches = evaluation.load_match_caches([sequence], cache_folder(test_world))
    models, reports = {}, {}
    for label, which, mode in RUNS:
        models[label] = load_model(str(checkpoint), which)
        settings = evaluation.EvaluationSettings(odometry=odometry.OdometrySettings(mode=mode, max_matches=256))
        reports[label] = evaluation.evaluate_checkpoint(models[label], [sequence], settings, matches=caches,
                                                        progress=progress)
        reports[label].save(trajectories / mode)
    return sequence, models, reports


def _score(out: pathlib.Path, sequence, models: dict, reports: dict) -> dict:
    """Stage 5: ``table.md`` (KITTI table per run, depth table), ``trajectories.png``, ``depth_strip.png``."""
    from raumvo_jax import eval as rv_eval

    name = sequence.name
    sections = [f"### {label}\n\n" + rv_eval.format_table(report.kitti(), "markdown", method=label)
                for label, report in reports.items()]
    strip_frame = sequence.num_frames // 2
    strip_path = write_depth_strip(out / "depth_strip.png", models["RAUM-VO (raumvo)"], sequence, strip_frame)
    raumvo = reports["RAUM-VO (raumvo)"].sequences[name].result.summary()
    length = float(rv_eval.path_distances(sequence.poses)[-1])
    note = (f"F2F replaced the network's rotation on {raumvo['f2f_rotation_used']} of {raumvo['pairs']} "
            f"pairs (the rest fell back to the pose network). The test sequence drives {length:.0f} m: t_err and "
            f"r_err are the means over its 100 m segments ('-' on a sequence shorter than 100 m).")
    depth_rows = {f"{name} {label.split(' (')[0]}": report.sequences[name].depth for label, report in reports.items()}
    depth_section = ("### Depth (both checkpoints, against the world's exact depth; 0.001-80 m, no crop)\n\n"
                     + rv_eval.format_depth_table(depth_rows)
                     + f"\nStrip (input, RAUM-VO's disparity scaled by its median ratio, ground-truth disparity; one "
                       f"colour scale, black = sky): frame {strip_frame}, {strip_path.name}.\n")
    text = f"## raumvo demo: synthetic sequence {name}\n\n" + "\n".join(sections) + "\n" + note + "\n\n" + depth_section
    atomic_write_text(out / "table.md", text)
    evaluations = {label: report.sequences[name].evaluation for label, report in reports.items()}
    reference = evaluations["RAUM-VO (raumvo)"].T_w_gt
    plot = rv_eval.plot_trajectories(reference, {label: e.T_w_pred for label, e in evaluations.items()},
                                     out / "trajectories.png", title=f"synthetic sequence {name} (7-DoF aligned)")
    return {"text": text, "table": str(out / "table.md"), "trajectory plot": str(plot),
            "depth strip": str(strip_path), "strip_frame": strip_frame, "length_m": length}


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
