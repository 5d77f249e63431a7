"""``raumvo match``: build the match cache of KITTI-layout sequences."""

from __future__ import annotations

import argparse
import pathlib

from raumvo_jax.features._api import MATCHER_NAMES


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", required=True, type=pathlib.Path,
                        help="KITTI-layout root (ROOT/sequences/NN/image_2/*.png)")
    parser.add_argument("--seqs", required=True, nargs="+", metavar="NN", help="sequence names, e.g. 00 01")
    parser.add_argument("--matcher", default="sift", choices=MATCHER_NAMES, help="matcher (default: sift)")
    parser.add_argument("--out", type=pathlib.Path, default=None,
                        help="cache folder (default: ROOT/matches, where training and odometry look first)")
    parser.add_argument("--image-size", nargs=2, type=int, default=(640, 192), metavar=("W", "H"),
                        help="frames are resized to this size before matching (default: 640 192)")
    parser.add_argument("--stride", type=int, default=1, help="match frames (i, i + stride) (default: 1)")
    parser.add_argument("--max-keypoints", type=int, default=None,
                        help="keypoints per image (default: 2000 for sift/orb, 1024 for superpoint+superglue "
                        "and disk+lightglue)")
    parser.add_argument("--superpoint-weights", type=pathlib.Path, default=None,
                        help="superpoint_v1.pth (needs torch) or its .npz state dict")
    parser.add_argument("--superglue-weights", type=pathlib.Path, default=None,
                        help="superglue_outdoor.pth / superglue_indoor.pth (needs torch) or its .npz state dict")
    parser.add_argument("--no-subpixel", action="store_true",
                        help="disk+lightglue: DISK's integer keypoints, as the reference implementation "
                             "(default: refined to sub-pixel)")
    parser.add_argument("--chunk-pairs", type=int, default=100, help="pairs per resumable chunk (default: 100)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace a cache made with other settings (a stale cache, whose images changed, is "
                             "rebuilt without it)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    import sys

    from raumvo_jax._paths import check_outputs, sequence_names
    from raumvo_jax.features._api import get_matcher
    from raumvo_jax.features.cache import build_match_cache, load_match_cache

    names = sequence_names(args.seqs)
    own = args.data / "matches"  # the data root's own cache folder: where this command writes by default
    check_outputs({"--out": args.out or own}, {"--data": args.data, "--superpoint-weights": args.superpoint_weights,
                                               "--superglue-weights": args.superglue_weights}, allowed=[own])
    settings = {}
    if args.max_keypoints is not None:
        settings["max_keypoints"] = args.max_keypoints
    if args.matcher == "superpoint+superglue":
        settings["superpoint_weights"] = args.superpoint_weights
        settings["superglue_weights"] = args.superglue_weights
    elif args.superpoint_weights or args.superglue_weights:
        raise ValueError(f"--superpoint-weights/--superglue-weights apply to superpoint+superglue, not {args.matcher}")
    if args.no_subpixel:
        if args.matcher != "disk+lightglue":
            raise ValueError(f"--no-subpixel applies to disk+lightglue, not {args.matcher}")
        settings["subpixel"] = False
    matcher = get_matcher(args.matcher, **settings)
    for seq in names:
        path = build_match_cache(args.data, seq, matcher, image_size=tuple(args.image_size), stride=args.stride,
                                 out_dir=args.out, chunk_pairs=args.chunk_pairs, overwrite=args.overwrite,
                                 progress=not args.no_progress, log=lambda line: print(f"raumvo match: {line}",
                                                                                      file=sys.stderr))
        cache = load_match_cache(path)
        confident = int((cache.confidence >= 0.9).sum())
        print(f"{path}: {cache.num_pairs} pairs, {int(cache.counts.sum())} matches "
              f"({confident} with confidence >= 0.9), mean {cache.counts.mean():.1f} per pair")
    return 0
