"""The memories of the study: the episodes of a tours directory built under one pose source.

Each tour's poses come from the pose source (:func:`posenoise.robustness.pose_sources.tour_poses`:
the true poses the frames are rendered at and the estimate the memory places them at); the episode
itself is the EMQA agent's (:func:`posenoise.emqa.episodes.build_episode`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from posenoise.config import Config, seed_stream
from posenoise.datasets.render import Camera, renderer_cache
from posenoise.datasets.tour_sets import load_tour_set
from posenoise.datasets.tours import TourError, load_tour
from posenoise.devices import resolve_device
from posenoise.emqa.episodes import build_episode, save_episode
from posenoise.emqa.features import FeatureError, load_ego_model
from posenoise.errors import PosenoiseError
from posenoise.progress import progress_bar
from posenoise.robustness.pose_sources import PoseSource, tour_poses
from posenoise.runs import open_run

__all__ = ["parse_feature_source", "memory_build", "STEP_SIDE", "PIXEL_STRIDE"]

GT = PoseSource("gt")
# the per-step egocentric volumes each episode keeps for the EgoBuffer baselines: the frame's features
# average-pooled to 16 x 16 (our choice; EMQA does not say how large its buffered volumes were). A
# short tour at the quick profile's 16-d features keeps 20 x 16 x 16 x 16 float16 values (164 kB).
STEP_SIDE = 16
# the egocentric pixel output space samples every 4th pixel of every frame (576 of a 96 x 96 frame):
# our choice, to keep whole tours' episodes small (EMQA scores its frames' pixels, at what sampling
# it does not say)
PIXEL_STRIDE = 4


def parse_feature_source(text: str):
    """``"oracle"`` -> None; ``"learned:DIR"`` -> the encoder of ``DIR/model.pt`` (``ego train --out DIR``)."""
    s = str(text)
    if s == "oracle":
        return None
    kind, _, rest = s.partition(":")
    if kind != "learned" or not rest:
        raise FeatureError(f"{s!r}: expected 'oracle' or 'learned:DIR' (DIR from 'posenoise ego train')", param="features")
    path = Path(rest)
    if not path.exists():
        raise FeatureError(f"{s}: {path} does not exist (train an encoder with 'posenoise ego train')", param="features")
    return load_ego_model(path / "model.pt" if path.is_dir() else path)[0]


def memory_build(cfg: Config, tours_dir: str | os.PathLike, out: str | os.PathLike, *, pose: PoseSource = GT,
                 features: str = "oracle", short: bool = False, scenes_dir: str | os.PathLike | None = None,
                 limit: int | None = None, step_side: int = STEP_SIDE, pixel_stride: int = PIXEL_STRIDE,
                 force: bool = False, progress: bool = True) -> list[dict[str, Any]]:
    """One episode per tour of ``tours_dir`` (its full tours, or with ``short`` its ``short/`` windows,
    cropped to ``memory.crop_cells``) into ``out``; returns the ``results.json`` rows. Each episode keeps
    its per-step volumes pooled to ``step_side`` (0: none; :data:`STEP_SIDE`) and the egocentric pixel
    output space at every ``pixel_stride``-th pixel (0: none; :data:`PIXEL_STRIDE`).

    The pose source's noise of tour ``k`` draws from ``seed_stream(seed, "memory_poses:<tour_id>")``.
    """
    src = pose
    if isinstance(step_side, bool) or not isinstance(step_side, int) or step_side < 0:
        raise PosenoiseError(f"`step_side` must be a whole number of cells >= 0 (0: no per-step volumes). Got "
                             f"{step_side!r}", param="step_side")
    if isinstance(pixel_stride, bool) or not isinstance(pixel_stride, int) or pixel_stride < 0:
        raise PosenoiseError(f"`pixel_stride` must be a whole number >= 0 (0: no pixel output space). Got "
                             f"{pixel_stride!r}", param="pixel_stride")
    encoder = parse_feature_source(features)
    if encoder is not None and encoder.feature_dim != cfg.memory.feature_dim:
        raise FeatureError(f"{features}: an encoder of {encoder.feature_dim}-d features; memory.feature_dim "
                           f"is {cfg.memory.feature_dim}", param="features")
    if encoder is not None:  # the learned features on runtime.device; the projection and memory on the CPU
        encoder.to(resolve_device(cfg.runtime.device))
    ts = load_tour_set(tours_dir, scenes_dir=scenes_dir)
    by_scene = {t.scene_id: k for k, t in enumerate(ts.tours)}
    if short:
        paths = sorted((Path(tours_dir) / "short").glob("*_tour_short*.json"))
        if not paths:
            raise TourError(f"{tours_dir}: no short tours in short/ (make them with 'posenoise tours make', `short_count` > 0)", param="tours_dir")
        tours = [load_tour(p) for p in paths]
    else:
        tours = list(ts.tours)
    if limit is not None:
        tours = tours[:limit]
    run = open_run(out, experiment="memory_build", config=cfg, force=force, tours=str(Path(tours_dir).resolve()),
                   pose=str(src), features=features, short=short, step_side=step_side,
                   pixel_stride=pixel_stride)
    camera = Camera(cfg.sim.image_width, cfg.sim.image_height, cfg.sim.hfov_deg)
    cache = run.path / "frames"
    scene_cache: dict = {}  # GT maps and renderers, once per scene
    rows = []
    for tour in progress_bar(tours, desc="episodes", enabled=progress):
        k = by_scene.get(tour.scene_id)
        if k is None:
            raise PosenoiseError(f"tour {tour.tour_id}: its scene {tour.scene_id!r} has no full tour in {tours_dir}")
        rng = np.random.default_rng(seed_stream(cfg.seed, f"memory_poses:{tour.tour_id}"))
        track = tour_poses(src, tour, ts.grids[k], rng,
                           renderer_for=renderer_cache(ts.scenes[k], camera.hfov_deg, scene_cache),
                           vo_tta=cfg.vo.tta_mode)
        ep = build_episode(tour, ts.scenes[k], truth=track.truth, estimate=track.estimate, pose_source=str(src),
                           camera=camera,
                           cell_size_m=cfg.memory.cell_size_m, crop_cells=cfg.memory.crop_cells if short else None,
                           encoder=encoder, min_instance_pixels=cfg.qa.min_instance_pixels, cache_dir=cache,
                           scene_cache=scene_cache, step_side=step_side, pixel_stride=pixel_stride)
        save_episode(ep, run.path)
        rows.append({"tour_id": ep.tour_id, "scene_id": ep.scene_id, "frames": ep.projection.num_frames,
                     "map_cells": list(ep.map_frame.shape), "observed_cells": int(np.unique(ep.projection.cell.numpy()).size),
                     "questions": len(ep.questions), "pose_rmse_m": ep.pose_rmse_m, "file": f"{ep.tour_id}.npz"})
    run.write_results(rows, pose=str(src), features=features, cell_size_m=cfg.memory.cell_size_m)
    return rows
