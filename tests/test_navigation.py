"""Tests of the navigable grid: free-space rule, erosion, connectivity, geodesics, shortest paths.

Scenes are analytic: boxes from ``box_mesh`` (a floor slab with its top at y = 0, walls 2.5 m
high, a pillar, a table top at 0.72-0.75 m, a wall with a door gap), so every expected cell
follows from the rule in ``build_navgrid``'s docstring.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from posenoise.datasets.navigation import NavGrid, NavigationError, build_navgrid, erosion_footprint, path_length
from posenoise.datasets.scenes import Material, Scene, box_mesh, merge_meshes
from posenoise.errors import PosenoiseError

H = 2.5  # wall height, m
R = 0.1  # agent radius, m
CS = 0.05  # cell size, m


def make_scene(boxes: list[tuple[tuple, tuple]]) -> Scene:
    v, t = merge_meshes([box_mesh(lo, hi) for lo, hi in boxes])
    f = t.shape[0]
    return Scene(v, t, np.zeros(f), np.zeros(f), np.zeros(f), materials=(Material("m", (0.5, 0.5, 0.5)),))


def room_boxes(x1: float = 6.0, z1: float = 4.0, wall: float = 0.1) -> list:
    """Floor slab [0, x1] x [0, z1] (top at y = 0) and four walls standing on it, inner faces at
    ``wall`` from the floor's edges."""
    return [
        ((0, -0.1, 0), (x1, 0, z1)),
        ((0, 0, 0), (wall, H, z1)), ((x1 - wall, 0, 0), (x1, H, z1)),
        ((0, 0, 0), (x1, H, wall)), ((0, 0, z1 - wall), (x1, H, z1)),
    ]


PILLAR = ((2.0, 0, 1.0), (2.3, H, 1.3))
TABLE_TOP = ((4.0, 0.72, 2.5), (5.0, 0.75, 3.3))
TABLE_LEGS = [((x, 0, z), (x + 0.05, 0.72, z + 0.05)) for x in (4.0, 4.95) for z in (2.5, 3.25)]
CEILING = ((0, H, 0), (6.0, H + 0.1, 4.0))  # touches the walls' tops: coincident faces
FURNISHED = room_boxes() + [PILLAR, TABLE_TOP, *TABLE_LEGS, CEILING]


def door_boxes(lintel_y: float = 2.0) -> list:
    """Two rooms split by a wall at x in [3.0, 3.1] with a door gap z in [1.5, 2.5] under a lintel."""
    return room_boxes() + [
        ((3.0, 0, 0), (3.1, H, 1.5)), ((3.0, 0, 2.5), (3.1, H, 4.0)), ((3.0, lintel_y, 1.5), (3.1, H, 2.5)),
    ]


@pytest.fixture(scope="module")
def furnished() -> NavGrid:
    return build_navgrid(make_scene(FURNISHED), cell_size_m=CS, agent_radius_m=R)


@pytest.fixture(scope="module")
def door_grid() -> NavGrid:
    return build_navgrid(make_scene(door_boxes()), cell_size_m=CS, agent_radius_m=R)


@pytest.fixture(scope="module")
def empty_room() -> NavGrid:
    return build_navgrid(make_scene(room_boxes()), cell_size_m=CS, agent_radius_m=R)


def nav(grid: NavGrid, x: float, z: float) -> bool:
    return bool(grid.is_navigable(np.array([x, z])))


# ---- the free-space rule ------------------------------------------------------------------


def test_room_centre_free_walls_and_outside_blocked(furnished: NavGrid) -> None:
    assert nav(furnished, 3.0, 2.0)
    assert nav(furnished, 1.0, 3.0)
    assert not nav(furnished, 0.05, 2.0)  # inside the wall (coincident faces with floor and ceiling)
    assert not nav(furnished, 3.0, 3.95)
    assert not nav(furnished, -0.02, 2.0)  # the padding cell outside the floor
    assert not nav(furnished, -5.0, 2.0)  # outside the grid
    assert not nav(furnished, 2.15, 1.15)  # inside the pillar


def test_cells_without_floor_are_blocked() -> None:
    # Floor only on [0, 3] x [0, 3]; a far pillar widens the grid over floorless ground.
    grid = build_navgrid(make_scene([((0, -0.1, 0), (3, 0, 3)), ((5, 0, 5), (5.2, H, 5.2))]))
    assert nav(grid, 1.5, 1.5)
    assert not nav(grid, 4.0, 1.0)
    assert not nav(grid, 1.5, 4.0)
    # The floor's edge is an obstacle too: no free cell within the radius of it.
    assert not nav(grid, 2.95, 1.5) and nav(grid, 2.8, 1.5)


@pytest.mark.parametrize("d, free", [(0.01, False), (0.05, False), (0.09, False), (0.16, True), (0.3, True)])
def test_erosion_near_aligned_wall(furnished: NavGrid, d: float, free: bool) -> None:
    # Inner wall faces at x = 0.1 and z = 0.1 (on grid lines): first free cell is [0.2, 0.25].
    assert nav(furnished, 0.1 + d, 2.0) is free
    assert nav(furnished, 3.0, 0.1 + d) is free
    assert nav(furnished, 5.9 - d, 2.0) is free  # the opposite wall: symmetric


@pytest.mark.parametrize("d, free", [(0.02, False), (0.099, False), (0.2, True)])
def test_erosion_near_unaligned_wall(d: float, free: bool) -> None:
    # Wall face at x = 0.113, inside a cell: blocked within the radius, free beyond r + 2 cells.
    grid = build_navgrid(make_scene(room_boxes(wall=0.113)), cell_size_m=CS, agent_radius_m=R)
    assert nav(grid, 0.113 + d, 2.0) is free


def _rect_gap(cell_lo: np.ndarray, cell_hi: np.ndarray, lo: tuple, hi: tuple) -> np.ndarray:
    """Distance between axis-aligned squares ``(N, 2)`` and one rectangle in (x, z)."""
    gx = np.maximum(0.0, np.maximum(lo[0] - cell_hi[:, 0], cell_lo[:, 0] - hi[0]))
    gz = np.maximum(0.0, np.maximum(lo[2] - cell_hi[:, 1], cell_lo[:, 1] - hi[2]))
    return np.hypot(gx, gz)


def test_every_point_of_a_free_cell_keeps_the_radius(furnished: NavGrid) -> None:
    # Conservative erosion: the whole square of a free cell is >= R from every obstacle below the
    # agent's height (walls, pillar, table top and legs), up to the 0.4 % sampling inset.
    cells = np.argwhere(furnished.free)
    centre = furnished.cell_to_world(cells)
    lo, hi = centre - CS / 2, centre + CS / 2
    obstacles = [b for b in FURNISHED if b[0][1] < 1.5 and b[1][1] > 0.05]
    gap = np.min([_rect_gap(lo, hi, a, b) for a, b in obstacles], axis=0)
    assert gap.min() >= R - 0.005 * CS
    # ... and not absurdly conservative: free space reaches within R + 2 cells of the pillar.
    assert gap.min() <= R + 2 * CS


def test_under_table_blocked_beside_free(furnished: NavGrid) -> None:
    assert not nav(furnished, 4.5, 2.9)  # under the top, between the legs
    assert not nav(furnished, 4.5, 3.35)  # within the radius of the top's edge
    assert nav(furnished, 4.5, 3.55)
    assert nav(furnished, 3.75, 2.9)


def test_rug_under_floor_tolerance_is_floor() -> None:
    grid = build_navgrid(make_scene(room_boxes() + [((2.0, 0.0, 1.0), (3.0, 0.01, 2.0))]))
    assert nav(grid, 2.5, 1.5)
    grid = build_navgrid(make_scene(room_boxes() + [((2.0, 0.0, 1.0), (3.0, 0.2, 2.0))]))  # an ottoman
    assert not nav(grid, 2.5, 1.5)


def test_door_connects_rooms(door_grid: NavGrid) -> None:
    assert nav(door_grid, 3.05, 2.0)  # in the doorway, under the 2.0 m lintel
    assert not nav(door_grid, 3.05, 1.0)  # in the wall
    assert not nav(door_grid, 3.05, 1.58)  # within the radius of the jamb
    assert nav(door_grid, 3.05, 1.62)  # the cell [1.6, 1.65] keeps 0.1 m from the jamb
    assert door_grid.reachable(np.array([1.0, 1.0]), np.array([5.0, 3.0]))
    assert door_grid.component_labels.max() == 1


def test_coincident_faces_do_not_close_doors() -> None:
    # Lintels and walls flush with a ceiling slab (top = bottom = 2.5 m) and walls standing on the
    # floor: Open3D lists only one of two hits at the same distance unless the mesh is shrunk.
    boxes = room_boxes() + [((0, H, 0), (6, H + 0.1, 4))]
    for k, z0 in enumerate(np.arange(0.4, 2.8, 0.3)):
        x = 0.6 + 0.6 * k
        boxes += [((x, 0, 0.1), (x + 0.1, H, z0)), ((x, 2.0, z0), (x + 0.1, H, z0 + 0.9)),
                  ((x, 0, z0 + 0.9), (x + 0.1, H, 3.9))]
    grid = build_navgrid(make_scene(boxes))
    assert grid.component_labels.max() == 1
    for k, z0 in enumerate(np.arange(0.4, 2.8, 0.3)):
        x = 0.6 + 0.6 * k
        z = np.linspace(z0 + 0.2, z0 + 0.7, 11)
        strip = np.stack(np.broadcast_arrays(np.linspace(x - 0.1, x + 0.2, 7)[:, None], z[None, :]), -1)
        assert grid.is_navigable(strip).all()  # the whole doorway, 0.1 m clear of the jambs
        assert not grid.is_navigable(np.array([x + 0.05, z0 - 0.3]))  # inside the wall


def test_low_lintel_closes_the_door() -> None:
    grid = build_navgrid(make_scene(door_boxes(lintel_y=1.2)))
    a, b = np.array([1.0, 1.0]), np.array([5.0, 3.0])
    assert not nav(grid, 3.05, 2.0)
    assert not grid.reachable(a, b)
    assert math.isinf(grid.geodesic_distance(a, b))
    assert grid.shortest_path(a, b).shape == (0, 2)
    assert grid.component_labels.max() == 2
    big = grid.largest_component()
    assert big.component_labels.max() == 1 and big.num_free < grid.num_free


def test_erosion_footprint() -> None:
    fp = erosion_footprint(0.1, 0.05)
    # offsets with square-to-square distance < 0.1: |d| <= 2 on an axis, not (2, 2) (0.0707 < 0.1 is in).
    assert fp.shape == (7, 7)
    assert fp[3, 3] and fp[3, 5] and fp[5, 5] and not fp[3, 6] and not fp[6, 6]
    assert erosion_footprint(0.0, 0.05).sum() == 1


# ---- grid queries -------------------------------------------------------------------------


def test_cell_world_round_trip(furnished: NavGrid) -> None:
    rc = np.array([[0, 0], [3, 7], [50, 20]])
    xz = furnished.cell_to_world(rc)
    np.testing.assert_array_equal(furnished.world_to_cell(xz), rc)
    np.testing.assert_allclose(xz[0], [furnished.x_min + CS / 2, furnished.z_min + CS / 2])
    # rows index z, columns index x
    r, c = furnished.world_to_cell(np.array([1.0, 3.0]))
    assert furnished.free[r, c] and furnished.cell_to_world(np.array([r, c]))[1] == pytest.approx(3.0, abs=CS)
    assert furnished.is_navigable(np.zeros((4, 5, 2))).shape == (4, 5)


def test_sample_navigable(furnished: NavGrid) -> None:
    pts = furnished.sample_navigable(np.random.default_rng(0), 500)
    assert pts.shape == (500, 2) and furnished.is_navigable(pts).all()
    np.testing.assert_array_equal(pts, furnished.sample_navigable(np.random.default_rng(0), 500))
    assert not np.allclose(pts, furnished.cell_to_world(furnished.world_to_cell(pts)))  # jittered


def test_sample_largest_component_only() -> None:
    # Two rooms without a door: the 4 m one and the 2 m one.
    boxes = room_boxes(6.0, 4.0) + [((4.0, 0, 0), (4.1, H, 4.0))]
    grid = build_navgrid(make_scene(boxes)).largest_component()
    pts = grid.sample_navigable(np.random.default_rng(1), 300)
    assert np.all(pts[:, 0] < 4.0)


def test_segment_free_fraction_exact(furnished: NavGrid) -> None:
    a, b = np.array([3.0, 2.0]), np.array([-1.0, 2.0])  # towards the x = 0.1 wall
    t = furnished.segment_free_fraction(a, b)
    stop = a + t * (b - a)
    assert stop[0] == pytest.approx(0.2, abs=1e-9)  # the first blocked cell starts at x = 0.2
    assert furnished.segment_free_fraction(b, a) == 0.0
    assert furnished.segment_free_fraction(a, a + 0.5) == 1.0
    # A segment that clips the corner of a blocked cell by less than a cell/4 is caught exactly.
    # Reference: sampling every 0.1 mm (a segment entering a blocked cell by less is unlikely).
    rng = np.random.default_rng(3)
    s = np.linspace(0.0, 1.0, 80001)[:, None]
    agree = 0
    for _ in range(200):
        p, q = furnished.sample_navigable(rng, 2)
        agree += bool(furnished.is_navigable(p + s * (q - p)).all()) == bool(furnished.line_of_sight(p, q))
    assert agree == 200
    # the corner clip: from just left of a blocked cell's corner to just below it
    r, c = np.argwhere(~furnished.free & np.roll(furnished.free, 1, axis=1) & np.roll(furnished.free, 1, axis=0))[0]
    corner = np.array([furnished.x_min + c * CS, furnished.z_min + r * CS])  # the cell's (x_min, z_min)
    for e in (0.003, 0.0005):  # the line x + z = cx + cz + 2e cuts a chord of 2.8 e into the cell
        p, q = corner + [-0.02, 0.02 + 2 * e], corner + [0.02 + 2 * e, -0.02]
        assert furnished.is_navigable(np.stack([p, q])).all()
        assert not furnished.line_of_sight(p, q)
        assert furnished.segment_free_fraction(p, q) == pytest.approx(0.5 - e / (0.04 + 2 * e), abs=1e-9)


def test_blocked_segments_stop_at_the_first_blocked_cell_and_their_last_free_piece_is_navigable(furnished: NavGrid) -> None:
    """Against sampling every 0.1 mm: the points before ``t_free`` are navigable, the cell just past it
    is not, and the midpoint ``t_prev`` of the last free piece is navigable (-1 only when ``a`` is blocked)."""
    rng = np.random.default_rng(4)
    a = furnished.sample_navigable(rng, 300)
    b = a + rng.normal(0.0, 1.5, (300, 2))
    t_free, t_prev = furnished._free_fractions(a, b)
    blocked = t_free < 1.0
    assert 50 < blocked.sum() < 300
    for i in np.flatnonzero(blocked):
        length = np.hypot(*(b[i] - a[i]))
        s = np.arange(0.0, t_free[i] * length, 1e-4)[:, None] / length
        assert furnished.is_navigable(a[i] + s * (b[i] - a[i])).all()
        assert not furnished.is_navigable(a[i] + min(t_free[i] + 1e-6 / length, 1.0) * (b[i] - a[i]))
        assert 0.0 <= t_prev[i] < t_free[i] and furnished.is_navigable(a[i] + t_prev[i] * (b[i] - a[i]))
    start = b[~furnished.is_navigable(b)][:5]
    assert len(start) == 5
    t_free, t_prev = furnished._free_fractions(start, a[:5])
    np.testing.assert_array_equal(t_free, 0.0)
    np.testing.assert_array_equal(t_prev, -1.0)


# ---- geodesics and paths ------------------------------------------------------------------


def test_geodesic_open_room_is_euclidean(empty_room: NavGrid) -> None:
    rng = np.random.default_rng(4)
    for _ in range(10):
        a, b = empty_room.sample_navigable(rng, 2)
        assert empty_room.geodesic_distance(a, b) == pytest.approx(float(np.hypot(*(b - a))), abs=1e-9)
    a = np.array([1.0, 1.0])
    assert empty_room.geodesic_distance(a, a) == 0.0
    np.testing.assert_array_equal(empty_room.shortest_path(a, a), a[None])


def test_geodesic_around_a_wall() -> None:
    # Wall x in [2.95, 3.05] from z = 0 to z = 3.0: going from (1.5, 1) to (4.5, 1) wraps its end.
    grid = build_navgrid(make_scene(room_boxes() + [((2.95, 0, 0), (3.05, H, 3.0))]), cell_size_m=CS, agent_radius_m=R)
    a, b = np.array([1.5, 1.0]), np.array([4.5, 1.0])
    geo = grid.geodesic_distance(a, b)
    # Lower bound: the path crosses z >= 3.0 + R over the wall's width. Upper bound: around the
    # wall's end inflated by R + 2 cells (square corners), the most the conservative grid removes.
    lower = 2 * math.hypot(1.45, 2.0 + R) + 0.1
    e = R + 2 * CS
    upper = 2 * math.hypot(1.45 - e, 2.0 + e) + 0.1 + 2 * e
    assert lower <= geo <= upper
    assert geo > 3.0 + 2.0
    path = grid.shortest_path(a, b)
    assert path_length(path) == pytest.approx(geo)
    assert path[:, 1].max() > 3.0 + R


def test_shortest_path_through_door(door_grid: NavGrid) -> None:
    a, b = np.array([0.8, 0.6]), np.array([5.2, 3.4])
    path = door_grid.shortest_path(a, b)
    np.testing.assert_array_equal(path[0], a)
    np.testing.assert_array_equal(path[-1], b)
    assert door_grid.is_navigable(path).all()
    assert door_grid.line_of_sight(path[:-1], path[1:]).all()
    # it crosses the wall's mid-plane x = 3.05 inside the doorway, at least R from the jambs
    (k,) = [i for i, (p, q) in enumerate(zip(path[:-1], path[1:])) if (p[0] - 3.05) * (q[0] - 3.05) <= 0]
    p, q = path[k], path[k + 1]
    z_cross = p[1] + (3.05 - p[0]) / (q[0] - p[0]) * (q[1] - p[1])
    assert 1.5 + R <= z_cross <= 2.5 - R
    geo = door_grid.geodesic_distance(a, b)
    assert geo >= float(np.hypot(*(b - a))) and geo == pytest.approx(path_length(path))


def test_distance_field(door_grid: NavGrid) -> None:
    goal = np.array([5.0, 3.0])
    field = door_grid.distance_field(goal)
    assert field.shape == door_grid.shape
    assert np.isinf(field[~door_grid.free]).all()
    assert np.isfinite(field[door_grid.free]).all()
    a = np.array([1.0, 1.0])
    r, c = door_grid.world_to_cell(a)
    # octile distance of cell centres: an upper bound of the any-angle geodesic, by < 8.3 %
    centre_a = door_grid.cell_to_world(np.array([r, c]))
    centre_goal = door_grid.cell_to_world(door_grid.world_to_cell(goal))
    geo = door_grid.geodesic_distance(centre_a, centre_goal)
    assert geo - 1e-9 <= field[r, c] <= 1.083 * geo


# ---- errors and speed ---------------------------------------------------------------------


@pytest.mark.parametrize("cs", [0.0, -0.05, float("nan")])
def test_bad_cell_size(cs: float) -> None:
    with pytest.raises(NavigationError, match="cell_size_m"):
        NavGrid(np.ones((3, 3), bool), cs, 0.0, 0.0)
    with pytest.raises(PosenoiseError):
        build_navgrid(make_scene(room_boxes()), cell_size_m=cs)


def test_bad_grids_and_points(furnished: NavGrid) -> None:
    with pytest.raises(NavigationError, match="non-empty"):
        NavGrid(np.zeros((0, 5), bool), 0.05, 0.0, 0.0)
    with pytest.raises(NavigationError):
        NavGrid(np.ones(5, bool), 0.05, 0.0, 0.0)
    with pytest.raises(NavigationError, match="no free cell"):
        NavGrid(np.zeros((3, 3), bool), 0.05, 0.0, 0.0).sample_navigable(np.random.default_rng(0), 1)
    with pytest.raises(NavigationError, match="a_xz"):
        furnished.geodesic_distance(np.zeros(3), np.zeros(2))
    with pytest.raises(NavigationError):
        furnished.is_navigable(np.zeros((4, 3)))
    with pytest.raises(NavigationError, match="agent_height_m"):
        build_navgrid(make_scene(room_boxes()), agent_height_m=0.01)
    assert issubclass(NavigationError, PosenoiseError)


def test_large_house_grid_is_connected() -> None:
    # 20 m x 20 m, 5 x 5 rooms with doors and 150 boxes: 406 x 406 cells (about 0.4 s on 2 cores).
    boxes = [((0, -0.1, 0), (20, 0, 20)), ((0, H, 0), (20, H + 0.1, 20))]
    for i in range(0, 21, 4):
        for j in range(0, 20, 4):
            if i in (0, 20):
                boxes += [((i - 0.05, 0, j), (i + 0.05, H, j + 4)), ((j, 0, i - 0.05), (j + 4, H, i + 0.05))]
            else:
                boxes += [((i - 0.05, 0, j), (i + 0.05, H, j + 1.5)), ((i - 0.05, 0, j + 2.5), (i + 0.05, H, j + 4)),
                          ((j, 0, i - 0.05), (j + 1.5, H, i + 0.05)), ((j + 2.5, 0, i - 0.05), (j + 4, H, i + 0.05))]
    rng = np.random.default_rng(0)
    for _ in range(150):
        x, z = rng.uniform(0.5, 19, 2)
        boxes.append(((x, 0, z), (x + rng.uniform(0.2, 0.8), rng.uniform(0.3, 2), z + rng.uniform(0.2, 0.8))))
    scene = make_scene(boxes)
    grid = build_navgrid(scene)
    assert grid.shape[0] * grid.shape[1] > 160_000
    assert grid.largest_component().num_free > 0.95 * grid.num_free  # the doors connect every room


def test_a_grid_is_built_once_per_mesh_and_arguments() -> None:
    scene = make_scene(room_boxes(4.0, 3.0))
    grid = build_navgrid(scene)
    assert build_navgrid(make_scene(room_boxes(4.0, 3.0))) is grid  # the same mesh, a new Scene object
    other = build_navgrid(scene, agent_radius_m=0.3)
    assert other is not grid and other.num_free < grid.num_free
    assert build_navgrid(make_scene(room_boxes(4.0, 3.5))).shape != grid.shape
    with pytest.raises(NavigationError):
        build_navgrid(scene, floor_y_m=float("nan"))
