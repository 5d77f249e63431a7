"""The synthetic city: a Manhattan grid of streets and blocks of axis-aligned boxes.

World frame: x east, y north, z up, metres, road surface at z = 0. Each block carries a sidewalk
slab, buildings at varying set-backs and heights, parked cars, poles and trees. Every block draws
from its own random stream (seeded by the city seed and the block's grid index), so a block's
objects do not depend on which other blocks are built.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["City", "make_city", "street_centres"]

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
_CAR_COLOURS = ((0.9, 0.9, 0.92), (0.15, 0.15, 0.17), (0.7, 0.12, 0.1), (0.2, 0.3, 0.6),
                (0.55, 0.56, 0.58), (0.85, 0.75, 0.3), (0.25, 0.45, 0.3))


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


def street_centres(rng, extent_m: float) -> np.ndarray:
    """Centre lines of streets covering [-extent_m, extent_m], blocks 60-130 m between curbs."""
    pos = [0.0]
    while pos[-1] < extent_m:
        pos.append(pos[-1] + 2 * HALF_WIDTH + rng.uniform(60.0, 130.0))
    neg = [0.0]
    while neg[-1] > -extent_m:
        neg.append(neg[-1] - 2 * HALF_WIDTH - rng.uniform(60.0, 130.0))
    return np.array(sorted(set(neg + pos)))


class _Boxes:
    """The growing box lists of a city: box (6,), kind, style, tint (3,) per object."""

    def __init__(self):
        self.boxes, self.kinds, self.styles, self.tints = [], [], [], []

    def add(self, box, kind, style=0, tint=(1.0, 1.0, 1.0)):
        self.boxes.append(box)
        self.kinds.append(kind)
        self.styles.append(style)
        self.tints.append(tint)

    def add_along(self, along: int, box, kind, style=0, tint=(1.0, 1.0, 1.0)):
        """Add ``box`` given as (s, c) coordinates along / across a side; ``along`` = 1 swaps them."""
        self.add(box if along == 0 else (box[1], box[0], box[2], box[4], box[3], box[5]), kind, style, tint)


def _side_buildings(rng, along, curb, inward, lo, hi, out: _Boxes):
    """Buildings on lots along one side of a block, set back from the sidewalk's inner edge."""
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
            out.add(box, K_BUILDING, style, tint)
        s = e + rng.uniform(0.0, 4.0)


def _side_furniture(rng, along, curb, inward, lo, hi, out: _Boxes):
    """Street furniture on the sidewalk of one side: poles and trees 0.8 m from the curb."""
    s = lo + rng.uniform(3.0, 12.0)
    while s < hi - 3.0:
        c = curb + inward * 0.8
        if rng.uniform() < 0.45:
            w = 0.16
            out.add_along(along, (s - w, c - w, CURB_H, s + w, c + w, rng.uniform(5.0, 7.0)), K_POLE)
        else:
            w = rng.uniform(0.14, 0.22)
            top = rng.uniform(2.2, 3.2)
            out.add_along(along, (s - w, c - w, CURB_H, s + w, c + w, top + 0.4), K_TRUNK)
            r = rng.uniform(1.2, 2.0)
            box = (s - r, c - r, top, s + r, c + r, top + rng.uniform(2.0, 3.5))
            green = rng.uniform(0.8, 1.2)
            out.add_along(along, box, K_CANOPY, 0, (rng.uniform(0.85, 1.1), green, rng.uniform(0.8, 1.1)))
        s += rng.uniform(8.0, 25.0)


def _side_cars(rng, along, curb, inward, lo, hi, out: _Boxes):
    """Parked cars (body and cabin) in the parking strip beside one curb, away from intersections."""
    s = lo + 12.0 + rng.uniform(0.0, 8.0)
    while s < hi - 16.0:
        if rng.uniform() < 0.55:
            length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.9)
            c = curb - inward * (0.35 + width / 2)
            colour = rng.choice(np.array(_CAR_COLOURS))
            colour = tuple(float(v) for v in np.clip(colour * rng.uniform(0.9, 1.1, 3), 0.05, 1.0))
            body = (s, c - width / 2, 0.3, s + length, c + width / 2, rng.uniform(0.95, 1.15))
            cab = (s + 0.25 * length, c - width / 2 + 0.1, body[5], s + 0.8 * length, c + width / 2 - 0.1,
                   body[5] + rng.uniform(0.4, 0.55))
            for box, kind in ((body, K_CAR), (cab, K_CABIN)):
                out.add_along(along, box, kind, 0, colour)
            s += length + rng.uniform(0.8, 3.0)
        else:
            s += rng.uniform(4.0, 15.0)


def _block_objects(rng, x0, y0, x1, y1, out: _Boxes):
    """Append the boxes of the block between curbs x0..x1, y0..y1 to ``out``."""
    out.add((x0, y0, 0.0, x1, y1, CURB_H), K_SIDEWALK)
    # sides: (axis along which the side runs, fixed coordinate of the curb, inward sign)
    sides = ((0, y0, +1), (0, y1, -1), (1, x0, +1), (1, x1, -1))
    for along, curb, inward in sides:
        lo, hi = (x0, x1) if along == 0 else (y0, y1)
        for part in (_side_buildings, _side_furniture, _side_cars):
            part(rng, along, curb, inward, lo, hi, out)


def _near_route(near, x0, y0, x1, y1, radius_m: float) -> bool:
    """Whether one of the (P, 2) points ``near`` lies within ``radius_m`` of the block x0..x1, y0..y1."""
    px = np.clip(near[:, 0], x0, x1)
    py = np.clip(near[:, 1], y0, y1)
    return not np.min(np.hypot(px - near[:, 0], py - near[:, 1])) > radius_m


def make_city(seed: int, extent_m: float = 800.0, near=None, near_radius_m: float = 220.0) -> City:
    """A city covering [-extent_m, extent_m]^2, deterministic by ``seed``.

    near: optional (P, 2) points (a route); only blocks within ``near_radius_m`` of one of
    them get objects (the rest are never seen), which keeps long sequences cheap.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xC17]))
    streets_x = street_centres(rng, extent_m)
    streets_y = street_centres(rng, extent_m)
    out = _Boxes()
    for i in range(len(streets_x) - 1):
        for j in range(len(streets_y) - 1):
            # every block gets its own stream so that the city does not depend on ``near``
            brng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xB10C, i, j]))
            x0, x1 = streets_x[i] + HALF_WIDTH, streets_x[i + 1] - HALF_WIDTH
            y0, y1 = streets_y[j] + HALF_WIDTH, streets_y[j + 1] - HALF_WIDTH
            if near is not None and not _near_route(near, x0, y0, x1, y1, near_radius_m):
                continue
            _block_objects(brng, x0, y0, x1, y1, out)
    boxes = np.array(out.boxes, np.float64).reshape(-1, 6)
    trng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E0]))
    return City(streets_x=streets_x, streets_y=streets_y, boxes=boxes,
                kind=np.array(out.kinds, np.int64), style=np.array(out.styles, np.int64),
                tint=np.array(out.tints, np.float32).reshape(-1, 3),
                tex_offset=trng.uniform(0.0, 50.0, (len(boxes), 2)))
