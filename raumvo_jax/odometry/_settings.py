"""Odometry settings and the table of modes: which rotation and translation source each mode uses."""

from __future__ import annotations

import dataclasses

import numpy as np

from raumvo_jax.f2f import check_robust

#: mode -> (rotation source, translation source); the sources are named in ``SOURCE_NEEDS``.
#: ``pose_net`` is Simple-Mono-VO; ``raumvo`` the paper's method (F2F rotation, pose-network
#: translation); ``pnp`` the depth network + matches + PnP with RANSAC; ``f2f_pnp`` F2F rotation
#: with PnP translation; ``scale_aligned`` F2F rotation with a translation direction (F2F's or
#: the essential matrix's) scaled by the paper's depth alignment.
MODE_SOURCES: dict[str, tuple[str, str]] = {
    "pose_net": ("pose_net", "pose_net"),
    "raumvo": ("f2f", "pose_net"),
    "pnp": ("pnp", "pnp"),
    "f2f_pnp": ("f2f", "pnp"),
    "scale_aligned": ("f2f", "scale"),
}
#: source -> the inputs it needs beyond frames and the pose network
SOURCE_NEEDS: dict[str, frozenset[str]] = {
    "pose_net": frozenset(),
    "f2f": frozenset({"matches"}),
    "pnp": frozenset({"matches", "depth"}),
    "scale": frozenset({"matches", "depth"}),
}

MODES = tuple(MODE_SOURCES)
F2F_INITS = ("pose_net", "identity", "constant")
SCALE_SOURCES = ("f2f", "essential")


def _modes_needing(what: str) -> frozenset[str]:
    return frozenset(m for m, sources in MODE_SOURCES.items() if any(what in SOURCE_NEEDS[s] for s in sources))


MODES_NEEDING_MATCHES = _modes_needing("matches")
MODES_NEEDING_DEPTH = _modes_needing("depth")
MODES_USING_F2F = frozenset(m for m, sources in MODE_SOURCES.items() if "f2f" in sources)


def check_mode(mode: str, f2f_init: str = "pose_net", scale_source: str = "f2f") -> None:
    """Raise ``ValueError`` naming the argument when a mode, start or scale source is unknown."""
    if mode not in MODES:
        raise ValueError(f"odometry: unknown mode {mode!r}; choose one of {', '.join(MODES)}")
    if f2f_init not in F2F_INITS:
        raise ValueError(f"odometry: unknown f2f_init {f2f_init!r}; choose one of {', '.join(F2F_INITS)}")
    if scale_source not in SCALE_SOURCES:
        raise ValueError(f"odometry: unknown scale_source {scale_source!r}; choose one of {', '.join(SCALE_SOURCES)}")


@dataclasses.dataclass(frozen=True)
class OdometrySettings:
    """How a sequence is turned into a trajectory (checked when made: one-line ``ValueError``).

    mode: one of ``MODES``. f2f_init: one of ``F2F_INITS`` (where the F2F solve starts: the
    pose network's rotation as in the paper, the identity, or ``constant``: the previous pair's
    F2F rotation). scale_source: translation direction the ``scale_aligned`` mode scales
    (``f2f`` or ``essential``). batch_size: pairs per pose-network (and F2F) call; the last
    batch is padded so that one shape is compiled. confidence_threshold: matches below it get
    weight 0 (paper: 0.9). max_matches: matches per pair kept (the most confident), padding to a
    fixed size so F2F compiles once. min_matches: fewer confident matches than this and F2F
    (PnP, scale alignment) is not tried for the pair: the pose network is used. f2f_max_steps:
    Levenberg-Marquardt steps of the F2F solve. f2f_robust: None (the paper's plain solve) or a
    name of ``raumvo_jax.f2f.ROBUST_MODES`` (``"consensus"``: MSAC plus reweighting, for matches
    with outliers).
    """

    mode: str = "raumvo"
    f2f_init: str = "pose_net"
    scale_source: str = "f2f"
    batch_size: int = 8
    confidence_threshold: float = 0.9
    max_matches: int = 512
    min_matches: int = 8
    f2f_max_steps: int = 50
    f2f_robust: str | None = None

    def __post_init__(self):
        check_mode(self.mode, self.f2f_init, self.scale_source)
        check_robust(self.f2f_robust)
        for name in ("batch_size", "max_matches", "min_matches", "f2f_max_steps"):
            value = getattr(self, name)
            if not isinstance(value, (int, np.integer)) or value < 1:
                raise ValueError(f"OdometrySettings: '{name}' must be a positive integer, got {value!r}")
        if not 0.0 <= float(self.confidence_threshold) <= 1.0:
            raise ValueError(
                f"OdometrySettings: 'confidence_threshold' must be in [0, 1], got {self.confidence_threshold!r}"
            )

    @property
    def sources(self) -> tuple[str, str]:
        """(rotation source, translation source) of the mode."""
        return MODE_SOURCES[self.mode]
