"""The two-view baselines as sources: PnP with RANSAC on the depth network, and the paper's scale alignment."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any, ClassVar

import numpy as np

from raumvo_jax.geometry import se3
from raumvo_jax.odometry._estimators import Estimate, Pairs
from raumvo_jax.odometry._settings import SOURCE_NEEDS, OdometrySettings


def _baseline_function(source: str, name: str):
    """``raumvo_jax.f2f.baselines.NAME`` (PnP, five-point, scale alignment), or a one-line ``ValueError``."""
    try:
        from raumvo_jax.f2f import baselines
    except ImportError:
        raise ValueError(f"odometry: the {source!r} estimator needs the two-view baselines of "
                         "raumvo_jax.f2f.baselines (PnP with RANSAC, five-point, the paper's scale alignment), "
                         "which this build lacks") from None
    if not hasattr(baselines, name):
        raise ValueError(f"odometry: the {source!r} estimator: raumvo_jax.f2f.baselines has no {name}")
    return getattr(baselines, name)


def sample_depth(depth_map: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Bilinear depth (N,) at keypoints (N, 2) pixels of an (H, W) map (as the paper samples
    its depth map at the matches); pixel centres at integers, border clamped."""
    import cv2

    pts = np.asarray(keypoints, np.float32).reshape(-1, 1, 2)
    out = cv2.remap(np.asarray(depth_map, np.float32), pts[..., 0], pts[..., 1], interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1).astype(np.float64)


def _default_pnp_solve():
    pnp_from_depth = _baseline_function("pnp", "pnp_from_depth")

    def pnp(keypoints_a, keypoints_b, depth_map, K):
        res = pnp_from_depth(keypoints_a, keypoints_b, sample_depth(depth_map, keypoints_a), K)
        inliers = int(np.sum(res.inliers))
        if not res.success:
            return None, inliers
        return se3.from_rotation_translation(np.asarray(res.rotation), np.asarray(res.translation)), inliers

    return pnp


@dataclasses.dataclass(frozen=True)
class PnP:
    """Metric motion from the depth network and the matches by PnP with RANSAC.

    solve(kp_a (n, 2), kp_b (n, 2), depth_a (H, W) metres, K (3, 3)) -> (T_a_b (4, 4) or None,
    inliers): 3-D points of frame a (its depth sampled at kp_a) against their pixels in b.
    """

    solve: Callable[..., tuple[Any, int]]
    name: ClassVar[str] = "pnp"
    needs: ClassVar[frozenset[str]] = SOURCE_NEEDS["pnp"]

    @classmethod
    def from_settings(cls, settings: OdometrySettings, **fields) -> "PnP":
        """The estimator ``settings`` describe; ``fields`` (e.g. ``solve``) replace its defaults."""
        return cls(solve=fields.pop("solve", None) or _default_pnp_solve(), **fields)

    def __call__(self, pairs: Pairs, prior: Estimate) -> Estimate:
        num = pairs.num_pairs
        R, t = np.full((num, 3, 3), np.nan), np.full((num, 3), np.nan)
        ok = np.zeros(num, bool)
        inliers = np.full(num, -1, np.int64)
        for start, stop, depth in pairs.depth_batches("depth + PnP"):
            for p in range(start, stop):
                if not pairs.enough[p]:
                    continue
                a, b = pairs.confident(p)
                T, count = self.solve(a, b, depth[p - start], pairs.K)
                inliers[p] = int(count)
                if T is not None and np.all(np.isfinite(T)):
                    R[p], t[p], ok[p] = np.asarray(T)[:3, :3], np.asarray(T)[:3, 3], True
        return Estimate(R, ok, t, ok, diagnostics={"pnp_inliers": inliers})


def _default_align():
    align = _baseline_function("scale", "align_translation_scale")

    def aligner(keypoints_a, keypoints_b, depth_map, K, rotation, direction):
        # direction None: the translation direction of the paper's essential-matrix procedure
        res = align(keypoints_a, keypoints_b, sample_depth(depth_map, keypoints_a), K,
                    translation_dir=direction, rotation=None if direction is None else rotation)
        return (np.asarray(res.translation, np.float64), float(res.scale)) if res.accepted else None

    return aligner


@dataclasses.dataclass(frozen=True)
class ScaleAlignment:
    """The paper's scale alignment: a translation direction scaled against the depth network.

    direction: ``f2f`` (the prior's translation direction where it is valid: F2F's; not tried
    elsewhere) or ``essential`` (the essential matrix's). align(kp_a, kp_b, depth_a (H, W), K,
    R_a_b (3, 3), unit t_a_b (3,) or None) -> (t_a_b (3,) metres, scale) or None; a None
    direction asks the aligner for its own essential-matrix direction (the paper's procedure).
    essential(kp_a, kp_b, K) -> (R_a_b, unit t_a_b) or None: a separate essential-matrix
    solve for ``direction="essential"`` (None: the aligner's own). The rotation handed to the
    aligner is the prior's (the rotation source's where valid, else the pose network's).
    """

    align: Callable[..., Any]
    direction: str = "f2f"
    essential: Callable[..., Any] | None = None
    needs: ClassVar[frozenset[str]] = SOURCE_NEEDS["scale"]

    @property
    def name(self) -> str:
        return self.direction

    @classmethod
    def from_settings(cls, settings: OdometrySettings, **fields) -> "ScaleAlignment":
        """The estimator ``settings`` describe; ``fields`` (e.g. ``solve``) replace its defaults."""
        return cls(align=fields.pop("align", None) or _default_align(),
                   direction=fields.pop("direction", settings.scale_source), **fields)

    def _direction(self, pairs: Pairs, prior: Estimate, p: int, a, b):
        """(unit direction or None, tried) of pair p."""
        if self.direction == "f2f":
            return (prior.translation[p], True) if prior.translation_valid[p] else (None, False)
        if self.essential is not None:
            est = self.essential(a, b, pairs.K)
            direction = None if est is None else np.asarray(est[1], np.float64)
            return direction, direction is not None
        return None, True  # the aligner's own essential-matrix direction

    def __call__(self, pairs: Pairs, prior: Estimate) -> Estimate:
        num = pairs.num_pairs
        t = np.full((num, 3), np.nan)
        ok = np.zeros(num, bool)
        scale = np.full(num, np.nan)
        for start, stop, depth in pairs.depth_batches("depth + scale alignment"):
            for p in range(start, stop):
                if not pairs.enough[p]:
                    continue
                a, b = pairs.confident(p)
                direction, tried = self._direction(pairs, prior, p, a, b)
                if not tried or (direction is not None and not np.all(np.isfinite(direction))):
                    continue
                out = self.align(a, b, depth[p - start], pairs.K, prior.rotation[p], direction)
                if out is not None and np.all(np.isfinite(out[0])) and np.isfinite(out[1]):
                    scale[p] = float(out[1])
                    t[p], ok[p] = np.asarray(out[0], np.float64), True
        return Estimate(None, np.zeros(num, bool), t, ok, diagnostics={"scale": scale})
