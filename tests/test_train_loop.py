"""The training loop on a tiny synthetic world: resume, checkpoints, load_model, bad input, devices.

One tiny run folder per test module (smoke config, tiny networks, 64x32 images); the compiled
steps are shared between the runs of this process (jax's cache: the step's config sections are
static arguments, raumvo_jax.train.step).
"""

import json
import os
import pathlib
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raumvo_jax import configs
from raumvo_jax.configs import apply_overrides
from raumvo_jax.evaluation import train_evaluated
from raumvo_jax.train import load_model
from raumvo_jax.train.checkpoint import restore_checkpoint
from raumvo_jax.train.loop import TrainingError, train
from raumvo_jax.train.state import create_train_state

REPO = pathlib.Path(__file__).resolve().parents[1]

# phase 2 from epoch 1 with the depth consistency; the rotation loss needs F2F (tested elsewhere)
OVERRIDES = ["train.max_epochs=2", "train.samples_per_epoch=6", "train.phase2_epoch=1", "loss.rotation=0.0",
             "eval.max_frames=6", "data.augment=True", "data.flip=True"]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    from raumvo_jax.data import synthesize

    root = tmp_path_factory.mktemp("world")
    synthesize(os.fspath(root), sequences=[0], num_frames=8, size=(64, 32), seed=3, progress=False)
    return root


@pytest.fixture(scope="module")
def config():
    return configs.load("smoke", OVERRIDES)


@pytest.fixture(scope="module")
def full_run(world, config, tmp_path_factory):
    workdir = tmp_path_factory.mktemp("full")
    summary = train_evaluated(config, world, workdir, progress=False)
    return workdir, summary


def _state(workdir, config, kind="latest"):
    template = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    return restore_checkpoint(workdir, kind, template)


@pytest.mark.slow
def test_a_run_writes_config_metrics_and_checkpoints(full_run, config):
    workdir, summary = full_run
    assert summary["epoch"] == 2 and summary["step"] == 6 and summary["phase"] == 2 and summary["num_skipped"] == 0
    assert json.loads((workdir / "config.json").read_text()) == config.to_dict()
    epochs = [json.loads(x) for x in (workdir / "metrics_epochs.jsonl").read_text().splitlines()]
    assert [e["epoch"] for e in epochs] == [0, 1] and [e["phase"] for e in epochs] == [1, 2]
    assert epochs[0].get("phase_switch") and "train_consistency" in epochs[1]
    assert [e["skipped_steps"] for e in epochs] == [0, 0]
    assert epochs[0]["eval"]["ate"] is not None
    for e in epochs:  # the world has exact depth: each evaluation scores the depth network too
        assert set(e["eval"]["depth"]) == {"median", "sequence_median", "sequences"}
        assert e["eval"]["depth"]["median"]["num_images"] == min(config.eval.max_frames, config.eval.depth_frames)
    steps = [json.loads(x) for x in (workdir / "metrics_steps.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps] == list(range(1, 7))
    for kind in ("latest", "simple_mono_vo", "raumvo"):
        assert (workdir / "checkpoints" / kind).is_dir()


@pytest.mark.slow
def test_resumed_run_ends_with_the_same_state(full_run, world, config, tmp_path):
    workdir, _ = full_run
    # stopped mid-epoch 0, then at the start of epoch 1 (after the phase switch), then to the end
    assert train_evaluated(config, world, tmp_path, progress=False, stop_after_steps=2)["step"] == 2
    assert train_evaluated(config, world, tmp_path, progress=False, stop_after_steps=1)["step"] == 3
    summary = train_evaluated(config, world, tmp_path, progress=False)
    assert summary["step"] == 6 and summary["epoch"] == 2
    full, full_meta = _state(workdir, config)
    resumed, resumed_meta = _state(tmp_path, config)
    for name in ("params", "batch_stats", "opt_state", "rng", "step", "num_skipped"):
        a = jax.tree_util.tree_leaves(getattr(full, name))
        b = jax.tree_util.tree_leaves(getattr(resumed, name))
        assert len(a) == len(b)
        for x, y in zip(a, b):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y), err_msg=name)
    for key in ("epoch", "phase", "phase_switch", "loader", "best"):
        assert full_meta[key] == resumed_meta[key], key
    assert "plateau" not in full_meta  # the learning-rate plateau is in opt_state (compared above)
    full_log = (workdir / "metrics_steps.jsonl").read_text().splitlines()
    resumed_log = (tmp_path / "metrics_steps.jsonl").read_text().splitlines()
    assert [json.loads(x)["loss"] for x in full_log] == [json.loads(x)["loss"] for x in resumed_log]


@pytest.mark.slow
def test_load_model_predicts_with_the_checkpoint(full_run, config):
    workdir, _ = full_run
    model = load_model(workdir, "raumvo")
    assert model.image_size == (64, 32) and model.config == config
    state, _ = _state(workdir, config, "raumvo")
    rs = np.random.RandomState(0)
    a, b = rs.rand(2, 2, 32, 64, 3).astype(np.float32)
    pose = np.asarray(model.predict_pose(a, b))
    from raumvo_jax.train.state import make_models

    depth_net, pose_net = make_models(config.model)
    expected = pose_net.apply({"params": state.params["pose"], "batch_stats": state.batch_stats["pose"]}, a, b,
                              train=False)
    np.testing.assert_allclose(pose, np.asarray(expected), rtol=1e-5, atol=1e-7)
    depth = np.asarray(model.predict_depth(a))
    assert depth.shape == (2, 32, 64, 1) and depth.min() >= 0.1 - 1e-6 and depth.max() <= 100.0 + 1e-3
    with pytest.raises(ValueError, match="images_a"):
        model.predict_pose(a[:, :16], b)
    with pytest.raises(ValueError, match="which"):
        load_model(workdir, "best")
    assert load_model(workdir, "simple_mono_vo").which == "simple_mono_vo"


@pytest.mark.slow
def test_bad_inputs_are_refused_before_training(full_run, world, config, tmp_path):
    workdir, _ = full_run
    other = apply_overrides(config, ["optim.learning_rate=1e-3"])
    with pytest.raises(TrainingError, match="another config.*optim.learning_rate"):
        train(other, world, workdir, progress=False)
    empty = tmp_path / "empty"
    (empty / "sequences").mkdir(parents=True)
    with pytest.raises(TrainingError, match="no training sequences"):
        train(config, empty, tmp_path / "run", progress=False)
    with_rotation = apply_overrides(config, ["loss.rotation=1.0"])
    with pytest.raises(TrainingError, match="raumvo match"):
        train(with_rotation, world, tmp_path / "run2", progress=False)
    with pytest.raises(FileNotFoundError, match="config.json"):
        load_model(tmp_path)
    elsewhere = apply_overrides(config, ["eval.sequences=['42']"])  # a sequence this world has not got
    with pytest.raises(TrainingError, match="eval.sequences"):
        train(elsewhere, world, tmp_path / "run3", progress=False)


@pytest.mark.slow
def test_data_matcher_refuses_another_matchers_caches(world, config, tmp_path):
    """config data.matcher: the run takes caches of that matcher only, refused in one line before
    anything is written; the missing-cache message names the matcher to build with."""
    from raumvo_jax.features import build_match_cache, get_matcher
    from raumvo_jax.train.loop import open_training_data

    wants_orb = apply_overrides(config, ["loss.rotation=1.0", "data.matcher='orb'",
                                         f"data.matches='{tmp_path / 'm'}'"])
    with pytest.raises(TrainingError, match="raumvo match --data .* --seqs 00 --matcher orb'"):
        open_training_data(wants_orb.data, wants_orb.eval, world, need_matches=True)
    build_match_cache(world, "00", get_matcher("sift", max_keypoints=100), image_size=(64, 32),
                      out_dir=tmp_path / "m", progress=False)
    with pytest.raises(TrainingError) as refused:
        train(wants_orb, world, tmp_path / "run", progress=False)
    message = str(refused.value)
    assert "matcher: cache has 'sift', wanted 'orb'" in message and "data.matcher 'orb'" in message
    assert "\n" not in message and not (tmp_path / "run").exists()
    wants_sift = apply_overrides(wants_orb, ["data.matcher='sift'"])
    _, caches, _ = open_training_data(wants_sift.data, wants_sift.eval, world, need_matches=True)
    assert caches[0].settings["matcher"] == "sift"
    with pytest.raises(configs.ConfigError, match="data.matcher: must be one of 'sift'"):
        apply_overrides(config, ["data.matcher='superglue'"])


@pytest.mark.slow
def test_cli_refuses_unknown_config_keys(world, tmp_path):
    result = subprocess.run([sys.executable, "-m", "raumvo_jax.cli", "train", "--config",
                             os.fspath(REPO / "experiments" / "configs" / "smoke.py"), "--data", os.fspath(world),
                             "--workdir", os.fspath(tmp_path), "--config.train.batchsize=4"],
                            capture_output=True, text=True, cwd=REPO, timeout=120)
    assert result.returncode == 2
    assert "train.batchsize: unknown key (did you mean batch_size?)" in result.stderr
    assert not (tmp_path / "config.json").exists()


@pytest.mark.slow
def test_a_refused_config_leaves_nothing_in_the_run_folder(world, config, tmp_path):
    """A config edited in a script is validated by train() before anything is written; the
    corrected run then starts in the same folder (it is not refused as "another config")."""
    bad = configs.load("smoke", OVERRIDES)
    bad.train.phase2_mode = "later"
    workdir = tmp_path / "run"
    with pytest.raises(configs.ConfigError, match="train.phase2_mode: must be one of"):
        train(bad, world, workdir, progress=False)
    assert not workdir.exists()
    short = apply_overrides(config, ["train.max_epochs=1"])
    summary = train(short, world, workdir, progress=False)  # no evaluate: no odometry, best by training loss
    assert summary["epoch"] == 1
    (record,) = [json.loads(x) for x in (workdir / "metrics_epochs.jsonl").read_text().splitlines()]
    assert "eval" not in record and record["best"] == "simple_mono_vo"
    assert summary["best"] == {"simple_mono_vo": record["train_loss"], "raumvo": None}
    assert (workdir / "checkpoints" / "simple_mono_vo").is_dir()
    # a run folder from before train.max_skipped_fraction existed resumes (here: nothing left to do)
    saved = json.loads((workdir / "config.json").read_text())
    del saved["train"]["max_skipped_fraction"]
    (workdir / "config.json").write_text(json.dumps(saved))
    assert train(short, world, workdir, progress=False)["step"] == summary["step"]


class _Steps:
    """A stand-in train step whose losses are given (NaN: a skipped step), and a loader of as many batches."""

    def __init__(self, losses):
        self.losses = list(losses)

    def __len__(self):
        return len(self.losses)

    def epoch(self):
        for _ in self.losses:
            yield {"x": np.zeros((1, 1), np.float32)}

    def __call__(self, state, batch):
        loss = self.losses[int(state["step"])]
        skipped = float(not np.isfinite(loss))
        state = {"step": state["step"] + 1, "num_skipped": state["num_skipped"] + int(skipped)}
        return state, {"loss": np.float32(loss), "photometric": np.float32(loss / 2), "skipped": np.float32(skipped)}


class _Counter(dict):
    @property
    def step(self):
        return self["step"]

    @property
    def num_skipped(self):
        return self["num_skipped"]


def _run_epoch(losses, tmp_path, log_every, name="steps.jsonl"):
    from raumvo_jax.train.loop import _fresh_meta, train_epoch
    from raumvo_jax.train.step import make_mesh

    steps = _Steps(losses)

    def step_fn(state, batch):
        out, metrics = steps(state, batch)
        return _Counter(out), metrics

    log = tmp_path / name
    with open(log, "w") as f:
        _, meta, done, finished = train_epoch(_Counter(step=0, num_skipped=0), step_fn, steps, make_mesh(),
                                              _fresh_meta(), f, log_every=log_every)
    return meta, done, finished, [json.loads(x) for x in log.read_text().splitlines()]


def test_skipped_steps_are_counted_and_left_out_of_the_epoch_means(tmp_path, capsys):
    """Issue 17: a non-finite step's NaN never enters an epoch mean (it froze the plateau rule and the
    phase switch); too large a share of them stops the run with one line."""
    from raumvo_jax.train.loop import _epoch_means

    meta, done, finished, records = _run_epoch([1.0, float("nan"), 3.0, 4.0], tmp_path, 100)
    assert (done, finished, meta["epoch_steps"], meta["epoch_skipped"]) == (4, True, 4, 1)
    means = _epoch_means(meta, 0, 0.25)
    assert means["loss"] == pytest.approx((1.0 + 3.0 + 4.0) / 3) and means["photometric"] == pytest.approx(4.0 / 3)
    assert means["skipped"] == 0.0
    assert [r["step"] for r in records] == [2]  # the skipped step is logged
    assert "step 2: non-finite loss or gradient, update skipped (1 so far)" in capsys.readouterr().out
    with pytest.raises(TrainingError, match=r"epoch 3: 1 of 4 steps had a non-finite.*train.max_skipped_fraction"):
        _epoch_means(meta, 3, 0.2)


def test_metrics_fetched_every_log_every_steps_give_the_same_sums_counts_and_records(tmp_path, capsys):
    """The metrics wait on the device and are fetched every ``log_every`` steps (and at the epoch's end):
    the sums, the skip count, the skipped steps' messages and the records are those of fetching each step."""
    losses = [1.0, float("nan"), 3.0, 4.0, float("inf"), 6.5, 7.25, 8.0, float("nan"), 10.0, 11.0]
    one, *_, every = _run_epoch(losses, tmp_path, 1, "one.jsonl")
    said_one = capsys.readouterr().out
    for log_every in (3, 4, 20):
        meta, done, finished, records = _run_epoch(losses, tmp_path, log_every, f"{log_every}.jsonl")
        assert (done, finished) == (len(losses), True)
        assert (meta["epoch_steps"], meta["epoch_skipped"]) == (one["epoch_steps"], one["epoch_skipped"]) == (11, 3)
        drop = lambda d: {k: v for k, v in d.items() if k != "step_s"}  # noqa: E731 (wall clock)
        assert drop(meta["epoch_sums"]) == drop(one["epoch_sums"])  # bitwise: the same additions in the same order
        # every skipped step, and every log_every-th
        wanted = [r for r in every if r["step"] % log_every == 0 or r["skipped"]]
        assert [drop(r) for r in records] == [drop(r) for r in wanted]
        assert capsys.readouterr().out == said_one  # "step 5: ... (2 so far)": the count as the state had it
    assert "step 9: non-finite loss or gradient, update skipped (3 so far)" in said_one


def test_plateau_rule_and_phase_switch():
    from raumvo_jax.train.loop import _fresh_meta, switch_phase
    from raumvo_jax.train.plateau import plateau_update

    state = {"best": None, "bad_epochs": 0}
    for value, bad in ((3.0, 0), (2.0, 0), (2.0, 1), (2.5, 2), (1.0, 0)):
        state = plateau_update(state, value)
        assert state["bad_epochs"] == bad
    assert state["best"] == 1.0
    config = configs.load("smoke", ["train.phase2_mode=plateau", "train.phase2_patience=2",
                                    "train.phase2_min_epochs=3"])
    from raumvo_jax.train.state import TrainState, make_optimizer

    mesh = jax.sharding.Mesh(np.asarray(jax.devices()[:1]), ("data",))
    tx, params, zero = make_optimizer(config.optim), {"w": jnp.ones((2, 3), jnp.float32)}, jnp.zeros((), jnp.int32)
    opt_state, _ = tx.end_epoch(tx.init(params), 0.1)
    train_state = TrainState(step=zero, params=params, batch_stats={}, rng=jnp.zeros(2, jnp.uint32), num_skipped=zero,
                             opt_state=opt_state._replace(bad_epochs=jnp.asarray(3, jnp.int32)), tx=tx)
    meta, switched = _fresh_meta(), False
    photometric = [1.0, 0.9, 0.95, 0.95, 0.95]
    for epoch, value in enumerate(photometric):
        meta = {**meta, "epoch": epoch}
        new_state, meta, switched = switch_phase(train_state, meta, value, config.train, mesh)
        if switched:
            break
        assert new_state is train_state
    # two epochs without a lower photometric loss after epoch 1, and at least 3 epochs done: after epoch 3
    assert switched and meta["phase"] == 2 and meta["phase_switch"]["switched_at"] == 4
    # the learning-rate rule restarts in phase 2 (no lowest mean, no bad epoch), the rate kept
    assert int(new_state.opt_state.bad_epochs) == 0 and np.isnan(np.asarray(new_state.opt_state.best).view(np.float64))
    assert float(new_state.opt_state.hyperparams["learning_rate"]) == float(opt_state.hyperparams["learning_rate"])
    at_epoch = configs.load("smoke", ["train.phase2_epoch=2"]).train
    assert not switch_phase(train_state, {**_fresh_meta(), "epoch": 0}, 1.0, at_epoch, mesh)[2]
    assert switch_phase(train_state, {**_fresh_meta(), "epoch": 1}, 1.0, at_epoch, mesh)[2]


_TWO_DEVICES = textwrap.dedent('''
    import sys
    import jax, numpy as np
    jax.config.update("jax_enable_x64", True)  # as tests/conftest.py
    jax.config.update("jax_numpy_rank_promotion", "raise")
    sys.path.insert(0, {tests!r})
    from test_train_step import random_batch
    from raumvo_jax import configs
    from raumvo_jax.train.state import create_train_state
    from raumvo_jax.train.step import make_mesh, make_train_step, replicate, shard_batch
    assert jax.local_device_count() == 2, jax.devices()
    config = configs.load("smoke")
    mesh = make_mesh()
    state = replicate(create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size), mesh)
    batch = shard_batch(random_batch(config, batch_size=2, seed=1), mesh)
    assert len(batch["images"].sharding.device_set) == 2
    state, metrics = make_train_step(config.model, config.loss, config.f2f, 1)(state, batch)
    assert len(state.params["depth"]["decoder"]["dispconv_0"]["conv"]["kernel"].sharding.device_set) == 2
    leaves = jax.tree_util.tree_leaves(jax.device_get((state.params, state.batch_stats)))
    np.savez({out!r}, loss=np.asarray(metrics["loss"]), grad_norm=np.asarray(metrics["grad_norm"]),
             *[np.asarray(x) for x in leaves])
''')


@pytest.mark.slow
def test_two_devices_give_the_same_step_as_one(tmp_path):
    """Data parallel over 2 (forced host) devices == 1 device for the same global batch of 2 (one triplet per device; the shapes of the other step tests, so one compile)."""
    from test_train_step import random_batch
    from raumvo_jax.train.step import make_train_step

    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", JAX_PLATFORMS="cpu")
    out = tmp_path / "two.npz"
    config = configs.load("smoke")
    script = _TWO_DEVICES.format(tests=os.fspath(REPO / "tests"), out=os.fspath(out))
    child = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, cwd=REPO, env=env)
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    state, metrics = make_train_step(config.model, config.loss, config.f2f, 1)(state, random_batch(config, batch_size=2,
                                                                                                 seed=1))
    one = jax.tree_util.tree_leaves(jax.device_get((state.params, state.batch_stats)))
    _, stderr = child.communicate(timeout=900)
    assert child.returncode == 0, stderr[-2000:]
    two = np.load(out)
    # float32 reductions split over two devices: equal up to rounding
    np.testing.assert_allclose(float(two["loss"]), float(metrics["loss"]), rtol=1e-6)
    np.testing.assert_allclose(float(two["grad_norm"]), float(metrics["grad_norm"]), rtol=1e-5)
    assert len(one) == len(two.files) - 2
    lr = config.optim.learning_rate
    diffs = np.concatenate([np.abs(two[f"arr_{k}"] - np.asarray(a)).ravel() for k, a in enumerate(one)])
    # Adam's first step is lr * g / (|g| + eps): it normalises every gradient element, so the
    # rounding of a near-zero gradient element (summed in another order over two devices) can
    # move that parameter by up to 2 lr (measured: 6.4 % of lr at most). The gradient itself is
    # checked through its norm above; nearly all parameters agree to 1e-7 (0.1 % of the step).
    assert np.mean(diffs <= 1e-7) > 0.999, np.mean(diffs <= 1e-7)
    assert diffs.max() <= 2 * lr, diffs.max()


@pytest.mark.slow
def test_epoch_evaluation_is_the_odometry_of_the_cli_with_the_runs_settings(full_run, world, config, tmp_path):
    """The loop's per-epoch odometry (network alone and with F2F) = ``raumvo odometry`` on the same model.

    Before there was one path, the loop solved F2F with code and settings of its own: it and
    ``raumvo_jax.odometry`` gave different numbers for the same checkpoint.
    """
    from raumvo_jax import odometry
    from raumvo_jax.data import open_kitti_sequence
    from raumvo_jax.eval import evaluate_sequence
    from raumvo_jax.evaluation import make_epoch_evaluator, odometry_settings
    from raumvo_jax.features import build_match_cache, get_matcher, load_match_cache

    workdir, _ = full_run
    model = load_model(workdir, "raumvo")
    config = apply_overrides(config, ["f2f.max_steps=20"])  # smoke's 5 steps leave most of these solves unconverged
    cache = load_match_cache(build_match_cache(world, "00", get_matcher("sift", max_keypoints=300), image_size=(64, 32),
                                               out_dir=tmp_path / "matches", progress=False))
    seq = open_kitti_sequence(world, "00")
    n = config.eval.max_frames  # the loop evaluates the first n frames
    got = make_epoch_evaluator(config, [seq], {"00": cache})(model, 2)
    # the same scores for the network alone; the depth (one depth network) only once
    assert set(got["network"]) == set(got) - {"network", "depth"}
    assert {"sequences", "t_err", "r_err", "ate", "f2f_success", "depth"} <= set(got)
    # the depth entry: depth_errors of the model's depths on eval.depth_frames frames spread over
    # the n evaluated ones (the world has exact depth)
    from raumvo_jax.eval import DEPTH_ERRORS, depth_errors
    from raumvo_jax.odometry import network_frame

    three = apply_overrides(config, ["eval.depth_frames=3"])
    depth = make_epoch_evaluator(three, [seq], None)(model, 1)["depth"]
    picked = [round(x) for x in (0.0, (n - 1) / 2, n - 1.0)]  # evenly spread, ends included (n = 6: 0, 2, 5)
    pred = np.stack([np.asarray(model.predict_depth(network_frame(seq.image(i), model.image_size)[None]))[0, ..., 0]
                     for i in picked])
    gt = np.stack([seq.depth(i) for i in picked])
    for scaling in ("median", "sequence_median"):
        expected = depth_errors(gt, pred, scaling=scaling)
        for key in DEPTH_ERRORS:
            assert depth[scaling][key] == pytest.approx(expected[key], rel=1e-5, abs=1e-9), (scaling, key)
            assert depth["sequences"]["00"][scaling][key] == depth[scaling][key]  # one sequence: its own mean
        assert depth[scaling]["num_images"] == 3

    for mode, expected in (("raumvo", got), ("pose_net", got["network"])):
        settings = odometry_settings(config, mode)
        assert (settings.f2f_max_steps, settings.min_matches, settings.f2f_robust) == (
            config.f2f.max_steps, config.f2f.min_matches, config.f2f.robust)
        assert (settings.max_matches, settings.batch_size, settings.confidence_threshold) == (
            config.data.max_matches, config.eval.batch_size, config.data.match_threshold)
        result = odometry.run_sequence(seq, model, settings, match_cache=cache, progress=False)
        # pairs are independent (eval-mode networks, per-pair solves): the first n frames' chain is the same
        metrics = evaluate_sequence(seq.poses, result.T_w_cam[:n], align="7dof", frames=np.arange(n))
        if mode == "raumvo":
            used = result.diagnostics.rotation_source[: n - 1] == "f2f"
            assert 0.0 < got["f2f_success"] == pytest.approx(float(np.mean(used)))  # the F2F path did run
            assert got["network"]["ate"] != pytest.approx(got["ate"], rel=1e-9)
        for key in ("t_err", "r_err", "ate"):
            if expected[key] is None:
                assert metrics[key] is None, (mode, key)
            else:
                assert expected[key] == pytest.approx(float(metrics[key]), rel=1e-6), (mode, key)


def test_depth_frames_spread_evenly_and_means_skip_sequences_without_depth():
    from raumvo_jax.evaluation import depth_frame_indices, mean_depth_scores

    assert depth_frame_indices(120, 16).tolist() == [round(k * 119 / 15) for k in range(16)]
    assert depth_frame_indices(120, 16)[[0, -1]].tolist() == [0, 119]
    assert depth_frame_indices(6, 16).tolist() == depth_frame_indices(6, None).tolist() == list(range(6))
    assert depth_frame_indices(5, 1).tolist() == [0]
    with pytest.raises(ValueError, match="must be >= 1, got 0"):
        depth_frame_indices(5, 0)
    with pytest.raises(ValueError, match="0 frames"):
        depth_frame_indices(0, 3)

    def scores(v, n):
        row = {**dict.fromkeys(("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3"), v),
               "scale_median": 2.0 * v, "scale_std": 0.0, "num_images": n, "num_pixels": 10 * n}
        return {"median": row, "sequence_median": {**row, "abs_rel": v + 1.0}}

    means = mean_depth_scores({"00": scores(0.2, 3), "01": None, "02": scores(0.4, 5)})
    assert means["sequences"] == ["00", "02"]
    assert means["median"]["abs_rel"] == pytest.approx(0.3) and means["sequence_median"]["abs_rel"] == pytest.approx(1.3)
    assert means["median"]["scale_median"] == pytest.approx(0.6)
    assert (means["median"]["num_images"], means["median"]["num_pixels"]) == (8, 80)
    assert mean_depth_scores({"00": None}) is None and mean_depth_scores({}) is None


def test_the_runs_log_names_its_convolutions(world, config, tmp_path, capsys, monkeypatch):
    """train() says which convolutions it trains with (model.conv_backend "auto" picks them) before the first step."""
    from raumvo_jax.train import loop
    from raumvo_jax.train.state import choose_conv_backend

    class Stop(Exception):
        pass

    def stop(*args, **kwargs):
        raise Stop

    monkeypatch.setattr(loop, "_initial_state", stop)  # the line comes first: nothing trained here
    for name in ("xla", "auto"):
        with pytest.raises(Stop):
            train(apply_overrides(config, [f"model.conv_backend={name}"]), world, tmp_path / name, progress=False)
        said = capsys.readouterr().out
        if name == "xla":
            assert "convolutions: xla (model.conv_backend='xla')\n" in said
        else:
            backend, why = choose_conv_backend({"conv_backend": "auto"})
            assert backend in ("xla", "onednn") and f"convolutions: {backend} ({why})\n" in said
