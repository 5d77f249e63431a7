"""Pure geometry: SO(3), SE(3) and pinhole cameras (numpy or JAX, no Flax).

Use the modules as namespaces: ``so3.exp``, ``se3.relative``, ``camera.project``.
"""

from raumvo_jax.geometry import camera, se3, so3
from raumvo_jax.geometry.camera import CalibrationError

__all__ = ["so3", "se3", "camera", "CalibrationError"]
