"""Tour sets: the full tours of a ``tours make`` directory (or generated ones) with their scenes and
navigation grids, the input of every experiment that drives or scores tours."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

from posenoise.config import seed_stream
from posenoise.datasets.houses import generate_house
from posenoise.datasets.jobs import AGENT_RADIUS_M, NAV_CELL_M, find_scenes
from posenoise.datasets.navigation import NavGrid, build_navgrid
from posenoise.datasets.scenes import Scene, load_scene
from posenoise.datasets.tours import Tour, TourError, generate_tour, load_tour
from posenoise.progress import progress_bar

__all__ = ["TourSet", "load_tour_set", "generate_tour_set", "crop_tour"]


@dataclass(frozen=True, eq=False)
class TourSet:
    """Tours with the navigation grids of their scenes (``grids[k]`` belongs to ``tours[k]``)."""

    tours: list[Tour]
    grids: list[NavGrid]
    scenes: list[Scene]
    source: str


def _grid(scene: Scene) -> NavGrid:
    return build_navgrid(scene, cell_size_m=NAV_CELL_M, agent_radius_m=AGENT_RADIUS_M)


def load_tour_set(tours_dir: str | os.PathLike, *, scenes_dir: str | os.PathLike | None = None) -> TourSet:
    """The full tours of a ``tours make`` directory and their scenes (``scenes_dir``, default: the
    ``--scenes`` recorded in the directory's ``config.yaml``)."""
    d = Path(tours_dir)
    if not d.is_dir():
        raise TourError(f"{d}: no such directory", param="tours_dir")
    paths = sorted(d.glob("*_tour.json"))
    if not paths:
        raise TourError(f"{d}: no tour files (<scene>_tour.json); make them with 'posenoise tours make'", param="tours_dir")
    if scenes_dir is None:
        try:
            scenes_dir = yaml.safe_load((d / "config.yaml").read_text(encoding="utf-8"))["params"]["scenes"]
        except (OSError, yaml.YAMLError, KeyError, TypeError):
            raise TourError(f"{d}: no config.yaml naming its scenes; pass `scenes_dir`", param="tours_dir") from None
    scene_paths = {p.stem: p for p in find_scenes(scenes_dir)}
    tours = [load_tour(p) for p in paths]
    scenes, grids = [], []
    for tour in tours:
        if tour.scene_id not in scene_paths:
            raise TourError(f"tour {tour.tour_id}: its scene {tour.scene_id!r} is not in {scenes_dir}")
        scene = load_scene(scene_paths[tour.scene_id])
        grid = _grid(scene)
        if not grid.is_navigable(tour.poses[:, :2]).all():
            raise TourError(f"tour {tour.tour_id} does not fit scene {scene_paths[tour.scene_id]}: some of its poses "
                            f"are not navigable there (tours and scenes from different runs?)")
        scenes.append(scene)
        grids.append(grid)
    return TourSet(tours, grids, scenes, str(d))


def generate_tour_set(count: int = 20, seed: int = 0, *, spec: str = "emqa", progress: bool = True) -> TourSet:
    """``count`` generated houses (as ``scenes make --seed seed``) with one tour each (as ``tours make``)."""
    if count < 1:
        raise TourError(f"must be >= 1. Got {count}", param="count")
    children = np.random.SeedSequence(seed).spawn(count)  # as 'scenes make --seed seed'
    tour_seeds = seed_stream(seed, "tours").spawn(count)  # as 'tours make --seed seed'
    tours, grids, scenes = [], [], []
    for k in progress_bar(range(count), desc="tours", enabled=progress):
        scene = generate_house(children[k], scene_id=f"house_{k:04d}")
        grid = _grid(scene)
        tours.append(generate_tour(scene, grid, spec=spec, seed=np.random.default_rng(tour_seeds[k])))
        grids.append(grid)
        scenes.append(scene)
    return TourSet(tours, grids, scenes, f"generated: {count} houses, seed {seed}, spec {spec}")


def crop_tour(tour: Tour, max_steps: int) -> Tour:
    """The first ``max_steps`` steps of ``tour`` (its metadata records the crop)."""
    return Tour(tour.tour_id, tour.scene_id, tour.spec, tour.actions[:max_steps], tour.poses[:max_steps + 1],
                tour.collisions[:max_steps], {**tour.metadata, "cropped_to_steps": max_steps})
