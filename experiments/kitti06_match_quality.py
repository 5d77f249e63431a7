"""Quality of the disk+lightglue matches on the six real KITTI-06 pairs (issue 15 item 4).

For each image size and keypoint setting asked for, every pair of ``PAIRS`` (below; the matcher
tests score the same pairs) is matched (``match(detect(a), detect(b))``, the matcher's other
settings at their defaults) and scored by ``features.quality.match_quality`` against the ground-truth geometry: matches at
confidence >= 0.9, the fraction of them within 1 px Sampson distance, and plain F2F's rotation
error (``robust=None``, the paper's; identity start, float32). The issue's targets: >= 200
confident matches, >= 95 % within 1 px (90 % on 13-17, three frames apart), F2F within 0.05 deg on
the five temporal pairs (not the stereo pair L/R).

    python experiments/kitti06_match_quality.py --data ../shared/data [--sizes native 640x192]
        [--subpixel on off] [--max-keypoints 1024] [--out quality.json]

Prints a markdown table and writes the rows as JSON with ``--out``.
"""

from __future__ import annotations

import argparse
import json
import os
import pathlib
import sys
import time

sys.path.insert(0, os.fspath(pathlib.Path(__file__).resolve().parents[1]))

# The real pairs of ``../shared/data/kitti_odometry/frames_06`` (issue 6's): (label, file a, file b,
# frame a, frame b); frame b None: the right camera of frame a (stereo, a pure translation along +x,
# identity rotation). 13-17 is the wide-baseline pair (4 frames).
PAIRS = (
    ("12-13 grey", "kitti06-12.png", "kitti06-13.png", 12, 13),
    ("435-436 grey", "kitti06-435.png", "kitti06-436.png", 435, 436),
    ("12-13 colour", "kitti06-12-color.png", "kitti06-13-color.png", 12, 13),
    ("13-14 colour", "kitti06-13-color.png", "kitti06-14-color.png", 13, 14),
    ("13-17 colour", "kitti06-13-color.png", "kitti06-17-color.png", 13, 17),
    ("12 L/R grey", "kitti06-12.png", "kitti06-12-R.png", 12, None),
)


def load_pair(data, pair, size=None):
    """One pair of :data:`PAIRS` from ``data`` (``../shared/data``): ``(image_a, image_b)`` (H, W, 3)
    uint8 RGB, ``T_a_b`` (4, 4) from ``poses/06.txt`` (or the stereo baseline), ``K`` (3, 3) for
    ``size`` (W, H; None: the native 1226x370). See ``raumvo_jax.data.read_frame_pair``."""
    from raumvo_jax.data import read_frame_pair

    root = pathlib.Path(data) / "kitti_odometry"
    _, file_a, file_b, frame_a, frame_b = pair
    temporal = {} if frame_b is None else {"poses": root / "poses" / "06.txt", "frames": (frame_a, frame_b)}
    return read_frame_pair(root / "frames_06" / file_a, root / "frames_06" / file_b, root / "calib" / "06_calib.txt",
                           size=size, **temporal)


def _size(text: str):
    if text == "native":
        return None
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be 'native' or WxH (e.g. 640x192), got {text!r}") from None
    return (w, h)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=pathlib.Path, default=pathlib.Path(__file__).resolve().parents[2] / "shared"
                        / "data", help="the shared data folder (kitti_odometry/frames_06 ...)")
    parser.add_argument("--sizes", nargs="+", type=_size, default=[None, (640, 192)], metavar="SIZE",
                        help="'native' (1226x370) and/or WxH (default: native 640x192)")
    parser.add_argument("--subpixel", nargs="+", choices=["on", "off"], default=["on", "off"])
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--out", type=pathlib.Path, default=None)
    args = parser.parse_args(argv)
    if not (args.data / "kitti_odometry" / "frames_06").is_dir():
        parser.error(f"--data {args.data}: no kitti_odometry/frames_06 folder (the shared data)")

    from raumvo_jax.features import get_matcher
    from raumvo_jax.features.quality import match_quality

    rows = []
    print("| size | subpixel | pair | confident | within 1 px | plain F2F error deg | s per pair (detect both + match) |")
    print("|---|---|---|---|---|---|---|")
    for setting in args.subpixel:
        matcher = get_matcher("disk+lightglue", max_keypoints=args.max_keypoints, subpixel=setting == "on")
        for size in args.sizes:
            for i, pair in enumerate(PAIRS):
                a, b, T_a_b, K = load_pair(args.data, pair, size)
                if i == 0:  # compiled before timing (one program per image size)
                    matcher.match(matcher.detect(a), matcher.detect(b))
                t = time.perf_counter()
                matches = matcher.match(matcher.detect(a), matcher.detect(b))
                seconds = time.perf_counter() - t
                q = match_quality(matches, T_a_b, K)
                label = "native" if size is None else f"{size[0]}x{size[1]}"
                rows.append({"size": label, "subpixel": setting, "pair": pair[0], "seconds": seconds, **q})
                print(f"| {label} | {setting} | {pair[0]} | {q['confident']} | {q['inlier_fraction']:.3f} | "
                      f"{q['f2f_rotation_error_deg']:.4f} | {seconds:.2f} |", flush=True)
    if args.out is not None:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
