"""Keypoint matching: one ``Matches`` type for every matcher."""

from raumvo_jax.features._types import Matches

__all__ = ["Matches"]
