"""The odometry driver: frames, a pose function and matches -> a trajectory, for any mode.

The driver runs the pose network (every mode's fallback), pads the matches, runs the mode's
rotation source and then its translation source (``MODE_SOURCES``, estimators of
``_registry``), takes each estimate where it is valid (``select_motion``) and chains the
relative poses into the trajectory.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np

from raumvo_jax.odometry._batching import progress_bar
from raumvo_jax.odometry._diagnostics import OdometryResult, PairDiagnostics
from raumvo_jax.odometry._estimators import Estimate, Estimator, Pairs, PoseNetwork
from raumvo_jax.odometry._matching import pad_matches
from raumvo_jax.odometry._motion import chain, select_motion
from raumvo_jax.odometry._registry import estimators_for
from raumvo_jax.odometry._settings import MODES_NEEDING_DEPTH, MODES_NEEDING_MATCHES, OdometrySettings, check_mode


def _check_inputs(name: str, num_frames: int, settings: OdometrySettings, K, pair_matches, predict_depth) -> None:
    """One-line ``ValueError`` before any work for a sequence or an input the mode cannot run with."""
    check_mode(settings.mode, settings.f2f_init, settings.scale_source)
    mode = settings.mode
    if num_frames < 2:
        raise ValueError(f"odometry: sequence {name!r} has {num_frames} frame(s); odometry needs at least 2")
    if mode in MODES_NEEDING_MATCHES and (pair_matches is None or K is None):
        raise ValueError(f"odometry: mode {mode!r} needs matches and intrinsics K for sequence {name!r}")
    if mode in MODES_NEEDING_DEPTH and predict_depth is None:
        raise ValueError(f"odometry: mode {mode!r} needs a depth network (predict_depth)")


def _match_pairs(pairs: Pairs, settings: OdometrySettings, K, pair_matches, match_size) -> None:
    """Fill ``pairs`` with the padded matches of every pair, rescaled to the frames' size."""
    t0 = time.perf_counter()
    matches = [pair_matches(p) for p in progress_bar(range(pairs.num_pairs), pairs.num_pairs, "matches",
                                                     pairs.progress)]
    pairs.timings["matching"] = time.perf_counter() - t0
    net_size = None
    if match_size is not None:
        probe = np.asarray(pairs.frame(0))
        net_size = (probe.shape[1], probe.shape[0])
    pairs.keypoints_a, pairs.keypoints_b, pairs.weights, pairs.matches_used = pad_matches(
        matches, settings.max_matches, settings.confidence_threshold, match_size, net_size)
    pairs.enough = pairs.matches_used >= settings.min_matches
    pairs.K = np.asarray(K, np.float64)


def _timed(source: str, estimator: Estimator, pairs: Pairs, prior: Estimate) -> Estimate:
    """Run ``estimator``; its seconds (less the depth network's) go to ``timings[source]``."""
    depth_before = pairs.timings.get("depth", 0.0)
    t0 = time.perf_counter()
    out = estimator(pairs, prior)
    spent = time.perf_counter() - t0 - (pairs.timings.get("depth", 0.0) - depth_before)
    pairs.timings[source] = pairs.timings.get(source, 0.0) + spent
    return out


def run_odometry(name: str, num_frames: int, frame: Callable[[int], np.ndarray],
                 predict_pose: Callable[[np.ndarray, np.ndarray], Any],
                 settings: OdometrySettings = OdometrySettings(), *, K=None,
                 pair_matches: Callable[[int], Any] | None = None, match_size=None,
                 predict_depth: Callable[[np.ndarray], Any] | None = None,
                 estimators: Mapping[str, Estimator] | None = None, progress: bool = False) -> OdometryResult:
    """One sequence -> trajectory, in the mode of ``settings``.

    name: sequence name. num_frames: N >= 2. frame(i) -> (H, W, 3) float32 [0, 1] at the
    network size. predict_pose(images_a, images_b) -> (B, 6) ``[t, omega]`` of ``T_a_b``
    (B = ``settings.batch_size``). K: (3, 3) intrinsics at the network size (needed with
    matches). pair_matches(i) -> ``Matches`` between frames i and i + 1, in pixels of
    ``match_size`` (W, H) when given (rescaled to the frames' size), else of the network size.
    predict_depth(images (B, H, W, 3)) -> (B, H, W, 1) metres (modes in ``MODES_NEEDING_DEPTH``).
    estimators: ``{source name: Estimator}`` replacing the defaults built from ``settings``
    (``estimators_for``).

    Fallbacks (counted in ``OdometryResult.counts``): where the rotation source is not valid
    for a pair (F2F failed, fewer than ``min_matches`` confident matches, PnP failed) the
    rotation is the pose network's; likewise the translation.
    """
    _check_inputs(name, num_frames, settings, K, pair_matches, predict_depth)
    rotation_source, translation_source = settings.sources
    chosen = estimators_for(settings, estimators)
    t_start = time.perf_counter()
    pairs = Pairs(num_pairs=num_frames - 1, frame=frame, batch_size=settings.batch_size, progress=progress,
                  predict_depth=predict_depth)
    diag = PairDiagnostics.empty(pairs.num_pairs)

    t0 = time.perf_counter()
    pose = PoseNetwork(predict_pose)(pairs)
    pairs.timings["pose_net"] = time.perf_counter() - t0
    if chosen:
        _match_pairs(pairs, settings, K, pair_matches, match_size)
        diag.matches_used[:] = pairs.matches_used

    rotation = pose if rotation_source == "pose_net" else _timed(rotation_source, chosen[rotation_source], pairs,
                                                                 pose)
    diag.update(rotation.diagnostics)
    R_other = None if rotation_source == "pose_net" else rotation.rotation
    T_rot, _, _ = select_motion(pose.rotation, pose.translation, R_other, rotation.rotation_valid)
    if translation_source == rotation_source:
        translation = rotation
    elif translation_source == "pose_net":
        translation = pose
    else:
        # The translation source sees the rotation chosen so far and the rotation source's direction.
        prior = Estimate(T_rot[:, :3, :3], np.ones(pairs.num_pairs, bool), rotation.translation,
                         rotation.translation_valid)
        translation = _timed(translation_source, chosen[translation_source], pairs, prior)
        diag.update(translation.diagnostics)
    t_other = None if translation_source == "pose_net" else translation.translation
    T_rel, diag.rotation_source[:], diag.translation_source[:] = select_motion(
        pose.rotation, pose.translation, R_other, rotation.rotation_valid, t_other, translation.translation_valid,
        rotation_name=chosen[rotation_source].name if R_other is not None else "pose_net",
        translation_name=chosen[translation_source].name if t_other is not None else "pose_net")
    T_w = chain(T_rel)
    pairs.timings["total"] = time.perf_counter() - t_start
    return OdometryResult(name=name, T_w_cam=T_w, T_rel=T_rel, pose_vectors=pose.pose_vectors, diagnostics=diag,
                          settings=settings, timings=pairs.timings)
