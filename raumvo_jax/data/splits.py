"""Train / test splits of a KITTI-layout root (KITTI odometry: 00-08 train, 09-10 test)."""

from __future__ import annotations

import json
import os

from raumvo_jax.data.kitti import list_kitti_sequences, open_kitti_sequence
from raumvo_jax.data.sequence import DataError, Sequence

__all__ = ["KITTI_TRAIN", "KITTI_TEST", "split_names", "open_split"]

KITTI_TRAIN = tuple(f"{i:02d}" for i in range(9))
KITTI_TEST = ("09", "10")


def split_names(root: str, split: str = "train") -> list[str]:
    """Sequence names of ``split`` ("train", "test" or "all") present under ``root``.

    A synthetic root's ``synth.json`` defines the split; otherwise KITTI's (00-08 / 09-10).
    """
    if split not in ("train", "test", "all"):
        raise DataError(f"split must be 'train', 'test' or 'all', got {split!r}")
    present = list_kitti_sequences(root)
    if split == "all":
        return present
    manifest = os.path.join(root, "synth.json")
    wanted = KITTI_TRAIN if split == "train" else KITTI_TEST
    if os.path.isfile(manifest):
        try:
            with open(manifest) as f:
                wanted = tuple(json.load(f)[split])
        except (OSError, ValueError, KeyError) as exc:
            raise DataError(f"{manifest}: cannot read the '{split}' split ({exc})") from None
    names = [n for n in present if n in wanted]
    if not names:
        raise DataError(f"{root}: no sequences of the {split} split ({', '.join(wanted)}) found")
    return names


def open_split(root: str, split: str = "train", camera: str | None = None, stride: int = 1) -> list[Sequence]:
    """Open every sequence of ``split`` under ``root`` (all checks run before returning)."""
    return [open_kitti_sequence(root, n, camera=camera, stride=stride) for n in split_names(root, split)]
