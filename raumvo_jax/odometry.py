"""Odometry: a sequence of frames -> a trajectory, in every mode of the paper.

Public API (stable; see docs/INTERFACES.md for the conventions):

- ``MODES``: ``pose_net`` (Simple-Mono-VO), ``raumvo`` (F2F rotation, pose-network
  translation), ``pnp`` (depth network + matches + PnP with RANSAC), ``f2f_pnp`` (F2F
  rotation, PnP translation), ``scale_aligned`` (F2F rotation; the F2F or essential-matrix
  translation direction scaled by the paper's depth alignment).
- ``F2F_INITS``: where the F2F solve starts: ``pose_net`` (the paper), ``identity``,
  ``constant`` (the previous pair's final rotation: constant-motion model).
- :func:`run_odometry` - the mode logic over injected callables (frames, a pose function,
  matches, a depth function): returns an :class:`OdometryResult`.
- :func:`run_sequence` - the same for a ``raumvo_jax.data`` ``Sequence`` and a loaded model
  (``raumvo_jax.train.load_model``), with a match cache or a matcher.
- :func:`save_result` - KITTI ``DIR/NAME.txt``, TUM ``DIR/NAME.tum``, per-pair diagnostics
  ``DIR/NAME.diagnostics.csv`` and a summary ``DIR/NAME.summary.json``, all written atomically.
- :func:`select_motion`, :func:`chain`, :func:`substitute_ground_truth`,
  :func:`pad_matches`, :func:`rescale_pixels`: the pure pieces, tested on their own.

Pose convention: for the pair (i, i + 1) every estimate is ``T_i_(i+1)`` (maps points of
frame i + 1 into frame i); the trajectory is ``T_w_(i+1) = T_w_i @ T_i_(i+1)`` with
``T_w_0 = I`` (``se3.accumulate``), float64.

Fallbacks (counted in ``OdometryResult.counts``): where F2F reports no success (or a pair
has fewer than ``min_matches`` confident matches) the rotation is the pose network's; where
PnP or the scale alignment fails, the translation (and, for ``pnp``, the rotation) is the
pose network's. Every pair's sources are in the diagnostics.
"""

from __future__ import annotations

import csv
import dataclasses
import functools
import io
import json
import os
import time
from collections.abc import Callable, Sequence as SequenceABC
from typing import Any

import numpy as np

from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.f2f._matches import check_robust
from raumvo_jax.geometry import se3

__all__ = [
    "MODES",
    "F2F_INITS",
    "SCALE_SOURCES",
    "MODES_NEEDING_MATCHES",
    "MODES_NEEDING_DEPTH",
    "OdometrySettings",
    "PairDiagnostics",
    "OdometryResult",
    "check_mode",
    "check_estimators",
    "pad_matches",
    "network_frame",
    "select_motion",
    "chain",
    "substitute_ground_truth",
    "predict_pose_vectors",
    "run_odometry",
    "run_sequence",
    "streaming_matcher",
    "save_result",
    "load_diagnostics",
    "atomic_write_text",
    "sample_depth",
]

MODES = ("pose_net", "raumvo", "pnp", "f2f_pnp", "scale_aligned")
F2F_INITS = ("pose_net", "identity", "constant")
SCALE_SOURCES = ("f2f", "essential")
MODES_NEEDING_MATCHES = frozenset({"raumvo", "pnp", "f2f_pnp", "scale_aligned"})
MODES_NEEDING_DEPTH = frozenset({"pnp", "f2f_pnp", "scale_aligned"})
MODES_USING_F2F = frozenset({"raumvo", "f2f_pnp", "scale_aligned"})


@dataclasses.dataclass(frozen=True)
class OdometrySettings:
    """How a sequence is turned into a trajectory.

    mode: one of ``MODES``. f2f_init: one of ``F2F_INITS``. scale_source: translation
    direction the ``scale_aligned`` mode scales (``f2f`` or ``essential``).
    batch_size: pairs per pose-network (and F2F) call; the last batch is padded so that
    one shape is compiled. confidence_threshold: matches below it get weight 0 (paper:
    0.9). max_matches: matches per pair kept (the most confident), padding to a fixed
    size so F2F compiles once. min_matches: fewer confident matches than this and F2F
    (PnP, scale alignment) is not tried for the pair: the pose network is used.
    f2f_max_steps: Levenberg-Marquardt steps of the default F2F solve. f2f_robust: None (the
    paper's plain solve) or a name of ``raumvo_jax.f2f.ROBUST_MODES`` (``"consensus"``: MSAC plus
    reweighting, for matches with outliers).
    """

    mode: str = "raumvo"
    f2f_init: str = "pose_net"
    scale_source: str = "f2f"
    batch_size: int = 8
    confidence_threshold: float = 0.9
    max_matches: int = 512
    min_matches: int = 8
    f2f_max_steps: int = 50
    f2f_robust: str | None = None

    def __post_init__(self):
        check_mode(self.mode, self.f2f_init, self.scale_source)
        check_robust(self.f2f_robust)
        for name in ("batch_size", "max_matches", "min_matches", "f2f_max_steps"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"OdometrySettings: '{name}' must be a positive integer, got {value!r}")
        if not 0.0 <= float(self.confidence_threshold) <= 1.0:
            raise ValueError(
                f"OdometrySettings: 'confidence_threshold' must be in [0, 1], got {self.confidence_threshold!r}"
            )

    @classmethod
    def from_training_config(cls, config: dict, **changes) -> "OdometrySettings":
        """The settings a training run used (its resolved config dict), with ``changes`` on top.

        The matches as the training loader keeps them (``data.max_matches``,
        ``data.match_threshold``), F2F as the training step solves it (``f2f.min_matches``,
        ``f2f.max_steps``), pairs per call ``eval.batch_size``; ``mode`` and the rest from
        ``changes`` (defaults otherwise). The training loop's per-epoch evaluation uses these.
        """
        settings = {
            "batch_size": int(config["eval"]["batch_size"]),
            "max_matches": int(config["data"]["max_matches"]),
            "confidence_threshold": float(config["data"]["match_threshold"]),
            "min_matches": int(config["f2f"]["min_matches"]),
            "f2f_max_steps": int(config["f2f"]["max_steps"]),
            "f2f_robust": config["f2f"].get("robust"),  # runs from before the key: the plain solve
        }
        return cls(**{**settings, **changes})


def check_mode(mode: str, f2f_init: str = "pose_net", scale_source: str = "f2f") -> None:
    """Raise ``ValueError`` naming the argument when a mode, start or scale source is unknown."""
    if mode not in MODES:
        raise ValueError(f"odometry: unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if f2f_init not in F2F_INITS:
        raise ValueError(f"odometry: unknown f2f_init {f2f_init!r}; choose one of {', '.join(F2F_INITS)}")
    if scale_source not in SCALE_SOURCES:
        raise ValueError(f"odometry: unknown scale_source {scale_source!r}; choose one of {', '.join(SCALE_SOURCES)}")


# ----------------------------------------------------------------------------- diagnostics

_DIAG_COLUMNS = (
    "pair", "frame_a", "frame_b", "matches_used", "f2f_success", "eigenvalue_ratio", "f2f_steps",
    "pnp_inliers", "scale", "rotation_source", "translation_source",
)


@dataclasses.dataclass
class PairDiagnostics:
    """Per-pair record, one entry per pair (i, i + 1), arrays of length P = N - 1.

    matches_used: confident matches that entered F2F/PnP (0 when the mode uses none).
    f2f_success: F2F's success flag (False when not run). eigenvalue_ratio: smallest over
    second-smallest eigenvalue of M at F2F's solution (NaN when not run). f2f_steps: LM steps
    (-1 when not run). pnp_inliers: RANSAC inliers (-1 when not run). scale: the depth
    alignment's scale (NaN when not run). rotation_source / translation_source: which
    estimate each pair's motion came from (``pose_net``, ``f2f``, ``pnp``, ``essential``,
    ``ground_truth``).
    """

    matches_used: np.ndarray
    f2f_success: np.ndarray
    eigenvalue_ratio: np.ndarray
    f2f_steps: np.ndarray
    pnp_inliers: np.ndarray
    scale: np.ndarray
    rotation_source: np.ndarray
    translation_source: np.ndarray

    @classmethod
    def empty(cls, num_pairs: int) -> "PairDiagnostics":
        return cls(
            matches_used=np.zeros(num_pairs, np.int64),
            f2f_success=np.zeros(num_pairs, bool),
            eigenvalue_ratio=np.full(num_pairs, np.nan),
            f2f_steps=np.full(num_pairs, -1, np.int64),
            pnp_inliers=np.full(num_pairs, -1, np.int64),
            scale=np.full(num_pairs, np.nan),
            rotation_source=np.full(num_pairs, "pose_net", dtype=object),
            translation_source=np.full(num_pairs, "pose_net", dtype=object),
        )

    @property
    def num_pairs(self) -> int:
        return int(self.matches_used.shape[0])

    def counts(self) -> dict[str, dict[str, int]]:
        """How many pairs took each rotation and translation source."""
        out: dict[str, dict[str, int]] = {}
        for field in ("rotation_source", "translation_source"):
            names, counts = np.unique(np.asarray(getattr(self, field), dtype=str), return_counts=True)
            out[field] = {str(n): int(c) for n, c in zip(names, counts)}
        return out

    def to_csv(self, frame_stride: int = 1) -> str:
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(_DIAG_COLUMNS)
        for p in range(self.num_pairs):
            writer.writerow([
                p, p * frame_stride, (p + 1) * frame_stride, int(self.matches_used[p]), int(bool(self.f2f_success[p])),
                _fmt_float(self.eigenvalue_ratio[p]), int(self.f2f_steps[p]), int(self.pnp_inliers[p]),
                _fmt_float(self.scale[p]), self.rotation_source[p], self.translation_source[p],
            ])
        return buffer.getvalue()


def _fmt_float(x) -> str:
    return "nan" if not np.isfinite(x) else f"{float(x):.6g}"


def load_diagnostics(path: str | os.PathLike) -> PairDiagnostics:
    """Read a ``NAME.diagnostics.csv`` written by :func:`save_result`."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    if rows and set(_DIAG_COLUMNS) - set(rows[0]):
        raise ValueError(f"{os.fspath(path)}: not an odometry diagnostics file (columns {list(rows[0])})")
    return PairDiagnostics(
        matches_used=np.array([int(r["matches_used"]) for r in rows], np.int64),
        f2f_success=np.array([r["f2f_success"] == "1" for r in rows], bool),
        eigenvalue_ratio=np.array([float(r["eigenvalue_ratio"]) for r in rows]),
        f2f_steps=np.array([int(r["f2f_steps"]) for r in rows], np.int64),
        pnp_inliers=np.array([int(r["pnp_inliers"]) for r in rows], np.int64),
        scale=np.array([float(r["scale"]) for r in rows]),
        rotation_source=np.array([r["rotation_source"] for r in rows], dtype=object),
        translation_source=np.array([r["translation_source"] for r in rows], dtype=object),
    )


@dataclasses.dataclass
class OdometryResult:
    """A trajectory and how it was made.

    name: sequence name. T_w_cam: (N, 4, 4) float64, ``T_w_cam[0] = I``. T_rel: (N - 1, 4, 4)
    float64 ``T_i_(i+1)``. pose_vectors: (N - 1, 6) the pose network's ``[t, omega]``.
    diagnostics: :class:`PairDiagnostics`. settings: the :class:`OdometrySettings` used.
    timings: seconds spent per stage (``pose_net``, ``matching``, ``f2f``, ``depth``, ``pnp``,
    ``scale``, ``total``).
    """

    name: str
    T_w_cam: np.ndarray
    T_rel: np.ndarray
    pose_vectors: np.ndarray
    diagnostics: PairDiagnostics
    settings: OdometrySettings
    timings: dict[str, float]

    @property
    def counts(self) -> dict[str, dict[str, int]]:
        return self.diagnostics.counts()

    def summary(self) -> dict[str, Any]:
        d = self.diagnostics
        ran_f2f = d.f2f_steps >= 0
        return {
            "name": self.name,
            "frames": int(self.T_w_cam.shape[0]),
            "pairs": d.num_pairs,
            "settings": dataclasses.asdict(self.settings),
            "sources": self.counts,
            "f2f_tried": int(ran_f2f.sum()),
            "f2f_failed": int((ran_f2f & ~d.f2f_success).sum()),
            "mean_matches_used": float(d.matches_used.mean()) if d.num_pairs else 0.0,
            "timings_s": {k: round(float(v), 4) for k, v in self.timings.items()},
        }


# ----------------------------------------------------------------------------- pure pieces

def pad_matches(matches_list, max_matches: int, confidence_threshold: float = 0.9, source_size=None,
                target_size=None):
    """Stack per-pair matches into fixed-size arrays for a batched solve.

    matches_list: P ``Matches`` in pixels of ``source_size`` (W, H), returned in pixels of
    ``target_size`` (both None: no rescaling). Keeps the ``max_matches`` most confident of
    each pair (``raumvo_jax.data.prepare_matches``, the training loader's rule). Returns
    keypoints_a, keypoints_b (P, max_matches, 2) float32, weights (P, max_matches) float32
    (1 for a kept match above the threshold, 0 for padding and the rest) and matches_used
    (P,) int64 (the weights' sums).
    """
    from raumvo_jax.data import prepare_matches

    if (source_size is None) != (target_size is None):
        raise ValueError("pad_matches: give both 'source_size' and 'target_size' or neither")
    size = (1, 1) if source_size is None else None
    num = len(matches_list)
    kp_a = np.zeros((num, max_matches, 2), np.float32)
    kp_b = np.zeros((num, max_matches, 2), np.float32)
    weights = np.zeros((num, max_matches), np.float32)
    for p, m in enumerate(matches_list):
        kp_a[p], kp_b[p], weights[p], n = prepare_matches(m, size or source_size, size or target_size, max_matches,
                                                          confidence_threshold)
        # Padding repeats a real keypoint (weight 0) so that bearings stay finite and distinct.
        if 0 < n < max_matches:
            kp_a[p, n:] = kp_a[p, 0]
            kp_b[p, n:] = kp_b[p, 0]
    return kp_a, kp_b, weights, weights.sum(axis=1).astype(np.int64)


def select_motion(R_pose_net, t_pose_net, R_other=None, R_ok=None, t_other=None, t_ok=None,
                  rotation_name: str = "f2f", translation_name: str = "f2f"):
    """Per pair, take another estimator's rotation / translation where it succeeded.

    R_pose_net (P, 3, 3), t_pose_net (P, 3): the pose network (the fallback). R_other
    (P, 3, 3) with R_ok (P,) bool; t_other (P, 3) with t_ok (P,) bool; either may be None.
    Returns (T_rel (P, 4, 4) float64, rotation_source (P,), translation_source (P,)) where
    the sources are ``rotation_name`` / ``translation_name`` or ``pose_net``.
    """
    R = np.array(R_pose_net, np.float64)
    t = np.array(t_pose_net, np.float64)
    num = R.shape[0]
    rot_src = np.full(num, "pose_net", dtype=object)
    trans_src = np.full(num, "pose_net", dtype=object)
    if R_other is not None:
        ok = np.asarray(R_ok, bool) & np.all(np.isfinite(np.asarray(R_other)), axis=(-2, -1))
        R[ok] = np.asarray(R_other, np.float64)[ok]
        rot_src[ok] = rotation_name
    if t_other is not None:
        ok = np.asarray(t_ok, bool) & np.all(np.isfinite(np.asarray(t_other)), axis=-1)
        t[ok] = np.asarray(t_other, np.float64)[ok]
        trans_src[ok] = translation_name
    return se3.from_rotation_translation(R, t), rot_src, trans_src


def chain(T_rel) -> np.ndarray:
    """Trajectory (P + 1, 4, 4) float64 from relative poses (P, 4, 4), ``T_w_0 = I``."""
    T_rel = np.asarray(T_rel, np.float64)
    if T_rel.ndim != 3 or T_rel.shape[1:] != (4, 4):
        raise ValueError(f"odometry.chain: 'T_rel' must have shape (P, 4, 4), got {T_rel.shape}")
    return np.asarray(se3.accumulate(T_rel))


def substitute_ground_truth(T_rel_pred, T_rel_gt, part: str) -> np.ndarray:
    """Relative poses with the ground truth's ``rotation`` or ``translation`` put in.

    T_rel_pred, T_rel_gt: (P, 4, 4). part: ``rotation`` (R from ground truth, t predicted)
    or ``translation`` (t from ground truth, R predicted): the paper's "gt test".
    """
    pred = np.asarray(T_rel_pred, np.float64)
    gt = np.asarray(T_rel_gt, np.float64)
    if pred.shape != gt.shape or pred.shape[1:] != (4, 4):
        raise ValueError(f"substitute_ground_truth: shapes must be equal (P, 4, 4), got {pred.shape} and {gt.shape}")
    if part == "rotation":
        return se3.from_rotation_translation(se3.rotation(gt), se3.translation(pred))
    if part == "translation":
        return se3.from_rotation_translation(se3.rotation(pred), se3.translation(gt))
    raise ValueError(f"substitute_ground_truth: 'part' must be 'rotation' or 'translation', got {part!r}")


def _batches(num: int, size: int):
    for start in range(0, num, size):
        yield start, min(start + size, num)


def _pad_batch(arr: np.ndarray, size: int) -> np.ndarray:
    """Pad axis 0 to ``size`` by repeating the last element (one compiled shape)."""
    if arr.shape[0] == size:
        return arr
    reps = np.repeat(arr[-1:], size - arr.shape[0], axis=0)
    return np.concatenate([arr, reps], axis=0)


def _progress(iterable, total: int, desc: str, enabled: bool):
    if not enabled:
        return iterable
    from tqdm.auto import tqdm

    return tqdm(iterable, total=total, desc=desc, unit="batch", leave=False)


def predict_pose_vectors(frame: Callable[[int], np.ndarray], num_frames: int,
                         predict_pose: Callable[[np.ndarray, np.ndarray], Any], batch_size: int = 8,
                         progress: bool = False) -> np.ndarray:
    """Run the pose network on consecutive pairs in batches.

    frame(i) -> (H, W, 3) float32 in [0, 1] at the network size; predict_pose(images_a
    (B, H, W, 3), images_b) -> (B, 6) ``[t, omega]`` of ``T_a_b``. Returns (N - 1, 6) float64.
    Each frame is read once; the last batch is padded to ``batch_size``.
    """
    num_pairs = num_frames - 1
    out = np.zeros((max(num_pairs, 0), 6), np.float64)
    cache: dict[int, np.ndarray] = {}
    for start, stop in _progress(_batches(num_pairs, batch_size), -(-num_pairs // batch_size), "pose network", progress):
        for i in list(cache):
            if i < start:
                del cache[i]
        for i in range(start, stop + 1):
            if i not in cache:
                cache[i] = np.asarray(frame(i), np.float32)
        images_a = _pad_batch(np.stack([cache[i] for i in range(start, stop)]), batch_size)
        images_b = _pad_batch(np.stack([cache[i + 1] for i in range(start, stop)]), batch_size)
        vec = np.asarray(predict_pose(images_a, images_b), np.float64)
        if vec.shape != (batch_size, 6):
            raise ValueError(f"odometry: the pose function returned shape {vec.shape}, expected ({batch_size}, 6)")
        out[start:stop] = vec[: stop - start]
    if not np.all(np.isfinite(out)):
        bad = int(np.argmax(~np.all(np.isfinite(out), axis=1)))
        raise FloatingPointError(f"odometry: the pose network returned non-finite values (first at pair {bad})")
    return out


# ----------------------------------------------------------------------------- the modes

@functools.lru_cache(maxsize=8)
def _default_f2f_solver(max_steps: int = 50, min_matches: int = 8, robust: str | None = None):
    """A jitted ``(kp_a, kp_b, weights, K, R_init) -> dict`` over the F2F solve (batched).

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


def _baselines(mode: str):
    """``raumvo_jax.f2f.baselines`` (PnP, five-point, scale alignment), or a clear error."""
    try:
        from raumvo_jax.f2f import baselines
    except ImportError:
        raise ValueError(f"odometry: mode {mode!r} needs the two-view baselines of raumvo_jax.f2f.baselines "
                         "(PnP with RANSAC, five-point, the paper's scale alignment), which this build lacks") from None
    return baselines


def _baseline_function(mode: str, *names):
    module = _baselines(mode)
    for name in names:
        if hasattr(module, name):
            return getattr(module, name)
    raise ValueError(f"odometry: mode {mode!r}: raumvo_jax.f2f.baselines has none of {', '.join(names)}")


def sample_depth(depth_map: np.ndarray, keypoints: np.ndarray) -> np.ndarray:
    """Bilinear depth (N,) at keypoints (N, 2) pixels of an (H, W) map (as the paper samples
    its depth map at the matches); pixel centres at integers, border clamped."""
    import cv2

    pts = np.asarray(keypoints, np.float32).reshape(-1, 1, 2)
    out = cv2.remap(np.asarray(depth_map, np.float32), pts[..., 0], pts[..., 1], interpolation=cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1).astype(np.float64)


def _default_pnp_solver():
    pnp_from_depth = _baseline_function("pnp", "pnp_from_depth")

    def pnp(keypoints_a, keypoints_b, depth_map, K):
        res = pnp_from_depth(keypoints_a, keypoints_b, sample_depth(depth_map, keypoints_a), K)
        if not res.success:
            return None, int(np.sum(res.inliers))
        return se3.from_rotation_translation(np.asarray(res.rotation), np.asarray(res.translation)), int(np.sum(res.inliers))

    return pnp


def _default_essential_solver():
    """None: the default scale aligner runs the paper's own essential-matrix procedure."""
    _baseline_function("scale_aligned", "align_translation_scale")
    return None


def _default_scale_aligner():
    align = _baseline_function("scale_aligned", "align_translation_scale")

    def aligner(keypoints_a, keypoints_b, depth_map, K, rotation, direction):
        # direction None: the translation direction of the paper's essential-matrix procedure
        res = align(keypoints_a, keypoints_b, sample_depth(depth_map, keypoints_a), K,
                    translation_dir=direction, rotation=None if direction is None else rotation)
        return (np.asarray(res.translation, np.float64), float(res.scale)) if res.accepted else None

    return aligner


def check_estimators(settings: OdometrySettings) -> None:
    """Raise ``ValueError`` now (before any work) if a default estimator the mode needs is missing."""
    if settings.mode in ("pnp", "f2f_pnp"):
        _default_pnp_solver()
    if settings.mode == "scale_aligned":
        _default_scale_aligner()
        if settings.scale_source == "essential":
            _default_essential_solver()


def _solve_f2f_pairs(solver, kp_a, kp_b, weights, K, R_init, batch_size, progress):
    """Run ``solver`` over P pairs in padded batches; returns numpy dict of (P, ...) arrays."""
    num = kp_a.shape[0]
    K_b = np.broadcast_to(np.asarray(K, np.float32), (batch_size, 3, 3))
    parts: dict[str, list] = {}
    for start, stop in _progress(_batches(num, batch_size), -(-num // batch_size), "F2F", progress):
        sl = slice(start, stop)
        out = solver(_pad_batch(kp_a[sl], batch_size), _pad_batch(kp_b[sl], batch_size),
                     _pad_batch(weights[sl], batch_size), K_b,
                     _pad_batch(np.asarray(R_init[sl], np.float32), batch_size))
        for key, value in out.items():
            parts.setdefault(key, []).append(np.asarray(value)[: stop - start])
    return {k: np.concatenate(v, axis=0) for k, v in parts.items()}


def _solve_f2f_constant(solver, kp_a, kp_b, weights, K, ok_matches, progress):
    """Constant-motion start: each pair starts from the previous pair's F2F rotation.

    Sequential by nature (batch 1). Pair 0, and a pair after a failed solve, starts from the
    identity. (The pair's own fallback, if it fails, is still the pose network's rotation.)
    """
    num = kp_a.shape[0]
    K_1 = np.asarray(K, np.float32)[None]
    previous = np.eye(3, dtype=np.float32)
    parts: dict[str, list] = {}
    iterator = range(num)
    if progress:
        from tqdm.auto import tqdm

        iterator = tqdm(iterator, total=num, desc="F2F (constant motion)", unit="pair", leave=False)
    for p in iterator:
        out = solver(kp_a[p:p + 1], kp_b[p:p + 1], weights[p:p + 1], K_1, previous[None])
        out = {k: np.asarray(v) for k, v in out.items()}
        for key, value in out.items():
            parts.setdefault(key, []).append(value)
        valid = out.get("rotation_valid", out["success"])
        good = bool(valid[0]) and bool(ok_matches[p]) and np.all(np.isfinite(out["rotation"][0]))
        # The constant-motion model knows no pose network: after a failure it restarts from
        # the identity (as ``f2f.solve_f2f_sequence``).
        previous = out["rotation"][0].astype(np.float32) if good else np.eye(3, dtype=np.float32)
    return {k: np.concatenate(v, axis=0) for k, v in parts.items()}


def run_odometry(name: str, num_frames: int, frame: Callable[[int], np.ndarray],
                 predict_pose: Callable[[np.ndarray, np.ndarray], Any],
                 settings: OdometrySettings = OdometrySettings(), *, K=None,
                 pair_matches: Callable[[int], Any] | None = None, match_size=None,
                 predict_depth: Callable[[np.ndarray], Any] | None = None,
                 f2f_solver: Callable | None = None, pnp_solver: Callable | None = None,
                 scale_aligner: Callable | None = None, essential_solver: Callable | None = None,
                 progress: bool = False) -> OdometryResult:
    """One sequence -> trajectory, for every mode of the paper.

    name: sequence name. num_frames: N >= 2. frame(i) -> (H, W, 3) float32 [0, 1] at the
    network size. predict_pose(images_a, images_b) -> (B, 6). K: (3, 3) intrinsics at the
    network size (needed with matches). pair_matches(i) -> ``Matches`` between frames i and
    i + 1, in pixels of ``match_size`` (W, H) when given (rescaled to the frames' size), else
    of the network size. predict_depth(images (B, H, W, 3)) -> (B, H, W, 1)
    metres (modes in ``MODES_NEEDING_DEPTH``).

    The estimators are injectable (tests, other back ends); by default they are the
    project's ``raumvo_jax.f2f`` solve and baselines:
    f2f_solver(kp_a (B, M, 2), kp_b, weights (B, M), K (B, 3, 3), R_init (B, 3, 3)) -> dict
    with rotation, translation, eigenvalue_ratio, num_steps, success;
    pnp_solver(kp_a (n, 2), kp_b (n, 2), depth_a (H, W), K) -> (T_a_b (4, 4) | None, inliers);
    essential_solver(kp_a, kp_b, K) -> (R_a_b, unit t_a_b) | None;
    scale_aligner(kp_a, kp_b, depth_a, K, R_a_b, unit t_a_b or None) -> (t_a_b (3,), scale) | None
    (None direction: the aligner's own essential-matrix direction, the paper's procedure).
    """
    check_mode(settings.mode, settings.f2f_init, settings.scale_source)
    mode = settings.mode
    if num_frames < 2:
        raise ValueError(f"odometry: sequence {name!r} has {num_frames} frame(s); odometry needs at least 2")
    if mode in MODES_NEEDING_MATCHES and (pair_matches is None or K is None):
        raise ValueError(f"odometry: mode {mode!r} needs matches and intrinsics K for sequence {name!r}")
    if mode in MODES_NEEDING_DEPTH and predict_depth is None:
        raise ValueError(f"odometry: mode {mode!r} needs a depth network (predict_depth)")
    if mode in ("pnp", "f2f_pnp") and pnp_solver is None:
        pnp_solver = _default_pnp_solver()
    if mode == "scale_aligned":
        scale_aligner = scale_aligner or _default_scale_aligner()
        if settings.scale_source == "essential" and essential_solver is None:
            essential_solver = _default_essential_solver()
    timings: dict[str, float] = {}
    t_start = time.perf_counter()
    num_pairs = num_frames - 1
    diag = PairDiagnostics.empty(num_pairs)

    t0 = time.perf_counter()
    pose_vectors = predict_pose_vectors(frame, num_frames, predict_pose, settings.batch_size, progress)
    timings["pose_net"] = time.perf_counter() - t0
    T_pn = np.asarray(se3.from_pose_vector(pose_vectors))
    R_pn, t_pn = T_pn[:, :3, :3], T_pn[:, :3, 3]

    R_other = R_ok = t_other = t_ok = None
    rot_name, trans_name = "f2f", "f2f"
    if mode in MODES_NEEDING_MATCHES:
        t0 = time.perf_counter()
        matches = [pair_matches(p) for p in _progress(range(num_pairs), num_pairs, "matches", progress)]
        timings["matching"] = time.perf_counter() - t0
        net_size = None
        if match_size is not None:
            probe = np.asarray(frame(0))
            net_size = (probe.shape[1], probe.shape[0])
        kp_a, kp_b, weights, used = pad_matches(matches, settings.max_matches, settings.confidence_threshold,
                                                match_size, net_size)
        diag.matches_used[:] = used
        enough = used >= settings.min_matches
        K = np.asarray(K, np.float64)

        if mode in MODES_USING_F2F:
            solver = f2f_solver or _default_f2f_solver(max_steps=settings.f2f_max_steps,
                                                       min_matches=settings.min_matches, robust=settings.f2f_robust)
            t0 = time.perf_counter()
            if settings.f2f_init == "constant":
                f2f = _solve_f2f_constant(solver, kp_a, kp_b, weights, K, enough, progress)
            else:
                R_init = R_pn if settings.f2f_init == "pose_net" else np.broadcast_to(np.eye(3), R_pn.shape)
                f2f = _solve_f2f_pairs(solver, kp_a, kp_b, weights, K, R_init, settings.batch_size, progress)
            timings["f2f"] = time.perf_counter() - t0
            # A pair without translation (the car stopped) has a valid rotation but no epipole:
            # F2F's strict ``success`` is recorded, the rotation is used wherever it is valid.
            success = np.asarray(f2f["success"], bool) & enough
            rotation_ok = np.asarray(f2f.get("rotation_valid", f2f["success"]), bool) & enough
            translation_ok = np.asarray(f2f.get("translation_valid", f2f["success"]), bool) & enough
            diag.f2f_success[:] = success
            diag.eigenvalue_ratio[:] = np.asarray(f2f["eigenvalue_ratio"], np.float64)
            diag.f2f_steps[:] = np.asarray(f2f["num_steps"], np.int64)
            R_other, R_ok = np.asarray(f2f["rotation"], np.float64), rotation_ok
            f2f_translation = np.asarray(f2f["translation"], np.float64)

        if mode in MODES_NEEDING_DEPTH:
            t_other = np.full((num_pairs, 3), np.nan)
            t_ok = np.zeros(num_pairs, bool)
            if mode == "pnp":
                R_other, R_ok, rot_name = np.full((num_pairs, 3, 3), np.nan), np.zeros(num_pairs, bool), "pnp"
            trans_name = "pnp" if mode in ("pnp", "f2f_pnp") else settings.scale_source
            timings["depth"] = timings["pnp"] = timings["scale"] = 0.0
            for start, stop in _progress(_batches(num_pairs, settings.batch_size),
                                         -(-num_pairs // settings.batch_size), "depth + two-view", progress):
                t0 = time.perf_counter()
                images = _pad_batch(np.stack([np.asarray(frame(i), np.float32) for i in range(start, stop)]),
                                    settings.batch_size)
                depth = np.asarray(predict_depth(images), np.float64)[: stop - start, ..., 0]
                timings["depth"] += time.perf_counter() - t0
                for p in range(start, stop):
                    n = int(used[p])
                    if not enough[p]:
                        continue
                    a, b = kp_a[p, :n][weights[p, :n] > 0], kp_b[p, :n][weights[p, :n] > 0]
                    t0 = time.perf_counter()
                    if mode in ("pnp", "f2f_pnp"):
                        T, inliers = pnp_solver(a, b, depth[p - start], K)
                        diag.pnp_inliers[p] = int(inliers)
                        if T is not None and np.all(np.isfinite(T)):
                            t_other[p], t_ok[p] = np.asarray(T)[:3, 3], True
                            if mode == "pnp":
                                R_other[p], R_ok[p] = np.asarray(T)[:3, :3], True
                        timings["pnp"] += time.perf_counter() - t0
                    else:
                        R_use = R_other[p] if R_ok[p] else R_pn[p]
                        direction, tried = None, False
                        if settings.scale_source == "f2f":
                            direction, tried = (f2f_translation[p], True) if translation_ok[p] else (None, False)
                        elif essential_solver is not None:
                            est = essential_solver(a, b, K)
                            direction = None if est is None else np.asarray(est[1], np.float64)
                            tried = direction is not None
                        else:
                            tried = True  # the aligner's own essential-matrix direction
                        if tried and (direction is None or np.all(np.isfinite(direction))):
                            out = scale_aligner(a, b, depth[p - start], K, R_use, direction)
                            if out is not None and np.all(np.isfinite(out[0])) and np.isfinite(out[1]):
                                diag.scale[p] = float(out[1])
                                t_other[p], t_ok[p] = np.asarray(out[0], np.float64), True
                        timings["scale"] += time.perf_counter() - t0

    T_rel, diag.rotation_source[:], diag.translation_source[:] = select_motion(
        R_pn, t_pn, R_other, R_ok, t_other, t_ok, rotation_name=rot_name, translation_name=trans_name)
    T_w = chain(T_rel)
    timings["total"] = time.perf_counter() - t_start
    return OdometryResult(name=name, T_w_cam=T_w, T_rel=T_rel, pose_vectors=pose_vectors, diagnostics=diag,
                          settings=settings, timings=timings)


# ----------------------------------------------------------------------------- writing

def save_result(out_dir: str | os.PathLike, result: OdometryResult, timestamps=None, frame_stride: int = 1) -> dict[str, str]:
    """Write a trajectory and its diagnostics, each file atomically.

    ``DIR/NAME.txt`` (KITTI, 12 columns, ``T_w_cam``), ``DIR/NAME.tum`` (TUM: timestamp
    tx ty tz qx qy qz qw; timestamps (N,) seconds, frame indices when None),
    ``DIR/NAME.diagnostics.csv`` (one row per pair) and ``DIR/NAME.summary.json``.
    Returns the paths by kind.
    """
    from raumvo_jax.eval import write_kitti_poses, write_tum_poses

    out_dir = os.fspath(out_dir)
    os.makedirs(out_dir, exist_ok=True)
    n = result.T_w_cam.shape[0]
    if timestamps is None:
        timestamps = np.arange(n, dtype=np.float64) * frame_stride
    timestamps = np.asarray(timestamps, np.float64)
    if timestamps.shape != (n,):
        raise ValueError(f"save_result: 'timestamps' must have shape ({n},), got {timestamps.shape}")
    paths = {
        "kitti": os.path.join(out_dir, f"{result.name}.txt"),
        "tum": os.path.join(out_dir, f"{result.name}.tum"),
        "diagnostics": os.path.join(out_dir, f"{result.name}.diagnostics.csv"),
        "summary": os.path.join(out_dir, f"{result.name}.summary.json"),
    }
    write_kitti_poses(paths["kitti"], result.T_w_cam)
    write_tum_poses(paths["tum"], result.T_w_cam, timestamps)
    atomic_write_text(paths["diagnostics"], result.diagnostics.to_csv(frame_stride))
    atomic_write_text(paths["summary"], json.dumps(result.summary(), indent=2) + "\n")
    return paths


# ----------------------------------------------------------------------------- sequences + models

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


def streaming_matcher(matcher, image: Callable[[int], np.ndarray]) -> Callable[[int], Any]:
    """``pair_matches(p)`` for consecutive pairs that detects each frame once.

    matcher: a name of ``raumvo_jax.features.MATCHER_NAMES`` or a ``Matcher``; image(i) ->
    the frame to detect in (any image ``Matcher.detect`` accepts). Features of frame p + 1
    are kept for pair p + 1, as the match cache builder does.
    """
    from raumvo_jax.features import get_matcher

    m = get_matcher(matcher) if isinstance(matcher, str) else matcher
    features: dict[int, Any] = {}

    def feats(i: int):
        if i not in features:
            for j in [j for j in features if j < i - 1]:
                del features[j]
            features[i] = m.detect(image(i), name=f"frame {i}")
        return features[i]

    def pair_matches(p: int):
        return m.match(feats(p), feats(p + 1))

    return pair_matches


def run_sequence(sequence, model, settings: OdometrySettings = OdometrySettings(), *, match_cache=None,
                 matcher=None, frame_stride: int = 1, progress: bool = True, data_root: str | None = None,
                 **estimators) -> OdometryResult:
    """Odometry of a ``raumvo_jax.data`` ``Sequence`` with a loaded ``Model``.

    model: ``raumvo_jax.train.load_model(...)`` (``.image_size``, ``.predict_pose``,
    ``.predict_depth``). Frames are resized to ``model.image_size`` and the intrinsics with
    them. Matches come from ``match_cache`` (a ``MatchCache`` of this sequence, pairs
    ``(k, k + frame_stride)`` in original frame numbers, rescaled from the cache's image size)
    or, without one, from ``matcher`` (a name or a ``Matcher``; matched at the network size).
    ``frame_stride``: the stride the sequence was opened with. Extra keyword arguments are
    passed to :func:`run_odometry` (estimators).
    """
    check_sequence_for_odometry(sequence)
    mode = settings.mode
    size = tuple(int(v) for v in model.image_size)
    if mode in MODES_NEEDING_MATCHES and match_cache is None and matcher is None:
        raise ValueError(missing_matches_message(sequence.name, data_root))
    if match_cache is not None and mode in MODES_NEEDING_MATCHES:
        if int(match_cache.stride) != int(frame_stride):
            raise ValueError(f"match cache of sequence {sequence.name!r} pairs frames {match_cache.stride} apart, "
                             f"the sequence is read with stride {frame_stride}: rebuild the cache with that stride")
        needed = (sequence.num_frames - 1) * int(frame_stride)
        if match_cache.num_pairs < needed:
            raise ValueError(f"match cache of sequence {sequence.name!r} has {match_cache.num_pairs} pairs, "
                             f"the sequence needs {needed}: rebuild it (`raumvo match`)")
    from raumvo_jax.geometry import camera

    K_net = np.asarray(camera.resize_intrinsics(np.asarray(sequence.K, np.float64), tuple(sequence.image_size), size))

    frames: dict[int, np.ndarray] = {}

    def frame(i: int) -> np.ndarray:
        if i not in frames:
            if len(frames) > 4 * settings.batch_size + 2:
                frames.pop(next(iter(frames)))
            frames[i] = network_frame(sequence.image(i), size)
        return frames[i]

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
                        progress=progress, **estimators)
