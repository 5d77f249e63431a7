"""The ray-casting renderer of a synthetic :class:`City`.

Per frame: camera rays ``R_world_cam K^-1 [u, v, 1]`` at pixel centres (integer coordinates, as
``raumvo_jax.geometry.camera``); the road is the plane z = 0; every box face that faces the camera
and lies within range is projected to a screen rectangle, and only rays in that rectangle are
intersected with the face plane (exact ray-plane hits, z-buffered, front to back, with a
hierarchical z-buffer culling hidden faces). Because a ray has z = 1 in the camera frame, its
parameter at the hit IS the depth. The colour of each pixel is :mod:`.shading`'s.
"""

from __future__ import annotations

import numpy as np

from raumvo_jax.data.synthetic.city import City
from raumvo_jax.data.synthetic.faces import build_faces, raster_small, visible_faces
from raumvo_jax.data.synthetic.shading import shade
from raumvo_jax.data.textures import TextureAtlas
from raumvo_jax.geometry import camera

__all__ = ["Renderer"]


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
        self.faces = build_faces(city)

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
        R, o = T[:3, :3], T[:3, 3]
        D = self._world_rays(R)  # (3, H, W) world-frame rays, camera z = 1
        with np.errstate(divide="ignore", invalid="ignore"):
            Z = np.where(D[2] < 0, np.float32(-o[2]) / D[2], np.float32(np.inf)).astype(np.float32)
        Fid = np.where(np.isfinite(Z), 1, 0).astype(np.int64)  # 0 sky, 1 road, 2 + k: drawn[k]
        Z, drawn = self._cast_faces(D, Z, Fid, R, o)
        image = shade(D, Z, Fid, np.array(drawn, np.int64), o, faces=self.faces, atlas=self.atlas, city=self.city,
                      focal=self._focal, inv_ray_norm=self._inv_ray_norm, mip_bias=self.mip_bias)
        depth = np.where(np.isfinite(Z), Z, 0.0).astype(np.float32)
        if self.noise_std > 0:
            image = image + self._noise_rng.normal(0.0, self.noise_std, image.shape).astype(np.float32)
        return np.clip(image, 0.0, 1.0), depth

    def _cast_faces(self, D, Z, Fid, R, o):
        """Z-buffer the visible faces over the road: large faces one by one, front to back, each
        skipped when the hierarchical z says it is hidden; then the small ones in one pass.

        D: (3, H, W) world rays; Z: (H, W) road depth (inf: sky); Fid: (H, W) ids, updated in place.
        Returns the depth (H, W) float32 (a view into the padded buffer) and the drawn faces
        (``Fid`` 2 + k is ``drawn[k]``)."""
        W, H = self.size
        drawn = []
        faces, rects, zmins = visible_faces(self.faces, self.K, self.size, self.max_range, R, o)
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
        ax = self.faces.axis[faces]
        oth = np.array(others)[ax]
        plane_rel = (self.faces.plane[faces] - o[ax]).tolist()
        lo1 = (self.faces.lo[faces, 0] - o[oth[:, 0]]).tolist()
        hi1 = (self.faces.hi[faces, 0] - o[oth[:, 0]]).tolist()
        lo2 = (self.faces.lo[faces, 1] - o[oth[:, 1]]).tolist()
        hi2 = (self.faces.hi[faces, 1] - o[oth[:, 1]]).tolist()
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
                raster_small(D, Zpad, Fid, drawn, faces[small], rects[small], ax[small], oth[small],
                             np.asarray(plane_rel)[small], np.asarray(lo1)[small], np.asarray(hi1)[small],
                             np.asarray(lo2)[small], np.asarray(hi2)[small])
        return Z, drawn
