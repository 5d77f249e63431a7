"""The jitted train step on batches shaped as docs/INTERFACES.md (tiny networks, one compile)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from raumvo_jax import configs
from raumvo_jax.configs import ConfigError
from raumvo_jax.train.state import create_train_state, learning_rate, set_learning_rate
from raumvo_jax.train.step import make_train_step, phase_weights

def random_batch(config, batch_size=2, seed=0):
    """A batch dict of docs/INTERFACES.md with a smooth random scene (float32)."""
    width, height = config.data.image_size
    n = config.data.max_matches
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
    config = configs.load("smoke")
    return config, make_train_step(config.model, config.loss, config.f2f, 1), random_batch(config)


def _fresh_state(config):
    return create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)


def _leaves(tree):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves(jax.device_get(tree))]


def test_phase_weights_follow_the_paper():
    config = configs.load("paper")
    assert phase_weights(config.loss, 1) == {"photometric": 1.0, "smoothness": 1e-3}
    assert phase_weights(config.loss, 2) == {"photometric": 1.0, "smoothness": 1e-3, "consistency": 0.5,
                                                "rotation": 1.0}
    with pytest.raises(ValueError, match="phase"):
        phase_weights(config.loss, 3)


@pytest.mark.slow
def test_steps_update_parameters_and_lower_the_loss(setup):
    config, step, batch = setup
    state = _fresh_state(config)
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
            lr = config.optim.learning_rate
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
    assert float(metrics["learning_rate"]) == pytest.approx(config.optim.learning_rate)


@pytest.mark.slow
def test_non_finite_batch_is_skipped_and_counted(setup):
    config, step, batch = setup
    state = _fresh_state(config)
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


@pytest.mark.slow
def test_learning_rate_is_state(setup):
    config, step, batch = setup
    state = _fresh_state(config)
    halved = set_learning_rate(state, 0.5 * learning_rate(state))
    assert learning_rate(halved) == pytest.approx(0.5 * config.optim.learning_rate)
    _, metrics = step(halved, batch)
    assert float(metrics["learning_rate"]) == pytest.approx(0.5 * config.optim.learning_rate)


@pytest.mark.slow
def test_equal_config_sections_reuse_the_compiled_step(setup):
    """No cache of ours: the sections are static arguments, and jax's cache finds an equal one (a
    config loaded again, another section changed); a changed section compiles anew."""
    from raumvo_jax.train.step import _jitted_train_step

    config, step, batch = setup
    step(_fresh_state(config), batch)
    compiled = _jitted_train_step._cache_size()
    again = configs.load("smoke", ["train.max_epochs=9", "eval.every=3"])
    make_train_step(again.model, again.loss, again.f2f, 1)(_fresh_state(again), batch)
    assert _jitted_train_step._cache_size() == compiled
    other = configs.load("smoke", ["loss.smoothness=0.5"])
    assert make_train_step(other.model, other.loss, other.f2f, 1).keywords != step.keywords


def test_bad_batch_names_the_key(setup):
    config, step, batch = setup
    state = _fresh_state(config)
    with pytest.raises(ValueError, match="keypoints_a"):
        step(state, {k: v for k, v in batch.items() if k != "keypoints_a"})


@pytest.mark.slow
def test_f2f_rotation_supervises_pure_rotation_pairs():
    """The rotation loss's mask is F2F's rotation_valid: a pair turning on the spot (no
    translation, so F2F's strict `success` is False) is supervised with F2F's rotation."""
    from raumvo_jax.f2f.synthetic import make_two_view_scenes
    from raumvo_jax.geometry import so3
    from raumvo_jax.losses import rotation_loss
    from raumvo_jax.train.step import _f2f_rotation

    # From the identity, this turning pair converges in 21 LM steps (one more than the paper
    # config's 20; a solve that hits max_steps is not rotation_valid): give the solve room,
    # the test is about the mask, not the step budget.
    config = configs.load("paper", ["f2f.max_steps=50"])
    rng = np.random.default_rng(11)
    n = 64
    turning = make_two_view_scenes(1, n, rng=rng, noise_px=0.3, motion="rotation", max_angle_deg=8.0)  # 1.03 deg
    driving = make_two_view_scenes(1, n, rng=rng, noise_px=0.3, motion="car", max_angle_deg=3.0)
    scenes = (turning, driving)  # pair 0 of the triplet turns on the spot, pair 1 drives forward
    batch = {"K": turning.K.astype(np.float32),
             "keypoints_a": np.stack([s.keypoints_a for s in scenes], 1).astype(np.float32),
             "keypoints_b": np.stack([s.keypoints_b for s in scenes], 1).astype(np.float32),
             "match_weights": np.ones((1, 2, n), np.float32)}
    omega_gt = np.stack([so3.log(s.R_a_b[0]) for s in scenes])[None]  # (1, 2, 3)
    omega_net = np.zeros((1, 2, 3), np.float32)  # the pose network says "no rotation"
    log_rotation, supervised = jax.jit(lambda b, w: _f2f_rotation(b, w, config.f2f))(
        {k: jnp.asarray(v) for k, v in batch.items()}, jnp.asarray(omega_net))
    np.testing.assert_array_equal(np.asarray(supervised), [[True, True]])
    np.testing.assert_allclose(np.asarray(log_rotation), omega_gt, atol=2e-3)
    loss = rotation_loss(jnp.asarray(omega_net), log_rotation, supervised)
    # Both pairs count: the mean L1 of the two ground-truth rotation vectors (F2F to 2e-3 per
    # component), 0.0222 here; masked by `success` only the driving pair would count (0.0152).
    l1 = np.abs(omega_gt).sum(-1)[0]
    np.testing.assert_allclose(float(loss), l1.mean(), atol=2e-3)
    assert abs(float(loss) - l1[1]) > 5e-3


def test_unknown_f2f_robust_mode_is_refused_before_work():
    with pytest.raises(ConfigError, match="f2f.robust.*'ransac'"):
        configs.load("smoke", ["f2f.robust='ransac'"])
    config = configs.load("smoke")
    config.f2f.robust = "ransac"  # edited in a script after loading: the loop validates again
    with pytest.raises(ConfigError, match="f2f.robust.*'ransac'"):
        configs.validate(config)
