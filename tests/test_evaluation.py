"""``raumvo_jax.evaluation``: one evaluation of a model on sequences, checked against its parts.

The reference of every number is the stage it comes from, called directly: the trajectory is
``odometry.run_sequence``'s, the KITTI metrics ``eval.evaluate``'s, the depth errors
``sequence_depth_scores``' (itself checked against ``eval.depth_errors`` in
tests/test_train_loop.py). A tiny synthetic world (64x32, 8 frames, exact depth), SIFT match
caches, and an untrained smoke model (the numbers say nothing; the bookkeeping is what is tested).
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
import sys

import numpy as np
import pytest

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

from _jax_cache import cache_dir, compilation_cache  # noqa: E402

import raumvo_jax  # noqa: E402
from raumvo_jax import evaluation, odometry  # noqa: E402
from raumvo_jax.evaluation import EvaluationSettings  # noqa: E402
from raumvo_jax.features import cache_folder, default_cache_path  # noqa: E402

# the tiny world's 8 frames hold no 100 m segment: t_err and r_err are None, as the notice says
pytestmark = pytest.mark.filterwarnings("ignore::raumvo_jax.eval.trajectory_io.EvaluationNotice")


def test_the_cache_rule_is_root_matches_nn_npz_or_the_named_folder(tmp_path):
    assert cache_folder(tmp_path) == tmp_path / "matches"
    assert default_cache_path(tmp_path, "07") == tmp_path / "matches" / "07.npz"
    assert default_cache_path(tmp_path, "07", tmp_path / "elsewhere") == tmp_path / "elsewhere" / "07.npz"
    assert default_cache_path(None, "07", "caches") == pathlib.Path("caches") / "07.npz"


def test_settings_are_checked_when_made():
    for kwargs, message in (({"align": "9dof"}, "'align' must be one of"), ({"max_frames": 1}, "'max_frames'"),
                            ({"depth_frames": 0}, "'depth_frames'"), ({"missing_matches": "skip"}, "'missing_matches'"),
                            ({"odometry": {"mode": "raumvo"}}, "'odometry' must be an OdometrySettings")):
        with pytest.raises(ValueError, match=message):
            EvaluationSettings(**kwargs)
    assert raumvo_jax.evaluate_checkpoint is evaluation.evaluate_checkpoint
    assert raumvo_jax.Report is evaluation.Report and raumvo_jax.EvaluationSettings is EvaluationSettings
    with pytest.raises(AttributeError):
        raumvo_jax.no_such_name  # noqa: B018


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from raumvo_jax.data import synthesize
    from raumvo_jax.features import match_world

    root = tmp_path_factory.mktemp("world")
    synthesize(os.fspath(root), sequences=[0, 1], num_frames=8, size=(64, 32), seed=5, progress=False)
    match_world(root, ["00"], (64, 32), "sift", progress=False)  # 01 has no cache
    return root


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    import jax

    from raumvo_jax import configs
    from raumvo_jax.train import model_from_state
    from raumvo_jax.train.state import create_train_state

    config = configs.load("smoke", ["data.image_size=[64, 32]"])
    with compilation_cache(cache_dir(tmp_path_factory)):
        state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
        yield model_from_state(config, state.params, state.batch_stats)


@pytest.fixture(scope="module")
def report(world, model):
    sequences = evaluation.open_sequences(world, ["00", "01"])
    settings = EvaluationSettings(odometry=odometry.OdometrySettings(mode="raumvo", max_matches=64, batch_size=4),
                                  network_metrics=True, missing_matches="pose_net")
    return evaluation.evaluate_checkpoint(model, sequences, settings, matches=cache_folder(world))


@pytest.mark.slow
def test_the_report_is_odometry_metrics_and_depth_of_each_sequence(world, model, report):
    from raumvo_jax.eval import evaluate, evaluate_sequence
    from raumvo_jax.features import load_match_cache
    from raumvo_jax.geometry import se3

    assert list(report.sequences) == ["00", "01"]
    seq = evaluation.open_sequences(world, ["00"])[0]
    cache = load_match_cache(default_cache_path(world, "00"))
    settings = report.settings.odometry
    expected = odometry.run_sequence(seq, model, settings, match_cache=cache, progress=False)
    got = report.sequences["00"]
    assert np.array_equal(got.T_w_cam, expected.T_w_cam) and got.T_w_cam.shape == (8, 4, 4)
    assert got.result.settings.mode == "raumvo"
    # 01 has no match cache: with missing_matches="pose_net" it ran the pose network alone
    assert report.sequences["01"].result.settings.mode == "pose_net"
    assert set(report.sequences["01"].result.diagnostics.rotation_source) == {"pose_net"}
    # the KITTI metrics are eval.evaluate's, the network's own those of its chained motions
    gt = {s.name: s.poses for s in evaluation.open_sequences(world, ["00", "01"])}
    assert report.kitti() == evaluate(gt, report.trajectories, align="7dof")
    chained = odometry.chain(se3.from_pose_vector(expected.pose_vectors))
    assert got.network == evaluate_sequence(seq.poses, chained, align="7dof")
    # F2F's share counts every pair of both sequences (01's pairs are the pose network's)
    sources = np.concatenate([s.result.diagnostics.rotation_source for s in report.sequences.values()])
    assert report.f2f_success == pytest.approx(np.mean(sources == "f2f")) and len(sources) == 14
    # depth: the one depth path, all frames, both scalings
    assert got.depth == evaluation.sequence_depth_scores(model, seq, batch_size=4)
    assert got.depth["median"]["num_images"] == 8
    assert report.depth_means() == evaluation.mean_depth_scores(report.depth)


@pytest.mark.slow
def test_first_frames_and_kept_frames_give_the_same_report(world, model, report):
    from raumvo_jax.data import resize_image

    sequences = evaluation.open_sequences(world, ["00", "01"])
    settings = dataclasses.replace(report.settings, max_frames=5, depth_frames=3)
    short = evaluation.evaluate_checkpoint(model, sequences, settings, matches=cache_folder(world))
    kept = {s.name: np.stack([resize_image(s.image(i), (64, 32)) for i in range(5)]) for s in sequences}
    again = evaluation.evaluate_checkpoint(model, sequences, settings, matches=cache_folder(world), frames=kept)
    for name in ("00", "01"):
        a, b = short.sequences[name], again.sequences[name]
        assert a.T_w_cam.shape == (5, 4, 4) and np.array_equal(a.T_w_cam, b.T_w_cam)
        assert a.metrics == b.metrics and a.metrics["frames"] == 5 and a.depth == b.depth
        assert a.depth["median"]["num_images"] == 3
        # pairs are independent (eval-mode networks, per-pair solves): the first motions are the full run's
        np.testing.assert_allclose(a.result.T_rel, report.sequences[name].result.T_rel[:4], rtol=1e-5, atol=1e-6)


@pytest.mark.slow
def test_missing_matches_are_refused_or_matched_while_running(world, model, tmp_path):
    sequences = evaluation.open_sequences(world, ["01"])
    settings = EvaluationSettings(odometry=odometry.OdometrySettings(mode="raumvo", max_matches=64, batch_size=4),
                                  depth=False)
    with pytest.raises(ValueError, match="sequence '01' has no match cache.*raumvo match"):
        evaluation.evaluate_checkpoint(model, sequences, settings, matches=cache_folder(world))
    seen = []
    streamed = evaluation.evaluate_checkpoint(model, sequences, settings, matcher="sift", on_sequence=seen.append)
    assert [s.name for s in seen] == ["01"] and seen[0] is streamed.sequences["01"]
    assert streamed.sequences["01"].depth is None and streamed.sequences["01"].metrics["frames"] == 8
    paths = streamed.save(tmp_path / "out")["01"]
    times = np.loadtxt(paths["tum"])[:, 0]
    assert np.array_equal(times, sequences[0].times) and os.path.isfile(paths["diagnostics"])
    assert np.array_equal(np.loadtxt(streamed.save(tmp_path / "frames", timestamps=False)["01"]["tum"])[:, 0],
                          np.arange(8.0))


def test_load_match_caches_follows_the_rule_and_skips_missing(world):
    from raumvo_jax.features import load_match_cache

    sequences = evaluation.open_sequences(world, ["00", "01"])
    found = evaluation.load_match_caches(sequences, cache_folder(world))
    assert list(found) == ["00"] and found["00"].sequence == "00"
    cache = load_match_cache(default_cache_path(world, "00"))
    assert evaluation.load_match_caches(sequences, {"00": cache})["00"] is cache
    by_path = evaluation.load_match_caches(sequences, {"00": default_cache_path(world, "00"), "01": "nope.npz"})
    assert list(by_path) == ["00"]
    short = evaluation.first_frames(sequences[0], 3)
    assert short.num_frames == 3 and np.array_equal(short.poses, sequences[0].poses[:3])
    assert evaluation.first_frames(sequences[0], None) is sequences[0]


@pytest.mark.slow
def test_the_epoch_evaluator_scores_depth_also_where_a_sequence_has_no_poses(world, model):
    config = model.config
    posed, other = evaluation.open_sequences(world, ["00", "01"])
    unposed = dataclasses.replace(other, poses=None)
    got = evaluation.make_epoch_evaluator(config, [posed, unposed], None)(model, 1)
    assert list(got["sequences"]) == ["00"] and got["f2f_success"] is None and "network" not in got
    assert list(got["depth"]["sequences"]) == ["00", "01"]  # the evaluation sequences' order
    short = evaluation.first_frames(unposed, config.eval.max_frames)
    picked = evaluation.depth_frame_indices(short.num_frames, config.eval.depth_frames)
    expected = evaluation.sequence_depth_scores(model, short, picked, batch_size=config.eval.batch_size)
    assert got["depth"]["sequences"]["01"] == expected
