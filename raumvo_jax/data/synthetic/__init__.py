"""A synthetic KITTI-like driving world: city, trajectory, renderer and KITTI-layout writer.

Public API (stable; every name importable from here):

- :func:`kitti_like_intrinsics(size)` -> (3, 3) float64, KITTI's left colour camera
  (fx = 718.856 at 1241 x 376) resized to ``size = (W, H)`` (:mod:`.rig`).
- :func:`make_city(seed, extent_m)` -> :class:`City`: a Manhattan grid of streets and
  blocks; each block carries a sidewalk slab, buildings at varying set-backs and heights,
  parked cars, poles and trees, all axis-aligned boxes (world frame: x east, y north, z up,
  metres, road surface at z = 0) (:mod:`.city`).
- :func:`make_trajectory(seed, num_frames, kind)` -> (:class:`Trajectory`, :class:`City`): a
  drive through the city at 10 Hz: 0-15 m/s with bounded acceleration, stops, left and right
  turns (at most about 2.8 deg per frame), lane changes, small pitch/roll oscillation;
  ``kind="loop"`` first drives around a block (closing a loop), ``kind="noloop"`` never
  revisits an intersection (:mod:`.trajectory`).
- :class:`Renderer` (``Renderer(city, atlas, K, size).render(T_world_cam) -> (image, depth)``):
  vectorised ray casting; image (H, W, 3) float32 in [0, 1], depth (H, W) float32, metres
  along the optical axis (z), 0 where a ray hits no surface (sky) (:mod:`.renderer`, the faces
  it casts in :mod:`.faces`, the colour of a pixel in :mod:`.shading`).
- :func:`write_sequence(...)` (:mod:`.writer`) and :func:`synthesize(...)`,
  :func:`prepare_world(...)` (:mod:`.world`): the KITTI odometry layout (see
  ``docs/INTERFACES.md``), one sequence folder renamed into place only when complete.

Poses: ``T_world_cam`` of the camera (x right, y down, z forward); the files hold them in the
frame of the first camera (KITTI's convention).
"""

# Beside __all__, the street geometry, object kinds, kinematic limits and writer pieces that the tests
# and benchmarks read are importable from here as they were from the single module before the split.
from raumvo_jax.data.synthetic.city import (
    _FACADES,
    _SHOPS,
    CURB_H,
    GROUND_FLOOR_M,
    HALF_WIDTH,
    K_BUILDING,
    K_CABIN,
    K_CANOPY,
    K_CAR,
    K_POLE,
    K_SIDEWALK,
    K_TRUNK,
    LANE_INNER,
    LANE_OUTER,
    SIDEWALK_W,
    City,
    make_city,
)
from raumvo_jax.data.synthetic.renderer import Renderer
from raumvo_jax.data.synthetic.rig import (
    CAMERA_HEIGHT,
    FRAME_RATE,
    KITTI_K,
    KITTI_SIZE,
    STEREO_BASELINE,
    kitti_like_intrinsics,
)
from raumvo_jax.data.synthetic.trajectory import ACCEL_MAX, BRAKE_MAX, MAX_SPEED, Trajectory, make_trajectory
from raumvo_jax.data.synthetic.world import prepare_world, synthesize
from raumvo_jax.data.synthetic.writer import (
    _PNG_FAST,
    _calib_text,
    _write_npy,
    _write_png,
    default_route_kind,
    poses_text,
    write_sequence,
)

__all__ = [
    "KITTI_K",
    "KITTI_SIZE",
    "FRAME_RATE",
    "CAMERA_HEIGHT",
    "kitti_like_intrinsics",
    "City",
    "make_city",
    "Trajectory",
    "make_trajectory",
    "Renderer",
    "write_sequence",
    "synthesize",
    "default_route_kind",
]

