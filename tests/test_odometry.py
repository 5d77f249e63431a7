"""Odometry core: chaining, selection and fallbacks, padding, batching, the estimators and their
registry, atomic writes."""

from __future__ import annotations

import os

import numpy as np
import pytest

from raumvo_jax import odometry
from raumvo_jax._atomic import atomic_write_text
from raumvo_jax.features import Matches
from raumvo_jax.geometry import camera, se3, so3


def _random_motions(rng, num, rot_scale=0.05, trans_scale=1.0):
    omega = rng.normal(size=(num, 3)) * rot_scale
    t = rng.normal(size=(num, 3)) * trans_scale
    return se3.from_rotation_translation(so3.exp(omega), t)


def test_chain_matches_a_loop_of_products_and_inverts_relative():
    rng = np.random.default_rng(0)
    T_rel = _random_motions(rng, 37)
    T_w = odometry.chain(T_rel)
    expect = [np.eye(4)]
    for T in T_rel:
        expect.append(expect[-1] @ T)
    np.testing.assert_allclose(T_w, np.stack(expect), atol=1e-12)
    np.testing.assert_allclose(se3.relative_consecutive(T_w), T_rel, atol=1e-12)
    with pytest.raises(ValueError, match="T_rel"):
        odometry.chain(np.zeros((3, 3, 4)))


def test_select_motion_takes_other_estimates_only_where_they_succeeded():
    rng = np.random.default_rng(1)
    T_pn, T_other = _random_motions(rng, 5), _random_motions(rng, 5)
    R_ok = np.array([True, False, True, False, True])
    t_ok = np.array([False, False, True, True, False])
    R_other = T_other[:, :3, :3].copy()
    R_other[4] = np.nan  # a "success" with a non-finite value must still fall back
    T, rs, ts = odometry.select_motion(T_pn[:, :3, :3], T_pn[:, :3, 3], R_other, R_ok, T_other[:, :3, 3], t_ok,
                                       rotation_name="f2f", translation_name="pnp")
    assert list(rs) == ["f2f", "pose_net", "f2f", "pose_net", "pose_net"]
    assert list(ts) == ["pose_net", "pose_net", "pnp", "pnp", "pose_net"]
    for p in range(5):
        R_expect = T_other[p, :3, :3] if rs[p] == "f2f" else T_pn[p, :3, :3]
        t_expect = T_other[p, :3, 3] if ts[p] == "pnp" else T_pn[p, :3, 3]
        np.testing.assert_array_equal(T[p, :3, :3], R_expect)
        np.testing.assert_array_equal(T[p, :3, 3], t_expect)
        np.testing.assert_array_equal(T[p, 3], [0, 0, 0, 1])


def test_substitute_ground_truth_swaps_one_part():
    rng = np.random.default_rng(2)
    pred, gt = _random_motions(rng, 4), _random_motions(rng, 4)
    rot = odometry.substitute_ground_truth(pred, gt, "rotation")
    np.testing.assert_array_equal(rot[:, :3, :3], gt[:, :3, :3])
    np.testing.assert_array_equal(rot[:, :3, 3], pred[:, :3, 3])
    trans = odometry.substitute_ground_truth(pred, gt, "translation")
    np.testing.assert_array_equal(trans[:, :3, :3], pred[:, :3, :3])
    np.testing.assert_array_equal(trans[:, :3, 3], gt[:, :3, 3])
    np.testing.assert_allclose(odometry.substitute_ground_truth(rot, gt, "translation"), gt, atol=0)
    with pytest.raises(ValueError, match="part"):
        odometry.substitute_ground_truth(pred, gt, "scale")


def test_pad_matches_keeps_the_most_confident_and_weights_by_threshold():
    m1 = Matches(np.arange(10, dtype=np.float32).reshape(5, 2), np.arange(10, 20, dtype=np.float32).reshape(5, 2),
                 np.array([0.5, 0.95, 0.99, 0.2, 0.91], np.float32))
    m2 = Matches.empty()
    kp_a, kp_b, w, used = odometry.pad_matches([m1, m2], max_matches=4, confidence_threshold=0.9)
    assert kp_a.shape == (2, 4, 2) and w.shape == (2, 4) and kp_a.dtype == np.float32
    # order by confidence: 0.99 (idx 2), 0.95 (1), 0.91 (4), 0.5 (0); 0.2 dropped
    np.testing.assert_array_equal(kp_a[0], m1.keypoints_a[[2, 1, 4, 0]])
    np.testing.assert_array_equal(kp_b[0], m1.keypoints_b[[2, 1, 4, 0]])
    np.testing.assert_array_equal(w[0], [1, 1, 1, 0])
    np.testing.assert_array_equal(w[1], 0)
    np.testing.assert_array_equal(used, [3, 0])


def test_pad_matches_rescales_as_the_intrinsics_are_resized():
    rng = np.random.default_rng(3)
    K = camera.intrinsics_matrix(718.0, 718.0, 607.0, 185.0)
    points = np.concatenate([rng.uniform(-5, 5, (20, 2)), rng.uniform(4, 40, (20, 1))], axis=1)
    pix, _ = camera.project(points[None], K[None])
    K_small = camera.resize_intrinsics(K, (1241, 376), (640, 192))
    pix_small, _ = camera.project(points[None], K_small[None])
    m = Matches(pix[0].astype(np.float32), pix[0].astype(np.float32), np.ones(20, np.float32))
    kp_a, _, _, _ = odometry.pad_matches([m], 20, 0.9, (1241, 376), (640, 192))
    np.testing.assert_allclose(np.sort(kp_a[0], axis=0), np.sort(pix_small[0], axis=0), atol=1e-3)


def test_settings_reject_unknown_modes_and_bad_numbers():
    with pytest.raises(ValueError, match="mode 'posenet'"):
        odometry.OdometrySettings(mode="posenet")
    with pytest.raises(ValueError, match="f2f_init"):
        odometry.OdometrySettings(f2f_init="zero")
    with pytest.raises(ValueError, match="batch_size"):
        odometry.OdometrySettings(batch_size=0)
    with pytest.raises(ValueError, match="f2f_max_steps"):
        odometry.OdometrySettings(f2f_max_steps=0)
    with pytest.raises(ValueError, match="robust mode.*'ransac'"):
        odometry.OdometrySettings(f2f_robust="ransac")


class _IndexOracle:
    """A pose function that reads the frame index painted in the image and returns the
    ground-truth motion of that pair: tests batching, pair order and chaining exactly."""

    def __init__(self, T_w):
        self.vectors = np.asarray(se3.to_pose_vector(se3.relative_consecutive(T_w)), np.float32)
        self.calls = 0

    def __call__(self, images_a, images_b):
        self.calls += 1
        ia = np.rint(images_a[:, 0, 0, 0] * 100).astype(int)
        ib = np.rint(images_b[:, 0, 0, 0] * 100).astype(int)
        assert np.all(ib == ia + 1)
        return self.vectors[ia]


def _painted_frames(num, reads):
    def frame(i):
        reads.append(i)
        return np.full((4, 6, 3), i / 100.0, np.float32)
    return frame


def _trajectory(rng, num):
    T_rel = _random_motions(rng, num - 1, rot_scale=0.02, trans_scale=0.5)
    return odometry.chain(T_rel)


def test_pose_net_mode_chains_batched_predictions_in_order():
    rng = np.random.default_rng(4)
    T_w = _trajectory(rng, 12)
    oracle, reads = _IndexOracle(T_w), []
    res = odometry.run_odometry("07", 12, _painted_frames(12, reads), oracle,
                                odometry.OdometrySettings(mode="pose_net", batch_size=4))
    assert oracle.calls == 3  # 11 pairs in batches of 4, the last one padded
    assert sorted(reads) == list(range(12))  # every frame read once
    np.testing.assert_allclose(res.T_w_cam, T_w, atol=2e-5)
    assert res.counts == {"rotation_source": {"pose_net": 11}, "translation_source": {"pose_net": 11}}
    assert res.diagnostics.f2f_steps.tolist() == [-1] * 11


def test_run_odometry_refuses_missing_inputs_before_work():
    oracle = _IndexOracle(_trajectory(np.random.default_rng(5), 3))
    reads = []
    with pytest.raises(ValueError, match="at least 2"):
        odometry.run_odometry("x", 1, _painted_frames(1, reads), oracle, odometry.OdometrySettings(mode="pose_net"))
    with pytest.raises(ValueError, match="needs matches"):
        odometry.run_odometry("x", 3, _painted_frames(3, reads), oracle, odometry.OdometrySettings(mode="raumvo"))
    with pytest.raises(ValueError, match="depth network"):
        odometry.run_odometry("x", 3, _painted_frames(3, reads), oracle, odometry.OdometrySettings(mode="pnp"),
                              K=np.eye(3), pair_matches=lambda i: Matches.empty())
    assert reads == []
    with pytest.raises(FloatingPointError, match="non-finite"):
        odometry.run_odometry("x", 3, _painted_frames(3, reads), lambda a, b: np.full((a.shape[0], 6), np.nan),
                              odometry.OdometrySettings(mode="pose_net"))


class _RecordingSolver:
    """Test double for the F2F solve: records its starts and answers a fixed rotation per
    pair, failing where told; checks the mode logic (starts, fallbacks, counting)."""

    def __init__(self, rotations, fail):
        self.rotations, self.fail, self.inits, self.pair = rotations, set(fail), [], 0

    def __call__(self, kp_a, kp_b, weights, K, R_init):
        b = kp_a.shape[0]
        idx = np.rint(kp_a[:, 0, 0]).astype(int)  # the test paints the pair index into keypoint 0
        self.inits.extend(np.asarray(R_init)[i] for i in range(b))
        success = np.array([i not in self.fail for i in idx])
        return {"rotation": self.rotations[np.clip(idx, 0, len(self.rotations) - 1)],
                "translation": np.tile([0.0, 0.0, 1.0], (b, 1)), "eigenvalue_ratio": np.full(b, 0.01),
                "num_steps": np.full(b, 7), "success": success}


def _index_matches(num_matches):
    def pair_matches(i):
        kp = np.full((num_matches, 2), float(i), np.float32)
        return Matches(kp, kp.copy(), np.ones(num_matches, np.float32))
    return pair_matches


@pytest.mark.parametrize("init", ["pose_net", "identity", "constant"])
def test_raumvo_mode_starts_f2f_as_asked_and_falls_back_where_it_fails(init):
    rng = np.random.default_rng(6)
    T_w = _trajectory(rng, 7)
    oracle = _IndexOracle(T_w)
    R_f2f = _random_motions(rng, 6)[:, :3, :3]
    solver = _RecordingSolver(R_f2f, fail={2})
    settings = odometry.OdometrySettings(mode="raumvo", f2f_init=init, batch_size=4, max_matches=16, min_matches=8)
    res = odometry.run_odometry("s", 7, _painted_frames(7, []), oracle, settings, K=np.eye(3),
                                pair_matches=_index_matches(10),
                                estimators={"f2f": odometry.F2F.from_settings(settings, solve=solver)})
    T_pn = np.asarray(se3.from_pose_vector(oracle.vectors.astype(np.float64)))
    assert list(res.diagnostics.rotation_source) == ["f2f", "f2f", "pose_net", "f2f", "f2f", "f2f"]
    assert res.counts["rotation_source"] == {"f2f": 5, "pose_net": 1}
    assert res.summary()["f2f_failed"] == 1 and res.summary()["f2f_rotation_used"] == 5
    for p in range(6):
        R_expect = T_pn[p, :3, :3] if p == 2 else R_f2f[p]
        np.testing.assert_allclose(res.T_rel[p, :3, :3], R_expect, atol=1e-6)
        np.testing.assert_allclose(res.T_rel[p, :3, 3], T_pn[p, :3, 3], atol=1e-6)  # translation: pose net
    inits = np.stack(solver.inits)[:6]
    if init == "pose_net":
        np.testing.assert_allclose(inits, T_pn[:, :3, :3], atol=1e-6)
    elif init == "identity":
        np.testing.assert_array_equal(inits, np.broadcast_to(np.eye(3), (6, 3, 3)))
    else:  # constant motion: the previous pair's F2F rotation; identity first and after a failure
        np.testing.assert_array_equal(inits[0], np.eye(3))
        np.testing.assert_array_equal(inits[3], np.eye(3))  # pair 2 failed
        for p in (1, 2, 4, 5):
            np.testing.assert_allclose(inits[p], R_f2f[p - 1], atol=1e-6)
    np.testing.assert_array_equal(res.diagnostics.matches_used, 10)


def test_pairs_with_too_few_matches_use_the_pose_network():
    rng = np.random.default_rng(7)
    T_w = _trajectory(rng, 4)
    solver = _RecordingSolver(_random_motions(rng, 3)[:, :3, :3], fail=())
    settings = odometry.OdometrySettings(mode="raumvo", batch_size=2, max_matches=8, min_matches=8)
    res = odometry.run_odometry("s", 4, _painted_frames(4, []), _IndexOracle(T_w), settings, K=np.eye(3),
                                pair_matches=_index_matches(5),
                                estimators={"f2f": odometry.F2F.from_settings(settings, solve=solver)})
    assert list(res.diagnostics.rotation_source) == ["pose_net"] * 3
    assert not res.diagnostics.f2f_success.any()


def test_atomic_write_leaves_old_file_when_interrupted(tmp_path, monkeypatch):
    path = tmp_path / "09.diagnostics.csv"
    atomic_write_text(path, "old\n")

    def crash(src, dst):
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", crash)
    with pytest.raises(KeyboardInterrupt):
        atomic_write_text(path, "new\n")
    assert path.read_text() == "old\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["09.diagnostics.csv"]


def test_diagnostics_round_trip_through_csv(tmp_path):
    d = odometry.PairDiagnostics.empty(3)
    d.matches_used[:] = [12, 0, 40]
    d.f2f_success[:] = [True, False, True]
    d.eigenvalue_ratio[:] = [0.01, np.nan, 0.2]
    d.f2f_steps[:] = [5, -1, 9]
    d.rotation_source[:] = ["f2f", "pose_net", "f2f"]
    path = tmp_path / "x.csv"
    atomic_write_text(path, d.to_csv())
    back = odometry.load_diagnostics(path)
    np.testing.assert_array_equal(back.matches_used, d.matches_used)
    np.testing.assert_array_equal(back.f2f_success, d.f2f_success)
    np.testing.assert_allclose(back.eigenvalue_ratio, d.eigenvalue_ratio)
    assert list(back.rotation_source) == list(d.rotation_source)


def test_save_result_writes_kitti_tum_and_diagnostics_that_read_back(tmp_path):
    from raumvo_jax.eval import read_kitti_poses, read_tum_poses

    rng = np.random.default_rng(8)
    T_w = _trajectory(rng, 6)
    res = odometry.run_odometry("09", 6, _painted_frames(6, []), _IndexOracle(T_w),
                                odometry.OdometrySettings(mode="pose_net", batch_size=2))
    stamps = np.arange(6) * 0.1 + 3.0
    paths = odometry.save_result(tmp_path / "out", res, timestamps=stamps)
    assert sorted(p.name for p in (tmp_path / "out").iterdir()) == [
        "09.diagnostics.csv", "09.summary.json", "09.tum", "09.txt"]
    np.testing.assert_allclose(read_kitti_poses(paths["kitti"]), res.T_w_cam, atol=1e-15)
    tum = read_tum_poses(paths["tum"])
    np.testing.assert_allclose(tum.timestamps, stamps)
    np.testing.assert_allclose(tum.poses, res.T_w_cam, atol=1e-12)
    diag = odometry.load_diagnostics(paths["diagnostics"])
    assert list(diag.rotation_source) == ["pose_net"] * 5
    with pytest.raises(ValueError, match="timestamps"):
        odometry.save_result(tmp_path / "out", res, timestamps=stamps[:3])


@pytest.mark.slow
def test_raumvo_mode_with_the_real_f2f_recovers_rotations_and_falls_back_without_matches():
    from raumvo_jax.f2f import synthetic

    rng = np.random.default_rng(9)
    scenes = synthetic.make_two_view_scenes(5, 120, rng=rng, width=640, height=192, focal=360.0, motion="car",
                                            max_angle_deg=3.0, noise_px=0.3)
    T_true = se3.from_rotation_translation(scenes.R_a_b, scenes.t_a_b)
    T_w = odometry.chain(T_true)
    oracle = _IndexOracle(T_w)
    # the "network" is 2 degrees off in rotation: F2F must correct it
    R_net = synthetic.perturb_rotation(scenes.R_a_b, 2.0, rng)
    oracle.vectors[:, 3:] = np.asarray(so3.log(R_net), np.float32)

    def pair_matches(i):
        if i == 3:
            return Matches.empty()
        return Matches(scenes.keypoints_a[i].astype(np.float32), scenes.keypoints_b[i].astype(np.float32),
                       np.ones(120, np.float32))

    settings = odometry.OdometrySettings(mode="raumvo", batch_size=4, max_matches=128)
    res = odometry.run_odometry("s", 6, _painted_frames(6, []), oracle, settings, K=scenes.K[0],
                                pair_matches=pair_matches)
    assert list(res.diagnostics.rotation_source) == ["f2f", "f2f", "f2f", "pose_net", "f2f"]
    err = synthetic.rotation_error_deg(res.T_rel[:, :3, :3], scenes.R_a_b)
    assert np.all(err[[0, 1, 2, 4]] < 0.2), err        # F2F: a fraction of a degree (0.3 px noise)
    np.testing.assert_allclose(err[3], 2.0, atol=1e-3)  # no matches: the network's rotation, as it was
    assert res.diagnostics.matches_used.tolist() == [120, 120, 120, 0, 120]
    assert np.all(res.diagnostics.f2f_steps[[0, 1, 2, 4]] > 0)


def _painted_depth(images):
    # depth map = the painted frame index (so a test can tell which frame's depth arrived)
    return np.rint(images[..., :1] * 100).astype(np.float32)


@pytest.mark.parametrize("mode", ["pnp", "f2f_pnp", "scale_aligned"])
def test_depth_modes_combine_the_estimates_as_the_paper_and_fall_back(mode):
    rng = np.random.default_rng(10)
    T_w = _trajectory(rng, 6)
    T_true = se3.relative_consecutive(T_w)
    oracle = _IndexOracle(T_w)
    oracle.vectors[:, :3] *= 0.5  # the network's translation is off by a factor 2
    oracle.vectors[:, 3:] += 0.01  # and its rotation a little
    T_pn = np.asarray(se3.from_pose_vector(oracle.vectors.astype(np.float64)))
    R_f2f = T_true[:, :3, :3]
    seen_depth = []

    def pnp(a, b, depth_a, K):
        p = int(np.rint(a[0, 0]))
        seen_depth.append((p, float(depth_a[0, 0])))
        return (None, 3) if p == 2 else (T_true[p], 40)

    def scale(a, b, depth_a, K, R, t_dir):
        p = int(np.rint(a[0, 0]))
        seen_depth.append((p, float(depth_a[0, 0])))
        if p == 2:
            return None
        scale_ = float(np.linalg.norm(T_true[p, :3, 3]))
        return scale_ * t_dir, scale_

    def essential(a, b, K):
        p = int(np.rint(a[0, 0]))
        t = T_true[p, :3, 3]
        return T_true[p, :3, :3], t / np.linalg.norm(t)

    class _Solver(_RecordingSolver):
        def __call__(self, *args):
            out = super().__call__(*args)
            idx = np.clip(np.rint(args[0][:, 0, 0]).astype(int), 0, 4)
            t = T_true[idx, :3, 3]
            out["translation"] = t / np.linalg.norm(t, axis=-1, keepdims=True)
            return out

    solver = _Solver(R_f2f, fail={1})
    settings = odometry.OdometrySettings(mode=mode, batch_size=2, max_matches=16, min_matches=8)
    res = odometry.run_odometry("s", 6, _painted_frames(6, []), oracle, settings, K=np.eye(3),
                                pair_matches=_index_matches(10), predict_depth=_painted_depth,
                                estimators={"f2f": odometry.F2F.from_settings(settings, solve=solver),
                                            "pnp": odometry.PnP(solve=pnp),
                                            "scale": odometry.ScaleAlignment(align=scale, essential=essential)})
    d = res.diagnostics
    # the depth handed to PnP / the alignment is the one of frame a of the pair
    assert all(p == depth for p, depth in seen_depth)
    # scale alignment needs F2F's translation direction: not tried where F2F failed (pair 1)
    assert sorted(p for p, _ in seen_depth) == ([0, 2, 3, 4] if mode == "scale_aligned" else list(range(5)))
    for p in range(5):
        R, t = res.T_rel[p, :3, :3], res.T_rel[p, :3, 3]
        if mode == "pnp":
            src = "pose_net" if p == 2 else "pnp"
            assert d.rotation_source[p] == src and d.translation_source[p] == src
            np.testing.assert_allclose(res.T_rel[p], T_pn[p] if p == 2 else T_true[p], atol=1e-6)
            assert d.pnp_inliers[p] == (3 if p == 2 else 40)
        else:
            assert d.rotation_source[p] == ("pose_net" if p == 1 else "f2f")
            np.testing.assert_allclose(R, T_pn[p, :3, :3] if p == 1 else R_f2f[p], atol=1e-6)
            if mode == "f2f_pnp":
                assert d.translation_source[p] == ("pose_net" if p == 2 else "pnp")
                np.testing.assert_allclose(t, T_pn[p, :3, 3] if p == 2 else T_true[p, :3, 3], atol=1e-6)
            else:  # scale_aligned: F2F's direction, the alignment's scale; pair 1 (F2F failed) and 2 fall back
                ok = p not in (1, 2)
                assert d.translation_source[p] == ("f2f" if ok else "pose_net")
                np.testing.assert_allclose(t, T_true[p, :3, 3] if ok else T_pn[p, :3, 3], atol=1e-6)
                assert np.isfinite(d.scale[p]) == ok


@pytest.mark.parametrize("mode, scale_source", [("pnp", "f2f"), ("f2f_pnp", "f2f"), ("scale_aligned", "f2f"),
                                                ("scale_aligned", "essential")])
def test_depth_modes_with_the_real_baselines_recover_metric_motion(mode, scale_source):
    # A bumpy scene whose depth the "depth network" knows exactly (keypoints on integer pixels,
    # so bilinear sampling is exact): PnP and the scale alignment must return the true metric
    # translation of each pair.
    rng = np.random.default_rng(11)
    W, H, f, Z = 160, 96, 120.0, 12.0
    K = np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1.0]])
    yaw = rng.uniform(-0.03, 0.03, 4)
    T_true = se3.from_rotation_translation(so3.exp(np.stack([np.zeros(4), yaw, np.zeros(4)], -1)),
                                           np.stack([rng.normal(0, 0.02, 4), rng.normal(0, 0.02, 4),
                                                     np.full(4, 1.0)], -1))
    T_w = odometry.chain(T_true)
    oracle = _IndexOracle(T_w)
    oracle.vectors[:, :3] *= 0.5  # a network with the wrong scale: the baselines must fix it
    kp_a = np.stack(np.meshgrid(np.arange(10, W - 10, 12), np.arange(10, H - 10, 9)), -1).reshape(-1, 2).astype(float)
    vv, uu = np.mgrid[0:H, 0:W]
    depth_map = (Z + 4 * np.sin(uu / 7.0) + 3 * np.cos(vv / 5.0)).astype(np.float32)

    def pair_matches(p):
        z = depth_map[kp_a[:, 1].astype(int), kp_a[:, 0].astype(int)].astype(np.float64)
        X_a = np.concatenate([(kp_a - K[:2, 2]) / f, np.ones((len(kp_a), 1))], 1) * z[:, None]
        X_b = (X_a - T_true[p, :3, 3]) @ T_true[p, :3, :3]
        kp_b = X_b[:, :2] / X_b[:, 2:] * f + K[:2, 2]
        return Matches(kp_a.astype(np.float32), kp_b.astype(np.float32), np.ones(len(kp_a), np.float32))

    depth = lambda images: np.broadcast_to(depth_map[None, ..., None], images.shape[:3] + (1,))  # noqa: E731
    settings = odometry.OdometrySettings(mode=mode, scale_source=scale_source, batch_size=2, max_matches=128)
    frames = lambda i: np.full((H, W, 3), i / 100.0, np.float32)  # noqa: E731
    res = odometry.run_odometry("s", 5, frames, oracle, settings, K=K, pair_matches=pair_matches,
                                predict_depth=depth)
    src = res.diagnostics.translation_source
    expected = {"pnp": "pnp", "f2f_pnp": "pnp", "scale_aligned": scale_source}[mode]
    assert list(src) == [expected] * 4, list(src)
    np.testing.assert_allclose(res.T_rel[:, :3, 3], T_true[:, :3, 3], atol=0.02)
    if mode != "pnp":
        assert list(res.diagnostics.rotation_source) == ["f2f"] * 4
    np.testing.assert_allclose(np.asarray(so3.angle(np.swapaxes(res.T_rel[:, :3, :3], -1, -2) @ T_true[:, :3, :3])),
                               0, atol=2e-3)


@pytest.mark.slow
def test_robust_f2f_setting_reaches_the_solve_and_resists_outliers():
    """30 % of the matches are outliers: the plain solve (the paper's) is pulled off, the consensus is not."""
    from raumvo_jax.f2f import synthetic

    rng = np.random.default_rng(12)
    scenes = synthetic.make_two_view_scenes(4, 150, rng=rng, width=640, height=192, focal=360.0, motion="car",
                                            max_angle_deg=3.0, noise_px=0.3, outlier_fraction=0.3)
    T_w = odometry.chain(se3.from_rotation_translation(scenes.R_a_b, scenes.t_a_b))
    oracle = _IndexOracle(T_w)

    def pair_matches(i):
        return Matches(scenes.keypoints_a[i].astype(np.float32), scenes.keypoints_b[i].astype(np.float32),
                       np.ones(150, np.float32))

    errors = {}
    for robust in (None, "consensus"):
        settings = odometry.OdometrySettings(mode="raumvo", f2f_init="identity", batch_size=4, max_matches=160,
                                             f2f_robust=robust)
        res = odometry.run_odometry("s", 5, _painted_frames(5, []), oracle, settings, K=scenes.K[0],
                                    pair_matches=pair_matches)
        assert list(res.diagnostics.rotation_source) == ["f2f"] * 4
        errors[robust] = synthetic.rotation_error_deg(res.T_rel[:, :3, :3], scenes.R_a_b)
    assert np.all(errors["consensus"] < 0.2), errors
    assert np.median(errors[None]) > 3 * np.median(errors["consensus"]), errors


def test_every_mode_is_a_pair_of_registered_sources_with_the_inputs_the_paper_names():
    assert set(odometry.MODES) == set(odometry.MODE_SOURCES)
    for mode, sources in odometry.MODE_SOURCES.items():
        settings = odometry.OdometrySettings(mode=mode)
        built = odometry.estimators_for(settings)
        assert set(built) == {s for s in sources if s != "pose_net"}
        for source, estimator in built.items():
            assert callable(estimator) and estimator.needs == odometry.SOURCE_NEEDS[source]
    # the paper's modes: all but Simple-Mono-VO use matches; PnP and the scale alignment need depth
    assert odometry.MODES_NEEDING_MATCHES == {"raumvo", "pnp", "f2f_pnp", "scale_aligned"}
    assert odometry.MODES_NEEDING_DEPTH == {"pnp", "f2f_pnp", "scale_aligned"}
    assert odometry.MODES_USING_F2F == {"raumvo", "f2f_pnp", "scale_aligned"}
    essential = odometry.OdometrySettings(mode="scale_aligned", scale_source="essential")
    assert odometry.ScaleAlignment.from_settings(essential).name == "essential"


def test_unknown_estimator_source_is_refused_before_work():
    reads = []
    with pytest.raises(ValueError, match="unknown estimator source.*'ff2'"):
        oracle = _IndexOracle(_trajectory(np.random.default_rng(13), 3))
        odometry.run_odometry("x", 3, _painted_frames(3, reads), oracle,
                              odometry.OdometrySettings(mode="raumvo"), K=np.eye(3),
                              pair_matches=lambda i: Matches.empty(), estimators={"ff2": object()})
    assert reads == []
