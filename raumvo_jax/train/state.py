"""Train state of both networks (the flax imagenet example's ``create_train_state``).

``TrainState`` is a pytree: ``step`` (int32), ``params`` and ``batch_stats``
(dicts ``{"depth": ..., "pose": ...}``), ``opt_state``
(:class:`raumvo_jax.train.plateau.PlateauState`: Adam wrapped in ``inject_hyperparams``,
so the learning rate lives in the state, and the learning-rate plateau's state, all
checkpointed with it), ``rng`` (a uint32 PRNG key array), ``num_skipped`` (updates
skipped for a non-finite loss or gradient). ``tx`` is static.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import numpy as np

from raumvo_jax.nets import DepthNet, PoseNet
from raumvo_jax.nets.pose import POSE_OUTPUT_SCALE
from raumvo_jax.train.plateau import PlateauAdam

__all__ = ["TrainState", "create_train_state", "abstract_train_state", "make_models", "make_optimizer", "set_learning_rate",
           "learning_rate", "compute_dtype", "conv_backend", "choose_conv_backend"]


class TrainState(flax.struct.PyTreeNode):
    step: jax.Array
    params: Any
    batch_stats: Any
    opt_state: Any
    rng: jax.Array
    num_skipped: jax.Array
    tx: PlateauAdam = flax.struct.field(pytree_node=False)


def compute_dtype(model_config: dict):
    names = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}
    name = model_config.get("dtype", "float32")
    if name not in names:
        raise ValueError(f"config model.dtype must be one of {sorted(names)}, got {name!r}")
    return names[name]


def conv_backend(model_config: dict) -> str:
    """The convolutions ``model.conv_backend`` picks here: "xla" or "onednn" (see :func:`choose_conv_backend`)."""
    return choose_conv_backend(model_config)[0]


def choose_conv_backend(model_config: dict) -> tuple[str, str]:
    """``(backend, why)``: the convolutions of the config's ``model.conv_backend``, checked usable here.

    "xla" (a plain dict without the key): ``flax.linen.Conv`` as it is. "onednn": the CPU plugin
    :mod:`raumvo_jax.nets.onednn`, whose custom calls are built now (cached, once per
    machine), so that a missing oneDNN or compiler is one clear ValueError before any work
    starts; it needs ``model.dtype`` float32. "auto": "onednn"
    where it can run (float32, JAX's default backend the CPU, oneDNN's library and a C++
    compiler present), else "xla"; ``why`` says which and why, in one line for the run's log.
    """
    names = ("auto", "xla", "onednn")
    name = model_config.get("conv_backend", "xla")
    if name not in names:
        raise ValueError(f"config model.conv_backend must be one of {list(names)}, got {name!r}")
    if name == "xla":
        return "xla", "model.conv_backend='xla'"
    float32 = compute_dtype(model_config) == jnp.float32
    if name == "onednn" and not float32:
        raise ValueError(f"config model.conv_backend='onednn' needs model.dtype 'float32', "
                         f"got {model_config.get('dtype')!r}")
    if name == "auto" and not float32:
        dtype = model_config.get("dtype")
        return "xla", f"model.conv_backend='auto': oneDNN's convolutions need float32, model.dtype is {dtype!r}"
    if name == "auto" and jax.default_backend() != "cpu":
        return "xla", f"model.conv_backend='auto': XLA's convolutions on {jax.default_backend()}"
    from raumvo_jax.nets import onednn  # the plugin: imported only when it may be chosen

    try:
        onednn.register()
    except onednn.OneDNNUnavailable as exc:
        if name == "auto":
            reason = str(exc).splitlines()[0]
            return "xla", f"model.conv_backend='auto': XLA's convolutions, oneDNN's cannot run here ({reason})"
        raise ValueError(f"config model.conv_backend={name!r}: {exc}") from exc
    return "onednn", f"model.conv_backend={name!r}: oneDNN's convolutions on the CPU"


def make_models(model_config: dict, *, xla_convolutions: bool = False):
    """``(DepthNet, PoseNet)`` modules for a config's ``model`` section.

    The one place where ``model.conv_backend`` becomes the networks' ``conv`` field: the
    networks' default ``flax.linen.Conv`` for "xla", :data:`raumvo_jax.nets.onednn.OneDNNConv`
    for "onednn". ``xla_convolutions``: XLA's convolutions whatever ``model.conv_backend`` says.
    The convolution changes no parameter and no value beyond float32 rounding, so shapes and
    inference of a run trained with "onednn" need no oneDNN.
    """
    dtype = compute_dtype(model_config)
    options = {"dtype": dtype, "stage_sizes": tuple(model_config.get("encoder_blocks", (2, 2, 2, 2))),
               "width_divisor": int(model_config.get("width_divisor", 1))}
    if not xla_convolutions and conv_backend(model_config) == "onednn":
        from raumvo_jax.nets.onednn import OneDNNConv

        options["conv"] = OneDNNConv
    return (DepthNet(**options),
            PoseNet(**options,
                    translation_scale=float(model_config.get("pose_translation_scale", POSE_OUTPUT_SCALE)),
                    rotation_scale=float(model_config.get("pose_rotation_scale", POSE_OUTPUT_SCALE))))


def make_optimizer(optim_config) -> PlateauAdam:
    """Adam with the learning rate a value of its state, and the learning-rate plateau rule.

    optim_config: the config's ``optim`` section (``learning_rate``, ``b1``, ``b2``,
    ``plateau_factor``, ``plateau_patience``). Equal settings give equal (hashable) objects:
    ``tx`` is a static field of :class:`TrainState`, so jit reuses its compiled steps.
    """
    return PlateauAdam(learning_rate=optim_config.learning_rate, b1=optim_config.b1, b2=optim_config.b2,
                       factor=optim_config.plateau_factor, patience=optim_config.plateau_patience)


def create_train_state(rng, model_config, optim_config, image_size) -> TrainState:
    """Fresh parameters of both networks at ``image_size``, Adam state, step 0.

    rng: a PRNG key; model_config / optim_config: the config's ``model`` and ``optim``
    sections; image_size: (W, H) pixels of the network input (``data.image_size``).
    ``model.pretrained`` (a torchvision resnet18 .pth) replaces both encoders' initial
    weights (:mod:`raumvo_jax.nets.convert`).
    """
    width, height = image_size
    depth_net, pose_net = make_models(model_config)
    if jnp.issubdtype(rng.dtype, jax.dtypes.prng_key):
        rng = jax.random.key_data(rng)
    rng = jnp.asarray(rng, jnp.uint32)
    dummy = jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32)
    key = jax.random.key(0)
    depth_vars = host_init(jax.eval_shape(lambda x: depth_net.init(key, x, train=False), dummy), rng, 1)
    pose_vars = host_init(jax.eval_shape(lambda x: pose_net.init(key, x, x, train=False), dummy), rng, 2)
    params = {"depth": depth_vars["params"], "pose": pose_vars["params"]}
    if model_config.pose_zero_init:
        # The last pose layer starts at zero: the first motions are the identity, so the
        # photometric loss gives the depth no gradient until the pose network has moved
        # (a random initial motion otherwise pushes every depth far away, towards the
        # static-scene minimum, before the translation has learnt a direction).
        decoder = dict(params["pose"]["decoder"])
        decoder["pose_2"] = {k: jnp.zeros_like(v) for k, v in decoder["pose_2"].items()}
        params["pose"] = {**params["pose"], "decoder": decoder}
    batch_stats = {"depth": depth_vars["batch_stats"], "pose": pose_vars["batch_stats"]}
    pretrained = model_config.pretrained
    if pretrained:
        from raumvo_jax.nets.convert import load_torchvision_resnet18, encoder_variables

        weights = load_torchvision_resnet18(pretrained)
        for name, channels in (("depth", 3), ("pose", 6)):
            enc_params, enc_stats = encoder_variables(weights, num_input_channels=channels)
            params[name] = {**params[name], "encoder": enc_params}
            batch_stats[name] = {**batch_stats[name], "encoder": enc_stats}
    tx = make_optimizer(optim_config)
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=batch_stats,
        opt_state=tx.init(params),
        rng=rng,
        num_skipped=jnp.zeros((), jnp.int32),
        tx=tx,
    )


def abstract_train_state(model_config, optim_config, image_size) -> TrainState:
    """The :class:`TrainState` of :func:`create_train_state` as ``jax.ShapeDtypeStruct`` leaves (no values).

    The restore target of a checkpoint (:func:`raumvo_jax.train.checkpoint.restore_checkpoint`).
    """
    width, height = image_size
    depth_net, pose_net = make_models(model_config, xla_convolutions=True)  # shapes only
    dummy = jax.ShapeDtypeStruct((1, height, width, 3), jnp.float32)
    key = jax.random.key(0)
    depth_vars = jax.eval_shape(lambda x: depth_net.init(key, x, train=False), dummy)
    pose_vars = jax.eval_shape(lambda x: pose_net.init(key, x, x, train=False), dummy)
    params = {"depth": depth_vars["params"], "pose": pose_vars["params"]}
    tx = make_optimizer(optim_config)
    scalar = jax.ShapeDtypeStruct((), jnp.int32)
    return TrainState(step=scalar, params=params,
                      batch_stats={"depth": depth_vars["batch_stats"], "pose": pose_vars["batch_stats"]},
                      opt_state=jax.eval_shape(tx.init, params), rng=jax.ShapeDtypeStruct((2,), jnp.uint32),
                      num_skipped=scalar, tx=tx)


def host_init(abstract_variables, rng, stream: int):
    """Initial values for the shapes of ``abstract_variables``, drawn with numpy on the host.

    Flax's initialisers under ``jit`` cost minutes of XLA compilation on a CPU (one threefry
    per parameter) and seconds per op eagerly; drawing the same distributions with numpy is
    instant: convolution kernels lecun-normal (Flax's default: truncated normal, variance
    1 / fan_in), biases 0, BatchNorm scale 1 / bias 0, running mean 0 / variance 1.
    Deterministic in (rng key data, stream).
    """
    seed = [int(v) for v in np.asarray(jax.device_get(rng)).ravel()] + [int(stream)]
    generator = np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))

    def init(path, leaf):
        name = getattr(path[-1], "key", str(path[-1]))
        shape, dtype = leaf.shape, leaf.dtype
        if name == "kernel":
            fan_in = int(np.prod(shape[:-1]))
            # truncated to 2 std, rescaled so the variance is 1 / fan_in (jax's variance_scaling)
            std = np.sqrt(1.0 / fan_in) / 0.87962566103423978
            values = generator.standard_normal(shape)
            bad = np.abs(values) > 2
            while bad.any():
                values[bad] = generator.standard_normal(int(bad.sum()))
                bad = np.abs(values) > 2
            return jnp.asarray(values * std, dtype)
        if name in ("scale", "var"):
            return jnp.ones(shape, dtype)
        if name in ("bias", "mean"):
            return jnp.zeros(shape, dtype)
        raise ValueError(f"host_init: no initialiser for parameter {jax.tree_util.keystr(path)}")

    return jax.tree_util.tree_map_with_path(init, abstract_variables)


def learning_rate(state: TrainState) -> float:
    from raumvo_jax.train.distributed import host_value

    return float(host_value(state.opt_state.hyperparams["learning_rate"]))


def set_learning_rate(state: TrainState, value: float) -> TrainState:
    """A state whose optimiser uses ``value`` from the next step on (moments untouched)."""
    inner = state.opt_state.inner
    hyper = dict(inner.hyperparams)
    hyper["learning_rate"] = jnp.asarray(value, dtype=hyper["learning_rate"].dtype)
    return state.replace(opt_state=state.opt_state._replace(inner=inner._replace(hyperparams=hyper)))
