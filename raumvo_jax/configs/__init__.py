"""Training configs: ``ml_collections.ConfigDict`` s, typed and validated once when loaded.

A config is a locked ``ConfigDict`` of sections ``data``, ``model``, ``loss``, ``f2f``,
``optim``, ``train``, ``eval`` (and ``name``, ``seed``); each module receives the section it
needs. ConfigDict is flax's and big_vision's convention: users' scripts build and edit a
config as a dict (``config.train.batch_size = 8``), a locked one refuses unknown keys and a
typed field refuses a value of another type. On top of that :func:`validate` checks every
key against :data:`raumvo_jax.configs._schema.SCHEMA` (type, ``None`` allowed or not, the
allowed values), so that a mistyped key, a wrong type or a bad value is one line naming the
key and the file (:class:`ConfigError`) before anything runs or is written.

- :func:`load` ``(name_or_path, overrides=())``: a packaged config (``"paper"``,
  ``"cpu_small"``, ``"smoke"``: ``raumvo_jax/configs/NAME.py``) or a Python file defining
  ``get_config()``, with ``--config.a.b=value`` overrides parsed by the field's type.
- :func:`validate`: any mapping of the schema's layout -> locked ConfigDict (the training
  loop calls it too, for configs built or edited in a script).
- :func:`read_json` / :func:`to_json`: the copy saved beside a run (``RUN/config.json``).
"""

from __future__ import annotations

import ast
import difflib
import importlib
import importlib.util
import json
import os
import sys
from typing import Any, Iterable, Mapping

from ml_collections import ConfigDict

from raumvo_jax.configs._schema import SCHEMA, SECTIONS, Field

__all__ = ["ConfigError", "PACKAGED", "load", "validate", "apply_overrides", "read_json", "to_json", "to_dict",
           "flatten", "source_of"]

PACKAGED = ("paper", "cpu_small", "smoke")


class ConfigError(ValueError):
    """A config file, key, value or override that cannot be used (one line naming the key and the file)."""


# ----------------------------------------------------------------------------- validation
def to_dict(config) -> Any:
    """A plain nested dict (lists for tuples) of a ConfigDict or mapping: JSON-able, comparable."""
    if isinstance(config, ConfigDict):
        return config.to_dict()
    if isinstance(config, Mapping):
        return {k: to_dict(v) for k, v in config.items()}
    if isinstance(config, tuple):
        return list(config)
    return config


def flatten(config, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}`` (a ConfigDict or a nested mapping)."""
    out = {}
    for key, value in to_dict(config).items():
        if isinstance(value, dict):
            out.update(flatten(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def _suggest(word: str, options: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]}?)" if close else ""


def _shown(value) -> str:
    return f"{type(value).__name__} {value!r}"


def _coerce(key: str, field: Field, value, source: str):
    """``value`` as ``field``'s type (an int where a float is expected becomes a float), else ConfigError."""
    def fail(what):
        raise ConfigError(f"{source}: {key}: {what}")

    def scalar(v):
        if field.kind is float and isinstance(v, int) and not isinstance(v, bool):
            return float(v)
        if field.kind is int and isinstance(v, bool) or not isinstance(v, field.kind):
            fail(f"expected {field.describe()}, got {_shown(value)}")
        return v

    if value is None:
        if not field.optional:
            fail(f"expected {field.describe()}, got None")
        return None
    if field.list_of:
        if not isinstance(value, (list, tuple)):
            fail(f"expected {field.describe()}, got {_shown(value)}")
        value = [scalar(v) for v in value]
        if field.length is not None and len(value) != field.length:
            fail(f"expected {field.describe()}, got {len(value)} entries {value!r}")
    else:
        value = scalar(value)
    if field.check is not None:
        complaint = field.check(value)
        if complaint:
            fail(complaint if "got" in complaint else f"{complaint}, got {value!r}")
    return value


def validate(config, source: str = "config") -> ConfigDict:
    """A locked, typed ConfigDict of ``config`` (a ConfigDict or nested mapping), checked key by key.

    Every key of the schema must be present with its type and an allowed value; an unknown
    key or section is refused with the closest known name. ``source`` (the file, usually)
    starts every message. Raises :class:`ConfigError`; ``config`` itself is not modified.
    """
    tree = to_dict(config)
    if not isinstance(tree, dict):
        raise ConfigError(f"{source}: a config must be a dict or ConfigDict, got {type(config).__name__}")
    top = {k for k in SCHEMA if "." not in k}
    for name, value in tree.items():
        if name in SECTIONS:
            if not isinstance(value, dict):
                raise ConfigError(f"{source}: {name}: expected a section (dict), got {_shown(value)}")
            known = [k.split(".", 1)[1] for k in SCHEMA if k.startswith(name + ".")]
            for key in value:
                if key not in known:
                    raise ConfigError(f"{source}: {name}.{key}: unknown key{_suggest(key, known)}")
        elif name not in top:
            kind = "section" if isinstance(value, dict) else "key"
            raise ConfigError(f"{source}: {name}: unknown {kind}{_suggest(name, list(SECTIONS) + sorted(top))}")
    flat = flatten(tree)
    out: dict = {}
    for key, field in SCHEMA.items():
        if key not in flat:
            raise ConfigError(f"{source}: {key}: missing (start from raumvo_jax.configs.paper.get_config())")
        value = _coerce(key, field, flat[key], source)
        node = out
        *sections, last = key.split(".")
        for section in sections:
            node = node.setdefault(section, {})
        node[last] = value
    _check_together(out, source)
    result = ConfigDict(out)
    result.lock()
    return result


def _check_together(out: dict, source: str) -> None:
    """The rules between keys: ``(key, limit key, relation)``, each one line naming both keys."""
    rules = (("model.max_depth", "model.min_depth", ">"),
             ("f2f.min_matches", "data.max_matches", "<="))  # else no pair ever reaches F2F
    for key, other, relation in rules:
        value, limit = (out[k.split(".")[0]][k.split(".")[1]] for k in (key, other))
        if not (value > limit if relation == ">" else value <= limit):
            raise ConfigError(f"{source}: {key}: must be {relation} {other} {limit!r}, got {value!r}")


# ----------------------------------------------------------------------------- overrides
_NONE = ("none", "null")
_BOOLS = {"true": True, "1": True, "yes": True, "false": False, "0": False, "no": False}


def _parse_text(key: str, field: Field, text: str, source: str, item: str):
    """The value of an override's text for ``field``: parsed by the field's type."""
    def fail():
        raise ConfigError(f"{source}: {key}: expected {field.describe()}, got {text!r} (override {item!r})")

    def literal(t):
        try:
            return ast.literal_eval(t)
        except (ValueError, SyntaxError):
            return None

    def one(t):
        t = t.strip()
        if field.kind is bool:
            if t.lower() not in _BOOLS:
                fail()
            return _BOOLS[t.lower()]
        if field.kind is int:
            try:
                return int(t)
            except ValueError:
                fail()
        if field.kind is float:
            try:
                return float(t)
            except ValueError:
                fail()
        value = literal(t) if t[:1] in "'\"" else t
        return value if isinstance(value, str) else fail()

    stripped = text.strip()
    if field.optional and stripped.lower() in _NONE:
        return None
    if field.list_of:
        if stripped[:1] in "[(":
            value = literal(stripped)
            if not isinstance(value, (list, tuple)):
                fail()
            return [one(repr(v) if isinstance(v, str) else str(v)) for v in value]
        return [one(t) for t in stripped.split(",")] if stripped else []
    return one(stripped)


def apply_overrides(config, overrides: Iterable[str] = (), source: str = "config") -> ConfigDict:
    """A validated copy of ``config`` with ``["--config.a.b=value", ...]`` applied (the prefix is optional).

    The text after ``=`` is parsed by the field's type: ``8``, ``3e-4``, ``true``,
    ``bfloat16`` (a bare word is a string), ``None`` where None is allowed, a list as
    ``[192, 64]`` or ``192,64``. Errors name the key and ``source``.
    """
    tree = to_dict(validate(config, source))
    for item in overrides:
        text = item
        for prefix in ("--config.", "config."):
            if text.startswith(prefix):
                text = text[len(prefix):]
                break
        if "=" not in text:
            raise ConfigError(f"{source}: override {item!r} must look like --config.key=value")
        key, raw = text.split("=", 1)
        key = key.strip()
        if key not in SCHEMA:
            section = key.split(".")[0]
            if "." in key and section not in SECTIONS:
                raise ConfigError(f"{source}: {section}: unknown section{_suggest(section, SECTIONS)} "
                                  f"(override {item!r})")
            known = [k.split(".", 1)[-1] for k in SCHEMA if k.split(".")[0] == section] if "." in key else list(SCHEMA)
            raise ConfigError(f"{source}: {key}: unknown key{_suggest(key.split('.', 1)[-1], known)} "
                              f"(override {item!r})")
        value = _parse_text(key, SCHEMA[key], raw, source, item)
        node = tree
        *sections, last = key.split(".")
        for section in sections:
            node = node[section]
        node[last] = value
    return validate(tree, source)


# ----------------------------------------------------------------------------- files
def _run_config_file(path: str):
    """``get_config()`` of a Python file; every failure is one ConfigError line naming the file."""
    if not os.path.isfile(path):
        raise ConfigError(f"config file not found: {path}")
    folder = os.path.dirname(os.path.abspath(path))
    name = "_raumvo_config_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    if spec is None or spec.loader is None:
        raise ConfigError(f"{path}: not a Python file (a config file is a .py defining get_config())")
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, folder)  # a config file may import its siblings
    try:
        try:
            spec.loader.exec_module(module)
        except SyntaxError as exc:
            raise ConfigError(f"{path}: line {exc.lineno}: syntax error: {exc.msg}") from None
        except (Exception, SystemExit) as exc:  # noqa: BLE001 - any failure of the user's file is one line
            raise ConfigError(f"{path}: running the file {_failed(exc)}") from None
        if not callable(getattr(module, "get_config", None)):
            raise ConfigError(f"{path}: defines no get_config()")
        try:
            return module.get_config()
        except (Exception, SystemExit) as exc:  # noqa: BLE001
            raise ConfigError(f"{path}: get_config() {_failed(exc)}") from None
    finally:
        sys.path.remove(folder)


def _failed(exc: BaseException) -> str:
    """What the user's code did: ``raised ValueError: ...`` or ``called sys.exit(0)`` (a config that
    exits must not end the command silently with its status)."""
    if isinstance(exc, SystemExit):
        return f"called sys.exit({exc.code!r}) instead of returning a config"
    return f"raised {_one_line(exc)}"


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else ''}".rstrip(": ")


def source_of(name_or_path) -> str:
    """The file a config comes from, as :func:`load`'s messages name it: ``raumvo_jax/configs/NAME.py``
    for a packaged name, else the path as given."""
    text = os.fspath(name_or_path)
    return f"raumvo_jax/configs/{text}.py" if text in PACKAGED else text


def load(name_or_path, overrides: Iterable[str] = ()) -> ConfigDict:
    """The locked, validated config of a packaged name or a ``.py`` file, with overrides applied.

    name_or_path: ``"paper"`` / ``"cpu_small"`` / ``"smoke"``, or a path to a file whose
    ``get_config()`` returns a ConfigDict (or a dict) of the paper config's layout (start
    from ``raumvo_jax.configs.paper.get_config()``). Raises :class:`ConfigError`.
    """
    text = os.fspath(name_or_path)
    source = source_of(text)
    if text in PACKAGED:
        config = importlib.import_module(f"raumvo_jax.configs.{text}").get_config()
    elif text.endswith(".py") or os.sep in text or "/" in text:
        config = _run_config_file(text)
    else:
        raise ConfigError(f"config {text!r}: neither a packaged config ({', '.join(PACKAGED)})"
                          f"{_suggest(text, PACKAGED)} nor a path to a .py file")
    return apply_overrides(config, overrides, source)


def to_json(config) -> str:
    """Canonical JSON text of a config (sorted keys): the run's ``config.json``, compared on resume."""
    return json.dumps(to_dict(config), indent=2, sort_keys=True)


def read_json(path) -> ConfigDict:
    """The validated config of a run's ``config.json``.

    Keys added to the schema after the run was made (e.g. ``train.max_skipped_fraction``)
    take the paper config's value; unknown keys, wrong types and bad values are refused.
    """
    path = os.fspath(path)
    try:
        with open(path) as f:
            saved = json.load(f)
    except json.JSONDecodeError as exc:
        raise ConfigError(f"{path}: not JSON ({exc})") from None
    from raumvo_jax.configs import paper

    defaults = to_dict(paper.get_config())
    if isinstance(saved, dict):
        for key, value in defaults.items():
            if isinstance(value, dict) and isinstance(saved.get(key), dict):
                saved[key] = {**value, **saved[key]}
    return validate(saved, path)
