"""Trajectory files: KITTI and TUM formats, read and written exactly.

Public API (stable)
-------------------
- :func:`read_kitti_trajectory` ``(path) -> KittiTrajectory(frames, poses)``
- :func:`read_kitti_poses` ``(path) -> poses (N, 4, 4) float64``
- :func:`write_kitti_poses` ``(path, poses, frames=None)``
- :func:`read_tum_poses` ``(path) -> TumTrajectory(timestamps, poses)``
- :func:`write_tum_poses` ``(path, poses, timestamps)``
- :func:`read_kitti_times` ``(path) -> (N,) float64 seconds``
- :func:`trajectory_from_motions`, :func:`motions_from_trajectory`
- :func:`check_rotations` ``(poses, name, lines=None) -> int`` (refuses non-rotations, warns
  with the count of nearly-rotations; tolerances :data:`ROTATION_TOLERANCE`,
  :data:`ROTATION_REJECT_TOLERANCE`)
- :class:`PoseWarning`, :class:`EvaluationNotice` (warning categories)

Formats
-------
KITTI: one pose a line, the 3x4 row-major ``[R | t]`` of ``T_world_cam`` (12
floats), or 13 with a leading frame index (kitti-odom-eval's format; the frame
indices must be integers, strictly increasing). Without an index, line k is
frame k.

TUM: ``timestamp tx ty tz qx qy qz qw`` (seconds; quaternion scalar last),
``#`` comment lines allowed. Quaternions are converted with
:func:`raumvo_jax.geometry.so3.from_quaternion` / ``to_quaternion``.

Every value is written with 17 significant digits (``%.17g``), so a
write/read round trip is exact for KITTI and within 1e-15 for TUM (through the
quaternion). Files are written atomically (temporary file in the same folder,
then ``os.replace``).

Errors name the file and, where it applies, the line (1-based):
``ValueError("poses/09.txt:17: expected 12 or 13 values, got 11")``.
"""

from __future__ import annotations

import os
import warnings
from typing import NamedTuple

import numpy as np

from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.geometry import se3, so3

__all__ = [
    "KittiTrajectory",
    "TumTrajectory",
    "PoseWarning",
    "EvaluationNotice",
    "read_kitti_trajectory",
    "read_kitti_poses",
    "write_kitti_poses",
    "read_tum_poses",
    "write_tum_poses",
    "read_kitti_times",
    "trajectory_from_motions",
    "motions_from_trajectory",
    "check_rotations",
    "ROTATION_TOLERANCE",
    "ROTATION_REJECT_TOLERANCE",
]

#: A rotation block is accepted silently when ``|det R - 1| <= tol`` and ``max|R^T R - I| <= tol``
#: (files written with 4 or more significant digits pass).
ROTATION_TOLERANCE = 1e-3

#: A rotation block is refused (``ValueError`` naming the file and line) when ``det R <= 0`` (a
#: zero block, a reflection, a singular matrix) or ``max|R^T R - I| > ROTATION_REJECT_TOLERANCE``
#: (e.g. a scale outside about [0.87, 1.12] folded into R): such a block is not a noisy rotation,
#: and the metrics of it are meaningless or NaN. Between the two tolerances a block is evaluated
#: as given, with one :class:`PoseWarning`.
ROTATION_REJECT_TOLERANCE = 0.25


class PoseWarning(UserWarning):
    """Poses whose rotation block is not a rotation (evaluated as given)."""


class EvaluationNotice(UserWarning):
    """Something the user should know about what was evaluated (e.g. a shorter prediction)."""


class KittiTrajectory(NamedTuple):
    frames: np.ndarray  # (N,) int64 frame indices
    poses: np.ndarray  # (N, 4, 4) float64 T_world_cam


class TumTrajectory(NamedTuple):
    timestamps: np.ndarray  # (N,) float64 seconds
    poses: np.ndarray  # (N, 4, 4) float64 T_world_cam


def _read_rows(path, allowed: tuple[int, ...], comments: bool) -> tuple[np.ndarray, np.ndarray]:
    """Parse a whitespace table; every row must have the same count, one of ``allowed``.

    Returns (values (N, C) float64, line numbers (N,) 1-based). Blank lines at
    the end are ignored; a blank line before data is an error (it would shift
    KITTI's implicit frame numbering).
    """
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            text = f.read()
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such file") from None
    except UnicodeDecodeError as exc:
        raise ValueError(f"{path}: not a text file ({exc.reason})") from None
    lines = text.splitlines()
    while lines and not lines[-1].strip():
        lines.pop()
    rows, numbers = [], []
    width = None
    for number, line in enumerate(lines, 1):
        stripped = line.strip()
        if comments and stripped.startswith("#"):
            continue
        tokens = stripped.split()
        if not tokens:
            raise ValueError(f"{path}:{number}: empty line inside the data")
        if len(tokens) not in allowed:
            want = " or ".join(str(a) for a in allowed)
            raise ValueError(f"{path}:{number}: expected {want} values, got {len(tokens)}")
        if width is None:
            width = len(tokens)
        elif len(tokens) != width:
            raise ValueError(f"{path}:{number}: {len(tokens)} values, but earlier lines have {width}")
        rows.append(tokens)
        numbers.append(number)
    if not rows:
        raise ValueError(f"{path}: empty file (no poses)")
    try:
        values = np.array(rows, dtype=np.float64)
    except ValueError:
        for tokens, number in zip(rows, numbers):
            for token in tokens:
                try:
                    float(token)
                except ValueError:
                    raise ValueError(f"{path}:{number}: not a number: {token!r}") from None
        raise
    bad = ~np.isfinite(values)
    if bad.any():
        row, col = np.argwhere(bad)[0]
        raise ValueError(
            f"{path}:{numbers[row]}: non-finite value {rows[row][col]!r} ({int(bad.any(axis=1).sum())} such line(s))"
        )
    return values, np.asarray(numbers)


def check_rotations(poses, name: str, tolerance: float = ROTATION_TOLERANCE, lines=None) -> int:
    """Refuse blocks that are not rotations; count (and warn about) those only nearly rotations.

    poses: (N, 4, 4); name: the file, for messages; lines: (N,) 1-based line numbers of the poses
    in that file (default: pose k is line k + 1). Raises ``ValueError("FILE:LINE: rotation block
    is not a rotation (...)")`` at the first block with a non-finite value, ``det R <= 0`` or
    ``max|R^T R - I| > ROTATION_REJECT_TOLERANCE``. A block with ``|det R - 1|`` or
    ``max |R^T R - I|`` above ``tolerance`` gives one :class:`PoseWarning` with the count; those
    poses are left as given. Returns the count.
    """
    R = np.asarray(poses, dtype=np.float64)[..., :3, :3]
    lines = np.arange(1, R.shape[0] + 1) if lines is None else np.asarray(lines)
    finite = np.isfinite(R).all(axis=(-2, -1))
    safe = np.where(finite[:, None, None], R, np.eye(3))
    ortho, _ = so3.orthonormality_error(safe)
    det = np.linalg.det(safe)
    refused = ~finite | (det <= 0.0) | (ortho > ROTATION_REJECT_TOLERANCE)
    if refused.any():
        k = int(np.argmax(refused))
        why = ("non-finite values" if not finite[k]
               else f"det {det[k]:.3g} <= 0" if det[k] <= 0.0
               else f"max|R^T R - I| = {ortho[k]:.3g} > {ROTATION_REJECT_TOLERANCE:g}")
        raise ValueError(f"{name}:{int(lines[k])}: rotation block is not a rotation ({why}; "
                         f"{int(refused.sum())} such pose(s) in the file)")
    bad = (ortho > tolerance) | (np.abs(det - 1.0) > tolerance)
    count = int(bad.sum())
    if count:
        first = int(np.argmax(bad))
        warnings.warn(
            f"{name}: {count} of {len(bad)} pose(s) have a rotation block that is not a rotation "
            f"(|det - 1| or max|R^T R - I| > {tolerance:g}; first at pose {first}); evaluated as given",
            PoseWarning,
            stacklevel=2,
        )
    return count


def _poses_from_rows(rows: np.ndarray) -> np.ndarray:
    n = rows.shape[0]
    poses = np.zeros((n, 4, 4), dtype=np.float64)
    poses[:, :3, :] = rows.reshape(n, 3, 4)
    poses[:, 3, 3] = 1.0
    return poses


def read_kitti_trajectory(path, *, check: bool = True) -> KittiTrajectory:
    """Read a KITTI pose file (12 or 13 columns).

    Returns ``KittiTrajectory(frames (N,) int64, poses (N, 4, 4) float64)``.
    Rotation blocks are checked by :func:`check_rotations`: one that is not a
    rotation at all is a ``ValueError`` naming the file and line, nearly-rotations
    give one :class:`PoseWarning` with their count (``check=False`` skips both).
    """
    path = os.fspath(path)
    values, numbers = _read_rows(path, (12, 13), comments=False)
    if values.shape[1] == 13:
        index = values[:, 0]
        not_int = (index != np.round(index)) | (index < 0)
        if not_int.any():
            k = int(np.argmax(not_int))
            raise ValueError(f"{path}:{numbers[k]}: frame index {float(index[k]):g} is not a non-negative integer")
        frames = index.astype(np.int64)
        step = np.diff(frames)
        if (step <= 0).any():
            k = int(np.argmax(step <= 0)) + 1
            raise ValueError(
                f"{path}:{numbers[k]}: frame index {frames[k]} does not increase (previous {frames[k - 1]})"
            )
        values = values[:, 1:]
    else:
        frames = np.arange(values.shape[0], dtype=np.int64)
    poses = _poses_from_rows(values)
    if check:
        check_rotations(poses, path, lines=numbers)
    return KittiTrajectory(frames, poses)


def read_kitti_poses(path) -> np.ndarray:
    """Poses ``T_world_cam`` (N, 4, 4) float64 of a KITTI file (frame indices dropped)."""
    return read_kitti_trajectory(path).poses


def _check_poses(poses, func: str) -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4) or poses.shape[0] == 0:
        raise ValueError(f"{func}: argument 'poses' must have shape (N, 4, 4) with N >= 1, got {poses.shape}")
    if not np.all(np.isfinite(poses)):
        raise ValueError(f"{func}: argument 'poses' holds non-finite values")
    return poses


def _write_atomic(path, text: str) -> None:
    atomic_write_text(path, text)


def _format_rows(values: np.ndarray) -> str:
    fmt = " ".join(["%.17g"] * values.shape[1])
    return "".join(fmt % tuple(row) + "\n" for row in values.tolist())


def write_kitti_poses(path, poses, frames=None) -> None:
    """Write (N, 4, 4) poses as a KITTI file, atomically.

    With ``frames`` (N,) integers, writes the 13-column format (index first).
    """
    poses = _check_poses(poses, "write_kitti_poses")
    values = poses[:, :3, :].reshape(-1, 12)
    if frames is not None:
        frames = np.asarray(frames)
        if frames.shape != (poses.shape[0],):
            raise ValueError(f"write_kitti_poses: 'frames' must have shape ({poses.shape[0]},), got {frames.shape}")
        values = np.concatenate([frames.astype(np.float64)[:, None], values], axis=1)
        text = "".join(
            f"{int(i)} " + " ".join("%.17g" % v for v in row) + "\n"
            for i, row in zip(frames.tolist(), values[:, 1:].tolist())
        )
    else:
        text = _format_rows(values)
    _write_atomic(path, text)


def read_tum_poses(path) -> TumTrajectory:
    """Read a TUM file ``timestamp tx ty tz qx qy qz qw`` -> ``TumTrajectory(timestamps, poses)``."""
    path = os.fspath(path)
    values, numbers = _read_rows(path, (8,), comments=True)
    q = values[:, 4:8]
    norm = np.linalg.norm(q, axis=1)
    if (norm < 1e-12).any():
        k = int(np.argmax(norm < 1e-12))
        raise ValueError(f"{path}:{numbers[k]}: zero quaternion")
    poses = se3.from_rotation_translation(so3.from_quaternion(q), values[:, 1:4])
    return TumTrajectory(values[:, 0].copy(), np.ascontiguousarray(poses))


def write_tum_poses(path, poses, timestamps) -> None:
    """Write (N, 4, 4) poses with (N,) timestamps (seconds) as a TUM file, atomically."""
    poses = _check_poses(poses, "write_tum_poses")
    timestamps = np.asarray(timestamps, dtype=np.float64)
    if timestamps.shape != (poses.shape[0],):
        raise ValueError(
            f"write_tum_poses: 'timestamps' must have shape ({poses.shape[0]},), got {timestamps.shape}"
        )
    if not np.all(np.isfinite(timestamps)):
        raise ValueError("write_tum_poses: 'timestamps' holds non-finite values")
    q = so3.to_quaternion(poses[:, :3, :3])
    values = np.concatenate([timestamps[:, None], poses[:, :3, 3], q], axis=1)
    _write_atomic(path, "# timestamp tx ty tz qx qy qz qw\n" + _format_rows(values))


def read_kitti_times(path) -> np.ndarray:
    """KITTI ``times.txt``: (N,) float64 seconds, one a line."""
    values, _ = _read_rows(path, (1,), comments=False)
    return values[:, 0].copy()


def trajectory_from_motions(T_rel, T_w_0=None) -> np.ndarray:
    """Absolute trajectory (N+1, 4, 4) from consecutive motions ``T_i_(i+1)`` (N, 4, 4).

    The running product of :func:`raumvo_jax.geometry.se3.accumulate`; starts at
    ``T_w_0`` (identity when None).
    """
    return se3.accumulate(np.asarray(T_rel, dtype=np.float64), T_w_0)


def motions_from_trajectory(T_w_i) -> np.ndarray:
    """Consecutive motions ``T_i_(i+1) = inv(T_w_i) @ T_w_(i+1)`` (N-1, 4, 4) of (N, 4, 4)."""
    return se3.relative_consecutive(np.asarray(T_w_i, dtype=np.float64))
