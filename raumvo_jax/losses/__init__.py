"""Losses of RAUM-VO, each a pure jit-able function (stable API).

:func:`photometric_loss` (SSIM + L1, per-pixel minimum, optional auto-mask),
:func:`smoothness_loss`, :func:`depth_consistency_loss`, :func:`rotation_loss`,
:func:`triplet_losses` (all terms of a triplet batch) and :func:`total_loss`.
"""

from raumvo_jax.losses.consistency import depth_consistency_loss
from raumvo_jax.losses.photometric import photometric_loss, reprojection_error, ssim_dissimilarity
from raumvo_jax.losses.rotation import rotation_loss
from raumvo_jax.losses.smoothness import smoothness_loss
from raumvo_jax.losses.total import LOSS_TERMS, source_poses, total_loss, triplet_losses

__all__ = ["photometric_loss", "reprojection_error", "ssim_dissimilarity", "smoothness_loss",
           "depth_consistency_loss", "rotation_loss", "triplet_losses", "total_loss", "source_poses", "LOSS_TERMS"]
