"""Train state of both networks (the flax imagenet example's ``create_train_state``).

``TrainState`` is a pytree: ``step`` (int32), ``params`` and ``batch_stats``
(dicts ``{"depth": ..., "pose": ...}``), ``opt_state`` (optax Adam wrapped in
``inject_hyperparams``, so the learning rate lives in the state and is
checkpointed with it), ``rng`` (a uint32 PRNG key array), ``num_skipped``
(updates skipped for a non-finite loss or gradient). ``tx`` is static.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax

from raumvo_jax.nets import DepthNet, PoseNet

__all__ = ["TrainState", "create_train_state", "make_models", "make_optimizer", "set_learning_rate",
           "learning_rate", "compute_dtype"]


class TrainState(flax.struct.PyTreeNode):
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array
    num_skipped: jax.Array
    tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)


def compute_dtype(model_config: dict):
    names = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
    name = model_config.get("dtype", "float32")
    if name not in names:
        raise ValueError(f"config model.dtype must be one of {sorted(names)}, got {name!r}")
    return names[name]


def make_models(model_config: dict):
    """``(DepthNet, PoseNet)`` modules for a config's ``model`` section."""
    dtype = compute_dtype(model_config)
    sizes = tuple(model_config.get("encoder_blocks", (2, 2, 2, 2)))
    divisor = int(model_config.get("width_divisor", 1))
    return (DepthNet(dtype=dtype, stage_sizes=sizes, width_divisor=divisor),
            PoseNet(dtype=dtype, stage_sizes=sizes, width_divisor=divisor))


def make_optimizer(optim_config: dict) -> optax.GradientTransformation:
    """Adam with the learning rate as an injected (checkpointed, settable) hyperparameter."""
    return optax.inject_hyperparams(optax.adam)(
        learning_rate=float(optim_config["learning_rate"]), b1=float(optim_config["b1"]), b2=float(optim_config["b2"])
    )


def create_train_state(rng, config: dict) -> TrainState:
    """Fresh parameters of both networks at the config's image size, Adam state, step 0.

    rng: a PRNG key; config: the full config dict (``data.image_size``,
    ``model``, ``optim``). ``model.pretrained`` (a torchvision resnet18 .pth)
    replaces both encoders' initial weights (:mod:`raumvo_jax.nets.convert`).
    """
    width, height = config["data"]["image_size"]
    depth_net, pose_net = make_models(config["model"])
    rng, depth_rng, pose_rng = jax.random.split(rng, 3)
    dummy = jnp.zeros((1, height, width, 3), jnp.float32)
    # Jitted: an eager Flax init dispatches (and compiles) every op one by one.
    depth_vars = jax.jit(lambda r, x: depth_net.init(r, x, train=False))(depth_rng, dummy)
    pose_vars = jax.jit(lambda r, x: pose_net.init(r, x, x, train=False))(pose_rng, dummy)
    params = {"depth": depth_vars["params"], "pose": pose_vars["params"]}
    batch_stats = {"depth": depth_vars["batch_stats"], "pose": pose_vars["batch_stats"]}
    pretrained = config["model"].get("pretrained")
    if pretrained:
        from raumvo_jax.nets.convert import load_torchvision_resnet18, encoder_variables

        weights = load_torchvision_resnet18(pretrained)
        for name, channels in (("depth", 3), ("pose", 6)):
            enc_params, enc_stats = encoder_variables(weights, num_input_channels=channels)
            params[name] = {**params[name], "encoder": enc_params}
            batch_stats[name] = {**batch_stats[name], "encoder": enc_stats}
    tx = make_optimizer(config["optim"])
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=batch_stats,
        opt_state=tx.init(params),
        rng=jax.random.key_data(rng) if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key) else rng,
        num_skipped=jnp.zeros((), jnp.int32),
        tx=tx,
    )


def learning_rate(state: TrainState) -> float:
    return float(state.opt_state.hyperparams["learning_rate"])


def set_learning_rate(state: TrainState, value: float) -> TrainState:
    """A state whose optimiser uses ``value`` from the next step on (moments untouched)."""
    hyper = dict(state.opt_state.hyperparams)
    old = hyper["learning_rate"]
    hyper["learning_rate"] = jnp.asarray(value, dtype=old.dtype)
    return state.replace(opt_state=state.opt_state._replace(hyperparams=hyper))
