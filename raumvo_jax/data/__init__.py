"""Data: the synthetic KITTI-like world, sequence readers, the triplet sampler and the loader.

- Sequences: :func:`open_kitti_sequence`, :func:`open_image_folder` -> :class:`Sequence`;
  :func:`open_split` opens the train or test sequences of a KITTI-layout root.
- KITTI raw: :func:`open_kitti_raw_drive`, :func:`open_kitti_raw_split` -> :class:`RawDrive`
  (a ``Sequence`` with its calibration and Velodyne scans); :func:`lidar_depth`: a scan's depth
  ground truth as Monodepth2's ``generate_depth_map``.
- Training batches: :class:`TripletLoader` (see ``docs/INTERFACES.md``, "Training batches").
- Synthetic world: :func:`synthesize` (the ``raumvo synth`` command), :func:`make_trajectory`,
  :func:`make_city`, :class:`Renderer`, :func:`kitti_like_intrinsics`.
"""

from raumvo_jax.data.augment import ColorJitter, apply_color_jitter, flip_triplet, sample_color_jitter
from raumvo_jax.data.folder import open_image_folder, read_intrinsics
from raumvo_jax.data.kitti import list_kitti_sequences, open_kitti_sequence, read_pose_file
from raumvo_jax.data.kitti_raw import (
    RawCalib,
    RawDrive,
    lidar_depth,
    list_kitti_raw_drives,
    open_kitti_raw_drive,
    open_kitti_raw_split,
    project_scan,
    read_raw_calib,
    read_split_file,
    read_velodyne,
)
from raumvo_jax.data.loader import TripletLoader, prepare_matches, resize_image
from raumvo_jax.data.sampler import TripletSampler
from raumvo_jax.data.sequence import DataError, Sequence, image_size_of
from raumvo_jax.data.splits import KITTI_TEST, KITTI_TRAIN, open_split, split_names
from raumvo_jax.data.synthetic import (
    City,
    Renderer,
    Trajectory,
    kitti_like_intrinsics,
    make_city,
    make_trajectory,
    prepare_world,
    synthesize,
)

__all__ = [
    "Sequence",
    "DataError",
    "image_size_of",
    "open_kitti_sequence",
    "open_image_folder",
    "read_intrinsics",
    "read_pose_file",
    "list_kitti_sequences",
    "RawCalib",
    "RawDrive",
    "lidar_depth",
    "project_scan",
    "read_raw_calib",
    "read_velodyne",
    "read_split_file",
    "open_kitti_raw_drive",
    "open_kitti_raw_split",
    "list_kitti_raw_drives",
    "open_split",
    "split_names",
    "KITTI_TRAIN",
    "KITTI_TEST",
    "TripletSampler",
    "TripletLoader",
    "prepare_matches",
    "resize_image",
    "ColorJitter",
    "sample_color_jitter",
    "apply_color_jitter",
    "flip_triplet",
    "City",
    "Trajectory",
    "Renderer",
    "make_city",
    "make_trajectory",
    "kitti_like_intrinsics",
    "synthesize",
    "prepare_world",
]
