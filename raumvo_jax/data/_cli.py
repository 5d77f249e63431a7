"""``raumvo synth``: write a synthetic KITTI-like dataset."""

from __future__ import annotations

import argparse
import json


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WxH, e.g. 640x192, got {text!r}") from None
    return w, h


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="root folder of the KITTI layout to write")
    parser.add_argument("--sequences", type=int, default=11, help="number of sequences 00, 01, ... (default 11)")
    parser.add_argument("--frames", type=int, default=500, help="frames per sequence at 10 Hz (default 500)")
    parser.add_argument("--size", type=_size, default=(640, 192), help="image size WxH (default 640x192)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the world and trajectories (default 0)")
    parser.add_argument("--noise", type=float, default=0.0, help="std of Gaussian sensor noise in [0, 1] units")
    parser.add_argument("--workers", type=int, default=2,
                        help="sequences rendered at once in separate processes (default 2, one per core here)")
    parser.add_argument("--overwrite", action="store_true", help="replace sequences in a non-empty --out")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args) -> int:
    from raumvo_jax._paths import check_outputs
    from raumvo_jax.data.synthetic import synthesize

    check_outputs({"--out": args.out}, {})  # synth reads nothing but must not write into the weights cache

    if not 1 <= args.sequences <= 100:
        raise ValueError(f"--sequences must be in 1..100, got {args.sequences}")
    if not 0.0 <= args.noise < 0.5:
        raise ValueError(f"--noise must be in [0, 0.5), got {args.noise}")
    manifest = synthesize(args.out, args.sequences, args.frames, args.size, args.seed, overwrite=args.overwrite,
                          noise_std=args.noise, progress=not args.quiet, workers=args.workers)
    frames = args.sequences * args.frames
    print(json.dumps({"out": args.out, "sequences": args.sequences, "frames": frames,
                      "frames_per_s": round(frames / max(manifest["elapsed_s"], 1e-9), 2),
                      "train": manifest["train"], "test": manifest["test"]}))
    return 0
