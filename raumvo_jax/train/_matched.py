"""Phase 2 needs matches: the share of cached pairs F2F can use, checked before training starts.

A pair is *usable* when at least ``f2f.min_matches`` of its matches keep weight 1 in the
training batch: confidence above ``data.match_threshold`` among the ``data.max_matches`` most
confident (:func:`raumvo_jax.data.loader.prepare_matches`); F2F masks the others out, so a world
where nothing matched would train phase 2 without its rotation loss and say nothing.
:func:`check_matched_pairs` says how many pairs are unusable (a :class:`MatchedPairsNotice`) and
refuses the run when their share is below ``data.min_matched_fraction``.
"""

from __future__ import annotations

import warnings

import numpy as np

from raumvo_jax._errors import UserError

__all__ = ["MatchedPairsNotice", "usable_pairs", "check_matched_pairs", "reaches_phase2"]


class MatchedPairsNotice(UserWarning):
    """Some cached pairs have too few confident matches for F2F (one line)."""


def usable_pairs(cache, threshold: float, max_matches: int, min_matches: int) -> np.ndarray:
    """(P,) bool: which pairs of a match cache give F2F at least ``min_matches`` weighted matches."""
    counts = np.asarray(cache.counts)
    confidence = np.asarray(cache.confidence)
    present = np.arange(confidence.shape[1])[None, :] < counts[:, None]
    confident = np.sum(present & (confidence > threshold), axis=1)
    return np.minimum(confident, max_matches) >= min_matches


def reaches_phase2(train_config) -> bool:
    """Whether a run of this ``train`` section can get to phase 2 (its last epoch is past the switch)."""
    first = train_config.phase2_epoch if train_config.phase2_mode == "epoch" else train_config.phase2_min_epochs
    return first < train_config.max_epochs


def check_matched_pairs(caches, config) -> float | None:
    """The share of usable pairs over the training caches (None when phase 2 trains no rotation loss).

    caches: the training sequences' match caches (``open_training_data``) or None; config: the
    run's config. Below ``data.min_matched_fraction``: :class:`UserError` naming the caches and
    the keys; below 1: one :class:`MatchedPairsNotice`.
    """
    if not caches or config.loss.rotation == 0.0 or not reaches_phase2(config.train):
        return None
    data, f2f = config.data, config.f2f
    usable = [usable_pairs(c, data.match_threshold, data.max_matches, f2f.min_matches) for c in caches]
    total = sum(u.size for u in usable)
    good = sum(int(u.sum()) for u in usable)
    share = good / total if total else 0.0
    if share >= 1.0:
        return share
    worst = min(zip(usable, caches), key=lambda uc: uc[0].mean() if uc[0].size else 0.0)
    what = (f"{good} of {total} cached training pairs ({100 * share:.0f}%) have f2f.min_matches {f2f.min_matches} "
            f"matches above data.match_threshold {data.match_threshold} (worst {worst[1].path}: "
            f"{int(worst[0].sum())} of {worst[0].size})")
    if share < data.min_matched_fraction:
        raise UserError(f"{what}: below data.min_matched_fraction {data.min_matched_fraction}, phase 2 would train "
                        f"without its rotation loss; match with another matcher or set "
                        f"--config.data.min_matched_fraction=0")
    warnings.warn(f"{what}; the others train phase 2 without the rotation loss", MatchedPairsNotice, stacklevel=2)
    return share
