"""A synthetic KITTI-like driving world: city, trajectory, renderer and KITTI-layout writer.

Public API (stable):

- :func:`kitti_like_intrinsics(size)` -> (3, 3) float64, KITTI's left colour camera
  (fx = 718.856 at 1241 x 376) resized to ``size = (W, H)``.
- :func:`make_city(seed, extent_m)` -> :class:`City`: a Manhattan grid of streets and
  blocks; each block carries a sidewalk slab, buildings at varying set-backs and heights,
  parked cars, poles and trees, all axis-aligned boxes (world frame: x east, y north, z up,
  metres, road surface at z = 0).
- :func:`make_trajectory(seed, num_frames, kind)` -> :class:`Trajectory`: a drive through the
  city at 10 Hz: 0-15 m/s with bounded acceleration, stops, left and right turns (at most
  about 2.8 deg per frame), lane changes, small pitch/roll oscillation; ``kind="loop"`` first
  drives around a block (closing a loop), ``kind="noloop"`` never revisits an intersection.
- :class:`Renderer` (``Renderer(city, atlas, K, size).render(T_world_cam) -> (image, depth)``):
  vectorised ray casting; image (H, W, 3) float32 in [0, 1], depth (H, W) float32, metres
  along the optical axis (z), 0 where a ray hits no surface (sky).
- :func:`write_sequence(...)` and :func:`synthesize(...)`: the KITTI odometry layout (see
  ``docs/INTERFACES.md``), one sequence folder renamed into place only when complete.

Rendering, per frame: camera rays ``R_world_cam K^-1 [u, v, 1]`` at pixel centres (integer
coordinates, as ``raumvo_jax.geometry.camera``); the road is the plane z = 0; every box face
that faces the camera and lies within range is projected to a screen rectangle, and only rays
in that rectangle are intersected with the face plane (exact ray-plane hits, z-buffered).
Because a ray has z = 1 in the camera frame, its parameter at the hit IS the depth.
Shading is constant per surface (texture x per-object tint x per-orientation factor), so
the Lambertian assumption of the photometric loss holds exactly; textures are sampled
trilinearly from mip levels chosen from each pixel's footprint on the surface, and road
markings are drawn analytically with box-filtered (coverage) edges, so distant surfaces do
not alias.

Poses: ``T_world_cam`` of the camera (x right, y down, z forward); the files hold them in the
frame of the first camera (KITTI's convention).
"""

from __future__ import annotations

import io
import json
import os
import shutil
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from raumvo_jax._atomic import atomic_write_text, errors_name
from raumvo_jax.data.textures import MATERIAL_INDEX, TextureAtlas, build_atlas, sample_atlas, wrap
from raumvo_jax.geometry import camera, se3, so3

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

KITTI_K = np.array([[718.856, 0.0, 607.1928], [0.0, 718.856, 185.2157], [0.0, 0.0, 1.0]])
KITTI_SIZE = (1241, 376)
FRAME_RATE = 10.0
CAMERA_HEIGHT = 1.65
STEREO_BASELINE = 0.54
ACCEL_MAX = 2.2       # m/s^2
BRAKE_MAX = 3.0       # m/s^2
MAX_SPEED = 15.0      # m/s

HALF_WIDTH = 9.0      # street half-width, curb to centre line (m)
LANE_INNER = 1.75     # lane centre offsets to the right of the centre line (m)
LANE_OUTER = 5.25
SIDEWALK_W = 4.0
CURB_H = 0.15

# object kinds -> materials of (side faces, top face)
K_SIDEWALK, K_BUILDING, K_CAR, K_CABIN, K_POLE, K_TRUNK, K_CANOPY = range(7)
_FACADES = ("facade_brick", "facade_panel", "facade_plaster", "facade_stone")
_SHOPS = ("shop_a", "shop_b")
GROUND_FLOOR_M = 3.4


def kitti_like_intrinsics(size) -> np.ndarray:
    """KITTI's left colour camera intrinsics resized to ``size = (W, H)``: (3, 3) float64."""
    return np.asarray(camera.resize_intrinsics(KITTI_K, KITTI_SIZE, tuple(int(s) for s in size)), np.float64)


# --------------------------------------------------------------------------------------
# the city
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class City:
    """Streets and boxes of one synthetic city (world frame x east, y north, z up; metres).

    streets_x: (I,) x of the centre lines of the north-south streets (ascending);
    streets_y: (J,) y of the east-west streets; boxes: (M, 6) ``[x0, y0, z0, x1, y1, z1]``;
    kind: (M,) object kind; style: (M,) facade / shop style of buildings;
    tint: (M, 3) float32 colour factor; tex_offset: (M, 2) metres added to surface coords.
    """

    streets_x: np.ndarray
    streets_y: np.ndarray
    boxes: np.ndarray
    kind: np.ndarray
    style: np.ndarray
    tint: np.ndarray
    tex_offset: np.ndarray


def _streets(rng, extent_m: float) -> np.ndarray:
    """Centre lines of streets covering [-extent_m, extent_m], blocks 60-130 m between curbs."""
    pos = [0.0]
    while pos[-1] < extent_m:
        pos.append(pos[-1] + 2 * HALF_WIDTH + rng.uniform(60.0, 130.0))
    neg = [0.0]
    while neg[-1] > -extent_m:
        neg.append(neg[-1] - 2 * HALF_WIDTH - rng.uniform(60.0, 130.0))
    return np.array(sorted(set(neg + pos)))


def _block_objects(rng, x0, y0, x1, y1, out):
    """Append the boxes of the block between curbs x0..x1, y0..y1 to ``out`` (lists)."""
    boxes, kinds, styles, tints = out

    def add(box, kind, style=0, tint=(1.0, 1.0, 1.0)):
        boxes.append(box)
        kinds.append(kind)
        styles.append(style)
        tints.append(tint)

    add((x0, y0, 0.0, x1, y1, CURB_H), K_SIDEWALK)
    # sides: (axis along which the side runs, fixed coordinate of the curb, inward sign)
    sides = ((0, y0, +1), (0, y1, -1), (1, x0, +1), (1, x1, -1))
    for along, curb, inward in sides:
        lo, hi = (x0, x1) if along == 0 else (y0, y1)
        # buildings: lots along the side, set back from the sidewalk's inner edge
        s = lo + rng.uniform(0.0, 6.0)
        while s < hi - 8.0:
            width = rng.uniform(8.0, 26.0)
            e = min(s + width, hi - rng.uniform(0.0, 3.0))
            if e - s > 5.0 and rng.uniform() > 0.12:
                setback = rng.choice([0.0, 0.0, rng.uniform(0.5, 5.0)])
                depth = rng.uniform(10.0, 22.0)
                height = float(np.clip(rng.lognormal(np.log(14.0), 0.5), 6.0, 45.0))
                a = curb + inward * (SIDEWALK_W + setback)
                b = a + inward * depth
                c0, c1 = min(a, b), max(a, b)
                box = (s, c0, CURB_H, e, c1, height) if along == 0 else (c0, s, CURB_H, c1, e, height)
                style = int(rng.integers(0, len(_FACADES))) + 16 * int(rng.integers(0, len(_SHOPS)))
                warm = rng.uniform(0.8, 1.15)
                tint = (warm * rng.uniform(0.9, 1.1), rng.uniform(0.88, 1.08), rng.uniform(0.85, 1.1))
                add(box, K_BUILDING, style, tint)
            s = e + rng.uniform(0.0, 4.0)
        # street furniture on the sidewalk: poles and trees 0.8 m from the curb
        s = lo + rng.uniform(3.0, 12.0)
        while s < hi - 3.0:
            c = curb + inward * 0.8
            if rng.uniform() < 0.45:
                w = 0.16
                box = (s - w, c - w, CURB_H, s + w, c + w, rng.uniform(5.0, 7.0))
                add(box if along == 0 else (box[1], box[0], box[2], box[4], box[3], box[5]), K_POLE)
            else:
                w = rng.uniform(0.14, 0.22)
                top = rng.uniform(2.2, 3.2)
                box = (s - w, c - w, CURB_H, s + w, c + w, top + 0.4)
                add(box if along == 0 else (box[1], box[0], box[2], box[4], box[3], box[5]), K_TRUNK)
                r = rng.uniform(1.2, 2.0)
                box = (s - r, c - r, top, s + r, c + r, top + rng.uniform(2.0, 3.5))
                green = rng.uniform(0.8, 1.2)
                add(box if along == 0 else (box[1], box[0], box[2], box[4], box[3], box[5]), K_CANOPY, 0,
                    (rng.uniform(0.85, 1.1), green, rng.uniform(0.8, 1.1)))
            s += rng.uniform(8.0, 25.0)
        # parked cars in the parking strip beside the curb, away from intersections
        s = lo + 12.0 + rng.uniform(0.0, 8.0)
        while s < hi - 16.0:
            if rng.uniform() < 0.55:
                length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
                c = curb - inward * (0.35 + width / 2)
                colour = rng.choice(np.array([(0.9, 0.9, 0.92), (0.15, 0.15, 0.17), (0.7, 0.12, 0.1), (0.2, 0.3, 0.6),
                                              (0.55, 0.56, 0.58), (0.85, 0.75, 0.3), (0.25, 0.45, 0.3)]))
                colour = tuple(float(v) for v in np.clip(colour * rng.uniform(0.9, 1.1, 3), 0.05, 1.0))
                body = (s, c - width / 2, 0.3, s + length, c + width / 2, rng.uniform(0.95, 1.15))
                cab = (s + 0.25 * length, c - width / 2 + 0.1, body[5], s + 0.8 * length, c + width / 2 - 0.1,
                       body[5] + rng.uniform(0.4, 0.55))
                for box, kind in ((body, K_CAR), (cab, K_CABIN)):
                    add(box if along == 0 else (box[1], box[0], box[2], box[4], box[3], box[5]), kind, 0, colour)
                s += length + rng.uniform(0.8, 3.0)
            else:
                s += rng.uniform(4.0, 15.0)


def make_city(seed: int, extent_m: float = 800.0, near=None, near_radius_m: float = 220.0) -> City:
    """A city covering [-extent_m, extent_m]^2, deterministic by ``seed``.

    near: optional (P, 2) points (a route); only blocks within ``near_radius_m`` of one of
    them get objects (the rest are never seen), which keeps long sequences cheap.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC17]))
    streets_x = _streets(rng, extent_m)
    streets_y = _streets(rng, extent_m)
    out = ([], [], [], [])
    for i in range(len(streets_x) - 1):
        for j in range(len(streets_y) - 1):
            # every block gets its own stream so that the city does not depend on ``near``
            brng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB10C, i, j]))
            x0, x1 = streets_x[i] + HALF_WIDTH, streets_x[i + 1] - HALF_WIDTH
            y0, y1 = streets_y[j] + HALF_WIDTH, streets_y[j + 1] - HALF_WIDTH
            if near is not None:
                px = np.clip(near[:, 0], x0, x1)
                py = np.clip(near[:, 1], y0, y1)
                if np.min(np.hypot(px - near[:, 0], py - near[:, 1])) > near_radius_m:
                    continue
            _block_objects(brng, x0, y0, x1, y1, out)
    boxes, kinds, styles, tints = out
    boxes = np.array(boxes, np.float64).reshape(-1, 6)
    trng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E0]))
    return City(streets_x=streets_x, streets_y=streets_y, boxes=boxes,
                kind=np.array(kinds, np.int64), style=np.array(styles, np.int64),
                tint=np.array(tints, np.float32).reshape(-1, 3),
                tex_offset=trng.uniform(0.0, 50.0, (len(boxes), 2)))


# --------------------------------------------------------------------------------------
# the trajectory
# --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Trajectory:
    """A drive sampled at 10 Hz.

    T_world_cam: (N, 4, 4) float64 camera poses in the city frame; speed: (N,) m/s;
    times: (N,) s; kind: route kind; route: (K, 2) int grid indices of the intersections.
    ``kitti_poses`` are the same poses in the frame of the first camera.
    """

    T_world_cam: np.ndarray
    speed: np.ndarray
    times: np.ndarray
    kind: str
    route: np.ndarray
    positions_2d: np.ndarray = field(repr=False)

    @property
    def kitti_poses(self) -> np.ndarray:
        return se3.relative(self.T_world_cam[:1], self.T_world_cam)


_DIRS = np.array([(0, 1), (1, 0), (0, -1), (-1, 0)])  # N, E, S, W as (di, dj)


def _route(rng, kind: str, streets_x, streets_y, length_m: float):
    """Intersections (K, 2) grid indices and the heading index of every leg."""
    ni, nj = len(streets_x), len(streets_y)
    i, j = ni // 2, nj // 2
    if kind == "loop" and length_m < 2500.0:
        # start beside the smallest block near the centre, so that short sequences close the loop
        cands = [(a, b) for a in range(i - 2, i + 3) for b in range(j - 2, j + 3)]
        i, j = min(cands, key=lambda c: (streets_x[c[0] + 1] - streets_x[c[0]]) + (streets_y[c[1] + 1] - streets_y[c[1]]))
    heading = 0
    nodes = [(i, j)]

    def leg_len(a, b):
        return abs(streets_x[b[0]] - streets_x[a[0]]) + abs(streets_y[b[1]] - streets_y[a[1]])

    total = 0.0
    plan = []
    if kind == "loop":
        w, h = (1, 1) if length_m < 2500.0 else (int(rng.integers(1, 3)), int(rng.integers(1, 3)))
        plan = [0] * h + [1] * w + [2] * h + [3] * w + [0]
    while total < length_m or plan:
        if plan:
            new = plan.pop(0)
        elif kind == "noloop":
            # a staircase north/east: never turns back, so never revisits an intersection
            new = heading if rng.uniform() < 0.6 else (1 if heading == 0 else 0)
        else:
            r = rng.uniform()
            new = heading if r < 0.5 else (heading + 1) % 4 if r < 0.75 else (heading + 3) % 4
        ni_, nj_ = nodes[-1][0] + _DIRS[new][0], nodes[-1][1] + _DIRS[new][1]
        if not (1 <= ni_ < ni - 1 and 1 <= nj_ < nj - 1):
            if kind == "noloop":
                raise ValueError("synthetic city too small for the route; increase extent_m")
            # turn towards the centre instead of leaving the grid
            for new in ((heading + 1) % 4, (heading + 3) % 4):
                ni_, nj_ = nodes[-1][0] + _DIRS[new][0], nodes[-1][1] + _DIRS[new][1]
                if 1 <= ni_ < ni - 1 and 1 <= nj_ < nj - 1:
                    break
        heading = new
        total += leg_len(nodes[-1], (ni_, nj_))
        nodes.append((ni_, nj_))
    return np.array(nodes)


def _path(rng, nodes, streets_x, streets_y, ds=0.05):
    """Dense path along the route: positions (P, 2), heading (P,), curvature (P,), node s (K,)."""
    C = np.stack([streets_x[nodes[:, 0]], streets_y[nodes[:, 1]]], axis=1)
    d = np.diff(C, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    o = LANE_INNER
    # turn at node k (between leg k-1 and leg k): +1 right, -1 left, 0 straight
    turn = np.zeros(len(nodes), np.int64)
    radius = np.zeros(len(nodes))
    for k in range(1, len(nodes) - 1):
        cross = d[k - 1, 0] * d[k, 1] - d[k - 1, 1] * d[k, 0]
        if abs(cross) > 0.5:
            turn[k] = 1 if cross < 0 else -1
            radius[k] = rng.uniform(6.0, 7.0) if turn[k] == 1 else rng.uniform(9.5, 11.0)
    pts, head, curv = [], [], []
    for k in range(len(nodes) - 1):
        L = float(np.linalg.norm(C[k + 1] - C[k]))
        # straight part: where the previous turn ends to where the next begins
        s0 = 0.0 if turn[k] == 0 else (o + radius[k] if turn[k] == 1 else radius[k] - o)
        s1 = L - (0.0 if turn[k + 1] == 0 else (o + radius[k + 1] if turn[k + 1] == 1 else radius[k + 1] - o))
        if k == 0:
            s0 = L / 2  # start mid-block
        s = np.arange(s0, s1, ds)
        lateral = np.full_like(s, o)
        dlat = np.zeros_like(s)
        ddlat = np.zeros_like(s)
        # lane change to the outer lane and back on long straights
        if s1 - s0 > 120.0 and rng.uniform() < 0.6:
            ramp = rng.uniform(35.0, 50.0)
            a = rng.uniform(s0 + 15.0, s0 + 0.4 * (s1 - s0))
            b_lo, b_hi = max(a + ramp + 10.0, s0 + 0.55 * (s1 - s0)), s1 - ramp - 15.0
            # change out and back within the leg: every turn starts and ends in the inner lane
            changes = ((a, 1.0), (rng.uniform(b_lo, b_hi), -1.0)) if b_hi > b_lo else ()
            for start, sign in changes:
                x = np.clip((s - start) / ramp, 0.0, 1.0)
                inside = (x > 0) & (x < 1)
                step = LANE_OUTER - LANE_INNER
                lateral += sign * step * (0.5 - 0.5 * np.cos(np.pi * x))
                dlat += sign * step * np.where(inside, 0.5 * np.pi / ramp * np.sin(np.pi * x), 0.0)
                ddlat += sign * step * np.where(inside, 0.5 * (np.pi / ramp) ** 2 * np.cos(np.pi * x), 0.0)
        p = C[k][None] + s[:, None] * d[k][None] + lateral[:, None] * right[k][None]
        h0 = np.arctan2(d[k, 1], d[k, 0])
        # the lateral offset is to the right: heading turns clockwise (negative) as it grows
        pts.append(p)
        head.append(h0 - np.arctan(dlat))
        curv.append(-ddlat / (1 + dlat ** 2) ** 1.5)
        if k + 1 < len(nodes) - 1 and turn[k + 1] != 0:
            R, tk = radius[k + 1], turn[k + 1]
            corner = C[k + 1] + o * right[k] + (-o if tk == 1 else o) * d[k]
            start = corner - R * d[k]
            centre = start + (R * right[k] if tk == 1 else -R * right[k])
            a0 = np.arctan2(start[1] - centre[1], start[0] - centre[0])
            dphi = -np.pi / 2 if tk == 1 else np.pi / 2
            n = max(int(abs(dphi) * R / ds), 2)
            phi = a0 + dphi * (np.arange(n) / n)
            pts.append(centre[None] + R * np.stack([np.cos(phi), np.sin(phi)], axis=1))
            head.append(h0 + (phi - a0))
            curv.append(np.full(n, -1.0 / R if tk == 1 else 1.0 / R))
    pts = np.concatenate(pts)
    head = np.unwrap(np.concatenate(head))
    curv = np.concatenate(curv)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return pts, head, curv, s


def make_trajectory(seed: int, num_frames: int, kind: str = "loop", city_seed: int | None = None,
                    extent_m: float | None = None) -> tuple[Trajectory, City]:
    """Drive ``num_frames`` frames (10 Hz) through the city of ``city_seed`` (default ``seed``).

    Returns the :class:`Trajectory` and the :class:`City` (with objects only near the route).
    """
    if kind not in ("loop", "noloop"):
        raise ValueError(f"make_trajectory: kind must be 'loop' or 'noloop', got {kind!r}")
    if num_frames < 1:
        raise ValueError(f"make_trajectory: num_frames must be >= 1, got {num_frames}")
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7AA]))
    city_seed = seed if city_seed is None else city_seed
    length_m = num_frames * 15.0 / FRAME_RATE + 300.0
    extent = extent_m if extent_m is not None else length_m + 400.0
    srng = np.random.default_rng(np.random.SeedSequence([int(city_seed), 0xC17]))
    streets_x, streets_y = _streets(srng, extent), _streets(srng, extent)
    nodes = _route(rng, kind, streets_x, streets_y, length_m)
    pts, head, curv, s_path = _path(rng, nodes, streets_x, streets_y)

    # speed limits along the path: per-leg cruise speed, yaw rate and lateral acceleration
    omega_max = np.deg2rad(2.8) * FRAME_RATE
    a_lat = 2.5
    node_s = []
    # distance along the path of each intersection: nearest path point to each node centre
    C = np.stack([streets_x[nodes[:, 0]], streets_y[nodes[:, 1]]], axis=1)
    for c in C[1:-1]:
        node_s.append(s_path[int(np.argmin(np.sum((pts - c[None]) ** 2, axis=1)))])
    node_s = np.array(node_s)
    cruise_legs = rng.uniform(7.0, MAX_SPEED, len(node_s) + 1)
    cruise_legs[rng.uniform(size=len(cruise_legs)) < 0.3] = MAX_SPEED
    # the first circuit of a loop route (4 legs and the way back to the start) is driven briskly
    # and without stops, so that a sequence of a few hundred frames closes its loop
    n_loop = 5 if kind == "loop" else 0
    cruise_legs[:n_loop] = rng.uniform(12.0, MAX_SPEED, min(n_loop, len(cruise_legs)))
    leg_of = np.searchsorted(node_s, s_path)
    k_abs = np.abs(curv)
    v_lim = np.minimum(cruise_legs[leg_of], np.minimum(omega_max / np.maximum(k_abs, 1e-9),
                                                        np.sqrt(a_lat / np.maximum(k_abs, 1e-9))))
    # braking envelope: the fastest speed from which v_lim ahead is reachable at b_max
    b_max, a_max, dt = BRAKE_MAX, ACCEL_MAX, 1.0 / FRAME_RATE
    ds = np.diff(s_path)
    v_env = v_lim.copy()
    for k in range(len(v_env) - 2, -1, -1):
        v_env[k] = min(v_env[k], np.sqrt(v_env[k + 1] ** 2 + 2 * b_max * ds[k]))
    # stops before some intersections (stop line 11 m before the centre) and sometimes mid-block
    stops = [(sn - 11.0, int(rng.integers(10, 40))) for k, sn in enumerate(node_s)
             if rng.uniform() < 0.3 and k >= n_loop]
    stops = [st for st in stops if st[0] > 30.0]
    stops.sort()

    v = 0.0 if rng.uniform() < 0.5 and kind != "loop" else float(v_env[0])
    s = 0.0
    dwell = 0
    speeds, ss = [], []
    for _ in range(num_frames):
        speeds.append(v)
        ss.append(s)
        if dwell > 0:
            dwell -= 1
            if dwell == 0:
                stops.pop(0)
            continue
        target = float(np.interp(s + v * dt, s_path, v_env))
        if stops:
            d = stops[0][0] - s
            disc = (b_max * dt) ** 2 + 4 * (2 * b_max * d - b_max * dt * v)
            target = min(target, 0.0 if disc < 0 else max(0.0, (-b_max * dt + np.sqrt(disc)) / 2))
        v_new = float(np.clip(target, max(0.0, v - b_max * dt), v + a_max * dt))
        stopped = bool(stops) and v_new < 0.05 and v <= b_max * dt and stops[0][0] - s < 2.0
        if stopped:
            v_new = 0.0  # within the braking bound, since v <= b_max dt
            dwell = stops[0][1]
        s += 0.5 * (v + v_new) * dt
        v = v_new
    speeds = np.array(speeds)
    ss = np.array(ss)
    if ss[-1] > s_path[-1]:
        raise ValueError("make_trajectory: route too short for the requested frames")
    x = np.interp(ss, s_path, pts[:, 0])
    y = np.interp(ss, s_path, pts[:, 1])
    yaw = np.interp(ss, s_path, head)
    kappa = np.interp(ss, s_path, curv)

    # suspension: pitch follows the (smoothed) longitudinal acceleration, roll the lateral one
    t = np.arange(num_frames) / FRAME_RATE
    accel = np.gradient(speeds, dt) if num_frames > 1 else np.zeros(1)
    alpha = 0.3
    acc_s = np.zeros_like(accel)
    lat_s = np.zeros_like(accel)
    lat = speeds ** 2 * kappa
    for k in range(num_frames):
        acc_s[k] = accel[k] if k == 0 else (1 - alpha) * acc_s[k - 1] + alpha * accel[k]
        lat_s[k] = lat[k] if k == 0 else (1 - alpha) * lat_s[k - 1] + alpha * lat[k]
    ph = rng.uniform(0, 2 * np.pi, 4)
    moving = np.clip(speeds / 3.0, 0.0, 1.0)
    pitch = np.deg2rad(0.25 * acc_s + moving * (0.25 * np.sin(2 * np.pi * 0.9 * t + ph[0])
                                               + 0.1 * np.sin(2 * np.pi * 2.3 * t + ph[1])))
    roll = np.deg2rad(-0.3 * lat_s + moving * 0.2 * np.sin(2 * np.pi * 0.7 * t + ph[2]))
    height = CAMERA_HEIGHT + 0.01 * moving * np.sin(2 * np.pi * 1.3 * t + ph[3])

    # camera axes in the world: x right, y down, z forward (yaw about world z)
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=1)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), fwd.shape)
    R_w_c0 = np.stack([right, down, fwd], axis=2)
    # pitch about the camera x axis (positive = looking up), roll about the optical axis
    R_pitch = so3.exp(np.stack([-pitch, np.zeros_like(pitch), np.zeros_like(pitch)], axis=1))
    R_roll = so3.exp(np.stack([np.zeros_like(roll), np.zeros_like(roll), roll], axis=1))
    R = R_w_c0 @ R_pitch @ R_roll
    pos = np.stack([x, y, height], axis=1)
    T = se3.from_rotation_translation(R, pos)
    city = make_city(city_seed, extent, near=np.stack([x, y], axis=1)[:: max(1, num_frames // 400)])
    traj = Trajectory(T_world_cam=T, speed=speeds, times=t, kind=kind, route=nodes,
                      positions_2d=np.stack([x, y], axis=1))
    return traj, city


# --------------------------------------------------------------------------------------
# the renderer
# --------------------------------------------------------------------------------------

_SHADE = {  # constant per face orientation (axis, sign): a fixed, view-independent light
    (2, 1): 1.0, (2, -1): 0.55, (0, 1): 0.86, (0, -1): 0.7, (1, 1): 0.78, (1, -1): 0.64,
}


class Renderer:
    """Ray-casting renderer of a :class:`City`.

    ``Renderer(city, atlas, K, size, max_range_m=250.0, mip_bias=0.5)``; ``render(T_world_cam)``
    -> ``(image (H, W, 3) float32 in [0, 1], depth (H, W) float32 m, 0 = sky)``.
    ``mip_bias`` shifts the mip level (texels per pixel footprint, log2): positive values
    blur slightly, as a real lens does, so bilinear resampling of the rendered images (view
    synthesis) reproduces them closely.
    """

    _TILE = 8
    _SMALL = 256  # faces whose screen rectangle has fewer pixels are ray-cast together

    def __init__(self, city: City, atlas: TextureAtlas, K, size, max_range_m: float = 250.0, mip_bias: float = 0.5,
                 noise_std: float = 0.0, seed: int = 0):
        self.city = city
        self.atlas = atlas
        self.K = np.asarray(K, np.float64)
        self.size = (int(size[0]), int(size[1]))
        self.max_range = float(max_range_m)
        self.mip_bias = float(mip_bias)
        self.noise_std = float(noise_std)
        self._noise_rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x5E5]))
        W, H = self.size
        grid = camera.pixel_grid(H, W, "float64")
        u, v = grid[..., 0], grid[..., 1]
        self._rays_cam = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                                   np.ones_like(u)], axis=0).reshape(3, -1)  # (3, H*W), z = 1
        self._focal = 0.5 * (self.K[0, 0] + self.K[1, 1])
        # float32 copies for the per-frame arithmetic; |R ray| = |ray|, so 1 / |ray| is per pixel fixed
        self._rays32 = self._rays_cam.astype(np.float32).reshape(3, H, W)
        self._inv_ray_norm = (1.0 / np.linalg.norm(self._rays_cam, axis=0)).astype(np.float32).reshape(H, W)
        self._build_faces()

    def _build_faces(self):
        c = self.city
        M = len(c.boxes)
        axis = np.tile(np.array([0, 0, 1, 1, 2, 2]), M)
        sign = np.tile(np.array([-1, 1, -1, 1, -1, 1]), M)
        box = np.repeat(np.arange(M), 6)
        b = c.boxes[box]
        plane = np.where(sign > 0, b[np.arange(6 * M), axis + 3], b[np.arange(6 * M), axis])
        other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
        lo = np.stack([b[np.arange(6 * M), other[:, 0]], b[np.arange(6 * M), other[:, 1]]], axis=1)
        hi = np.stack([b[np.arange(6 * M), other[:, 0] + 3], b[np.arange(6 * M), other[:, 1] + 3]], axis=1)
        kind = c.kind[box]
        style = c.style[box]
        top = (axis == 2) & (sign > 0)
        mat = np.zeros(6 * M, np.int64)
        mat[kind == K_SIDEWALK] = np.where(top[kind == K_SIDEWALK], MATERIAL_INDEX["paving"], MATERIAL_INDEX["curb"])
        bsel = kind == K_BUILDING
        facade = np.array([MATERIAL_INDEX[n] for n in _FACADES])[style[bsel] % 16]
        mat[bsel] = np.where(top[bsel], MATERIAL_INDEX["roof"], facade)
        mat[kind == K_CAR] = MATERIAL_INDEX["carpaint"]
        csel = kind == K_CABIN
        mat[csel] = np.where(top[csel], MATERIAL_INDEX["carpaint"], MATERIAL_INDEX["glass"])
        mat[kind == K_POLE] = MATERIAL_INDEX["metal"]
        mat[kind == K_TRUNK] = MATERIAL_INDEX["bark"]
        mat[kind == K_CANOPY] = MATERIAL_INDEX["foliage"]
        shop = np.full(6 * M, -1, np.int64)
        shop[bsel] = np.array([MATERIAL_INDEX[n] for n in _SHOPS])[style[bsel] // 16]
        shade = np.array([_SHADE[(int(a), int(s))] for a, s in zip([0, 0, 1, 1, 2, 2], [-1, 1, -1, 1, -1, 1])])
        tint = c.tint[box] * np.tile(shade, M)[:, None].astype(np.float32)
        # the bottom faces of objects standing on the ground are never visible
        keep = ~((axis == 2) & (sign < 0) & (b[:, 2] <= CURB_H + 1e-6))
        self.f_axis, self.f_sign, self.f_plane = axis[keep], sign[keep], plane[keep]
        self.f_lo, self.f_hi = lo[keep], hi[keep]
        self.f_mat, self.f_shop, self.f_tint = mat[keep], shop[keep], tint[keep]
        self.f_box = box[keep]
        self.f_off = c.tex_offset[box[keep]]
        self.f_corners = self._corners()
        centre = 0.5 * (c.boxes[:, :3] + c.boxes[:, 3:])
        self._box_centre = centre
        self._box_radius = 0.5 * np.linalg.norm(c.boxes[:, 3:] - c.boxes[:, :3], axis=1)

    def _corners(self):
        F = len(self.f_axis)
        corners = np.zeros((F, 4, 3))
        other = np.array([[1, 2], [0, 2], [0, 1]])[self.f_axis]
        rows = np.arange(F)
        for k, (i1, i2) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
            corners[rows, k, self.f_axis] = self.f_plane
            corners[rows, k, other[:, 0]] = np.where(i1, self.f_hi[:, 0], self.f_lo[:, 0])
            corners[rows, k, other[:, 1]] = np.where(i2, self.f_hi[:, 1], self.f_lo[:, 1])
        return corners

    def _visible_faces(self, R, o):
        """Indices of faces that face the camera, within range, and their screen rectangles."""
        W, H = self.size
        near = 0.05
        dist = np.linalg.norm(self._box_centre[:, :2] - o[None, :2], axis=1) - self._box_radius
        box_ok = np.zeros(len(self._box_centre) + 1, bool)
        box_ok[:-1] = dist < self.max_range
        cand = np.nonzero(box_ok[self.f_box])[0]
        facing = self.f_sign[cand] * (o[self.f_axis[cand]] - self.f_plane[cand]) > 0
        cand = cand[facing]
        # (F, 4, 3) camera frame (R = R_world_cam); einsum, not matmul: BLAS threads spin on 2 cores
        P = np.einsum("fci,ij->fcj", self.f_corners[cand] - o[None, None], R)
        z = P[..., 2]
        front = z > near
        anyfront = front.any(axis=1)
        cand, P, z, front = cand[anyfront], P[anyfront], z[anyfront], front[anyfront]
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            zc = np.maximum(z, near)
            u = np.where(front, fx * P[..., 0] / zc + cx, np.nan)
            v = np.where(front, fy * P[..., 1] / zc + cy, np.nan)
            # edges crossing the near plane: add their intersection with it
            Pn = np.roll(P, -1, axis=1)
            zn = Pn[..., 2]
            cross = front != np.roll(front, -1, axis=1)
            a = (near - z) / (zn - z)
            X = P + a[..., None] * (Pn - P)
            ue = np.where(cross, fx * X[..., 0] / near + cx, np.nan)
            ve = np.where(cross, fy * X[..., 1] / near + cy, np.nan)
        uu = np.concatenate([u, ue], axis=1)
        vv = np.concatenate([v, ve], axis=1)
        u0 = np.floor(np.nanmin(uu, axis=1)) - 1
        u1 = np.ceil(np.nanmax(uu, axis=1)) + 2
        v0 = np.floor(np.nanmin(vv, axis=1)) - 1
        v1 = np.ceil(np.nanmax(vv, axis=1)) + 2
        u0, v0 = np.clip(u0, 0, W), np.clip(v0, 0, H)
        u1, v1 = np.clip(u1, 0, W), np.clip(v1, 0, H)
        ok = (u1 > u0) & (v1 > v0)
        rect = np.stack([v0, v1, u0, u1], axis=1)[ok].astype(np.int64)
        # nearest depth of each face (its corners, or the near plane when it straddles it),
        # so that faces can be drawn front to back and hidden ones skipped
        zmin = np.where(front.all(axis=1), z.min(axis=1), near)[ok]
        order = np.argsort(zmin, kind="stable")
        return cand[ok][order], rect[order], zmin[order]

    def _world_rays(self, R):
        """R_world_cam @ [x, y, 1] of every pixel in float32, (3, H, W): 12 passes, no matmul."""
        x, y = self._rays32[0], self._rays32[1]
        D = np.empty_like(self._rays32)
        tmp = np.empty_like(x)
        R32 = R.astype(np.float32)
        for i in range(3):
            np.multiply(x, R32[i, 0], out=D[i])
            np.multiply(y, R32[i, 1], out=tmp)
            D[i] += tmp
            D[i] += R32[i, 2]
        return D

    def render(self, T_world_cam):
        """Image (H, W, 3) float32 in [0, 1] and depth (H, W) float32 metres (0 = no surface)."""
        T = np.asarray(T_world_cam, np.float64)
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise ValueError(f"Renderer.render: 'T_world_cam' must be a finite (4, 4) pose, got shape {T.shape}")
        W, H = self.size
        R, o = T[:3, :3], T[:3, 3]
        D = self._world_rays(R)  # (3, H, W) world-frame rays, camera z = 1
        with np.errstate(divide="ignore", invalid="ignore"):
            Z = np.where(D[2] < 0, np.float32(-o[2]) / D[2], np.float32(np.inf)).astype(np.float32)
        Fid = np.where(np.isfinite(Z), 1, 0).astype(np.int64)  # 0 sky, 1 road, 2 + k: drawn[k]
        drawn = []
        faces, rects, zmins = self._visible_faces(R, o)
        near = np.float32(0.05)
        others = ((1, 2), (0, 2), (0, 1))
        # hierarchical z: the farthest depth of every TILE x TILE tile, for occlusion culling
        TILE = self._TILE
        Ht, Wt = -(-H // TILE), -(-W // TILE)
        Zpad = np.full((Ht * TILE, Wt * TILE), np.inf, np.float32)
        Zpad[:H, :W] = Z
        Z = Zpad[:H, :W]
        Zt = Zpad.reshape(Ht, TILE, Wt, TILE).max(axis=(1, 3))
        # per-face scalars relative to the camera, as Python floats for the loop below
        ax = self.f_axis[faces]
        oth = np.array(others)[ax]
        plane_rel = (self.f_plane[faces] - o[ax]).tolist()
        lo1 = (self.f_lo[faces, 0] - o[oth[:, 0]]).tolist()
        hi1 = (self.f_hi[faces, 0] - o[oth[:, 0]]).tolist()
        lo2 = (self.f_lo[faces, 1] - o[oth[:, 1]]).tolist()
        hi2 = (self.f_hi[faces, 1] - o[oth[:, 1]]).tolist()
        area = (rects[:, 1] - rects[:, 0]) * (rects[:, 3] - rects[:, 2])
        small = area < self._SMALL
        ax_list = ax.tolist()
        with np.errstate(divide="ignore", invalid="ignore"):
            for k, (f, (r0, r1, c0, c1), zmin, is_small) in enumerate(
                    zip(faces.tolist(), rects.tolist(), zmins.tolist(), small.tolist())):
                if is_small:
                    continue
                tr0, tr1, tc0, tc1 = r0 // TILE, -(-r1 // TILE), c0 // TILE, -(-c1 // TILE)
                if Zt[tr0:tr1, tc0:tc1].max() <= zmin:
                    continue  # everything in its rectangle is nearer: hidden
                a = ax_list[k]
                b1, b2 = others[a]
                Zs = Z[r0:r1, c0:c1]
                t = np.float32(plane_rel[k]) / D[a, r0:r1, c0:c1]
                p = t * D[b1, r0:r1, c0:c1]
                m = p >= lo1[k]
                m &= p <= hi1[k]
                np.multiply(t, D[b2, r0:r1, c0:c1], out=p)
                m &= p >= lo2[k]
                m &= p <= hi2[k]
                m &= t > near
                m &= t < Zs
                np.copyto(Zs, t, where=m)
                np.copyto(Fid[r0:r1, c0:c1], len(drawn) + 2, where=m)
                drawn.append(f)
                if (tr1 - tr0) * (tc1 - tc0) >= 4:
                    # a stale tile maximum only culls less, so small faces skip the update
                    blk = Zpad[tr0 * TILE:tr1 * TILE, tc0 * TILE:tc1 * TILE]
                    Zt[tr0:tr1, tc0:tc1] = blk.reshape(tr1 - tr0, TILE, tc1 - tc0, TILE).max(axis=(1, 3))
            if small.any():
                self._raster_small(D, Zpad, Fid, drawn, faces[small], rects[small], ax[small], oth[small],
                                   np.asarray(plane_rel)[small], np.asarray(lo1)[small], np.asarray(hi1)[small],
                                   np.asarray(lo2)[small], np.asarray(hi2)[small])
        image = self._shade(D, Z, Fid, np.array(drawn, np.int64), o)
        depth = np.where(np.isfinite(Z), Z, 0.0).astype(np.float32)
        if self.noise_std > 0:
            image = image + self._noise_rng.normal(0.0, self.noise_std, image.shape).astype(np.float32)
        return np.clip(image, 0.0, 1.0), depth

    def _raster_small(self, D, Zpad, Fid, drawn, faces, rects, ax, oth, plane_rel, lo1, hi1, lo2, hi2):
        """Ray-cast many small faces at once: every (pixel, face) pair of their rectangles in one
        vectorised pass, the nearest hit per pixel by sorting (after the large faces, so it is
        the same z-buffer result as drawing them one by one). Zpad: the (padded, contiguous)
        depth buffer whose top-left (H, W) block is the image."""
        H, W = Fid.shape
        Wp = Zpad.shape[1]
        h = rects[:, 1] - rects[:, 0]
        w = rects[:, 3] - rects[:, 2]
        area = h * w
        start = np.concatenate([[0], np.cumsum(area)[:-1]])
        k = np.repeat(np.arange(len(faces)), area)
        j = np.arange(k.shape[0]) - start[k]
        wk = w[k]
        row, col = rects[k, 0] + j // wk, rects[k, 2] + j % wk
        pix = row * W + col
        pix_z = row * Wp + col
        Df = D.reshape(3, -1)
        t = plane_rel.astype(np.float32)[k] / Df[ax[k], pix]
        p1 = t * Df[oth[k, 0], pix]
        p2 = t * Df[oth[k, 1], pix]
        Zf = Zpad.reshape(-1)  # a view: Zpad is contiguous
        hit = (t > 0.05) & (t < Zf[pix_z]) & (p1 >= lo1[k]) & (p1 <= hi1[k]) & (p2 >= lo2[k]) & (p2 <= hi2[k])
        if not hit.any():
            return
        pix, pix_z, t, k = pix[hit], pix_z[hit], t[hit], k[hit]
        order = np.lexsort((t, pix))
        pix, pix_z, t, k = pix[order], pix_z[order], t[order], k[order]
        first = np.concatenate([[True], pix[1:] != pix[:-1]])
        pix, pix_z, t, k = pix[first], pix_z[first], t[first], k[first]
        winners, local = np.unique(k, return_inverse=True)
        Zf[pix_z] = t
        Fid.reshape(-1)[pix] = len(drawn) + 2 + local
        drawn.extend(faces[winners].tolist())

    def _face_table(self, drawn: np.ndarray, o: np.ndarray):
        """Per-frame shading attributes of column 0 (sky), 1 (road), 2 + k (``drawn[k]``).

        Returns ``(tab (9, F + 2) float32, axis (F + 2,) intp, mat (F + 2,) intp, shop (F + 2,)
        intp, tint (F + 2, 3) float32)``. Rows of tab, all in level-0 texels: base_u, base_v
        (texture offset of the camera position, reduced modulo the tile in float64 so that
        float32 pixel arithmetic stays precise far from the origin); cu_x, cu_y (u = base_u +
        cu . hit_xy), cv_y, cv_z; texels per metre / focal length (mip footprint). shop is the
        shop-front material (-1 none).
        """
        F = len(drawn)
        axis = np.concatenate([[2, 2], self.f_axis[drawn]]).astype(np.intp)
        mat = np.concatenate([[MATERIAL_INDEX["asphalt"]] * 2, self.f_mat[drawn]]).astype(np.intp)
        shop = np.concatenate([[-1, -1], self.f_shop[drawn]]).astype(np.intp)
        off = np.concatenate([np.zeros((2, 2)), self.f_off[drawn]])
        tint = np.concatenate([np.ones((2, 3), np.float32), self.f_tint[drawn]]).astype(np.float32)
        tile = self.atlas.tile_m[mat].astype(np.float64)
        per_m = 512.0 / tile
        u_is_y = axis == 0  # faces x = c span (y, z); y = c span (x, z); z = c span (x, y)
        v_is_y = axis == 2
        tab = np.empty((7, F + 2), np.float64)
        # vertical faces keep v = height above the road, so windows sit on floors
        tab[0] = np.mod(np.where(u_is_y, o[1], o[0]) + off[:, 0], tile) * per_m
        tab[1] = np.mod(np.where(v_is_y, o[1] + off[:, 1], o[2]), tile) * per_m
        tab[2] = ~u_is_y * per_m
        tab[3] = u_is_y * per_m
        tab[4] = v_is_y * per_m
        tab[5] = ~v_is_y * per_m
        tab[6] = per_m / self._focal
        return tab.astype(np.float32), axis, mat, shop, tint

    def _shade(self, D, Z, Fid, drawn, o):
        """Colour of every pixel: Fid (H, W) local ids (0 sky, 1 road, 2 + k = drawn[k])."""
        H, W = Z.shape
        tab, axis, mat_tab, shop_tab, tint_tab = self._face_table(drawn, o)
        Fid = Fid.astype(np.intp, copy=False)
        sky = Fid == 0
        t = np.where(sky, np.float32(0.0), Z)
        P = D * t[None]  # hit points relative to the camera (float32, small)
        tu = tab[2].take(Fid)
        tu *= P[0]
        tmp = tab[3].take(Fid)
        tmp *= P[1]
        tu += tmp
        tu += tab[0].take(Fid)
        tv = tab[4].take(Fid)
        tv *= P[1]
        np.multiply(tab[5].take(Fid), P[2], out=tmp)
        tv += tmp
        tv += tab[1].take(Fid)
        # pixel footprint on the surface (m): t / f across the ray, / cos(incidence) along it;
        # cos(incidence) = |D . n| / |D| with n the face's axis, |D| = |ray|
        HW = H * W
        ax = axis.take(Fid).reshape(-1)
        ax *= HW
        ax += np.arange(HW)
        cos_inc = np.abs(D.reshape(-1).take(ax)).reshape(H, W)
        cos_inc *= self._inv_ray_norm
        np.maximum(cos_inc, np.float32(1e-3), out=cos_inc)
        level = tab[6].take(Fid)
        level *= t
        level /= np.sqrt(cos_inc)
        np.maximum(level, np.float32(1e-6), out=level)
        np.log2(level, out=level)
        level += np.float32(self.mip_bias)
        mat = mat_tab.take(Fid)
        # ground floor of buildings: the shop-front material below GROUND_FLOOR_M
        shop = shop_tab.take(Fid)
        is_shop = (shop >= 0) & (P[2] < np.float32(GROUND_FLOOR_M - o[2]))
        np.copyto(mat, shop, where=is_shop)
        col = sample_atlas(self.atlas, mat, tu, tv, level)
        col *= tint_tab.take(Fid, axis=0)
        road = np.flatnonzero(Fid == 1)
        if road.size:
            flat = col.reshape(-1, 3)
            fp = t.reshape(-1).take(road)
            fp /= cos_inc.reshape(-1).take(road)
            fp *= np.float32(1.0 / self._focal)
            paint_w, paint_y = self._markings(P[0].reshape(-1).take(road), P[1].reshape(-1).take(road), o, fp)
            # only the few painted pixels are blended (most of the road carries no marking)
            sel = np.flatnonzero((paint_w > 0) | (paint_y > 0))
            if sel.size:
                pix = road[sel]
                c = flat[pix]
                w, y = paint_w[sel, None], paint_y[sel, None]
                c = c * (1 - w) + np.array([0.88, 0.88, 0.86], np.float32) * w
                flat[pix] = c * (1 - y) + np.array([0.86, 0.7, 0.22], np.float32) * y
        sky_pix = np.flatnonzero(sky)
        if sky_pix.size:
            elev = D[2].reshape(-1).take(sky_pix) * self._inv_ray_norm.reshape(-1).take(sky_pix)
            k = np.clip(elev / np.float32(0.45), 0.0, 1.0)[:, None]
            sky_col = np.array([0.86, 0.9, 0.95], np.float32) * (1 - k) + np.array([0.42, 0.6, 0.88], np.float32) * k
            col.reshape(-1, 3)[sky_pix] = sky_col
        return col

    def _markings(self, px, py, o, fp):
        """Coverage (white, yellow) in [0, 1] of lane markings and crosswalks at road pixels
        (camera-relative x, y and footprint fp in metres, all (N,) float32)."""
        sx = (self.city.streets_x - o[0]).astype(np.float32)
        sy = (self.city.streets_y - o[1]).astype(np.float32)

        def nearest(p, s):
            i = np.clip(np.searchsorted(s, p), 1, len(s) - 1)
            left, right = p - s[i - 1], p - s[i]
            return np.where(np.abs(left) < np.abs(right), left, right)

        dx = nearest(px, sx)  # lateral offset from the nearest north-south street's centre line
        dy = nearest(py, sy)
        fp = np.maximum(fp, 1e-3)

        def band(d, centre, width):
            return np.clip((width / 2 - np.abs(d - centre)) / fp + 0.5, 0.0, 1.0)

        def dashes(along, period, on):
            ph = wrap(along, np.float32(period))
            return np.clip(np.minimum(ph, on - ph) / fp + 0.5, 0.0, 1.0) * (ph < on + fp) + \
                np.clip((ph - period) / fp + 0.5, 0.0, 1.0)

        wx = np.abs(dx) < HALF_WIDTH
        wy = np.abs(dy) < HALF_WIDTH
        paint_w = np.zeros_like(px)
        paint_y = np.zeros_like(px)
        # world coordinates of the along-street axis, for dashes that stay put as the camera moves
        ax_x = px + np.float32(np.mod(o[0], 90.0))
        ax_y = py + np.float32(np.mod(o[1], 90.0))
        for lateral, along, on_street, dist_cross in ((dx, ax_y, wx & ~wy, np.abs(dy) - HALF_WIDTH),
                                                       (dy, ax_x, wy & ~wx, np.abs(dx) - HALF_WIDTH)):
            a = np.abs(lateral)
            yellow = band(a, 0.14, 0.12)
            white = band(a, LANE_OUTER - LANE_INNER, 0.13) * dashes(along, 9.0, 3.0) + band(a, 7.0, 0.15)
            zebra = band(dist_cross, 2.2, 3.0) * (a < 7.0) * band(wrap(lateral, np.float32(1.2)), 0.6, 0.6)
            paint_y = np.where(on_street, np.maximum(paint_y, yellow), paint_y)
            paint_w = np.where(on_street, np.maximum(paint_w, np.clip(white + zebra, 0, 1)), paint_w)
        return paint_w, paint_y


# --------------------------------------------------------------------------------------
# the writer
# --------------------------------------------------------------------------------------

def default_route_kind(index: int) -> str:
    """Route kind of sequence ``index``: even numbers drive a loop, odd ones never close one."""
    return "loop" if index % 2 == 0 else "noloop"


def _calib_text(K: np.ndarray) -> str:
    lines = []
    for name, tx in (("P0", 0.0), ("P1", -STEREO_BASELINE), ("P2", 0.0), ("P3", -STEREO_BASELINE)):
        P = np.concatenate([K, np.array([[tx * K[0, 0]], [0.0], [0.0]])], axis=1)
        lines.append(f"{name}: " + " ".join(f"{v:.12e}" for v in P.reshape(-1)))
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.eye(4)[:3].reshape(-1)))
    return "\n".join(lines) + "\n"


def _write_text(path: str, text: str) -> None:
    atomic_write_text(path, text)


def _write_bytes(path: str, data) -> None:
    """Write ``data`` with Python's file object, so a failed write is an ``OSError`` with errno and
    path (``cv2.imwrite`` only returns False; ``np.save`` on a short write raises a bare OSError
    "N requested and M written")."""
    with errors_name(path), open(path, "wb") as f:
        f.write(data)


def _write_png(path: str, bgr8: np.ndarray, params) -> None:
    ok, data = cv2.imencode(".png", bgr8, params)
    if not ok:
        raise ValueError(f"{path}: cv2 could not encode a {bgr8.shape} {bgr8.dtype} image as PNG")
    _write_bytes(path, data.tobytes())


def _write_npy(path: str, array: np.ndarray) -> None:
    buf = io.BytesIO()
    np.save(buf, array)
    _write_bytes(path, buf.getbuffer())


def poses_text(poses: np.ndarray) -> str:
    """KITTI pose lines (12 floats, row-major 3x4) of (N, 4, 4) poses."""
    return "".join(" ".join(f"{v:.12e}" for v in T[:3].reshape(-1)) + "\n" for T in poses)


# Stored (uncompressed deflate) PNG without filtering: decoding is the loader's largest cost, so
# the dataset is written for reading speed (several times faster to encode and decode than a
# compressed PNG, at about twice the bytes; still smaller than the float32 depth file beside it;
# figures in docs/notes/issue-14-docs.md). Any PNG reader (KITTI tools included) reads these files.
_PNG_FAST = [cv2.IMWRITE_PNG_COMPRESSION, 0]
if hasattr(cv2, "IMWRITE_PNG_FILTER_NONE"):
    _PNG_FAST += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_NONE]


def write_sequence(root: str, index: int, num_frames: int, size, seed: int, atlas: TextureAtlas | None = None,
                   kind: str | None = None, noise_std: float = 0.0, mip_bias: float = 0.5, progress=None) -> dict:
    """Render and write sequence ``index`` (folder name ``%02d``) under ``root`` (KITTI layout).

    Writes into ``root/sequences/.NN.partial-PID`` and renames it to ``root/sequences/NN`` only
    after every frame, calib.txt, times.txt and ``root/poses/NN.txt`` are written, so a crash
    never leaves a sequence that looks complete. Returns a summary dict.
    """
    name = f"{index:02d}"
    kind = kind or default_route_kind(index)
    seq_seed = int(np.random.SeedSequence([int(seed), int(index)]).generate_state(1)[0])
    atlas = atlas if atlas is not None else build_atlas(seed)
    traj, city = make_trajectory(seq_seed, num_frames, kind)
    K = kitti_like_intrinsics(size)
    renderer = Renderer(city, atlas, K, size, noise_std=noise_std, mip_bias=mip_bias, seed=seq_seed)
    seq_dir = os.path.join(root, "sequences")
    pose_dir = os.path.join(root, "poses")
    os.makedirs(seq_dir, exist_ok=True)
    os.makedirs(pose_dir, exist_ok=True)
    tmp = os.path.join(seq_dir, f".{name}.partial-{os.getpid()}")
    if os.path.exists(tmp):
        shutil.rmtree(tmp)
    os.makedirs(os.path.join(tmp, "image_2"))
    os.makedirs(os.path.join(tmp, "depth"))
    _write_text(os.path.join(tmp, "calib.txt"), _calib_text(K))
    _write_text(os.path.join(tmp, "times.txt"), "".join(f"{t:.6e}\n" for t in traj.times))
    png = _PNG_FAST
    for i in range(num_frames):
        image, depth = renderer.render(traj.T_world_cam[i])
        # image is in [0, 1]: scale, round and saturate to uint8 in one cv2 pass, then to BGR
        bgr8 = cv2.cvtColor(cv2.convertScaleAbs(image, alpha=255.0), cv2.COLOR_RGB2BGR)
        _write_png(os.path.join(tmp, "image_2", f"{i:06d}.png"), bgr8, png)
        _write_npy(os.path.join(tmp, "depth", f"{i:06d}.npy"), depth)
        if progress is not None:
            progress(1)
    poses = traj.kitti_poses
    _write_text(os.path.join(pose_dir, f"{name}.txt"), poses_text(poses))
    final = os.path.join(seq_dir, name)
    if os.path.exists(final):
        shutil.rmtree(final)
    os.replace(tmp, final)
    length = float(np.sum(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1)))
    return {"sequence": name, "frames": num_frames, "kind": kind, "length_m": length,
            "max_speed_mps": float(traj.speed.max()), "seed": seq_seed}


_PROGRESS_QUEUE = None


def _worker_init(queue):
    global _PROGRESS_QUEUE
    _PROGRESS_QUEUE = queue
    # one process per core: cv2's own thread pool would only oversubscribe the cores
    cv2.setNumThreads(1)


def _worker_write(root, index, num_frames, size, seed, noise_std):
    queue = _PROGRESS_QUEUE
    return write_sequence(root, index, num_frames, size, seed, noise_std=noise_std,
                          progress=(lambda n: queue.put(n)) if queue is not None else None)


def synthesize(root: str, sequences=11, num_frames: int = 500, size=(640, 192), seed: int = 0,
               overwrite: bool = False, noise_std: float = 0.0, train=None, test=None, progress: bool = True,
               workers: int = 1) -> dict:
    """Write a synthetic KITTI-like dataset; ``sequences`` is a count or a list of indices.

    Refuses a non-empty ``root`` unless ``overwrite``. ``workers`` > 1 renders that many
    sequences at once in separate processes (the output does not depend on it). Writes
    ``root/synth.json`` (settings, split: default train = 00-08, test = 09-10 where present) last.
    """
    indices = list(range(sequences)) if isinstance(sequences, int) else [int(s) for s in sequences]
    if not indices or any(i < 0 or i > 99 for i in indices):
        raise ValueError(f"synth: sequences must be 1..100 indices in 0..99, got {sequences}")
    if num_frames < 3:
        raise ValueError(f"synth: --frames must be >= 3 (a triplet), got {num_frames}")
    W, H = int(size[0]), int(size[1])
    if W < 8 or H < 8:
        raise ValueError(f"synth: --size must be at least 8x8, got {W}x{H}")
    if os.path.exists(root) and not os.path.isdir(root):
        raise ValueError(f"synth: --out {root} exists and is not a folder")
    if os.path.isdir(root) and os.listdir(root) and not overwrite:
        raise ValueError(f"synth: --out {root} is not empty (pass --overwrite to replace its sequences)")
    os.makedirs(root, exist_ok=True)
    seq_dir = os.path.join(root, "sequences")
    if os.path.isdir(seq_dir):  # leftovers of crashed runs
        for entry in os.listdir(seq_dir):
            if entry.startswith(".") and ".partial-" in entry:
                shutil.rmtree(os.path.join(seq_dir, entry), ignore_errors=True)
    if workers < 1:
        raise ValueError(f"synth: --workers must be >= 1, got {workers}")
    workers = min(int(workers), len(indices))
    summaries = []
    bar = None
    if progress:
        from tqdm import tqdm
        bar = tqdm(total=len(indices) * num_frames, unit="frame", desc="synth")
    t0 = time.perf_counter()
    try:
        if workers == 1:
            atlas = build_atlas(seed)
            for i in indices:
                summaries.append(write_sequence(root, i, num_frames, (W, H), seed, atlas=atlas, noise_std=noise_std,
                                                progress=bar.update if bar else None))
        else:
            summaries = _synthesize_parallel(root, indices, num_frames, (W, H), seed, noise_std, workers, bar)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    names = [f"{i:02d}" for i in indices]
    train = [n for n in names if int(n) <= 8] if train is None else list(train)
    test = [n for n in names if int(n) in (9, 10)] if test is None else list(test)
    manifest = {"generator": "raumvo_jax.data.synthetic", "seed": seed, "frames": num_frames, "size": [W, H],
                "frame_rate_hz": FRAME_RATE, "noise_std": noise_std, "train": train, "test": test,
                "sequences": summaries}
    _write_text(os.path.join(root, "synth.json"), json.dumps(manifest, indent=1) + "\n")
    manifest["elapsed_s"] = elapsed
    return manifest


def _synthesize_parallel(root, indices, num_frames, size, seed, noise_std, workers, bar):
    """Sequences in ``workers`` spawned processes (not forked: the parent may run JAX threads)."""
    import multiprocessing as mp
    import queue as queue_mod
    from concurrent.futures import ProcessPoolExecutor

    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init, initargs=(queue,)) as pool:
        futures = [pool.submit(_worker_write, root, i, num_frames, size, seed, noise_std) for i in indices]
        pending = set(futures)
        while pending:
            try:
                n = queue.get(timeout=0.2)
                if bar is not None:
                    bar.update(n)
            except queue_mod.Empty:
                pass
            pending = {f for f in pending if not f.done()}
            for f in futures:
                if f.done() and f.exception() is not None:
                    for g in futures:
                        g.cancel()
                    raise f.exception()
        while True:  # drain the progress left in the queue
            try:
                n = queue.get_nowait()
            except queue_mod.Empty:
                break
            if bar is not None:
                bar.update(n)
    return [f.result() for f in futures]


def prepare_world(root, train, test, frames: int, size, seed: int, progress: bool = True) -> dict:
    """Render (or reuse) a synthetic world: sequences ``train + test`` (indices) of ``frames``
    frames at ``size`` (W, H), KITTI layout under ``root``; returns its ``synth.json``.

    A world already at ``root`` with the same frames, size, seed and sequences is reused (the
    demo and the experiment scripts share one); any other is replaced.
    """
    root = os.fspath(root)
    indices = [int(i) for i in list(train) + list(test)]
    manifest_path = os.path.join(root, "synth.json")
    if os.path.exists(manifest_path):
        with open(manifest_path) as f:
            manifest = json.load(f)
        have = sorted(int(s["sequence"]) for s in manifest.get("sequences", []))
        if (manifest.get("frames") == frames and list(manifest.get("size", [])) == list(size)
                and manifest.get("seed") == seed and have == sorted(indices)):
            print("      reusing", root)
            return manifest
    if os.path.exists(root):
        shutil.rmtree(root)
    return synthesize(root, sequences=indices, num_frames=frames, size=tuple(size), seed=seed,
                      train=[f"{i:02d}" for i in train], test=[f"{i:02d}" for i in test], progress=progress)
