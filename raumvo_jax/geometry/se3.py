"""SE(3) as 4x4 homogeneous matrices.

Conventions
-----------
- ``T_a_b`` (..., 4, 4) maps points in frame b to frame a:
  ``x_a = R_a_b @ x_b + t_a_b``.
- KITTI pose files hold ``T_world_cam`` of every frame (world = first frame).
  The motion from frame i to frame j is ``T_i_j = inv(T_w_i) @ T_w_j``
  (:func:`relative`), and a trajectory is the running product of such
  relative poses (:func:`accumulate`).
- The pose network's 6-vector is ``[t, omega]`` (translation, then rotation
  vector), turned into ``[R | t]`` as Monodepth2's
  ``transformation_from_parameters``; ``invert=True`` returns its inverse.

All functions are batched over leading axes and accept numpy (float64
evaluation) or JAX arrays (jit/vmap/grad).
"""

from __future__ import annotations

from raumvo_jax.geometry import so3
from raumvo_jax.geometry._checks import check_trailing, namespace

__all__ = [
    "from_rotation_translation",
    "rotation",
    "translation",
    "identity",
    "from_pose_vector",
    "to_pose_vector",
    "inverse",
    "compose",
    "relative",
    "relative_consecutive",
    "accumulate",
    "transform_points",
]


def _float(x, xp):
    return so3._float(x, xp)


def from_rotation_translation(rotation, translation):
    """``[R | t]`` as 4x4: rotation (..., 3, 3), translation (..., 3) -> (..., 4, 4)."""
    xp = namespace(rotation, translation)
    r = _float(rotation, xp)
    t = _float(translation, xp).astype(r.dtype)
    check_trailing("se3.from_rotation_translation", "rotation", r, (3, 3))
    check_trailing("se3.from_rotation_translation", "translation", t, (3,))
    if r.shape[:-2] != t.shape[:-1]:
        raise ValueError(
            "se3.from_rotation_translation: batch shapes differ: 'rotation' has "
            f"{r.shape[:-2]}, 'translation' has {t.shape[:-1]}"
        )
    top = xp.concatenate([r, t[..., :, None]], axis=-1)
    bottom = xp.broadcast_to(xp.asarray([0.0, 0.0, 0.0, 1.0], dtype=r.dtype), t.shape[:-1] + (1, 4))
    return xp.concatenate([top, bottom], axis=-2)


def rotation(pose):
    """Rotation block (..., 3, 3) of (..., 4, 4) poses."""
    check_trailing("se3.rotation", "pose", pose, (4, 4))
    return pose[..., :3, :3]


def translation(pose):
    """Translation (..., 3) of (..., 4, 4) poses."""
    check_trailing("se3.translation", "pose", pose, (4, 4))
    return pose[..., :3, 3]


def identity(batch_shape=(), dtype=None, *, like=None):
    """Identity poses (*batch_shape, 4, 4); numpy unless ``like`` is a JAX array."""
    xp = namespace(like) if like is not None else namespace()
    dtype = dtype or (like.dtype if like is not None else "float64")
    return xp.broadcast_to(xp.eye(4, dtype=dtype), tuple(batch_shape) + (4, 4))


def from_pose_vector(pose_vector, invert: bool = False):
    """Pose network output ``[t, omega]`` (..., 6) -> ``[R | t]`` (..., 4, 4).

    ``invert=True`` gives ``[R^T | -R^T t]``, the inverse, exactly as
    Monodepth2's ``transformation_from_parameters(..., invert=True)``.
    """
    xp = namespace(pose_vector)
    x = _float(pose_vector, xp)
    check_trailing("se3.from_pose_vector", "pose_vector", x, (6,))
    pose = from_rotation_translation(so3.exp(x[..., 3:]), x[..., :3])
    return inverse(pose) if invert else pose


def to_pose_vector(pose):
    """``[t, omega]`` (..., 6) of (..., 4, 4) poses (inverse of :func:`from_pose_vector`)."""
    xp = namespace(pose)
    check_trailing("se3.to_pose_vector", "pose", pose, (4, 4))
    return xp.concatenate([translation(pose), so3.log(rotation(pose))], axis=-1)


def inverse(pose):
    """Closed-form inverse ``[R^T | -R^T t]`` of (..., 4, 4) rigid poses."""
    xp = namespace(pose)
    pose = _float(pose, xp)
    check_trailing("se3.inverse", "pose", pose, (4, 4))
    rt = xp.swapaxes(pose[..., :3, :3], -1, -2)
    t = -(rt @ pose[..., :3, 3:4])[..., 0]
    return from_rotation_translation(rt, t)


def compose(*poses):
    """Product ``T_1 @ T_2 @ ...`` of (..., 4, 4) poses (``T_a_b @ T_b_c = T_a_c``)."""
    if not poses:
        raise ValueError("se3.compose: needs at least one pose")
    out = poses[0]
    check_trailing("se3.compose", "poses[0]", out, (4, 4))
    for i, p in enumerate(poses[1:], 1):
        check_trailing("se3.compose", f"poses[{i}]", p, (4, 4))
        out = out @ p
    return out


def relative(T_w_a, T_w_b):
    """``T_a_b = inv(T_w_a) @ T_w_b`` from two absolute poses (..., 4, 4)."""
    check_trailing("se3.relative", "T_w_a", T_w_a, (4, 4))
    check_trailing("se3.relative", "T_w_b", T_w_b, (4, 4))
    return inverse(T_w_a) @ T_w_b


def relative_consecutive(T_w_i):
    """Consecutive motions ``T_i_(i+1)`` (..., N-1, 4, 4) of a trajectory (..., N, 4, 4)."""
    check_trailing("se3.relative_consecutive", "T_w_i", T_w_i, (-1, 4, 4))
    return relative(T_w_i[..., :-1, :, :], T_w_i[..., 1:, :, :])


def accumulate(T_rel, T_w_0=None):
    """Chain relative poses into a trajectory.

    T_rel: (..., N, 4, 4) with ``T_rel[i] = T_i_(i+1)``; T_w_0: (..., 4, 4) or
    None (identity). Returns T_w_i: (..., N+1, 4, 4), ``T_w_(i+1) = T_w_i @ T_rel[i]``.

    A prefix product by recursive doubling: log2(N) batched matrix products,
    no Python loop over frames, and the same code under jit.
    """
    xp = namespace(T_rel, T_w_0)
    T_rel = _float(T_rel, xp)
    check_trailing("se3.accumulate", "T_rel", T_rel, (-1, 4, 4))
    batch = T_rel.shape[:-3]
    if T_w_0 is None:
        T_w_0 = xp.broadcast_to(xp.eye(4, dtype=T_rel.dtype), batch + (4, 4))
    check_trailing("se3.accumulate", "T_w_0", T_w_0, (4, 4))
    prefix = xp.concatenate([xp.asarray(T_w_0, dtype=T_rel.dtype)[..., None, :, :], T_rel], axis=-3)
    n = prefix.shape[-3]
    step = 1
    while step < n:
        prefix = xp.concatenate(
            [prefix[..., :step, :, :], prefix[..., : n - step, :, :] @ prefix[..., step:, :, :]], axis=-3
        )
        step *= 2
    return prefix


def transform_points(pose, points):
    """Apply (..., 4, 4) poses to (..., N, 3) points: ``R @ x + t`` -> (..., N, 3)."""
    xp = namespace(pose, points)
    check_trailing("se3.transform_points", "pose", pose, (4, 4))
    check_trailing("se3.transform_points", "points", points, (-1, 3))
    r = pose[..., :3, :3]
    t = pose[..., :3, 3]
    return xp.einsum("...ij,...nj->...ni", r, points) + t[..., None, :]
