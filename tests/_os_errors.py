"""OS errors on outputs without privileges: a full disk, and whether mode bits are enforced.

A full disk:

``RLIMIT_FSIZE`` makes a write past the limit fail with ``EFBIG`` ("File too large") as a full
disk fails with ``ENOSPC``: the same ``OSError`` path through the writers, with no mount or root
needed. ``SIGXFSZ`` is ignored so the write returns the error instead of killing the process.
The limit is set in a child process only, never in the test process.

Permissions: root (or a process with ``CAP_DAC_OVERRIDE``) writes into a read-only folder, so
permission tests skip where :func:`permissions_enforced` finds that, with the reason.
"""

from __future__ import annotations

import os
import pathlib
import subprocess
import sys
import tempfile
import textwrap

REPO = pathlib.Path(__file__).resolve().parents[1]

_PREFIX = textwrap.dedent(
    """
    import resource, signal, sys
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (int(sys.argv[1]), resource.RLIM_INFINITY))
    sys.argv = sys.argv[1:]
    """
)


def run_with_file_size_limit(limit: int, code: str, *args, cwd=None) -> subprocess.CompletedProcess:
    """Run ``code`` (``sys.argv[1:]`` = ``args``) in a fresh Python whose files stop at ``limit`` bytes."""
    path = os.pathsep.join(p for p in (str(REPO), os.environ.get("PYTHONPATH")) if p)
    env = {**os.environ, "PYTHONPATH": path, "RAUMVO_DEBUG": ""}
    return subprocess.run([sys.executable, "-c", _PREFIX + textwrap.dedent(code), str(limit), *map(str, args)],
                          capture_output=True, text=True, env=env, cwd=cwd, timeout=300)


CLI = "from raumvo_jax.cli import main\nsys.exit(main(sys.argv[1:]))\n"
"""``code`` for :func:`run_with_file_size_limit` that runs ``raumvo ARGS``."""


def permissions_enforced() -> bool:
    """Whether this process is refused a file in a mode-0555 folder (False as root)."""
    with tempfile.TemporaryDirectory() as folder:
        os.chmod(folder, 0o555)
        try:
            open(os.path.join(folder, "probe"), "w").close()
        except PermissionError:
            return True
        finally:
            os.chmod(folder, 0o755)
        return False


NO_PERMISSIONS = "this process writes into read-only folders (root or CAP_DAC_OVERRIDE): mode bits are not enforced"
