"""The simulator's jobs behind the CLI: make scenes, make tours, preview a scene, benchmark the renderer.

Each job writes into a run directory (``config.yaml`` + ``results.json``, see :mod:`posenoise.runs`).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from posenoise.config import seed_stream
from posenoise.datasets.houses import generate_house
from posenoise.datasets.navigation import build_navgrid
from posenoise.datasets.render import RENDER_BATCH_FRAMES, Camera, Renderer, RenderError, render_bench
from posenoise.datasets.scenes import CAMERA_HEIGHT_M, CATEGORIES, Scene, SceneError, load_scene, save_scene
from posenoise.datasets.tours import TourError, generate_tour, load_tour, save_tour, short_tours
from posenoise.progress import progress_bar
from posenoise.runs import open_run

__all__ = ["make_scenes", "make_tours", "preview_scene", "bench_render", "scene_row", "find_scenes"]

NAV_CELL_M = 0.05
AGENT_RADIUS_M = 0.1


def _check_size(size: int) -> None:
    if not 1 <= size <= 4096:
        raise RenderError(f"must be a number of pixels in [1, 4096]. Got {size}", param="size")


def scene_row(scene: Scene) -> dict[str, Any]:
    """A summary row of a scene for ``results.json``."""
    lo, hi = scene.bounds
    counts = {name: 0 for name in CATEGORIES}
    for inst in scene.instances:
        counts[CATEGORIES[inst.category - 1]] += 1
    return {"scene_id": scene.scene_id, "rooms": len(scene.rooms), "room_kinds": [r.kind for r in scene.rooms],
            "extent_x_m": float(hi[0] - lo[0]), "extent_z_m": float(hi[2] - lo[2]),
            "triangles": scene.num_triangles, "instances": len(scene.instances), "instances_per_category": counts}


def make_scenes(count: int, seed: int, out: str | os.PathLike, *, force: bool = False,
                progress: bool = True) -> list[dict[str, Any]]:
    """Generate ``count`` houses from ``seed`` (house k from the k-th spawned seed) into ``out``."""
    if count < 1:
        raise SceneError(f"must be >= 1. Got {count}", param="count")
    if seed < 0:
        raise SceneError(f"must be >= 0. Got {seed}", param="seed")
    run = open_run(out, experiment="scenes_make", force=force, count=count, seed=seed)
    children = np.random.SeedSequence(seed).spawn(count)
    rows = []
    for k in progress_bar(range(count), desc="scenes", enabled=progress):
        scene = generate_house(children[k], scene_id=f"house_{k:04d}")
        save_scene(scene, run.path)
        rows.append(scene_row(scene))
    run.write_results(rows)
    return rows


def find_scenes(directory: str | os.PathLike) -> list[Path]:
    """The scene files of a directory, sorted: those listed by its ``results.json`` (the last
    ``scenes make`` into it), else every ``*.json`` next to a ``.ply``."""
    d = Path(directory)
    if not d.is_dir():
        raise SceneError(f"{d}: no such directory", param="scenes_dir")
    index = d / "results.json"
    if index.is_file():
        try:
            rows = json.loads(index.read_text(encoding="utf-8"))["rows"]
            found = [d / f"{row['scene_id']}.json" for row in rows]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise SceneError(f"{index}: not a 'scenes make' results file ({e})") from None
        missing = [p.name for p in found if not p.is_file()]
        if missing:
            raise SceneError(f"{d}: results.json lists scenes that are missing: {', '.join(missing)}", param="scenes_dir")
        return found
    found = sorted(p for p in d.glob("*.json") if p.with_suffix(".ply").is_file())
    if not found:
        raise SceneError(f"{d}: no scene files (<id>.json + <id>.ply); make some with 'posenoise scenes make'", param="scenes_dir")
    return found


def make_tours(scenes_dir: str | os.PathLike, out: str | os.PathLike, *, spec: str = "emqa", seed: int = 0,
               short_length: int = 20, short_count: int = 50, force: bool = False,
               progress: bool = True) -> list[dict[str, Any]]:
    """One whole-house tour per scene, plus ``short_count`` random ``short_length``-frame windows of it.

    Files: ``out/<scene_id>_tour.{json,npz}`` and ``out/short/<scene_id>_tour_shortNNN.{json,npz}``.
    """
    from posenoise.datasets.agent import get_spec

    get_spec(spec)  # bad arguments fail before any work
    if seed < 0:
        raise TourError(f"must be >= 0. Got {seed}", param="seed")
    if short_count < 0 or short_length < 2:
        raise TourError(f"`short_count` must be >= 0 and `short_length` >= 2. Got {short_count}, {short_length}")
    paths = find_scenes(scenes_dir)
    run = open_run(out, experiment="tours_make", force=force, scenes=str(Path(scenes_dir).resolve()), spec=spec, seed=seed,
                   short_length=short_length, short_count=short_count, nav_cell_m=NAV_CELL_M,
                   agent_radius_m=AGENT_RADIUS_M)
    children = seed_stream(seed, "tours").spawn(len(paths))
    rows = []
    for path, child in progress_bar(list(zip(paths, children)), desc="tours", enabled=progress):
        scene = load_scene(path)
        grid = build_navgrid(scene, cell_size_m=NAV_CELL_M, agent_radius_m=AGENT_RADIUS_M)
        rng = np.random.default_rng(child)
        tour = generate_tour(scene, grid, spec=spec, seed=rng)
        save_tour(tour, run.path)
        for stale in (run.path / "short").glob(f"{tour.tour_id}_short*"):  # from an earlier --force run
            stale.unlink()
        fits = short_count and tour.num_frames >= short_length
        shorts = short_tours(tour, length=short_length, count=short_count, seed=rng) if fits else []
        for s in shorts:
            save_tour(s, run.path / "short")
        rows.append({"tour_id": tour.tour_id, "scene_id": scene.scene_id, "spec": spec, "steps": tour.num_steps,
                     "frames": tour.num_frames, "collisions": int(tour.collisions.sum()),
                     "path_length_m": tour.path_length_m(),  # a scene without rooms: its free-space regions
                     "rooms": len(scene.rooms) or len(tour.metadata["rooms_visited"])
                     + len(tour.metadata["rooms_unreached"]),
                     "rooms_visited": len(tour.metadata["rooms_visited"]),
                     "rooms_unreached": tour.metadata["rooms_unreached"], "short_tours": len(shorts)})
    run.write_results(rows)
    return rows


def preview_scene(scene_path: str | os.PathLike, out: str | os.PathLike, *, tour_path: str | os.PathLike | None = None,
                  size: int = 128, spec: str = "emqa", seed: int = 0, rgb_noise=None, depth_noise=None) -> Path:
    """Write the preview PNG of a saved scene, with a given tour or a freshly generated one.

    ``rgb_noise`` / ``depth_noise``: optional sensor-noise models (``(image, rng) -> image``, see
    :mod:`posenoise.noise.sensors`) applied to the frames, seeded by ``seed``."""
    from posenoise.datasets.preview import preview_figure

    _check_size(size)
    scene = load_scene(scene_path)
    grid = build_navgrid(scene, cell_size_m=NAV_CELL_M, agent_radius_m=AGENT_RADIUS_M)
    tour = load_tour(tour_path) if tour_path is not None else generate_tour(scene, grid, spec=spec, seed=seed)
    if tour.scene_id != scene.scene_id:
        raise TourError(f"{tour_path}: recorded in scene {tour.scene_id!r}, not {scene.scene_id!r}", param="tour_path")
    renderer = Renderer(scene, Camera(size, size), camera_height_m=CAMERA_HEIGHT_M, rgb_noise=rgb_noise,
                        depth_noise=depth_noise)
    noisy = rgb_noise is not None or depth_noise is not None
    return preview_figure(scene, grid, tour, renderer, out, rng=np.random.default_rng(seed) if noisy else None)


def bench_render(*, size: int = 128, frames: int = 300, seed: int = 0,
                 batches: Sequence[int] = (RENDER_BATCH_FRAMES,)) -> dict[str, Any]:
    """Render benchmark on a generated house: full observation, frame by frame and batched (``batches``:
    frames per ``cast_rays`` call), vs bare ``cast_rays`` of the same rays."""
    _check_size(size)
    if frames < 1:
        raise RenderError(f"must be >= 1. Got {frames}", param="frames")
    scene = generate_house(seed, scene_id=f"bench_{seed}")
    result = render_bench(scene, size=size, frames=frames, batches=batches)
    return {**result, "scene_id": scene.scene_id}
