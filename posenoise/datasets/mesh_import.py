"""A user's own mesh (Habitat / Matterport3D PLY, OBJ, GLB) as scene files, one per storey.

The toolkit's scenes keep their floor at y = 0 (the camera height, the memory's height filter and the
navigation grid all count from there). A real mesh has its floor wherever its author put it (a small
z-up Habitat test room has its floor top 0.145 m above the origin) and may hold several storeys. Importing:

1. read the mesh (:func:`posenoise.datasets.scenes.load_mesh`: up axis, labels, instances);
2. find its floor levels (:func:`posenoise.datasets.navigation.find_floor_levels`, one per storey);
3. make one scene per storey (:func:`split_storeys`): the whole mesh moved down so that the storey's
   floor is at y = 0, with the objects of the other storeys turned into unlabelled structure (they
   stay visible, but the storey's top-down maps and questions hold only its own objects);
4. write each as a scene file (the format of ``posenoise.datasets.scenes.save_scene``), into a run
   directory whose ``results.json`` lists them, as generated houses are.

Category maps (``category_map``):
    None: PLY face labels are already EMQA labels (0..12); OBJ/GLB parts are matched by name.
    ``"mpcat40"``: PLY face labels are Matterport3D mpcat40 indices, mapped by
        :data:`posenoise.datasets.scenes.MPCAT40_TO_EMQA` (12 of the 40 classes are EMQA
        categories; the rest become void); OBJ/GLB part names are matched against the mpcat40
        names of those 12 classes (:data:`~posenoise.datasets.scenes.MPCAT40_NAMES`) and the EMQA names.
    ``"names"``: OBJ/GLB part (node, geometry, material) names matched to the EMQA categories, whole
        or by token (``"chair_01"`` -> chair, never by substring). PLY faces carry numbers, not
        names, so a PLY with this map is an error.
"""

from __future__ import annotations

import os
import re
from dataclasses import replace
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from posenoise.datasets.navigation import FLOOR_MIN_AREA_M2, NavigationError, build_navgrid, find_floor_levels
from posenoise.datasets.scenes import (
    MPCAT40_NAMES,
    MPCAT40_TO_EMQA,
    Instance,
    Scene,
    SceneError,
    load_mesh,
)
from posenoise.errors import PosenoiseError

__all__ = ["MeshImportError", "CATEGORY_MAPS", "UP_AXES", "import_mesh", "split_storeys", "import_scenes"]

CATEGORY_MAPS = ("mpcat40", "names")
UP_AXES = ("+y", "+z")
AGENT_HEIGHT_M = 1.5  # the Matterport3D agent of EMQA's VO configuration: 1.5 m tall, radius 0.1 m
FLOOR_TOLERANCE_M = 0.05  # as build_navgrid: an object whose lowest point is this far below a floor still stands on it


class MeshImportError(PosenoiseError):
    """A mesh that cannot be imported: missing or unreadable, an unknown option, no floor found."""


def _loader_category_map(path: Path, category_map: str | None) -> str | dict[str, int] | None:
    """The ``category_map`` argument of ``load_mesh`` for this file and this import map."""
    if category_map is not None and category_map not in CATEGORY_MAPS:
        raise MeshImportError(f"{category_map!r} is not a category map: expected {' or '.join(CATEGORY_MAPS)} (or none)",
                              param="category_map")
    is_ply = path.suffix.lower() == ".ply"
    if category_map == "names" and is_ply:
        raise MeshImportError(f"{path}: PLY faces carry numeric labels, not names; use the 'mpcat40' category "
                              f"map, or none for faces labelled with EMQA labels 0..12")
    if category_map == "mpcat40" and not is_ply:
        return {name: MPCAT40_TO_EMQA[index] for index, name in MPCAT40_NAMES.items()}
    return "mpcat40" if category_map == "mpcat40" else None


def _safe_id(stem: str) -> str:
    """A scene id (a plain file name) from a file stem: other characters become ``_``."""
    return re.sub(r"[^A-Za-z0-9_.\-]+", "_", stem).lstrip(".") or "mesh"


def split_storeys(scene: Scene, levels: Sequence[float], *, floor_tolerance_m: float = FLOOR_TOLERANCE_M,
                  scene_id: str | None = None) -> list[Scene]:
    """One scene per floor level, each the whole mesh moved down by its level (floor at y = 0).

    Storey ``k`` (levels ascending) owns the heights ``[levels[k] - tol, levels[k + 1] - tol)``
    (the lowest storey everything below, the highest everything above); an object instance belongs
    to the storey that owns its lowest vertex. In storey ``k``'s scene the other storeys' objects
    become structure (category 0, instance 0; geometry and material kept), and its own instances
    are renumbered 1..K in the order of their old ids. A level that is a vertex height (a flat
    floor) lands exactly on y = 0.

    Args:
        scene: the mesh, y up, in metres.
        levels: floor heights (world y, metres), e.g. from ``find_floor_levels``.
        floor_tolerance_m: ``tol`` above, metres (>= 0).
        scene_id: base id, default the scene's; with several storeys ``<id>_storey<k>``.

    Returns:
        The scenes, lowest storey first; ``metadata`` gains ``storey``, ``storeys``, ``floor_y_m``
        (the storey's floor in the input's frame) and ``floor_levels_m``.

    Raises:
        MeshImportError: no levels, non-finite or repeated levels, a negative tolerance.
    """
    lv = np.sort(np.asarray(levels, dtype=np.float64).ravel())
    if lv.size == 0 or not np.all(np.isfinite(lv)) or np.any(np.diff(lv) <= 0):
        raise MeshImportError(f"floor levels must be distinct finite heights, at least one. Got {list(levels)}")
    if not (np.isfinite(floor_tolerance_m) and floor_tolerance_m >= 0):
        raise MeshImportError(f"floor_tolerance_m must be >= 0. Got {floor_tolerance_m!r}")
    base = scene_id or scene.scene_id
    tri_low = scene.vertices[scene.triangles, 1].min(axis=1)
    n_ids = int(scene.instance.max()) + 1
    low = np.full(n_ids, np.inf)
    np.minimum.at(low, scene.instance, tri_low)  # lowest vertex of each instance (index 0: structure)
    records = {inst.id: inst for inst in scene.instances}
    category_of = np.zeros(n_ids, dtype=np.int64)
    category_of[scene.instance] = scene.category  # for instances without a record
    bounds = np.concatenate([[-np.inf], lv[1:] - floor_tolerance_m, [np.inf]])
    out = []
    for k, y in enumerate(lv.tolist()):
        own = (low >= bounds[k]) & (low < bounds[k + 1])
        own[0] = False
        new_id = np.zeros(n_ids, dtype=np.int32)
        new_id[own] = np.arange(1, int(own.sum()) + 1, dtype=np.int32)
        instance = new_id[scene.instance]
        category = np.where(instance > 0, scene.category, 0).astype(np.uint8)
        kept = tuple(Instance(int(new_id[i]), rec.category, rec.room) for i in np.flatnonzero(own).tolist()
                     for rec in [records.get(i, Instance(i, int(category_of[i])))])
        vertices = scene.vertices.copy()
        vertices[:, 1] -= y
        metadata = {**scene.metadata, "storey": k, "storeys": int(lv.size), "floor_y_m": y,
                    "floor_levels_m": lv.tolist()}
        out.append(replace(scene, vertices=vertices, category=category, instance=instance, instances=kept,
                           scene_id=base if lv.size == 1 else f"{base}_storey{k}", metadata=metadata))
    return out


def import_mesh(path: str | os.PathLike, *, up_axis: str = "+y", category_map: str | None = None,
                agent_height_m: float = AGENT_HEIGHT_M, scene_id: str | None = None) -> list[Scene]:
    """Read a mesh file and return one scene per storey, floor at y = 0 (see the module docstring).

    Args:
        path: a ``.ply``, ``.obj``, ``.glb`` or ``.gltf`` file.
        up_axis: the file's up axis, ``"+y"`` or ``"+z"`` (Matterport3D and habitat-sim's test scenes).
        category_map: None, ``"mpcat40"`` or ``"names"`` (module docstring).
        agent_height_m: the agent's height, metres: the least free height above a floor and the
            least distance between two storeys (``find_floor_levels``).
        scene_id: base scene id; default the file stem (characters other than letters, digits,
            ``_ . -`` become ``_``).

    Raises:
        MeshImportError: a missing or unreadable file, an unknown up axis or category map, labels
            out of range, or no floor (no upward-facing surface with room for the agent above it).
    """
    path = Path(path)
    if up_axis not in UP_AXES:
        raise MeshImportError(f"{up_axis!r} is not an up axis: expected {' or '.join(UP_AXES)}", param="up_axis")
    loader_map = _loader_category_map(path, category_map)
    if not path.is_file():
        raise MeshImportError(f"{path}: mesh file not found")
    base = _safe_id(scene_id if scene_id is not None else path.stem)
    try:
        scene = load_mesh(path, up_axis=up_axis, category_map=loader_map, scene_id=base)
        levels = find_floor_levels(scene, agent_height_m=agent_height_m)
    except (SceneError, NavigationError) as e:
        raise MeshImportError(str(e)) from None
    if not levels:
        raise MeshImportError(
            f"{path}: no floor found: no upward-facing surface of {FLOOR_MIN_AREA_M2} m^2 or more with {agent_height_m} m of free "
            f"space above it (read with up axis {up_axis}; is that the file's up axis?)"
        )
    scene = replace(scene, metadata={**scene.metadata, "category_map": category_map})
    return split_storeys(scene, levels, scene_id=base)


def import_scenes(path: str | os.PathLike, out: str | os.PathLike, *, up_axis: str = "+y",
                  category_map: str | None = None, force: bool = False) -> list[dict[str, Any]]:
    """Import a mesh into the run directory ``out``: one scene file per storey and a ``results.json``
    whose rows (``scene_row`` plus ``storey``, ``storeys``, ``floor_y_m``, ``free_area_m2``) list them.

    Nothing is written when the mesh cannot be imported. ``free_area_m2``: the free cells of the
    storey's navigation grid (``tours make``'s cell size and agent radius) times the cell area.
    """
    from posenoise.datasets.jobs import AGENT_RADIUS_M, NAV_CELL_M, scene_row
    from posenoise.datasets.scenes import save_scene
    from posenoise.runs import open_run

    scenes = import_mesh(path, up_axis=up_axis, category_map=category_map)
    free = []
    for scene in scenes:
        try:
            grid = build_navgrid(scene, cell_size_m=NAV_CELL_M, agent_radius_m=AGENT_RADIUS_M, floor_y_m=0.0)
        except NavigationError as e:
            raise MeshImportError(f"{path}: {e}") from None
        free.append(grid.num_free * NAV_CELL_M ** 2)
    run = open_run(out, experiment="scenes_import", force=force, source=str(Path(path).resolve()), up_axis=up_axis,
                   category_map=category_map)
    rows = []
    for scene, area in zip(scenes, free):
        save_scene(scene, run.path)
        rows.append({**scene_row(scene), "storey": scene.metadata["storey"], "storeys": scene.metadata["storeys"],
                     "floor_y_m": scene.metadata["floor_y_m"], "free_area_m2": area})
    run.write_results(rows)
    return rows
