"""Argument checks shared by the geometry functions.

Shapes are static under ``jit``, so every check here runs at trace time and
raises before any computation. Value checks (finiteness) only run on concrete
arrays: inside a traced function values are unknown and are left alone.

JAX is not imported here: until some module has imported it no argument can be
a JAX array or tracer, so numpy callers (``raumvo evaluate``) never load it.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import numpy as np


def _jax():
    """The ``jax`` module if anything imported it, else None (then no JAX array exists)."""
    return sys.modules.get("jax")


def namespace(*arrays):
    """``jax.numpy`` if any argument is a JAX array or tracer, else ``numpy``.

    Lets one implementation serve float64 numpy evaluation code and jitted,
    differentiated JAX code.
    """
    jax = _jax()
    if jax is not None:
        for a in arrays:
            if isinstance(a, jax.Array):
                return jax.numpy
    return np


def asarray(x, xp):
    if xp is np:
        return np.asarray(x, dtype=np.result_type(x, np.float32)) if not isinstance(x, np.ndarray) else x
    return xp.asarray(x)


def _fmt(shape: Sequence) -> str:
    return "(" + ", ".join(str(s) for s in shape) + ("," if len(shape) == 1 else "") + ")"


def check_trailing(func: str, name: str, x, trailing: Sequence[int], *, batch: str = "...") -> None:
    """Raise ``ValueError`` unless ``x.shape`` ends with ``trailing``.

    ``-1`` in ``trailing`` matches any size. ``batch`` names the leading axes
    in the message and fixes their number: ``"..."`` allows any number, ``""``
    none, ``"B"`` exactly one, ``"B, H, W"`` exactly three.
    """
    shape = tuple(np.shape(x))
    trailing = tuple(trailing)
    lead = [b.strip() for b in batch.split(",") if b.strip()]
    dims = lead + ["N" if t == -1 else str(t) for t in trailing]
    nbatch = len(shape) - len(trailing)
    ok = nbatch >= 0 and all(t == -1 or s == t for s, t in zip(shape[nbatch:], trailing))
    if batch != "...":
        ok = ok and nbatch == len(lead)
    if not ok:
        raise ValueError(f"{func}: argument '{name}' must have shape ({', '.join(dims)}), got {_fmt(shape)}")


def check_same_batch(func: str, names: Sequence[str], shapes: Sequence[Sequence[int]]) -> None:
    """Raise unless all the given batch shapes are equal."""
    first = tuple(shapes[0])
    for n, s in zip(names[1:], shapes[1:]):
        if tuple(s) != first:
            raise ValueError(
                f"{func}: batch shapes differ: '{names[0]}' has {_fmt(first)}, '{n}' has {_fmt(tuple(s))}"
            )


def is_concrete(x) -> bool:
    jax = _jax()
    return jax is None or not isinstance(x, jax.core.Tracer)


def check_finite(func: str, name: str, x) -> None:
    """Raise ``ValueError`` if a concrete ``x`` holds NaN or infinity."""
    if is_concrete(x):
        arr = np.asarray(x)
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{func}: argument '{name}' must be finite, got {arr.tolist()}")
