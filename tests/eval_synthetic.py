"""Synthetic driving-like trajectories and a loop reference of the KITTI metrics (eval tests only)."""

from __future__ import annotations

import numpy as np

from raumvo_jax.geometry import se3, so3


def drive(n: int, seed: int, step_m: float = 1.2) -> np.ndarray:
    """A smooth car-like trajectory T_world_cam (n, 4, 4), camera z forward, first pose identity.

    Yaw is a random walk (turns), pitch and roll small; the camera moves
    about ``step_m`` metres a frame along its own z axis.
    """
    rng = np.random.default_rng(seed)
    omega = np.zeros((n - 1, 3))
    omega[:, 1] = np.cumsum(rng.normal(0.0, 0.004, n - 1)).clip(-0.05, 0.05)  # yaw about camera y
    omega[:, 0] = rng.normal(0.0, 0.002, n - 1)
    omega[:, 2] = rng.normal(0.0, 0.002, n - 1)
    t = np.zeros((n - 1, 3))
    t[:, 2] = step_m * (1.0 + 0.2 * np.sin(np.arange(n - 1) / 37.0))
    t[:, :2] = rng.normal(0.0, 0.01, (n - 1, 2))
    motions = se3.from_rotation_translation(so3.exp(omega), t)
    return se3.accumulate(motions)


def perturb(T_w: np.ndarray, seed: int, rot_sigma: float = 2e-3, trans_sigma: float = 2e-2) -> np.ndarray:
    """An estimate: the ground truth's motions with noise, chained again."""
    rng = np.random.default_rng(seed)
    motions = se3.relative_consecutive(T_w)
    noise = se3.from_rotation_translation(
        so3.exp(rng.normal(0.0, rot_sigma, (motions.shape[0], 3))), rng.normal(0.0, trans_sigma, (motions.shape[0], 3))
    )
    return se3.accumulate(motions @ noise, T_w[0])


# ---------------------------------------------------------------------------
# A straight transcription of the definition in ../shared/DESIGN.md, one pose at
# a time with Python dicts and loops, written independently of the module.
def _umeyama_loop(x, y, with_scale):
    n = len(x)
    mx = sum(x) / n
    my = sum(y) / n
    var = sum(float(np.dot(a - mx, a - mx)) for a in x) / n
    cov = sum(np.outer(b - my, a - mx) for a, b in zip(x, y)) / n
    u, d, vt = np.linalg.svd(cov)
    s = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        s[2, 2] = -1
    r = u @ s @ vt
    c = np.trace(np.diag(d) @ s) / var if with_scale else 1.0
    return r, my - c * r @ mx, c


def reference_metrics(gt_all, pred_poses, frames, align):
    """Loop reference: returns dict t_err %, r_err deg/100m, ate, rpe_trans, rpe_rot, per_length."""
    inv = np.linalg.inv
    gt = {int(f): gt_all[int(f)].copy() for f in frames}
    pred = {int(f): p.copy() for f, p in zip(frames, pred_poses)}
    f0 = int(frames[0])
    g0, p0 = inv(gt_all[f0]), inv(pred[f0])
    for f in pred:
        gt[f] = g0 @ gt[f]
        pred[f] = p0 @ pred[f]
    if align == "scale":
        num = sum(float(np.dot(pred[f][:3, 3], gt[f][:3, 3])) for f in pred)
        den = sum(float(np.dot(pred[f][:3, 3], pred[f][:3, 3])) for f in pred)
        for f in pred:
            pred[f][:3, 3] *= num / den
    elif align in ("scale_7dof", "6dof", "7dof"):
        r, t, c = _umeyama_loop([pred[f][:3, 3] for f in pred], [gt[f][:3, 3] for f in pred], align != "6dof")
        for f in pred:
            pred[f][:3, 3] *= c
            if align != "scale_7dof":
                A = np.eye(4)
                A[:3, :3], A[:3, 3] = r, t
                pred[f] = A @ pred[f]
    dist = [0.0]
    for i in range(1, len(gt_all)):
        dist.append(dist[-1] + float(np.linalg.norm(gt_all[i][:3, 3] - gt_all[i - 1][:3, 3])))
    segs = []
    for first in range(0, len(gt_all), 10):
        for length in (100, 200, 300, 400, 500, 600, 700, 800):
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + length), None)
            if last is None or first not in pred or last not in pred:
                continue
            E = inv(inv(pred[first]) @ pred[last]) @ (inv(gt[first]) @ gt[last])
            ang = np.arccos(max(min(0.5 * (np.trace(E[:3, :3]) - 1), 1.0), -1.0))
            segs.append((length, np.linalg.norm(E[:3, 3]) / length, ang / length))
    rpe_t, rpe_r = [], []
    for f in pred:
        if f + 1 in pred:
            E = inv(inv(gt[f]) @ gt[f + 1]) @ (inv(pred[f]) @ pred[f + 1])
            rpe_t.append(np.linalg.norm(E[:3, 3]))
            rpe_r.append(np.degrees(np.arccos(max(min(0.5 * (np.trace(E[:3, :3]) - 1), 1.0), -1.0))))
    ate = np.sqrt(np.mean([np.sum((gt[f][:3, 3] - pred[f][:3, 3]) ** 2) for f in pred]))
    per_length = {}
    for length in (100, 200, 300, 400, 500, 600, 700, 800):
        sel = [s for s in segs if s[0] == length]
        per_length[str(length)] = (
            (np.mean([s[1] for s in sel]) * 100, np.degrees(np.mean([s[2] for s in sel])) * 100, len(sel))
            if sel else (None, None, 0)
        )
    return {
        "t_err": np.mean([s[1] for s in segs]) * 100 if segs else None,
        "r_err": np.degrees(np.mean([s[2] for s in segs])) * 100 if segs else None,
        "ate": ate,
        "rpe_trans": np.mean(rpe_t),
        "rpe_rot": np.mean(rpe_r),
        "segments": len(segs),
        "per_length": per_length,
    }
