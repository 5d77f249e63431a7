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
    from raumvo_jax import data

    if args.images is not None:
        if args.intrinsics is None:
            raise UserError("--images needs --intrinsics FX FY CX CY (pixels of those images)")
        if args.seqs is not None:
            raise UserError("--seqs belongs to --data; --images reads one folder")
        seq = data.open_image_folder(args.images, tuple(args.intrinsics), stride=args.stride, min_frames=2)
        odometry.check_sequence_for_odometry(seq)
        cache = os.path.join(args.matches or args.images, "matches.npz" if args.matches is None else f"{seq.name}.npz")
        return [(seq, cache)]
    if args.intrinsics is not None:
        raise UserError("--intrinsics belongs to --images; --data reads calib.txt")
    out = []
    for name in sequence_names(args.seqs or ["09", "10"]):
        seq = data.open_kitti_sequence(args.data, name, stride=args.stride)
        odometry.check_sequence_for_odometry(seq)
        out.append((seq, os.path.join(args.matches or os.path.join(args.data, "matches"), f"{name}.npz")))
    return out


def run(args) -> int:
    settings = odometry.OdometrySettings(mode=args.mode, f2f_init=args.f2f_init, scale_source=args.scale_source,
                                         batch_size=args.batch_size, max_matches=args.max_matches,
                                         confidence_threshold=args.confidence, f2f_robust=args.f2f_robust)
    if args.stride < 1:
        raise UserError(f"--stride must be >= 1, got {args.stride}")
    odometry.check_estimators(settings)
    check_outputs({"--out": args.out}, {"--data": args.data, "--images": args.images, "--matches": args.matches,
                                        "--checkpoint": args.checkpoint})
    sources = _open_sources(args)  # every sequence checked before the model is loaded

    needs_matches = args.mode in odometry.MODES_NEEDING_MATCHES
    caches = {}
    if needs_matches:
        from raumvo_jax.features import load_match_cache

        for seq, path in sources:
            if os.path.exists(path):
                caches[seq.name] = load_match_cache(path, sequence=seq)  # a stale cache is refused
            elif args.matcher is None:
                raise UserError(odometry.missing_matches_message(seq.name, args.data) + f" (looked for {path})")

    from raumvo_jax.train.model import load_model_for_command

    which = args.which or ("simple_mono_vo" if args.mode == "pose_net" else "raumvo")
    needs_depth = args.mode in odometry.MODES_NEEDING_DEPTH
    model = load_model_for_command(args.checkpoint, which, depth_for=f"--mode {args.mode}" if needs_depth else None)

    os.makedirs(args.out, exist_ok=True)
    for seq, _ in sources:
        result = odometry.run_sequence(seq, model, settings, match_cache=caches.get(seq.name), matcher=args.matcher,
                                       frame_stride=args.stride, progress=not args.no_progress, data_root=args.data)
        stamps = seq.times if seq.times is not None else None
        paths = odometry.save_result(args.out, result, timestamps=stamps, frame_stride=args.stride)
        s = result.summary()
        fallback = ""
        if args.mode in odometry.MODES_USING_F2F:
            fallback = f", F2F fell back to the pose network on {s['f2f_failed']} of {s['pairs']} pairs"
        print(f"{seq.name}: {s['frames']} frames in {s['timings_s']['total']:.1f} s{fallback} -> {paths['kitti']}")
    print(f"trajectories in {args.out} (KITTI .txt, TUM .tum, per-pair .diagnostics.csv); "
          f"score them with `raumvo evaluate`")
    return 0
