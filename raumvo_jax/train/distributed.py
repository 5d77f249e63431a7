"""Several processes (hosts), one training run: ``jax.distributed`` set-up and the per-process view.

One process per host (or per GPU), all running the same ``raumvo train`` command. Call
:func:`initialize` first (``raumvo train --distributed`` does): it calls
``jax.distributed.initialize`` with the coordinator given as arguments or found by JAX itself
(``JAX_COORDINATOR_ADDRESS``, ``JAX_NUM_PROCESSES``, ``JAX_PROCESS_ID``, or a SLURM / Cloud TPU /
Kubernetes cluster), and on CPU selects the gloo collectives so that CPU processes can reduce
across each other. After it, ``jax.devices()`` lists every process's devices: the training mesh
(:func:`raumvo_jax.train.step.make_mesh`) spans all of them, each process loads
:func:`process_batch_size` triplets of every global batch with its own sampler seed
(:func:`process_seed`), and :func:`raumvo_jax.train.step.shard_batch` assembles the global batch
from the processes' parts without moving data between hosts. Only the primary process
(:func:`is_primary`) writes logs, the run config and plots; every process takes part in the
orbax checkpoints (orbax coordinates them).

With a single process every function here is the identity of the single-host path: the
same run, bit for bit.
"""

from __future__ import annotations

import jax
import numpy as np

__all__ = ["initialize", "is_primary", "process_batch_size", "process_seed", "host_value", "barrier",
           "broadcast_from_primary"]


def initialize(coordinator_address: str | None = None, num_processes: int | None = None,
               process_id: int | None = None) -> None:
    """Join the run's processes (``jax.distributed.initialize``); a no-op when already joined.

    Must run before anything touches a JAX device. Arguments left ``None`` are found by JAX
    (environment variables or the cluster manager).
    """
    if jax.distributed.is_initialized():
        return
    try:
        # CPU processes reduce across each other only through an explicit collectives backend
        # (the setting concerns the CPU backend alone: harmless beside GPUs).
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(coordinator_address=coordinator_address, num_processes=num_processes,
                                   process_id=process_id)
    except (RuntimeError, ValueError) as exc:
        raise RuntimeError(f"jax.distributed.initialize failed ({exc}); give the coordinator with "
                           "JAX_COORDINATOR_ADDRESS=host:port, JAX_NUM_PROCESSES and JAX_PROCESS_ID") from exc


def is_primary() -> bool:
    """True on the process that writes logs, configs and plots (process 0)."""
    return jax.process_index() == 0


def process_batch_size(global_batch_size: int) -> int:
    """Triplets this process loads of each global batch (the global batch split evenly)."""
    count = jax.process_count()
    if global_batch_size % count:
        raise ValueError(f"batch size {global_batch_size} does not divide over {count} processes")
    return global_batch_size // count


def process_seed(seed: int) -> int:
    """The sampler seed of this process: ``seed`` itself on process 0 (and in a single-process
    run), a distinct deterministic seed on every other process (so resume stays exact)."""
    return int(seed) + 1_000_003 * jax.process_index()


def host_value(tree):
    """numpy copies of a pytree of (replicated) arrays on this host.

    ``jax.device_get`` cannot fetch an array that spans other processes' devices; for the
    replicated arrays of a training state every shard is the whole value, so this process's
    first shard is read instead.
    """
    def one(x):
        if isinstance(x, jax.Array) and not x.is_fully_addressable:
            if not x.sharding.is_fully_replicated:
                raise ValueError(f"host_value needs a replicated array, got sharding {x.sharding}")
            return np.asarray(x.addressable_data(0))
        return jax.device_get(x)

    return jax.tree_util.tree_map(one, tree)


def barrier(name: str) -> None:
    """Wait for every process at ``name`` (nothing to wait for in a single-process run)."""
    if jax.process_count() > 1:
        from jax.experimental import multihost_utils

        multihost_utils.sync_global_devices(name)


def broadcast_from_primary(value: float | None) -> float | None:
    """The primary process's ``value`` on every process (``None`` travels as NaN)."""
    if jax.process_count() == 1:
        return value
    from jax.experimental import multihost_utils

    x = np.float64(np.nan if value is None else value)
    y = float(multihost_utils.broadcast_one_to_all(x))
    return None if np.isnan(y) else y
