"""Named instants of a training run where a test can kill it (tests/test_train_crash.py).

The loop and the checkpoint writer call :func:`crash_point` with an event name at the instants
where a kill is most likely to leave something half done (a step taken but not logged, a log
line half written, a checkpoint being written or just committed, a best checkpoint saved before
``latest``, ...). Two environment variables, read here only, make those instants usable by a test:

- ``RAUMVO_CRASH_AT=<event>:<n>``: the process kills itself with SIGKILL (no cleanup, no
  ``finally``, no flush: as ``kill -9`` or a power cut) at the ``n``-th occurrence (from 1) of
  ``event`` in this process;
- ``RAUMVO_CRASH_TRACE=<file>``: each occurrence's event name is appended to ``file``, one a line
  (how the test lists every instant of an uninterrupted run).

Neither is set in a normal run: :func:`crash_point` then returns at once.
"""

from __future__ import annotations

import functools
import os
import signal
from typing import Callable

__all__ = ["ENV_AT", "ENV_TRACE", "crash_point"]

ENV_AT = "RAUMVO_CRASH_AT"
ENV_TRACE = "RAUMVO_CRASH_TRACE"

_counts: dict[str, int] = {}


@functools.cache
def _settings() -> tuple[tuple[str, int] | None, str | None]:
    """``((event, n) or None, trace file or None)`` from the environment (read once per process)."""
    at = os.environ.get(ENV_AT) or None
    target = None
    if at is not None:
        event, _, n = at.rpartition(":")
        if not event or not n.isdigit() or int(n) < 1:
            raise ValueError(f"environment variable {ENV_AT}={at!r}: expected <event>:<n> with n >= 1")
        target = (event, int(n))
    return target, os.environ.get(ENV_TRACE) or None


def crash_point(event: str, before_kill: Callable[[], None] | None = None) -> None:
    """Count an occurrence of ``event``; SIGKILL this process if it is the one ``RAUMVO_CRASH_AT`` names.

    ``before_kill`` runs just before the kill (and only then): how a caller simulates a kill in
    the middle of an operation, e.g. after half of a log line reached the file.
    """
    target, trace = _settings()
    if target is None and trace is None:
        return
    _counts[event] = n = _counts.get(event, 0) + 1
    if trace is not None:
        with open(trace, "a") as f:
            f.write(event + "\n")
    if target == (event, n):
        if before_kill is not None:
            before_kill()
        os.kill(os.getpid(), signal.SIGKILL)
