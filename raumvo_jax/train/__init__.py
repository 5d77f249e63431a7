"""Training: state, the jitted step, the two-phase loop, checkpoints and trained models (stable API).

Every function takes the config sections it needs (``config.model``, ``config.optim``, ...) of
a config of :mod:`raumvo_jax.configs`; :func:`train` takes the whole config.

- :func:`create_train_state`, :class:`TrainState` (``state.py``)
- :func:`make_train_step` (``step.py``): ``train_step(state, batch) -> (state, metrics)``
- :func:`train` (``loop.py``): ``train(config, data_root, workdir, *, evaluate=None)``
- :func:`load_model` -> :class:`Model` (``model.py``); checkpoint layout in ``checkpoint.py``
"""

from raumvo_jax.train.model import Model, load_model, model_from_state
from raumvo_jax.train.state import TrainState, create_train_state
from raumvo_jax.train.step import make_train_step

__all__ = ["TrainState", "create_train_state", "make_train_step", "load_model", "Model", "model_from_state", "train"]


def train(*args, **kwargs):
    """See :func:`raumvo_jax.train.loop.train`."""
    from raumvo_jax.train.loop import train as _train

    return _train(*args, **kwargs)
