"""Guided exploration tours: whole-house tours that enter every room and look around, short tours,
episode files, and their observations rendered on demand (optionally cached).

A tour is what the EMQA agent watches: discrete ``emqa`` actions of 0.10 m and 9 degrees (the
step and turn of SMNet's tours, ``utils/habitat_utils.py``, which EMQA reuses), one more pose than
actions, the true poses in float64. Our tours: from a viewpoint in a random room, repeatedly walk
the geodesic shortest path to the nearest unvisited room's viewpoint (its most open free cell: the
largest distance to any obstacle) and turn a full circle there. A scene without room records (a
user's mesh) gets free-space regions instead (:func:`region_viewpoints`). Short tours are windows
of consecutive frames (SMNet trained on 20-frame windows).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import os
import re
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
from scipy import ndimage

from posenoise._io import atomic_write_bytes, atomic_write_text
from posenoise.datasets.agent import follow_path, get_spec, step_pose, turn_in_place
from posenoise.datasets.navigation import NavGrid
from posenoise.datasets.frames import Frames
from posenoise.datasets.scenes import Scene
from posenoise.errors import PosenoiseError
from posenoise.geometry import wrap_angle

__all__ = [
    "TourError",
    "Tour",
    "room_viewpoints",
    "region_viewpoints",
    "generate_tour",
    "short_tours",
    "save_tour",
    "load_tour",
    "TourObservations",
    "render_tour",
]

TOUR_FORMAT = "posenoise-tour"
TOUR_VERSION = 1
REGION_SPACING_M = 3.0  # least distance between the viewpoints of a scene without rooms


class TourError(PosenoiseError):
    """A tour that cannot be made or read: no navigable room, a missing or corrupt episode file."""


@dataclass(frozen=True, eq=False)
class Tour:
    """One episode.

    Attributes:
        tour_id: e.g. ``"house_0003_tour"``; the file stem.
        scene_id: the scene it was recorded in.
        spec: the action spec name (``"emqa"`` or ``"pointnav"``).
        actions: ``(T,)`` int8 Habitat action ids (1 forward, 2 left, 3 right).
        poses: ``(T + 1, 3)`` float64 true SE(2) poses ``(x, z, yaw)``, pose t before action t.
        collisions: ``(T,)`` bool, whether action t collided.
        metadata: JSON-ready details (seed, room order, parent tour and offset for short tours).
    """

    tour_id: str
    scene_id: str
    spec: str
    actions: np.ndarray
    poses: np.ndarray
    collisions: np.ndarray
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        a = np.ascontiguousarray(self.actions, dtype=np.int8)
        p = np.ascontiguousarray(self.poses, dtype=np.float64)
        c = np.ascontiguousarray(self.collisions, dtype=bool)
        if a.ndim != 1 or p.shape != (a.shape[0] + 1, 3) or c.shape != a.shape:
            raise TourError(
                f"a tour needs (T,) actions, (T + 1, 3) poses and (T,) collisions. Got {a.shape}, {p.shape}, {c.shape}"
            )
        object.__setattr__(self, "actions", a)
        object.__setattr__(self, "poses", p)
        object.__setattr__(self, "collisions", c)

    @property
    def num_steps(self) -> int:
        return int(self.actions.shape[0])

    @property
    def num_frames(self) -> int:
        return int(self.poses.shape[0])

    def path_length_m(self) -> float:
        return float(np.sum(np.linalg.norm(np.diff(self.poses[:, :2], axis=0), axis=1)))


# --------------------------------------------------------------------------------------------
# Generation
# --------------------------------------------------------------------------------------------


def room_viewpoints(scene: Scene, grid: NavGrid) -> dict[int, np.ndarray]:
    """Per room index, the ``(x, z)`` of its most open navigable cell in the grid's largest component.

    Rooms with no such cell (fully furnished, or cut off) are left out.
    """
    free = grid.largest_component().free
    clearance = ndimage.distance_transform_edt(free)
    rows, cols = free.shape
    out = {}
    for room in scene.rooms:
        (r0, c0), (r1, c1) = grid.world_to_cell(np.array([[room.x_min, room.z_min], [room.x_max, room.z_max]]))
        r0, r1 = max(r0, 0), min(r1 + 1, rows)
        c0, c1 = max(c0, 0), min(c1 + 1, cols)
        if r1 <= r0 or c1 <= c0:
            continue
        window = clearance[r0:r1, c0:c1]
        if window.max() <= 0:
            continue
        r, c = np.unravel_index(int(np.argmax(window)), window.shape)
        out[room.index] = grid.cell_to_world(np.array([[r0 + r, c0 + c]]))[0]
    return out


def region_viewpoints(grid: NavGrid, *, spacing_m: float = REGION_SPACING_M) -> dict[int, np.ndarray]:
    """Viewpoints for a scene without room records: ``{k: (x, z)}``, most open first.

    Greedy covering of the grid's largest 8-connected component: take its most open free cell
    (the largest distance to a blocked cell; ties: the first in row-major order), drop every cell
    whose centre lies closer than ``spacing_m`` (metres, straight line) to it, repeat until no
    cell is left. So every free cell of the component lies within ``spacing_m`` of a viewpoint,
    and viewpoints are at least ``spacing_m`` apart. Empty for a grid without free cells.
    """
    if not (math.isfinite(spacing_m) and spacing_m > 0):
        raise TourError(f"spacing_m must be a positive number of metres. Got {spacing_m!r}")
    free = grid.largest_component().free
    clearance = np.where(free, ndimage.distance_transform_edt(free), -1.0)
    k = int(math.ceil(spacing_m / grid.cell_size_m))
    d = np.arange(-k, k + 1) * grid.cell_size_m
    disc = np.hypot(d[:, None], d[None, :]) < spacing_m  # (2k+1, 2k+1) cells closer than the spacing
    rows, cols = free.shape
    out = {}
    while clearance.max() > 0:
        r, c = np.unravel_index(int(np.argmax(clearance)), clearance.shape)
        out[len(out)] = grid.cell_to_world(np.array([[r, c]]))[0]
        r0, r1, c0, c1 = max(r - k, 0), min(r + k + 1, rows), max(c - k, 0), min(c + k + 1, cols)
        window = clearance[r0:r1, c0:c1]
        window[disc[r0 - r + k : r1 - r + k, c0 - c + k : c1 - c + k]] = -1.0
    return out


def _look_around(grid: NavGrid, pose: np.ndarray, spec_name: str) -> tuple[list[int], list[np.ndarray], list[bool]]:
    """Turn left in place a full circle, stepped by the agent (noiseless turns never collide)."""
    spec = get_spec(spec_name)
    actions, poses, collisions = [], [], []
    p = pose
    for a in turn_in_place(spec, 360.0):
        res = step_pose(grid, p, int(a), spec)
        p = res.pose
        actions.append(int(a))
        poses.append(p)
        collisions.append(bool(res.collided))
    return actions, poses, collisions


def generate_tour(scene: Scene, grid: NavGrid, *, spec: str = "emqa", seed: int | np.random.Generator = 0,
                  look_around: bool = True, max_steps_per_leg: int = 3000, tour_id: str | None = None) -> Tour:
    """A whole-house tour: visit every reachable room's viewpoint (nearest unvisited first) and look around.

    Args:
        scene: the house (its ``rooms`` give the rooms to visit; a scene without rooms is visited
            by the regions of :func:`region_viewpoints`, and its metadata's ``rooms_visited`` and
            ``rooms_unreached`` list region indices).
        grid: its navigation grid.
        spec: action spec name.
        seed: picks the start room and the start heading.
        look_around: turn a full circle at each viewpoint.
        max_steps_per_leg: step budget of the path follower per room-to-room leg.

    Raises:
        TourError: no room (no region, for a scene without rooms) has a navigable viewpoint.
    """
    spec_obj = get_spec(spec)
    rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
    viewpoints = room_viewpoints(scene, grid) if scene.rooms else region_viewpoints(grid)
    if not viewpoints:
        raise TourError(f"scene {scene.scene_id}: no {'room' if scene.rooms else 'region'} has a navigable viewpoint")
    order = sorted(viewpoints)
    current_room = order[int(rng.integers(len(order)))]
    heading_steps = int(round(360.0 / spec_obj.turn_deg))
    yaw = float(rng.integers(heading_steps)) * spec_obj.turn_rad
    pose = np.array([*viewpoints[current_room], float(wrap_angle(yaw))])
    actions: list[int] = []
    poses: list[np.ndarray] = [pose]
    collisions: list[bool] = []
    visited = [current_room]
    unreached: list[int] = []

    def look() -> None:
        if look_around:
            a, p, c = _look_around(grid, poses[-1], spec)
            actions.extend(a)
            poses.extend(p)
            collisions.extend(c)

    look()
    remaining = [r for r in order if r != current_room]
    while remaining:
        # One search from here gives the (octile) distance to every remaining viewpoint.
        dists = grid.planner(poses[-1][:2]).distance_at(np.array([viewpoints[r] for r in remaining]))
        k = int(np.argmin(dists))
        room = remaining.pop(k)
        if not np.isfinite(dists[k]):
            unreached.append(room)
            continue
        leg = follow_path(grid, poses[-1], viewpoints[room], spec_obj, max_steps=max_steps_per_leg)
        actions.extend(int(a) for a in leg.actions)
        poses.extend(leg.poses[1:])
        collisions.extend(bool(c) for c in leg.collisions)
        if not leg.reached:
            unreached.append(room)
            continue
        visited.append(room)
        look()
    meta = {"generator": "posenoise.datasets.tours.generate_tour", "version": TOUR_VERSION,
            "rooms_visited": visited, "rooms_unreached": unreached, "look_around": look_around,
            "seed": int(seed) if isinstance(seed, (int, np.integer)) else None}
    if not scene.rooms:
        meta["viewpoints"] = f"free-space regions {REGION_SPACING_M} m apart"
    return Tour(tour_id or f"{scene.scene_id}_tour", scene.scene_id, spec, np.array(actions, np.int8),
                np.array(poses), np.array(collisions, bool), meta)


def short_tours(tour: Tour, *, length: int = 20, count: int | None = None, stride: int | None = None,
                seed: int | np.random.Generator = 0) -> list[Tour]:
    """Windows of ``length`` consecutive frames (``length - 1`` actions) of a tour.

    With ``count``, ``count`` windows at random offsets (sorted, distinct where possible, as SMNet's
    50 random windows per house); otherwise every ``stride`` frames (default: non-overlapping).
    """
    if length < 2:
        raise TourError(f"a short tour needs at least 2 frames. Got length={length}")
    if count is not None and count < 0:
        raise TourError(f"the number of short tours must be >= 0. Got {count}")
    if stride is not None and stride < 1:
        raise TourError(f"the stride between short tours must be >= 1. Got {stride}")
    if tour.num_frames < length:
        raise TourError(f"tour {tour.tour_id} has {tour.num_frames} frames, fewer than the window length {length}")
    last = tour.num_frames - length
    if count is not None:
        rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        starts = np.sort(rng.choice(last + 1, size=count, replace=count > last + 1))
    else:
        starts = np.arange(0, last + 1, stride or length)
    out = []
    for i, s in enumerate(starts.tolist()):
        e = s + length
        meta = {"parent": tour.tour_id, "offset": s, "length": length}
        out.append(Tour(f"{tour.tour_id}_short{i:03d}", tour.scene_id, tour.spec, tour.actions[s : e - 1],
                        tour.poses[s:e], tour.collisions[s : e - 1], meta))
    return out


# --------------------------------------------------------------------------------------------
# Files
# --------------------------------------------------------------------------------------------


_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")


def save_tour(tour: Tour, directory: str | os.PathLike) -> Path:
    """Write ``<directory>/<tour_id>.npz`` (arrays) and ``.json`` (metadata, npz sha256), atomically.

    The JSON is built first, so metadata that JSON cannot hold fails before anything is written.
    """
    if not _ID.match(tour.tour_id):
        raise TourError(f"tour_id {tour.tour_id!r} must be a plain file name (letters, digits, _ . -)")
    directory = Path(directory)
    buf = io.BytesIO()
    np.savez(buf, actions=tour.actions, poses=tour.poses, collisions=tour.collisions)
    data = buf.getvalue()
    doc = {"format": TOUR_FORMAT, "version": TOUR_VERSION, "tour_id": tour.tour_id, "scene_id": tour.scene_id,
           "spec": tour.spec, "num_steps": tour.num_steps, "arrays": f"{tour.tour_id}.npz",
           "sha256": hashlib.sha256(data).hexdigest(), "metadata": tour.metadata}
    try:
        text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    except (TypeError, ValueError) as e:
        raise TourError(f"tour {tour.tour_id}: metadata must be JSON-ready ({e})") from None
    atomic_write_bytes(directory / f"{tour.tour_id}.npz", data)
    return atomic_write_text(directory / f"{tour.tour_id}.json", text)


def load_tour(path: str | os.PathLike) -> Tour:
    """Read a tour written by :func:`save_tour` (give the ``.json`` or the ``.npz``)."""
    path = Path(path)
    meta_path = path.with_suffix(".json")
    if not meta_path.is_file():
        raise TourError(f"{meta_path}: no such tour file")
    try:
        doc = json.loads(meta_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise TourError(f"{meta_path}: not a valid tour file ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != TOUR_FORMAT:
        raise TourError(f"{meta_path}: not a posenoise tour file (format {doc.get('format') if isinstance(doc, dict) else None!r})")
    try:
        tour_id, scene_id, spec = str(doc["tour_id"]), str(doc["scene_id"]), str(doc["spec"])
        arrays_name = str(doc["arrays"])
        metadata = doc.get("metadata", {})
        if not _ID.match(arrays_name) or not isinstance(metadata, dict):
            raise ValueError("bad 'arrays' name or 'metadata'")
    except (KeyError, TypeError, ValueError) as e:
        raise TourError(f"{meta_path}: malformed tour file ({e})") from None
    get_spec(spec)
    npz_path = meta_path.with_name(arrays_name)
    if not npz_path.is_file():
        raise TourError(f"{npz_path}: the tour's arrays are missing")
    data = npz_path.read_bytes()
    if hashlib.sha256(data).hexdigest() != doc.get("sha256"):
        raise TourError(f"{npz_path}: checksum mismatch, the file is corrupt or was changed")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            arrays = {k: z[k] for k in ("actions", "poses", "collisions")}
    except (OSError, ValueError, KeyError, zipfile.BadZipFile) as e:
        raise TourError(f"{npz_path}: cannot read the tour arrays ({e})") from None
    if not np.all(np.isfinite(arrays["poses"])) or np.any((arrays["actions"] < 0) | (arrays["actions"] > 3)):
        raise TourError(f"{npz_path}: poses must be finite and actions Habitat ids 0..3")
    return Tour(tour_id, scene_id, spec, arrays["actions"], arrays["poses"], arrays["collisions"], metadata)


# --------------------------------------------------------------------------------------------
# Observations on demand
# --------------------------------------------------------------------------------------------


TourObservations = Frames
"""All frames of a tour (:class:`posenoise.datasets.frames.Frames`, ``N = tour.num_frames``)."""


def _cache_key(tour: Tour, renderer) -> str:
    """Hash of what the frames depend on: the poses and the renderer (scene content, camera, options)."""
    h = hashlib.sha256(tour.poses.tobytes())
    h.update(renderer.fingerprint().encode())
    return h.hexdigest()[:16]


def render_tour(tour: Tour, renderer, *, frames: Sequence[int] | None = None,
                cache_dir: str | os.PathLike | None = None) -> TourObservations:
    """Render the tour's frames (all, or ``frames``) with ``renderer``.

    With ``cache_dir``, all frames are rendered once and stored as
    ``<cache_dir>/<tour_id>-<key>.npz``, where the key hashes the poses and the renderer's
    fingerprint (scene content, camera, every option); later calls read it back, and a broken
    cache file is rebuilt.
    """
    idx = np.arange(tour.num_frames) if frames is None else np.asarray(frames, dtype=np.int64)
    if idx.size and (idx.min() < 0 or idx.max() >= tour.num_frames):
        raise TourError(f"frame indices must lie in [0, {tour.num_frames})")
    cache = None
    if cache_dir is not None:
        cache = Path(cache_dir) / f"{tour.tour_id}-{_cache_key(tour, renderer)}.npz"
        if cache.is_file():
            try:
                with np.load(cache, allow_pickle=False) as z:
                    return TourObservations(z["rgb"][idx], z["depth"][idx], z["semantic"][idx], z["instance"][idx])
            except (OSError, ValueError, KeyError, zipfile.BadZipFile):
                cache.unlink(missing_ok=True)  # a broken cache is rebuilt
        idx_render = np.arange(tour.num_frames)
    else:
        idx_render = idx
    f = renderer.render_many(tour.poses[idx_render])  # batched ray casting: the bytes of frame-by-frame renders
    stack = TourObservations(f.rgb, f.depth, f.semantic, f.instance)
    if cache is not None:
        buf = io.BytesIO()
        np.savez(buf, rgb=stack.rgb, depth=stack.depth, semantic=stack.semantic, instance=stack.instance)
        atomic_write_bytes(cache, buf.getvalue())
        stack = TourObservations(stack.rgb[idx], stack.depth[idx], stack.semantic[idx], stack.instance[idx])
    return stack
