"""Atomic file writes: the one place the project writes a file that must never be half written.

A reader sees either the old file or the complete new one: the data goes to a temporary file in
the same folder (same file system, so the rename is atomic), is flushed and fsynced, and only then
``os.replace``-d onto the final name. On any error the temporary file is removed and the error
propagates.

Permissions: the temporary file is created with ``os.open(..., O_CREAT | O_EXCL, 0o666)`` and a
temporary folder with ``os.mkdir(..., 0o777)``, so the kernel applies the user's umask (and a
folder's default ACL) exactly as for ``open(path, "w")`` / ``os.mkdir``: 0644 files and 0755
folders under umask 022, 0664 / 0775 under 002. ``tempfile.mkstemp`` / ``mkdtemp`` would give
0600 / 0700 whatever the umask. The umask is never read or set, so there is no window in which
another thread creates a file under a temporary umask (``os.umask`` can only be read by setting it).

OS errors (a parent that is a file, no write permission, a full disk) propagate as ``OSError``
whose ``filename`` is the final path the caller asked for, never the temporary name, so
``raumvo`` can print ``cannot write PATH: REASON``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import secrets

__all__ = [
    "atomic_path",
    "atomic_write_text",
    "atomic_write_bytes",
    "atomic_write_json",
    "in_final_folder",
    "json_default",
    "make_temp_dir",
    "first_non_finite",
    "check_finite_json",
    "errors_name",
]

_TRIES = 100  # random 48-bit names: a collision even once is already improbable


def _exclusive_new(folder: str, prefix: str, suffix: str, create, report_as: str) -> str:
    """Create a new entry ``folder/prefix<random>suffix`` with ``create(name)``; returns its path.

    ``create`` must fail with ``FileExistsError`` when the name is taken (``O_EXCL``, ``mkdir``);
    its other OS errors are reported against ``report_as`` (the path the caller asked for).
    """
    for _ in range(_TRIES):
        name = os.path.join(folder, f"{prefix}{secrets.token_hex(6)}{suffix}")
        try:
            create(name)
        except FileExistsError:
            continue
        except OSError as exc:
            raise _for_path(exc, report_as, name) from exc
        return name
    raise FileExistsError(17, f"no free temporary name after {_TRIES} tries", report_as)


def _create_file(name: str) -> None:
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    os.close(os.open(name, flags, 0o666))


def _for_path(exc: OSError, path: str, temporary: str | None) -> OSError:
    """``exc`` reported against ``path``: errors with no file name or on the temporary name."""
    if exc.errno is None or exc.filename not in (None, temporary):
        return exc
    return OSError(exc.errno, exc.strerror, path)  # OSError(errno, ...) picks the subclass


@contextlib.contextmanager
def errors_name(path: str | os.PathLike):
    """Within the block, an ``OSError`` with an errno but no file name gets ``path`` as its name.

    For writers whose errors lose the name (a buffered ``f.write`` that fails with ENOSPC or
    EFBIG at flush, ``np.save``): ``cannot write PATH: No space left on device``.
    """
    try:
        yield
    except OSError as exc:
        raise _for_path(exc, os.fspath(path), None) from exc


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str = ".tmp"):
    """Yield a temporary path beside ``path``; on normal exit it replaces ``path``.

    For writers that need a file name (``savefig``, ``np.savez``): write to the yielded path.
    ``suffix`` lets such writers see the extension they expect. Creates the folder if needed
    (with the umask's mode, like ``os.makedirs``). The file ends with the mode ``open(path, "w")``
    would give a new file.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    tmp = None
    try:
        tmp = _exclusive_new(folder, "." + os.path.basename(path) + ".", suffix, _create_file, path)
        yield tmp
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise _for_path(exc, path, tmp) from exc
    finally:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)


def make_temp_dir(path: str | os.PathLike) -> str:
    """A new empty folder beside ``path`` (``.NAME.<random>``), for staging what becomes ``path``.

    Created with ``os.mkdir(..., 0o777)``, so it carries the umask's mode and can be renamed onto
    ``path`` as is. Creates the parent if needed. Errors name ``path`` (or the parent folder in
    the way), never the temporary name.
    """
    path = os.path.abspath(os.fspath(path))
    parent = os.path.dirname(path)
    os.makedirs(parent, exist_ok=True)
    return _exclusive_new(parent, "." + os.path.basename(path) + ".", "", lambda n: os.mkdir(n, 0o777), path)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)


def atomic_write_bytes(path: str | os.PathLike, data) -> None:
    """Write ``data`` (bytes-like) to ``path`` atomically, through Python's file object: a short
    write is an ``OSError`` with errno naming ``path`` (``np.save`` on a file gives a bare
    "N requested and M written", ``cv2.imwrite`` only False)."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)


def in_final_folder(exc: OSError, staging: str, final: str) -> OSError:
    """``exc`` with a path inside the folder ``staging`` (:func:`make_temp_dir`) reported as the same
    path inside ``final``, the folder it becomes: errors name what the user asked for."""
    for name in (exc.filename, exc.filename2):
        if exc.errno is not None and isinstance(name, str) and (name + os.sep).startswith(staging + os.sep):
            return OSError(exc.errno, exc.strerror, final + name[len(staging):])
    return exc


def json_default(x):
    """``json.dumps(default=...)`` for numpy scalars and arrays (as Python numbers and lists)."""
    import numpy as np

    if isinstance(x, (np.floating, np.integer, np.bool_)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(f"not JSON serialisable: {type(x).__name__}")


def first_non_finite(obj, where: str = "") -> tuple[str, float] | None:
    """``(key path, value)`` of the first NaN or infinity in nested dicts / lists / numpy values.

    The key path reads like ``sequences.09.ate`` or ``per_length.100[2]``; None when all finite.
    """
    if isinstance(obj, dict):
        for key, value in obj.items():
            found = first_non_finite(value, f"{where}.{key}" if where else str(key))
            if found:
                return found
        return None
    if isinstance(obj, (list, tuple)):
        for i, value in enumerate(obj):
            found = first_non_finite(value, f"{where}[{i}]")
            if found:
                return found
        return None
    if hasattr(obj, "tolist") and not isinstance(obj, (str, bytes)):  # numpy scalars and arrays
        return first_non_finite(obj.tolist(), where)
    if isinstance(obj, float) and not math.isfinite(obj):
        return where or "(top level)", obj
    return None


def check_finite_json(obj, path: str | os.PathLike) -> None:
    """Raise ``ValueError("cannot write PATH: non-finite value nan at KEY")`` if ``obj`` holds a
    NaN or infinity (JSON has none; Python's ``NaN`` token is refused by other readers)."""
    found = first_non_finite(obj)
    if found:
        raise ValueError(f"cannot write {os.fspath(path)}: non-finite value {found[1]} at {found[0]}")


def atomic_write_json(path: str | os.PathLike, obj, **dump_kwargs) -> None:
    """Write ``obj`` as indented, key-sorted JSON (plus a newline) to ``path`` atomically;
    numpy scalars and arrays are written as numbers and lists (:func:`json_default`).

    With ``allow_nan=False`` a NaN or infinity raises :func:`check_finite_json`'s one-line
    ``ValueError`` naming ``path`` and the key, and nothing is written.
    """
    kwargs = {"indent": 2, "sort_keys": True, "default": json_default, **dump_kwargs}
    if not kwargs.get("allow_nan", True):
        check_finite_json(obj, path)
    atomic_write_text(path, json.dumps(obj, **kwargs) + "\n")
