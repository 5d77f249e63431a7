"""Trained networks for inference: ``load_model(run_dir, which="raumvo") -> Model``.

``Model.predict_pose(images_a, images_b) -> (B, 6)`` ``[t, omega]`` of
``T_a_b`` (a earlier than b); ``Model.predict_depth(images) -> (B, H, W, 1)``
metres. Inputs: float32 NHWC in [0, 1] at ``Model.image_size`` (W, H). Both
are jitted, BatchNorm in inference mode. ``which``: ``"raumvo"`` (best
phase-2 checkpoint; at inference F2F replaces its rotations),
``"simple_mono_vo"`` (best phase-1 checkpoint) or ``"latest"``.
"""

from __future__ import annotations

import dataclasses
import functools
import os
import pathlib
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from ml_collections import FrozenConfigDict

from raumvo_jax._errors import UserError
from raumvo_jax.nets import disparity_to_depth
from raumvo_jax.train.checkpoint import (CHECKPOINT_KINDS, CheckpointError, latest_step, read_run_config,
                                         restore_checkpoint)
from raumvo_jax.train.state import abstract_train_state, make_models

__all__ = ["Model", "load_model", "load_model_for_command", "model_from_state"]


@dataclasses.dataclass(frozen=True)
class Model:
    """Networks and variables of one checkpoint (see the module docstring).

    ``config`` is the run's whole config (a locked ConfigDict): the record of how the
    networks were trained, which callers read to match their settings to the run's.
    """

    config: Any
    image_size: tuple
    variables: dict          # {"depth": {"params", "batch_stats"}, "pose": {...}}
    which: str = "latest"
    meta: dict = dataclasses.field(default_factory=dict)
    _pose_fn: Any = None
    _depth_fn: Any = None

    def _check(self, name, images):
        w, h = self.image_size
        shape = tuple(np.shape(images))
        if len(shape) != 4 or shape[1:] != (h, w, 3):
            raise ValueError(f"Model: argument '{name}' must have shape (B, {h}, {w}, 3), got {shape}")

    def predict_pose(self, images_a, images_b):
        """(B, H, W, 3) x 2 -> (B, 6) float32 ``[t, omega]`` of ``T_a_b``."""
        self._check("images_a", images_a)
        self._check("images_b", images_b)
        return self._pose_fn(self.variables["pose"], jnp.asarray(images_a, jnp.float32),
                             jnp.asarray(images_b, jnp.float32))

    def predict_depth(self, images):
        """(B, H, W, 3) -> (B, H, W, 1) float32 depth in metres."""
        self._check("images", images)
        return self._depth_fn(self.variables["depth"], jnp.asarray(images, jnp.float32))


def _networks(model_config):
    # a run trained with conv_backend="onednn" loads where oneDNN is not installed
    return make_models(model_config, xla_convolutions=True)


@functools.partial(jax.jit, static_argnames="model_config")
def _pose_fn(variables, a, b, *, model_config):
    return _networks(model_config)[1].apply(variables, a, b, train=False)


@functools.partial(jax.jit, static_argnames="model_config")
def _depth_fn(variables, images, *, model_config):
    disparity = _networks(model_config)[0].apply(variables, images, train=False)
    return disparity_to_depth(disparity, model_config.min_depth, model_config.max_depth)


def model_from_state(config, params: dict, batch_stats: dict, which: str = "latest", meta=None) -> Model:
    """A :class:`Model` of a run's config and the two networks' variables.

    The networks follow ``config.model``, the input size ``config.data.image_size`` (W, H);
    the jitted functions (the section frozen as their static argument) are shared by every
    model of an equal ``model`` section.
    """
    model_config = FrozenConfigDict(config.model)
    pose_fn = functools.partial(_pose_fn, model_config=model_config)
    depth_fn = functools.partial(_depth_fn, model_config=model_config)
    variables = {k: {"params": params[k], "batch_stats": batch_stats[k]} for k in ("depth", "pose")}
    return Model(config=config, image_size=tuple(config.data.image_size), variables=variables,
                 which=which, meta=dict(meta or {}), _pose_fn=pose_fn, _depth_fn=depth_fn)


def load_model(checkpoint_dir, which: str = "raumvo") -> Model:
    """Load checkpoint ``which`` of a training run folder (``raumvo train --workdir RUN``)."""
    if which not in CHECKPOINT_KINDS:
        raise ValueError(f"load_model: 'which' must be one of {CHECKPOINT_KINDS}, got {which!r}")
    run_dir = pathlib.Path(checkpoint_dir)
    if not run_dir.is_dir():
        raise FileNotFoundError(f"load_model: checkpoint folder not found: {os.fspath(run_dir)}")
    config = read_run_config(run_dir)
    if latest_step(run_dir, which) is None:
        have = [k for k in CHECKPOINT_KINDS if latest_step(run_dir, k) is not None]
        raise FileNotFoundError(f"{os.fspath(run_dir)}: no '{which}' checkpoint (has: {', '.join(have) or 'none'})")
    template = abstract_train_state(config.model, config.optim, config.data.image_size)
    state, meta = restore_checkpoint(run_dir, which, template)
    return model_from_state(config, state.params, state.batch_stats, which=which, meta=meta)


def load_model_for_command(checkpoint_dir, which: str, *, depth_for: str | None = None) -> Model:
    """:func:`load_model` for a command's ``--checkpoint``: a bad folder is one :class:`UserError` line.

    A missing folder or checkpoint kind keeps :func:`load_model`'s ``FileNotFoundError``, a damaged
    checkpoint its ``CheckpointError`` (their messages name the folder; the CLI prints them as one line). Anything else a foreign or damaged folder
    raises (orbax and flax errors are not ``ValueError``s) becomes ``--checkpoint DIR: not a usable
    `raumvo train` run (FIRST LINE)``; ``RAUMVO_DEBUG=1`` re-raises it instead. ``depth_for``: when
    not None the model must have a depth network; a non-empty value names the option that needs it
    in the error line (``"--mode pnp"`` -> ``has no depth network, which --mode pnp needs``).
    """
    try:
        model = load_model(checkpoint_dir, which)
    except (FileNotFoundError, CheckpointError):  # their one line names the folder and what is wrong
        raise
    except Exception as exc:  # noqa: BLE001 (any failure of a foreign folder is the user's input)
        if os.environ.get("RAUMVO_DEBUG"):
            raise
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise UserError(f"--checkpoint {checkpoint_dir}: not a usable `raumvo train` run ({first})") from None
    if depth_for is not None and getattr(model, "predict_depth", None) is None:
        needs = f", which {depth_for} needs" if depth_for else ""
        raise UserError(f"--checkpoint {checkpoint_dir}: has no depth network{needs}")
    return model
