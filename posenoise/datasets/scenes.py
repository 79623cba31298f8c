"""Scenes: a labelled triangle mesh in Habitat's frame (y up, floor at y = 0).

A :class:`Scene` is the one type every later stage consumes: the procedural houses of
:mod:`posenoise.datasets.houses` and real meshes loaded from files both produce it.

Labels are per triangle:
    category: uint8, 0 = void / structure (walls, floor, ceiling, doors), 1..12 = :data:`CATEGORIES`
        in EMQA's order (ANCHORS.md section 6).
    instance: int32, 0 = no object instance (structure), > 0 = the object's instance id.
    material: int32 index into ``Scene.materials`` (drives the renderer's procedural texture).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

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
    "merge_meshes",
    "raycasting_scene",
]

# EMQA's 12 categories; label = index + 1, 0 = void (ANCHORS.md section 6).
CATEGORIES = (
    "shelving", "fireplace", "bed", "table", "plant", "drawers",
    "counter", "cabinet", "cushion", "sink", "sofa", "chair",
)
NUM_CLASSES = len(CATEGORIES) + 1  # 13 with void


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
        vertices: ``(V, 3)`` float64 metres, Habitat frame (x right, y up), floor at y = 0.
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
        t = np.ascontiguousarray(self.triangles, dtype=np.int32)
        if v.ndim != 2 or v.shape[1] != 3 or v.shape[0] == 0:
            raise SceneError(f"vertices must have shape (V, 3) with V > 0. Got {v.shape}")
        if t.ndim != 2 or t.shape[1] != 3 or t.shape[0] == 0:
            raise SceneError(f"triangles must have shape (F, 3) with F > 0. Got {t.shape}")
        if t.min() < 0 or t.max() >= v.shape[0]:
            raise SceneError(f"triangle indices must lie in [0, {v.shape[0]}). Got [{t.min()}, {t.max()}]")
        if not np.all(np.isfinite(v)):
            raise SceneError("vertices must be finite")
        f = t.shape[0]
        arrays = {}
        for name, dtype in (("category", np.uint8), ("instance", np.int32), ("material", np.int32)):
            a = np.asarray(getattr(self, name))
            if a.shape != (f,):
                raise SceneError(f"{name} must have one entry per triangle, shape ({f},). Got {a.shape}")
            arrays[name] = np.ascontiguousarray(a, dtype=dtype)
        if arrays["category"].max() >= NUM_CLASSES:
            raise SceneError(f"category labels must lie in [0, {NUM_CLASSES - 1}]. Got {arrays['category'].max()}")
        if not self.materials:
            raise SceneError("a scene needs at least one material")
        if arrays["material"].min() < 0 or arrays["material"].max() >= len(self.materials):
            raise SceneError(f"material indices must lie in [0, {len(self.materials)})")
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


def merge_meshes(parts: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate ``(vertices, triangles)`` parts into one mesh, offsetting the indices."""
    if not parts:
        raise SceneError("nothing to merge")
    offsets = np.cumsum([0] + [p[0].shape[0] for p in parts[:-1]])
    vertices = np.concatenate([p[0] for p in parts])
    triangles = np.concatenate([p[1] + off for p, off in zip(parts, offsets)]).astype(np.int32)
    return vertices, triangles


def raycasting_scene(scene: Scene):
    """An Open3D ``RaycastingScene`` holding the scene's mesh; primitive ids are triangle indices."""
    import open3d as o3d

    mesh = o3d.t.geometry.TriangleMesh()
    mesh.vertex.positions = o3d.core.Tensor(scene.vertices.astype(np.float32))
    mesh.triangle.indices = o3d.core.Tensor(scene.triangles)
    rc = o3d.t.geometry.RaycastingScene()
    rc.add_triangles(mesh)
    return rc
