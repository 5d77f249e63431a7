"""The box faces of a :class:`City` as the renderer casts them: one table row per face.

:func:`build_faces` turns every box into its six faces (the bottom faces of objects standing on
the ground dropped: never visible) with material, shop-front material, tint (object tint x a
constant shade per orientation: a fixed, view-independent light) and texture offset.
:func:`visible_faces` picks, per frame, the faces that face the camera within range, with their
screen rectangles, nearest first; :func:`raster_small` ray-casts many small faces at once.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from raumvo_jax.data.synthetic.city import (
    _FACADES,
    _SHOPS,
    CURB_H,
    K_BUILDING,
    K_CABIN,
    K_CANOPY,
    K_CAR,
    K_POLE,
    K_SIDEWALK,
    K_TRUNK,
    City,
)
from raumvo_jax.data.textures import MATERIAL_INDEX

_SHADE = {  # constant per face orientation (axis, sign): a fixed, view-independent light
    (2, 1): 1.0, (2, -1): 0.55, (0, 1): 0.86, (0, -1): 0.7, (1, 1): 0.78, (1, -1): 0.64,
}


@dataclass(frozen=True)
class Faces:
    """F faces: ``axis`` (F,) the axis of the face normal, ``sign`` (F,) +-1 its direction,
    ``plane`` (F,) the face's coordinate on that axis (m), ``lo`` / ``hi`` (F, 2) its extent on
    the two other axes (in axis order), ``mat`` / ``shop`` (F,) material index (shop -1: none),
    ``tint`` (F, 3) float32, ``box`` (F,) the box it belongs to, ``off`` (F, 2) texture offset
    (m), ``corners`` (F, 4, 3); ``box_centre`` (M, 3) and ``box_radius`` (M,) of the boxes."""

    axis: np.ndarray
    sign: np.ndarray
    plane: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mat: np.ndarray
    shop: np.ndarray
    tint: np.ndarray
    box: np.ndarray
    off: np.ndarray
    corners: np.ndarray
    box_centre: np.ndarray
    box_radius: np.ndarray


def _materials(kind, style, top):
    """Material (6M,) and shop-front material (6M,) of every face from its box's kind and style."""
    mat = np.zeros(len(kind), np.int64)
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
    shop = np.full(len(kind), -1, np.int64)
    shop[bsel] = np.array([MATERIAL_INDEX[n] for n in _SHOPS])[style[bsel] // 16]
    return mat, shop


def _corners(axis, plane, lo, hi):
    """The four corners (F, 4, 3) of every face, in order around it."""
    F = len(axis)
    corners = np.zeros((F, 4, 3))
    other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    rows = np.arange(F)
    for k, (i1, i2) in enumerate(((0, 0), (1, 0), (1, 1), (0, 1))):
        corners[rows, k, axis] = plane
        corners[rows, k, other[:, 0]] = np.where(i1, hi[:, 0], lo[:, 0])
        corners[rows, k, other[:, 1]] = np.where(i2, hi[:, 1], lo[:, 1])
    return corners


def build_faces(c: City) -> Faces:
    """The face table of city ``c``."""
    M = len(c.boxes)
    axis = np.tile(np.array([0, 0, 1, 1, 2, 2]), M)
    sign = np.tile(np.array([-1, 1, -1, 1, -1, 1]), M)
    box = np.repeat(np.arange(M), 6)
    b = c.boxes[box]
    plane = np.where(sign > 0, b[np.arange(6 * M), axis + 3], b[np.arange(6 * M), axis])
    other = np.array([[1, 2], [0, 2], [0, 1]])[axis]
    lo = np.stack([b[np.arange(6 * M), other[:, 0]], b[np.arange(6 * M), other[:, 1]]], axis=1)
    hi = np.stack([b[np.arange(6 * M), other[:, 0] + 3], b[np.arange(6 * M), other[:, 1] + 3]], axis=1)
    top = (axis == 2) & (sign > 0)
    mat, shop = _materials(c.kind[box], c.style[box], top)
    shade = np.array([_SHADE[(int(a), int(s))] for a, s in zip([0, 0, 1, 1, 2, 2], [-1, 1, -1, 1, -1, 1])])
    tint = c.tint[box] * np.tile(shade, M)[:, None].astype(np.float32)
    # the bottom faces of objects standing on the ground are never visible
    keep = ~((axis == 2) & (sign < 0) & (b[:, 2] <= CURB_H + 1e-6))
    axis, plane, lo, hi = axis[keep], plane[keep], lo[keep], hi[keep]
    centre = 0.5 * (c.boxes[:, :3] + c.boxes[:, 3:])
    return Faces(axis=axis, sign=sign[keep], plane=plane, lo=lo, hi=hi, mat=mat[keep], shop=shop[keep],
                 tint=tint[keep], box=box[keep], off=c.tex_offset[box[keep]], corners=_corners(axis, plane, lo, hi),
                 box_centre=centre, box_radius=0.5 * np.linalg.norm(c.boxes[:, 3:] - c.boxes[:, :3], axis=1))


def visible_faces(faces: Faces, K, size, max_range: float, R, o):
    """Faces of the camera at ``o`` (3,) with rotation ``R`` = R_world_cam (3, 3) that face it within
    ``max_range`` m of the boxes' bounding spheres: (indices (V,), screen rectangles (V, 4) int64
    ``[v0, v1, u0, u1)`` clipped to ``size`` = (W, H), nearest depth (V,) m), nearest first. K: (3, 3)."""
    W, H = size
    near = 0.05
    dist = np.linalg.norm(faces.box_centre[:, :2] - o[None, :2], axis=1) - faces.box_radius
    box_ok = np.zeros(len(faces.box_centre) + 1, bool)
    box_ok[:-1] = dist < max_range
    cand = np.nonzero(box_ok[faces.box])[0]
    facing = faces.sign[cand] * (o[faces.axis[cand]] - faces.plane[cand]) > 0
    cand = cand[facing]
    # (F, 4, 3) camera frame (R = R_world_cam); einsum, not matmul: BLAS threads spin on 2 cores
    P = np.einsum("fci,ij->fcj", faces.corners[cand] - o[None, None], R)
    z = P[..., 2]
    front = z > near
    anyfront = front.any(axis=1)
    cand, P, z, front = cand[anyfront], P[anyfront], z[anyfront], front[anyfront]
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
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


def raster_small(D, Zpad, Fid, drawn, faces, rects, ax, oth, plane_rel, lo1, hi1, lo2, hi2):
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
