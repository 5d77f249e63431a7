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


# Bytes per pixel a frame being rendered cannot do without: the float64 ray directions (24), the
# float32 depth (4), the uint8 image (3) and the float32 shade (4); the renderer holds more.
_RENDER_BYTES_PER_PIXEL = 35


def host_memory() -> int | None:
    """Physical memory of this machine in bytes (None where the OS does not say); also what
    ``raumvo train`` checks its config against (:mod:`raumvo_jax.train.preflight`)."""
    import os

    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))
    except (AttributeError, OSError, ValueError):
        return None


def check_options(args) -> None:
    """Every option of ``raumvo synth``, checked before anything is created (one line naming it)."""
    if not 1 <= args.sequences <= 100:
        raise ValueError(f"--sequences must be in 1..100, got {args.sequences}")
    if args.frames < 3:
        raise ValueError(f"--frames must be >= 3 (a triplet), got {args.frames}")
    if not 0.0 <= args.noise < 0.5:
        raise ValueError(f"--noise must be in [0, 0.5), got {args.noise}")
    if args.workers < 1:
        raise ValueError(f"--workers must be >= 1, got {args.workers}")
    w, h = args.size
    if w < 8 or h < 8:
        raise ValueError(f"--size must be at least 8x8, got {w}x{h}")
    have = host_memory()
    need = min(args.workers, args.sequences) * w * h * _RENDER_BYTES_PER_PIXEL
    if have is not None and need > have:
        raise ValueError(f"--size {w}x{h}: rendering needs at least {need / 2 ** 30:.1f} GiB "
                         f"({min(args.workers, args.sequences)} worker(s)), this machine has {have / 2 ** 30:.1f} GiB")


def run(args) -> int:
    from raumvo_jax._paths import check_outputs
    from raumvo_jax.data.synthetic import synthesize

    check_options(args)
    check_outputs({"--out": args.out}, {})  # synth reads nothing but must not write into the weights cache
    manifest = synthesize(args.out, args.sequences, args.frames, args.size, args.seed, overwrite=args.overwrite,
                          noise_std=args.noise, progress=not args.quiet, workers=args.workers)
    frames = args.sequences * args.frames
    print(json.dumps({"out": args.out, "sequences": args.sequences, "frames": frames,
                      "frames_per_s": round(frames / max(manifest["elapsed_s"], 1e-9), 2),
                      "train": manifest["train"], "test": manifest["test"]}))
    return 0
