"""Per-pixel kernels of the renderer, compiled with numba.

These two loops are the whole per-frame work besides Open3D's ``cast_rays``. ``cache=True``
stores the compiled code in ``__pycache__``, so only the first run on a machine pays the
compilation (about 1 s).

They run on one thread on purpose. Measured on the 2-core machine: a numba ``parallel=True``
version (workqueue layer) made frames slower, and the OpenMP layer halved the frame rate, because
their threads compete with Open3D's TBB workers that ``cast_rays`` uses on both cores. A gap of
300 us or more between two ``cast_rays`` calls also makes the next call about 20 % slower (TBB's
workers go to sleep), which bounds the render / bare ``cast_rays`` ratio whatever the per-pixel
code costs.
"""

from __future__ import annotations

import numpy as np
from numba import njit

# Added to world texel coordinates so that truncation is floor: a multiple of every tile size
# (a power of two <= 256) and larger than any coordinate the renderer accepts (|p| < 2^19 texels).
TEXEL_OFFSET = float(2**21)


@njit(cache=True, nogil=True)
def write_rays(rays: np.ndarray, x_u: np.ndarray, y_v: np.ndarray, R: np.ndarray, origin: np.ndarray) -> None:
    """Fill ``rays (H * W, 6) float32`` with the world rays of a pinhole camera at ``origin``.

    The camera-frame direction of pixel ``(u, v)`` is ``(x_u[u], y_v[v], -1)`` (Habitat camera:
    looks along -z), so its world direction is ``R @ (x_u, y_v, -1)`` with ``R`` the camera's
    rotation; the -1 makes Open3D's ``t_hit`` the z-depth.
    """
    H = y_v.shape[0]
    W = x_u.shape[0]
    ox, oy, oz = origin[0], origin[1], origin[2]
    for v in range(H):
        y = y_v[v]
        bx = R[0, 1] * y - R[0, 2]
        by = R[1, 1] * y - R[1, 2]
        bz = R[2, 1] * y - R[2, 2]
        for u in range(W):
            x = x_u[u]
            i = v * W + u
            rays[i, 0] = ox
            rays[i, 1] = oy
            rays[i, 2] = oz
            rays[i, 3] = R[0, 0] * x + bx
            rays[i, 4] = R[1, 0] * x + by
            rays[i, 5] = R[2, 0] * x + bz


@njit(cache=True, nogil=True)
def shade(t: np.ndarray, prim: np.ndarray, x_u: np.ndarray, y_v: np.ndarray, R: np.ndarray, origin: np.ndarray,
          texels_per_m: float, tile_base: np.ndarray, axis: np.ndarray, shade_level: np.ndarray,
          category: np.ndarray, instance: np.ndarray, atlas: np.ndarray, tile: int, max_depth_m: float,
          rgb: np.ndarray, depth: np.ndarray, semantic: np.ndarray, instance_out: np.ndarray) -> None:
    """Turn ``cast_rays`` results into the four images (flattened to ``N = H * W`` pixels).

    Args:
        t: ``(N,)`` float32 hit distances (z-depth, as the rays of :func:`write_rays` have a
            camera-frame z of -1), ``inf`` for no hit.
        prim: ``(N,)`` int32 triangle ids, -1 for no hit.
        x_u, y_v, R, origin: the camera of :func:`write_rays` (the world hit point of pixel
            ``(u, v)`` is ``origin + t R (x_u, y_v, -1)``, recomputed here rather than read back).
        tile_base, axis, shade_level, category, instance: per-triangle tables of length
            ``F + 1``; entry ``F`` is the no-hit sentinel (black tile, void, no instance).
        atlas: packed RGBA texels (red in the low byte), one row-major ``tile x tile`` texture
            per material at ``tile_base``. The hit point's world texel coordinates
            ``q = floor(texels_per_m * p) mod tile`` give the texture's (column, row): ``(qz, qy)``
            on x-facing walls (``axis`` 0), ``(qx, qz)`` on floors and ceilings (1), ``(qx, qy)``
            on z-facing walls (2), so the texture's horizontal axis is horizontal on every wall.
            The texel's RGB is multiplied by the triangle's shade ``shade_level / 32``
            (``shade_level`` in 0..32, render._SHADE_LEVELS).
        rgb, depth, semantic, instance_out: the outputs, ``(N, 3)`` uint8, ``(N,)`` float32
            (0 beyond ``max_depth_m`` and for no hit), ``(N,)`` uint8, ``(N,)`` int32.
    """
    H = y_v.shape[0]
    W = x_u.shape[0]
    sentinel = tile_base.shape[0] - 1
    mask = tile - 1
    kx = texels_per_m * origin[0] + TEXEL_OFFSET
    ky = texels_per_m * origin[1] + TEXEL_OFFSET
    kz = texels_per_m * origin[2] + TEXEL_OFFSET
    for v in range(H):
        y = y_v[v]
        bx = R[0, 1] * y - R[0, 2]
        by = R[1, 1] * y - R[1, 2]
        bz = R[2, 1] * y - R[2, 2]
        for u in range(W):
            i = v * W + u
            p = prim[i]
            k = p if p >= 0 else sentinel
            semantic[i] = category[k]
            instance_out[i] = instance[k]
            ti = t[i]
            depth[i] = ti if ti <= max_depth_m else np.float32(0.0)
            if p < 0:
                rgb[i, 0] = 0
                rgb[i, 1] = 0
                rgb[i, 2] = 0
                continue
            s = texels_per_m * ti
            x = x_u[u]
            # floor(c) mod tile as a truncation of c + OFFSET (OFFSET is a multiple of tile and
            # keeps c + OFFSET positive: see TEXEL_OFFSET).
            qx = np.int64(kx + s * (R[0, 0] * x + bx)) & mask
            qy = np.int64(ky + s * (R[1, 0] * x + by)) & mask
            qz = np.int64(kz + s * (R[2, 0] * x + bz)) & mask
            a = axis[k]
            if a == 0:
                index = qy * tile + qz
            elif a == 1:
                index = qz * tile + qx
            else:
                index = qy * tile + qx
            texel = atlas[tile_base[k] + index]
            level = shade_level[k]  # shade in 1/32 steps: rgb = round(texel * level / 32)
            rgb[i, 0] = ((texel & 255) * level + 16) >> 5
            rgb[i, 1] = (((texel >> 8) & 255) * level + 16) >> 5
            rgb[i, 2] = (((texel >> 16) & 255) * level + 16) >> 5


@njit(cache=True, nogil=True)
def write_rays_many(rays: np.ndarray, x_u: np.ndarray, y_v: np.ndarray, Rs: np.ndarray, origins: np.ndarray,
                    start: int, stop: int) -> None:
    """:func:`write_rays` of cameras ``start .. stop`` of ``Rs (n, 3, 3)``, ``origins (n, 3)`` into
    ``rays (n * H * W, 6)``, camera ``k`` at rows ``k * H * W`` (one call for many frames: a
    thread's share of a batch without a Python call per frame)."""
    P = x_u.shape[0] * y_v.shape[0]
    for k in range(start, stop):
        write_rays(rays[k * P:(k + 1) * P], x_u, y_v, Rs[k], origins[k])


@njit(cache=True, nogil=True)
def shade_many(t: np.ndarray, prim: np.ndarray, x_u: np.ndarray, y_v: np.ndarray, Rs: np.ndarray,
               origins: np.ndarray, texels_per_m: float, tile_base: np.ndarray, axis: np.ndarray,
               shade_level: np.ndarray, category: np.ndarray, instance: np.ndarray, atlas: np.ndarray, tile: int,
               max_depth_m: float, rgb: np.ndarray, depth: np.ndarray, semantic: np.ndarray,
               instance_out: np.ndarray, start: int, stop: int, at: int) -> None:
    """:func:`shade` of frames ``start .. stop`` of a batch (``t``, ``prim``: ``(n, H * W)``; cameras
    ``Rs (n, 3, 3)``, ``origins (n, 3)``) into frames ``at + start .. at + stop`` of the outputs
    ``rgb (N, H * W, 3)``, ``depth``, ``semantic``, ``instance_out (N, H * W)``."""
    for k in range(start, stop):
        j = at + k
        shade(t[k], prim[k], x_u, y_v, Rs[k], origins[k], texels_per_m, tile_base, axis, shade_level, category,
              instance, atlas, tile, max_depth_m, rgb[j], depth[j], semantic[j], instance_out[j])
