"""A user's own mesh, all the way through: floor levels, storeys, ``scenes import``, ``tours make``,
``sim preview``, and the user errors.

The meshes are built here from axis-aligned boxes (``boxes_mesh``, outward normals) and written as
PLY files with a per-face ``category`` label; a room has 0.1 m walls whose faces lie on multiples of
the 5 cm navigation cell, so the free floor area follows from the rule of ``build_navgrid``: a free
cell keeps the agent radius r = 0.1 m from every obstacle, so a W x D room leaves (W - 2r) x (D - 2r),
and a box of w x d standing in a corner of the room takes w x d more (its r-margin lies in the
walls' margin but for a rounded corner of less than one cell).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from plyfile import PlyData, PlyElement

from posenoise.cli import main
from posenoise.datasets.houses import generate_house
from posenoise.datasets.mesh_import import MeshImportError, import_mesh, split_storeys
from posenoise.datasets.navigation import build_navgrid, find_floor_levels
from posenoise.datasets.scenes import Material, Scene, boxes_mesh, category_id, load_mesh, load_scene
from posenoise.datasets.tours import generate_tour, region_viewpoints

CS, R = 0.05, 0.1  # tours make's navigation cell and agent radius
TABLE, CHAIR, BED = category_id("table"), category_id("chair"), category_id("bed")
FLOOR_Z = 0.145  # the floor top above the origin of habitat-sim's z-up test room


def room(y0: float, *, height: float = 2.5, ceiling: bool = True, objects=()) -> list:
    """A 4.2 x 3.2 m room (inside 4.0 x 3.0 m: x, z in [0.1, 4.1] x [0.1, 3.1]) on a 0.2 m slab whose
    top is at ``y0``; ``objects`` are ``(lo, hi, category)`` with heights above the floor."""
    boxes = [((0, y0 - 0.2, 0), (4.2, y0, 3.2), 0),
             ((0, y0, 0), (0.1, y0 + height, 3.2), 0), ((4.1, y0, 0), (4.2, y0 + height, 3.2), 0),
             ((0.1, y0, 0), (4.1, y0 + height, 0.1), 0), ((0.1, y0, 3.1), (4.1, y0 + height, 3.2), 0)]
    if ceiling:
        boxes.append(((0, y0 + height, 0), (4.2, y0 + height + 0.2, 3.2), 0))
    return boxes + [((lo[0], y0 + lo[1], lo[2]), (hi[0], y0 + hi[1], hi[2]), c) for lo, hi, c in objects]


def write_ply(path, boxes: list, *, z_up: bool = False):
    """The boxes as a binary PLY with a face ``category``; ``z_up`` writes Habitat's (x, y, z) as (x, -z, y)."""
    v, t = boxes_mesh(np.array([b[0] for b in boxes], float), np.array([b[1] for b in boxes], float))
    if z_up:
        v = np.stack([v[:, 0], -v[:, 2], v[:, 1]], axis=1)
    vertex = np.empty(len(v), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    vertex["x"], vertex["y"], vertex["z"] = v.T
    face = np.empty(len(t), dtype=[("vertex_indices", "<i4", (3,)), ("category", "u1")])
    face["vertex_indices"], face["category"] = t, np.repeat([b[2] for b in boxes], 12)
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")]).write(str(path))
    return path


# A table of 1.0 x 0.6 m in the room's corner; a chair of 0.5 x 0.5 m mid-room; a 2.0 x 1.5 m bed in a corner.
Z_UP_ROOM = room(FLOOR_Z, objects=[((0.1, 0, 0.1), (1.1, 0.75, 0.7), TABLE)])
TWO_STOREYS = (room(0.0, height=2.8, objects=[((2.0, 0, 1.0), (2.5, 0.9, 1.5), CHAIR)])  # slab 2.8-3.0 between
               + room(3.0, height=2.8, objects=[((0.1, 0, 0.1), (2.1, 0.5, 1.6), BED)]))  # roof slab 5.8-6.0
ROOM_FREE_M2 = (4.0 - 2 * R) * (3.0 - 2 * R)


@pytest.fixture(scope="module")
def meshes(tmp_path_factory):
    d = tmp_path_factory.mktemp("meshes")
    return {"room": write_ply(d / "room.ply", Z_UP_ROOM, z_up=True), "two": write_ply(d / "two.ply", TWO_STOREYS)}


def free_area(grid) -> float:
    return grid.num_free * grid.cell_size_m ** 2


def test_floor_above_the_origin_is_found(meshes):
    scene = load_mesh(meshes["room"], up_axis="+z")
    assert find_floor_levels(scene) == (FLOOR_Z,)  # the vertex height itself, not a bin centre
    grid = build_navgrid(scene, cell_size_m=CS, agent_radius_m=R)  # floor_y_m=None: the detected level
    assert free_area(grid) == pytest.approx(ROOM_FREE_M2 - 1.0 * 0.6, abs=0.005)
    # The old rule (floor at y = 0 +- 5 cm) finds nothing on this mesh.
    assert build_navgrid(scene, cell_size_m=CS, agent_radius_m=R, floor_y_m=0.0).num_free == 0


def test_two_storeys_are_found_and_the_roof_is_not(meshes):
    scene = load_mesh(meshes["two"])
    assert find_floor_levels(scene) == (0.0, 3.0)  # the roof slab's top at 6.0 has no ceiling above it
    ground, upper = (build_navgrid(scene, cell_size_m=CS, agent_radius_m=R, floor_y_m=y) for y in (0.0, 3.0))
    # The chair mid-room blocks its footprint grown by r on every side: (0.5 + 2r)^2, less the
    # four rounded corners (each (1 - pi/4) r^2, measured on whole cells).
    assert free_area(ground) == pytest.approx(ROOM_FREE_M2 - 0.7 ** 2, abs=4 * (1 - np.pi / 4) * R**2 + 0.005)
    assert free_area(upper) == pytest.approx(ROOM_FREE_M2 - 2.0 * 1.5, abs=0.005)


def test_open_topped_room_has_its_floor():
    v, t = boxes_mesh(*(np.array([b[k] for b in room(FLOOR_Z, ceiling=False)], float) for k in (0, 1)))
    zeros = np.zeros(len(t), np.int32)
    scene = Scene(v, t, zeros, zeros, zeros, (Material("m", (0.5, 0.5, 0.5)),))
    assert find_floor_levels(scene) == (FLOOR_Z,)  # no ceiling anywhere: the surfaces open to the sky count


@pytest.mark.parametrize("seed", [0, 7])
def test_generated_house_floor_is_exactly_zero(seed):
    house = generate_house(seed)
    levels = find_floor_levels(house)
    assert levels == (0.0,) and str(levels[0]) == "0.0"
    auto = build_navgrid(house, cell_size_m=CS, agent_radius_m=R)
    fixed = build_navgrid(house, cell_size_m=CS, agent_radius_m=R, floor_y_m=0.0)
    assert auto.free.tobytes() == fixed.free.tobytes() and (auto.x_min, auto.z_min) == (fixed.x_min, fixed.z_min)


def test_split_storeys_moves_each_floor_to_zero(meshes):
    ground, upper = import_mesh(meshes["two"])
    assert (ground.scene_id, upper.scene_id) == ("two_storey0", "two_storey1")
    assert (ground.metadata["floor_y_m"], upper.metadata["floor_y_m"]) == (0.0, 3.0)
    assert np.array_equal(upper.vertices[:, 1], ground.vertices[:, 1] - 3.0)
    # Each storey keeps only its own object (renumbered 1); the other's faces become structure.
    assert [(i.id, i.category) for i in ground.instances] == [(1, CHAIR)]
    assert [(i.id, i.category) for i in upper.instances] == [(1, BED)]
    assert set(np.unique(upper.category)) == {0, BED} and upper.instance.max() == 1
    assert min(find_floor_levels(upper), key=abs) == 0.0
    with pytest.raises(MeshImportError, match="floor levels"):
        split_storeys(ground, [])


def test_region_viewpoints_cover_a_roomless_scene(meshes):
    scene = import_mesh(meshes["two"])[0]
    grid = build_navgrid(scene, cell_size_m=CS, agent_radius_m=R)
    points = np.array(list(region_viewpoints(grid, spacing_m=1.5).values()))
    assert len(points) >= 2 and grid.is_navigable(points).all()
    cells = grid.cell_to_world(np.argwhere(grid.largest_component().free))
    assert np.linalg.norm(cells[:, None] - points[None], axis=-1).min(axis=1).max() < 1.5
    assert np.linalg.norm(points[:, None] - points[None], axis=-1)[np.triu_indices(len(points), 1)].min() >= 1.5
    tour = generate_tour(scene, grid, seed=0)
    assert tour.metadata["rooms_visited"] and grid.is_navigable(tour.poses[:, :2]).all()


def test_scenes_import_tours_make_sim_preview(meshes, tmp_path, capsys):
    scenes, tours, png = tmp_path / "scenes", tmp_path / "tours", tmp_path / "preview.png"
    assert main(["scenes", "import", str(meshes["room"]), "--up", "+z", "--out", str(scenes)]) == 0
    assert "room: storey 1/1, floor at y = 0.145 m in the file" in capsys.readouterr().out
    (row,) = json.loads((scenes / "results.json").read_text())["rows"]
    assert row["scene_id"] == "room" and row["free_area_m2"] == pytest.approx(ROOM_FREE_M2 - 0.6, abs=0.005)
    scene = load_scene(scenes / "room.json")
    assert scene.bounds[0][1] == pytest.approx(-0.2) and scene.metadata["floor_y_m"] == FLOOR_Z
    assert main(["tours", "make", "--scenes", str(scenes), "--short-count", "2", "--out", str(tours)]) == 0
    (trow,) = json.loads((tours / "results.json").read_text())["rows"]
    assert trow["steps"] >= 40 and trow["rooms_visited"] == trow["rooms"] >= 1 and trow["short_tours"] == 2
    assert main(["sim", "preview", str(scenes / "room.json"), "--tour", str(tours / "room_tour.json"),
                 "--size", "32", "--out", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_scenes_import_two_storeys(meshes, tmp_path, capsys):
    scenes = tmp_path / "scenes"
    assert main(["scenes", "import", str(meshes["two"]), "--category-map", "mpcat40", "--out", str(scenes)]) == 0
    rows = json.loads((scenes / "results.json").read_text())["rows"]
    assert [(r["scene_id"], r["floor_y_m"]) for r in rows] == [("two_storey0", 0.0), ("two_storey1", 3.0)]
    # The file's EMQA labels read as mpcat40 indices: 12 (EMQA's chair) is mpcat40's curtain -> void,
    # 3 (EMQA's bed) is mpcat40's chair -> chair.
    assert [r["instances"] for r in rows] == [0, 1]
    assert main(["sim", "preview", str(scenes / "two_storey1.json"), "--size", "32",
                 "--out", str(tmp_path / "p.png")]) == 0


def test_names_category_map_on_a_glb(tmp_path):
    import trimesh

    parts = {"floor": ((0, -0.2, 0), (4.2, 0, 3.2)), "chair_01": ((1, 0, 1), (1.5, 0.9, 1.5)),
             "DiningTable": ((2, 0, 1), (3, 0.75, 2)), "bedroom_wall": ((0, 0, 0), (0.1, 2.5, 3.2))}
    glb = trimesh.Scene()
    for name, (lo, hi) in parts.items():
        v, t = boxes_mesh(np.array([lo], float), np.array([hi], float))
        glb.add_geometry(trimesh.Trimesh(v, t, process=False), node_name=name, geom_name=name)
    path = tmp_path / "named.glb"
    path.write_bytes(glb.export(file_type="glb"))
    (scene,) = import_mesh(path, category_map="names")
    assert sorted(i.category for i in scene.instances) == sorted([CHAIR, TABLE])


def test_no_flag_in_library_messages(tmp_path):
    with pytest.raises(MeshImportError) as e:
        import_mesh(tmp_path / "none.ply", category_map="coco")
    assert "--" not in str(e.value) and e.value.param == "category_map"


@pytest.mark.parametrize(
    "case, extra, message",
    [
        ("missing", [], "missing.ply: mesh file not found"),
        ("room", ["--category-map", "coco"], "--category-map 'coco' is not a category map"),
        ("room", ["--up", "z"], "--up 'z' is not an up axis"),
        ("room", ["--category-map", "names"], "PLY faces carry numeric labels, not names"),
        ("wall", [], "no floor found"),
    ],
)
def test_scenes_import_user_errors(meshes, tmp_path, capsys, case, extra, message):
    # A lone vertical quad: no upward-facing surface at all.
    wall = tmp_path / "wall.ply"
    vertex = np.array([(0, 0, 0), (1, 0, 0), (1, 1, 0), (0, 1, 0)], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    face = np.array([([0, 1, 2],), ([0, 2, 3],)], dtype=[("vertex_indices", "i4", (3,))])
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")]).write(str(wall))
    path = {"missing": tmp_path / "missing.ply", "room": meshes["room"], "wall": wall}[case]
    out = tmp_path / "out"
    assert main(["scenes", "import", str(path), *extra, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("posenoise: error: ") and err.count("\n") == 1 and message in err
    assert not out.exists()
