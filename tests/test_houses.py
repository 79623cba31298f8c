"""Procedural houses: determinism, layout ranges, categories, sizes, footprints, doors, traversability."""

from __future__ import annotations

import json

import networkx as nx
import numpy as np
import open3d as o3d
import pytest
from scipy import ndimage

from posenoise.datasets.houses import (
    DOOR_HEIGHT_M,
    GENERATOR_NAME,
    GENERATOR_VERSION,
    MAX_ROOMS,
    MIN_ROOMS,
    ROOM_KINDS,
    generate_house,
    generate_houses,
)
from posenoise.datasets.scenes import CATEGORIES, SceneError, category_id, raycasting_scene, save_scene

N_HOUSES = 20
FLOOR_EPS_M = 0.01  # an object whose lowest point is below this stands on the floor
PATTERNS = {"solid", "checker", "stripes", "noise", "grain"}


@pytest.fixture(scope="module")
def houses():
    return generate_houses(N_HOUSES, 0)


def instance_boxes(scene) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """Per instance id (> 0): (min_xyz, max_xyz) of its triangles' vertices."""
    ids = scene.instance
    tri_v = scene.vertices[scene.triangles]  # (F, 3, 3)
    tri_lo, tri_hi = tri_v.min(axis=1), tri_v.max(axis=1)
    n = int(ids.max()) + 1
    lo = np.full((n, 3), np.inf)
    hi = np.full((n, 3), -np.inf)
    np.minimum.at(lo, ids, tri_lo)
    np.maximum.at(hi, ids, tri_hi)
    return {i: (lo[i], hi[i]) for i in range(1, n) if np.isfinite(lo[i, 0])}


def same_scene(a, b) -> bool:
    arrays = all(getattr(a, n).dtype == getattr(b, n).dtype and getattr(a, n).tobytes() == getattr(b, n).tobytes()
                 for n in ("vertices", "triangles", "category", "instance", "material"))
    return (arrays and a.materials == b.materials and a.rooms == b.rooms and a.instances == b.instances
            and a.scene_id == b.scene_id and a.metadata == b.metadata)


# ---------------------------------------------------------------------------------------------
# Determinism and seeds
# ---------------------------------------------------------------------------------------------


def test_same_seed_gives_byte_identical_scenes_and_files(tmp_path):
    a, b = generate_house(7), generate_house(7)
    assert same_scene(a, b)
    pa, pb = save_scene(a, tmp_path / "a"), save_scene(b, tmp_path / "b")
    assert pa.read_bytes() == pb.read_bytes()
    assert pa.with_suffix(".ply").read_bytes() == pb.with_suffix(".ply").read_bytes()


def test_seed_kinds_agree():
    ss = np.random.SeedSequence(11)
    assert same_scene(generate_house(ss, scene_id="h"), generate_house(np.random.SeedSequence(11), scene_id="h"))
    g1, g2 = np.random.default_rng(5), np.random.default_rng(5)
    h1, h2 = generate_house(g1, scene_id="h"), generate_house(g2, scene_id="h")
    assert same_scene(h1, h2)
    # A generator's record is its starting state: it recreates the house.
    state = h1.metadata["seed"]["bit_generator_state"]
    g3 = np.random.default_rng()
    g3.bit_generator.state = state
    assert same_scene(generate_house(g3, scene_id="h"), h1)
    assert generate_house(3).metadata["seed"] == 3 and generate_house(3).scene_id == "house_seed3"
    assert generate_house(ss).metadata["seed"] == {"entropy": 11, "spawn_key": []}


def test_different_seeds_differ(houses):
    assert generate_house(1).vertices.tobytes() != generate_house(2).vertices.tobytes()
    assert len({h.vertices.tobytes() for h in houses}) == len(houses)


def test_generate_houses_ids_and_spawned_seeds(houses):
    assert [h.scene_id for h in houses] == [f"house_{i:04d}" for i in range(N_HOUSES)]
    children = np.random.SeedSequence(0).spawn(N_HOUSES)
    assert same_scene(houses[5], generate_house(children[5], scene_id="house_0005"))
    assert houses[5].metadata["seed"] == {"entropy": 0, "spawn_key": [5]}
    assert all(same_scene(x, y) for x, y in zip(generate_houses(3, 0), houses[:3]))
    assert generate_houses(0, 0) == []


@pytest.mark.parametrize("bad", [2, 9, 0, -1, 3.5, True])
def test_bad_room_count(bad):
    with pytest.raises(SceneError, match="num_rooms"):
        generate_house(0, num_rooms=bad)


@pytest.mark.parametrize("bad", [-1, "7", 1.5, None])
def test_bad_seed(bad):
    with pytest.raises(SceneError, match="seed"):
        generate_house(bad)


@pytest.mark.parametrize("n", range(MIN_ROOMS, MAX_ROOMS + 1))
def test_requested_room_count(n):
    h = generate_house(100 + n, num_rooms=n)
    assert len(h.rooms) == n == h.metadata["num_rooms"]
    kinds = [r.kind for r in h.rooms]
    required = ["living_room", "kitchen", "bedroom"] + (["bathroom"] if n >= 4 else [])
    assert all(k in kinds for k in required)


# ---------------------------------------------------------------------------------------------
# Layout ranges, labels, metadata
# ---------------------------------------------------------------------------------------------


def test_triangle_counts(houses):
    counts = [h.num_triangles for h in houses]
    assert 1_000 <= min(counts) and max(counts) <= 40_000


def test_room_counts_extents_and_kinds(houses):
    counts = []
    for h in houses:
        n = len(h.rooms)
        counts.append(n)
        assert MIN_ROOMS <= n <= MAX_ROOMS
        w, d = h.metadata["extent_m"]
        assert 6.0 <= w <= 20.0 and 6.0 <= d <= 20.0
        lo, hi = h.bounds
        np.testing.assert_allclose(lo[[0, 2]], [-0.05, -0.05], atol=1e-9)
        np.testing.assert_allclose(hi[[0, 2]], [w + 0.05, d + 0.05], atol=1e-9)
        assert 2.5 <= h.metadata["wall_height_m"] <= 2.8
        assert lo[1] >= -0.05 - 1e-9 and hi[1] <= 2.8 + 0.1 + 1e-9
        assert {r.kind for r in h.rooms} <= set(ROOM_KINDS)
        # The rooms tile the house rectangle.
        assert sum((r.x_max - r.x_min) * (r.z_max - r.z_min) for r in h.rooms) == pytest.approx(w * d)
        assert min(min(r.x_max - r.x_min, r.z_max - r.z_min) for r in h.rooms) >= 2.5 - 1e-9
    assert len(set(counts)) >= 3  # the room count varies


def test_metadata_is_json_ready(houses):
    h = houses[0]
    md = h.metadata
    assert md["generator"] == GENERATOR_NAME and md["generator_version"] == GENERATOR_VERSION
    assert json.loads(json.dumps(md)) == md
    for m in h.materials:
        assert m.pattern in PATTERNS and m.scale_m > 0
        assert all(0.0 <= c <= 1.0 for c in (*m.color, *m.color2))


def test_materials_vary_between_houses(houses):
    names = [frozenset(m.name for m in h.materials) for h in houses]
    assert len(set(names)) > N_HOUSES // 2
    patterns = {m.pattern for h in houses for m in h.materials}
    assert patterns == PATTERNS


def test_labels_are_consistent(houses):
    for h in houses:
        ids = [i.id for i in h.instances]
        assert ids == list(range(1, len(ids) + 1))
        structure = h.instance == 0
        assert np.all(h.category[structure] == 0) and np.all(h.category[~structure] > 0)
        for inst in h.instances:
            cats = np.unique(h.category[h.instance == inst.id])
            assert cats.tolist() == [inst.category]  # one category per instance, the recorded one
            assert 0 <= inst.room < len(h.rooms)


def test_every_category_appears(houses):
    seen = {i.category for h in houses for i in h.instances}
    assert seen == set(range(1, len(CATEGORIES) + 1))


def test_every_house_has_its_room_furniture(houses):
    for h in houses:
        by_kind: dict[str, set[int]] = {}
        for inst in h.instances:
            by_kind.setdefault(h.rooms[inst.room].kind, set()).add(inst.category)
        assert category_id("bed") in by_kind.get("bedroom", set())
        assert category_id("sofa") in by_kind.get("living_room", set())
        assert category_id("sink") in by_kind.get("kitchen", set())
        if any(r.kind == "bathroom" for r in h.rooms):
            assert category_id("sink") in by_kind["bathroom"]


def test_plausible_object_sizes(houses):
    dims: dict[str, list[np.ndarray]] = {c: [] for c in CATEGORIES}
    for h in houses:
        boxes = instance_boxes(h)
        for inst in h.instances:
            lo, hi = boxes[inst.id]
            dims[CATEGORIES[inst.category - 1]].append(hi - lo)
    med = {c: np.median(np.stack(v), axis=0) for c, v in dims.items()}
    vol = {c: float(np.prod(m)) for c, m in med.items()}
    assert vol["cushion"] < vol["chair"] < vol["table"] < vol["bed"]
    assert vol["cushion"] < vol["sink"] < vol["counter"]
    assert vol["cushion"] < 0.06 and vol["bed"] > 1.0
    for d in dims["cushion"]:
        assert np.all(d < 0.55) and d.min() < 0.2  # ~0.45 x 0.15 x 0.45
    for d in dims["bed"]:
        assert 1.9 <= max(d[0], d[2]) <= 2.2 and 0.85 <= min(d[0], d[2]) <= 1.9
    for d in dims["chair"]:
        assert 0.8 <= d[1] <= 1.0
    for d in dims["sofa"]:
        assert max(d[0], d[2]) >= 1.4 and 0.75 <= d[1] <= 1.0
    for h in houses:
        boxes = instance_boxes(h)
        for inst in h.instances:
            lo, hi = boxes[inst.id]
            name = CATEGORIES[inst.category - 1]
            if name == "counter":
                assert hi[1] == pytest.approx(0.9) and lo[1] == 0.0
            if name == "table":
                assert 0.4 <= hi[1] <= 0.76
            if name == "chair":
                seat = h.vertices[h.triangles[h.instance == inst.id]].reshape(-1, 3)[:, 1]
                assert np.any(np.abs(seat - 0.45) < 0.03)  # a seat surface near 0.45 m


# ---------------------------------------------------------------------------------------------
# Placement: footprints, rooms, door fronts
# ---------------------------------------------------------------------------------------------


def floor_footprints(h) -> dict[int, np.ndarray]:
    """Instance id -> (x0, z0, x1, z1) of the objects standing on the floor."""
    out = {}
    for i, (lo, hi) in instance_boxes(h).items():
        if lo[1] < FLOOR_EPS_M:
            out[i] = np.array([lo[0], lo[2], hi[0], hi[2]])
    return out


def overlaps(a: np.ndarray, b: np.ndarray, tol: float = 1e-9) -> bool:
    return a[0] < b[2] - tol and b[0] < a[2] - tol and a[1] < b[3] - tol and b[1] < a[3] - tol


def test_floor_standing_footprints_do_not_overlap(houses):
    for h in houses:
        fps = floor_footprints(h)
        ids = sorted(fps)
        assert len(ids) >= len(h.rooms)
        for k, i in enumerate(ids):
            for j in ids[k + 1:]:
                assert not overlaps(fps[i], fps[j]), (h.scene_id, i, j)


def test_objects_stay_in_their_room_and_under_the_ceiling(houses):
    for h in houses:
        height = h.metadata["wall_height_m"]
        boxes = instance_boxes(h)
        for inst in h.instances:
            lo, hi = boxes[inst.id]
            r = h.rooms[inst.room]
            assert r.x_min + 0.05 - 1e-9 <= lo[0] and hi[0] <= r.x_max - 0.05 + 1e-9
            assert r.z_min + 0.05 - 1e-9 <= lo[2] and hi[2] <= r.z_max - 0.05 + 1e-9
            assert lo[1] >= 0.0 and hi[1] < height


def door_fronts(door, depth: float):
    """The two (x0, z0, x1, z1) rectangles ``depth`` deep in front of a door (beyond the wall faces)."""
    line, lo, hi = door["line"], door["lo"], door["hi"]
    out = []
    for s in (-1, 1):
        a, b = sorted((line + s * 0.05, line + s * (0.05 + depth)))
        out.append(np.array([a, lo, b, hi]) if door["normal"] == "x" else np.array([lo, a, hi, b]))
    return out


def test_doors_are_kept_clear(houses):
    for h in houses:
        fps = floor_footprints(h)
        for door in h.metadata["doors"]:
            for front in door_fronts(door, 0.8):
                assert not any(overlaps(front, fp) for fp in fps.values()), (h.scene_id, door)


# ---------------------------------------------------------------------------------------------
# Doors connect all rooms
# ---------------------------------------------------------------------------------------------


def test_door_graph_connects_all_rooms(houses):
    for h in houses:
        g = nx.Graph()
        g.add_nodes_from(range(len(h.rooms)))
        for door in h.metadata["doors"]:
            i, j = door["rooms"]
            a, b = h.rooms[i], h.rooms[j]
            # the door lies on the wall the two rooms share
            if door["normal"] == "x":
                assert {door["line"]} <= {a.x_min, a.x_max} and {door["line"]} <= {b.x_min, b.x_max}
                assert max(a.z_min, b.z_min) <= door["lo"] < door["hi"] <= min(a.z_max, b.z_max)
            else:
                assert {door["line"]} <= {a.z_min, a.z_max} and {door["line"]} <= {b.z_min, b.z_max}
                assert max(a.x_min, b.x_min) <= door["lo"] < door["hi"] <= min(a.x_max, b.x_max)
            assert 0.9 - 1e-9 <= door["width_m"] <= 1.0 + 1e-9 and door["height_m"] == DOOR_HEIGHT_M
            g.add_edge(i, j)
        assert nx.is_connected(g), h.scene_id
        assert len(h.metadata["doors"]) >= len(h.rooms) - 1


def cast(rc, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    return rc.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()


def test_door_gaps_are_open_and_walls_beside_them_closed(houses):
    """At 1.0 m height, a 0.9 m segment through each door centre is free; shifted along the wall
    past the door edge it hits the wall; at 2.3 m (above the door) the lintel blocks it."""
    for h in houses[:8]:
        rc = raycasting_scene(h)
        origins, dirs, lengths, expect_open = [], [], [], []
        for door in h.metadata["doors"]:
            cx, cz = door["center"]
            normal = np.array([1.0, 0.0, 0.0]) if door["normal"] == "x" else np.array([0.0, 0.0, 1.0])
            along = np.array([0.0, 0.0, 1.0]) if door["normal"] == "x" else np.array([1.0, 0.0, 0.0])
            centre = np.array([cx, 1.0, cz])
            for offset, y, is_open in ((0.0, 1.0, True), (door["width_m"] / 2 + 0.2, 1.0, False),
                                       (-door["width_m"] / 2 - 0.2, 1.0, False), (0.0, 2.3, False)):
                start = centre - 0.45 * normal + offset * along
                start[1] = y
                origins.append(start)
                dirs.append(normal)
                lengths.append(0.9)
                expect_open.append(is_open)
        t = cast(rc, np.array(origins), np.array(dirs))
        is_free = t > np.array(lengths)
        np.testing.assert_array_equal(is_free, np.array(expect_open), err_msg=h.scene_id)


def test_rooms_are_mutually_reachable_with_corridors(houses):
    """Rasterise walls (with door gaps) and floor-standing footprints at 5 cm, erode the free space
    by the agent radius (0.1 m): every door front is in one connected free region, and every room
    keeps a free area."""
    res = 0.05
    for h in houses:
        w, d = h.metadata["extent_m"]
        xs = -0.1 + (np.arange(int((w + 0.2) / res)) + 0.5) * res
        zs = -0.1 + (np.arange(int((d + 0.2) / res)) + 0.5) * res
        X, Z = np.meshgrid(xs, zs)  # rows = z, cols = x
        blocked = (X < 0.05) | (X > w - 0.05) | (Z < 0.05) | (Z > d - 0.05)
        for r in h.rooms:
            for line in (r.x_min, r.x_max):
                blocked |= (np.abs(X - line) <= 0.05) & (Z >= r.z_min) & (Z <= r.z_max)
            for line in (r.z_min, r.z_max):
                blocked |= (np.abs(Z - line) <= 0.05) & (X >= r.x_min) & (X <= r.x_max)
        for door in h.metadata["doors"]:
            if door["normal"] == "x":
                gap = (np.abs(X - door["line"]) <= 0.06) & (Z > door["lo"]) & (Z < door["hi"])
            else:
                gap = (np.abs(Z - door["line"]) <= 0.06) & (X > door["lo"]) & (X < door["hi"])
            blocked &= ~gap
        for fp in floor_footprints(h).values():
            blocked |= (X >= fp[0]) & (X <= fp[2]) & (Z >= fp[1]) & (Z <= fp[3])
        disk = np.hypot(*np.mgrid[-2:3, -2:3]) <= 2.0  # radius 0.1 m in 5 cm cells
        free = ndimage.binary_erosion(~blocked, structure=disk, border_value=0)
        labels, _ = ndimage.label(free)
        probes = set()
        for door in h.metadata["doors"]:
            for front in door_fronts(door, 0.4):
                px, pz = (front[0] + front[2]) / 2, (front[1] + front[3]) / 2
                probes.add(int(labels[np.searchsorted(zs, pz), np.searchsorted(xs, px)]))
        assert len(probes) == 1 and 0 not in probes, h.scene_id
        reach = labels == probes.pop()
        for r in h.rooms:
            inside = (X > r.x_min) & (X < r.x_max) & (Z > r.z_min) & (Z < r.z_max)
            assert (reach & inside).sum() >= 0.25 * inside.sum(), (h.scene_id, r.kind)


def test_a_picture_on_a_wall_with_exactly_its_room_is_placed():
    """House 2 of the challenge2020 stand-in's stream drew a picture whose millimetre-rounded width left
    its centre an empty range (numpy: ``high - low < 0``); 300 more houses of another stream build too."""
    from posenoise.config import seed_stream

    generate_house(seed_stream(0, "vo_houses_challenge2020").spawn(10)[2], scene_id="vo_house_0002")
    for child in np.random.SeedSequence(123).spawn(300):
        generate_house(child, scene_id="h")
