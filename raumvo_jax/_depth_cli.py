"""``raumvo depth``: a checkpoint and images -> depth maps, disparity pictures and depth errors.

Examples::

    raumvo depth --checkpoint runs/cpu_small --data ROOT --seqs 09 --out DIR
    raumvo depth --checkpoint runs/cpu_small --images FOLDER --gt DEPTHS --out DIR --which simple_mono_vo
    raumvo depth --checkpoint runs/cpu_small --raw KITTI_RAW --split eigen/test_files.txt --out DIR

Writes, per sequence (``--images``: named after its folder), ``DIR/NN/<frame>.npy`` (float32
depth in metres up to the network's scale, at the frame's own size) and
``DIR/NN/<frame>_disp.png`` (the disparity colour-mapped as Monodepth2's ``test_simple.py``,
:func:`raumvo_jax.eval.depth.disparity_image`). With ground truth (``--gt`` FOLDER of
``<frame>.npy`` depths in metres, 0 = none, for one sequence; for ``--data`` by default the
world's own ``ROOT/sequences/NN/depth/``), Eigen et al.'s seven errors per sequence, with both
per-image (``median``) and per-sequence (``sequence_median``) scaling, go to
``DIR/depth_metrics.json`` and ``DIR/depth_metrics.md`` (:mod:`raumvo_jax.eval.depth`).

``--raw ROOT``: a KITTI raw root (``ROOT/DATE/DRIVE/image_02/data``, ``velodyne_points/data``,
``ROOT/DATE/calib_*.txt``, :mod:`raumvo_jax.data.kitti_raw`); the ground truth is each frame's
Velodyne scan projected as Monodepth2's ``generate_depth_map`` (``--lidar-depth velodyne``, the
default: the point's Velodyne x, as Monodepth2's ``export_gt_depth.py`` makes the Eigen split's
ground truth; ``camera``: z in the camera), stored as float32 as that script does, with the
Garg crop by default. ``--split FILE`` (Monodepth2's ``folder frame side`` lines) scores its
frames as one set named after the file (Eigen's numbers: means over all its images); the maps
go to ``DIR/DRIVE/`` (``DRIVE_image_03`` for side ``r``). Without ``--split`` every drive under
ROOT (camera 2) is a sequence of its own.

Every input is checked before the model is loaded; outputs are written to hidden temporary
folders and files beside their final names and moved into place only when every sequence is
done, so a failed run leaves nothing half written.
"""

from __future__ import annotations

import argparse
import itertools
import os
import shutil
import tempfile

import numpy as np

from raumvo_jax._errors import UserError
from raumvo_jax._paths import check_outputs, sequence_names
from raumvo_jax.eval import depth as D

SCALINGS_REPORTED = ("median", "sequence_median")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--checkpoint", required=True, help="run folder written by `raumvo train`")
    parser.add_argument("--which", default="raumvo", choices=("raumvo", "simple_mono_vo", "latest"),
                        help="which checkpoint of the run: 'raumvo' (best of phase 2, the default), "
                             "'simple_mono_vo' (best of phase 1) or 'latest'")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--data", help="KITTI-layout root (ROOT/sequences/NN/image_2)")
    src.add_argument("--images", help="a folder of images, in name order")
    src.add_argument("--raw", help="KITTI raw root (ROOT/DATE/DRIVE/image_02/data, velodyne_points/data, "
                                   "ROOT/DATE/calib_*.txt): ground truth from the Velodyne scans")
    parser.add_argument("--split", default=None,
                        help="with --raw: a Monodepth2 split file of 'DATE/DRIVE FRAME SIDE' lines (side l or r), "
                             "scored as one set (default: every drive under ROOT, camera 2)")
    parser.add_argument("--lidar-depth", default=None, choices=("velodyne", "camera"),
                        help="with --raw: the depth of a LiDAR point, its Velodyne x (Monodepth2's Eigen ground "
                             "truth, the default) or its z in the camera")
    parser.add_argument("--seqs", nargs="+", default=None, help="sequences of --data (default: 09 10)")
    parser.add_argument("--gt", default=None,
                        help="folder of ground-truth depths <frame>.npy (metres, 0 = none) for the one sequence; "
                             "--data default: ROOT/sequences/NN/depth when it exists")
    parser.add_argument("--crop", default=None, choices=(*D.CROPS, "none"),
                        help="evaluate inside a KITTI crop only (default: garg with --raw, none otherwise)")
    parser.add_argument("--min-depth", type=float, default=1e-3, help="ground truth kept above this (m)")
    parser.add_argument("--max-depth", type=float, default=80.0, help="ground truth kept below this (m); "
                        "predictions are clipped to [min, max] after scaling")
    parser.add_argument("--batch-size", type=int, default=8)
    parser.add_argument("--out", required=True, help="output folder")
    parser.add_argument("--no-progress", action="store_true")


def _stem(path: str) -> str:
    return os.path.splitext(os.path.basename(path))[0]


def _ground_truth(seq, folder: str, min_depth: float, max_depth: float) -> list[str]:
    """The ground-truth file of every frame of ``seq`` in ``folder``, checked (one-line UserError)."""
    if not os.path.isdir(folder):
        raise UserError(f"--gt {folder}: ground-truth folder not found")
    have = {_stem(e) for e in os.listdir(folder) if e.endswith(".npy") and not e.startswith(".")}
    stems = [_stem(p) for p in seq.paths]
    missing = [s for s in stems if s not in have]
    if missing or len(have) != len(stems):
        what = f"no {missing[0]}.npy for frame {os.path.basename(seq.paths[stems.index(missing[0])])}" if missing \
            else f"{sorted(have - set(stems))[0]}.npy matches no frame"
        raise UserError(f"{folder}: {len(have)} depth maps (.npy) for the {len(stems)} frames of sequence "
                        f"{seq.name}, they do not line up ({what})")
    w, h = seq.image_size
    paths = [os.path.join(folder, s + ".npy") for s in stems]
    any_valid = False
    for path in paths:
        try:
            gt = np.load(path, mmap_mode="r")
        except (OSError, ValueError) as exc:
            raise UserError(f"{path}: cannot read ground-truth depth ({exc})") from None
        if gt.shape != (h, w) or not np.issubdtype(gt.dtype, np.floating):
            raise UserError(f"{path}: ground-truth depth of shape {gt.shape} ({gt.dtype}), the frames are {w}x{h}: "
                            f"expected a float array of shape {(h, w)}")
        if np.isnan(gt).any():
            raise UserError(f"{path}: ground-truth depth has NaN values (use 0 for 'no ground truth')")
        any_valid = any_valid or bool(((gt > min_depth) & (gt < max_depth)).any())
    if not any_valid:
        raise UserError(f"{folder}: no ground-truth depth of sequence {seq.name} lies in ({min_depth:g}, "
                        f"{max_depth:g}) m (all invalid)")
    return paths


def _sources(args) -> list[tuple]:
    """``[(name, [(sequence, ground truth or None)])]``, every input checked: one entry per
    set of frames scored together; a ground truth is a callable returning the (H, W) depths of
    its sequence's frames in order."""
    from raumvo_jax import data

    if args.raw is not None:
        return _raw_sources(args)
    for option in ("split", "lidar_depth"):
        if getattr(args, option) is not None:
            raise UserError(f"--{option.replace('_', '-')} belongs to --raw (a KITTI raw root)")
    if args.images is not None:
        if args.seqs is not None:
            raise UserError("--seqs belongs to --data; --images reads one folder")
        # depth needs no intrinsics: the unit matrix only satisfies the reader
        seqs = [data.open_image_folder(args.images, (1.0, 1.0, 0.0, 0.0), min_frames=1)]
    else:
        names = sequence_names(args.seqs or ["09", "10"])
        if args.gt is not None and len(names) != 1:
            raise UserError(f"--gt holds the depths of one sequence; give one --seqs, not {len(names)}")
        seqs = [data.open_kitti_sequence(args.data, name, min_frames=1) for name in names]
    out = []
    for seq in seqs:
        folder = args.gt
        if folder is None and args.data is not None:
            own = os.path.join(args.data, "sequences", seq.name, "depth")
            folder = own if os.path.isdir(own) else None
        paths = None if folder is None else _ground_truth(seq, folder, args.min_depth, args.max_depth)
        out.append((seq.name, [(seq, None if paths is None else (lambda p=paths: (np.load(f) for f in p)))]))
    return out


def _raw_sources(args) -> list[tuple]:
    """The sources of ``--raw``: the split as one set, or every drive under the root as its own."""
    from raumvo_jax import data

    for option in ("seqs", "gt"):
        if getattr(args, option) is not None:
            raise UserError(f"--{option} belongs to --data / --images; --raw's ground truth is its Velodyne scans")
    velodyne = (args.lidar_depth or "velodyne") == "velodyne"

    def lidar(drive):  # float32, as Monodepth2's export_gt_depth.py stores the Eigen ground truth
        return lambda: (drive.lidar_depth(i, velodyne_depth=velodyne).astype(np.float32)
                        for i in range(drive.sequence.num_frames))

    if args.split is not None:
        drives = data.open_kitti_raw_split(args.raw, args.split)
        return [(_stem(args.split), [(d.sequence, lidar(d)) for d in drives])]
    drives = [data.open_kitti_raw_drive(args.raw, folder) for folder in data.list_kitti_raw_drives(args.raw)]
    return [(d.sequence.name, [(d.sequence, lidar(d))]) for d in drives]


def _write_sequence(seq, model, folder: str, batch_size: int, progress: bool):
    """Predict every frame of ``seq``; write its .npy and PNG into ``folder``; yield the depth."""
    import cv2

    from raumvo_jax.odometry import network_frame

    frames = (network_frame(seq.image(i), model.image_size) for i in range(seq.num_frames))
    predictions = D.predict_depths(model.predict_depth, frames, batch_size=batch_size, progress=progress,
                                   total=seq.num_frames)
    for path, depth in zip(seq.paths, predictions):
        depth = D.resize_depth(depth, seq.image_size)  # Monodepth2: the disparity resized to the frame
        stem = os.path.join(folder, _stem(path))
        np.save(stem + ".npy", depth.astype(np.float32))
        if not cv2.imwrite(stem + "_disp.png", D.disparity_image(1.0 / depth)[..., ::-1]):
            raise UserError(f"{stem}_disp.png: cannot write the disparity picture")
        yield depth


def _unit_depths(members, model, args, done):
    """The predictions of every sequence of one scored set, each written into its temporary folder."""
    for seq, _ in members:
        tmp = tempfile.mkdtemp(prefix=f".{seq.name}.", suffix=".tmp", dir=args.out)
        done.append((tmp, os.path.join(args.out, seq.name)))
        yield from _write_sequence(seq, model, tmp, args.batch_size, not args.no_progress)


def run(args) -> int:
    if args.batch_size < 1:
        raise UserError(f"--batch-size must be >= 1, got {args.batch_size}")
    if not 0 < args.min_depth < args.max_depth:
        raise UserError(f"need 0 < --min-depth < --max-depth, got {args.min_depth:g} and {args.max_depth:g}")
    args.crop = None if args.crop == "none" else args.crop or ("garg" if args.raw is not None else None)
    sources = _sources(args)  # every sequence and ground truth checked before the model is loaded
    names = [seq.name for _, members in sources for seq, _ in members]
    if len(set(names)) != len(names):
        raise UserError(f"sequences given twice: {' '.join(names)}")
    check_outputs({"--out": args.out}, {"--data": args.data, "--images": args.images, "--raw": args.raw,
                                        "--split": args.split, "--gt": args.gt, "--checkpoint": args.checkpoint},
                  replaced=[os.path.join(args.out, n) for n in names])  # OUT/NN is replaced as a whole
    from raumvo_jax.train.model import load_model_for_command

    model = load_model_for_command(args.checkpoint, args.which, depth_for="")

    os.makedirs(args.out, exist_ok=True)
    done: list[tuple[str, str]] = []  # (temporary folder, final folder)
    metrics = {}
    try:
        for name, members in sources:
            depths = _unit_depths(members, model, args, done)
            count = sum(seq.num_frames for seq, _ in members)
            if members[0][1] is None:
                for _ in depths:
                    pass
                print(f"{name}: {count} depth maps")
                continue
            gt_depths = itertools.chain.from_iterable(gt() for _, gt in members)
            errors = D.sequence_depth_errors(depths, gt_depths, scalings=SCALINGS_REPORTED,
                                             min_depth=args.min_depth, max_depth=args.max_depth, crop=args.crop)
            metrics[name] = errors
            e = errors["median"]
            print(f"{name}: {count} depth maps; median scaling abs_rel {e['abs_rel']:.3f}, "
                  f"a1 {e['a1']:.3f}; sequence scaling abs_rel {errors['sequence_median']['abs_rel']:.3f}")
        for tmp, final in done:
            if os.path.isdir(final):
                shutil.rmtree(final)
            os.replace(tmp, final)
        done = []
    finally:
        for tmp, _ in done:
            shutil.rmtree(tmp, ignore_errors=True)

    if metrics:
        from raumvo_jax._atomic import atomic_write_json, atomic_write_text

        report = {"checkpoint": os.path.abspath(args.checkpoint), "which": args.which, "crop": args.crop,
                  "min_depth": args.min_depth, "max_depth": args.max_depth, "sequences": metrics,
                  **({"lidar_depth": args.lidar_depth or "velodyne"} if args.raw is not None else {}),
                  "protocol": "Eigen et al. 2014 errors as Monodepth2's evaluate_depth.py (means over images); "
                              "median: per-image median(gt)/median(pred); sequence_median: one scale, the median "
                              "of the per-image ratios; predictions clipped to [min_depth, max_depth] after scaling"}
        atomic_write_json(os.path.join(args.out, "depth_metrics.json"), report)
        atomic_write_text(os.path.join(args.out, "depth_metrics.md"),
                          f"Depth errors of {args.checkpoint} ({args.which}), ground truth in "
                          f"({args.min_depth:g}, {args.max_depth:g}) m, crop {args.crop or 'none'}\n\n"
                          + D.format_depth_table(metrics))
        print(f"depth errors in {os.path.join(args.out, 'depth_metrics.md')}")
    print(f"depth maps (.npy, metres) and disparity pictures (_disp.png) in {args.out}")
    return 0
