"""Per-pair diagnostics (the CSV beside each trajectory) and the result of one sequence."""

from __future__ import annotations

import csv
import dataclasses
import io
import os
from typing import Any

import numpy as np

from raumvo_jax.odometry._settings import OdometrySettings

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
        """The record of ``num_pairs`` pairs before any estimator ran (every "not run" value)."""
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

    def update(self, values: dict[str, np.ndarray]) -> None:
        """Write an estimator's per-pair columns (``{field name: (P,) array}``) into the record."""
        for name, value in values.items():
            if name not in self.__dataclass_fields__:
                raise ValueError(f"PairDiagnostics: an estimator reported an unknown column {name!r}")
            getattr(self, name)[:] = value

    def counts(self) -> dict[str, dict[str, int]]:
        """How many pairs took each rotation and translation source."""
        out: dict[str, dict[str, int]] = {}
        for field in ("rotation_source", "translation_source"):
            names, counts = np.unique(np.asarray(getattr(self, field), dtype=str), return_counts=True)
            out[field] = {str(n): int(c) for n, c in zip(names, counts)}
        return out

    def to_csv(self, frame_stride: int = 1) -> str:
        """CSV text, one row per pair; ``frame_a``/``frame_b`` in original frame numbers."""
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
    timings: seconds spent per stage (``pose_net``, ``matching``, one key per estimator that ran
    (``f2f``, ``pnp``, ``scale``), ``depth``, ``total``).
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
        """The ``NAME.summary.json`` record: sizes, settings, sources, F2F failures (``f2f_failed``: not
        F2F's strict ``success``; ``f2f_rotation_used``: pairs whose rotation is F2F's), timings."""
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
            # Not 'pairs - f2f_failed': F2F's rotation is used wherever it is rotation_valid, a
            # stricter test (the translation too) decides f2f_failed.
            "f2f_rotation_used": int((ran_f2f & (d.rotation_source == "f2f")).sum()),
            "mean_matches_used": float(d.matches_used.mean()) if d.num_pairs else 0.0,
            "timings_s": {k: round(float(v), 4) for k, v in self.timings.items()},
        }
