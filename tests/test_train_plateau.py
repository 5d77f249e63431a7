"""The optimizer's learning-rate plateau (raumvo_jax/train/plateau.py) against the rule the loop had.

The reference below is the loop's code before the rule moved into ``opt_state`` (train/loop.py's
``plateau_update`` + ``adjust_learning_rate`` + ``state.set_learning_rate``: the best mean a host
float64, the rate the float32 of ``float(rate) * factor``), written out plainly.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from raumvo_jax import configs
from raumvo_jax.train.plateau import PlateauAdam, PlateauState, legacy_opt_state


def _reference(means, restarts, rate, factor, patience):
    """[(rate after the epoch, best, bad_epochs, reduced)] of the old host rule."""
    best, bad, out = None, 0, []
    for epoch, mean in enumerate(means):
        if best is None or mean < best:
            best, bad = mean, 0
        else:
            bad += 1
        reduced = bad >= patience
        if reduced:
            rate = jnp.asarray(float(rate) * factor, dtype=jnp.asarray(rate).dtype)
            bad = 0
        out.append((np.asarray(rate), best, bad, reduced))
        if epoch in restarts:  # the phase switch
            best, bad = None, 0
    return out


def _params():
    return {"w": jnp.asarray(np.linspace(-1.0, 1.0, 6, dtype=np.float32).reshape(2, 3)), "b": jnp.zeros(3, jnp.float32)}


@pytest.mark.parametrize("factor, patience", [(0.5, 1), (0.3, 2), (1.0, 1), (0.7, 3)])
def test_the_rate_follows_the_old_rule_for_the_same_epoch_means(factor, patience):
    rng = np.random.default_rng(int(factor * 10) + patience)
    means = list(rng.choice([2.0, 1.5, 1.25, 1.0], size=8))  # exact ties: "not lower" counts as bad
    base = float(np.float32(0.75))
    # float64 means that float32 cannot tell apart: "any lower mean" is judged in float64
    means += [base, base - 1e-12, base - 1e-12, base + 1e-12, base - 2e-12, *rng.uniform(0.5, 2.5, size=25)]
    restarts = {9, 21}
    tx = PlateauAdam(learning_rate=1e-4, b1=0.9, b2=0.999, factor=factor, patience=patience)
    state = tx.init(_params())
    expected = _reference(means, restarts, state.hyperparams["learning_rate"], factor, patience)
    for epoch, (mean, (rate, best, bad, reduced)) in enumerate(zip(means, expected)):
        state, got_reduced = tx.end_epoch(state, float(mean))
        got_rate = np.asarray(state.hyperparams["learning_rate"])
        assert got_rate.dtype == rate.dtype and got_rate.tobytes() == rate.tobytes(), epoch  # bitwise
        assert got_reduced == reduced and int(state.bad_epochs) == bad, epoch
        assert np.asarray(state.best).view(np.float64)[0] == best, epoch
        if epoch in restarts:
            state = tx.restart(state)
            assert np.isnan(np.asarray(state.best).view(np.float64)[0]) and int(state.bad_epochs) == 0
            assert np.asarray(state.hyperparams["learning_rate"]).tobytes() == got_rate.tobytes()
    assert sum(r[3] for r in expected) >= 3  # the sequence did reduce the rate, more than once


def test_a_step_is_adams_step_and_leaves_the_plateau_as_it_is():
    params = _params()
    grads = jax.tree_util.tree_map(lambda p: jnp.cos(3.0 * p) + 0.1, params)
    tx = PlateauAdam(learning_rate=3e-3, b1=0.9, b2=0.999, factor=0.5, patience=1)
    adam = optax.inject_hyperparams(optax.adam)(learning_rate=3e-3, b1=0.9, b2=0.999)
    state, ref_state = tx.init(params), adam.init(params)
    state, _ = tx.end_epoch(state, 1.0)
    for _ in range(3):
        updates, state = jax.jit(tx.update)(grads, state, params)
        ref_updates, ref_state = jax.jit(adam.update)(grads, ref_state, params)
        for a, b in zip(jax.tree_util.tree_leaves((updates, state.inner)), jax.tree_util.tree_leaves((ref_updates,
                                                                                                     ref_state))):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    assert np.asarray(state.best).view(np.float64)[0] == 1.0 and int(state.bad_epochs) == 0


def test_equal_settings_give_equal_optimizers_so_jit_reuses_the_step():
    a = configs.load("smoke")
    b = configs.load("smoke", ["train.max_epochs=7"])  # another section: the same optimizer
    from raumvo_jax.train.state import make_optimizer

    assert make_optimizer(a.optim) == make_optimizer(b.optim)
    assert hash(make_optimizer(a.optim)) == hash(make_optimizer(b.optim))
    c = configs.load("smoke", ["optim.plateau_factor=0.25"])
    assert make_optimizer(c.optim) != make_optimizer(a.optim)


@pytest.mark.slow
def test_a_checkpoint_saved_before_the_plateau_moved_into_opt_state_is_restored(tmp_path):
    """Its ``opt_state`` is Adam's alone and ``meta["plateau"]`` the rule's state: restored into a
    :class:`PlateauState` of the same numbers, the meta without ``plateau``."""
    from raumvo_jax.train.checkpoint import restore_checkpoint, save_checkpoint
    from raumvo_jax.train.state import abstract_train_state, create_train_state, set_learning_rate

    config = configs.load("smoke")
    state = create_train_state(jax.random.key(0), config.model, config.optim, config.data.image_size)
    state = set_learning_rate(state, 2.5e-5)
    old = state.replace(opt_state=state.opt_state.inner)  # the layout of before
    save_checkpoint(tmp_path, "latest", old, {"epoch": 3, "plateau": {"best": 0.8125, "bad_epochs": 2}})
    for template in (state, abstract_train_state(config.model, config.optim, config.data.image_size)):
        restored, meta = restore_checkpoint(tmp_path, "latest", template)
        assert meta == {"epoch": 3}
        assert isinstance(restored.opt_state, PlateauState) and restored.tx == state.tx
        assert np.asarray(restored.opt_state.best).view(np.float64)[0] == 0.8125
        assert int(restored.opt_state.bad_epochs) == 2
        assert float(restored.opt_state.hyperparams["learning_rate"]) == float(np.float32(2.5e-5))
        for a, b in zip(jax.tree_util.tree_leaves(restored.opt_state.inner), jax.tree_util.tree_leaves(old.opt_state)):
            assert np.asarray(a).tobytes() == np.asarray(b).tobytes()
    fresh, meta = legacy_opt_state(state.opt_state.inner, {"epoch": 0})  # no plateau saved: none yet
    assert np.isnan(np.asarray(fresh.best).view(np.float64)[0]) and int(fresh.bad_epochs) == 0 and meta == {"epoch": 0}
