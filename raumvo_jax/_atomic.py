"""Atomic file writes: the one place the project writes a file that must never be half written.

A reader sees either the old file or the complete new one: the data goes to a temporary file in
the same folder (same file system, so the rename is atomic), is flushed and fsynced, and only then
``os.replace``-d onto the final name. On any error the temporary file is removed and the error
propagates.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile

__all__ = ["atomic_path", "atomic_write_text", "atomic_write_json", "json_default"]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; on normal exit it replaces ``path``.

    For writers that need a file name (``savefig``, ``np.savez``): write to the yielded path.
    ``suffix`` lets such writers see the extension they expect. Creates the folder if needed.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)


def json_default(x):
    """``json.dumps(default=...)`` for numpy scalars and arrays (as Python numbers and lists)."""
    import numpy as np

    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def atomic_write_json(path: str | os.PathLike, obj, **dump_kwargs) -> None:
    """Write ``obj`` as indented, key-sorted JSON (plus a newline) to ``path`` atomically;
    numpy scalars and arrays are written as numbers and lists (:func:`json_default`)."""
    kwargs = {"indent": 2, "sort_keys": True, "default": json_default, **dump_kwargs}
    atomic_write_text(path, json.dumps(obj, **kwargs) + "\n")
