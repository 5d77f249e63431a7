"""The crash test's hook for :mod:`raumvo_jax.train.crash_points` (installed by its runner, tests/test_train_crash.py).

``kill_hook(at, trace)``: a hook that SIGKILLs this process (no cleanup, no ``finally``, no flush:
as ``kill -9`` or a power cut) at the ``n``-th occurrence (from 1) of ``event`` in this process,
``at`` being ``"<event>:<n>"`` (or None: no kill), and appends each occurrence's event name to
the file ``trace`` (or None), one a line: how the test lists every instant of an uninterrupted run.
"""

from __future__ import annotations

import os
import signal


def parse_point(at: str) -> tuple[str, int]:
    """``"<event>:<n>"`` -> ``(event, n)``; ValueError (one line) for anything else."""
    event, _, n = at.rpartition(":")
    if not event or not n.isdigit() or int(n) < 1:
        raise ValueError(f"kill point {at!r}: expected <event>:<n> with n >= 1")
    return event, int(n)


def kill_hook(at: str | None, trace: str | None):
    target = parse_point(at) if at else None
    counts: dict[str, int] = {}

    def hook(event, before_kill):
        counts[event] = n = counts.get(event, 0) + 1
        if trace:
            with open(trace, "a") as f:
                f.write(event + "\n")
        if target == (event, n):
            if before_kill is not None:
                before_kill()
            os.kill(os.getpid(), signal.SIGKILL)

    return hook
