"""Procedural surface textures for the synthetic world, baked into one mip-mapped atlas.

Every material is a periodic 512 x 512 RGB tile (float32 in [0, 1]) that covers a known
number of metres (``MATERIALS[name].tile_m``), built from multi-octave noise (FFT-filtered
white noise, periodic by construction) and patterns (bricks, panels, windows, paving slabs,
leaves) drawn at twice the resolution and box-filtered down, so the tile itself is not
aliased. The atlas holds every tile with its full mip pyramid (2 x 2 box filter down to
1 x 1), each level padded by wrapped texels so that bilinear sampling across a tile border
reads the periodic neighbour. :func:`sample_atlas` does trilinear (mip) lookups with
``cv2.remap``.

Texture rows run with the surface's second coordinate (height for facades), i.e. a facade
tile is stored upside down with respect to how it is seen; only consistency matters.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np

__all__ = ["Material", "MATERIALS", "MATERIAL_INDEX", "TextureAtlas", "build_atlas", "sample_atlas", "TILE"]

TILE = 512
_PAD = 2


@dataclass(frozen=True)
class Material:
    name: str
    tile_m: float  # metres covered by one tile (both directions)


MATERIALS: tuple[Material, ...] = (
    Material("asphalt", 8.0),
    Material("paving", 4.8),
    Material("curb", 2.0),
    Material("facade_brick", 6.0),
    Material("facade_panel", 6.0),
    Material("facade_plaster", 6.0),
    Material("facade_stone", 6.0),
    Material("shop_a", 6.0),
    Material("shop_b", 6.0),
    Material("roof", 8.0),
    Material("carpaint", 4.0),
    Material("glass", 4.0),
    Material("metal", 1.0),
    Material("bark", 1.5),
    Material("foliage", 3.0),
)
MATERIAL_INDEX = {m.name: i for i, m in enumerate(MATERIALS)}


def wrap(x, period):
    """``x mod period`` in [0, period] (floored; much faster than ``np.mod`` on float arrays)."""
    return x - np.floor(x / period) * period


def _noise(rng: np.random.Generator, size: int, beta: float, fmin: float = 1.0, fmax: float | None = None) -> np.ndarray:
    """Periodic noise (size, size) float32, zero mean, unit std, power spectrum ~ 1 / f^beta.

    Frequencies in cycles per tile; components outside [fmin, fmax] are removed.
    """
    white = rng.standard_normal((size, size))
    spec = np.fft.rfft2(white)
    fy = np.fft.fftfreq(size)[:, None] * size
    fx = np.fft.rfftfreq(size)[None, :] * size
    f = np.sqrt(fx * fx + fy * fy)
    amp = np.where(f >= fmin, np.maximum(f, 1e-6) ** (-beta / 2.0), 0.0)
    if fmax is not None:
        amp = amp * (f <= fmax)
    out = np.fft.irfft2(spec * amp, s=(size, size))
    out -= out.mean()
    out /= out.std() + 1e-12
    return out.astype(np.float32)


def _up2(img: np.ndarray) -> np.ndarray:
    """Nearest-neighbour 2x upsampling: box-filtering it back with :func:`_down` is exact."""
    return np.repeat(np.repeat(img, 2, axis=0), 2, axis=1)


def _noise2(rng, beta, fmin=1.0, fmax=None):
    return _up2(_noise(rng, TILE, beta, fmin, fmax))


def _down(img: np.ndarray) -> np.ndarray:
    """Box-filter a 2x supersampled pattern to TILE x TILE."""
    return cv2.resize(img, (TILE, TILE), interpolation=cv2.INTER_AREA)


def _grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """Texel-centre coordinates in [0, 1) of an n x n tile: (u (columns), v (rows))."""
    c = (np.arange(n, dtype=np.float32) + 0.5) / n
    return np.meshgrid(c, c, indexing="xy")


def _mix(a, b, t):
    t = t[..., None] if np.ndim(t) == 2 else t
    return a * (1.0 - t) + b * t


def _rgb(col) -> np.ndarray:
    return np.asarray(col, np.float32).reshape(1, 1, 3)


def _windows(rng, u, v, tile_m, floor_h, col_w, win_w, win_h, sill, style_glass):
    """Mask (frame, glass) of a window grid; u, v in metres within the tile."""
    cu = wrap(u, col_w) - col_w / 2
    cv_ = wrap(v, floor_h) - sill
    inner = (np.abs(cu) < win_w / 2) & (cv_ > 0) & (cv_ < win_h)
    frame = (np.abs(cu) < win_w / 2 + 0.08) & (cv_ > -0.08) & (cv_ < win_h + 0.08) & ~inner
    mullion = inner & ((np.abs(cu) < 0.035) | (np.abs(cv_ - win_h * 0.62) < 0.035))
    return frame | mullion, inner & ~mullion


def _glass(rng, n):
    """Dark, slightly reflective glass (n, n, 3)."""
    refl = _noise(rng, TILE, 2.6, fmin=1.0)
    refl = refl if n == TILE else _up2(refl)
    base = _rgb((0.16, 0.2, 0.26)) + 0.06 * refl[..., None]
    return base


def _facade(rng: np.random.Generator, style: str) -> np.ndarray:
    n = 2 * TILE
    tile_m = 6.0
    u, v = _grid(n)
    um, vm = u * tile_m, v * tile_m
    noise = _noise2(rng, 2.2)
    fine = _noise2(rng, 1.0, fmin=8)
    if style == "brick":
        row = np.floor(vm / 0.1)
        shift = np.where(wrap(row, 2) == 0, 0.0, 0.125)
        col = np.floor((um + shift) / 0.25)
        # per-brick colour variation from a hash of the brick index
        h = wrap(np.sin(row * 12.9898 + col * 78.233) * 43758.5453, 1.0).astype(np.float32)
        mortar = (wrap(vm, 0.1) < 0.018) | (wrap(um + shift, 0.25) < 0.018)
        brick = _rgb((0.55, 0.27, 0.2)) * (0.75 + 0.5 * h[..., None]) + 0.04 * noise[..., None]
        wall = np.where(mortar[..., None], _rgb((0.72, 0.7, 0.66)) + 0.03 * fine[..., None], brick)
    elif style == "panel":
        seam = (wrap(um, 1.5) < 0.03) | (wrap(vm, 1.0) < 0.03)
        pi = np.floor(um / 1.5) * 7 + np.floor(vm / 1.0)
        h = wrap(np.sin(pi * 3.77) * 9187.31, 1.0).astype(np.float32)
        wall = _rgb((0.62, 0.64, 0.66)) * (0.85 + 0.3 * h[..., None]) + 0.03 * noise[..., None]
        wall = np.where(seam[..., None], _rgb((0.25, 0.26, 0.28)), wall)
    elif style == "plaster":
        wall = _rgb((0.86, 0.8, 0.66)) + 0.07 * noise[..., None] + 0.035 * fine[..., None]
        band = np.abs(wrap(vm, 3.0) - 0.05) < 0.12
        wall = np.where(band[..., None], _rgb((0.7, 0.64, 0.52)) + 0.03 * fine[..., None], wall)
    else:  # stone
        row = np.floor(vm / 0.5)
        shift = np.where(wrap(row, 2) == 0, 0.0, 0.4)
        col = np.floor((um + shift) / 0.8)
        h = wrap(np.sin(row * 4.1 + col * 17.7) * 5413.7, 1.0).astype(np.float32)
        joint = (wrap(vm, 0.5) < 0.025) | (wrap(um + shift, 0.8) < 0.025)
        wall = _rgb((0.66, 0.63, 0.58)) * (0.85 + 0.3 * h[..., None]) + 0.05 * noise[..., None] + 0.04 * fine[..., None]
        wall = np.where(joint[..., None], _rgb((0.4, 0.38, 0.35)), wall)
    frame, glass = _windows(rng, um, vm, tile_m, floor_h=3.0, col_w=3.0, win_w=1.3, win_h=1.5, sill=0.9, style_glass=None)
    g = _glass(rng, n)
    frame_col = _rgb((0.9, 0.9, 0.88)) if style != "panel" else _rgb((0.2, 0.2, 0.22))
    img = np.where(frame[..., None], frame_col, wall)
    img = np.where(glass[..., None], g, img)
    return _down(np.clip(img, 0, 1))


def _shop(rng: np.random.Generator, variant: int) -> np.ndarray:
    n = 2 * TILE
    tile_m = 6.0
    u, v = _grid(n)
    um, vm = u * tile_m, v * tile_m
    noise = _noise2(rng, 2.0)
    base_col = _rgb((0.35, 0.33, 0.31)) if variant == 0 else _rgb((0.55, 0.2, 0.15))
    wall = base_col + 0.05 * noise[..., None]
    # big shop window 0.4..2.7 m, 4.2 m wide; a door beside it; sign band above
    cu = wrap(um, 6.0)
    window = (cu > 0.4) & (cu < 4.2) & (vm > 0.4) & (vm < 2.7)
    door = (cu > 4.6) & (cu < 5.6) & (vm > 0.0) & (vm < 2.3)
    sign = (cu > 0.3) & (cu < 5.7) & (vm > 2.85) & (vm < 3.35)
    letters = sign & (wrap(um * 3.0, 1.0) < 0.55) & (np.abs(vm - 3.1) < 0.16)
    g = _glass(rng, n)
    img = np.where(window[..., None], g + 0.1 * (_noise2(rng, 1.6, fmin=4)[..., None] > 1.0), wall)
    img = np.where(door[..., None], _rgb((0.3, 0.18, 0.1)) + 0.04 * noise[..., None], img)
    sign_col = _rgb((0.15, 0.3, 0.55)) if variant == 0 else _rgb((0.1, 0.45, 0.2))
    img = np.where(sign[..., None], sign_col, img)
    img = np.where(letters[..., None], _rgb((0.95, 0.95, 0.9)), img)
    return _down(np.clip(img, 0, 1))


def _material_tile(rng: np.random.Generator, name: str) -> np.ndarray:
    n = TILE
    if name == "asphalt":
        a = _noise(rng, n, 1.6)
        b = _noise(rng, n, 0.4, fmin=40)
        speck = (_noise(rng, n, 0.0, fmin=60) > 2.2).astype(np.float32)
        g = 0.34 + 0.05 * a + 0.035 * b + 0.12 * speck
        img = np.repeat(g[..., None], 3, axis=2) * _rgb((1.0, 1.0, 1.03))
        return np.clip(img, 0, 1)
    if name == "paving":
        m = 2 * n
        u, v = _grid(m)
        um, vm = u * 4.8, v * 4.8
        slab = np.floor(um / 0.6) * 13 + np.floor(vm / 0.6)
        h = wrap(np.sin(slab * 1.93) * 3758.5, 1.0).astype(np.float32)
        gap = (wrap(um, 0.6) < 0.02) | (wrap(vm, 0.6) < 0.02)
        noise = _noise2(rng, 1.4)
        g = 0.62 + 0.1 * (h - 0.5) + 0.05 * noise
        g = np.where(gap, 0.35, g)
        img = np.repeat(g[..., None], 3, axis=2) * _rgb((1.02, 1.0, 0.96))
        return _down(np.clip(img, 0, 1))
    if name == "curb":
        g = 0.7 + 0.06 * _noise(rng, n, 1.8) + 0.03 * _noise(rng, n, 0.5, fmin=30)
        return np.clip(np.repeat(g[..., None], 3, axis=2), 0, 1)
    if name.startswith("facade_"):
        return _facade(rng, name.split("_", 1)[1])
    if name == "shop_a":
        return _shop(rng, 0)
    if name == "shop_b":
        return _shop(rng, 1)
    if name == "roof":
        g = 0.3 + 0.06 * _noise(rng, n, 1.5) + 0.04 * _noise(rng, n, 0.3, fmin=40)
        return np.clip(np.repeat(g[..., None], 3, axis=2), 0, 1)
    if name == "carpaint":
        # near-white base, tinted per car; panel seams and grime
        m = 2 * n
        u, v = _grid(m)
        seam = (np.abs(wrap(u * 4.0, 1.3) - 0.65) < 0.012)
        g = 0.85 + 0.04 * _noise2(rng, 2.4) + 0.02 * _noise2(rng, 0.8, fmin=20)
        g = np.where(seam, 0.45, g)
        return _down(np.clip(np.repeat(g[..., None], 3, axis=2), 0, 1))
    if name == "glass":
        img = _glass(rng, n) + 0.05 * _noise(rng, n, 1.0, fmin=10)[..., None]
        return np.clip(img, 0, 1)
    if name == "metal":
        g = 0.5 + 0.08 * _noise(rng, n, 2.0) + 0.03 * _noise(rng, n, 0.5, fmin=30)
        return np.clip(np.repeat(g[..., None], 3, axis=2) * _rgb((0.95, 0.98, 1.02)), 0, 1)
    if name == "bark":
        u, v = _grid(n)
        streak = _noise(rng, n, 2.0)
        streak = cv2.resize(cv2.resize(streak, (n // 8, n)), (n, n))  # elongated along the trunk
        g = 0.3 + 0.07 * streak + 0.04 * _noise(rng, n, 1.0, fmin=20)
        return np.clip(g[..., None] * _rgb((1.0, 0.8, 0.6)) * 1.2, 0, 1)
    if name == "foliage":
        leaves = _noise(rng, n, 1.2, fmin=10)
        blobs = _noise(rng, n, 2.4)
        g = 0.5 + 0.18 * leaves + 0.12 * blobs
        img = g[..., None] * _rgb((0.33, 0.55, 0.2))
        return np.clip(img, 0, 1)
    raise KeyError(name)


@dataclass(frozen=True)
class TextureAtlas:
    """All material tiles and their mip levels in one float32 image.

    image: (H, W, 3) float32. origin: (num_materials, levels, 2) float32 atlas pixel of texel
    (0, 0) of each level; size: (levels,) texels per side of each level; tile_m: (num_materials,)
    metres per tile; texel_m: (num_materials,) metres per level-0 texel.
    """

    image: np.ndarray
    origin: np.ndarray
    size: np.ndarray
    tile_m: np.ndarray

    @property
    def levels(self) -> int:
        return int(self.size.shape[0])

    @property
    def texel_m(self) -> np.ndarray:
        return self.tile_m / TILE


@functools.lru_cache(maxsize=2)
def build_atlas(seed: int) -> TextureAtlas:
    """Bake every material of :data:`MATERIALS` for ``seed`` into a :class:`TextureAtlas`.

    Cached per seed (the atlas is read-only); about 80 MB.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0x7E7]))
    tiles = [_material_tile(rng, m.name).astype(np.float32) for m in MATERIALS]
    levels = int(np.log2(TILE)) + 1
    sizes = np.array([TILE >> k for k in range(levels)], np.int64)
    cell_w = TILE + 2 * _PAD + (TILE // 2 + 2 * _PAD)
    cell_h = max(TILE + 2 * _PAD, int(np.sum(sizes[1:] + 2 * _PAD)))
    cols = 4
    rows = (len(tiles) + cols - 1) // cols
    atlas = np.zeros((rows * cell_h, cols * cell_w, 3), np.float32)
    origin = np.zeros((len(tiles), levels, 2), np.float32)
    for m, tile in enumerate(tiles):
        x0, y0 = (m % cols) * cell_w, (m // cols) * cell_h
        level = tile
        y_col = y0
        for k in range(levels):
            padded = np.pad(level, ((_PAD, _PAD), (_PAD, _PAD), (0, 0)), mode="wrap")
            if k == 0:
                px, py = x0, y0
            else:
                px, py = x0 + TILE + 2 * _PAD, y_col
                y_col += padded.shape[0]
            atlas[py:py + padded.shape[0], px:px + padded.shape[1]] = padded
            origin[m, k] = (px + _PAD, py + _PAD)
            if k + 1 < levels:
                level = cv2.resize(level, (level.shape[1] // 2, level.shape[0] // 2), interpolation=cv2.INTER_AREA)
    return TextureAtlas(image=atlas, origin=origin, size=sizes.astype(np.float32),
                        tile_m=np.array([m.tile_m for m in MATERIALS], np.float32))


def sample_atlas(atlas: TextureAtlas, material: np.ndarray, u: np.ndarray, v: np.ndarray, level: np.ndarray) -> np.ndarray:
    """Trilinear texture lookup.

    material: (...) int material index; u, v: (...) float32 surface coordinates in level-0
    texels (any real value, the tiles repeat); level: (...) float32 mip level (0 = finest,
    clipped to the pyramid). Returns (..., 3) float32.
    """
    shape = u.shape
    # cv2.remap wants 2-D maps with fewer than 32767 columns
    if len(shape) == 2 and shape[1] < 32767:
        rows, cols, padn = shape[0], shape[1], 0
    else:
        n = int(np.prod(shape))
        cols = 4096
        rows = -(-n // cols)
        padn = rows * cols - n

    def as2d(x):
        x = x.reshape(-1) if padn or len(shape) != 2 else x
        return np.pad(x, (0, padn)).reshape(rows, cols) if padn else x.reshape(rows, cols)

    material, u, v = as2d(material), as2d(u), as2d(v)
    level = np.clip(as2d(level), np.float32(0.0), np.float32(atlas.levels - 1.0))
    l0 = np.minimum(level.astype(np.int64), atlas.levels - 2)  # level >= 0: truncation is floor
    frac = (level - l0).astype(np.float32)
    origin = atlas.origin.reshape(-1, 2)
    out = None
    for k in (0, 1):
        lk = l0 + k
        cell = material * atlas.levels + lk
        scale = np.exp2(-lk.astype(np.float32))
        size = atlas.size[lk]
        x = wrap(u * scale - np.float32(0.5), size) + origin[cell, 0]
        y = wrap(v * scale - np.float32(0.5), size) + origin[cell, 1]
        s = cv2.remap(atlas.image, x.astype(np.float32), y.astype(np.float32), interpolation=cv2.INTER_LINEAR,
                      borderMode=cv2.BORDER_REPLICATE)
        wk = frac if k == 1 else np.float32(1.0) - frac
        out = s * wk[..., None] if out is None else out + s * wk[..., None]
    out = out.reshape(-1, 3)[: int(np.prod(shape))] if padn else out
    return out.reshape(shape + (3,))
