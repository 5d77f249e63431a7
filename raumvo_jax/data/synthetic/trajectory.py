"""A drive through the synthetic city at 10 Hz.

0-15 m/s with bounded acceleration, stops, left and right turns (at most about 2.8 deg per
frame), lane changes, small pitch / roll oscillation. ``kind="loop"`` first drives around a block
(closing a loop), ``kind="noloop"`` never revisits an intersection.

:func:`make_trajectory` runs in named steps: the route (intersections), the dense path along it
(lanes, turns, lane changes), the speed envelope (cruise speed, yaw-rate and lateral-acceleration
limits, braking ahead), the stops, the drive (speed integrated frame by frame), the suspension
(pitch, roll, height) and the camera poses. Every step draws from one random stream in this order,
so a seed gives one drive.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from raumvo_jax.data.synthetic.city import LANE_INNER, LANE_OUTER, City, make_city, street_centres
from raumvo_jax.data.synthetic.rig import CAMERA_HEIGHT, FRAME_RATE
from raumvo_jax.geometry import se3, so3

__all__ = ["Trajectory", "make_trajectory", "ACCEL_MAX", "BRAKE_MAX", "MAX_SPEED"]

ACCEL_MAX = 2.2       # m/s^2
BRAKE_MAX = 3.0       # m/s^2
MAX_SPEED = 15.0      # m/s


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
    """Intersections (K, 2) grid indices of a route of at least ``length_m`` metres."""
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


def _turns(rng, d):
    """Turn at every node (K,) between leg k-1 and leg k: +1 right, -1 left, 0 straight; and
    the turn radius (K,) m. d: (K-1, 2) unit directions of the legs."""
    K = len(d) + 1
    turn = np.zeros(K, np.int64)
    radius = np.zeros(K)
    for k in range(1, K - 1):
        cross = d[k - 1, 0] * d[k, 1] - d[k - 1, 1] * d[k, 0]
        if abs(cross) > 0.5:
            turn[k] = 1 if cross < 0 else -1
            radius[k] = rng.uniform(6.0, 7.0) if turn[k] == 1 else rng.uniform(9.5, 11.0)
    return turn, radius


def _lane_offsets(rng, s, s0: float, s1: float):
    """Lateral offset (m, to the right of the centre line) along a straight and its first and
    second derivatives by s, all (S,): the inner lane, with a change to the outer lane and back
    on long straights (every turn starts and ends in the inner lane)."""
    lateral = np.full_like(s, LANE_INNER)
    dlat = np.zeros_like(s)
    ddlat = np.zeros_like(s)
    if s1 - s0 > 120.0 and rng.uniform() < 0.6:
        ramp = rng.uniform(35.0, 50.0)
        a = rng.uniform(s0 + 15.0, s0 + 0.4 * (s1 - s0))
        b_lo, b_hi = max(a + ramp + 10.0, s0 + 0.55 * (s1 - s0)), s1 - ramp - 15.0
        # change out and back within the leg
        changes = ((a, 1.0), (rng.uniform(b_lo, b_hi), -1.0)) if b_hi > b_lo else ()
        for start, sign in changes:
            x = np.clip((s - start) / ramp, 0.0, 1.0)
            inside = (x > 0) & (x < 1)
            step = LANE_OUTER - LANE_INNER
            lateral += sign * step * (0.5 - 0.5 * np.cos(np.pi * x))
            dlat += sign * step * np.where(inside, 0.5 * np.pi / ramp * np.sin(np.pi * x), 0.0)
            ddlat += sign * step * np.where(inside, 0.5 * (np.pi / ramp) ** 2 * np.cos(np.pi * x), 0.0)
    return lateral, dlat, ddlat


def _turn_arc(centre_node, d, right, R: float, tk: int, h0: float, ds: float):
    """The circular arc of a turn at intersection ``centre_node`` (2,) from the inner lane of the
    leg with direction ``d`` (2,) and right normal ``right`` (2,): points (n, 2), heading (n,),
    curvature (n,). R: radius (m), tk: +1 right, -1 left; h0: heading of the leg (rad)."""
    o = LANE_INNER
    corner = centre_node + o * right + (-o if tk == 1 else o) * d
    start = corner - R * d
    centre = start + (R * right if tk == 1 else -R * right)
    a0 = np.arctan2(start[1] - centre[1], start[0] - centre[0])
    dphi = -np.pi / 2 if tk == 1 else np.pi / 2
    n = max(int(abs(dphi) * R / ds), 2)
    phi = a0 + dphi * (np.arange(n) / n)
    return (centre[None] + R * np.stack([np.cos(phi), np.sin(phi)], axis=1), h0 + (phi - a0),
            np.full(n, -1.0 / R if tk == 1 else 1.0 / R))


def _path(rng, nodes, streets_x, streets_y, ds=0.05):
    """Dense path along the route: positions (P, 2), heading (P,), curvature (P,), arc length s (P,)."""
    C = np.stack([streets_x[nodes[:, 0]], streets_y[nodes[:, 1]]], axis=1)
    d = np.diff(C, axis=0)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    right = np.stack([d[:, 1], -d[:, 0]], axis=1)
    o = LANE_INNER
    turn, radius = _turns(rng, d)
    pts, head, curv = [], [], []
    for k in range(len(nodes) - 1):
        L = float(np.linalg.norm(C[k + 1] - C[k]))
        # straight part: where the previous turn ends to where the next begins
        s0 = 0.0 if turn[k] == 0 else (o + radius[k] if turn[k] == 1 else radius[k] - o)
        s1 = L - (0.0 if turn[k + 1] == 0 else (o + radius[k + 1] if turn[k + 1] == 1 else radius[k + 1] - o))
        if k == 0:
            s0 = L / 2  # start mid-block
        s = np.arange(s0, s1, ds)
        lateral, dlat, ddlat = _lane_offsets(rng, s, s0, s1)
        p = C[k][None] + s[:, None] * d[k][None] + lateral[:, None] * right[k][None]
        h0 = np.arctan2(d[k, 1], d[k, 0])
        # the lateral offset is to the right: heading turns clockwise (negative) as it grows
        pts.append(p)
        head.append(h0 - np.arctan(dlat))
        curv.append(-ddlat / (1 + dlat ** 2) ** 1.5)
        if k + 1 < len(nodes) - 1 and turn[k + 1] != 0:
            arc = _turn_arc(C[k + 1], d[k], right[k], radius[k + 1], turn[k + 1], h0, ds)
            for part, values in zip((pts, head, curv), arc):
                part.append(values)
    pts = np.concatenate(pts)
    head = np.unwrap(np.concatenate(head))
    curv = np.concatenate(curv)
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    return pts, head, curv, s


def _speed_envelope(rng, kind: str, C, pts, curv, s_path):
    """Speed limit along the path with braking ahead: (v_env (P,) m/s, node_s (K-2,) arc length
    of the inner intersections, n_loop: the first legs driven briskly and without stops).

    C: (K, 2) intersection centres. Limits: a per-leg cruise speed, the yaw rate (2.8 deg per
    frame) and the lateral acceleration (2.5 m/s^2); the envelope is the fastest speed from
    which the limit ahead is reachable at BRAKE_MAX."""
    omega_max = np.deg2rad(2.8) * FRAME_RATE
    a_lat = 2.5
    # distance along the path of each intersection: nearest path point to each node centre
    node_s = np.array([s_path[int(np.argmin(np.sum((pts - c[None]) ** 2, axis=1)))] for c in C[1:-1]])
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
    ds = np.diff(s_path)
    v_env = v_lim.copy()
    for k in range(len(v_env) - 2, -1, -1):
        v_env[k] = min(v_env[k], np.sqrt(v_env[k + 1] ** 2 + 2 * BRAKE_MAX * ds[k]))
    return v_env, node_s, n_loop


def _stops(rng, node_s, n_loop: int) -> list:
    """Stops (arc length of the stop line, frames of dwell), sorted: before some intersections
    (stop line 11 m before the centre), none in the first ``n_loop`` legs or the first 30 m."""
    stops = [(sn - 11.0, int(rng.integers(10, 40))) for k, sn in enumerate(node_s)
             if rng.uniform() < 0.3 and k >= n_loop]
    stops = [st for st in stops if st[0] > 30.0]
    stops.sort()
    return stops


def _drive(v: float, num_frames: int, s_path, v_env, stops: list):
    """Speed (N,) m/s and arc length (N,) m of every frame from initial speed ``v``: follow the
    envelope within ACCEL_MAX / BRAKE_MAX, brake to the next stop line, dwell there.
    Consumes ``stops``."""
    b_max, a_max, dt = BRAKE_MAX, ACCEL_MAX, 1.0 / FRAME_RATE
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
    return np.array(speeds), np.array(ss)


def _suspension(rng, speeds, kappa):
    """Pitch (N,) rad, roll (N,) rad, camera height (N,) m and times (N,) s: pitch follows the
    (smoothed) longitudinal acceleration, roll the lateral one, plus small oscillations while
    moving. kappa: (N,) path curvature 1/m."""
    num_frames = len(speeds)
    dt = 1.0 / FRAME_RATE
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
    return pitch, roll, height, t


def _camera_poses(x, y, yaw, pitch, roll, height):
    """T_world_cam (N, 4, 4) of the camera (x right, y down, z forward): yaw about world z, pitch
    about the camera x axis (positive = looking up), roll about the optical axis; all (N,)."""
    fwd = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=1)
    right = np.stack([np.sin(yaw), -np.cos(yaw), np.zeros_like(yaw)], axis=1)
    down = np.broadcast_to(np.array([0.0, 0.0, -1.0]), fwd.shape)
    R_w_c0 = np.stack([right, down, fwd], axis=2)
    R_pitch = so3.exp(np.stack([-pitch, np.zeros_like(pitch), np.zeros_like(pitch)], axis=1))
    R_roll = so3.exp(np.stack([np.zeros_like(roll), np.zeros_like(roll), roll], axis=1))
    R = R_w_c0 @ R_pitch @ R_roll
    pos = np.stack([x, y, height], axis=1)
    return se3.from_rotation_translation(R, pos)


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
    streets_x, streets_y = street_centres(srng, extent), street_centres(srng, extent)
    nodes = _route(rng, kind, streets_x, streets_y, length_m)
    pts, head, curv, s_path = _path(rng, nodes, streets_x, streets_y)
    C = np.stack([streets_x[nodes[:, 0]], streets_y[nodes[:, 1]]], axis=1)
    v_env, node_s, n_loop = _speed_envelope(rng, kind, C, pts, curv, s_path)
    stops = _stops(rng, node_s, n_loop)
    v0 = 0.0 if rng.uniform() < 0.5 and kind != "loop" else float(v_env[0])
    speeds, ss = _drive(v0, num_frames, s_path, v_env, stops)
    if ss[-1] > s_path[-1]:
        raise ValueError("make_trajectory: route too short for the requested frames")
    x = np.interp(ss, s_path, pts[:, 0])
    y = np.interp(ss, s_path, pts[:, 1])
    yaw = np.interp(ss, s_path, head)
    kappa = np.interp(ss, s_path, curv)
    pitch, roll, height, t = _suspension(rng, speeds, kappa)
    T = _camera_poses(x, y, yaw, pitch, roll, height)
    city = make_city(city_seed, extent, near=np.stack([x, y], axis=1)[:: max(1, num_frames // 400)])
    traj = Trajectory(T_world_cam=T, speed=speeds, times=t, kind=kind, route=nodes,
                      positions_2d=np.stack([x, y], axis=1))
    return traj, city
