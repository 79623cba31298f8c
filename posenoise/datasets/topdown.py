"""Top-down ground truth: semantic / instance maps of a scene, world <-> map transforms, observed masks.

Map convention (SMNet, Cartillier et al. AAAI 2021): square cells of ``cell_size_m`` (2 cm at paper
scale); columns index world x, rows index world z (row 0 at the smallest z); the map covers the
scene's x/z bounds padded by 1 m on each side. The GT maps keep, per cell, the category and
instance of the TOPMOST object surface in the cell: SMNet samples object faces every 1 cm and
keeps the highest point per 2 cm cell; we cast vertical rays onto the object triangles at
``samples_per_cell`` x ``samples_per_cell`` points per cell (1 cm apart for 2 cm cells) and keep
the highest hit. Only object triangles (``instance > 0``) are drawn; structure (walls, floor,
ceiling), which has no instance, leaves its cells 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from posenoise.datasets.scenes import CAMERA_HEIGHT_M, Scene, SceneError, raycasting_scene
from posenoise.geometry import se2_to_se3

__all__ = ["MapFrame", "TopDownMaps", "map_frame_for_scene", "topdown_maps", "backproject_depth", "observed_mask"]


@dataclass(frozen=True)
class MapFrame:
    """A top-down grid: cell ``(row, col)`` covers ``x in [x_min + col c, x_min + (col + 1) c)`` and
    ``z in [z_min + row c, z_min + (row + 1) c)`` with ``c = cell_size_m``."""

    x_min: float
    z_min: float
    cell_size_m: float
    rows: int
    cols: int

    def __post_init__(self) -> None:
        if not self.cell_size_m > 0 or self.rows <= 0 or self.cols <= 0:
            raise SceneError(f"a map frame needs a positive cell size and shape. Got {self}")

    @property
    def shape(self) -> tuple[int, int]:
        return (self.rows, self.cols)

    def world_to_map(self, xz: np.ndarray) -> np.ndarray:
        """``(*, 2)`` world ``(x, z)`` metres -> ``(*, 2)`` int ``(row, col)`` (may lie outside the map)."""
        p = np.asarray(xz, dtype=np.float64)
        col = np.floor((p[..., 0] - self.x_min) / self.cell_size_m)
        row = np.floor((p[..., 1] - self.z_min) / self.cell_size_m)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def map_to_world(self, rc: np.ndarray) -> np.ndarray:
        """``(*, 2)`` ``(row, col)`` -> ``(*, 2)`` world ``(x, z)`` of the cell centres."""
        rc = np.asarray(rc, dtype=np.float64)
        x = self.x_min + (rc[..., 1] + 0.5) * self.cell_size_m
        z = self.z_min + (rc[..., 0] + 0.5) * self.cell_size_m
        return np.stack([x, z], axis=-1)

    def contains(self, rc: np.ndarray) -> np.ndarray:
        """Whether ``(*, 2)`` ``(row, col)`` lie inside the map."""
        rc = np.asarray(rc)
        return (rc[..., 0] >= 0) & (rc[..., 0] < self.rows) & (rc[..., 1] >= 0) & (rc[..., 1] < self.cols)


def map_frame_for_scene(scene: Scene, *, cell_size_m: float = 0.02, padding_m: float = 1.0) -> MapFrame:
    """The map frame covering the scene's x/z bounds plus ``padding_m`` on every side."""
    if not cell_size_m > 0 or padding_m < 0:
        raise SceneError(f"cell_size_m must be > 0 and padding_m >= 0. Got {cell_size_m}, {padding_m}")
    lo, hi = scene.bounds
    x_min, z_min = lo[0] - padding_m, lo[2] - padding_m
    cols = int(np.ceil((hi[0] + padding_m - x_min) / cell_size_m))
    rows = int(np.ceil((hi[2] + padding_m - z_min) / cell_size_m))
    return MapFrame(float(x_min), float(z_min), float(cell_size_m), rows, cols)


@dataclass(frozen=True, eq=False)
class TopDownMaps:
    """GT top-down maps on ``frame``: ``semantic (rows, cols) uint8`` (0 = no object),
    ``instance (rows, cols) int32`` (0 = none), ``height (rows, cols) float32`` metres of the topmost
    object surface (nan where there is none)."""

    frame: MapFrame
    semantic: np.ndarray
    instance: np.ndarray
    height: np.ndarray


def topdown_maps(scene: Scene, frame: MapFrame | None = None, *, samples_per_cell: int = 2,
                 chunk_rays: int = 2_000_000) -> TopDownMaps:
    """Semantic and instance top-down maps: the topmost object surface per cell.

    Args:
        scene: the scene; only triangles with ``instance > 0`` (objects) are drawn.
        frame: the map frame (default :func:`map_frame_for_scene` at 2 cm).
        samples_per_cell: ``k``: ``k x k`` vertical rays per cell, evenly spread inside it.
        chunk_rays: rays cast per Open3D call (bounds the memory).
    """
    import open3d as o3d

    frame = frame or map_frame_for_scene(scene)
    if samples_per_cell < 1:
        raise SceneError(f"samples_per_cell must be >= 1. Got {samples_per_cell}")
    semantic = np.zeros(frame.shape, np.uint8)
    instance = np.zeros(frame.shape, np.int32)
    height = np.full(frame.shape, np.nan, np.float32)
    obj = np.flatnonzero(scene.instance > 0)
    if obj.size == 0:
        return TopDownMaps(frame, semantic, instance, height)
    objects = Scene(scene.vertices, scene.triangles[obj], scene.category[obj], scene.instance[obj],
                    scene.material[obj], scene.materials, scene_id=scene.scene_id)
    rc = raycasting_scene(objects)
    k = samples_per_cell
    offsets = (np.arange(k) + 0.5) / k  # sample positions inside a cell, in cell units
    top = float(scene.bounds[1][1]) + 1.0
    rows_per_chunk = max(1, chunk_rays // (frame.cols * k * k))
    for r0 in range(0, frame.rows, rows_per_chunk):
        r1 = min(frame.rows, r0 + rows_per_chunk)
        zs = frame.z_min + (np.arange(r0, r1)[:, None] + offsets[None, :]).ravel() * frame.cell_size_m
        xs = frame.x_min + (np.arange(frame.cols)[:, None] + offsets[None, :]).ravel() * frame.cell_size_m
        zz, xx = np.meshgrid(zs, xs, indexing="ij")  # (rows_chunk * k, cols * k)
        rays = np.zeros(zz.shape + (6,), np.float32)
        rays[..., 0], rays[..., 1], rays[..., 2], rays[..., 4] = xx, top, zz, -1.0
        hit = rc.cast_rays(o3d.core.Tensor(rays))
        t = hit["t_hit"].numpy()
        prim = hit["primitive_ids"].numpy().astype(np.int64)
        n_r, n_c = r1 - r0, frame.cols
        t_cells = t.reshape(n_r, k, n_c, k).transpose(0, 2, 1, 3).reshape(n_r, n_c, k * k)
        p_cells = prim.reshape(n_r, k, n_c, k).transpose(0, 2, 1, 3).reshape(n_r, n_c, k * k)
        best = np.argmin(t_cells, axis=-1)  # smallest t = highest surface; inf where nothing hit
        t_best = np.take_along_axis(t_cells, best[..., None], -1)[..., 0]
        p_best = np.take_along_axis(p_cells, best[..., None], -1)[..., 0]
        hit_mask = np.isfinite(t_best)
        tri = np.where(hit_mask, p_best, 0)
        semantic[r0:r1] = np.where(hit_mask, objects.category[tri], 0)
        instance[r0:r1] = np.where(hit_mask, objects.instance[tri], 0)
        height[r0:r1] = np.where(hit_mask, top - t_best, np.nan)
    return TopDownMaps(frame, semantic, instance, height)


def backproject_depth(depth_m: np.ndarray, *, fx: float, fy: float, cx: float, cy: float) -> tuple[np.ndarray, np.ndarray]:
    """Back-project a z-depth image to camera-frame points (Habitat camera: x right, y up, looks along -z).

    SMNet's back-projection: ``x = z (u + 0.5 - cx) / fx``, ``y = z (v + 0.5 - cy) / fy`` with the image
    row v growing downward, so the camera-frame point is ``(x, -y, -z)``.

    Args:
        depth_m: ``(H, W)`` float depth in metres, 0 = invalid.

    Returns:
        ``(points (N, 3) float64, pixel_index (N,) int)`` for the N valid pixels (row-major index).
    """
    d = np.asarray(depth_m)
    if d.ndim != 2:
        raise SceneError(f"depth must be an (H, W) image. Got shape {d.shape}")
    idx = np.flatnonzero(d.ravel() > 0)
    v, u = np.divmod(idx, d.shape[1])
    z = d.ravel()[idx].astype(np.float64)
    x = z * (u + 0.5 - cx) / fx
    y = z * (v + 0.5 - cy) / fy
    return np.stack([x, -y, -z], axis=-1), idx


def observed_mask(frame: MapFrame, depths: np.ndarray, poses: np.ndarray, *, fx: float, fy: float, cx: float,
                  cy: float, camera_height_m: float = CAMERA_HEIGHT_M, max_above_camera_m: float = 0.5) -> np.ndarray:
    """Cells of ``frame`` observed along a tour: the union over frames of the cells hit by depth points.

    Points higher than ``camera_height_m + max_above_camera_m`` are dropped (SMNet's height filter;
    no lower bound, so the floor counts as observed).

    Args:
        depths: ``(T, H, W)`` z-depth images, metres (0 = invalid).
        poses: ``(T, 3)`` SE(2) poses ``(x, z, yaw)`` the frames were taken from.

    Returns:
        ``(rows, cols)`` bool mask.
    """
    depths = np.asarray(depths)
    poses = np.asarray(poses, dtype=np.float64)
    if depths.ndim != 3 or poses.shape != (depths.shape[0], 3):
        raise SceneError(f"need (T, H, W) depths and (T, 3) poses. Got {depths.shape} and {poses.shape}")
    mask = np.zeros(frame.shape, bool)
    T_world_cam = se2_to_se3(poses, height_m=camera_height_m)
    for depth, T in zip(depths, T_world_cam):
        pts, _ = backproject_depth(depth, fx=fx, fy=fy, cx=cx, cy=cy)
        world = pts @ T[:3, :3].T + T[:3, 3]
        world = world[world[:, 1] <= camera_height_m + max_above_camera_m]
        rc = frame.world_to_map(world[:, [0, 2]])
        rc = rc[frame.contains(rc)]
        mask[rc[:, 0], rc[:, 1]] = True
    return mask
