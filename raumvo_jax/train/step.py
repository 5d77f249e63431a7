"""The jitted training step: ``train_step(state, batch) -> (state, metrics)``.

:func:`make_train_step(model_config, loss_config, f2f_config, phase)` (the config's ``model``,
``loss`` and ``f2f`` sections, validated by :func:`raumvo_jax.configs.load`) builds the step for phase 1
(Simple-Mono-VO: photometric + smoothness) or phase 2 (RAUM-VO: also depth
consistency and the F2F rotation loss). The batch is the dict of
docs/INTERFACES.md ("Training batches"). One step:

1. depth network on the augmented centre frame (phase 2: on all three frames,
   the sources' depths feed the consistency loss), BatchNorm in train mode;
2. pose network on the augmented pairs (t-1, t) and (t, t+1) in one call;
3. phase 2: F2F on the matches of both pairs, started from the network's
   rotation; ``f2f.adjoint`` = ``stop`` uses its rotation as a fixed target,
   ``implicit`` / ``unrolled`` differentiate through the solve;
4. losses on the un-augmented images (:func:`raumvo_jax.losses.triplet_losses`);
5. Adam update, unless the loss or any gradient is non-finite: then
   parameters, batch statistics and optimiser state stay as they were and
   ``num_skipped`` grows by one (``metrics["skipped"]`` is 1).

Data parallel: call :func:`shard_batch` / :func:`replicate` (a ``jax.sharding``
mesh over all devices, batch split on axis 0) and the same jitted step runs on
all devices with BatchNorm statistics over the global batch; over several
processes (hosts) see :mod:`raumvo_jax.train.distributed`.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
from ml_collections import FrozenConfigDict
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from raumvo_jax.geometry import so3
from raumvo_jax.losses import total_loss, triplet_losses
from raumvo_jax.nets import disparity_to_depth
from raumvo_jax.train.state import TrainState, make_models

__all__ = ["make_train_step", "make_loss_fn", "phase_weights", "make_mesh", "shard_batch", "replicate",
           "BATCH_KEYS"]

BATCH_KEYS = ("images", "images_aug", "K", "keypoints_a", "keypoints_b", "match_weights")


def phase_weights(loss_config, phase: int) -> dict:
    """Loss weights of a phase (``loss`` section): phase 1 photometric + smoothness, phase 2 all four."""
    if phase not in (1, 2):
        raise ValueError(f"phase must be 1 or 2, got {phase!r}")
    weights = {"photometric": 1.0, "smoothness": loss_config.smoothness}
    if phase == 2:
        weights["consistency"] = loss_config.consistency
        weights["rotation"] = loss_config.rotation
    return weights


def _f2f_rotation(batch, omega_network, f2f_config):
    """F2F on both pairs of every triplet: (log_rotation (B, 2, 3), rotation valid (B, 2) bool).

    f2f_config: the config's ``f2f`` section (``adjoint``, ``max_steps``, ``min_matches``, ``robust``).
    """
    from raumvo_jax.f2f import solve_matches

    b, pairs, n, _ = batch["keypoints_a"].shape
    result = solve_matches(batch["keypoints_a"].reshape(b * pairs, n, 2), batch["keypoints_b"].reshape(b * pairs, n, 2),
                           batch["match_weights"].reshape(b * pairs, n), jnp.repeat(batch["K"], pairs, axis=0),
                           so3.exp(omega_network.reshape(b * pairs, 3)), adjoint=f2f_config.adjoint,
                           max_steps=f2f_config.max_steps, min_matches=f2f_config.min_matches,
                           robust=f2f_config.robust)
    # The rotation is supervised wherever F2F's rotation is valid (finite, from >= min_matches
    # valid matches): its strict `success` also needs a well-posed translation, which would drop
    # exactly the pairs (standing still, turning on the spot) where the rotation is best
    # determined and matters most.
    return result.log_rotation.reshape(b, pairs, 3), result.rotation_valid.reshape(b, pairs)


def _check_batch(batch):
    missing = [k for k in BATCH_KEYS if k not in batch]
    if missing:
        raise ValueError(f"train_step: batch lacks {missing} (see docs/INTERFACES.md, Training batches)")
    images = batch["images"]
    if images.ndim != 5 or images.shape[1] != 3 or images.shape[-1] != 3:
        raise ValueError(f"train_step: batch 'images' must have shape (B, 3, H, W, 3), got {tuple(images.shape)}")
    if batch["images_aug"].shape != images.shape:
        raise ValueError(f"train_step: 'images_aug' {tuple(batch['images_aug'].shape)} must match 'images' "
                         f"{tuple(images.shape)}")


def make_loss_fn(model_config, loss_config, f2f_config, phase: int):
    """``loss_fn(params, batch_stats, batch, rng) -> (total, (terms, new_batch_stats))``, differentiable in params.

    The config's ``model``, ``loss`` and ``f2f`` sections (their values checked at load).
    """
    depth_net, pose_net = make_models(model_config)
    weights = phase_weights(loss_config, phase)
    min_depth, max_depth = model_config.min_depth, model_config.max_depth
    use_consistency = phase == 2 and weights["consistency"] != 0
    use_rotation = phase == 2 and weights["rotation"] != 0

    def loss_fn(params, batch_stats, batch, rng):
        images = batch["images"]
        aug = batch["images_aug"]
        b, _, h, w, c = images.shape
        depth_input = aug.reshape(b * 3, h, w, c) if use_consistency else aug[:, 1]
        disparity, depth_updates = depth_net.apply(
            {"params": params["depth"], "batch_stats": batch_stats["depth"]}, depth_input, train=True,
            mutable=["batch_stats"])
        depth = disparity_to_depth(disparity, min_depth, max_depth)
        if use_consistency:
            disparity = disparity.reshape(b, 3, h, w, 1)
            depth = depth.reshape(b, 3, h, w, 1)
            target_disparity, target_depth = disparity[:, 1], depth[:, 1]
            source_depths = jnp.stack([depth[:, 0], depth[:, 2]], axis=1)
        else:
            target_disparity, target_depth, source_depths = disparity, depth, None
        # Both pairs in one call: (t-1, t) then (t, t+1), BatchNorm over 2B pairs.
        pose_a = jnp.concatenate([aug[:, 0], aug[:, 1]], axis=0)
        pose_b = jnp.concatenate([aug[:, 1], aug[:, 2]], axis=0)
        pose_out, pose_updates = pose_net.apply(
            {"params": params["pose"], "batch_stats": batch_stats["pose"]}, pose_a, pose_b, train=True,
            mutable=["batch_stats"])
        pose_vectors = jnp.stack([pose_out[:b], pose_out[b:]], axis=1)  # (B, 2, 6)
        omega_f2f = success = None
        if use_rotation:
            omega_f2f, success = _f2f_rotation(batch, pose_vectors[..., 3:], f2f_config)
        terms = triplet_losses(images, target_disparity, target_depth, pose_vectors, batch["K"],
                               source_depths=source_depths, omega_f2f=omega_f2f, f2f_success=success,
                               stop_f2f=f2f_config.adjoint == "stop", ssim_weight=loss_config.ssim_weight,
                               automask=loss_config.automask, rng=rng)
        if success is not None:
            terms["f2f_success"] = jnp.mean(success.astype(jnp.float32))
        total = total_loss(terms, weights)
        new_stats = {"depth": depth_updates["batch_stats"], "pose": pose_updates["batch_stats"]}
        terms["pose_translation_norm"] = jnp.mean(jnp.linalg.norm(pose_vectors[..., :3], axis=-1))
        terms["pose_rotation_deg"] = jnp.rad2deg(jnp.mean(jnp.linalg.norm(pose_vectors[..., 3:], axis=-1)))
        terms["mean_depth"] = jnp.mean(target_depth)
        return total, (terms, new_stats)

    return loss_fn


def make_train_step(model_config, loss_config, f2f_config, phase: int, *, jit: bool = True):
    """The step of a phase: ``train_step(state, batch) -> (state, metrics)`` (jitted, state donated).

    model_config, loss_config, f2f_config: the config's ``model``, ``loss`` and ``f2f``
    sections. metrics: float32 scalars ``loss``, each loss term, ``grad_norm``,
    ``skipped`` (1.0 when the update was skipped), ``learning_rate``.
    The sections travel frozen as static arguments of one jitted function, so jax's own
    cache gives a resumed run (or another test) in the same process the compiled step of
    equal sections.
    """
    phase_weights(loss_config, phase)  # a bad phase: the error now, not at the first call
    sections = {"model": FrozenConfigDict(model_config), "loss": FrozenConfigDict(loss_config),
                "f2f": FrozenConfigDict(f2f_config), "phase": phase}
    return functools.partial(_jitted_train_step if jit else _train_step, **sections)


def _train_step(state: TrainState, batch, *, model, loss, f2f, phase):
    """One step (the module docstring); ``model``, ``loss``, ``f2f``: frozen config sections."""
    return _step(make_loss_fn(model, loss, f2f, phase), state, batch)


_jitted_train_step = jax.jit(_train_step, static_argnames=("model", "loss", "f2f", "phase"), donate_argnums=0)


def _step(loss_fn, state: TrainState, batch):
    _check_batch(batch)
    rng, step_rng = jax.random.split(jax.random.wrap_key_data(state.rng))
    grad_fn = jax.value_and_grad(loss_fn, has_aux=True)
    (loss, (terms, new_stats)), grads = grad_fn(state.params, state.batch_stats, batch, step_rng)
    grad_norm = optax.tree.norm(grads)
    finite = jnp.isfinite(loss) & jnp.isfinite(grad_norm)
    # Zero the gradients before the update so that NaN cannot reach Adam's moments, then select.
    safe_grads = jax.tree_util.tree_map(lambda g: jnp.where(finite, g, jnp.zeros_like(g)), grads)
    updates, new_opt_state = state.tx.update(safe_grads, state.opt_state, state.params)
    new_params = optax.apply_updates(state.params, updates)
    keep = lambda new, old: jax.tree_util.tree_map(lambda n, o: jnp.where(finite, n, o), new, old)  # noqa: E731
    new_state = state.replace(
        step=state.step + 1,
        params=keep(new_params, state.params),
        batch_stats=keep(new_stats, state.batch_stats),
        opt_state=keep(new_opt_state, state.opt_state),
        rng=jax.random.key_data(rng),
        num_skipped=state.num_skipped + jnp.where(finite, 0, 1).astype(state.num_skipped.dtype),
    )
    metrics = {k: jnp.asarray(v, jnp.float32) for k, v in terms.items()}
    metrics.update(loss=jnp.asarray(loss, jnp.float32), grad_norm=jnp.asarray(grad_norm, jnp.float32),
                   skipped=jnp.where(finite, 0.0, 1.0).astype(jnp.float32),
                   learning_rate=jnp.asarray(state.opt_state.hyperparams["learning_rate"], jnp.float32))
    return new_state, metrics


def make_mesh(devices=None) -> Mesh:
    """A 1-D ``("data",)`` mesh over the given devices (default: ``jax.devices()``, every
    device of every process: the local ones in a single-process run)."""
    devices = np.asarray(jax.devices() if devices is None else devices)
    return Mesh(devices, ("data",))


def shard_batch(batch: dict, mesh: Mesh) -> dict:
    """Put this process's part of a batch on the mesh, split along axis 0.

    Single process: ``batch`` is the global batch (B must divide by the device count).
    Several processes (:mod:`raumvo_jax.train.distributed`): ``batch`` is this process's
    ``B / process_count`` rows and the global array is assembled from every process's part
    (``jax.make_array_from_process_local_data``: no data crosses hosts).
    """
    local = [d for d in mesh.devices.flat if d.process_index == jax.process_index()]
    out = {}
    for key, value in batch.items():
        value = np.asarray(value)
        if value.shape[0] % len(local):
            raise ValueError(f"batch size {value.shape[0]} does not divide over {len(local)} devices")
        sharding = NamedSharding(mesh, PartitionSpec("data", *([None] * (value.ndim - 1))))
        if jax.process_count() == 1:
            out[key] = jax.device_put(value, sharding)
        else:
            out[key] = jax.make_array_from_process_local_data(sharding, value)
    return out


def replicate(tree, mesh: Mesh):
    """Copy a pytree (a train state) to every device of the mesh.

    Over several processes every process must pass the same values (a state created from
    the same seed, or restored from the same checkpoint); each places its own devices' copies.
    """
    sharding = NamedSharding(mesh, PartitionSpec())
    if jax.process_count() == 1:
        return jax.device_put(tree, sharding)
    from raumvo_jax.train.distributed import host_value

    def one(x):
        if isinstance(x, jax.Array) and jnp.issubdtype(x.dtype, jax.dtypes.prng_key):
            return jax.random.wrap_key_data(one(jax.random.key_data(x)), impl=jax.random.key_impl(x))
        value = np.asarray(host_value(x))
        return jax.make_array_from_callback(value.shape, sharding, lambda index: value[index])

    return jax.tree_util.tree_map(one, tree)
