"""One matching interface for every matcher, and the registry of matchers by name.

Public API (stable; other stages build on it):

- ``match_pair(image_a, image_b, matcher="sift") -> Matches``: keypoints in
  pixels of the images given, confidence in [0, 1] (0.9 = "confident" for
  every matcher).
- ``get_matcher(name, **settings) -> Matcher``; ``MATCHER_NAMES``.
- ``Matcher``: the protocol every matcher follows: ``name``, ``settings``
  (a JSON-serialisable dict that identifies the results, stored in match
  caches), ``detect(image, name='image') -> Features`` and ``match(features_a, features_b)
  -> Matches``. ``match_pair`` is ``match(detect(a), detect(b))``; the match
  cache detects each frame once and matches consecutive frames. A matcher
  may set ``color = True`` (read with ``getattr``, default False): the match
  cache then hands ``detect`` RGB frames instead of grey ones (DISK was
  trained on colour).
"""

from __future__ import annotations

import importlib
from typing import Any, NamedTuple, Protocol, runtime_checkable

import numpy as np

from raumvo_jax.features._types import Matches

__all__ = ["Features", "Matcher", "match_pair", "get_matcher", "MATCHER_NAMES", "DEFAULT_CONFIDENCE_THRESHOLD"]

DEFAULT_CONFIDENCE_THRESHOLD = 0.9  # the paper's SuperGlue threshold, used for every matcher


class Features(NamedTuple):
    """Keypoints and descriptors of one image.

    keypoints: (N, 2) float32 pixels ``(u, v)``; descriptors: (N, D) (float32,
    or uint8 bit-packed for ORB); scores: (N,) float32 detector responses;
    image_size: ``(W, H)`` of the image they were detected in.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints.shape[0])


@runtime_checkable
class Matcher(Protocol):
    name: str
    settings: dict[str, Any]

    def detect(self, image, name: str = "image") -> Features: ...

    def match(self, features_a: Features, features_b: Features) -> Matches: ...


# name -> (module, class); modules are imported on first use
_REGISTRY: dict[str, tuple[str, str]] = {
    "sift": ("raumvo_jax.features.sift", "SiftMatcher"),
    "orb": ("raumvo_jax.features.sift", "OrbMatcher"),
    "superpoint+superglue": ("raumvo_jax.features.superglue", "SuperGlueMatcher"),
    "disk+lightglue": ("raumvo_jax.features.disk_lightglue", "DiskLightGlueMatcher"),
}
MATCHER_NAMES = tuple(_REGISTRY)


def get_matcher(name: str, **settings) -> Matcher:
    """Build the matcher called ``name`` (one of ``MATCHER_NAMES``) with ``settings``."""
    if name not in _REGISTRY:
        raise ValueError(f"matcher: unknown matcher {name!r}; choose one of {', '.join(MATCHER_NAMES)}")
    module, cls = _REGISTRY[name]
    return getattr(importlib.import_module(module), cls)(**settings)


def match_pair(image_a, image_b, matcher: str | Matcher = "sift") -> Matches:
    """Match two images.

    image_a, image_b: (H, W), (H, W, 1), (H, W, 3) RGB or (H, W, 4) images,
    uint8 or float in [0, 1]; the two may differ in size and channel count
    (both are converted to grey). ``matcher``: a name from ``MATCHER_NAMES``
    (default settings) or a :class:`Matcher`.
    Returns :class:`Matches` in pixels of the images given; an image without
    keypoints (e.g. blank) gives zero matches.
    """
    if isinstance(matcher, str):
        matcher = get_matcher(matcher)
    features_a = matcher.detect(image_a, name="image_a")
    features_b = matcher.detect(image_b, name="image_b")
    return matcher.match(features_a, features_b)
