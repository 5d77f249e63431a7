"""raumvo-jax: RAUM-VO (Rotational Adjusted Unsupervised Monocular VO) in JAX/Flax.

Subpackages are imported on demand (``import raumvo_jax.f2f``), so that
``raumvo --help`` and the numpy-only evaluation start fast. ``raumvo_jax.evaluate_checkpoint``,
``raumvo_jax.EvaluationSettings`` and ``raumvo_jax.Report`` are those of
:mod:`raumvo_jax.evaluation` (imported on first use).
"""

from raumvo_jax._version import __version__

__all__ = ["__version__", "evaluate_checkpoint", "EvaluationSettings", "Report"]

_EVALUATION = ("evaluate_checkpoint", "EvaluationSettings", "Report")


def __getattr__(name: str):
    if name in _EVALUATION:
        from raumvo_jax import evaluation

        return getattr(evaluation, name)
    raise AttributeError(f"module 'raumvo_jax' has no attribute {name!r}")
