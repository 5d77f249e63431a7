"""Keypoint matching: one ``Matches`` type and one ``match_pair`` for every matcher, and the match cache.

Public API (stable):

- ``Matches`` (``_types``), ``Features``, ``Matcher``, ``match_pair``, ``get_matcher``,
  ``MATCHER_NAMES``, ``DEFAULT_CONFIDENCE_THRESHOLD`` (``_api``);
- ``build_match_cache``, ``load_match_cache``, ``MatchCache``, ``default_cache_path``, ``cache_folder`` (``cache``: where a
  cache lives);
- matchers: ``sift.SiftMatcher``, ``sift.OrbMatcher``, ``superglue.SuperGlueMatcher``;
  the Flax ports ``superpoint.SuperPoint``, ``superglue.SuperGlue``; converters in ``convert``.
"""

from raumvo_jax.features._api import (
    DEFAULT_CONFIDENCE_THRESHOLD,
    MATCHER_NAMES,
    Features,
    Matcher,
    get_matcher,
    match_pair,
)
from raumvo_jax.features._types import Matches
from raumvo_jax.features.cache import (
    MatchCache,
    build_match_cache,
    cache_folder,
    default_cache_path,
    load_match_cache,
    match_world,
)

__all__ = [
    "Matches",
    "Features",
    "Matcher",
    "match_pair",
    "get_matcher",
    "MATCHER_NAMES",
    "DEFAULT_CONFIDENCE_THRESHOLD",
    "MatchCache",
    "build_match_cache",
    "load_match_cache",
    "default_cache_path",
    "cache_folder",
    "match_world",
]
