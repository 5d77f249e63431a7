"""Official SuperPoint / SuperGlue PyTorch weights -> Flax variables.

- ``load_state_dict(path) -> dict[str, np.ndarray]``: a ``.pth`` file (needs
  the optional ``torch`` extra: ``pip install raumvo-jax[torch]``) or an
  ``.npz`` holding the same state dict (official key names), which needs no
  torch: ``np.savez(out, **{k: v.numpy() for k, v in torch.load(p).items()})``.
- ``superpoint_variables(state_dict)`` -> ``{"params"}`` for
  :class:`raumvo_jax.features.superpoint.SuperPoint`;
  ``superglue_variables(state_dict)`` -> ``{"params", "batch_stats"}`` for
  :class:`raumvo_jax.features.superglue.SuperGlue`.
- ``superpoint_state_dict_shapes()``, ``superglue_state_dict_shapes()``: the
  official key names and shapes; ``random_state_dicts(seed)`` and
  ``random_variables(seed)``: weights drawn like PyTorch's default init (for
  timing and tests).

A state dict that does not fit (missing or unexpected keys, wrong shapes) is
refused with one message that names the keys, and says when the file looks
like the other model's. Layout changes: conv kernels OIHW -> HWIO; Conv1d
(O, I, 1) -> Dense (I, O); BatchNorm weight/bias/running_mean/running_var ->
scale/bias (params) and mean/var (batch_stats); ``num_batches_tracked`` is
accepted and ignored.
"""

from __future__ import annotations

import pathlib
import re
from typing import Mapping

import numpy as np

__all__ = [
    "load_state_dict",
    "superpoint_variables",
    "superglue_variables",
    "superpoint_state_dict_shapes",
    "superglue_state_dict_shapes",
    "random_state_dicts",
    "random_variables",
]

_SUPERPOINT_CONVS = {  # name: (out, in, k)
    "conv1a": (64, 1, 3), "conv1b": (64, 64, 3), "conv2a": (64, 64, 3), "conv2b": (64, 64, 3),
    "conv3a": (128, 64, 3), "conv3b": (128, 128, 3), "conv4a": (128, 128, 3), "conv4b": (128, 128, 3),
    "convPa": (256, 128, 3), "convPb": (65, 256, 1), "convDa": (256, 128, 3), "convDb": (256, 256, 1),
}
_BN_OPTIONAL = "num_batches_tracked"


def load_state_dict(path) -> dict[str, np.ndarray]:
    """Read a state dict from ``.pth`` (torch) or ``.npz``; values become float32 numpy arrays."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weight file not found")
    if path.suffix == ".npz":
        try:
            with np.load(path, allow_pickle=False) as data:
                return {k: np.asarray(data[k]) for k in data.files}
        except Exception as exc:
            raise ValueError(f"{path}: unreadable .npz weight file ({type(exc).__name__}: {exc})") from exc
    try:
        import torch
    except ImportError as exc:
        raise ValueError(f"{path}: reading .pth weights needs torch (pip install 'raumvo-jax[torch]'), "
                         "or convert the file to .npz once where torch is installed") from exc
    try:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
    except Exception as exc:
        raise ValueError(f"{path}: unreadable .pth weight file ({type(exc).__name__}: {exc})") from exc
    if not isinstance(state, Mapping):
        raise ValueError(f"{path}: expected a state dict (a mapping of names to tensors), got {type(state).__name__}")
    return {str(k): v.detach().cpu().numpy() for k, v in state.items() if hasattr(v, "detach")}


def superpoint_state_dict_shapes(descriptor_dim: int = 256) -> dict[str, tuple[int, ...]]:
    """Official SuperPoint state-dict keys and shapes (``models/superpoint.py``)."""
    shapes = {}
    for name, (o, i, k) in _SUPERPOINT_CONVS.items():
        o = descriptor_dim if name == "convDb" else o
        shapes[f"{name}.weight"] = (o, i, k, k)
        shapes[f"{name}.bias"] = (o,)
    return shapes


def _mlp_shapes(prefix: str, channels, shapes: dict) -> None:
    index = 0
    for i in range(1, len(channels)):
        shapes[f"{prefix}.{index}.weight"] = (channels[i], channels[i - 1], 1)
        shapes[f"{prefix}.{index}.bias"] = (channels[i],)
        index += 1
        if i < len(channels) - 1:
            for p in ("weight", "bias", "running_mean", "running_var"):
                shapes[f"{prefix}.{index}.{p}"] = (channels[i],)
            shapes[f"{prefix}.{index}.{_BN_OPTIONAL}"] = ()
            index += 2


def superglue_state_dict_shapes(descriptor_dim: int = 256, keypoint_encoder=(32, 64, 128, 256),
                                num_gnn_layers: int = 18) -> dict[str, tuple[int, ...]]:
    """Official SuperGlue state-dict keys and shapes (``models/superglue.py``)."""
    d = descriptor_dim
    shapes: dict[str, tuple[int, ...]] = {}
    _mlp_shapes("kenc.encoder", [3, *keypoint_encoder, d], shapes)
    for layer in range(num_gnn_layers):
        p = f"gnn.layers.{layer}"
        for sub in ("merge", "proj.0", "proj.1", "proj.2"):
            shapes[f"{p}.attn.{sub}.weight"] = (d, d, 1)
            shapes[f"{p}.attn.{sub}.bias"] = (d,)
        _mlp_shapes(f"{p}.mlp", [2 * d, 2 * d, d], shapes)
    shapes["final_proj.weight"] = (d, d, 1)
    shapes["final_proj.bias"] = (d,)
    shapes["bin_score"] = ()
    return shapes


def _natural(key: str):
    # "gnn.layers.2" before "gnn.layers.10"
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", key)]


def _list(keys, limit: int = 6) -> str:
    keys = sorted(keys, key=_natural)
    more = f" (and {len(keys) - limit} more)" if len(keys) > limit else ""
    return ", ".join(keys[:limit]) + more


def _check(state: Mapping[str, np.ndarray], expected: Mapping[str, tuple], model: str, source: str) -> None:
    given = set(state)
    missing = [k for k in expected if k not in given and not k.endswith(_BN_OPTIONAL)]
    unexpected = [k for k in given if k not in expected]
    shapes = [f"{k} (expected {tuple(expected[k])}, got {tuple(np.shape(state[k]))})"
              for k in expected if k in given and tuple(np.shape(state[k])) != tuple(expected[k])]
    if not (missing or unexpected or shapes):
        return
    parts = []
    if missing:
        parts.append(f"missing keys: {_list(missing)}")
    if unexpected:
        parts.append(f"unexpected keys: {_list(unexpected)}")
    if shapes:
        parts.append(f"wrong shapes: {_list(shapes, 4)}")
    hint = ""
    if model == "SuperGlue" and "conv1a.weight" in given:
        hint = " (this looks like a SuperPoint weight file)"
    elif model == "SuperPoint" and "bin_score" in given:
        hint = " (this looks like a SuperGlue weight file)"
    raise ValueError(f"{source}: not a {model} state dict{hint}: {'; '.join(parts)}")


def _f32(x) -> np.ndarray:
    return np.asarray(x, np.float32)


def superpoint_variables(state_dict: Mapping[str, np.ndarray], source: str = "state dict",
                         descriptor_dim: int = 256) -> dict:
    """Flax variables ``{"params": ...}`` of ``SuperPoint(descriptor_dim=...)``."""
    _check(state_dict, superpoint_state_dict_shapes(descriptor_dim), "SuperPoint", source)
    params = {name: {"kernel": _f32(state_dict[f"{name}.weight"]).transpose(2, 3, 1, 0),
                     "bias": _f32(state_dict[f"{name}.bias"])} for name in _SUPERPOINT_CONVS}
    return {"params": params}


def _mlp_variables(state: Mapping[str, np.ndarray], prefix: str, num_layers: int):
    params, stats = {}, {}
    index = 0
    for i in range(num_layers):
        w = _f32(state[f"{prefix}.{index}.weight"])
        params[f"dense_{index}"] = {"kernel": w[:, :, 0].T, "bias": _f32(state[f"{prefix}.{index}.bias"])}
        index += 1
        if i < num_layers - 1:
            params[f"bn_{index}"] = {"scale": _f32(state[f"{prefix}.{index}.weight"]),
                                     "bias": _f32(state[f"{prefix}.{index}.bias"])}
            stats[f"bn_{index}"] = {"mean": _f32(state[f"{prefix}.{index}.running_mean"]),
                                    "var": _f32(state[f"{prefix}.{index}.running_var"])}
            index += 2
    return params, stats


def _dense(state, key):
    return {"kernel": _f32(state[f"{key}.weight"])[:, :, 0].T, "bias": _f32(state[f"{key}.bias"])}


def superglue_variables(state_dict: Mapping[str, np.ndarray], source: str = "state dict", descriptor_dim: int = 256,
                        keypoint_encoder=(32, 64, 128, 256), num_gnn_layers: int = 18) -> dict:
    """Flax variables ``{"params", "batch_stats"}`` of ``SuperGlue`` with ``num_gnn_layers`` GNN layers."""
    _check(state_dict, superglue_state_dict_shapes(descriptor_dim, keypoint_encoder, num_gnn_layers), "SuperGlue",
           source)
    params, stats = {}, {}
    params["kenc"], stats["kenc"] = _mlp_variables(state_dict, "kenc.encoder", len(keypoint_encoder) + 1)
    for layer in range(num_gnn_layers):
        p = f"gnn.layers.{layer}"
        attn = {"merge": _dense(state_dict, f"{p}.attn.merge")}
        for j in range(3):
            attn[f"proj_{j}"] = _dense(state_dict, f"{p}.attn.proj.{j}")
        mlp_params, mlp_stats = _mlp_variables(state_dict, f"{p}.mlp", 2)
        params[f"gnn_{layer}"] = {"attn": attn, "mlp": mlp_params}
        stats[f"gnn_{layer}"] = {"mlp": mlp_stats}
    params["final_proj"] = _dense(state_dict, "final_proj")
    params["bin_score"] = _f32(state_dict["bin_score"]).reshape(())
    return {"params": params, "batch_stats": stats}


def _random_state(shapes: Mapping[str, tuple], rng: np.random.Generator) -> dict[str, np.ndarray]:
    # PyTorch's default init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)) for conv weights and biases; BN at identity
    state = {}
    for key, shape in shapes.items():
        if key.endswith(".weight") and len(shape) >= 2:
            fan_in = int(np.prod(shape[1:]))
            state[key] = rng.uniform(-1, 1, shape).astype(np.float32) / np.float32(np.sqrt(fan_in))
            bias_key = key[: -len("weight")] + "bias"
            state[bias_key] = rng.uniform(-1, 1, shapes[bias_key]).astype(np.float32) / np.float32(np.sqrt(fan_in))
    for key, shape in shapes.items():
        if key in state:
            continue
        if key.endswith("running_var") or key.endswith(".weight"):
            state[key] = np.ones(shape, np.float32)
        elif key.endswith(_BN_OPTIONAL):
            state[key] = np.zeros(shape, np.int64)
        elif key == "bin_score":
            state[key] = np.ones(shape, np.float32)
        else:
            state[key] = np.zeros(shape, np.float32)
    return state


def random_state_dicts(seed: int = 0, num_gnn_layers: int = 18):
    """Random (SuperPoint, SuperGlue) state dicts with the official keys, drawn like PyTorch's init."""
    rng = np.random.default_rng(seed)
    return (_random_state(superpoint_state_dict_shapes(), rng),
            _random_state(superglue_state_dict_shapes(num_gnn_layers=num_gnn_layers), rng))


def random_variables(seed: int = 0, num_gnn_layers: int = 18):
    """Flax (SuperPoint, SuperGlue) variables from :func:`random_state_dicts` (timing and tests only)."""
    sp, sg = random_state_dicts(seed, num_gnn_layers)
    return superpoint_variables(sp, "random"), superglue_variables(sg, "random", num_gnn_layers=num_gnn_layers)
