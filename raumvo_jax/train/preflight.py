"""What a run of a config needs, checked before it writes anything: :func:`check_run`.

Batches: ``train.batch_size`` at most ``train.samples_per_epoch`` (else an epoch has no batch).
Memory: :func:`check_memory`.

The bound is a lower one, counted from arrays a training step cannot do without, so that it
never refuses a run that would fit (a refused run names the keys to change):

- device, per sample and input pixel: the batch's ``images`` and ``images_aug`` (3 frames x 3
  channels x float32 each: 72 bytes) and the depth encoder's first convolution output kept for
  the backward pass (``64 / model.width_divisor`` channels at half size, float32: ``64 / d`` bytes);
- host: one batch of the loader (uint8 frames, float32 ``images`` and ``images_aug``: 81 bytes).

The step's real peak is several times that (the other activations, the warped sources of every
scale); docs/notes/issue-22-errors.md gives the numbers.
"""

from __future__ import annotations

from raumvo_jax._errors import UserError
from raumvo_jax.data._cli import host_memory  # the one reading of the machine's memory (synth's check too)

__all__ = ["step_bytes", "host_bytes", "device_memory", "check_memory", "check_run"]

_GIB = float(2 ** 30)


def step_bytes(config) -> int:
    """A lower bound of the device bytes of one training step of ``config`` (see the module docstring)."""
    w, h = config.data.image_size
    return int(config.train.batch_size * w * h * (72 + 64 / config.model.width_divisor))


def host_bytes(config) -> int:
    """A lower bound of the host bytes of one loader batch of ``config``."""
    w, h = config.data.image_size
    return int(config.train.batch_size * w * h * 81)


def device_memory() -> tuple[str, int | None]:
    """``(name, bytes)`` of the first local accelerator's memory; on CPU the host's memory."""
    import jax

    device = jax.local_devices()[0]
    stats = None
    try:
        stats = device.memory_stats()
    except Exception:  # noqa: BLE001 (backends without memory statistics)
        stats = None
    if stats and stats.get("bytes_limit"):
        return f"{device.platform} device", int(stats["bytes_limit"])
    return "host", host_memory()


def check_memory(config, source: str = "config") -> None:
    """:class:`UserError` naming ``data.image_size``, ``train.batch_size`` and ``source`` (the
    config's file) when one training step cannot fit the machine's memory."""
    w, h = config.data.image_size
    batch = config.train.batch_size
    for need, (where, have) in ((host_bytes(config), ("host", host_memory())), (step_bytes(config), device_memory())):
        if have is not None and need > have:
            raise UserError(f"{source}: data.image_size [{w}, {h}] with train.batch_size {batch} needs at least "
                            f"{need / _GIB:.1f} GiB for one training step, the {where} has {have / _GIB:.1f} GiB; "
                            f"lower data.image_size or train.batch_size")


def check_run(config, source: str = "config") -> None:
    """Everything :mod:`raumvo_jax.train` would find too late in ``config`` (whose file is ``source``),
    as one :class:`UserError` line naming the keys and the file."""
    batch, samples = config.train.batch_size, config.train.samples_per_epoch
    if batch > samples:
        raise UserError(f"{source}: train.batch_size: must be <= train.samples_per_epoch {samples} "
                        f"(an epoch of whole batches), got {batch}")
    check_memory(config, source)
