"""Named instants of a training run where a test can act, e.g. kill it (tests/test_train_crash.py).

The loop and the checkpoint writer call :func:`crash_point` with an event name at the instants
where a kill is most likely to leave something half done (a step taken but not logged, a log
line half written, a checkpoint being written or just committed, a best checkpoint saved before
``latest``, ...). A normal run has no hook: :func:`crash_point` then returns at once. A test
harness installs one with :func:`set_hook` (the crash test's runner kills its process with
SIGKILL at the ``n``-th occurrence of an event, or lists every event of a run).
"""

from __future__ import annotations

from typing import Callable

__all__ = ["Hook", "crash_point", "set_hook"]

Hook = Callable[[str, "Callable[[], None] | None"], None]
"""``hook(event, before_kill)``: called at each instant; ``before_kill`` (or None) is what the
caller would have half done at that instant (e.g. write half of a log line): a hook that kills
the process calls it first."""

_hook: Hook | None = None


def set_hook(hook: Hook | None) -> Hook | None:
    """Install ``hook`` (None: none) for every later :func:`crash_point` of this process; returns the previous one."""
    global _hook
    previous, _hook = _hook, hook
    return previous


def crash_point(event: str, before_kill: Callable[[], None] | None = None) -> None:
    """Tell the installed hook (if any) that the run is at the instant ``event``.

    ``before_kill``: what a kill at this instant leaves half done (see :data:`Hook`).
    """
    if _hook is not None:
        _hook(event, before_kill)
