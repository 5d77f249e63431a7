"""raumvo-jax: RAUM-VO (Rotational Adjusted Unsupervised Monocular VO) in JAX/Flax.

Subpackages are imported on demand (``import raumvo_jax.f2f``), so that
``raumvo --help`` and the numpy-only evaluation start fast.
"""

from raumvo_jax._version import __version__

__all__ = ["__version__"]
