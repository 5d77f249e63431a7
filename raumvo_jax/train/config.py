"""Config files (``get_config() -> dict``) and ``--config.key=value`` overrides.

A config is a plain nested dict of JSON-able values. :func:`load_config` runs
a Python file's ``get_config()`` (the file's folder is importable while it
runs, so ``cpu_small.py`` can start from ``paper.py``);
:func:`apply_overrides` sets dotted keys, parsing values as Python literals
and refusing keys that do not exist (naming the close matches).
"""

from __future__ import annotations

import ast
import copy
import difflib
import importlib.util
import json
import os
import sys

__all__ = ["load_config", "apply_overrides", "flatten", "config_to_json", "ConfigError"]


class ConfigError(ValueError):
    """A config file or override that cannot be used (one-line message)."""


def load_config(path) -> dict:
    """``get_config()`` of a Python config file, as a deep-copied dict."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"config file not found: {path}")
    folder = os.path.dirname(os.path.abspath(path))
    name = "_raumvo_config_" + os.path.splitext(os.path.basename(path))[0]
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.path.insert(0, folder)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(folder)
    if not hasattr(module, "get_config"):
        raise ConfigError(f"{path}: defines no get_config()")
    config = module.get_config()
    if not isinstance(config, dict):
        raise ConfigError(f"{path}: get_config() must return a dict, got {type(config).__name__}")
    return copy.deepcopy(config)


def flatten(config: dict, prefix: str = "") -> dict:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``."""
    out = {}
    for key, value in config.items():
        full = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, full + "."))
        else:
            out[full] = value
    return out


def _parse(text: str):
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # a bare word is a string: --config.model.dtype=bfloat16


def apply_overrides(config: dict, overrides) -> dict:
    """A copy of ``config`` with ``["a.b=value", ...]`` applied (``--config.`` prefix optional).

    Values are Python literals (``3``, ``1e-4``, ``None``, ``[640, 192]``,
    ``'text'``) or bare strings. A number may replace a number of the other
    kind; any other change of type must be to or from ``None``.
    """
    config = copy.deepcopy(config)
    known = flatten(config)
    for item in overrides:
        text = item[len("--config."):] if item.startswith("--config.") else item
        if text.startswith("config."):
            text = text[len("config."):]
        if "=" not in text:
            raise ConfigError(f"config override {item!r} must look like --config.key=value")
        key, raw = text.split("=", 1)
        if key not in known:
            close = difflib.get_close_matches(key, list(known), n=3, cutoff=0.5)
            hint = f"; did you mean {', '.join(close)}?" if close else f"; known keys: {', '.join(sorted(known))}"
            raise ConfigError(f"unknown config key {key!r}{hint}")
        value = _parse(raw)
        old = known[key]
        numbers = (int, float)
        if old is not None and value is not None and not (
            type(value) is type(old) or (isinstance(value, numbers) and isinstance(old, numbers)
                                         and not isinstance(value, bool) and not isinstance(old, bool))
            or (isinstance(old, (list, tuple)) and isinstance(value, (list, tuple)))
        ):
            raise ConfigError(f"config key {key!r} holds {type(old).__name__} ({old!r}); got {value!r}")
        node = config
        parts = key.split(".")
        for part in parts[:-1]:
            node = node[part]
        node[parts[-1]] = list(value) if isinstance(value, tuple) else value
        known[key] = value
    return config


def config_to_json(config: dict) -> str:
    """Canonical JSON text of a config (sorted keys), to save beside a run and compare."""
    return json.dumps(config, indent=2, sort_keys=True)
