"""The jitted train step on batches shaped as docs/INTERFACES.md (tiny networks, one compile)."""

import pathlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raumvo_jax.train.config import load_config
from raumvo_jax.train.state import create_train_state, learning_rate, set_learning_rate
from raumvo_jax.train.step import make_train_step, phase_weights

CONFIGS = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "configs"


def random_batch(config, batch_size=2, seed=0):
    """A batch dict of docs/INTERFACES.md with a smooth random scene (float32)."""
    width, height = config["data"]["image_size"]
    n = config["data"]["max_matches"]
    rs = np.random.RandomState(seed)
    base = rs.rand(batch_size, 1, height // 4, width // 4, 3).astype(np.float32)
    base = np.repeat(np.repeat(base, 4, axis=2), 4, axis=3)
    images = np.clip(np.concatenate([np.roll(base, s, axis=3) for s in (-1, 0, 1)], axis=1)
                     + 0.02 * rs.rand(batch_size, 3, height, width, 3).astype(np.float32), 0, 1)
    K = np.tile(np.array([[0.6 * width, 0, (width - 1) / 2], [0, 0.6 * width, (height - 1) / 2], [0, 0, 1]],
                         np.float32), (batch_size, 1, 1))
    points = rs.rand(batch_size, 2, n, 2).astype(np.float32) * np.array([width, height], np.float32)
    return {"images": images, "images_aug": images, "K": K, "keypoints_a": points, "keypoints_b": points + 0.5,
            "match_weights": np.ones((batch_size, 2, n), np.float32),
            "T_gt": np.tile(np.eye(4, dtype=np.float32), (batch_size, 2, 1, 1)),
            "has_gt": np.zeros(batch_size, bool), "index": np.zeros((batch_size, 2), np.int32)}


@pytest.fixture(scope="module")
def setup():
    config = load_config(CONFIGS / "smoke.py")
    return config, make_train_step(config, 1), random_batch(config)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]


def test_phase_weights_follow_the_paper():
    config = load_config(CONFIGS / "paper.py")
    assert phase_weights(config["loss"], 1) == {"photometric": 1.0, "smoothness": 1e-3}
    assert phase_weights(config["loss"], 2) == {"photometric": 1.0, "smoothness": 1e-3, "consistency": 0.5,
                                                "rotation": 1.0}
    with pytest.raises(ValueError, match="phase"):
        phase_weights(config["loss"], 3)


def test_steps_update_parameters_and_lower_the_loss(setup):
    config, step, batch = setup
    state = create_train_state(jax.random.key(0), config)
    before = _leaves(state.params)
    stats_before = _leaves(state.batch_stats)
    rng_before = np.asarray(state.rng)
    losses = []
    for i in range(4):
        state, metrics = step(state, batch)
        losses.append(float(metrics["loss"]))
        if i == 0:
            # Adam's first update is lr * g / (|g| + eps): no parameter moves by more than lr
            # (plus the float32 rounding of the parameter itself).
            lr = config["optim"]["learning_rate"]
            delta = np.concatenate([np.abs(a - b).ravel() for a, b in zip(_leaves(state.params), before)])
            spacing = np.concatenate([np.spacing(np.abs(b)).ravel() for b in before])
            assert np.all(delta <= lr * (1 + 1e-6) + 2 * spacing)
            assert np.median(delta[delta > 0]) > 0.5 * lr
    assert int(state.step) == 4 and int(state.num_skipped) == 0
    assert losses[-1] < losses[0]
    assert all(np.isfinite(losses))
    assert not np.array_equal(np.asarray(state.rng), rng_before)
    assert any(not np.allclose(a, b) for a, b in zip(_leaves(state.batch_stats), stats_before))
    assert set(metrics) >= {"loss", "photometric", "smoothness", "grad_norm", "skipped", "learning_rate"}
    assert float(metrics["learning_rate"]) == pytest.approx(config["optim"]["learning_rate"])


def test_non_finite_batch_is_skipped_and_counted(setup):
    config, step, batch = setup
    state = create_train_state(jax.random.key(0), config)
    state, _ = step(state, batch)
    params, stats, opt = _leaves(state.params), _leaves(state.batch_stats), _leaves(state.opt_state)
    bad = dict(batch)
    bad["images"] = batch["images"].copy()
    bad["images"][0, 1, 0, 0, 0] = np.nan
    state, metrics = step(state, bad)
    assert float(metrics["skipped"]) == 1.0 and int(state.num_skipped) == 1 and int(state.step) == 2
    for a, b in zip(_leaves(state.params) + _leaves(state.batch_stats) + _leaves(state.opt_state),
                    params + stats + opt):
        np.testing.assert_array_equal(a, b)
    state, metrics = step(state, batch)  # the run goes on
    assert float(metrics["skipped"]) == 0.0 and int(state.num_skipped) == 1


def test_learning_rate_is_state(setup):
    config, step, batch = setup
    state = create_train_state(jax.random.key(0), config)
    halved = set_learning_rate(state, 0.5 * learning_rate(state))
    assert learning_rate(halved) == pytest.approx(0.5 * config["optim"]["learning_rate"])
    _, metrics = step(halved, batch)
    assert float(metrics["learning_rate"]) == pytest.approx(0.5 * config["optim"]["learning_rate"])


def test_bad_batch_names_the_key(setup):
    config, step, batch = setup
    state = create_train_state(jax.random.key(0), config)
    with pytest.raises(ValueError, match="keypoints_a"):
        step(state, {k: v for k, v in batch.items() if k != "keypoints_a"})
