"""Scene primitives, scene files (save/load, errors) and real-mesh loading (PLY, OBJ, GLB)."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest
import trimesh
from plyfile import PlyData, PlyElement

from posenoise.datasets import scenes
from posenoise.datasets.houses import generate_house
from posenoise.datasets.scenes import (
    MPCAT40_TO_EMQA,
    Instance,
    Material,
    Room,
    Scene,
    SceneError,
    box_mesh,
    boxes_mesh,
    category_id,
    load_mesh,
    load_scene,
    merge_meshes,
    save_scene,
)


def same_scene(a: Scene, b: Scene) -> bool:
    for n in ("vertices", "triangles", "category", "instance", "material"):
        x, y = getattr(a, n), getattr(b, n)
        if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
            return False
    return (a.materials == b.materials and a.rooms == b.rooms and a.instances == b.instances
            and a.scene_id == b.scene_id and a.metadata == b.metadata)


def tiny_scene(scene_id: str = "tiny") -> Scene:
    v, t = merge_meshes([box_mesh((0, -0.1, 0), (2, 0, 2)), box_mesh((0.5, 0, 0.5), (1.0, 0.45, 1.0))])
    n = t.shape[0]
    return Scene(
        vertices=v, triangles=t,
        category=np.r_[np.zeros(12), np.full(12, category_id("chair"))],
        instance=np.r_[np.zeros(12), np.ones(12)],
        material=np.r_[np.zeros(12), np.ones(12)].astype(int)[:n],
        materials=(Material("floor", (0.5, 0.4, 0.3), "grain", 0.1, (0.3, 0.2, 0.1)),
                   Material("chair", (1.0, 0.0, 0.0))),
        rooms=(Room(0, "office", 0.0, 0.0, 2.0, 2.0),),
        instances=(Instance(1, category_id("chair"), 0),),
        scene_id=scene_id,
        metadata={"note": "hand-made", "values": [1, 2.5, None, True], "nested": {"a": [0.1]}},
    )


@pytest.fixture(scope="module")
def house() -> Scene:
    return generate_house(4, num_rooms=6)


# ---------------------------------------------------------------------------------------------
# Primitives
# ---------------------------------------------------------------------------------------------


def test_boxes_mesh_matches_box_mesh_and_points_outwards():
    rng = np.random.default_rng(0)
    lo = rng.uniform(-1, 1, size=(5, 3))
    hi = lo + rng.uniform(0.1, 1, size=(5, 3))
    v, t = boxes_mesh(lo, hi)
    assert v.shape == (40, 3) and t.shape == (60, 3) and t.dtype == np.int32
    ref_v, ref_t = merge_meshes([box_mesh(a, b) for a, b in zip(lo, hi)])
    np.testing.assert_array_equal(v, ref_v)
    np.testing.assert_array_equal(t, ref_t)
    tri = v[t]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    centres = np.repeat(0.5 * (lo + hi), 12, axis=0)
    assert np.all(np.einsum("ij,ij->i", normals, tri.mean(axis=1) - centres) > 0)
    with pytest.raises(SceneError, match="Box 1"):
        boxes_mesh(np.zeros((2, 3)), np.array([[1, 1, 1], [1, 0, 1]]))


# ---------------------------------------------------------------------------------------------
# Scene files
# ---------------------------------------------------------------------------------------------


def test_round_trip_is_exact(tmp_path, house):
    for scene in (house, tiny_scene()):
        path = save_scene(scene, tmp_path)
        assert path == tmp_path / f"{scene.scene_id}.json"
        assert (tmp_path / f"{scene.scene_id}.ply").is_file()
        assert same_scene(load_scene(path), scene)
        assert same_scene(load_scene(path.with_suffix(".ply")), scene)  # either file of the pair


def test_saving_twice_gives_identical_bytes(tmp_path, house):
    a = save_scene(house, tmp_path / "a")
    b = save_scene(house, tmp_path / "b")
    save_scene(house, tmp_path / "a")  # overwrite in place
    assert a.read_bytes() == b.read_bytes()
    assert a.with_suffix(".ply").read_bytes() == b.with_suffix(".ply").read_bytes()
    assert not [p for p in (tmp_path / "a").iterdir() if p.name.endswith(".tmp")]  # atomic writes leave no temp


def test_ply_is_what_plyfile_writes_and_reads(tmp_path, house):
    path = save_scene(house, tmp_path).with_suffix(".ply")
    data = path.read_bytes()
    buf = io.BytesIO()
    scenes._ply_data(house).write(buf)
    assert buf.getvalue() == data  # the numpy-packed body equals plyfile's own writer
    assert data.startswith(b"ply\nformat binary_little_endian 1.0\n")
    ply = PlyData.read(str(path))
    assert [p.name for p in ply["face"].properties] == ["vertex_indices", "category", "instance", "material"]
    assert ply["vertex"].data.dtype["x"] == np.dtype("<f8")
    doc = json.loads(path.with_suffix(".json").read_text())
    assert doc["format"] == "posenoise.scene" and doc["version"] == 1 and doc["ply"] == path.name


def test_save_rejects_bad_ids_and_metadata(tmp_path):
    with pytest.raises(SceneError, match="scene_id"):
        save_scene(tiny_scene("../evil"), tmp_path)
    bad = tiny_scene()
    bad.metadata["array"] = np.zeros(2)
    with pytest.raises(SceneError, match="JSON"):
        save_scene(bad, tmp_path)
    with pytest.raises(SceneError, match="JSON"):
        save_scene(Scene(bad.vertices, bad.triangles, bad.category, bad.instance, bad.material, bad.materials,
                         metadata={"x": float("nan")}), tmp_path)


def _fix_sha(json_path, ply_bytes: bytes) -> None:
    import hashlib

    doc = json.loads(json_path.read_text())
    doc["ply_sha256"] = hashlib.sha256(ply_bytes).hexdigest()
    json_path.write_text(json.dumps(doc))


def test_load_errors_name_the_path(tmp_path):
    path = save_scene(tiny_scene(), tmp_path)
    ply = path.with_suffix(".ply")
    good = ply.read_bytes()

    with pytest.raises(SceneError, match="not found") as e:
        load_scene(tmp_path / "missing.json")
    assert "missing.json" in str(e.value)
    with pytest.raises(SceneError, match="expected the .json or .ply"):
        load_scene(tmp_path / "tiny.txt")

    ply.write_bytes(good[: len(good) // 2])  # truncated: caught by the checksum
    with pytest.raises(SceneError, match="sha256 mismatch") as e:
        load_scene(path)
    assert str(ply) in str(e.value)

    _fix_sha(path, good[: len(good) // 2])  # truncated, checksum updated: the parser's error
    with pytest.raises(SceneError, match="corrupt PLY") as e:
        load_scene(path)
    assert str(ply) in str(e.value)

    ply.write_bytes(b"this is not a ply file")
    _fix_sha(path, b"this is not a ply file")
    with pytest.raises(SceneError, match="not a PLY") as e:
        load_scene(ply)
    assert str(ply) in str(e.value)

    ply.unlink()
    with pytest.raises(SceneError, match="PLY not found"):
        load_scene(path)


def test_load_rejects_malformed_json(tmp_path):
    path = save_scene(tiny_scene(), tmp_path)
    text = path.read_text()
    path.write_text(text[:50])
    with pytest.raises(SceneError, match="malformed scene JSON") as e:
        load_scene(path)
    assert str(path) in str(e.value)
    doc = json.loads(text)
    for key, value, message in (("format", "other", "not a posenoise.scene"), ("version", 99, "version 99"),
                                ("materials", [{"name": "x"}], "malformed")):
        broken = dict(doc, **{key: value})
        path.write_text(json.dumps(broken))
        with pytest.raises(SceneError, match=message):
            load_scene(path)
    broken = dict(doc)
    del broken["instances"]
    path.write_text(json.dumps(broken))
    with pytest.raises(SceneError, match="instances"):
        load_scene(path)


def test_load_rejects_missing_face_properties_and_bad_labels(tmp_path):
    scene = tiny_scene()
    path = save_scene(scene, tmp_path)
    vertex = np.array([tuple(p) for p in scene.vertices], dtype=[("x", "f8"), ("y", "f8"), ("z", "f8")])
    face = np.empty(scene.num_triangles, dtype=[("vertex_indices", "i4", (3,)), ("category", "u1")])
    face["vertex_indices"], face["category"] = scene.triangles, scene.category
    buf = io.BytesIO()
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")]).write(buf)
    path.with_suffix(".ply").write_bytes(buf.getvalue())
    _fix_sha(path, buf.getvalue())
    with pytest.raises(SceneError, match=r"missing face properties \['instance', 'material'\]") as e:
        load_scene(path)
    assert "tiny.ply" in str(e.value)

    # material indices beyond the JSON's materials: the Scene check, with the path in front
    path = save_scene(scene, tmp_path / "b")
    doc = json.loads(path.read_text())
    doc["materials"] = doc["materials"][:1]
    path.write_text(json.dumps(doc))
    with pytest.raises(SceneError, match="material indices") as e:
        load_scene(path)
    assert "tiny.ply" in str(e.value)


# ---------------------------------------------------------------------------------------------
# Real meshes
# ---------------------------------------------------------------------------------------------


def write_ply(path, vertices, faces, *, text=False, **face_props) -> None:
    vertex = np.empty(len(vertices), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    vertex["x"], vertex["y"], vertex["z"] = np.asarray(vertices).T
    props = [(k, np.asarray(v).dtype.str) for k, v in face_props.items()]
    face = np.empty(len(faces), dtype=[("vertex_indices", "O")] + props)
    face["vertex_indices"] = [np.asarray(f, dtype=np.int32) for f in faces]
    for k, v in face_props.items():
        face[k] = v
    PlyData([PlyElement.describe(vertex, "vertex"), PlyElement.describe(face, "face")], text=text).write(str(path))


def zup_room():
    """A z-up scene: a floor quad (mpcat40 2 = floor), a chair box (3) and a table box (5)."""
    floor_v = [[0, 0, 0], [4, 0, 0], [4, 3, 0], [0, 3, 0]]
    faces, labels = [[0, 1, 2, 3]], [2]  # a quad: fan-triangulated on load
    verts = list(floor_v)
    for lo, hi, lab in (((1, 1, 0), (1.5, 1.5, 0.9), 3), ((2, 1, 0), (3.2, 1.8, 0.75), 5)):
        bv, bt = box_mesh(lo, hi)
        faces += (bt + len(verts)).tolist()
        labels += [lab] * len(bt)
        verts += bv.tolist()
    return np.array(verts), faces, np.array(labels, dtype=np.int32)


@pytest.mark.parametrize("text", [False, True])
def test_load_mesh_ply_mpcat40_zup(tmp_path, text):
    v, f, lab = zup_room()
    path = tmp_path / "region0.ply"
    write_ply(path, v, f, text=text, category_id=lab)
    s = load_mesh(path, up_axis="+z", category_map="mpcat40")
    assert s.scene_id == "region0" and s.num_triangles == 2 + 24
    chair, table = category_id("chair"), category_id("table")
    assert s.category.tolist() == [0, 0] + [chair] * 12 + [table] * 12
    # z-up -> y-up: (x, y, z) -> (x, z, -y); the chair's top (z = 0.9) is now at y = 0.9
    np.testing.assert_allclose(s.vertices, np.stack([v[:, 0], v[:, 2], -v[:, 1]], axis=1), atol=1e-6)
    lo = s.vertices[s.triangles[s.category == chair].ravel()].min(axis=0)
    hi = s.vertices[s.triangles[s.category == chair].ravel()].max(axis=0)
    np.testing.assert_allclose([lo, hi], [[1, 0, -1.5], [1.5, 0.9, -1]], atol=1e-6)
    # no instance property: connected components per category
    assert s.instances == (Instance(1, chair), Instance(2, table))
    assert s.instance.tolist() == [0, 0] + [1] * 12 + [2] * 12
    np.testing.assert_array_equal(s.material, s.category.astype(np.int32))
    assert s.metadata["label_property"] == "category_id"
    assert s.metadata["instance_property"] == "connected_components"
    # the rotation is proper: winding (outward normals) is kept
    tri = s.vertices[s.triangles[2:14]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", n, tri.mean(axis=1) - np.array([1.25, 0.45, -1.25])) > 0)


def test_mpcat40_table():
    assert MPCAT40_TO_EMQA[13] == category_id("drawers") and MPCAT40_TO_EMQA[31] == category_id("shelving")
    assert sorted(MPCAT40_TO_EMQA) == [3, 5, 7, 8, 10, 11, 13, 14, 15, 26, 27, 31]
    assert sorted(MPCAT40_TO_EMQA.values()) == list(range(1, 13))
    with pytest.raises(TypeError):
        MPCAT40_TO_EMQA[1] = 3  # read-only


def test_load_mesh_ply_labels_instances_and_maps(tmp_path):
    v, f, lab = zup_room()
    emqa = np.where(lab == 3, category_id("chair"), np.where(lab == 5, category_id("table"), 0)).astype(np.uint8)
    objects = np.where(lab == 2, -1, np.where(lab == 3, 40, 40)).astype(np.int32)  # one raw id for both
    path = tmp_path / "labelled.ply"
    write_ply(path, v, f, label=emqa, object_id=objects)
    s = load_mesh(path)  # EMQA labels already; instance per (category, object id)
    assert s.metadata["label_property"] == "label" and s.metadata["instance_property"] == "object_id"
    assert s.instances == (Instance(1, category_id("chair")), Instance(2, category_id("table")))
    for inst in s.instances:
        assert np.unique(s.category[s.instance == inst.id]).tolist() == [inst.category]

    s = load_mesh(path, label_property="object_id", category_map={40: "plant"}, scene_id="x")
    assert s.scene_id == "x" and set(s.category.tolist()) == {0, category_id("plant")}
    with pytest.raises(SceneError, match="no face property 'nope'"):
        load_mesh(path, label_property="nope")
    with pytest.raises(SceneError, match=r"EMQA labels in \[0, 12\]") as e:
        load_mesh(path, label_property="object_id")
    assert "labelled.ply" in str(e.value)
    with pytest.raises(SceneError, match="category_map"):
        load_mesh(path, category_map="nyu40")
    with pytest.raises(SceneError, match="up_axis"):
        load_mesh(path, up_axis="-x")


def test_load_mesh_file_errors(tmp_path):
    with pytest.raises(SceneError, match="not found"):
        load_mesh(tmp_path / "none.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nend_header\n\x00")
    with pytest.raises(SceneError, match="bad.ply"):
        load_mesh(bad)
    bad_glb = tmp_path / "bad.glb"
    bad_glb.write_bytes(b"glTF garbage")
    with pytest.raises(SceneError, match="bad.glb"):
        load_mesh(bad_glb)
    other = tmp_path / "mesh.stl"
    other.write_bytes(b"solid")
    with pytest.raises(SceneError, match="unsupported mesh format"):
        load_mesh(other)


OBJ_TEXT = """# three objects
v 0 0 0
v 1 0 0
v 1 1 0
v 0 1 0
v 2 0 0
v 3 0 0
v 3 1 0
v 5 0 0
v 6 0 0
v 6 1 0
o chair_01
f 1 2 3
f 1 3 4
o DiningTable.001
f 5 6 7
o bedroom_wall
f 8 9 10
"""


def test_load_mesh_obj_names(tmp_path):
    path = tmp_path / "room.obj"
    path.write_text(OBJ_TEXT)
    s = load_mesh(path)
    by_instance = {i.id: i.category for i in s.instances}
    assert sorted(by_instance.values()) == sorted([category_id("chair"), category_id("table")])
    assert s.num_triangles == 4
    assert (s.category == 0).sum() == 1 and (s.instance == 0).sum() == 1
    assert np.count_nonzero(s.category == category_id("chair")) == 2
    s = load_mesh(path, category_map={"wall": "shelving"})  # a map key matches a token
    assert set(s.category.tolist()) == {category_id("chair"), category_id("table"), category_id("shelving")}


def test_load_mesh_glb_nodes(tmp_path):
    scene = trimesh.Scene()
    for name, offset in (("sofa_big", 0.0), ("potted_plant", 3.0), ("ceiling", 6.0), ("chest_of_drawers", 9.0)):
        box = trimesh.creation.box(extents=(1.0, 0.5, 1.0))
        box.apply_translation((offset, 0.25, 0.0))
        scene.add_geometry(box, node_name=name, geom_name=name + "_mesh")
    path = tmp_path / "house.glb"
    path.write_bytes(scene.export(file_type="glb"))
    s = load_mesh(path)
    assert sorted(i.category for i in s.instances) == sorted(
        [category_id("sofa"), category_id("plant"), category_id("drawers")])
    assert s.num_triangles == 4 * 12
    sofa = s.instance == next(i.id for i in s.instances if i.category == category_id("sofa"))
    np.testing.assert_allclose(s.vertices[s.triangles[sofa].ravel()].min(axis=0), [-0.5, 0.0, -0.5], atol=1e-6)
    assert s.metadata["format"] == "glb"


@pytest.mark.parametrize("bad, message", [
    ({"a": 1}, "keys must be integer face labels"),
    ({1: "sofaX"}, "unknown category 'sofaX'"),
    ({1: None}, "must be a category name or a label"),
    ({1: 13}, "must be a category name or a label"),
])
def test_bad_category_maps_are_clear_errors(bad, message):
    from pathlib import Path

    from posenoise.datasets.scenes import _map_labels

    with pytest.raises(SceneError, match=message):
        _map_labels(Path("x.ply"), np.array([1, 2]), bad)
