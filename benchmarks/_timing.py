"""The one timer of the benchmarks: median CPU and wall seconds of repeated calls.

CPU time (``time.process_time``, user + sys of this process) is the figure to compare on a
shared machine (wall time counts the neighbours); both are returned.
"""

from __future__ import annotations

import statistics
import time

import jax


def median_times(fn, args, repeats: int, *, warmup: bool = True) -> tuple[float, float]:
    """``(median CPU s, median wall s)`` of ``repeats`` calls ``fn(*args)``, each waited for.

    ``warmup``: one untimed call first (compilation, first-touch of buffers).
    """
    if warmup:
        jax.block_until_ready(fn(*args))
    cpu, wall = [], []
    for _ in range(repeats):
        c, w = time.process_time(), time.perf_counter()
        jax.block_until_ready(fn(*args))
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return statistics.median(cpu), statistics.median(wall)
