"""Synthetic world: trajectory properties, exact depth (view synthesis), KITTI-layout writer."""

import json
import os

import numpy as np
import pytest

from raumvo_jax.data import open_kitti_sequence, synthesize
from raumvo_jax.data import synthetic as syn
from raumvo_jax.data.textures import build_atlas
from raumvo_jax.geometry import se3, so3
from raumvo_jax.warping import view_synthesis_error


@pytest.fixture(scope="module")
def atlas():
    return build_atlas(0)


@pytest.fixture(scope="module")
def drive():
    return syn.make_trajectory(3, 300, "loop")


def test_intrinsics_scale_kitti():
    K = syn.kitti_like_intrinsics((1241, 376))
    np.testing.assert_allclose(K, syn.KITTI_K)
    K = syn.kitti_like_intrinsics((640, 192))
    np.testing.assert_allclose(K[0, 0], 718.856 * 640 / 1241)
    np.testing.assert_allclose(K[0, 2], (607.1928 + 0.5) * 640 / 1241 - 0.5)


@pytest.mark.parametrize("kind", ["loop", "noloop"])
def test_trajectory_limits(kind):
    traj, _ = syn.make_trajectory(11, 900, kind)
    T = traj.T_world_cam
    rel = se3.relative_consecutive(T)
    step = np.linalg.norm(rel[:, :3, 3], axis=1)
    assert np.all(traj.speed >= 0) and traj.speed.max() <= syn.MAX_SPEED + 1e-9
    # distance per frame equals the mean of the speeds at its ends (trapezoid integration)
    np.testing.assert_allclose(step, 0.5 * (traj.speed[1:] + traj.speed[:-1]) / syn.FRAME_RATE, atol=0.02)
    accel = np.diff(traj.speed) * syn.FRAME_RATE
    assert accel.max() <= syn.ACCEL_MAX + 1e-6 and accel.min() >= -syn.BRAKE_MAX - 1e-6
    angle = np.rad2deg(np.linalg.norm(so3.log(rel[:, :3, :3]), axis=1))
    assert angle.max() < 3.2
    assert np.deg2rad(angle).sum() > np.pi / 2  # it turns at least once
    # camera height above the road and small pitch / roll: the optical axis stays level
    np.testing.assert_allclose(T[:, 2, 3], syn.CAMERA_HEIGHT, atol=0.02)
    assert np.abs(np.rad2deg(np.arcsin(T[:, 2, 2]))).max() < 1.5
    # KITTI poses: in the first camera's frame, the first is the identity
    np.testing.assert_allclose(traj.kitti_poses[0], np.eye(4), atol=1e-12)
    xy = traj.positions_2d
    if kind == "loop":
        # it comes back to where it started
        later = np.linalg.norm(xy[50:] - xy[0], axis=1)
        assert later.min() < 2.0
    else:
        # a staircase north / east never comes back
        far = np.linalg.norm(xy[:, None] - xy[None], axis=2)
        gap = np.abs(np.arange(len(xy))[:, None] - np.arange(len(xy))[None])
        assert far[gap > 100].min() > 20.0


def test_trajectory_deterministic():
    a, _ = syn.make_trajectory(5, 50, "noloop")
    b, _ = syn.make_trajectory(5, 50, "noloop")
    c, _ = syn.make_trajectory(6, 50, "noloop")
    np.testing.assert_array_equal(a.T_world_cam, b.T_world_cam)
    assert not np.allclose(a.T_world_cam, c.T_world_cam)


def test_depth_backprojects_onto_scene_surfaces(atlas, drive):
    """Every pixel's depth puts its 3D point on a box or the road; road depth in closed form."""
    traj, city = drive
    W, H = 96, 32
    K = syn.kitti_like_intrinsics((W, H))
    r = syn.Renderer(city, atlas, K, (W, H))
    T = traj.T_world_cam[10]
    image, depth = r.render(T)
    assert image.dtype == np.float32 and depth.dtype == np.float32
    assert image.shape == (H, W, 3) and depth.shape == (H, W)
    assert image.min() >= 0 and image.max() <= 1
    # every pixel's 3D point (back-projected with the depth) lies on a box face or the road
    u, v = np.meshgrid(np.arange(W), np.arange(H))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u, float)], -1)
    P = (rays * depth[..., None].astype(np.float64)) @ T[:3, :3].T + T[:3, 3]
    hit = depth > 0
    boxes = city.boxes
    tol = 2e-3 * depth[..., None] + 1e-3
    inside = np.all((P[..., None, :] >= boxes[:, :3] - tol[..., None]) &
                    (P[..., None, :] <= boxes[:, 3:] + tol[..., None]), axis=-1).any(-1)
    on_road = np.abs(P[..., 2]) < tol[..., 0]
    assert np.all((inside | on_road)[hit])
    # road pixels: the ray (float64) meets the plane z = 0 at depth -o_z / (R_world_cam ray)_z
    road = hit & (np.abs(P[..., 2]) < 1e-3)
    assert road.mean() > 0.2
    ref = -T[2, 3] / (rays @ T[2, :3])
    np.testing.assert_allclose(depth[road], ref[road], rtol=1e-5)
    # sky: a ray above the horizon far from buildings has no depth; the lower image rows see the road
    assert np.all(depth[-1] > 0)


def test_batched_small_faces_equal_face_by_face(atlas, drive):
    """The vectorised pass over small faces gives the z-buffer of drawing each face alone."""
    traj, city = drive
    size = (70, 23)  # not a multiple of the culling tile
    a = syn.Renderer(city, atlas, syn.kitti_like_intrinsics(size), size)
    b = syn.Renderer(city, atlas, syn.kitti_like_intrinsics(size), size)
    b._SMALL = 0  # every face through the one-by-one loop
    for i in (5, 150):
        ia, da = a.render(traj.T_world_cam[i])
        ib, db = b.render(traj.T_world_cam[i])
        np.testing.assert_array_equal(da, db)
        np.testing.assert_allclose(ia, ib, atol=1e-6)


def test_view_synthesis_reproduces_frame(atlas, drive):
    """Warp frame t+1 into t with GT depth and pose: mean abs error < 0.02 on visible pixels."""
    traj, city = drive
    W, H = 160, 48
    K = syn.kitti_like_intrinsics((W, H))
    r = syn.Renderer(city, atlas, K, (W, H))
    errors = []
    for t in (20, 120):
        It, Dt = r.render(traj.T_world_cam[t])
        Is, Ds = r.render(traj.T_world_cam[t + 1])
        assert traj.speed[t] > 2.0
        T_s_t = se3.relative(traj.T_world_cam[t + 1], traj.T_world_cam[t])
        error, _, visible = view_synthesis_error(It, Dt, Is, Ds, T_s_t, K)  # visible: not occluded in t+1
        assert visible.mean() > 0.5
        err = error[visible].mean()
        errors.append(err)
        # a wrong pose must fail: shift by 0.3 m sideways
        T_bad = T_s_t.copy()
        T_bad[0, 3] += 0.3
        error_bad, valid_bad, _ = view_synthesis_error(It, Dt, Is, Ds, T_bad, K)
        bad = error_bad[visible & valid_bad].mean()
        assert bad > 2 * err
    assert max(errors) < 0.02, errors


def test_writer_layout_and_readback(tmp_path, monkeypatch):
    root = str(tmp_path / "synth")
    manifest = synthesize(root, sequences=[0, 9], num_frames=4, size=(48, 16), seed=1, progress=False)
    assert manifest["train"] == ["00"] and manifest["test"] == ["09"]
    with open(os.path.join(root, "synth.json")) as f:
        assert json.load(f)["size"] == [48, 16]
    seq = open_kitti_sequence(root, "00")
    assert seq.num_frames == 4 and seq.image_size == (48, 16)
    np.testing.assert_allclose(seq.K, syn.kitti_like_intrinsics((48, 16)), rtol=1e-10)
    img = seq.image(1)
    assert img.shape == (16, 48, 3) and img.dtype == np.uint8
    d = seq.depth(1)
    assert d.shape == (16, 48) and d.dtype == np.float32
    np.testing.assert_allclose(seq.times, np.arange(4) / 10.0)
    # the poses written are the generator's, re-based on the first frame
    traj, _ = syn.make_trajectory(int(np.random.SeedSequence([1, 0]).generate_state(1)[0]), 4, "loop")
    np.testing.assert_allclose(seq.poses, traj.kitti_poses, atol=1e-10)
    for i in range(3):
        np.testing.assert_allclose(seq.relative_pose(i, i + 1),
                                   se3.relative(traj.T_world_cam[i], traj.T_world_cam[i + 1]), atol=1e-10)
    # a non-empty folder is refused unless overwriting
    with pytest.raises(ValueError, match="not empty"):
        synthesize(root, sequences=1, num_frames=3, size=(48, 16), progress=False)


def test_crashed_run_leaves_no_complete_sequence(tmp_path, monkeypatch):
    root = str(tmp_path / "crash")
    calls = {"n": 0}
    real = syn.Renderer.render

    def flaky(self, T):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("simulated crash")
        return real(self, T)

    monkeypatch.setattr(syn.Renderer, "render", flaky)
    with pytest.raises(RuntimeError):
        synthesize(root, sequences=1, num_frames=5, size=(32, 16), progress=False)
    assert not os.path.exists(os.path.join(root, "sequences", "00"))
    assert not os.path.exists(os.path.join(root, "poses", "00.txt"))
    with pytest.raises(FileNotFoundError):
        open_kitti_sequence(root, "00")
    monkeypatch.setattr(syn.Renderer, "render", real)
    synthesize(root, sequences=1, num_frames=3, size=(32, 16), progress=False, overwrite=True)
    assert open_kitti_sequence(root, "00").num_frames == 3
    assert not [e for e in os.listdir(os.path.join(root, "sequences")) if e.startswith(".")]


def test_cli_synth(tmp_path, capsys):
    from raumvo_jax.cli import main

    out = str(tmp_path / "cli")
    assert main(["synth", "--out", out, "--sequences", "1", "--frames", "3", "--size", "32x16", "--quiet"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["frames"] == 3
    assert main(["synth", "--out", out, "--sequences", "1", "--frames", "3", "--size", "32x16", "--quiet"]) == 2
    err = capsys.readouterr().err.strip()
    assert "not empty" in err and len(err.splitlines()) == 1
    assert main(["synth", "--out", str(tmp_path / "x"), "--frames", "2", "--quiet"]) == 2
    assert "--frames must be >= 3" in capsys.readouterr().err
