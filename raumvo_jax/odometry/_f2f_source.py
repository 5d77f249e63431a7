"""RAUM-VO's rotation source: the F2F solve on each pair's matches (``raumvo_jax.f2f.solve_matches``)."""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import numpy as np

from raumvo_jax.odometry._batching import batches, pad_batch, progress_bar
from raumvo_jax.odometry._estimators import Estimate, Pairs
from raumvo_jax.odometry._settings import SOURCE_NEEDS, OdometrySettings


@functools.lru_cache(maxsize=8)
def _default_f2f_solve(max_steps: int = 50, min_matches: int = 8, robust: str | None = None):
    """A jitted ``(kp_a, kp_b, weights, K, R_init) -> dict`` over ``raumvo_jax.f2f.solve_matches`` (batched).

    Inference only: ``adjoint="stop"`` (nothing is differentiated). ``robust``: see ``solve_f2f``.
    """
    import jax

    from raumvo_jax.f2f import solve_matches

    @jax.jit
    def solve(keypoints_a, keypoints_b, weights, K, R_init):
        res = solve_matches(keypoints_a, keypoints_b, weights, K, R_init, adjoint="stop", max_steps=max_steps,
                            min_matches=min_matches, robust=robust)
        return {
            "rotation": res.rotation,
            "translation": res.translation,
            "eigenvalue_ratio": res.eigenvalue_ratio,
            "num_steps": res.num_steps,
            "success": res.success,
            "rotation_valid": res.rotation_valid,
            "translation_valid": res.translation_valid,
        }

    return solve


@dataclasses.dataclass(frozen=True)
class F2F:
    """RAUM-VO's rotation (and unit translation direction) from the matches by the F2F solve.

    solve(kp_a (B, M, 2), kp_b, weights (B, M), K (B, 3, 3), R_init (B, 3, 3)) -> dict of (B, ...)
    arrays: rotation, translation, eigenvalue_ratio, num_steps, success and optionally
    rotation_valid / translation_valid (F2F's strict ``success`` otherwise). init: where each
    solve starts (``F2F_INITS``: the prior's rotation, the identity, or the previous pair's
    F2F rotation). Pairs without enough matches count as failed.
    """

    solve: Callable[..., Mapping[str, Any]]
    init: str = "pose_net"
    name: ClassVar[str] = "f2f"
    needs: ClassVar[frozenset[str]] = SOURCE_NEEDS["f2f"]

    @classmethod
    def from_settings(cls, settings: OdometrySettings, **fields) -> "F2F":
        """The estimator ``settings`` describe; ``fields`` (e.g. ``solve``) replace its defaults."""
        solve = fields.pop("solve", None) or _default_f2f_solve(max_steps=settings.f2f_max_steps,
                                                                min_matches=settings.min_matches,
                                                                robust=settings.f2f_robust)
        return cls(solve=solve, init=fields.pop("init", settings.f2f_init), **fields)

    def __call__(self, pairs: Pairs, prior: Estimate) -> Estimate:
        if self.init == "constant":
            out = _solve_constant(self.solve, pairs)
        else:
            R_init = prior.rotation if self.init == "pose_net" else np.broadcast_to(np.eye(3), prior.rotation.shape)
            out = _solve_batched(self.solve, pairs, R_init)
        enough = pairs.enough
        # A pair without translation (the car stopped) has a valid rotation but no epipole:
        # F2F's strict ``success`` is recorded, the rotation is used wherever it is valid.
        success = np.asarray(out["success"], bool) & enough
        return Estimate(
            rotation=np.asarray(out["rotation"], np.float64),
            rotation_valid=np.asarray(out.get("rotation_valid", out["success"]), bool) & enough,
            translation=np.asarray(out["translation"], np.float64),
            translation_valid=np.asarray(out.get("translation_valid", out["success"]), bool) & enough,
            diagnostics={"f2f_success": success,
                         "eigenvalue_ratio": np.asarray(out["eigenvalue_ratio"], np.float64),
                         "f2f_steps": np.asarray(out["num_steps"], np.int64)},
        )


def _solve_batched(solve, pairs: Pairs, R_init) -> dict[str, np.ndarray]:
    """``solve`` over the P pairs in padded batches; numpy dict of (P, ...) arrays."""
    num, size = pairs.num_pairs, pairs.batch_size
    K_b = np.broadcast_to(np.asarray(pairs.K, np.float32), (size, 3, 3))
    parts: dict[str, list] = {}
    for start, stop in progress_bar(batches(num, size), -(-num // size), "F2F", pairs.progress):
        sl = slice(start, stop)
        out = solve(pad_batch(pairs.keypoints_a[sl], size), pad_batch(pairs.keypoints_b[sl], size),
                    pad_batch(pairs.weights[sl], size), K_b, pad_batch(np.asarray(R_init[sl], np.float32), size))
        for key, value in out.items():
            parts.setdefault(key, []).append(np.asarray(value)[: stop - start])
    return {k: np.concatenate(v, axis=0) for k, v in parts.items()}


def _solve_constant(solve, pairs: Pairs) -> dict[str, np.ndarray]:
    """Constant-motion start: each pair starts from the previous pair's F2F rotation.

    Sequential by nature (batch 1). Pair 0, and a pair after a failed solve, starts from the
    identity: the constant-motion model knows no pose network (the same rule as
    ``f2f.constant_motion_start``'s default fallback).
    The pair's own fallback, if it fails, is still the pose network's rotation.
    """
    K_1 = np.asarray(pairs.K, np.float32)[None]
    previous = np.eye(3, dtype=np.float32)
    parts: dict[str, list] = {}
    for p in progress_bar(range(pairs.num_pairs), pairs.num_pairs, "F2F (constant motion)", pairs.progress,
                          unit="pair"):
        sl = slice(p, p + 1)
        out = solve(pairs.keypoints_a[sl], pairs.keypoints_b[sl], pairs.weights[sl], K_1, previous[None])
        out = {k: np.asarray(v) for k, v in out.items()}
        for key, value in out.items():
            parts.setdefault(key, []).append(value)
        valid = out.get("rotation_valid", out["success"])
        good = bool(valid[0]) and bool(pairs.enough[p]) and np.all(np.isfinite(out["rotation"][0]))
        previous = out["rotation"][0].astype(np.float32) if good else np.eye(3, dtype=np.float32)
    return {k: np.concatenate(v, axis=0) for k, v in parts.items()}
