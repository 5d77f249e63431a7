"""The optimiser and its learning-rate plateau: Adam whose rate halves when the epoch mean stops falling.

:class:`PlateauAdam` is an optax gradient transformation (``init`` / ``update``, extra arguments
passed through) whose state, :class:`PlateauState`, holds Adam's state (``optax.inject_hyperparams``,
so the learning rate is a value of the state) and the plateau rule's own state (the lowest epoch
mean since the rule last restarted, the epochs since then without a lower one). All of it lives in
``TrainState.opt_state``, so orbax saves and restores it with the parameters.

The rule (the paper's, :func:`plateau_update`) is judged once per epoch on the epoch's mean loss
over its finite steps, a float64 number of the host: :meth:`PlateauAdam.end_epoch` after every
epoch, :meth:`PlateauAdam.restart` at the phase switch (the loss gains terms). A step's
``update`` only applies Adam, so the steps compute what they did when the rule lived in the loop.
``optax.contrib.reduce_on_plateau`` judges inside ``update`` over a count of updates, on float32
averages, cannot say "any lower mean", scales updates instead of the rate and needs a factor
below 1: docs/notes/issue-14-config.md lists why it does not fit.

The lowest mean is kept as the 64 bits of its float64 value (two uint32 words; NaN = none yet):
device arrays are float32 unless ``jax_enable_x64`` is on, and the rule compares float64 means,
the numbers the logs hold.
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from raumvo_jax.train.distributed import host_value

__all__ = ["PlateauAdam", "PlateauState", "plateau_update", "legacy_opt_state"]


def plateau_update(plateau: dict, value: float) -> dict:
    """``{"best", "bad_epochs", ...}`` after an epoch whose mean is ``value``: a lower mean resets the count.

    The paper's rule, judged once per epoch on the epoch's mean; ``best`` None means no epoch yet.
    The learning rate (:meth:`PlateauAdam.end_epoch`) and the phase switch (``train.loop.switch_phase``)
    both follow it.
    """
    if plateau["best"] is None or value < plateau["best"]:
        return {**plateau, "best": value, "bad_epochs": 0}
    return {**plateau, "bad_epochs": plateau["bad_epochs"] + 1}


class PlateauState(NamedTuple):
    """``opt_state`` of :class:`PlateauAdam`: Adam's state and the plateau rule's."""

    inner: Any              # optax.inject_hyperparams(optax.adam)'s state: hyperparams["learning_rate"], moments
    best: jax.Array         # (2,) uint32: the float64 bits of the lowest epoch mean since the restart; NaN: none
    bad_epochs: jax.Array   # () int32: epochs since then without a lower mean

    @property
    def hyperparams(self) -> dict:
        """Adam's hyperparameters (``learning_rate``, ``b1``, ``b2``, ...), as ``inject_hyperparams`` has them."""
        return self.inner.hyperparams


def _bits(value: float | None) -> np.ndarray:
    return np.array([np.nan if value is None else value], np.float64).view(np.uint32)


def _from_bits(bits) -> float | None:
    value = float(np.asarray(bits, np.uint32).view(np.float64)[0])
    return None if np.isnan(value) else value


@dataclasses.dataclass(frozen=True)
class PlateauAdam:
    """Adam (``learning_rate``, ``b1``, ``b2``) whose learning rate is multiplied by ``factor`` after
    ``patience`` epochs without a lower mean loss (the config's ``optim`` section).

    An optax ``GradientTransformationExtraArgs`` by interface. A frozen dataclass, equal by value:
    it is the static ``tx`` field of :class:`raumvo_jax.train.state.TrainState`, so two states of
    the same settings share jit's compiled steps without a cache of optimizer objects.
    """

    learning_rate: float
    b1: float
    b2: float
    factor: float
    patience: int

    def _adam(self) -> optax.GradientTransformationExtraArgs:
        return optax.inject_hyperparams(optax.adam)(learning_rate=self.learning_rate, b1=self.b1, b2=self.b2)

    def init(self, params) -> PlateauState:
        return PlateauState(inner=self._adam().init(params), best=jnp.asarray(_bits(None)),
                            bad_epochs=jnp.zeros((), jnp.int32))

    def update(self, updates, state: PlateauState, params=None, **extra_args):
        """Adam's update; the plateau's state is left as it is (it moves once per epoch)."""
        updates, inner = self._adam().update(updates, state.inner, params, **extra_args)
        return updates, state._replace(inner=inner)

    def end_epoch(self, state: PlateauState, mean_loss: float, put: Callable = jnp.asarray):
        """``(state, reduced)`` after an epoch of mean loss ``mean_loss`` (float64, on the host).

        Reads the rule's three scalars from ``state`` (one transfer) and writes the new ones with
        ``put`` (e.g. ``lambda x: replicate(x, mesh)`` for a state on a mesh); the moments stay where
        they are. ``reduced``: the learning rate was multiplied by ``factor`` (the count restarts).
        """
        rate, bits, bad = host_value((state.hyperparams["learning_rate"], state.best, state.bad_epochs))
        plateau = plateau_update({"best": _from_bits(bits), "bad_epochs": int(bad)}, mean_loss)
        reduced = plateau["bad_epochs"] >= self.patience
        if reduced:
            rate = np.asarray(float(rate) * self.factor, np.asarray(rate).dtype)
            plateau["bad_epochs"] = 0
        return _with_plateau(state, rate, plateau, put), reduced

    def restart(self, state: PlateauState, put: Callable = jnp.asarray) -> PlateauState:
        """The rule started afresh (no lowest mean yet), the learning rate kept (the phase switch)."""
        rate = host_value(state.hyperparams["learning_rate"])
        return _with_plateau(state, rate, {"best": None, "bad_epochs": 0}, put)


def _with_plateau(state: PlateauState, rate, plateau: dict, put: Callable) -> PlateauState:
    hyperparams = {**state.inner.hyperparams, "learning_rate": put(np.asarray(rate))}
    return state._replace(inner=state.inner._replace(hyperparams=hyperparams), best=put(_bits(plateau["best"])),
                          bad_epochs=put(np.asarray(plateau["bad_epochs"], np.int32)))


def legacy_opt_state(inner, meta: dict) -> tuple[PlateauState, dict]:
    """``(opt_state, meta)`` of a checkpoint saved before the plateau lived in ``opt_state``.

    Such a checkpoint holds Adam's state alone as ``opt_state`` and the rule's state as
    ``meta["plateau"]`` (``{"best", "bad_epochs"}``); the meta is returned without it.
    """
    meta = dict(meta)
    plateau = meta.pop("plateau", {"best": None, "bad_epochs": 0})
    return PlateauState(inner=inner, best=_bits(plateau["best"]),
                        bad_epochs=np.asarray(plateau["bad_epochs"], np.int32)), meta
