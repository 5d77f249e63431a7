"""Odometry of a ``raumvo_jax.data`` ``Sequence`` with a loaded model: frames at the network
size, intrinsics resized with them, matches from a cache or a matcher, checks before work."""

from __future__ import annotations

from collections.abc import Sequence as SequenceABC

import numpy as np

from raumvo_jax.odometry._diagnostics import OdometryResult
from raumvo_jax.odometry._driver import run_odometry
from raumvo_jax.odometry._matching import streaming_matcher
from raumvo_jax.odometry._settings import MODES_NEEDING_DEPTH, MODES_NEEDING_MATCHES, OdometrySettings


def network_frame(image, image_size: SequenceABC[int]) -> np.ndarray:
    """(H0, W0, 3) uint8 RGB -> (H, W, 3) float32 in [0, 1] at ``image_size = (W, H)``.

    Resized as the training loader does (``raumvo_jax.data.resize_image``: area averaging when
    shrinking), so the network sees frames at inference as it saw them in training.
    """
    from raumvo_jax.data import resize_image

    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3:
        raise ValueError(f"odometry: expected an (H, W, 3) RGB frame, got shape {image.shape}")
    image = resize_image(image, (int(image_size[0]), int(image_size[1])))
    if image.dtype == np.uint8:
        return image.astype(np.float32) / np.float32(255.0)
    return np.clip(image.astype(np.float32), 0.0, 1.0)


def missing_matches_message(sequence_name: str, root: str | None = None) -> str:
    """The one line said when a mode needs matches and the sequence has no match cache."""
    where = f" --data {root}" if root else ""
    return (f"mode needs keypoint matches and sequence {sequence_name!r} has no match cache: run "
            f"`raumvo match{where} --seqs {sequence_name}` first, or pass --matcher sift to match while running")


def check_sequence_for_odometry(sequence, image_size=None) -> None:
    """Refuse, before any work, a sequence odometry cannot run on (one-line ``ValueError``).

    Fewer than two frames, or intrinsics whose principal point lies outside the image
    (``K`` not belonging to ``sequence.image_size``).
    """
    if sequence.num_frames < 2:
        raise ValueError(f"sequence {sequence.name!r} has {sequence.num_frames} frame(s); odometry needs at least 2")
    w, h = sequence.image_size
    K = np.asarray(sequence.K, np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if not (np.all(np.isfinite(K)) and fx > 0 and fy > 0):
        raise ValueError(f"sequence {sequence.name!r}: intrinsics must be finite with fx, fy > 0, got {K.tolist()}")
    if not (0 <= cx <= w - 1 and 0 <= cy <= h - 1):
        raise ValueError(
            f"sequence {sequence.name!r}: principal point (cx, cy) = ({cx:g}, {cy:g}) lies outside the "
            f"{w}x{h} image: the intrinsics do not belong to this image size")


def _check_cache(sequence, match_cache, frame_stride: int) -> None:
    if int(match_cache.stride) != int(frame_stride):
        raise ValueError(f"match cache of sequence {sequence.name!r} pairs frames {match_cache.stride} apart, "
                         f"the sequence is read with stride {frame_stride}: rebuild the cache with that stride")
    needed = (sequence.num_frames - 1) * int(frame_stride)
    if match_cache.num_pairs < needed:
        raise ValueError(f"match cache of sequence {sequence.name!r} has {match_cache.num_pairs} pairs, "
                         f"the sequence needs {needed}: rebuild it (`raumvo match`)")


def run_sequence(sequence, model, settings: OdometrySettings = OdometrySettings(), *, match_cache=None,
                 matcher=None, frame_stride: int = 1, progress: bool = True, data_root: str | None = None,
                 estimators=None, frames=None) -> OdometryResult:
    """Odometry of a ``raumvo_jax.data`` ``Sequence`` with a loaded ``Model``.

    model: ``raumvo_jax.train.load_model(...)`` (``.image_size``, ``.predict_pose``,
    ``.predict_depth``). Frames are resized to ``model.image_size`` and the intrinsics with
    them. Matches come from ``match_cache`` (a ``MatchCache`` of this sequence, pairs
    ``(k, k + frame_stride)`` in original frame numbers, rescaled from the cache's image size)
    or, without one, from ``matcher`` (a name or a ``Matcher``; matched at the network size).
    ``frame_stride``: the stride the sequence was opened with. ``estimators``: as
    :func:`run_odometry`. ``frames``: (N, H, W, 3) uint8 frames of the sequence already at
    ``model.image_size`` (as :func:`network_frame` makes them; a caller that evaluates the same
    frames repeatedly keeps them), else read and resized here. Bad input: one-line
    ``ValueError`` before any work.
    """
    check_sequence_for_odometry(sequence)
    mode = settings.mode
    size = tuple(int(v) for v in model.image_size)
    if mode in MODES_NEEDING_MATCHES and match_cache is None and matcher is None:
        raise ValueError(missing_matches_message(sequence.name, data_root))
    if match_cache is not None and mode in MODES_NEEDING_MATCHES:
        _check_cache(sequence, match_cache, frame_stride)
    from raumvo_jax.geometry import camera

    K_net = np.asarray(camera.resize_intrinsics(np.asarray(sequence.K, np.float64), tuple(sequence.image_size), size))

    kept: dict[int, np.ndarray] = {}

    def frame(i: int) -> np.ndarray:
        if frames is not None:
            return frames[i].astype(np.float32) / np.float32(255.0)
        if i not in kept:
            if len(kept) > 4 * settings.batch_size + 2:
                kept.pop(next(iter(kept)))
            kept[i] = network_frame(sequence.image(i), size)
        return kept[i]

    pair_matches, match_size = None, None
    if mode in MODES_NEEDING_MATCHES:
        if match_cache is not None:
            match_size = tuple(int(v) for v in match_cache.image_size)

            def pair_matches(p: int):
                return match_cache.pair(p * int(frame_stride))  # cache pairs are indexed by original frame
        else:
            def image_u8(i: int) -> np.ndarray:
                return np.clip(np.rint(frame(i) * 255.0), 0, 255).astype(np.uint8)

            pair_matches = streaming_matcher(matcher, image_u8)

    predict_depth = getattr(model, "predict_depth", None) if mode in MODES_NEEDING_DEPTH else None
    return run_odometry(sequence.name, sequence.num_frames, frame, model.predict_pose, settings, K=K_net,
                        pair_matches=pair_matches, match_size=match_size, predict_depth=predict_depth,
                        estimators=estimators, progress=progress)
