"""The colour of a rendered pixel: texture x per-object tint x per-orientation shade.

Shading is constant per surface, so the Lambertian assumption of the photometric loss holds
exactly. Textures are sampled trilinearly from mip levels chosen from each pixel's footprint on
the surface; road markings are drawn analytically with box-filtered (coverage) edges, so
distant surfaces do not alias; the sky is a vertical gradient.
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.data.synthetic.city import GROUND_FLOOR_M, HALF_WIDTH, LANE_INNER, LANE_OUTER, City
from raumvo_jax.data.synthetic.faces import Faces
from raumvo_jax.data.textures import MATERIAL_INDEX, TextureAtlas, sample_atlas, wrap

__all__ = ["shade", "face_table", "road_markings"]


def face_table(faces: Faces, atlas: TextureAtlas, focal: float, drawn: np.ndarray, o: np.ndarray):
    """Per-frame shading attributes of column 0 (sky), 1 (road), 2 + k (``drawn[k]``).

    Returns ``(tab (9, F + 2) float32, axis (F + 2,) intp, mat (F + 2,) intp, shop (F + 2,)
    intp, tint (F + 2, 3) float32)``. Rows of tab, all in level-0 texels: base_u, base_v
    (texture offset of the camera position, reduced modulo the tile in float64 so that
    float32 pixel arithmetic stays precise far from the origin); cu_x, cu_y (u = base_u +
    cu . hit_xy), cv_y, cv_z; texels per metre / focal length (mip footprint). shop is the
    shop-front material (-1 none).
    """
    F = len(drawn)
    axis = np.concatenate([[2, 2], faces.axis[drawn]]).astype(np.intp)
    mat = np.concatenate([[MATERIAL_INDEX["asphalt"]] * 2, faces.mat[drawn]]).astype(np.intp)
    shop = np.concatenate([[-1, -1], faces.shop[drawn]]).astype(np.intp)
    off = np.concatenate([np.zeros((2, 2)), faces.off[drawn]])
    tint = np.concatenate([np.ones((2, 3), np.float32), faces.tint[drawn]]).astype(np.float32)
    tile = atlas.tile_m[mat].astype(np.float64)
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
    tab[6] = per_m / focal
    return tab.astype(np.float32), axis, mat, shop, tint


def shade(D, Z, Fid, drawn, o, *, faces: Faces, atlas: TextureAtlas, city: City, focal: float, inv_ray_norm,
          mip_bias: float):
    """Colour (H, W, 3) float32 of every pixel.

    D: (3, H, W) float32 world-frame rays (camera z = 1); Z: (H, W) float32 depth (m); Fid: (H, W)
    local ids (0 sky, 1 road, 2 + k = drawn[k]); o: (3,) camera position (m); focal: mean focal
    length (px); inv_ray_norm: (H, W) float32 1 / |ray|; mip_bias: added to the mip level."""
    H, W = Z.shape
    tab, axis, mat_tab, shop_tab, tint_tab = face_table(faces, atlas, focal, drawn, o)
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
    cos_inc *= inv_ray_norm
    np.maximum(cos_inc, np.float32(1e-3), out=cos_inc)
    level = tab[6].take(Fid)
    level *= t
    level /= np.sqrt(cos_inc)
    np.maximum(level, np.float32(1e-6), out=level)
    np.log2(level, out=level)
    level += np.float32(mip_bias)
    mat = mat_tab.take(Fid)
    # ground floor of buildings: the shop-front material below GROUND_FLOOR_M
    shop = shop_tab.take(Fid)
    is_shop = (shop >= 0) & (P[2] < np.float32(GROUND_FLOOR_M - o[2]))
    np.copyto(mat, shop, where=is_shop)
    col = sample_atlas(atlas, mat, tu, tv, level)
    col *= tint_tab.take(Fid, axis=0)
    road = np.flatnonzero(Fid == 1)
    if road.size:
        flat = col.reshape(-1, 3)
        fp = t.reshape(-1).take(road)
        fp /= cos_inc.reshape(-1).take(road)
        fp *= np.float32(1.0 / focal)
        paint_w, paint_y = road_markings(city.streets_x, city.streets_y, P[0].reshape(-1).take(road),
                                         P[1].reshape(-1).take(road), o, fp)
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
        elev = D[2].reshape(-1).take(sky_pix) * inv_ray_norm.reshape(-1).take(sky_pix)
        k = np.clip(elev / np.float32(0.45), 0.0, 1.0)[:, None]
        sky_col = np.array([0.86, 0.9, 0.95], np.float32) * (1 - k) + np.array([0.42, 0.6, 0.88], np.float32) * k
        col.reshape(-1, 3)[sky_pix] = sky_col
    return col


def road_markings(streets_x, streets_y, px, py, o, fp):
    """Coverage (white, yellow) in [0, 1] of lane markings and crosswalks at road pixels
    (camera-relative x, y and footprint fp in metres, all (N,) float32), with box-filtered
    edges; streets_x / streets_y: the street centre lines (m), o: (3,) camera position (m)."""
    sx = (streets_x - o[0]).astype(np.float32)
    sy = (streets_y - o[1]).astype(np.float32)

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

