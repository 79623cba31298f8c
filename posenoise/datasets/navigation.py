"""Navigable occupancy grid of a scene, geodesic distances and shortest paths.

Convention (top-down map, Habitat frame):
    the grid covers the ground plane ``(x, z)``; cell ``(row, col)`` is the square
    ``[x_min + col * c, x_min + (col + 1) * c) x [z_min + row * c, z_min + (row + 1) * c)`` with
    ``c = cell_size_m``: rows index z, columns index x. ``free[row, col]`` is True when EVERY point
    of that (closed) square is a position where the agent's disc of radius ``agent_radius_m`` and
    height ``agent_height_m`` stands on the floor without touching an obstacle (see
    :func:`build_navgrid` for the rule). A world point is navigable when the cell that contains it
    is free; points outside the grid are not navigable. A grid covers one floor: its height is
    found by :func:`find_floor_levels` (one level per storey) or given as ``floor_y_m``.

Paths: :meth:`NavGrid.shortest_path` searches the 8-connected grid with scikit-image's
``MCP_Geometric`` (step cost = cell size times 1 or sqrt 2), then pulls the string: waypoints are
dropped while the straight segment between the remaining ones stays in free cells (an exact
grid traversal, :meth:`NavGrid.segment_free_fraction`). The geodesic distance is the length of
that polyline, so in an open room it is the Euclidean distance.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from scipy import ndimage

from posenoise.datasets._navigation_kernels import T_EPS, free_fractions
from posenoise.datasets.scenes import Scene, raycasting_scene, triangle_normals
from posenoise.errors import PosenoiseError

__all__ = [
    "NavigationError",
    "NavGrid",
    "GoalPlanner",
    "build_navgrid",
    "find_floor_levels",
    "erosion_footprint",
    "path_length",
]

_EIGHT = np.ones((3, 3), dtype=bool)  # 8-connectivity, the moves MCP_Geometric allows


class NavigationError(PosenoiseError):
    """A navigation grid that cannot be built or queried: bad cell size, empty grid, bad points."""


def _as_points(xz: np.ndarray, name: str = "xz") -> np.ndarray:
    arr = np.asarray(xz, dtype=np.float64)
    if arr.ndim < 1 or arr.shape[-1] != 2:
        raise NavigationError(f"{name} must be ground-plane points of shape (*, 2) as (x, z). Got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise NavigationError(f"{name} must be finite")
    return arr


def _as_point(xz: np.ndarray, name: str) -> np.ndarray:
    arr = _as_points(xz, name)
    if arr.shape != (2,):
        raise NavigationError(f"{name} must be one point of shape (2,) as (x, z). Got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class NavGrid:
    """A navigable occupancy grid on the ground plane (see the module docstring for the convention).

    Attributes:
        free: ``(H, W)`` bool, True where the agent (its radius already applied) may stand;
            rows index z, columns index x.
        cell_size_m: side of a square cell, metres, > 0.
        x_min: world x of the corner of cell ``(0, 0)`` (the cell's smallest x), metres.
        z_min: world z of the corner of cell ``(0, 0)``, metres.
    """

    free: np.ndarray
    cell_size_m: float
    x_min: float
    z_min: float

    def __post_init__(self) -> None:
        free = np.asarray(self.free)
        if free.ndim != 2 or free.shape[0] == 0 or free.shape[1] == 0:
            raise NavigationError(f"free must be a non-empty (H, W) boolean grid. Got shape {free.shape}")
        cs = float(self.cell_size_m)
        if not (math.isfinite(cs) and cs > 0):
            raise NavigationError(f"cell_size_m must be a positive number of metres. Got {self.cell_size_m!r}")
        if not (math.isfinite(float(self.x_min)) and math.isfinite(float(self.z_min))):
            raise NavigationError(f"x_min and z_min must be finite. Got {self.x_min!r}, {self.z_min!r}")
        free = np.ascontiguousarray(free, dtype=bool).copy()
        free.flags.writeable = False
        object.__setattr__(self, "free", free)
        object.__setattr__(self, "cell_size_m", cs)
        object.__setattr__(self, "x_min", float(self.x_min))
        object.__setattr__(self, "z_min", float(self.z_min))

    # ---- geometry of the grid -------------------------------------------------------------

    @property
    def shape(self) -> tuple[int, int]:
        """``(H, W)``: rows (z) and columns (x)."""
        return self.free.shape  # type: ignore[return-value]

    @property
    def num_free(self) -> int:
        return int(self.free.sum())

    @property
    def bounds_xz(self) -> tuple[float, float, float, float]:
        """``(x_min, z_min, x_max, z_max)`` of the area the grid covers, metres."""
        h, w = self.shape
        return (self.x_min, self.z_min, self.x_min + w * self.cell_size_m, self.z_min + h * self.cell_size_m)

    def world_to_cell(self, xz: np.ndarray) -> np.ndarray:
        """Cells containing world points: ``(*, 2)`` ``(x, z)`` metres -> ``(*, 2)`` int64 ``(row, col)``.

        Points outside the grid give indices outside ``[0, H) x [0, W)`` (not clipped).
        """
        p = _as_points(xz)
        col = np.floor((p[..., 0] - self.x_min) / self.cell_size_m)
        row = np.floor((p[..., 1] - self.z_min) / self.cell_size_m)
        return np.stack([row, col], axis=-1).astype(np.int64)

    def cell_to_world(self, rc: np.ndarray) -> np.ndarray:
        """Centres of cells: ``(*, 2)`` ``(row, col)`` -> ``(*, 2)`` float64 ``(x, z)`` metres."""
        c = np.asarray(rc)
        if c.ndim < 1 or c.shape[-1] != 2:
            raise NavigationError(f"rc must be cell indices of shape (*, 2) as (row, col). Got shape {c.shape}")
        c = c.astype(np.float64)
        x = self.x_min + (c[..., 1] + 0.5) * self.cell_size_m
        z = self.z_min + (c[..., 0] + 0.5) * self.cell_size_m
        return np.stack([x, z], axis=-1)

    def _free_at_cells(self, rc: np.ndarray) -> np.ndarray:
        h, w = self.shape
        r, c = rc[..., 0], rc[..., 1]
        inside = (r >= 0) & (r < h) & (c >= 0) & (c < w)
        out = np.zeros(r.shape, dtype=bool)
        out[inside] = self.free[r[inside], c[inside]]
        return out

    def is_navigable(self, xz: np.ndarray) -> np.ndarray:
        """Whether world points are navigable: ``(*, 2)`` -> ``(*)`` bool (a 0-d array for one point).

        A point is navigable when its cell is free; outside the grid is not navigable.
        """
        return self._free_at_cells(self.world_to_cell(xz))

    # ---- connectivity -----------------------------------------------------------------------

    @cached_property
    def component_labels(self) -> np.ndarray:
        """``(H, W)`` int32 labels of the 8-connected components of the free cells (0 = blocked)."""
        labels, _ = ndimage.label(self.free, structure=_EIGHT)
        return labels.astype(np.int32)

    def largest_component(self) -> "NavGrid":
        """A grid whose free cells are only the largest 8-connected component of this one's.

        Ties are broken by the smallest label (row-major first cell). A grid without free cells is
        returned unchanged.
        """
        labels = self.component_labels
        counts = np.bincount(labels.ravel())
        if counts.shape[0] <= 1:
            return self
        keep = int(np.argmax(counts[1:])) + 1
        return NavGrid(labels == keep, self.cell_size_m, self.x_min, self.z_min)

    def reachable(self, a_xz: np.ndarray, b_xz: np.ndarray) -> bool:
        """Whether ``b`` can be reached from ``a`` (both navigable, in the same 8-connected component)."""
        a, b = _as_point(a_xz, "a_xz"), _as_point(b_xz, "b_xz")
        ra, rb = self.world_to_cell(a), self.world_to_cell(b)
        if not (self._free_at_cells(ra) and self._free_at_cells(rb)):
            return False
        labels = self.component_labels
        return bool(labels[ra[0], ra[1]] == labels[rb[0], rb[1]])

    # ---- sampling ---------------------------------------------------------------------------

    def sample_navigable(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """Sample ``n`` navigable points: ``(n, 2)`` float64 ``(x, z)`` metres.

        A free cell is drawn uniformly (with replacement), then a point uniformly inside it; the
        whole cell is navigable by construction, so every sample is (a point that rounding puts on
        the cell's far edge is moved to the centre). To sample only where a path from everywhere
        else exists, call it on :meth:`largest_component`.

        Raises:
            NavigationError: ``n < 0`` or a grid without free cells.
        """
        if int(n) != n or n < 0:
            raise NavigationError(f"n must be a non-negative integer. Got {n!r}")
        cells = np.argwhere(self.free)
        if cells.shape[0] == 0:
            raise NavigationError("cannot sample navigable points: the grid has no free cell")
        pick = cells[rng.integers(0, cells.shape[0], size=int(n))]
        jitter = rng.random((int(n), 2))
        xz = np.stack(
            [self.x_min + (pick[:, 1] + jitter[:, 0]) * self.cell_size_m,
             self.z_min + (pick[:, 0] + jitter[:, 1]) * self.cell_size_m],
            axis=-1,
        )
        off = np.any(self.world_to_cell(xz) != pick, axis=-1)
        xz[off] = self.cell_to_world(pick[off])
        return xz

    # ---- segments ---------------------------------------------------------------------------

    def _free_fractions(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Exact traversal of ``N`` segments ``a -> b`` (``(N, 2)`` each) through the grid's cells.

        Returns:
            ``t_free (N,)``: the largest ``t`` in ``[0, 1]`` such that ``a + s (b - a)`` lies in free
            cells for all ``s < t`` (1.0: the whole segment is clear; 0.0: ``a`` is not navigable),
            and ``t_prev (N,)``: the midpoint parameter of the last free interval before ``t_free``
            (a point there is navigable; -1 when there is none).

        The segment is split at every crossing of a grid line; each piece lies in one cell, which
        is looked up at the piece's midpoint. Pieces of zero length (passing exactly through a
        cell corner) touch a cell without entering it and are ignored. The loop is compiled:
        :func:`posenoise.datasets._navigation_kernels.free_fractions`.
        """
        n = a.shape[0]
        t_free, t_prev = np.empty(n), np.empty(n)
        free_fractions(np.ascontiguousarray(a, dtype=np.float64), np.ascontiguousarray(b, dtype=np.float64),
                       np.ascontiguousarray(self.free, dtype=np.bool_), float(self.x_min), float(self.z_min),
                       float(self.cell_size_m), T_EPS, t_free, t_prev)
        return t_free, t_prev

    def segment_free_fraction(self, a_xz: np.ndarray, b_xz: np.ndarray) -> float:
        """Fraction ``t`` in ``[0, 1]`` of the segment ``a -> b`` that stays navigable from ``a``.

        ``1.0`` when every point of the segment is navigable, ``0.0`` when ``a`` is not. Exact
        (every grid cell the segment enters is checked), not sampled.
        """
        a, b = _as_point(a_xz, "a_xz"), _as_point(b_xz, "b_xz")
        t_free, _ = self._free_fractions(a[None], b[None])
        return float(t_free[0])

    def line_of_sight(self, a_xz: np.ndarray, b_xz: np.ndarray) -> np.ndarray:
        """Whether the straight segments ``a -> b`` lie in free cells: ``(*, 2)`` each -> ``(*)`` bool."""
        a, b = _as_points(a_xz, "a_xz"), _as_points(b_xz, "b_xz")
        a, b = np.broadcast_arrays(a, b)
        shape = a.shape[:-1]
        t_free, _ = self._free_fractions(a.reshape(-1, 2), b.reshape(-1, 2))
        return (t_free >= 1.0).reshape(shape)

    # ---- paths -------------------------------------------------------------------------------

    @cached_property
    def _costs(self) -> np.ndarray:
        return np.where(self.free, 1.0, np.inf)

    def planner(self, goal_xz: np.ndarray) -> "GoalPlanner":
        """A :class:`GoalPlanner`: shortest paths from any point to ``goal_xz`` (one search)."""
        return GoalPlanner(self, goal_xz)

    def shortest_path(self, a_xz: np.ndarray, b_xz: np.ndarray) -> np.ndarray:
        """Shortest path from ``a`` to ``b``: ``(K, 2)`` world waypoints ``(x, z)``, ``a`` first, ``b`` last.

        Consecutive waypoints are joined by straight segments that stay in free cells. Returns a
        ``(0, 2)`` array when ``b`` cannot be reached from ``a`` (either point not navigable, or
        in different components); ``(1, 2)`` (``[a]``) when ``a == b``.
        """
        a, b = _as_point(a_xz, "a_xz"), _as_point(b_xz, "b_xz")
        if not self.reachable(a, b):
            return np.zeros((0, 2))
        from skimage.graph import MCP_Geometric

        ra, rb = (tuple(int(i) for i in self.world_to_cell(p)) for p in (a, b))
        mcp = MCP_Geometric(self._costs, fully_connected=True)
        mcp.find_costs([ra], [rb], find_all_ends=True)
        cells = np.asarray(mcp.traceback(rb), dtype=np.int64)
        return _pull_string(self, _cell_path_points(self, a, cells, b))

    def geodesic_distance(self, a_xz: np.ndarray, b_xz: np.ndarray) -> float:
        """Length of :meth:`shortest_path` in metres; ``inf`` when ``b`` is not reachable from ``a``."""
        return path_length(self.shortest_path(a_xz, b_xz))

    def distance_field(self, goal_xz: np.ndarray) -> np.ndarray:
        """``(H, W)`` float64 grid distances (metres, 8-connected octile metric) of every cell's centre
        to the goal's cell; ``inf`` for blocked and unreachable cells. An upper bound of the geodesic
        distance by at most 8 %, with no local minimum but the goal: a potential to descend."""
        return self.planner(goal_xz).distance_field


def path_length(path_xz: np.ndarray) -> float:
    """Length of a ``(K, 2)`` polyline in metres; ``inf`` for an empty one (no path), 0 for one point."""
    p = np.asarray(path_xz, dtype=np.float64)
    if p.shape[0] == 0:
        return math.inf
    return float(np.linalg.norm(np.diff(p, axis=0), axis=1).sum())


def _cell_path_points(grid: NavGrid, a: np.ndarray, cells: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``[a, centres of the cell path's corners, b]``: a polyline with clear segments.

    Only the cells where the 8-connected move changes direction are kept (a straight run of moves
    is a straight segment through free cells), which makes the string pulling cheap.
    """
    if cells.shape[0] > 2:
        step = np.diff(cells, axis=0)
        turn = np.any(step[1:] != step[:-1], axis=1)
        cells = cells[np.r_[True, turn, True]]
    return np.concatenate([a[None], grid.cell_to_world(cells), b[None]])


def _pull_string(grid: NavGrid, pts: np.ndarray) -> np.ndarray:
    """Shorten a ``(K, 2)`` polyline whose consecutive segments are clear: from each kept point jump
    to the farthest later point in line of sight (greedy, exact segment checks)."""
    keep = [0]
    i, k = 0, pts.shape[0]
    while i < k - 1:
        later = pts[i + 1:]
        clear = grid.line_of_sight(np.broadcast_to(pts[i], later.shape), later)
        j = i + 1 + (int(np.flatnonzero(clear)[-1]) if clear.any() else 0)
        keep.append(j)
        i = j
    out = pts[keep]
    dup = np.r_[False, np.all(np.abs(np.diff(out, axis=0)) < 1e-12, axis=1)]
    return out[~dup]


class GoalPlanner:
    """Shortest paths from any point of a grid to one goal, from a single ``MCP_Geometric`` search.

    The path follower queries a new path after every collision; one search from the goal (about
    50 ms for 160k cells) serves all of them through ``MCP.traceback``.

    Attributes:
        grid: the :class:`NavGrid`.
        goal_xz: ``(2,)`` goal, metres.
        distance_field: ``(H, W)`` octile grid distance (metres) of each cell to the goal's cell,
            ``inf`` where unreachable.
    """

    def __init__(self, grid: NavGrid, goal_xz: np.ndarray) -> None:
        from skimage.graph import MCP_Geometric

        self.grid = grid
        self.goal_xz = _as_point(goal_xz, "goal_xz").copy()
        rc = grid.world_to_cell(self.goal_xz)
        self._goal_cell = (int(rc[0]), int(rc[1]))
        self.goal_navigable = bool(grid._free_at_cells(rc))
        if self.goal_navigable:
            self._mcp = MCP_Geometric(grid._costs, fully_connected=True)
            cum, _ = self._mcp.find_costs([self._goal_cell])
            self.distance_field = np.asarray(cum, dtype=np.float64) * grid.cell_size_m
        else:
            self._mcp = None
            self.distance_field = np.full(grid.shape, np.inf)

    def distance_at(self, xz: np.ndarray) -> np.ndarray:
        """:attr:`distance_field` at the cells of ``(*, 2)`` points; ``inf`` outside or blocked."""
        rc = self.grid.world_to_cell(xz)
        h, w = self.grid.shape
        inside = (rc[..., 0] >= 0) & (rc[..., 0] < h) & (rc[..., 1] >= 0) & (rc[..., 1] < w)
        out = np.full(rc.shape[:-1], np.inf)
        out[inside] = self.distance_field[rc[..., 0][inside], rc[..., 1][inside]]
        return out

    def reachable_from(self, xz: np.ndarray) -> bool:
        return bool(np.isfinite(self.distance_at(_as_point(xz, "xz"))))

    def path_from(self, xz: np.ndarray) -> np.ndarray:
        """Shortest path from ``xz`` to the goal: ``(K, 2)`` waypoints (``xz`` first, the goal last);
        ``(0, 2)`` when the goal cannot be reached from ``xz``."""
        p = _as_point(xz, "xz")
        if not self.reachable_from(p):
            return np.zeros((0, 2))
        rc = self.grid.world_to_cell(p)
        cells = np.asarray(self._mcp.traceback((int(rc[0]), int(rc[1]))), dtype=np.int64)[::-1]
        return _pull_string(self.grid, _cell_path_points(self.grid, p, cells, self.goal_xz))


# --------------------------------------------------------------------------------------------
# Building the grid from a mesh
# --------------------------------------------------------------------------------------------


def erosion_footprint(agent_radius_m: float, cell_size_m: float) -> np.ndarray:
    """``(2k+1, 2k+1)`` bool: the cell offsets ``(di, dj)`` whose squares come closer than
    ``agent_radius_m`` to the square of the centre cell.

    The distance between two cells' closed squares is ``c * hypot(max(|di|-1, 0), max(|dj|-1, 0))``;
    a free cell must keep every one of its points at least the radius away from every blocked
    square, so a cell is blocked when a blocked cell lies at an offset with a distance < radius.
    The 8 neighbours are always in the footprint (distance 0).
    """
    k = int(math.ceil(agent_radius_m / cell_size_m)) + 1
    d = np.arange(-k, k + 1)
    gap = np.maximum(np.abs(d) - 1, 0) * cell_size_m
    dist = np.hypot(gap[:, None], gap[None, :])
    out = dist < agent_radius_m - 1e-12 * cell_size_m
    out[k, k] = True  # a blocked cell stays blocked, even for a zero radius
    return out


_SHRINK_M = 1e-4  # inward offset of every triangle before ray casting (see _standable_cells)


def _shrunk_soup(scene: Scene, normals: np.ndarray) -> Scene:
    """The scene as a triangle soup with every triangle moved ``_SHRINK_M`` against its normal.

    Open3D's ``list_intersections`` drops a hit whose distance equals the previous hit's (to
    count a ray through a shared edge once), so of two coincident faces (a wall's top on the
    ceiling's bottom, a box on the floor) only one may be listed. Shrinking every solid by 0.1 mm
    separates such faces by 0.2 mm while coplanar triangles of one face stay coplanar.
    """
    tri = scene.vertices[scene.triangles] - _SHRINK_M * normals[:, None, :]  # (F, 3, 3)
    f = scene.num_triangles
    return Scene(tri.reshape(-1, 3), np.arange(3 * f, dtype=np.int32).reshape(f, 3), scene.category,
                 scene.instance, scene.material, scene.materials, scene_id=scene.scene_id)


# --------------------------------------------------------------------------------------------
# Floor levels
# --------------------------------------------------------------------------------------------

FLOOR_SAMPLE_SPACING_M = 0.1  # spacing of the vertical sample lines of find_floor_levels, metres
FLOOR_BIN_M = 0.02  # height bin of the floor histogram, metres (a level's area sums 3 bins: 6 cm)
FLOOR_MIN_AREA_M2 = 1.0  # a level needs at least this much standable area, square metres
FLOOR_MIN_AREA_FRACTION = 0.25  # ... and at least this fraction of the largest level's area
FLOOR_MAX_SLOPE_DEG = 30.0  # an upward-facing surface: normal within this angle of +y
_MAX_FLOOR_SAMPLES = 4_000_000  # the sample spacing grows on huge meshes to stay under this


def _vertical_hits(rc, x: np.ndarray, z: np.ndarray, y_start: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every surface crossed by the upward rays from ``(x, y_start, z)``: ``(N,)`` float arrays ``x``, ``z``
    -> ``(ray_id, y, primitive_id)``, one entry per hit (Open3D ``list_intersections``, float32 rays)."""
    import open3d as o3d

    n = x.size
    rays = np.empty((n, 6), dtype=np.float32)
    rays[:, 0], rays[:, 1], rays[:, 2] = x, y_start, z
    rays[:, 3:] = (0.0, 1.0, 0.0)
    hits = rc.list_intersections(o3d.core.Tensor(rays))
    splits = hits["ray_splits"].numpy().astype(np.int64)
    ray_id = np.repeat(np.arange(n), np.diff(splits))
    y = y_start + hits["t_hit"].numpy().astype(np.float64)
    return ray_id, y, hits["primitive_ids"].numpy().astype(np.int64)


def _standable_heights(scene: Scene, rc, normals: np.ndarray, *, agent_height_m: float,
                       spacing_m: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Where the agent could stand, one entry per crossing of a sample line: ``heights (K,)`` metres,
    ``roofed (K,)`` bool (a ceiling above, else nothing above), and the area (square metres) each
    sample stands for. See :func:`find_floor_levels` for the rule."""
    lo, hi = scene.bounds
    ext_x, ext_z = max(float(hi[0] - lo[0]), 1e-9), max(float(hi[2] - lo[2]), 1e-9)
    s = max(float(spacing_m), math.sqrt(ext_x * ext_z / _MAX_FLOOR_SAMPLES))
    shift = np.array([math.sqrt(2.0), math.sqrt(3.0)]) * 1.0e-3  # off the edges of round meshes
    xs = lo[0] + (np.arange(max(1, math.ceil(ext_x / s))) + 0.5 + shift[0]) * s
    zs = lo[2] + (np.arange(max(1, math.ceil(ext_z / s))) + 0.5 + shift[1]) * s
    xx, zz = np.meshgrid(xs, zs)
    ray_id, y, prim = _vertical_hits(rc, xx.ravel(), zz.ravel(), float(lo[1]) - 1.0)
    if y.size == 0:
        return np.zeros(0), np.zeros(0, dtype=bool), s * s
    order = np.lexsort((y, ray_id))
    ray_id, y, prim = ray_id[order], y[order], prim[order]
    ny = normals[prim, 1]
    up = ny >= math.cos(math.radians(FLOOR_MAX_SLOPE_DEG))
    has_next = np.r_[ray_id[1:] == ray_id[:-1], False]
    nxt = np.minimum(np.arange(y.size) + 1, y.size - 1)
    roofed = up & has_next & (ny[nxt] < -1e-6) & (y[nxt] - y >= agent_height_m)
    keep = roofed | (up & ~has_next)
    # Exact heights: a horizontal triangle's vertex y (a floor built at y = 0 gives 0.0); else the
    # hit, moved back by the shrink of the ray-cast copy (_shrunk_soup).
    vy = scene.vertices[scene.triangles[prim[keep]], 1]
    flat = vy.max(axis=1) == vy.min(axis=1)
    heights = np.where(flat, vy[:, 0], y[keep] + _SHRINK_M / np.maximum(ny[keep], 1e-6))
    return heights, roofed[keep], s * s


def _pick_levels(heights: np.ndarray, sample_area_m2: float, *, separation_m: float,
                 min_area_m2: float) -> tuple[float, ...]:
    """Floor levels from standable heights: peaks of the area histogram (see :func:`find_floor_levels`)."""
    if heights.size == 0:
        return ()
    bins = np.floor(heights / FLOOR_BIN_M).astype(np.int64)
    bins -= bins.min()
    raw = np.bincount(bins).astype(np.float64) * sample_area_m2
    window = raw.copy()  # area within one bin of each bin
    window[1:] += raw[:-1]
    window[:-1] += raw[1:]
    threshold = max(float(min_area_m2), FLOOR_MIN_AREA_FRACTION * float(window.max()))
    picked: list[int] = []
    for b in np.lexsort((np.arange(raw.size), -raw, -window)):  # largest first; ties: larger bin, lower
        if window[b] < threshold:
            break
        if all(abs(int(b) - p) * FLOOR_BIN_M > separation_m for p in picked):
            picked.append(int(b))
    levels = []
    for b in sorted(picked):
        members = np.sort(heights[np.abs(bins - b) <= 1])
        levels.append(float(members[(members.size - 1) // 2]))  # lower median: a sampled height
    return tuple(levels)


def _floor_levels(scene: Scene, rc, normals: np.ndarray, *, agent_height_m: float, spacing_m: float,
                  min_area_m2: float) -> tuple[float, ...]:
    """:func:`find_floor_levels` on a prepared ray-casting scene: roofed heights first, then all."""
    heights, roofed, area = _standable_heights(scene, rc, normals, agent_height_m=agent_height_m,
                                               spacing_m=spacing_m)
    levels = _pick_levels(heights[roofed], area, separation_m=agent_height_m, min_area_m2=min_area_m2)
    if not levels:
        levels = _pick_levels(heights, area, separation_m=agent_height_m, min_area_m2=min_area_m2)
    return levels


def find_floor_levels(scene: Scene, *, agent_height_m: float = 1.5, spacing_m: float = FLOOR_SAMPLE_SPACING_M,
                      min_area_m2: float = FLOOR_MIN_AREA_M2) -> tuple[float, ...]:
    """The heights of a mesh's floors, one per storey, ascending (metres, world y).

    Rule (an area-weighted histogram of the heights of upward-facing surfaces the agent fits on):
        (i) vertical lines every ``spacing_m`` over the scene's x/z bounds list every surface they
            cross (Open3D ``list_intersections`` on the 0.1 mm shrunk copy of :func:`_shrunk_soup`);
            each crossing stands for ``spacing_m ** 2`` of area;
        (ii) a crossing is *roofed* standable when its surface faces up (normal within
            ``FLOOR_MAX_SLOPE_DEG`` = 30 degrees of +y) and the next surface above it on the line
            faces down (a ceiling) at least ``agent_height_m`` higher. Levels come from the roofed
            crossings; only when they give none (an open-topped model) are upward-facing surfaces
            with nothing above added. So the top of a closed mesh's roof slab is never a floor;
        (iii) heights are binned by ``FLOOR_BIN_M`` = 2 cm; a bin's area is that of the bin and
            both neighbours (6 cm, room for a scan's floor noise). Bins are visited by decreasing
            area; one becomes a level when its area is at least ``min_area_m2`` (1 m^2) and
            ``FLOOR_MIN_AREA_FRACTION`` = 25 % of the largest, and it lies more than
            ``agent_height_m`` from every level already taken: table tops, beds and stair treads
            join the storey they stand in, and storeys (about 3 m apart) are told apart;
        (iv) a level's height is the lower median of the crossings within its 6 cm window; a
            horizontal triangle gives its exact vertex y, so a floor built at y = 0 gives 0.0.

    Limitations: a split-level floor (parts less than ``agent_height_m`` apart) counts as one
    storey, the larger part; a storey with no ceiling in a mesh whose other storeys have one is
    missed (pass its height to :func:`build_navgrid` as ``floor_y_m``).

    Args:
        scene: the mesh (y up, outward normals).
        agent_height_m: agent height and least storey separation, metres (> 0).
        spacing_m: distance between the sample lines, metres (> 0); grows on meshes so large that
            more than 4 million lines would be cast.
        min_area_m2: least standable area of a level, square metres (>= 0).

    Returns:
        The levels' heights, ascending; empty when no surface qualifies.

    Raises:
        NavigationError: a non-positive height or spacing, a negative area.
    """
    for name, value, ok in (("agent_height_m", agent_height_m, agent_height_m > 0),
                            ("spacing_m", spacing_m, spacing_m > 0), ("min_area_m2", min_area_m2, min_area_m2 >= 0)):
        if not (math.isfinite(value) and ok):
            raise NavigationError(f"{name} must be a finite number {'>= 0' if name == 'min_area_m2' else '> 0'}. "
                                  f"Got {value!r}")
    normals = triangle_normals(scene)
    rc = raycasting_scene(_shrunk_soup(scene, normals))
    return _floor_levels(scene, rc, normals, agent_height_m=agent_height_m, spacing_m=spacing_m,
                         min_area_m2=min_area_m2)


# --------------------------------------------------------------------------------------------
# The grid
# --------------------------------------------------------------------------------------------


def _check_sizes(cell_size_m: float, agent_radius_m: float, agent_height_m: float, floor_tolerance_m: float) -> float:
    """The validated cell size of :func:`build_navgrid`'s arguments."""
    cs = float(cell_size_m)
    if not (math.isfinite(cs) and cs > 0):
        raise NavigationError(f"cell_size_m must be a positive number of metres. Got {cell_size_m!r}")
    if not (math.isfinite(agent_radius_m) and agent_radius_m >= 0):
        raise NavigationError(f"agent_radius_m must be >= 0. Got {agent_radius_m!r}")
    if not (math.isfinite(floor_tolerance_m) and floor_tolerance_m > 0):
        raise NavigationError(f"floor_tolerance_m must be > 0. Got {floor_tolerance_m!r}")
    if not (math.isfinite(agent_height_m) and agent_height_m > floor_tolerance_m):
        raise NavigationError(
            f"agent_height_m must exceed floor_tolerance_m ({floor_tolerance_m}). Got {agent_height_m!r}"
        )
    return cs


def _grid_frame(scene: Scene, cs: float,
                bounds_xz: tuple[float, float, float, float] | None) -> tuple[float, float, int, int]:
    """``(x0, z0, H, W)`` of the grid: ``bounds_xz``, or the scene's bounds plus one cell with the
    corner on a multiple of the cell size."""
    if bounds_xz is None:
        lo, hi = scene.bounds
        x0 = math.floor(lo[0] / cs) * cs - cs
        z0 = math.floor(lo[2] / cs) * cs - cs
        x1, z1 = hi[0] + cs, hi[2] + cs
    else:
        x0, z0, x1, z1 = (float(b) for b in bounds_xz)
    w = int(math.ceil((x1 - x0) / cs - 1e-9))
    h = int(math.ceil((z1 - z0) / cs - 1e-9))
    if w <= 0 or h <= 0:
        raise NavigationError(f"bounds_xz must have x_max > x_min and z_max > z_min. Got {(x0, z0, x1, z1)}")
    if h * w > 50_000_000:
        raise NavigationError(f"a {h} x {w} grid is too large; use a coarser cell_size_m")
    return x0, z0, h, w


def _resolve_floor(scene: Scene, rc, normals: np.ndarray, floor_y_m: float | None, agent_height_m: float) -> float:
    """``floor_y_m`` checked, or (None) the detected floor level nearest y = 0."""
    if floor_y_m is not None:
        if not math.isfinite(floor_y_m):
            raise NavigationError(f"floor_y_m must be a finite height in metres. Got {floor_y_m!r}")
        return float(floor_y_m)
    levels = _floor_levels(scene, rc, normals, agent_height_m=agent_height_m, spacing_m=FLOOR_SAMPLE_SPACING_M,
                           min_area_m2=FLOOR_MIN_AREA_M2)
    if not levels:
        raise NavigationError(
            f"scene {scene.scene_id}: no floor found (no upward-facing surface of at least {FLOOR_MIN_AREA_M2} m^2 "
            f"with {agent_height_m} m of free space above it); pass its height as `floor_y_m`"
        )
    return min(levels, key=lambda y: (abs(y), y))


def _standable_cells(rc, normals: np.ndarray, x0: float, z0: float, h: int, w: int, cs: float, *,
                     floor_y_m: float, floor_tolerance_m: float, agent_height_m: float) -> np.ndarray:
    """``(H, W)`` bool: cells where the agent stands on the floor at ``floor_y_m``, before erosion.

    Rule, per sample point ``(x, z)`` (one vertical line; Open3D's ``list_intersections`` gives
    every surface it crosses, with the triangle's outward normal from the mesh's winding); heights
    are relative to the floor, ``dy = y - floor_y_m``:
        (i) floor: some up-facing surface crosses the line within ``floor_tolerance_m`` of the floor
            (outside the house there is none: blocked);
        (ii) no surface at all crosses the agent's column ``floor_tolerance_m < dy < agent_height_m``
            (a table top at 0.75 m, a shelf, a low ceiling block it; a rug under the tolerance
            does not);
        (iii) the column is not inside a solid: its winding number, ``#up-facing - #down-facing``
            surfaces above ``floor_tolerance_m``, is 0 or less (a point inside a wall sees the
            wall's top, +1, and nothing else). Summing signs, not reading the first hit, keeps
            coincident faces (a wall's bottom on the floor's top, a wall's top on the ceiling) from
            mattering; the rays are cast against a copy of the mesh whose triangles are moved
            0.1 mm inwards, so that Open3D lists both of two coincident faces (:func:`_shrunk_soup`).
    A cell is blocked when its centre or one of its 4 near-corner samples (inset by 0.4 % of a cell
    so that walls on grid lines do not block their neighbours) fails; all samples are shifted by
    ``(sqrt 2, sqrt 3) * 0.1 %`` of a cell to keep them off the triangle edges of meshes built on
    round coordinates, where Embree may miss a hit. So every box at least a cell wide that enters
    a cell by more than ~0.5 % of it blocks that cell; obstacles thinner than about half a cell
    can fall between the samples. Rays start ``floor_tolerance_m + 1`` m below the floor.
    """
    inset = 0.004
    shift = np.array([math.sqrt(2.0), math.sqrt(3.0)]) * 1.0e-3
    offsets = np.array([[0.5, 0.5], [inset, inset], [1 - inset, inset], [inset, 1 - inset], [1 - inset, 1 - inset]])
    offsets = offsets + shift
    cols, rows = np.meshgrid(np.arange(w), np.arange(h))  # (H, W)
    sx = x0 + (cols[None] + offsets[:, 0, None, None]) * cs  # (5, H, W)
    sz = z0 + (rows[None] + offsets[:, 1, None, None]) * cs
    n = sx.size
    ray_id, y, prim = _vertical_hits(rc, sx.ravel(), sz.ravel(), floor_y_m - (floor_tolerance_m + 1.0))
    ny = normals[prim, 1]
    sign = np.where(ny > 1e-6, 1, np.where(ny < -1e-6, -1, 0))
    dy = y - floor_y_m
    tol = floor_tolerance_m
    floor_hit = (sign > 0) & (np.abs(dy) <= tol)
    crossing = (dy > tol) & (dy < agent_height_m)
    above = dy > tol
    has_floor = np.bincount(ray_id[floor_hit], minlength=n) > 0
    crossed = np.bincount(ray_id[crossing], minlength=n) > 0
    winding = np.bincount(ray_id[above], weights=sign[above], minlength=n)
    ok = has_floor & ~crossed & (winding < 0.5)
    return ok.reshape(offsets.shape[0], h, w).all(axis=0)


def build_navgrid(
    scene: Scene,
    *,
    cell_size_m: float = 0.05,
    agent_radius_m: float = 0.1,
    agent_height_m: float = 1.5,
    floor_tolerance_m: float = 0.05,
    floor_y_m: float | None = None,
    bounds_xz: tuple[float, float, float, float] | None = None,
) -> NavGrid:
    """Navigable grid of one floor of a scene by vertical ray casting (Open3D), vectorised over all cells.

    A cell is free when the agent stands on the floor at ``floor_y_m`` everywhere in it with its
    column clear and outside every solid (the rule: :func:`_standable_cells`; 5 rays per cell,
    0.4 s for a 20 m house at 5 cm on 2 cores), then eroded by the agent radius: a cell stays free
    only when the distance between its square and every blocked cell's square is at least
    ``agent_radius_m`` (:func:`erosion_footprint`), so the agent's disc centred ANYWHERE in a free
    cell overlaps no blocked cell (conservative: the free space ends between ``r`` and ``r + 2c``
    from an obstacle; a wall on a grid line leaves its first free cell centre at ``r + c/2``).

    Floors: ``floor_y_m=None`` takes the level of :func:`find_floor_levels` nearest y = 0, the
    height where scenes keep their floor (a generated house: exactly 0.0; a mesh loaded as is,
    with its floor 0.145 m above its origin: 0.145). For a multi-storey mesh, one grid per storey:
    ``[build_navgrid(scene, floor_y_m=y) for y in find_floor_levels(scene)]``.

    Args:
        scene: the mesh, y up, outward normals.
        cell_size_m: grid resolution, metres (> 0).
        agent_radius_m: agent disc radius, metres (>= 0).
        agent_height_m: agent height, metres (> floor_tolerance_m).
        floor_tolerance_m: how far from the floor level a surface still counts as floor, metres (> 0).
        floor_y_m: the floor's height (world y, metres); None: detected, see above.
        bounds_xz: ``(x_min, z_min, x_max, z_max)`` area to cover; default the scene's bounds plus
            one cell, with corners on multiples of the cell size.

    Returns:
        The :class:`NavGrid` (immutable): built once per process for the same mesh (vertices and
        triangles) and arguments, later calls return the same grid.

    Raises:
        NavigationError: non-positive sizes, a tolerance above the height, empty bounds, a
            non-finite ``floor_y_m``, or (``floor_y_m=None``) a mesh without a floor.
    """
    cs = _check_sizes(cell_size_m, agent_radius_m, agent_height_m, floor_tolerance_m)
    key = (_mesh_digest(scene), cs, float(agent_radius_m), float(agent_height_m), float(floor_tolerance_m),
           None if floor_y_m is None else float(floor_y_m), None if bounds_xz is None else tuple(map(float, bounds_xz)))
    grid = _NAVGRIDS.get(key)
    if grid is None:
        grid = _build_navgrid(scene, cs, agent_radius_m, agent_height_m, floor_tolerance_m, floor_y_m, bounds_xz)
        while len(_NAVGRIDS) >= _NAVGRID_CACHE:
            _NAVGRIDS.pop(next(iter(_NAVGRIDS)))
        _NAVGRIDS[key] = grid
    return grid


# The grids this process built, by mesh and arguments (a NavGrid is immutable, so the same one is
# returned). The studies build the grid of a house in every stage that walks it: 25 builds of a
# few houses in a smoke study, 0.1-0.2 s each.
_NAVGRID_CACHE = 64
_NAVGRIDS: dict[tuple, NavGrid] = {}


def _mesh_digest(scene: Scene) -> bytes:
    h = hashlib.blake2b(digest_size=16)
    for a in (scene.vertices, scene.triangles):
        arr = np.ascontiguousarray(a)
        h.update(f"{arr.dtype.str}{arr.shape}".encode())
        h.update(arr.tobytes())
    return h.digest()


def _build_navgrid(scene: Scene, cs: float, agent_radius_m: float, agent_height_m: float, floor_tolerance_m: float,
                   floor_y_m: float | None, bounds_xz: tuple[float, float, float, float] | None) -> NavGrid:
    x0, z0, h, w = _grid_frame(scene, cs, bounds_xz)
    normals = triangle_normals(scene)
    rc = raycasting_scene(_shrunk_soup(scene, normals))
    floor = _resolve_floor(scene, rc, normals, floor_y_m, agent_height_m)
    cell_ok = _standable_cells(rc, normals, x0, z0, h, w, cs, floor_y_m=floor, floor_tolerance_m=floor_tolerance_m,
                               agent_height_m=agent_height_m)
    blocked = ndimage.binary_dilation(~cell_ok, structure=erosion_footprint(agent_radius_m, cs), border_value=1)
    return NavGrid(~blocked, cs, x0, z0)
