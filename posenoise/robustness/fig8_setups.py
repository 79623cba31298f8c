"""The configurations of the Fig. 8 study and the episodes each training and evaluation sees.

A :class:`Fig8Setup` is one point of the study: cell size and crop, feature source, training-noise
protocol, LingUNet's inputs, retraining regimes, seeds. The base setup is the configuration of
``fig8`` (the paper's geometry); :func:`fig8_setups` adds one setup per ablation factor, each
changing exactly one factor of the base.

:class:`Fig8Episodes` renders and encodes each tour once per process (:func:`observe_tour`) and
places it at poses drawn on demand (:func:`place_episode`), so a training can see a fresh Noise1x
draw of every tour in every epoch. Its draws, all from ``seed_stream(seed, purpose)``:

    fig8_train_noise:<epoch>:<tour>   training draws (``fixed``: epoch 0's, every epoch)
    fig8_val_noise:<tour>             the validation houses' one draw (noise-trained models)
    fig8_eval_noise:<k>:<tour>        the k-th of ``eval_draws`` evaluation draws of a held-out tour
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from posenoise.config import Config, crop_cells_for, seed_stream
from posenoise.datasets.render import Camera, renderer_cache
from posenoise.datasets.tour_sets import TourSet, load_tour_set
from posenoise.datasets.tours import TourError, load_tour
from posenoise.datasets.vo_pairs import split_by_scene
from posenoise.emqa.episodes import Episode, TourView, observe_tour, place_episode
from posenoise.emqa.features import EgoEncoder, load_ego_model
from posenoise.noise.actuation import LoCoBotNoise
from posenoise.noise.poses import independent
from posenoise.progress import progress_bar
from posenoise.robustness.pose_sources import PoseSource, source_label, tour_poses

__all__ = ["Fig8Setup", "window_cells_for", "base_setup", "fig8_setups", "Fig8Episodes"]


@dataclass(frozen=True)
class Fig8Setup:
    """One configuration of the study (module docstring).

    ``name`` is ``base`` or the ablation factor it changes; ``seeds`` the model seeds.
    """

    name: str
    cell_size_m: float
    crop_cells: int
    features: str
    train_noise: str
    temporal: bool
    regimes: tuple[str, ...]
    seeds: tuple[int, ...]
    full_tours: bool
    window_cells: int = 0  # the mappers' training windows (0: the whole crop)

    @property
    def geometry(self) -> str:
        """What the GT-trained mapper depends on: cells and features (``c2cm-learned``)."""
        return f"c{round(self.cell_size_m * 100, 3):g}cm-{self.features}"

    @property
    def noise_models(self) -> str:
        """What the noise-trained mappers depend on besides the geometry: the training-noise protocol."""
        return f"{self.geometry}/{self.train_noise}"

    @property
    def lingunet(self) -> str:
        return "lingunet_temporal" if self.temporal else "lingunet"


def window_cells_for(cfg: Config, cell_size_m: float) -> int:
    """``fig8.window_m`` in cells of ``cell_size_m`` (0: no window), or :class:`ConfigError`."""
    w = cfg.fig8.window_m
    return 0 if w == 0 else crop_cells_for(w, cell_size_m, key="fig8.window_m")


def base_setup(cfg: Config) -> Fig8Setup:
    """The headline setup: ``fig8``'s settings at ``memory.cell_size_m``."""
    f, cell = cfg.fig8, cfg.memory.cell_size_m
    return Fig8Setup("base", cell, crop_cells_for(f.crop_m, cell, key="fig8.crop_m"),
                     f.features, f.train_noise, f.temporal, f.regime_list(),
                     tuple(cfg.seed + k for k in range(f.seeds)), f.full_tours, window_cells_for(cfg, cell))


def fig8_setups(cfg: Config, part: str) -> list[Fig8Setup]:
    """The setups of ``part``: ``headline`` (the base), ``ablation`` (one per factor of
    ``fig8.ablation``, with its seeds: ``ablation_seeds``, or a ``factor:N`` entry's N) or ``all``."""
    base = base_setup(cfg)
    out = [base] if part in ("headline", "all") else []
    if part in ("ablation", "all"):
        f = cfg.fig8
        other = {("scratch",): ("finetune",), ("finetune",): ("scratch",)}
        change = {
            "cells": dict(cell_size_m=f.ablation_cell_size_m,
                          crop_cells=crop_cells_for(f.crop_m, f.ablation_cell_size_m, key="fig8.ablation_cell_size_m"),
                          window_cells=window_cells_for(cfg, f.ablation_cell_size_m)),
            "oracle": dict(features="oracle" if base.features == "learned" else "learned"),
            "fixed_draw": dict(train_noise="fixed" if base.train_noise == "fresh" else "fresh"),
            "temporal": dict(temporal=not base.temporal),
            "regime": dict(regimes=other.get(base.regimes, base.regimes)),
        }
        out += [dataclasses.replace(base, name=factor, seeds=tuple(cfg.seed + k for k in range(n)), **change[factor])
                for factor, n in f.ablation_seed_counts().items()]
    return out


class Fig8Episodes:
    """The views and episodes of the study's tours, built once per process (module docstring).

    Args:
        cfg: the configuration (camera, question threshold, ``fig8.noise``).
        tours: ``{"train": dir, "test": dir}`` ``tours make`` directories (with short tours).
        encoder_dir: the learned encoder's directory (``ego train``), or None when no setup uses it.
        cache_dir: where rendered frames are cached.
        progress: show a progress bar while views are built.
    """

    def __init__(self, cfg: Config, tours: dict[str, str | os.PathLike], *, encoder_dir: str | os.PathLike | None,
                 cache_dir: str | os.PathLike, progress: bool = False) -> None:
        self.cfg, self.tours, self.progress = cfg, {k: Path(v) for k, v in tours.items()}, progress
        self.encoder_dir, self.cache_dir = encoder_dir, Path(cache_dir)
        self.noise = LoCoBotNoise.parse(cfg.fig8.noise)
        self.camera = Camera(cfg.sim.image_width, cfg.sim.image_height, cfg.sim.hfov_deg)
        self._sets: dict[str, TourSet] = {}
        self._views: dict[tuple, list[TourView]] = {}
        self._gt: dict[tuple, list[Episode]] = {}
        self._encoder: EgoEncoder | None = None
        self._scene_caches: dict[str, dict] = {}  # per split: scene ids repeat across the two house sets

    def _tour_set(self, split: str) -> TourSet:
        if split not in self._sets:
            self._sets[split] = load_tour_set(self.tours[split])
        return self._sets[split]

    def _encoder_for(self, features: str) -> EgoEncoder | None:
        if features == "oracle":
            return None
        if self._encoder is None:
            if self.encoder_dir is None:
                raise ValueError("a learned-feature setup needs the encoder's directory")
            self._encoder = load_ego_model(Path(self.encoder_dir) / "model.pt")[0]
        return self._encoder

    def views(self, setup: Fig8Setup, split: str, tours: str = "short") -> list[TourView]:
        """The views of ``split``'s ``short`` or ``full`` tours at the setup's cells and features."""
        key = (split, tours, setup.cell_size_m, setup.features)
        if key not in self._views:
            ts = self._tour_set(split)
            if tours == "short":
                paths = sorted((self.tours[split] / "short").glob("*_tour_short*.json"))
                if not paths:
                    raise TourError(f"{self.tours[split]}: no short tours in short/", param="tours_dir")
                items = [load_tour(p) for p in paths]
            else:
                items = list(ts.tours)
            scenes = {t.scene_id: s for t, s in zip(ts.tours, ts.scenes)}
            encoder = self._encoder_for(setup.features)
            self._views[key] = [
                observe_tour(t, scenes[t.scene_id], truth=t.poses, camera=self.camera, cell_size_m=setup.cell_size_m,
                             encoder=encoder, min_instance_pixels=self.cfg.qa.min_instance_pixels,
                             cache_dir=self.cache_dir / split, scene_cache=self._scene_caches.setdefault(split, {}))
                for t in progress_bar(items, desc=f"fig8 {split} {tours} tours ({setup.geometry})",
                                      enabled=self.progress, leave=False)]
        return self._views[key]

    def split(self, views: Sequence[TourView]) -> tuple[list[int], list[int]]:
        """Indices of the training and validation views: the training houses split 80/20 by house."""
        houses = sorted({v.tour.scene_id for v in views})
        tr, va = split_by_scene(len(houses), val_fraction=0.2, seed=self.cfg.seed)
        val_houses = {houses[i] for i in va}
        return ([i for i, v in enumerate(views) if v.tour.scene_id not in val_houses],
                [i for i, v in enumerate(views) if v.tour.scene_id in val_houses])

    def _crop(self, setup: Fig8Setup, tours: str) -> int | None:
        return setup.crop_cells if tours == "short" else None

    def gt_episodes(self, setup: Fig8Setup, split: str, tours: str = "short") -> list[Episode]:
        """Every view of ``split`` placed at its true poses (built once)."""
        key = (split, tours, setup.cell_size_m, setup.features)
        if key not in self._gt:
            crop = self._crop(setup, tours)
            self._gt[key] = [place_episode(v, estimate=v.truth, pose_source="gt", crop_cells=crop)
                             for v in self.views(setup, split, tours)]
        return self._gt[key]

    def _grid(self, split: str, scene_id: str):
        ts = self._tour_set(split)
        return ts.grids[[t.scene_id for t in ts.tours].index(scene_id)]

    def noisy(self, setup: Fig8Setup, split: str, view: TourView, purpose: str, seed: int,
              tours: str = "short") -> Episode:
        """``view`` (of ``split``) placed at an independent Noise1x draw from ``seed_stream(seed, purpose)``."""
        rng = np.random.default_rng(seed_stream(seed, purpose))
        est = independent(view.tour, self._grid(split, view.tour.scene_id), self.noise, rng).estimate
        return place_episode(view, estimate=est, pose_source=f"independent:{self.noise}",
                             crop_cells=self._crop(setup, tours))

    def tracked(self, setup: Fig8Setup, split: str, sources: Sequence[PoseSource], seed: int, *, vo_set=None,
                purpose: str, tours: str = "short") -> list[list[Episode]]:
        """Per source, ``split``'s views placed at that source's poses
        (:func:`~posenoise.robustness.pose_sources.tour_poses`). The rng of a tour is
        ``seed_stream(seed, "<purpose>:<tour>")`` for every source, so the driven sources (``vo``,
        ``smoothed``) drive the same path; a tour whose driven path differs from its GT poses is
        rendered again along it (once for the sources that share it)."""
        ts = self._tour_set(split)
        scenes = {t.scene_id: s for t, s in zip(ts.tours, ts.scenes)}
        cache = self._scene_caches.setdefault(split, {})
        out: list[list[Episode]] = [[] for _ in sources]
        for view in self.views(setup, split, tours):
            tour, scene = view.tour, scenes[view.tour.scene_id]
            observed: dict[bytes, TourView] = {view.truth.tobytes(): view}
            for k, source in enumerate(sources):
                rng = np.random.default_rng(seed_stream(seed, f"{purpose}:{tour.tour_id}"))
                track = tour_poses(source, tour, self._grid(split, tour.scene_id), rng,
                                   renderer_for=renderer_cache(scene, self.camera.hfov_deg, cache), vo_set=vo_set)
                key = np.asarray(track.truth, np.float64).tobytes()
                if key not in observed:
                    observed[key] = observe_tour(tour, scene, truth=track.truth, camera=self.camera,
                                                 cell_size_m=setup.cell_size_m, encoder=self._encoder_for(setup.features),
                                                 min_instance_pixels=self.cfg.qa.min_instance_pixels,
                                                 cache_dir=self.cache_dir / split, scene_cache=cache)
                out[k].append(place_episode(observed[key], estimate=track.estimate, pose_source=source_label(source),
                                            crop_cells=self._crop(setup, tours)))
        return out

    def train_draws(self, setup: Fig8Setup, seed: int, indices: Sequence[int]):
        """``epoch -> episodes``: the training views at a Noise1x draw per epoch (``fresh``) or at
        epoch 0's draw every epoch (``fixed``); one epoch's list is built once."""
        views = self.views(setup, "train")
        memo: dict[int, list[Episode]] = {}

        def draws(epoch: int) -> list[Episode]:
            e = epoch if setup.train_noise == "fresh" else 0
            if e not in memo:
                memo.clear()
                memo[e] = [self.noisy(setup, "train", views[i], f"fig8_train_noise:{e}:{views[i].tour.tour_id}", seed)
                           for i in indices]
            return memo[e]
        return draws
