"""The user's paths: inputs are read-only, sequence names are plain numbers. One home for both.

Every command calls :func:`check_outputs` before it writes anything: an output (``--out``,
``--workdir``) that is one of the command's inputs (a data root, its ``poses/`` or
``sequences/``, a ground-truth folder, a checkpoint or run folder, a weights file, the weights
cache), or lies inside one, is refused in one line. Paths are compared after resolving symbolic
links, so a link from the output into the data folder is seen for what it is. ``--overwrite``
never lifts this: it replaces a command's own earlier output (a match cache, a run, a synthetic
world), never what the command reads.

Every ``--seqs`` (and every sequence list of a training config) goes through
:func:`sequence_name`: one or two digits, written as ``NN``. A name is joined to folders
(``ROOT/sequences/NN``, ``OUT/NN.npz``), so a name such as ``../../W/sequences/00`` would
otherwise read or write outside them.

At the bottom of the layers (it imports only :mod:`raumvo_jax._errors`), so every command
module, low or high, uses the same checks.
"""

from __future__ import annotations

import os
import pathlib
import re
import sys
from typing import Iterable, Mapping

from raumvo_jax._errors import UserError

__all__ = ["check_outputs", "sequence_name", "sequence_names", "sequence_name_problem", "weights_dir"]

PathLike = str | os.PathLike


def weights_dir() -> pathlib.Path:
    """The weights cache: ``$RAUMVO_WEIGHTS``, else the user cache ``.../raumvo-jax/weights``."""
    if os.environ.get("RAUMVO_WEIGHTS"):
        return pathlib.Path(os.environ["RAUMVO_WEIGHTS"]).expanduser()
    if sys.platform == "win32" and os.environ.get("LOCALAPPDATA"):
        base = pathlib.Path(os.environ["LOCALAPPDATA"])
    elif sys.platform == "darwin":
        base = pathlib.Path.home() / "Library" / "Caches"
    else:
        base = pathlib.Path(os.environ.get("XDG_CACHE_HOME") or pathlib.Path.home() / ".cache")
    return base / "raumvo-jax" / "weights"


def sequence_name_problem(text) -> str | None:
    """What is wrong with a sequence name (a short phrase), or None: one or two digits."""
    if isinstance(text, str) and re.fullmatch(r"\d{1,2}", text):
        return None
    return f"{text!r} is not a sequence number like 09"


def sequence_name(text, option: str = "--seqs") -> str:
    """``"9"`` -> ``"09"``; anything but one or two digits is a one-line ``UserError`` naming ``option``."""
    problem = sequence_name_problem(text)
    if problem:
        raise UserError(f"{option}: {problem}")
    return f"{int(text):02d}"


def sequence_names(texts: Iterable, option: str = "--seqs") -> list[str]:
    """:func:`sequence_name` of each, in the given order (a command decides about repeats)."""
    return [sequence_name(t, option) for t in texts]


def _real(path: PathLike) -> str:
    return os.path.realpath(os.path.abspath(os.path.expanduser(os.fspath(path))))


def _within(path: str, folder: str) -> bool:
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def _shown(path: PathLike) -> str:
    """The path as given, and where it leads when a symbolic link takes it elsewhere."""
    given, real = os.fspath(path), _real(path)
    return given if os.path.abspath(os.path.expanduser(given)) == real else f"{given} (resolves to {real})"


def check_outputs(outputs: Mapping[str, PathLike | None], inputs: Mapping[str, PathLike | None], *,
                  replaced: Iterable[PathLike] = (), allowed: Iterable[PathLike] = ()) -> None:
    """Refuse, in one line, an output that would write into what the command reads.

    outputs: ``{option: path}`` of what the command writes into (``{"--out": "DIR"}``).
    inputs: ``{option: path}`` of what it reads (``{"--data": ROOT, "--checkpoint": RUN}``);
        the weights cache (:func:`weights_dir`) is always one. ``None`` values are skipped.
    replaced: outputs the command removes and writes anew (``raumvo depth``'s ``OUT/NN``,
        ``raumvo demo --fresh``'s folder): an input inside one of them is refused too.
    allowed: folders inside an input where this command's outputs belong (``raumvo match``'s
        ``ROOT/matches``); their last component is not resolved, so a link named ``matches``
        that points into ``sequences/`` is still refused.

    Raises :class:`UserError` ``--out W/poses lies inside --data W: inputs are never written;
    choose another --out``; call it before anything is written.
    """
    ins = {k: v for k, v in inputs.items() if v is not None}
    ins.setdefault("the weights cache", weights_dir())
    ok = [os.path.join(_real(os.path.dirname(os.path.abspath(os.fspath(a)))), os.path.basename(os.fspath(a)))
          for a in allowed]
    for option, out in outputs.items():
        if out is None or any(_within(_real(out), a) for a in ok):
            continue
        for label, path in ins.items():
            if _within(_real(out), _real(path)):
                how = "is" if _real(out) == _real(path) else "lies inside"
                raise UserError(f"{option} {_shown(out)} {how} {label} {_shown(path)}: inputs are never "
                                f"written; choose another {option}")
    for out in replaced:
        for label, path in ins.items():
            if _within(_real(path), _real(out)):
                raise UserError(f"{_shown(out)} would be replaced, but it holds {label} {_shown(path)}: inputs are "
                                "never written; choose another output folder")
