"""``raumvo odometry``: a checkpoint and sequences -> trajectories (KITTI + TUM) and diagnostics.

Examples::

    raumvo odometry --checkpoint runs/cpu_small --data ROOT --seqs 09 10 --mode raumvo --out DIR
    raumvo odometry --checkpoint runs/cpu_small --images FOLDER --intrinsics fx fy cx cy --out DIR

Writes ``DIR/NN.txt`` (KITTI), ``DIR/NN.tum`` (TUM), ``DIR/NN.diagnostics.csv`` (per pair:
matches used, F2F success, eigenvalue ratio, steps, rotation and translation source) and
``DIR/NN.summary.json``; then ``raumvo evaluate`` scores them. Every input is checked
before the first frame is processed.
"""

from __future__ import annotations

import argparse
import os

from raumvo_jax import odometry
from raumvo_jax._errors import UserError
from raumvo_jax._paths import check_outputs, sequence_names


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="checkpoint folder written by `raumvo train`")
    parser.add_argument("--which", default=None, choices=("raumvo", "simple_mono_vo", "latest"),
                        help="which checkpoint of the run: 'raumvo' (best of phase 2), 'simple_mono_vo' (best of "
                             "phase 1) or 'latest'; default: simple_mono_vo for --mode pose_net, else raumvo")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="KITTI-layout root (ROOT/sequences/NN, ROOT/poses/NN.txt)")
    src.add_argument("--images", help="a folder of images of one camera, in name order")
    parser.add_argument("--seqs", nargs="+", default=None, help="sequences of --data (default: 09 10)")
    parser.add_argument("--intrinsics", nargs=4, type=float, metavar=("FX", "FY", "CX", "CY"),
                        help="pixels of the images in --images (required with --images)")
    parser.add_argument("--mode", default="raumvo", choices=odometry.MODES)
    parser.add_argument("--f2f-init", default="pose_net", choices=odometry.F2F_INITS,
                        help="where F2F starts (the paper: the pose network's rotation)")
    parser.add_argument("--f2f-robust", default=None, metavar="MODE",
                        help="robust F2F for matches with outliers: consensus (MSAC + reweighting), huber, cauchy "
                             "or biweight (default: the paper's plain solve)")
    parser.add_argument("--scale-source", default="f2f", choices=odometry.SCALE_SOURCES,
                        help="translation direction scaled in --mode scale_aligned")
    parser.add_argument("--matches", default=None,
                        help="folder of match caches NN.npz (default ROOT/matches; IMAGES/matches.npz for --images)")
    parser.add_argument("--matcher", default=None,
                        help="match while running when no cache exists (e.g. sift); default: require a cache")
    parser.add_argument("--stride", type=int, default=1, help="use every k-th frame")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--max-matches", type=int, default=512)
    parser.add_argument("--confidence", type=float, default=0.9, help="match confidence kept (paper: 0.9)")
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--no-progress", action="store_true")


def _open_sources(args):
    """The sequences of ``--data`` / ``--images``, each checked, and where each one's match cache is:
    ``--matches FOLDER/NN.npz``, else ``ROOT/matches/NN.npz`` (``features.default_cache_path``)
    or ``IMAGES/matches.npz`` for a folder of images."""
    from raumvo_jax import data, evaluation
    from raumvo_jax.features import default_cache_path

    if args.images is not None:
        if args.intrinsics is None:
            raise UserError("--images needs --intrinsics FX FY CX CY (pixels of those images)")
        if args.seqs is not None:
            raise UserError("--seqs belongs to --data; --images reads one folder")
        seq = data.open_image_folder(args.images, tuple(args.intrinsics), stride=args.stride, min_frames=2)
        odometry.check_sequence_for_odometry(seq)
        cache = os.path.join(args.images, "matches.npz") if args.matches is None else \
            default_cache_path(None, seq.name, args.matches)
        return [seq], {seq.name: os.fspath(cache)}
    if args.intrinsics is not None:
        raise UserError("--intrinsics belongs to --images; --data reads calib.txt")
    sequences = evaluation.open_sequences(args.data, sequence_names(args.seqs or ["09", "10"]), stride=args.stride)
    return sequences, {s.name: os.fspath(default_cache_path(args.data, s.name, args.matches)) for s in sequences}


def run(args) -> int:
    from raumvo_jax import evaluation

    settings = odometry.OdometrySettings(mode=args.mode, f2f_init=args.f2f_init, scale_source=args.scale_source,
                                         batch_size=args.batch_size, max_matches=args.max_matches,
                                         confidence_threshold=args.confidence, f2f_robust=args.f2f_robust)
    if args.stride < 1:
        raise UserError(f"--stride must be >= 1, got {args.stride}")
    odometry.check_estimators(settings)
    check_outputs({"--out": args.out}, {"--data": args.data, "--images": args.images, "--matches": args.matches,
                                        "--checkpoint": args.checkpoint})
    sequences, paths = _open_sources(args)  # every sequence checked before the model is loaded
    caches = {}
    if args.mode in odometry.MODES_NEEDING_MATCHES:
        caches = evaluation.load_match_caches(sequences, paths)  # a stale cache is refused
        for seq in sequences:
            if seq.name not in caches and args.matcher is None:
                raise UserError(odometry.missing_matches_message(seq.name, args.data)
                                + f" (looked for {paths[seq.name]})")

    from raumvo_jax.train.model import load_model_for_command

    which = args.which or ("simple_mono_vo" if args.mode == "pose_net" else "raumvo")
    needs_depth = args.mode in odometry.MODES_NEEDING_DEPTH
    model = load_model_for_command(args.checkpoint, which, depth_for=f"--mode {args.mode}" if needs_depth else None)

    os.makedirs(args.out, exist_ok=True)

    def write(report) -> None:  # each sequence's files as soon as it is done
        written = report.save(args.out)
        s = report.result.summary()
        fallback = ""
        if args.mode in odometry.MODES_USING_F2F:
            fallback = (f", F2F's rotation on {s['f2f_rotation_used']} of {s['pairs']} pairs (the pose network's on "
                        f"the rest)")
        print(f"{report.name}: {s['frames']} frames in {s['timings_s']['total']:.1f} s{fallback} -> {written['kitti']}")

    only_odometry = evaluation.EvaluationSettings(odometry=settings, metrics=False, depth=False)
    evaluation.evaluate_checkpoint(model, sequences, only_odometry, matches=caches, matcher=args.matcher,
                                   progress=not args.no_progress, on_sequence=write)
    print(f"trajectories in {args.out} (KITTI .txt, TUM .tum, per-pair .diagnostics.csv); "
          f"score them with `raumvo evaluate`")
    return 0
