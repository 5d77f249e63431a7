"""Motion estimators behind one protocol, and the registry that builds a mode's sources.

A mode is a (rotation source, translation source) pair (``MODE_SOURCES``); each source is an
:class:`Estimator`: a batched call over all pairs of a sequence, ``estimator(pairs, prior) ->
Estimate``. ``pairs`` (:class:`Pairs`) holds what the estimators share: the padded matches,
the intrinsics, the depth network; ``prior`` is the motion known before the estimator runs
(the pose network's for a rotation source; for a translation source, the rotation chosen so
far with the rotation source's own translation direction). An :class:`Estimate` says, per
pair, which rotation and translation are valid, and carries the estimator's diagnostics
columns. The driver (``run_odometry``) takes each estimate where it is valid and the pose
network's elsewhere.

Pose convention: every motion is ``T_i_(i+1)`` of the pair (i, i + 1): rotations (P, 3, 3),
translations (P, 3) in the units of the estimator (metres for the pose network, PnP and the
scale alignment; unit length for F2F's direction).
"""

from __future__ import annotations

import dataclasses
import functools
import time
from collections.abc import Callable, Iterator, Mapping
from typing import Any, ClassVar, NamedTuple, Protocol

import numpy as np

from raumvo_jax.geometry import se3
from raumvo_jax.odometry._batching import batches, pad_batch, predict_pose_vectors, progress_bar
from raumvo_jax.odometry._settings import SOURCE_NEEDS, OdometrySettings


class Estimate(NamedTuple):
    """Per-pair motions of one estimator over P pairs.

    rotation (P, 3, 3) float64 or None (a translation-only source), rotation_valid (P,) bool;
    translation (P, 3) float64 or None, translation_valid (P,) bool. Invalid entries may hold
    anything (NaN). diagnostics: ``{PairDiagnostics field: (P,) array}`` the estimator fills.
    pose_vectors: (P, 6) ``[t, omega]`` of the pose network (its estimate only).
    """

    rotation: np.ndarray | None
    rotation_valid: np.ndarray
    translation: np.ndarray | None
    translation_valid: np.ndarray
    diagnostics: Mapping[str, np.ndarray] = {}
    pose_vectors: np.ndarray | None = None


@dataclasses.dataclass
class Pairs:
    """The consecutive pairs of one sequence as the estimators see them.

    num_pairs: P = N - 1. frame(i) -> (H, W, 3) float32 in [0, 1] at the network size.
    batch_size: pairs per network or solver call. K: (3, 3) float64 intrinsics at the network
    size (None without matches). keypoints_a, keypoints_b (P, M, 2) float32 pixels at the network
    size, weights (P, M) float32, matches_used (P,) int64 (``pad_matches``); None without matches.
    enough: (P,) bool, the pairs with at least ``min_matches`` confident matches (the only ones
    a match-based estimator may use). predict_depth(images (B, H, W, 3)) -> (B, H, W, 1) metres.
    timings: seconds per stage, shared with the driver (depth network time goes to ``depth``).
    """

    num_pairs: int
    frame: Callable[[int], np.ndarray]
    batch_size: int
    progress: bool = False
    K: np.ndarray | None = None
    keypoints_a: np.ndarray | None = None
    keypoints_b: np.ndarray | None = None
    weights: np.ndarray | None = None
    matches_used: np.ndarray | None = None
    enough: np.ndarray | None = None
    predict_depth: Callable[[np.ndarray], Any] | None = None
    timings: dict[str, float] = dataclasses.field(default_factory=dict)

    def confident(self, p: int) -> tuple[np.ndarray, np.ndarray]:
        """The confident matches of pair p: keypoints_a, keypoints_b (n, 2) float32 pixels."""
        n = int(self.matches_used[p])
        keep = self.weights[p, :n] > 0
        return self.keypoints_a[p, :n][keep], self.keypoints_b[p, :n][keep]

    def depth_batches(self, desc: str) -> Iterator[tuple[int, int, np.ndarray]]:
        """(start, stop, depth (stop - start, H, W) float64 metres of each pair's first frame).

        The depth network runs on padded batches of ``batch_size`` frames; its time is added
        to ``timings["depth"]``.
        """
        self.timings.setdefault("depth", 0.0)
        steps = -(-self.num_pairs // self.batch_size)
        for start, stop in progress_bar(batches(self.num_pairs, self.batch_size), steps, desc, self.progress):
            t0 = time.perf_counter()
            images = pad_batch(np.stack([np.asarray(self.frame(i), np.float32) for i in range(start, stop)]),
                               self.batch_size)
            depth = np.asarray(self.predict_depth(images), np.float64)[: stop - start, ..., 0]
            self.timings["depth"] += time.perf_counter() - t0
            yield start, stop, depth


class Estimator(Protocol):
    """One source of motions: ``name`` is what the diagnostics record for the pairs it gave;
    ``needs`` the inputs beyond frames (``"matches"``, ``"depth"``)."""

    name: str
    needs: frozenset[str]

    def __call__(self, pairs: Pairs, prior: Estimate) -> Estimate: ...


# ----------------------------------------------------------------------------- pose network

@dataclasses.dataclass(frozen=True)
class PoseNetwork:
    """The pose network (Simple-Mono-VO): every pair's motion, and every other source's fallback.

    predict_pose(images_a (B, H, W, 3), images_b) -> (B, 6) ``[t, omega]`` of ``T_a_b``.
    ``prior`` is unused (None).
    """

    predict_pose: Callable[[np.ndarray, np.ndarray], Any]
    name: ClassVar[str] = "pose_net"
    needs: ClassVar[frozenset[str]] = SOURCE_NEEDS["pose_net"]

    def __call__(self, pairs: Pairs, prior: Estimate | None = None) -> Estimate:
        vectors = predict_pose_vectors(pairs.frame, pairs.num_pairs + 1, self.predict_pose, pairs.batch_size,
                                       pairs.progress)
        T = np.asarray(se3.from_pose_vector(vectors))
        valid = np.ones(pairs.num_pairs, bool)
        return Estimate(T[:, :3, :3], valid, T[:, :3, 3], valid, pose_vectors=vectors)


# ----------------------------------------------------------------------------- F2F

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
    identity: the constant-motion model knows no pose network (as ``f2f.solve_f2f_sequence``).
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


# ----------------------------------------------------------------------------- two-view baselines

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


# ----------------------------------------------------------------------------- registry

#: source name -> ``factory(settings, **fields) -> Estimator`` (the pose network is built by the
#: driver from the model's pose function: it is every mode's fallback)
SOURCES: dict[str, Callable[..., Estimator]] = {
    "f2f": F2F.from_settings,
    "pnp": PnP.from_settings,
    "scale": ScaleAlignment.from_settings,
}


def estimators_for(settings: OdometrySettings, given: Mapping[str, Estimator] | None = None) -> dict[str, Estimator]:
    """The estimators of ``settings.mode`` by source name, defaults from ``settings``.

    given: estimators to use instead of the defaults (tests, other back ends), keyed by
    source name (``f2f``, ``pnp``, ``scale``). Raises a one-line ``ValueError`` for a key
    that is no source, or when a default estimator the mode needs is missing from this build.
    """
    given = dict(given or {})
    unknown = sorted(set(given) - set(SOURCES))
    if unknown:
        raise ValueError(f"odometry: unknown estimator source(s) {', '.join(map(repr, unknown))}; "
                         f"choose from {', '.join(SOURCES)}")
    return {s: given[s] if s in given else SOURCES[s](settings)
            for s in dict.fromkeys(settings.sources) if s != "pose_net"}


def check_estimators(settings: OdometrySettings) -> None:
    """Raise ``ValueError`` now (before any work) if a default estimator the mode needs is missing."""
    estimators_for(settings)
