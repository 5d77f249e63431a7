"""The type and the allowed values of every config key (``section.key``), checked once at load.

:data:`SCHEMA` maps each dotted key of :func:`raumvo_jax.configs.paper.get_config` to a
:class:`Field`: its value type (``int``, ``float``, ``bool``, ``str``, or a list of one of
them, optionally of a fixed length), whether ``None`` is allowed, and a value check that
returns the complaint (a short phrase) or ``None``. ``tests/test_configs.py`` checks that
the schema and the paper config hold the same keys.
"""

from __future__ import annotations

import dataclasses
from typing import Callable

__all__ = ["Field", "SCHEMA", "SECTIONS", "MAX_IMAGE_SIDE"]


@dataclasses.dataclass(frozen=True)
class Field:
    """One config value: ``kind`` (int, float, bool or str), a list of them when ``list_of``."""

    kind: type
    optional: bool = False          # None allowed
    list_of: bool = False
    length: int | None = None       # fixed list length
    check: Callable | None = None   # value -> complaint or None (not called for None)

    def describe(self) -> str:
        text = self.kind.__name__
        if self.list_of:
            text = f"list of {self.length or ''}{' ' if self.length else ''}{text}"
        return text + (" or None" if self.optional else "")


def _at_least(low):
    return lambda v: None if v >= low else f"must be >= {low}"


def _positive(v):
    return None if v > 0 else "must be > 0"


def _unit(v):
    return None if 0.0 <= v <= 1.0 else "must be in [0, 1]"


def _below_one(v):
    return None if 0.0 <= v < 1.0 else "must be in [0, 1)"


def _choice(*names):
    return lambda v: None if v in names else f"must be one of {', '.join(map(repr, names))}"


def _all_positive(v):
    return None if all(x > 0 for x in v) else "entries must be > 0"


MAX_IMAGE_SIDE = 8192
"""The largest ``data.image_size`` side accepted (pixels): above KITTI (1242x375) and Cityscapes
(2048x1024) at full resolution; what fits the machine is checked by ``raumvo train`` itself
(:func:`raumvo_jax.train.preflight.check_memory`)."""


def _network_size(v):
    """(W, H) of the networks' input: both multiples of 32 (the encoder halves the size five times
    and the decoder's skip connections must line up), each at most :data:`MAX_IMAGE_SIDE`."""
    if not all(x > 0 for x in v):
        return "entries must be > 0"
    if any(x % 32 for x in v):
        up = [-(-x // 32) * 32 for x in v]
        return f"entries must be multiples of 32 (the networks halve the size five times), e.g. {up}, got {v!r}"
    if max(v) > MAX_IMAGE_SIDE:
        return f"entries must be at most {MAX_IMAGE_SIDE}, got {v!r}"
    return None


def _robust(v):
    from raumvo_jax.f2f import check_robust

    try:
        check_robust(v)
    except ValueError as exc:
        return str(exc)
    return None


def _matcher_name(v):
    from raumvo_jax.features import MATCHER_NAMES

    return None if v in MATCHER_NAMES else f"must be one of {', '.join(map(repr, MATCHER_NAMES))} (or None)"


def _non_empty(v):
    return None if v else "must not be empty (None for the default)"


def _factor(v):
    return None if 0.0 < v <= 1.0 else "must be in (0, 1]"


def _sequences(non_empty: bool):
    """Sequence names as every command's ``--seqs`` takes them (``raumvo_jax._paths``)."""
    from raumvo_jax._paths import sequence_name_problem

    return lambda v: (_non_empty(v) if non_empty else None) or next(filter(None, map(sequence_name_problem, v)), None)


_INT, _FLOAT, _BOOL, _STR = int, float, bool, str

SCHEMA: dict[str, Field] = {
    "name": Field(_STR),
    "seed": Field(_INT, check=_at_least(0)),
    "data.image_size": Field(_INT, list_of=True, length=2, check=_network_size),
    "data.train_sequences": Field(_STR, optional=True, list_of=True, check=_sequences(True)),
    "data.test_sequences": Field(_STR, optional=True, list_of=True, check=_sequences(False)),
    "data.matches": Field(_STR, optional=True),
    "data.matcher": Field(_STR, optional=True, check=_matcher_name),
    "data.match_threshold": Field(_FLOAT, check=_unit),
    "data.max_matches": Field(_INT, check=_at_least(1)),
    "data.augment": Field(_BOOL),
    "data.flip": Field(_BOOL),
    "data.stride": Field(_INT, check=_at_least(1)),
    "data.min_matched_fraction": Field(_FLOAT, check=_unit),
    "model.min_depth": Field(_FLOAT, check=_positive),
    "model.max_depth": Field(_FLOAT, check=_positive),
    "model.dtype": Field(_STR, check=_choice("float32", "bfloat16")),
    "model.conv_backend": Field(_STR, check=_choice("auto", "xla", "onednn")),
    "model.pretrained": Field(_STR, optional=True),
    "model.encoder_blocks": Field(_INT, list_of=True, length=4, check=_all_positive),
    "model.width_divisor": Field(_INT, check=_at_least(1)),
    "model.pose_translation_scale": Field(_FLOAT, check=_positive),
    "model.pose_rotation_scale": Field(_FLOAT, check=_positive),
    "model.pose_zero_init": Field(_BOOL),
    "loss.ssim_weight": Field(_FLOAT, check=_unit),
    "loss.automask": Field(_BOOL),
    "loss.smoothness": Field(_FLOAT, check=_at_least(0.0)),
    "loss.consistency": Field(_FLOAT, check=_at_least(0.0)),
    "loss.rotation": Field(_FLOAT, check=_at_least(0.0)),
    "f2f.adjoint": Field(_STR, check=_choice("stop", "implicit", "unrolled")),
    "f2f.max_steps": Field(_INT, check=_at_least(1)),
    "f2f.min_matches": Field(_INT, check=_at_least(1)),
    "f2f.robust": Field(_STR, optional=True, check=_robust),
    "optim.learning_rate": Field(_FLOAT, check=_positive),
    "optim.b1": Field(_FLOAT, check=_below_one),
    "optim.b2": Field(_FLOAT, check=_below_one),
    "optim.plateau_patience": Field(_INT, check=_at_least(1)),
    "optim.plateau_factor": Field(_FLOAT, check=_factor),
    "train.batch_size": Field(_INT, check=_at_least(1)),
    "train.samples_per_epoch": Field(_INT, check=_at_least(1)),
    "train.max_epochs": Field(_INT, check=_at_least(1)),
    "train.phase2_mode": Field(_STR, check=_choice("epoch", "plateau")),
    "train.phase2_epoch": Field(_INT, check=_at_least(0)),
    "train.phase2_patience": Field(_INT, check=_at_least(1)),
    "train.phase2_min_epochs": Field(_INT, check=_at_least(0)),
    "train.log_every": Field(_INT, check=_at_least(1)),
    "train.num_workers": Field(_INT, check=_at_least(0)),
    "train.max_skipped_fraction": Field(_FLOAT, check=_below_one),
    "eval.sequences": Field(_STR, optional=True, list_of=True, check=_sequences(True)),
    "eval.stride": Field(_INT, check=_at_least(1)),
    "eval.max_frames": Field(_INT, optional=True, check=_at_least(2)),
    "eval.every": Field(_INT, check=_at_least(1)),
    "eval.batch_size": Field(_INT, check=_at_least(1)),
    "eval.depth_frames": Field(_INT, optional=True, check=_at_least(1)),
}

SECTIONS = tuple(dict.fromkeys(k.split(".")[0] for k in SCHEMA if "." in k))
