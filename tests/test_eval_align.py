"""Alignment: Umeyama against known similarities, and what each mode applies."""

import numpy as np
import pytest
from eval_synthetic import drive
from hypothesis import given, settings
from hypothesis import strategies as st

from raumvo_jax.eval import ALIGNMENTS, align_trajectory, express_in_first, umeyama
from raumvo_jax.eval.align import least_squares_scale
from raumvo_jax.geometry import se3, so3


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), scale=st.floats(0.01, 100.0))
def test_umeyama_recovers_a_similarity(seed, scale):
    rng = np.random.default_rng(seed)
    x = rng.normal(0.0, 10.0, (50, 3))
    R = so3.exp(rng.normal(0.0, 2.0, 3))
    t = rng.normal(0.0, 100.0, 3)
    y = scale * x @ R.T + t
    sim = umeyama(x, y, with_scale=True)
    np.testing.assert_allclose(sim.rotation, R, atol=1e-9)
    np.testing.assert_allclose(sim.translation, t, atol=1e-7 * (1 + np.abs(t).max()))
    assert sim.scale == pytest.approx(scale, rel=1e-10)
    rigid = umeyama(x, x @ R.T + t, with_scale=False)
    np.testing.assert_allclose(rigid.rotation, R, atol=1e-9)
    assert rigid.scale == 1.0


def test_umeyama_never_returns_a_reflection():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(30, 3))
    y = x * np.array([1.0, 1.0, -1.0])  # a mirror image: best proper rotation is not identity
    sim = umeyama(x, y, with_scale=True)
    assert np.linalg.det(sim.rotation) == pytest.approx(1.0)
    # the residual is no better than the exact reflection would give and no worse than identity
    res = np.sum((sim.scale * x @ sim.rotation.T + sim.translation - y) ** 2)
    assert 0 < res <= np.sum((x - y) ** 2) + 1e-9


def test_umeyama_minimises_the_residual_locally():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(40, 3))
    y = 2.0 * x @ so3.exp(np.array([0.3, -0.2, 1.0])).T + 1.0 + rng.normal(0.0, 0.1, (40, 3))
    sim = umeyama(x, y)

    def cost(R, t, s):
        return np.sum((s * x @ R.T + t - y) ** 2)

    best = cost(*sim)
    for k in range(20):
        d = 1e-4 * rng.normal(size=7)
        assert cost(so3.exp(d[:3]) @ sim.rotation, sim.translation + d[3:6], sim.scale * (1 + d[6])) >= best


def test_least_squares_scale_closed_form():
    rng = np.random.default_rng(1)
    p = rng.normal(size=(20, 3))
    g = rng.normal(size=(20, 3))
    s = least_squares_scale(p, g)
    grid = s + np.linspace(-1e-3, 1e-3, 5)
    costs = [np.sum((c * p - g) ** 2) for c in grid]
    assert np.argmin(costs) == 2


def test_modes_apply_what_they_say():
    gt = express_in_first(drive(150, seed=2))
    M = se3.from_rotation_translation(so3.exp(np.array([0.1, 0.5, -0.2])), np.array([3.0, -1.0, 7.0]))
    est = M[None] @ gt
    est[:, :3, 3] *= 0.5  # (a scaled, rigidly moved copy, not re-expressed)
    out = {mode: align_trajectory(gt, est, mode) for mode in ALIGNMENTS}
    np.testing.assert_array_equal(out["none"][0], est)
    # 7dof undoes both exactly; scale never touches rotations
    np.testing.assert_allclose(out["7dof"][0], gt, atol=1e-9)
    assert out["7dof"][1].scale == pytest.approx(2.0)
    # scale_7dof: Umeyama's scale only, rotations untouched
    np.testing.assert_array_equal(out["scale_7dof"][0][:, :3, :3], est[:, :3, :3])
    np.testing.assert_allclose(out["scale_7dof"][0][:, :3, 3], 2.0 * est[:, :3, 3], rtol=1e-9)
    # 6dof: rigid only, scale 1, so the positions keep half the spread
    assert out["6dof"][1].scale == 1.0
    spread = np.linalg.norm(out["6dof"][0][:, :3, 3] - out["6dof"][0][:, :3, 3].mean(0), axis=1)
    np.testing.assert_allclose(spread, 0.5 * np.linalg.norm(gt[:, :3, 3] - gt[:, :3, 3].mean(0), axis=1), rtol=1e-9)
    # scale: s = sum(p.g) / sum(p.p) on positions only
    p, g = est[:, :3, 3], gt[:, :3, 3]
    assert out["scale"][1].scale == pytest.approx(np.sum(p * g) / np.sum(p * p), rel=1e-12)
    np.testing.assert_array_equal(out["scale"][0][:, :3, :3], est[:, :3, :3])
    assert not np.shares_memory(out["scale"][0], est)


def test_bad_alignment_arguments():
    gt = drive(5, seed=0)
    with pytest.raises(ValueError, match="unknown alignment 'umeyama'"):
        align_trajectory(gt, gt, "umeyama")
    with pytest.raises(ValueError, match=r"must both be \(N, 4, 4\)"):
        align_trajectory(gt, gt[:4], "7dof")
    with pytest.raises(ValueError, match="all source positions coincide"):
        umeyama(np.zeros((4, 3)), np.ones((4, 3)))
