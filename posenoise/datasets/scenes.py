"""Scenes: a labelled triangle mesh in Habitat's frame (y up, floor at y = 0).

Generated houses are built with their floor at y = 0; a mesh read by :func:`load_mesh` keeps the
height its file gives (``posenoise.datasets.mesh_import`` moves each storey's floor to y = 0).

A :class:`Scene` is the one type every later stage consumes: the procedural houses of
:mod:`posenoise.datasets.houses` and real meshes loaded from files both produce it.

Files (:func:`save_scene` / :func:`load_scene`): ``<scene_id>.ply`` (binary little-endian; vertex
``x, y, z`` as double so coordinates round-trip exactly; face ``vertex_indices`` plus ``category``
(uchar), ``instance`` (int), ``material`` (int)) and ``<scene_id>.json`` (``format``, ``version``,
``scene_id``, materials, rooms, instances, metadata, the PLY's name and sha256). Real meshes (PLY with
per-face labels, OBJ, GLB) are read by :func:`load_mesh`.

Labels are per triangle:
    category: uint8, 0 = void / structure (walls, floor, ceiling, doors), 1..12 = :data:`CATEGORIES`
        in the order of the EMQA paper's category list.
    instance: int32, 0 = no object instance (structure), > 0 = the object's instance id.
    material: int32 index into ``Scene.materials`` (drives the renderer's procedural texture).
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any, Mapping

import numpy as np

from posenoise._io import atomic_write_bytes
from posenoise.errors import PosenoiseError

__all__ = [
    "SceneError",
    "CATEGORIES",
    "NUM_CLASSES",
    "category_id",
    "Material",
    "Room",
    "Instance",
    "Scene",
    "box_mesh",
    "boxes_mesh",
    "merge_meshes",
    "raycasting_scene",
    "SCENE_FORMAT",
    "SCENE_FORMAT_VERSION",
    "MPCAT40_TO_EMQA",
    "MPCAT40_NAMES",
    "save_scene",
    "load_scene",
    "load_mesh",
]

# EMQA's 12 object categories (the EMQA paper's question set), in its order; label = index + 1, 0 = void.
CATEGORIES = (
    "shelving", "fireplace", "bed", "table", "plant", "drawers",
    "counter", "cabinet", "cushion", "sink", "sofa", "chair",
)
NUM_CLASSES = len(CATEGORIES) + 1  # 13 with void

# The RGB-D camera's height above the floor: the RGB-D sensors of the Matterport3D agent of EMQA's
# VO configuration sit at 1.25 m (agent height 1.5 m, radius 0.1 m).
CAMERA_HEIGHT_M = 1.25


class SceneError(PosenoiseError):
    """A scene that cannot be built or read: bad arrays, a missing or corrupt scene file."""


def category_id(name: str) -> int:
    """Label (1..12) of an EMQA category name."""
    try:
        return CATEGORIES.index(name) + 1
    except ValueError:
        raise SceneError(f"unknown category {name!r}; expected one of {', '.join(CATEGORIES)}") from None


@dataclass(frozen=True)
class Material:
    """Appearance of a surface for the renderer.

    Attributes:
        name: e.g. ``"wall_plaster"``, ``"wood_oak"``.
        color: base RGB in [0, 1].
        pattern: procedural world-space pattern: ``"solid"``, ``"checker"``, ``"stripes"``,
            ``"noise"``, ``"grain"`` (the renderer defines them).
        scale_m: feature size of the pattern, metres.
        color2: second RGB of the pattern in [0, 1].
    """

    name: str
    color: tuple[float, float, float]
    pattern: str = "solid"
    scale_m: float = 0.25
    color2: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass(frozen=True)
class Room:
    """An axis-aligned room: ``kind`` (``"bedroom"``, ``"kitchen"``...) and its floor rectangle."""

    index: int
    kind: str
    x_min: float
    z_min: float
    x_max: float
    z_max: float

    @property
    def center(self) -> tuple[float, float]:
        return (0.5 * (self.x_min + self.x_max), 0.5 * (self.z_min + self.z_max))


@dataclass(frozen=True)
class Instance:
    """An object instance: id (> 0), category label (1..12), the room it stands in (-1: unknown)."""

    id: int
    category: int
    room: int = -1


@dataclass(frozen=True, eq=False)
class Scene:
    """A labelled triangle mesh.

    Attributes:
        vertices: ``(V, 3)`` float64 metres, Habitat frame (x right, y up), floor at y = 0 (a mesh
            read by :func:`load_mesh` keeps its file's heights).
        triangles: ``(F, 3)`` int32 vertex indices, counter-clockwise seen from outside
            (normals point out of solids, into rooms).
        category: ``(F,)`` uint8 labels, 0 = void/structure, 1..12 = :data:`CATEGORIES`.
        instance: ``(F,)`` int32 instance ids, 0 = none.
        material: ``(F,)`` int32 indices into ``materials``.
        materials: the materials.
        rooms: the rooms (empty for real meshes without room annotations).
        instances: the object instances.
        scene_id: a name (``"house_0003"``, a file stem).
        metadata: free JSON-ready information (generator, seed, source file).
    """

    vertices: np.ndarray
    triangles: np.ndarray
    category: np.ndarray
    instance: np.ndarray
    material: np.ndarray
    materials: tuple[Material, ...]
    rooms: tuple[Room, ...] = ()
    instances: tuple[Instance, ...] = ()
    scene_id: str = "scene"
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        v = np.ascontiguousarray(self.vertices, dtype=np.float64)
        t_raw = np.asarray(self.triangles)
        if t_raw.size and not np.issubdtype(t_raw.dtype, np.integer):
            if not np.all(np.isfinite(t_raw)) or np.any(t_raw != np.round(t_raw)):
                raise SceneError("triangle vertex indices must be integers")
        t = np.ascontiguousarray(t_raw, dtype=np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
            raise SceneError(f"vertices must have shape (V, 3) with V > 0. Got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] == 0:
            raise SceneError(f"triangles must have shape (F, 3) with F > 0. Got {t.shape}")
        if t.min() < 0 or t.max() >= v.shape[0]:
            raise SceneError(f"triangle indices must lie in [0, {v.shape[0]}). Got [{t.min()}, {t.max()}]")
        if not np.all(np.isfinite(v)):
            raise SceneError("vertices must be finite")
        t = t.astype(np.int32)
        f = t.shape[0]
        if not self.materials:
            raise SceneError("a scene needs at least one material")
        # Ranges are checked on the values as given, before the casts (257 must not wrap to 1).
        limits = {"category": (np.uint8, 0, NUM_CLASSES - 1), "instance": (np.int32, 0, np.iinfo(np.int32).max),
                  "material": (np.int32, 0, len(self.materials) - 1)}
        arrays = {}
        for name, (dtype, lo, hi) in limits.items():
            a = np.asarray(getattr(self, name))
            if a.shape != (f,):
                raise SceneError(f"{name} must have one entry per triangle, shape ({f},). Got {a.shape}")
            if not np.issubdtype(a.dtype, np.integer) and np.any(a != np.round(a)):
                raise SceneError(f"{name} labels must be integers")
            if a.min() < lo or a.max() > hi:
                what = "indices" if name == "material" else "labels"
                raise SceneError(f"{name} {what} must lie in [{lo}, {hi}]. Got [{a.min()}, {a.max()}]")
            arrays[name] = np.ascontiguousarray(a, dtype=dtype)
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "triangles", t)
        for name, a in arrays.items():
            object.__setattr__(self, name, a)
        object.__setattr__(self, "materials", tuple(self.materials))
        object.__setattr__(self, "rooms", tuple(self.rooms))
        object.__setattr__(self, "instances", tuple(self.instances))

    @property
    def num_triangles(self) -> int:
        return int(self.triangles.shape[0])

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """``(min_xyz, max_xyz)`` of the vertices."""
        return self.vertices.min(axis=0), self.vertices.max(axis=0)


# --------------------------------------------------------------------------------------------
# Primitive builders (used by the house generator and by analytic test scenes)
# --------------------------------------------------------------------------------------------

# Unit cube [0, 1]^3: 8 corners and 12 outward-facing triangles (counter-clockwise from outside).
_CUBE_V = np.array([[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)], dtype=np.float64)
_CUBE_F = np.array([
    [0, 1, 3], [0, 3, 2],  # x = 0
    [4, 6, 7], [4, 7, 5],  # x = 1
    [0, 4, 5], [0, 5, 1],  # y = 0
    [2, 3, 7], [2, 7, 6],  # y = 1
    [0, 2, 6], [0, 6, 4],  # z = 0
    [1, 5, 7], [1, 7, 3],  # z = 1
], dtype=np.int32)


def box_mesh(lo: np.ndarray | tuple, hi: np.ndarray | tuple) -> tuple[np.ndarray, np.ndarray]:
    """An axis-aligned box from corner ``lo`` to ``hi`` (metres): ``(8, 3)`` vertices, ``(12, 3)`` triangles.

    Triangles are counter-clockwise seen from outside, so normals point outwards.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if lo.shape != (3,) or hi.shape != (3,) or np.any(hi <= lo):
        raise SceneError(f"a box needs lo < hi on every axis. Got lo={lo.tolist()}, hi={hi.tolist()}")
    return lo + _CUBE_V * (hi - lo), _CUBE_F.copy()


def boxes_mesh(lo: np.ndarray, hi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Many axis-aligned boxes at once: ``(B, 3)`` corners ``lo``, ``hi`` (metres) ->
    ``(8 B, 3)`` float64 vertices and ``(12 B, 3)`` int32 triangles.

    Box ``b`` owns vertices ``8 b .. 8 b + 7`` and triangles ``12 b .. 12 b + 11`` (the order of
    :func:`box_mesh`), so per-box labels become per-triangle labels with ``np.repeat(labels, 12)``.
    """
    lo, hi = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
    if lo.ndim != 2 or lo.shape[1] != 3 or lo.shape != hi.shape or lo.shape[0] == 0:
        raise SceneError(f"boxes need lo and hi of the same shape (B, 3) with B > 0. Got {lo.shape}, {hi.shape}")
    bad = np.flatnonzero(np.any(hi <= lo, axis=1))
    if bad.size:
        b = int(bad[0])
        raise SceneError(f"a box needs lo < hi on every axis. Box {b}: lo={lo[b].tolist()}, hi={hi[b].tolist()}")
    vertices = (lo[:, None, :] + _CUBE_V[None] * (hi - lo)[:, None, :]).reshape(-1, 3)
    offsets = (8 * np.arange(lo.shape[0], dtype=np.int32))[:, None, None]
    triangles = (_CUBE_F[None] + offsets).reshape(-1, 3)
    return vertices, triangles


def merge_meshes(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate ``(vertices, triangles)`` parts into one mesh, offsetting the indices."""
    if not parts:
        raise SceneError("nothing to merge")
    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts[:-1]])
    vertices = np.concatenate([p[0] for p in parts])
    triangles = np.concatenate([p[1] + off for p, off in zip(parts, offsets)]).astype(np.int32)
    return vertices, triangles


def triangle_normals(scene: Scene) -> np.ndarray:
    """``(F, 3)`` unit normals from the counter-clockwise winding (outward; zero for degenerate triangles)."""
    v, t = scene.vertices, scene.triangles
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    return np.divide(n, norm, out=np.zeros_like(n), where=norm > 0)


def raycasting_scene(scene: Scene):
    """An Open3D ``RaycastingScene`` holding the scene's mesh; primitive ids are triangle indices."""
    import open3d as o3d

    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(scene.vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(scene.triangles)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    return rc


# --------------------------------------------------------------------------------------------
# Scene files: <scene_id>.ply + <scene_id>.json
# --------------------------------------------------------------------------------------------

SCENE_FORMAT = "posenoise.scene"
SCENE_FORMAT_VERSION = 1

_FACE_PROPS = (("category", "u1"), ("instance", "i4"), ("material", "i4"))


def _ply_data(scene: Scene):
    """The scene as a ``plyfile.PlyData`` (binary little-endian, vertex doubles, labelled faces)."""
    from plyfile import PlyData, PlyElement

    vertex = np.empty(scene.vertices.shape[0], dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8")])
    vertex["x"], vertex["y"], vertex["z"] = scene.vertices.T
    face = np.empty(scene.num_triangles,
                    dtype=[("vertex_indices", "<i4", (3,))] + [(n, "<" + t) for n, t in _FACE_PROPS])
    face["vertex_indices"] = scene.triangles
    for name, _ in _FACE_PROPS:
        face[name] = getattr(scene, name)
    return PlyData(
        [PlyElement.describe(vertex, "vertex"),
         PlyElement.describe(face, "face", len_types={"vertex_indices": "u1"}, val_types={"vertex_indices": "i4"})],
        text=False, byte_order="<", comments=[f"{SCENE_FORMAT} {SCENE_FORMAT_VERSION} {scene.scene_id}"],
    )


def _ply_bytes(scene: Scene) -> bytes:
    """The PLY file's bytes: plyfile's header, then the body packed by numpy.

    Byte-identical to ``PlyData.write`` (a test checks it), but vectorised: plyfile writes list
    properties row by row.
    """
    ply = _ply_data(scene)
    header = (ply.header + "\n").encode("ascii")
    face = np.empty(scene.num_triangles, dtype=[("n", "u1"), ("vertex_indices", "<i4", (3,))]
                    + [(n, "<" + t) for n, t in _FACE_PROPS])  # packed: no padding between fields
    face["n"] = 3
    face["vertex_indices"] = scene.triangles
    for name, _ in _FACE_PROPS:
        face[name] = getattr(scene, name)
    return header + ply["vertex"].data.tobytes() + face.tobytes()


def save_scene(scene: Scene, directory: str | os.PathLike) -> Path:
    """Write ``<directory>/<scene_id>.ply`` and ``<directory>/<scene_id>.json``, each atomically.

    The same scene always gives the same bytes. ``metadata`` must be JSON-ready (dicts with string
    keys, lists, str, int, float, bool, None); tuples are written as lists, so they load back as lists.

    Returns:
        The path of the ``.json`` file (pass it, or the ``.ply``, to :func:`load_scene`).

    Raises:
        SceneError: a scene id that is not a plain file name, or metadata that JSON cannot hold.
    """
    if not re.fullmatch(r"[A-Za-z0-9_.\-]+", scene.scene_id) or scene.scene_id.startswith("."):
        raise SceneError(f"scene_id must be a plain file name (letters, digits, '_', '-', '.'). Got {scene.scene_id!r}")
    directory = Path(directory)
    ply_path, json_path = directory / f"{scene.scene_id}.ply", directory / f"{scene.scene_id}.json"
    data = _ply_bytes(scene)
    doc = {
        "format": SCENE_FORMAT,
        "version": SCENE_FORMAT_VERSION,
        "scene_id": scene.scene_id,
        "ply": ply_path.name,
        "ply_sha256": hashlib.sha256(data).hexdigest(),
        "num_vertices": int(scene.vertices.shape[0]),
        "num_triangles": scene.num_triangles,
        "materials": [asdict(m) for m in scene.materials],
        "rooms": [asdict(r) for r in scene.rooms],
        "instances": [asdict(i) for i in scene.instances],
        "metadata": scene.metadata,
    }
    try:
        text = json.dumps(doc, indent=1, allow_nan=False) + "\n"
    except (TypeError, ValueError) as e:
        raise SceneError(f"scene {scene.scene_id!r}: metadata is not JSON-ready ({e})") from None
    atomic_write_bytes(ply_path, data)
    atomic_write_bytes(json_path, text.encode("utf-8"))
    return json_path


def _read_ply(path: Path, data: bytes):
    """Parse the PLY at ``path`` (whose bytes are ``data``); any parser failure becomes a SceneError.

    Triangle meshes are memory-mapped (fast, copied out by the callers); meshes with polygons fall
    back to plyfile's row-by-row reader.
    """
    from plyfile import PlyData

    if not data.startswith(b"ply"):
        raise SceneError(f"{path}: not a PLY file (no 'ply' magic at the start)")
    try:
        try:
            return PlyData.read(str(path), mmap="c", known_list_len={"face": {"vertex_indices": 3}})
        except Exception as e:
            if "unexpected list length" not in str(e):
                raise
            return PlyData.read(io.BytesIO(data))
    except Exception as e:  # plyfile raises PlyParseError, ValueError, IndexError... on bad input
        raise SceneError(f"{path}: corrupt PLY file ({type(e).__name__}: {e})") from None


def _ply_faces(path: Path, ply) -> tuple[np.ndarray, Any]:
    """The face element's triangles ``(F, 3)`` int64 (polygons fan-triangulated) and the element."""
    names = [e.name for e in ply.elements]
    if "vertex" not in names or "face" not in names:
        raise SceneError(f"{path}: a mesh PLY needs 'vertex' and 'face' elements. Got {names}")
    face = ply["face"]
    props = [p.name for p in face.properties]
    key = next((k for k in ("vertex_indices", "vertex_index") if k in props), None)
    if key is None:
        raise SceneError(f"{path}: the face element has no 'vertex_indices' property. Got {props}")
    raw = face.data[key]
    if raw.dtype != object and raw.ndim == 2:
        polys = [raw]
        sizes = np.full(len(raw), raw.shape[1])
    else:
        sizes = np.fromiter((len(f) for f in raw), dtype=np.int64, count=len(raw))
        polys = None
    if np.any(sizes < 3):
        raise SceneError(f"{path}: face {int(np.flatnonzero(sizes < 3)[0])} has fewer than 3 vertices")
    if polys is not None and raw.shape[1] == 3:
        return np.array(raw, dtype=np.int64), np.arange(len(raw))
    tris, owner = [], []
    for fi, f in enumerate(raw):  # fan triangulation of polygons
        f = np.asarray(f, dtype=np.int64)
        for k in range(1, len(f) - 1):
            tris.append((f[0], f[k], f[k + 1]))
            owner.append(fi)
    return np.asarray(tris, dtype=np.int64).reshape(-1, 3), np.asarray(owner, dtype=np.int64)


def _ply_vertices(path: Path, ply) -> np.ndarray:
    v = ply["vertex"]
    props = [p.name for p in v.properties]
    if not all(c in props for c in "xyz"):
        raise SceneError(f"{path}: the vertex element needs x, y, z properties. Got {props}")
    return np.stack([np.array(v.data[c], dtype=np.float64) for c in "xyz"], axis=1)  # copies


def _resolve_scene_paths(path: Path) -> tuple[Path, Path]:
    if path.suffix.lower() == ".json":
        return path, path.with_suffix(".ply")
    if path.suffix.lower() == ".ply":
        return path.with_suffix(".json"), path
    raise SceneError(f"{path}: expected the .json or .ply file of a saved scene")


def load_scene(path: str | os.PathLike) -> Scene:
    """Read a scene written by :func:`save_scene`, given its ``.json`` or its ``.ply`` path.

    The loaded scene equals the saved one exactly: arrays with the same values and dtypes, equal
    material/room/instance tuples, equal (JSON-ready) metadata.

    Raises:
        SceneError: a missing file, malformed JSON, an unknown format or version, a PLY whose sha256
            differs from the one recorded, a corrupt PLY, missing face properties, or arrays that do
            not make a valid scene. The message names the file and the problem.
    """
    json_path, ply_path = _resolve_scene_paths(Path(path))
    if not json_path.is_file():
        raise SceneError(f"{json_path}: scene file not found")
    try:
        doc = json.loads(json_path.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise SceneError(f"{json_path}: malformed scene JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != SCENE_FORMAT:
        raise SceneError(f"{json_path}: not a {SCENE_FORMAT} file (format field missing or different)")
    if doc.get("version") != SCENE_FORMAT_VERSION:
        raise SceneError(f"{json_path}: unsupported {SCENE_FORMAT} version {doc.get('version')!r}; "
                         f"this posenoise reads version {SCENE_FORMAT_VERSION}")
    try:
        ply_path = json_path.parent / str(doc["ply"])
        expected_sha = str(doc["ply_sha256"])
        materials = tuple(Material(str(m["name"]), tuple(float(c) for c in m["color"]), str(m["pattern"]),
                                   float(m["scale_m"]), tuple(float(c) for c in m["color2"]))
                          for m in doc["materials"])
        rooms = tuple(Room(int(r["index"]), str(r["kind"]), float(r["x_min"]), float(r["z_min"]),
                           float(r["x_max"]), float(r["z_max"])) for r in doc["rooms"])
        instances = tuple(Instance(int(i["id"]), int(i["category"]), int(i["room"])) for i in doc["instances"])
        scene_id, metadata = str(doc["scene_id"]), doc["metadata"]
    except (KeyError, TypeError, ValueError) as e:
        raise SceneError(f"{json_path}: malformed scene JSON (bad or missing field: {e})") from None
    if not ply_path.is_file():
        raise SceneError(f"{ply_path}: scene PLY not found (named by {json_path.name})")
    data = ply_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != expected_sha:
        raise SceneError(f"{ply_path}: sha256 mismatch with {json_path.name}: the PLY is corrupt or was "
                         "changed after saving")
    ply = _read_ply(ply_path, data)
    vertices = _ply_vertices(ply_path, ply)
    triangles, owner = _ply_faces(ply_path, ply)
    face = ply["face"]
    props = [p.name for p in face.properties]
    missing = [n for n, _ in _FACE_PROPS if n not in props]
    if missing:
        raise SceneError(f"{ply_path}: missing face properties {missing} (a posenoise scene PLY has "
                         f"{[n for n, _ in _FACE_PROPS]})")
    if len(owner) != face.count:
        raise SceneError(f"{ply_path}: faces must be triangles in a scene PLY")
    labels = {n: np.asarray(face.data[n]).astype(t) for n, t in _FACE_PROPS}
    try:
        return Scene(vertices, triangles.astype(np.int32), labels["category"], labels["instance"],
                     labels["material"], materials, rooms, instances, scene_id, metadata)
    except SceneError as e:
        raise SceneError(f"{ply_path}: {e}") from None


# --------------------------------------------------------------------------------------------
# Real meshes: labelled PLY (Matterport3D-style), OBJ, GLB
# --------------------------------------------------------------------------------------------

# mpcat40 index -> EMQA label. Indices and names are those of Matterport3D's ``metadata/mpcat40.tsv``
# (github.com/niessner/Matterport); the 12 mpcat40 classes that are EMQA categories map to them
# (chest_of_drawers -> drawers), every other index (wall, floor, door, picture, toilet, stool,
# tv_monitor, ...) -> 0 = void.
MPCAT40_TO_EMQA: Mapping[int, int] = MappingProxyType({
    3: category_id("chair"),
    5: category_id("table"),
    7: category_id("cabinet"),
    8: category_id("cushion"),
    10: category_id("sofa"),
    11: category_id("bed"),
    13: category_id("drawers"),  # chest_of_drawers
    14: category_id("plant"),
    15: category_id("sink"),
    26: category_id("counter"),
    27: category_id("fireplace"),
    31: category_id("shelving"),
})
# The mpcat40 names of those indices (for meshes whose parts are named, not numbered).
MPCAT40_NAMES: Mapping[int, str] = MappingProxyType({
    3: "chair", 5: "table", 7: "cabinet", 8: "cushion", 10: "sofa", 11: "bed", 13: "chest_of_drawers",
    14: "plant", 15: "sink", 26: "counter", 27: "fireplace", 31: "shelving",
})

_LABEL_PROPERTIES = ("category_id", "category", "label", "class")
_INSTANCE_PROPERTIES = ("instance", "object_id", "segment_id")
_UP_AXES = ("+y", "+z")

# One material per EMQA label for meshes whose own textures we do not render.
_LABEL_COLORS = (
    (0.80, 0.80, 0.78), (0.55, 0.40, 0.25), (0.60, 0.30, 0.22), (0.85, 0.85, 0.90), (0.50, 0.35, 0.20),
    (0.25, 0.55, 0.25), (0.45, 0.30, 0.20), (0.75, 0.72, 0.65), (0.65, 0.55, 0.45), (0.85, 0.30, 0.30),
    (0.95, 0.95, 0.96), (0.25, 0.30, 0.50), (0.55, 0.40, 0.30),
)
_LABEL_MATERIALS = tuple(
    Material("void" if i == 0 else CATEGORIES[i - 1], c, "noise", 0.05, tuple(round(0.8 * x, 4) for x in c))
    for i, c in enumerate(_LABEL_COLORS)
)


def _up_rotation(up_axis: str) -> np.ndarray:
    """``(3, 3)`` rotation taking the file's up axis to +y: ``"+z"`` maps (x, y, z) -> (x, z, -y)."""
    if up_axis == "+y":
        return np.eye(3)
    if up_axis == "+z":
        return np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
    raise SceneError(f"up_axis must be one of {', '.join(_UP_AXES)}. Got {up_axis!r}")


def _map_value(key: Any, value: Any) -> int:
    """A ``category_map`` value (a category name or a label 0..12) as a label."""
    try:
        label = category_id(value) if isinstance(value, str) else int(value)
    except (TypeError, ValueError):
        label = -1
    if not 0 <= label < NUM_CLASSES:
        raise SceneError(f"category_map value for {key!r} must be a category name or a label in "
                         f"[0, {NUM_CLASSES - 1}]. Got {value!r}")
    return label


def _map_labels(path: Path, raw: np.ndarray, category_map: str | Mapping | None) -> np.ndarray:
    """Raw per-face labels -> EMQA labels (0..12) under ``category_map``."""
    raw = np.asarray(raw)
    if raw.dtype.kind not in "iub":
        if raw.dtype.kind == "f" and np.all(raw == np.round(raw)):
            raw = raw.astype(np.int64)
        else:
            raise SceneError(f"{path}: face labels must be integers. Got dtype {raw.dtype}")
    raw = raw.astype(np.int64)
    if category_map is None:
        bad = (raw < 0) | (raw >= NUM_CLASSES)
        if bad.any():
            raise SceneError(f"{path}: face labels must be EMQA labels in [0, {NUM_CLASSES - 1}] "
                             f"(got {int(raw[bad][0])}); pass category_map='mpcat40' or a dict to map them")
        return raw.astype(np.uint8)
    if isinstance(category_map, str):
        if category_map != "mpcat40":
            raise SceneError(f"category_map must be None, 'mpcat40' or a dict. Got {category_map!r}")
        table = dict(MPCAT40_TO_EMQA)
    elif isinstance(category_map, Mapping):
        table = {}
        for k, v in category_map.items():
            label = _map_value(k, v)
            try:
                table[int(k)] = label
            except (TypeError, ValueError):
                raise SceneError(f"category_map keys must be integer face labels. Got {k!r}") from None
    else:
        raise SceneError(f"category_map must be None, 'mpcat40' or a dict. Got {type(category_map).__name__}")
    out = np.zeros(raw.shape, dtype=np.uint8)
    for k, v in table.items():
        out[raw == k] = v
    return out


def _components(triangles: np.ndarray, category: np.ndarray, num_vertices: int) -> np.ndarray:
    """Per-face ids of the connected components (faces sharing a vertex) of each labelled category."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    f = triangles.shape[0]
    obj = np.flatnonzero(category > 0)
    out = np.full(f, -1, dtype=np.int64)
    if obj.size == 0:
        return out
    # bipartite face-vertex graph, vertices keyed per category so different categories never merge
    cat = category[obj].astype(np.int64)
    vkey = triangles[obj].astype(np.int64) + (cat[:, None] * num_vertices)
    rows = np.repeat(np.arange(obj.size), 3)
    _, vid = np.unique(vkey.ravel(), return_inverse=True)
    n = obj.size + int(vid.max()) + 1
    g = coo_matrix((np.ones(rows.size), (rows, obj.size + vid)), shape=(n, n))
    _, comp = connected_components(g, directed=False)
    out[obj] = comp[: obj.size]
    return out


def _instances_from_keys(category: np.ndarray, keys: np.ndarray) -> tuple[np.ndarray, tuple[Instance, ...]]:
    """Instance ids 1..K for the unique ``(category, key)`` pairs of labelled faces (in order of first face)."""
    instance = np.zeros(category.shape[0], dtype=np.int32)
    obj = np.flatnonzero(category > 0)
    if obj.size == 0:
        return instance, ()
    pairs = np.stack([category[obj].astype(np.int64), keys[obj].astype(np.int64)], axis=1)
    _, first, inv = np.unique(pairs, axis=0, return_index=True, return_inverse=True)
    rank = np.empty(first.size, dtype=np.int64)
    rank[np.argsort(first, kind="stable")] = np.arange(first.size)
    instance[obj] = (rank[inv.ravel()] + 1).astype(np.int32)
    ordered = np.argsort(first, kind="stable")
    records = tuple(Instance(int(k + 1), int(category[obj[first[u]]])) for k, u in enumerate(ordered))
    return instance, records


# (vertices (V, 3), triangles (F, 3), category (F,), instance (F,), instance records, metadata entries)
_MeshParts = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, tuple[Instance, ...], dict]


def _load_labelled_ply(path: Path, *, category_map, label_property: str | None) -> _MeshParts:
    data = path.read_bytes()
    ply = _read_ply(path, data)
    vertices = _ply_vertices(path, ply)
    triangles, owner = _ply_faces(path, ply)
    face = ply["face"]
    props = [p.name for p in face.properties]
    if label_property is not None:
        if label_property not in props:
            raise SceneError(f"{path}: no face property {label_property!r}. Face properties: {props}")
        lab_name = label_property
    else:
        lab_name = next((k for k in _LABEL_PROPERTIES if k in props), None)
    if lab_name is None:
        category = np.zeros(face.count, dtype=np.uint8)
    else:
        category = _map_labels(path, face.data[lab_name], category_map)
    inst_name = next((k for k in _INSTANCE_PROPERTIES if k in props), None)
    category = category[owner]
    if inst_name is not None:
        keys = np.asarray(face.data[inst_name]).astype(np.int64)[owner]
    else:
        keys = _components(triangles, category, vertices.shape[0])
    instance, records = _instances_from_keys(category, keys)
    info = {"label_property": lab_name, "instance_property": inst_name or "connected_components"}
    return vertices, triangles, category, instance, records, info


def _name_tokens(name: str) -> list[str]:
    """Lower-case alphabetic tokens: ``"DiningTable.001"`` -> ``["dining", "table"]``."""
    spaced = re.sub(r"([a-z])([A-Z])", r"\1 \2", name)
    return [t for t in re.split(r"[^a-z]+", spaced.lower()) if t]


def _name_category(names: list[str], category_map: Mapping | None) -> int:
    """EMQA label of a named part: ``category_map`` keys first, then the category names, matched
    against a whole name, then against its tokens (``"chair_01"`` -> chair, ``"chest_of_drawers"`` ->
    drawers, plural ``s``/``es`` dropped). No substring matching: ``"bedroom_wall"`` stays 0."""
    table: dict[str, int] = {}
    if category_map is not None:
        for k, v in category_map.items():
            table[str(k).lower()] = _map_value(k, v)
    for c in CATEGORIES:
        table.setdefault(c, category_id(c))
    for n in names:
        if n and n.lower() in table:
            return table[n.lower()]
    for n in names:
        for tok in _name_tokens(n):
            for cand in (tok, tok[:-1] if tok.endswith("s") else "", tok[:-2] if tok.endswith("es") else ""):
                if cand in table:
                    return table[cand]
    return 0


def _load_trimesh(path: Path, *, category_map) -> _MeshParts:
    import trimesh

    if category_map is not None and not isinstance(category_map, Mapping):
        raise SceneError(f"category_map for OBJ/GLB files must be None or a dict of name -> category. "
                         f"Got {category_map!r}")
    try:
        kwargs = {}
        if path.suffix.lower() == ".obj":  # one geometry per OBJ object / group (named after it)
            kwargs = {"split_objects": True, "split_groups": True, "group_material": True}
        loaded = trimesh.load(str(path), force="scene", process=False, **kwargs)
    except Exception as e:  # trimesh raises many kinds of errors on bad files
        raise SceneError(f"{path}: cannot read mesh ({type(e).__name__}: {e})") from None
    verts, tris, cats, insts, records = [], [], [], [], []
    offset = 0
    for node in loaded.graph.nodes_geometry:
        transform, geom_name = loaded.graph[node]
        geom = loaded.geometry.get(geom_name)
        if not isinstance(geom, trimesh.Trimesh) or len(geom.faces) == 0:
            continue
        material = getattr(getattr(geom, "visual", None), "material", None)
        names = [str(node), str(geom_name), str(getattr(material, "name", "") or "")]
        names += [str(v) for k, v in (geom.metadata or {}).items() if k in ("name", "node", "object", "group")]
        cat = _name_category(names, category_map)
        v = np.asarray(geom.vertices, dtype=np.float64)
        v = v @ np.asarray(transform, dtype=np.float64)[:3, :3].T + np.asarray(transform, dtype=np.float64)[:3, 3]
        f = np.asarray(geom.faces, dtype=np.int64)
        iid = 0
        if cat > 0:
            iid = len(records) + 1
            records.append(Instance(iid, cat))
        verts.append(v)
        tris.append(f + offset)
        cats.append(np.full(len(f), cat, dtype=np.uint8))
        insts.append(np.full(len(f), iid, dtype=np.int32))
        offset += len(v)
    if not tris:
        raise SceneError(f"{path}: the file holds no triangles")
    info = {"label_property": "names", "instance_property": "geometry"}
    return (np.concatenate(verts), np.concatenate(tris), np.concatenate(cats), np.concatenate(insts),
            tuple(records), info)


def load_mesh(path: str | os.PathLike, *, up_axis: str = "+y", category_map: str | Mapping | None = None,
              label_property: str | None = None, scene_id: str | None = None) -> Scene:
    """Read a real mesh (labelled PLY, OBJ or GLB) as a :class:`Scene`.

    PLY: labels from a per-face property, ``label_property`` or the first of ``category_id``,
    ``category``, ``label``, ``class`` (none found: every face 0). ``category_map``: None = the labels
    are EMQA labels already (0..12; other values are an error); ``"mpcat40"`` = Matterport3D's mpcat40
    indices, mapped by :data:`MPCAT40_TO_EMQA`; a dict ``{raw label: EMQA label or category name}``
    (unlisted labels -> 0). Instances: from the first face property among ``instance``, ``object_id``,
    ``segment_id``, else the connected components (faces sharing a vertex) of each category; either
    way one instance per (category, id) pair, ids 1..K in order of first face, 0 for unlabelled faces.
    Polygons are fan-triangulated.

    OBJ / GLB (via trimesh): each named geometry (OBJ object/group, glTF node) is one part; its
    category comes from its node, geometry or material name: ``category_map`` keys (a dict of name ->
    category name or label) first, then the EMQA category names, matched whole or by alphabetic token
    (``"chair_01"`` -> chair, ``"DiningTable"`` -> table, ``"chest_of_drawers"`` -> drawers; never by
    substring, so ``"bedroom_wall"`` stays 0). Each labelled part is one instance.

    Args:
        path: the mesh file (``.ply``, ``.obj``, ``.glb``, ``.gltf``).
        up_axis: the file's up axis: ``"+y"`` (as is; glTF's convention) or ``"+z"`` (Matterport3D):
            ``(x, y, z) -> (x, z, -y)``, a proper rotation taking +z to +y.
        category_map: see above.
        label_property: the PLY face property holding the labels.
        scene_id: default the file stem.

    Returns:
        A Scene with float64 vertices (metres, not shifted: the floor is where the file puts it), one
        material per EMQA label (``material == category``), no rooms, ``metadata`` with ``source``,
        ``format``, ``up_axis``, ``category_map``, ``label_property``, ``instance_property``.

    Raises:
        SceneError: a missing or unreadable file, an unknown suffix or option, labels out of range.
    """
    path = Path(path)
    if not path.is_file():
        raise SceneError(f"{path}: mesh file not found")
    rot = _up_rotation(up_axis)
    suffix = path.suffix.lower()
    if suffix == ".ply":
        vertices, triangles, category, instance, records, info = _load_labelled_ply(
            path, category_map=category_map, label_property=label_property)
    elif suffix in (".obj", ".glb", ".gltf"):
        if label_property is not None:
            raise SceneError(f"{path}: label_property applies to PLY files only")
        vertices, triangles, category, instance, records, info = _load_trimesh(path, category_map=category_map)
    else:
        raise SceneError(f"{path}: unsupported mesh format {suffix!r}; expected .ply, .obj, .glb or .gltf")
    vertices = vertices @ rot.T
    metadata = {
        "source": str(path),
        "format": suffix.lstrip("."),
        "up_axis": up_axis,
        "category_map": category_map if isinstance(category_map, str) or category_map is None else "dict",
        **info,
    }
    try:
        return Scene(vertices, triangles.astype(np.int32), category, instance, category.astype(np.int32),
                     _LABEL_MATERIALS, (), records, scene_id if scene_id is not None else path.stem, metadata)
    except SceneError as e:
        raise SceneError(f"{path}: {e}") from None
