"""One training run per run folder: an exclusive OS lock on ``RUN/train.lock``.

:func:`hold_run_folder` (a context manager) takes ``fcntl.flock(LOCK_EX | LOCK_NB)`` on the lock
file and writes the holder into it (pid, host, start time, as JSON); a second run on the same
folder is refused in one line naming that holder. The kernel drops a flock when its process
ends in any way (exit, exception, SIGKILL, OOM kill), so a lock can never outlive its run on one
machine. What *stale* means then: a lock file whose flock nobody holds. That is a run that ended
without its cleanup (a kill or a power cut: a normal exit removes the file); the next run takes
the lock over and says so in one line.

Several machines (NFS): Linux NFS clients turn ``flock`` into POSIX locks the server arbitrates
(NFSv4, or NFSv3 with NLM), so a run on another host is refused the same way, and the server
frees the lock of a crashed client when its lease ends (NFSv4: about 90 s). A mount with
``nolock`` or ``local_lock=flock`` keeps locks on each host, where two hosts would both "hold"
it; the holder therefore touches the file every :data:`HEARTBEAT_S` seconds, and a lock file of
another host touched less than :data:`STALE_AFTER_S` ago refuses the run even when the flock was
granted. A file system without locks at all (``ENOLCK``, ``EOPNOTSUPP``) falls back to that
check alone.

The file is removed when the run ends, and so is the run folder if the lock created it and it is
still empty (a run refused by a later check leaves no folder).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import socket
import threading
import time

from raumvo_jax._errors import UserError

__all__ = ["LOCK_NAME", "HEARTBEAT_S", "STALE_AFTER_S", "RunFolderBusy", "hold_run_folder", "read_holder"]

LOCK_NAME = "train.lock"
HEARTBEAT_S = 30.0
STALE_AFTER_S = 120.0
_NO_LOCKS = {errno.ENOLCK, errno.EOPNOTSUPP, errno.ENOSYS, errno.EINVAL}


class RunFolderBusy(UserError):
    """Another run holds the run folder (one line naming it)."""


def read_holder(path) -> dict:
    """The holder record of a lock file (``{}`` when empty or unreadable: a run killed while
    writing it)."""
    try:
        with open(path, encoding="utf-8") as f:
            record = json.loads(f.read() or "{}")
    except (OSError, ValueError):
        return {}
    return record if isinstance(record, dict) else {}


def _describe(record: dict) -> str:
    if not record:
        return "a run that left no record"
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime(record.get("started", 0)))
    return f"pid {record.get('pid')} on host {record.get('host')}, started {started}"


def _lock(fd: int) -> bool:
    """flock ``fd``: True when taken, False when the file system has no locks; BlockingIOError when held."""
    import fcntl

    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            raise BlockingIOError(exc.errno, "locked") from None
        if exc.errno in _NO_LOCKS:
            return False
        raise
    return True


def _open_locked(path: str) -> tuple[int, bool]:
    """``(fd, locked)`` of the lock file at ``path``, the flock taken on the file that is at ``path``
    now (a holder that removed it on exit between our open and our lock is retried)."""
    for _ in range(100):
        fd = os.open(path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o666)
        try:
            locked = _lock(fd)
            if os.path.samestat(os.fstat(fd), os.stat(path)):
                return fd, locked
        except FileNotFoundError:
            pass  # removed by its holder after our lock: take the next one
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)
    raise OSError(errno.EAGAIN, "the lock file keeps being replaced", path)


def _refuse_live_record(workdir: str, path: str, previous: dict, locked: bool) -> None:
    """The flock was granted (or cannot exist); refuse all the same when the file names a run that
    is evidently alive: on another host touched within :data:`STALE_AFTER_S` (locks not shared),
    or, without locks, a live pid on this host."""
    if not previous:
        return
    age = time.time() - os.stat(path).st_mtime
    here = previous.get("host") == socket.gethostname()
    if here:
        if locked or previous.get("pid") == os.getpid():
            return
        try:
            os.kill(int(previous.get("pid")), 0)
        except (OSError, TypeError, ValueError):
            return
    elif age >= STALE_AFTER_S:
        return
    why = "this file system has no locks" if not locked else "this file system does not share locks between hosts"
    raise RunFolderBusy(f"--workdir {workdir}: in use by another `raumvo train` ({_describe(previous)}; {path} "
                        f"touched {age:.0f} s ago, {why}); wait until it ends or use another --workdir")


def _heartbeat(path: str, stop: threading.Event) -> None:
    while not stop.wait(HEARTBEAT_S):
        try:
            os.utime(path)
        except OSError:
            return


def _note(line: str) -> None:
    import sys

    print(line, file=sys.stderr, flush=True)


@contextlib.contextmanager
def hold_run_folder(workdir, *, note=_note):
    """Hold ``workdir``'s lock for the block (creating the folder if needed); :class:`RunFolderBusy`
    when another run holds it. ``note(line)`` reports a lock taken over from a killed run."""
    workdir = os.fspath(workdir)
    created = not os.path.isdir(workdir)
    os.makedirs(workdir, exist_ok=True)
    path = os.path.join(workdir, LOCK_NAME)
    try:
        fd, locked = _open_locked(path)
    except BlockingIOError:
        raise RunFolderBusy(f"--workdir {workdir}: in use by another `raumvo train` ({_describe(read_holder(path))}; "
                            f"lock {path}); wait until it ends or use another --workdir") from None
    stop, mine = threading.Event(), False
    try:
        previous = read_holder(path)
        _refuse_live_record(workdir, path, previous, locked)
        if previous:
            note(f"raumvo train: note: {path}: the previous run ({_describe(previous)}) ended without "
                 f"releasing the folder (killed?); taking it over")
        record = {"pid": os.getpid(), "host": socket.gethostname(), "started": time.time()}
        os.ftruncate(fd, 0)
        os.pwrite(fd, (json.dumps(record) + "\n").encode(), 0)
        mine = True
        threading.Thread(target=_heartbeat, args=(path, stop), daemon=True, name="raumvo-lock").start()
        yield record
    finally:
        stop.set()
        if mine:
            with contextlib.suppress(OSError):
                os.unlink(path)  # before the unlock: a run waiting on this file retries on the new one
        os.close(fd)
        if created:
            with contextlib.suppress(OSError):
                os.rmdir(workdir)  # only if still empty
