"""The registry of sources: a mode's estimators built from its settings by source name."""

from __future__ import annotations

from collections.abc import Callable, Mapping

from raumvo_jax.odometry._estimators import Estimator
from raumvo_jax.odometry._f2f_source import F2F
from raumvo_jax.odometry._settings import OdometrySettings
from raumvo_jax.odometry._two_view import PnP, ScaleAlignment


#: source name -> ``factory(settings, **fields) -> Estimator`` (the pose network is built by the
#: driver from the model's pose function: it is every mode's fallback)
SOURCES: dict[str, Callable[..., Estimator]] = {
    "f2f": F2F.from_settings,
    "pnp": PnP.from_settings,
    "scale": ScaleAlignment.from_settings,
}


def estimators_for(settings: OdometrySettings, given: Mapping[str, Estimator] | None = None) -> dict[str, Estimator]:
    """The estimators of ``settings.mode`` by source name, defaults from ``settings``.

    given: estimators to use instead of the defaults (tests, other back ends), keyed by
    source name (``f2f``, ``pnp``, ``scale``). Raises a one-line ``ValueError`` for a key
    that is no source, or when a default estimator the mode needs is missing from this build.
    """
    given = dict(given or {})
    unknown = sorted(set(given) - set(SOURCES))
    if unknown:
        raise ValueError(f"odometry: unknown estimator source(s) {', '.join(map(repr, unknown))}; "
                         f"choose from {', '.join(SOURCES)}")
    return {s: given[s] if s in given else SOURCES[s](settings)
            for s in dict.fromkeys(settings.sources) if s != "pose_net"}


def check_estimators(settings: OdometrySettings) -> None:
    """Raise ``ValueError`` now (before any work) if a default estimator the mode needs is missing."""
    estimators_for(settings)
