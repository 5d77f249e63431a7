"""torchvision ``resnet18`` weights -> :class:`~raumvo_jax.nets.resnet.ResNet18Encoder` variables.

Needs the optional ``torch`` extra only to read a ``.pth`` file
(:func:`load_torchvision_resnet18`); :func:`encoder_variables` works on any
mapping of numpy arrays named as torchvision's ``state_dict``.

Mapping: conv kernels OIHW -> HWIO; BatchNorm ``weight``/``bias``/
``running_mean``/``running_var`` -> ``scale``/``bias``/``mean``/``var``;
``layerK.J.downsample.0/1`` -> ``layerK_J/downsample_conv``/``downsample_bn``.
For the pose network's 6-channel first convolution, the 3-channel kernel is
repeated on the input axis and halved (Monodepth2), so two equal frames give
the ImageNet features of one. The classifier (``fc``) is dropped.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import numpy as np

__all__ = ["load_torchvision_resnet18", "encoder_variables", "WeightFileError"]


class WeightFileError(ValueError):
    """A weight file that is not a torchvision resnet18 state dict."""


_BN_FIELDS = {"weight": "scale", "bias": "bias", "running_mean": "mean", "running_var": "var"}


def _expected_keys():
    keys = {"conv1.weight"} | {f"bn1.{f}" for f in _BN_FIELDS}
    for stage in range(1, 5):
        for block in range(2):
            prefix = f"layer{stage}.{block}"
            keys |= {f"{prefix}.conv1.weight", f"{prefix}.conv2.weight"}
            keys |= {f"{prefix}.bn{i}.{f}" for i in (1, 2) for f in _BN_FIELDS}
            if stage > 1 and block == 0:
                keys |= {f"{prefix}.downsample.0.weight"} | {f"{prefix}.downsample.1.{f}" for f in _BN_FIELDS}
    return keys


def load_torchvision_resnet18(path) -> dict:
    """Read a torchvision resnet18 ``.pth`` (a state dict) into ``{name: float32 numpy array}``.

    Raises :class:`WeightFileError` naming the file if it is not a resnet18
    state dict (missing keys or wrong shapes, e.g. a resnet50 file).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"weight file not found: {path}")
    try:
        import torch
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise WeightFileError(f"{path}: reading .pth files needs torch (pip install 'raumvo-jax[torch]')") from exc
    state = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(state, Mapping) and "state_dict" in state:
        state = state["state_dict"]
    if not isinstance(state, Mapping):
        raise WeightFileError(f"{path}: not a state dict (got {type(state).__name__})")
    weights = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in state.items()
               if hasattr(v, "detach") and not k.endswith("num_batches_tracked")}
    _check(weights, path)
    return weights


def _check(weights: Mapping, source: str):
    missing = sorted(_expected_keys() - set(weights))
    if missing:
        raise WeightFileError(f"{source}: not a torchvision resnet18 state dict; missing {missing[:4]}"
                              f"{' ...' if len(missing) > 4 else ''}")
    shapes = {"conv1.weight": (64, 3, 7, 7), "layer1.0.conv1.weight": (64, 64, 3, 3),
              "layer4.1.conv2.weight": (512, 512, 3, 3), "layer4.0.downsample.0.weight": (512, 256, 1, 1)}
    for key, shape in shapes.items():
        if tuple(weights[key].shape) != shape:
            raise WeightFileError(f"{source}: '{key}' has shape {tuple(weights[key].shape)}, a resnet18 has {shape}")


def _conv(w):
    return np.ascontiguousarray(np.transpose(np.asarray(w, np.float32), (2, 3, 1, 0)))  # OIHW -> HWIO


def _bn(weights, prefix):
    params = {"scale": weights[f"{prefix}.weight"], "bias": weights[f"{prefix}.bias"]}
    stats = {"mean": weights[f"{prefix}.running_mean"], "var": weights[f"{prefix}.running_var"]}
    return ({k: np.asarray(v, np.float32) for k, v in params.items()},
            {k: np.asarray(v, np.float32) for k, v in stats.items()})


def encoder_variables(weights: Mapping, num_input_channels: int = 3):
    """``(params, batch_stats)`` of a ResNet18Encoder from a torchvision state dict (numpy arrays).

    num_input_channels: 3, or a multiple of 3 (frames stacked on channels):
    the first kernel is tiled and divided by the number of frames.
    """
    _check(weights, "weights")
    if num_input_channels % 3:
        raise ValueError(f"encoder_variables: num_input_channels must be a multiple of 3, got {num_input_channels}")
    frames = num_input_channels // 3
    conv1 = np.asarray(weights["conv1.weight"], np.float32)
    conv1 = np.concatenate([conv1] * frames, axis=1) / frames
    params = {"conv1": {"kernel": _conv(conv1)}}
    stats = {}
    params["bn1"], stats["bn1"] = _bn(weights, "bn1")
    for stage in range(1, 5):
        for block in range(2):
            prefix = f"layer{stage}.{block}"
            name = f"layer{stage}_{block}"
            p, s = {}, {}
            for i in (1, 2):
                p[f"conv{i}"] = {"kernel": _conv(weights[f"{prefix}.conv{i}.weight"])}
                p[f"bn{i}"], s[f"bn{i}"] = _bn(weights, f"{prefix}.bn{i}")
            if f"{prefix}.downsample.0.weight" in weights:
                p["downsample_conv"] = {"kernel": _conv(weights[f"{prefix}.downsample.0.weight"])}
                p["downsample_bn"], s["downsample_bn"] = _bn(weights, f"{prefix}.downsample.1")
            params[name], stats[name] = p, s
    return params, stats
